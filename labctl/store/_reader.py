"""Reading run files: :func:`open_run` gives typed, committed-only views of a run.

Anything that is not a readable labctl run file — missing, truncated, damaged, locked by a
live writer, some other HDF5 file — raises :class:`~labctl.store._layout.RunFileError` with a
message that starts with the file's path; h5py's own exceptions never escape.

Only committed rows are read (each group's ``@n_committed``), so a file whose writer was
killed reads as status ``"running"`` with exactly the acknowledged frames. Times are seconds,
angles degrees; see :mod:`labctl.store` for the layout.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import h5py
import numpy as np
from numpy.typing import NDArray

from labctl.quality import Quality
from labctl.store._journal import Journal, read_journal
from labctl.store._layout import (
    ALL_STATUSES,
    EVENTS,
    FORMAT_VERSION,
    FRAMES,
    JOURNAL_NAME,
    N_AVALANCHES,
    N_COMMITTED,
    PROTOCOL,
    PROVENANCE,
    PROVENANCE_JSON,
    SIMULATION,
    STAGE,
    THETA,
    DrumGeometry,
    RunFileError,
    avalanche_name,
    run_dir_path,
)


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


def _json_float(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@dataclass(frozen=True)
class Event:
    """One entry of the events log: ``time_s`` on the run clock (NaN for a recovery entry
    written after the run), ``utc`` when it was logged, ``avalanche`` (0 = between)."""

    time_s: float
    utc: str
    avalanche: int
    step: str
    message: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "time_s": _json_float(self.time_s),
            "utc": self.utc,
            "avalanche": self.avalanche,
            "step": self.step,
            "message": self.message,
        }


@dataclass(frozen=True, eq=False)
class Avalanche:
    """The committed part of one avalanche; arrays are read-only.

    ``time_s`` (n,) seconds since the tilt ended; ``theta_deg``/``sigma_deg`` (n, n_drums)
    degrees, NaN where unmeasurable; ``quality`` (n, n_drums) :class:`Quality` codes;
    ``theta_true_deg`` (n, n_drums) for simulated runs, else ``None``; ``seq``,
    ``frame_size_bytes``, ``frame_crc32``, ``stage_deg`` (n,) per frame; the stage log
    ``stage_time_s``/``stage_position_deg`` (m,); the calibration ``drum_geometry`` (pixels)
    and ``roll_offset_deg`` (n_drums,). Frames are read on demand with :meth:`frame`.
    """

    index: int
    name: str
    theta_start_deg: float
    start_time: str
    end_time: str
    time_s: NDArray[np.float64]
    theta_deg: NDArray[np.float64]
    sigma_deg: NDArray[np.float64]
    quality: NDArray[np.uint8]
    theta_true_deg: NDArray[np.float64] | None
    seq: NDArray[np.int64]
    frame_size_bytes: NDArray[np.int64]
    frame_crc32: NDArray[np.uint32]
    stage_deg: NDArray[np.float64]
    stage_time_s: NDArray[np.float64]
    stage_position_deg: NDArray[np.float64]
    drum_geometry: DrumGeometry
    roll_offset_deg: NDArray[np.float64]
    _read_frame: Callable[[int], bytes] = field(repr=False)

    @property
    def n_frames(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def n_stage_samples(self) -> int:
        return int(self.stage_time_s.shape[0])

    def frame(self, i: int) -> bytes:
        """The bytes of frame ``i`` exactly as the camera delivered them (negative ``i``
        counts from the end); ``IndexError`` beyond the committed frames."""
        n = self.n_frames
        if not -n <= i < n:
            raise IndexError(f"frame {i} is not among the {n} frames of {self.name}")
        return self._read_frame(i % n)

    def frames(self) -> Iterator[bytes]:
        """Every frame's bytes, in order."""
        for i in range(self.n_frames):
            yield self._read_frame(i)

    def quality_counts(self) -> dict[str, int]:
        """How many (frame, drum) cells carry each quality label."""
        counts = np.bincount(self.quality.ravel(), minlength=len(Quality))
        return {q.value: int(counts[q.code]) for q in Quality}

    def summary_dict(self) -> dict[str, Any]:
        last = self.theta_deg[-1] if self.n_frames else np.array([])
        return {
            "index": self.index,
            "name": self.name,
            "theta_start_deg": self.theta_start_deg,
            "start_time": self.start_time,
            "end_time": self.end_time,
            "n_frames": self.n_frames,
            "duration_s": _json_float(float(self.time_s[-1])) if self.n_frames else None,
            "frame_bytes": int(self.frame_size_bytes.sum()),
            "n_stage_samples": self.n_stage_samples,
            "quality_counts": self.quality_counts(),
            "theta_last_deg": [_json_float(float(v)) for v in last],
            "has_truth": self.theta_true_deg is not None,
        }


@dataclass(frozen=True)
class IntegrityReport:
    """Result of :meth:`RunFile.verify`.

    ``bad_frames``: (avalanche, row) whose bytes fail their stored size or CRC-32.
    ``journal_mismatches``: (avalanche, row, field) where file and journal disagree;
    ``journal_missing``: committed rows with no journal line; ``journal_extra``: journal
    rows beyond the committed ones (after a crash, at most the one record in flight, which
    was never acknowledged). ``ok`` is true when nothing is bad, mismatched or missing.
    """

    frames_checked: int
    bad_frames: tuple[tuple[int, int], ...]
    journal_present: bool
    journal_bad_lines: int
    journal_rows_checked: int
    journal_mismatches: tuple[tuple[int, int, str], ...]
    journal_missing: tuple[tuple[int, int], ...]
    journal_extra: tuple[tuple[int, int], ...]

    @property
    def ok(self) -> bool:
        return not (self.bad_frames or self.journal_mismatches or self.journal_missing)


def _same_series(a: NDArray[np.float64], values: Any) -> bool:
    b = np.array([math.nan if v is None else v for v in values], dtype=np.float64)
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))


def _scalar_str(ds: h5py.Dataset) -> str:
    return str(ds.asstr()[()])


class RunFile:
    """An opened run file (read-only). Use as a context manager or call :meth:`close`.

    Attributes: ``path``, ``run_id``, ``status`` (``"running"`` for a run whose writer
    died), ``reason``, ``labctl_version``, ``format_version``, ``n_drums``, ``start_time``,
    ``end_time``, ``simulated``, ``recovery`` (how a crashed run was rebuilt, else ""),
    ``protocol_text``, ``provenance`` (dict),
    ``avalanches`` (tuple of :class:`Avalanche`), ``events`` (tuple of :class:`Event`).
    """

    def __init__(self, path: Path, f: h5py.File) -> None:
        self.path = path
        self._f: h5py.File = f
        a = f.attrs
        if "status" not in a or "labctl_run_format" not in a:
            raise RunFileError(f"{path}: an HDF5 file, but not a labctl run file")
        self.format_version = int(a["labctl_run_format"])
        if self.format_version > FORMAT_VERSION:
            raise RunFileError(
                f"{path}: run file format {self.format_version} is newer than this labctl "
                f"reads ({FORMAT_VERSION}); update labctl"
            )
        status = str(a["status"])
        if status not in ALL_STATUSES:
            raise RunFileError(f"{path}: unknown run status {status!r}")
        self.status = status
        self.reason = str(a["reason"])
        self.run_id = str(a["run_id"])
        self.labctl_version = str(a["labctl_version"])
        self.n_drums = int(a["n_drums"])
        self.start_time = str(a["start_time"])
        self.end_time = str(a["end_time"])
        self.simulated = bool(a["simulated"])
        self.recovery = str(a.get("recovery", ""))
        self.protocol_text = _scalar_str(f[PROTOCOL])
        self.provenance: dict[str, Any] = json.loads(_scalar_str(f[PROVENANCE][PROVENANCE_JSON]))
        self.events = self._read_events()
        n_av = int(a[N_AVALANCHES])
        self.avalanches = tuple(self._read_avalanche(i) for i in range(1, n_av + 1))

    # -- loading ----------------------------------------------------------------------

    def _committed(self, group: h5py.Group, *datasets: h5py.Dataset) -> int:
        n = int(group.attrs[N_COMMITTED])
        if n < 0:
            raise RunFileError(f"{self.path}: {group.name} has a negative committed count")
        for ds in datasets:
            if ds.shape[0] < n:
                raise RunFileError(
                    f"{self.path}: damaged: {ds.name} has {ds.shape[0]} rows but {n} are committed"
                )
        return n

    def _read_events(self) -> tuple[Event, ...]:
        ev = self._f[EVENTS]
        names = ("time_s", "utc", "avalanche", "step", "message")
        n = self._committed(ev, *(ev[k] for k in names))
        t = ev["time_s"][:n]
        utc = ev["utc"].asstr()[:n]
        av = ev["avalanche"][:n]
        step = ev["step"].asstr()[:n]
        msg = ev["message"].asstr()[:n]
        return tuple(
            Event(float(t[i]), str(utc[i]), int(av[i]), str(step[i]), str(msg[i])) for i in range(n)
        )

    def _read_avalanche(self, index: int) -> Avalanche:
        name = avalanche_name(index)
        if name not in self._f:
            raise RunFileError(f"{self.path}: damaged: {name} is counted but missing")
        g = self._f[name]
        th, fr, st = g[THETA], g[FRAMES], g[STAGE]
        truth_ds = g[SIMULATION]["theta_true_deg"] if SIMULATION in g else None
        per_frame = [th["time_s"], th["theta_deg"], th["sigma_deg"], th["quality"], fr["data"]]
        per_frame += [fr["seq"], fr["size_bytes"], fr["crc32"], fr["stage_deg"]]
        n = self._committed(g, *per_frame, *([truth_ds] if truth_ds is not None else []))
        m = self._committed(st, st["time_s"], st["position_deg"])
        nd = self.n_drums

        def rows(ds: Any, dtype: Any) -> NDArray[Any]:
            a = np.asarray(ds[:n], dtype=dtype)
            if a.ndim == 2 and a.shape[1] != nd:
                raise RunFileError(f"{self.path}: {ds.name} has {a.shape[1]} drums, not {nd}")
            return _readonly(a)

        data_ds = fr["data"]

        def read_frame(i: int) -> bytes:
            if not self._f:
                raise RunFileError(f"{self.path}: the run file is closed")
            try:
                return bytes(np.asarray(data_ds[i], dtype=np.uint8).tobytes())
            except Exception as exc:
                raise RunFileError(
                    f"{self.path}: frame {i} of {name} cannot be read: {exc}"
                ) from exc

        geometry = DrumGeometry(
            tuple(float(v) for v in st["drum_centre_x_px"][()]),
            tuple(float(v) for v in st["drum_centre_y_px"][()]),
            tuple(float(v) for v in st["drum_radius_px"][()]),
        )
        return Avalanche(
            index=index,
            name=name,
            theta_start_deg=float(g.attrs["theta_start_deg"]),
            start_time=str(g.attrs["start_time"]),
            end_time=str(g.attrs["end_time"]),
            time_s=rows(th["time_s"], np.float64),
            theta_deg=rows(th["theta_deg"], np.float64),
            sigma_deg=rows(th["sigma_deg"], np.float64),
            quality=rows(th["quality"], np.uint8),
            theta_true_deg=None if truth_ds is None else rows(truth_ds, np.float64),
            seq=rows(fr["seq"], np.int64),
            frame_size_bytes=rows(fr["size_bytes"], np.int64),
            frame_crc32=rows(fr["crc32"], np.uint32),
            stage_deg=rows(fr["stage_deg"], np.float64),
            stage_time_s=_readonly(np.asarray(st["time_s"][:m], dtype=np.float64)),
            stage_position_deg=_readonly(np.asarray(st["position_deg"][:m], dtype=np.float64)),
            drum_geometry=geometry,
            roll_offset_deg=_readonly(np.asarray(st["roll_offset_deg"][()], dtype=np.float64)),
            _read_frame=read_frame,
        )

    # -- access -------------------------------------------------------------------------

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the file; arrays stay usable, frames can no longer be read."""
        if self._f:
            self._f.close()

    @property
    def crashed(self) -> bool:
        """True for a run whose writer died: status still ``"running"`` although the file
        could be opened (a live writer holds HDF5's exclusive lock)."""
        return self.status == "running"

    @property
    def n_frames(self) -> int:
        return sum(av.n_frames for av in self.avalanches)

    @property
    def versions(self) -> dict[str, str]:
        return dict(self.provenance.get("versions") or {})

    @property
    def stage_identity(self) -> dict[str, str]:
        return dict(self.provenance.get("stage") or {})

    @property
    def camera_identity(self) -> dict[str, str]:
        return dict(self.provenance.get("camera") or {})

    @property
    def seed(self) -> int | None:
        seed = self.provenance.get("seed")
        return None if seed is None else int(seed)

    @property
    def journal_path(self) -> Path:
        return run_dir_path(self.path) / JOURNAL_NAME

    def avalanche(self, index: int) -> Avalanche:
        """Avalanche ``index`` (1-based, as in its name)."""
        if not 1 <= index <= len(self.avalanches):
            raise IndexError(f"{self.path}: no avalanche {index} (has {len(self.avalanches)})")
        return self.avalanches[index - 1]

    def journal(self) -> Journal | None:
        """The run's journal, or ``None`` if the side folder has none."""
        try:
            return read_journal(self.journal_path)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise RunFileError(f"{self.journal_path}: cannot be read: {exc}") from exc

    def summary_dict(self) -> dict[str, Any]:
        """Everything ``labctl show --json`` prints: plain JSON types, NaN as ``None``."""
        prov = self.provenance
        journal = self.journal()
        return {
            "path": str(self.path),
            "run_id": self.run_id,
            "status": self.status,
            "reason": self.reason,
            "crashed": self.crashed,
            "recovery": self.recovery,
            "labctl_version": self.labctl_version,
            "format_version": self.format_version,
            "start_time": self.start_time,
            "end_time": self.end_time,
            "n_drums": self.n_drums,
            "simulated": self.simulated,
            "seed": self.seed,
            "protocol": {
                "sha256": hashlib.sha256(self.protocol_text.encode("utf-8")).hexdigest(),
                "n_chars": len(self.protocol_text),
            },
            "versions": self.versions,
            "host": prov.get("host"),
            "command_line": prov.get("command_line"),
            "lab_file_path": prov.get("lab_file_path"),
            "stage": self.stage_identity,
            "camera": self.camera_identity,
            "n_avalanches": len(self.avalanches),
            "n_frames": self.n_frames,
            "frame_bytes": sum(int(a.frame_size_bytes.sum()) for a in self.avalanches),
            "avalanches": [a.summary_dict() for a in self.avalanches],
            "events": [e.as_dict() for e in self.events],
            "journal": None
            if journal is None
            else {
                "path": str(journal.path),
                "lines": len(journal.entries),
                "bad_lines": journal.bad_lines,
                "status": journal.status,
            },
        }

    def verify(self, *, check_frames: bool = True) -> IntegrityReport:
        """Check every committed frame against its size and CRC-32, and every committed
        row against the journal (time, seq, θ, σ, quality, truth, stage, frame CRC)."""
        bad: list[tuple[int, int]] = []
        checked = 0
        if check_frames:
            for av in self.avalanches:
                for i in range(av.n_frames):
                    raw = av.frame(i)
                    checked += 1
                    if len(raw) != av.frame_size_bytes[i] or zlib.crc32(raw) != av.frame_crc32[i]:
                        bad.append((av.index, i))
        journal = self.journal()
        mismatches: list[tuple[int, int, str]] = []
        missing: list[tuple[int, int]] = []
        extra: list[tuple[int, int]] = []
        rows_checked = 0
        if journal is not None:
            recs = journal.records()
            committed = {(av.index, i) for av in self.avalanches for i in range(av.n_frames)}
            extra = sorted(k for k in recs if k not in committed)
            for av in self.avalanches:
                for i in range(av.n_frames):
                    rec = recs.get((av.index, i))
                    if rec is None:
                        missing.append((av.index, i))
                        continue
                    rows_checked += 1
                    for what in self._journal_disagreements(av, i, rec):
                        mismatches.append((av.index, i, what))
        return IntegrityReport(
            frames_checked=checked,
            bad_frames=tuple(bad),
            journal_present=journal is not None,
            journal_bad_lines=0 if journal is None else journal.bad_lines,
            journal_rows_checked=rows_checked,
            journal_mismatches=tuple(mismatches),
            journal_missing=tuple(missing),
            journal_extra=tuple(extra),
        )

    @staticmethod
    def _journal_disagreements(av: Avalanche, i: int, rec: dict[str, Any]) -> list[str]:
        out: list[str] = []
        if not _same_series(av.time_s[i : i + 1], [rec.get("time_s")]):
            out.append("time_s")
        for key, arr in (("theta_deg", av.theta_deg), ("sigma_deg", av.sigma_deg)):
            if not _same_series(arr[i], rec.get(key) or []):
                out.append(key)
        if [int(v) for v in av.quality[i]] != rec.get("quality"):
            out.append("quality")
        truth = rec.get("theta_true_deg")
        if av.theta_true_deg is None:
            if truth is not None:
                out.append("theta_true_deg")
        elif not _same_series(av.theta_true_deg[i], truth or [None] * av.theta_deg.shape[1]):
            out.append("theta_true_deg")
        if not _same_series(av.stage_deg[i : i + 1], [rec.get("stage_deg")]):
            out.append("stage_deg")
        if int(av.seq[i]) != rec.get("seq"):
            out.append("seq")
        if int(av.frame_crc32[i]) != rec.get("frame_crc32"):
            out.append("frame_crc32")
        if int(av.frame_size_bytes[i]) != rec.get("frame_size"):
            out.append("frame_size")
        return out


def _explain_open_error(path: Path, exc: Exception) -> str:
    text = str(exc)
    if "unable to lock file" in text or "errno = 11" in text:
        journal = run_dir_path(path) / JOURNAL_NAME
        return (
            f"{path}: is being written by a running labctl (HDF5 file lock); "
            f"follow its progress in {journal}"
        )
    if "file signature not found" in text:
        return f"{path}: not an HDF5 file (damaged, or the wrong file)"
    if "truncated file" in text:
        return f"{path}: truncated HDF5 file ({text})"
    return f"{path}: cannot be opened as a run file: {text}"


def open_run(path: str | os.PathLike[str]) -> RunFile:
    """Open a run file for reading; raises :class:`RunFileError` for any unreadable file.

    The committed part of a crashed run reads normally (its status is ``"running"``).
    """
    p = Path(path)
    if not p.is_file():
        raise RunFileError(f"{p}: no such run file")
    try:
        f = h5py.File(p, "r")
    except Exception as exc:
        raise RunFileError(_explain_open_error(p, exc)) from exc
    try:
        return RunFile(p, f)
    except RunFileError:
        f.close()
        raise
    except Exception as exc:
        f.close()
        raise RunFileError(
            f"{p}: damaged or incomplete run file ({type(exc).__name__}: {exc})"
        ) from exc
