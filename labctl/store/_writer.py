"""The run-file writer, :class:`RunWriter` (layout and guarantees: :mod:`labctl.store`).

Why this module is long (about 800 lines): it is one class whose methods together are the
crash-safety protocol — journal line, HDF5 data, committed counters, each flushed and
fsynced in that order, the disk reserve, the roll-back and close after a failed write. Split
apart, no single piece could be read as correct on its own. What is not part of that
protocol lives beside it: the file's structure in ``_structure``, disk rules in ``_disk``,
signal holding in ``_signals``, recovery in ``_recovery``.
"""

from __future__ import annotations

import hashlib
import math
import os
import time
import zlib
from collections.abc import Callable, Mapping
from contextlib import suppress
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from labctl import __version__
from labctl.quality import QUALITY_CODES, Quality
from labctl.store._disk import (
    DEFAULT_RESERVE_BYTES,
    DISK_FULL_ERRNOS,
    RECORD_MARGIN_BYTES,
    check_disk_space,
    free_bytes,
    fsync_dir,
    fsync_path,
    is_disk_full,
    make_reserve,
)
from labctl.store._journal import JournalWriter
from labctl.store._layout import (
    EVENTS,
    FINAL_STATUSES,
    FORMAT_VERSION,
    JOURNAL_NAME,
    N_AVALANCHES,
    N_COMMITTED,
    RESERVE_NAME,
    DiskSpaceError,
    DrumGeometry,
    RunFileError,
    RunStatus,
    as_drum_geometry,
    as_roll_deg,
    check_run_id,
    drum_name,
    run_dir_path,
    run_file_path,
    to_utc_iso,
    utc_now_iso,
)
from labctl.store._nexus import (
    THUMB_HEIGHT_PX,
    THUMB_WIDTH_PX,
    thumbnail,
)
from labctl.store._provenance import complete_provenance
from labctl.store._signals import stop_signals_held
from labctl.store._structure import (
    AvalancheState,
    create_avalanche,
    create_h5,
    open_h5,
    reopen_avalanche,
    structure_note_text,
    write_root,
)

_T = TypeVar("_T")


@dataclass
class WriterStats:
    """Where a writer's time went (seconds, summed over the run) and how much it wrote."""

    records: int = 0
    frame_bytes: int = 0
    write_s: float = 0.0
    """Growing datasets and handing rows and frames to HDF5."""
    journal_s: float = 0.0
    """Appending journal lines and their fsync."""
    flush_s: float = 0.0
    """``h5py.File.flush`` (both phases)."""
    fsync_s: float = 0.0
    """``os.fsync`` of the HDF5 file (both phases)."""
    max_record_s: float = 0.0
    """Longest single ``record`` call."""

    @property
    def mean_record_s(self) -> float:
        total = self.write_s + self.journal_s + self.flush_s + self.fsync_s
        return total / self.records if self.records else math.nan


class RunWriter:
    """Writes one run file (see the module docstring for layout and guarantees).

    ``run_id`` names ``out_dir/<run_id>.h5`` and the side folder ``out_dir/<run_id>/``;
    neither may exist yet (``RunFileError``). ``provenance`` is the dictionary of
    :func:`labctl.store._provenance.collect_provenance`; missing standard keys are filled in.
    ``expected_bytes`` (e.g. from :func:`estimate_run_bytes`) is checked against the free
    space first. ``reserve_bytes`` of disk are held in the side folder while recording and
    released if the disk fills, so the file can still be closed cleanly.

    Leaving the ``with`` block normally closes the run as ``"completed"`` (unless ``close``
    was called); ``KeyboardInterrupt`` closes it as ``"aborted"``, any other exception as
    ``"failed"`` with the exception as the reason.

    A write that fails (disk full: :class:`DiskSpaceError`; anything else:
    :class:`RunFileError`) leaves the file at its last committed state, closed with status
    ``"failed"`` when that is still possible; the writer cannot be used afterwards.
    A full disk is also detected *before* a frame is written (free space below the frame
    size plus a margin): the run is then closed as failed without writing it.
    """

    def __init__(
        self,
        run_id: str,
        out_dir: str | os.PathLike[str],
        protocol_text: str,
        provenance: Mapping[str, Any],
        n_drums: int,
        *,
        expected_bytes: int | None = None,
        reserve_bytes: int = DEFAULT_RESERVE_BYTES,
    ) -> None:
        self._open(
            run_id,
            Path(out_dir),
            protocol_text,
            complete_provenance(provenance),
            n_drums,
            expected_bytes=expected_bytes,
            reserve_bytes=reserve_bytes,
            durable=True,
            start_time=None,
        )

    def _bind(
        self,
        path: Path,
        protocol_text: str,
        provenance: dict[str, Any],
        n_drums: int,
        durable: bool,
    ) -> None:
        """The run's identity and where its parts live, for a new run and a continued one."""
        self.run_id = path.stem
        self.protocol_text = protocol_text
        self.n_drums = n_drums
        self.out_dir = path.parent
        self.path = path
        self.run_dir = run_dir_path(path)
        self.journal_path = self.run_dir / JOURNAL_NAME
        self.stats = WriterStats()
        self.provenance = provenance
        self.simulated = provenance.get("seed") is not None
        self._durable = durable
        self._structure_note = structure_note_text()
        self._reserve_path = self.run_dir / RESERVE_NAME

    def _open(
        self,
        run_id: str,
        out_dir: Path,
        protocol_text: str,
        provenance: dict[str, Any],
        n_drums: int,
        *,
        expected_bytes: int | None,
        reserve_bytes: int,
        durable: bool,
        start_time: str | None,
    ) -> None:
        """Create the run. ``durable=False`` (used only to rebuild a crashed run into a new
        file) skips the per-commit flush and fsync; the file is fsynced once at close."""
        check_run_id(run_id)
        if not isinstance(protocol_text, str):
            raise TypeError("protocol_text must be the protocol file's text (str)")
        if not (isinstance(n_drums, int) and n_drums >= 1):
            raise ValueError(f"n_drums must be a positive int, got {n_drums!r}")
        if reserve_bytes < 0:
            raise ValueError("reserve_bytes must be >= 0")
        self._bind(run_file_path(out_dir, run_id), protocol_text, provenance, n_drums, durable)
        self._state = "open"
        self._av: AvalancheState | None = None
        self._n_avalanches = 0
        self._n_avalanches_on_disk = 0
        self._frames_total = 0
        self._events_rows = 0
        self._events_committed = 0
        self._status: RunStatus = "running"

        for existing in (self.path, self.run_dir):
            if existing.exists():
                raise RunFileError(
                    f"{existing}: already exists; choose a new run id (runs are never overwritten)"
                )
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if expected_bytes is not None:
            check_disk_space(self.out_dir, expected_bytes + reserve_bytes)
        created: list[Path] = []
        try:
            self.run_dir.mkdir()
            created.append(self.run_dir)
            if reserve_bytes:
                make_reserve(self._reserve_path, reserve_bytes)
                created.append(self._reserve_path)
            self._journal = JournalWriter(self.journal_path, fsync=durable)
            created.append(self.journal_path)
            self._journal.add(self._journal_header(protocol_text))
            self._journal.commit()
            self._f = create_h5(self.path)
            created.append(self.path)
            self._fd = int(self._f.id.get_vfd_handle())
            write_root(
                self._f,
                run_id=self.run_id,
                n_drums=self.n_drums,
                file_name=self.path.name,
                simulated=self.simulated,
                structure_note=self._structure_note,
                protocol_text=protocol_text,
                provenance=self.provenance,
                start_time=start_time or utc_now_iso(),
            )
            self._f.flush()
            os.fsync(self._fd)
            fsync_dir(self.run_dir)
            fsync_dir(self.out_dir)
        except BaseException as exc:
            self._undo_create(created)
            if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
                raise DiskSpaceError(
                    f"{self.path}: the disk is full ({exc.strerror}); nothing was recorded"
                ) from exc
            if isinstance(exc, Exception):
                raise RunFileError(f"{self.path}: cannot create the run file: {exc}") from exc
            raise

    @classmethod
    def reopen(
        cls,
        path: str | os.PathLike[str],
        *,
        continue_avalanche: bool,
        reserve_bytes: int = DEFAULT_RESERVE_BYTES,
    ) -> RunWriter:
        """Reopen an ``interrupted`` (or ``failed``) run file to continue it
        (``labctl resume``).

        Everything committed stays as it is; rows beyond the committed counts (a record torn
        by the crash) are cut; the status is ``running`` again until :meth:`close`. With
        ``continue_avalanche`` the last avalanche is open again and :meth:`record` appends
        to it; otherwise the next :meth:`begin_avalanche` starts a new one. The journal is
        appended to, the disk reserve made again. Raises :class:`RunFileError` when the file
        is not ``interrupted`` or cannot be opened for writing.
        """
        from labctl.store._reader import open_run

        p = Path(path)
        with open_run(p) as src:
            if src.status not in ("interrupted", "failed"):
                raise RunFileError(
                    f"{p}: status is {src.status!r}; only an interrupted (or failed) run can be "
                    "continued (labctl recover closes a run whose writer died as interrupted)"
                )
            if continue_avalanche and not src.avalanches:
                raise RunFileError(f"{p}: no avalanche to continue")
            provenance = dict(src.provenance)
            protocol_text, n_drums = src.protocol_text, src.n_drums
            frames_total = src.n_frames
        w = cls.__new__(cls)
        w._bind(p, protocol_text, provenance, n_drums, durable=True)
        w._av = None
        w._frames_total = frames_total
        w._status = "running"
        try:
            w._f = open_h5(p)
        except Exception as exc:
            raise RunFileError(f"{p}: cannot be opened to continue it: {exc}") from exc
        try:
            w._fd = int(w._f.id.get_vfd_handle())
            f = w._f
            w._n_avalanches = int(f.attrs[N_AVALANCHES])
            w._n_avalanches_on_disk = w._n_avalanches
            ev = f[EVENTS]
            w._events_rows = w._events_committed = int(ev.attrs[N_COMMITTED])
            for name in ("time_s", "utc", "avalanche", "step", "message"):
                if ev[name].shape[0] > w._events_rows:
                    ev[name].resize(w._events_rows, axis=0)
            if continue_avalanche:
                w._av = reopen_avalanche(w._f, w._n_avalanches, n_drums)
            a = f.attrs
            a.modify("status", "running")
            a.modify("reason", "")
            a.modify("end_time", "")
            if reserve_bytes:
                make_reserve(w._reserve_path, reserve_bytes)
            w._journal = JournalWriter(w.journal_path, fsync=True, append=True)
            w._state = "open"
            w._commit()
        except BaseException:
            with suppress(Exception):
                w._f.close()
            raise
        return w

    def _undo_create(self, created: list[Path]) -> None:
        if hasattr(self, "_f"):
            with suppress(Exception):
                self._f.close()
        if hasattr(self, "_journal"):
            self._journal.close()
        for p in reversed(created):
            try:
                if p.is_dir():
                    p.rmdir()
                else:
                    p.unlink()
            except OSError:
                pass
        self._state = "closed"

    # -- creation ------------------------------------------------------------------------

    def _journal_header(self, protocol_text: str) -> dict[str, Any]:
        prov = self.provenance
        return {
            "k": "run",
            "run_id": self.run_id,
            "n_drums": self.n_drums,
            "created": utc_now_iso(),
            "labctl_version": __version__,
            "labctl_run_format": FORMAT_VERSION,
            "protocol_sha256": hashlib.sha256(protocol_text.encode("utf-8")).hexdigest(),
            "protocol_text": protocol_text,
            "versions": prov.get("versions"),
            "host": prov.get("host"),
            "seed": prov.get("seed"),
            "command_line": prov.get("command_line"),
            "stage": prov.get("stage"),
            "camera": prov.get("camera"),
        }

    # -- context manager ---------------------------------------------------------------

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._state != "open":
            return
        if exc is None:
            self.close("completed", "")
        elif isinstance(exc, KeyboardInterrupt):
            self.close("aborted", "interrupted by the operator (Ctrl-C)")
        else:
            self.close("failed", f"{type(exc).__name__}: {exc}")

    # -- public API ------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._state != "open"

    @property
    def status(self) -> RunStatus:
        return self._status

    @property
    def committed_frames(self) -> int:
        """Frames committed in the run so far, over all avalanches."""
        return self._frames_total

    def begin_avalanche(
        self,
        theta_start_deg: float,
        start_time_utc: datetime | str,
        drum_geometry: DrumGeometry | ArrayLike,
        roll: ArrayLike,
    ) -> int:
        """Start the next avalanche and return its 1-based index (durable on return).

        ``theta_start_deg``: pile angle the tilt set, degrees. ``start_time_utc``: when the
        tilt ended (aware ``datetime`` or ISO 8601 with offset; stored as UTC).
        ``drum_geometry``: drum centres and radii in pixels (:class:`DrumGeometry` or
        ``(n_drums, 3)`` rows). ``roll``: camera roll offset relative to gravity, degrees,
        one value or one per drum (the calibration that was applied to θ).
        """
        self._check_open()
        if self._av is not None:
            raise ValueError(
                f"avalanche {self._av.index} is still open; call end_avalanche() first"
            )
        theta0 = float(theta_start_deg)
        if not math.isfinite(theta0):
            raise ValueError(f"theta_start_deg {theta_start_deg!r} is not finite")
        start_iso = to_utc_iso(start_time_utc)
        geometry = as_drum_geometry(drum_geometry)
        if geometry.n_drums != self.n_drums:
            raise ValueError(
                f"drum geometry has {geometry.n_drums} drums, the run has {self.n_drums}"
            )
        roll_deg = as_roll_deg(roll, self.n_drums)
        index = self._n_avalanches + 1

        def do() -> int:
            self._journal.add(
                {"k": "avalanche", "av": index, "theta_start_deg": theta0, "start_time": start_iso}
            )
            self._av = create_avalanche(
                self._f,
                run_id=self.run_id,
                n_drums=self.n_drums,
                provenance=self.provenance,
                protocol_text=self.protocol_text,
                simulated=self.simulated,
                index=index,
                theta0=theta0,
                start_iso=start_iso,
                geometry=geometry,
                roll_deg=roll_deg,
            )
            self._commit()
            self._n_avalanches = index
            return index

        return self._guarded(f"starting avalanche {index}", do)

    def log_stage(self, time_s: float, position_deg: float) -> None:
        """Append one stage sample to the open avalanche's stage log.

        ``time_s``: seconds since the tilt ended (negative for samples taken during the
        tilt), non-decreasing; ``position_deg``: measured stage angle, degrees. The sample
        becomes durable with the next ``record``, ``event``, ``end_avalanche``, ``commit``
        or ``close`` (stage samples come in bursts; one fsync each would cost more than the
        sample is worth).
        """
        self._check_open()
        av = self._require_avalanche("log_stage")
        t, pos = float(time_s), float(position_deg)
        if not (math.isfinite(t) and math.isfinite(pos)):
            raise ValueError(f"stage sample ({time_s!r} s, {position_deg!r} deg) is not finite")
        if t < av.last_stage_time_s:
            raise ValueError(
                f"stage time {t} s is before the previous sample ({av.last_stage_time_s} s)"
            )

        def do() -> None:
            row = av.stage_rows
            av.stage_columns["time_s"].put(row, np.array([t]))
            av.stage_columns["position_deg"].put(row, np.array([pos]))
            av.stage_rows = row + 1
            av.last_stage_time_s = t
            self._journal.add({"k": "stage", "av": av.index, "time_s": t, "position_deg": pos})

        self._guarded("logging a stage sample", do)

    def record(
        self,
        time_s: float,
        raw: bytes,
        theta_deg: ArrayLike,
        sigma_deg: ArrayLike,
        quality: ArrayLike,
        theta_true_deg: ArrayLike | None = None,
        stage_deg: float | None = None,
        seq: int | None = None,
        preview: ArrayLike | None = None,
    ) -> int:
        """Record one frame and its θ; returns its row in the avalanche once it is on disk.

        ``time_s``: capture time, seconds since the tilt ended (non-decreasing);
        ``raw``: the frame exactly as the camera delivered it (stored byte for byte);
        ``theta_deg`` / ``sigma_deg``: per drum, degrees, NaN where unmeasurable;
        ``quality``: per drum :class:`Quality` codes (``OK`` requires a finite θ);
        ``theta_true_deg``: per drum ground truth of a simulated run, degrees;
        ``stage_deg``: stage angle at capture, degrees; ``seq``: the camera's frame
        counter (default: the frame's index in the run, from 0); ``preview``: the frame's
        thumbnail from :func:`frame_thumbnail` of its decoded pixels (default: decoded here
        from ``raw``).

        The return is the acknowledgement: journal line, data and committed-row counter
        have been flushed and fsynced. Invalid arguments raise ``ValueError`` before
        anything is written.
        """
        self._check_open()
        av = self._require_avalanche("record")
        t = float(time_s)
        if not math.isfinite(t):
            raise ValueError(f"time_s {time_s!r} is not finite")
        if t < av.last_time_s:
            raise ValueError(f"time_s {t} s is before the previous frame ({av.last_time_s} s)")
        if not isinstance(raw, bytes | bytearray | memoryview):
            raise TypeError(f"raw must be the frame's bytes, got {type(raw).__name__}")
        frame = np.frombuffer(bytes(raw), dtype=np.uint8)
        if frame.size == 0:
            raise ValueError("raw frame is empty")
        theta = self._per_drum(theta_deg, "theta_deg")
        sigma = self._per_drum(sigma_deg, "sigma_deg")
        if np.any(np.isinf(theta)) or np.any(np.isinf(sigma)):
            raise ValueError("theta_deg and sigma_deg may hold NaN but not infinity")
        if np.any(sigma < 0):
            raise ValueError("sigma_deg must be >= 0 (or NaN)")
        q = self._quality(quality)
        bad = np.flatnonzero((q == Quality.OK.code) & ~np.isfinite(theta))
        if bad.size:
            raise ValueError(
                f"drum(s) {[int(i) + 1 for i in bad]} have quality 'ok' but θ is NaN; "
                "give the reason as the quality code"
            )
        truth = None if theta_true_deg is None else self._per_drum(theta_true_deg, "theta_true")
        if truth is not None and not self.simulated:
            raise ValueError(
                "theta_true_deg is only for simulated runs (the provenance has no seed)"
            )
        stage = math.nan if stage_deg is None else float(stage_deg)
        if math.isinf(stage):
            raise ValueError("stage_deg must be finite (or None)")
        seq_value = self._frames_total if seq is None else int(seq)
        thumb = thumbnail(bytes(raw)) if preview is None else np.asarray(preview, np.uint8)
        if thumb.shape != (THUMB_HEIGHT_PX, THUMB_WIDTH_PX):
            raise ValueError(
                f"preview must be {THUMB_HEIGHT_PX} x {THUMB_WIDTH_PX} px, got {thumb.shape}"
            )
        size = int(frame.size)
        crc = zlib.crc32(frame.data)
        free_needed = size + RECORD_MARGIN_BYTES
        free = free_bytes(self.out_dir)
        if free < free_needed:
            self._disk_full_before_write(free, free_needed)

        def do() -> int:
            t0 = time.perf_counter()
            row = av.rows
            self._journal.add(
                {
                    "k": "rec",
                    "av": av.index,
                    "row": row,
                    "time_s": t,
                    "seq": seq_value,
                    "theta_deg": theta.tolist(),
                    "sigma_deg": sigma.tolist(),
                    "quality": q.tolist(),
                    "theta_true_deg": None if truth is None else truth.tolist(),
                    "stage_deg": stage,
                    "frame_size": size,
                    "frame_crc32": crc,
                }
            )
            cols = av.columns
            obj = np.empty(1, dtype=object)
            obj[0] = frame
            cols["frames"].put(row, obj)
            cols["time_s"].put(row, np.array([t]))
            cols["seq"].put(row, np.array([seq_value], dtype=np.int64))
            cols["size_bytes"].put(row, np.array([size], dtype=np.int64))
            cols["crc32"].put(row, np.array([crc], dtype=np.uint32))
            cols["stage_deg"].put(row, np.array([stage]))
            cols["theta_deg"].put(row, theta)
            cols["sigma_deg"].put(row, sigma)
            cols["quality"].put(row, q)
            cols["preview"].put(row, thumb)
            for k in range(self.n_drums):
                cols[drum_name(k)].put(row, theta[k : k + 1])
                cols[drum_name(k) + "_errors"].put(row, sigma[k : k + 1])
            if av.truth is not None:
                av.truth.put(row, np.full(self.n_drums, np.nan) if truth is None else truth)
            av.rows = row + 1
            av.last_time_s = t
            self.stats.write_s += time.perf_counter() - t0
            self._commit()
            self._frames_total += 1
            self.stats.records += 1
            self.stats.frame_bytes += size
            self.stats.max_record_s = max(self.stats.max_record_s, time.perf_counter() - t0)
            return row

        return self._guarded(f"recording frame {av.rows} of avalanche {av.index}", do)

    def event(self, time_s: float, step: str, message: str) -> None:
        """Log a gap, fault, recovery or other event; durable on return.

        ``time_s``: the run clock's reading (seconds, the engine's ``Clock.now_s``);
        ``step``: which protocol step or phase (e.g. ``"tilt"``, ``"acquire"``);
        ``message``: one line for the operator.
        """
        self._check_open()
        t = float(time_s)
        if not math.isfinite(t):
            raise ValueError(f"event time {time_s!r} s is not finite")
        if not isinstance(step, str) or not step:
            raise ValueError("event step must be a non-empty string")
        if not isinstance(message, str):
            raise TypeError("event message must be a string")
        av_index = 0 if self._av is None else self._av.index

        def do() -> None:
            self._append_event(t, step, message, av_index)
            self._commit()

        self._guarded("logging an event", do)

    def commit(self) -> None:
        """Make everything written so far durable (pending stage samples included)."""
        self._check_open()
        self._guarded("committing", self._commit)

    def end_avalanche(self) -> None:
        """Close the open avalanche (records its end time); durable on return."""
        self._check_open()
        av = self._require_avalanche("end_avalanche")

        def do() -> None:
            self._end_avalanche(av)
            self._commit()

        self._guarded(f"ending avalanche {av.index}", do)

    def close(self, status: RunStatus = "completed", reason: str = "") -> None:
        """Finish the run: end an open avalanche, set ``status`` and ``reason``, close.

        ``status`` is ``"completed"``, ``"aborted"`` (operator stop) or ``"failed"``.
        """
        if status not in FINAL_STATUSES:
            raise ValueError(f"close status must be one of {FINAL_STATUSES}, got {status!r}")
        if not isinstance(reason, str):
            raise TypeError("reason must be a string")
        self._check_open()

        def do() -> None:
            if self._av is not None:
                self._end_avalanche(self._av)
            self._finish(status, reason)

        self._guarded("closing the run", do)

    # -- internals -----------------------------------------------------------------

    def _check_open(self) -> None:
        if self._state != "open":
            raise RunFileError(f"{self.path}: the run is closed (status {self._status!r})")

    def _require_avalanche(self, what: str) -> AvalancheState:
        if self._av is None:
            raise ValueError(f"{what} needs an open avalanche; call begin_avalanche() first")
        return self._av

    def _per_drum(self, values: ArrayLike, name: str) -> NDArray[np.float64]:
        a = np.ascontiguousarray(values, dtype=np.float64)
        if a.shape != (self.n_drums,):
            raise ValueError(f"{name} must have {self.n_drums} values, got shape {a.shape}")
        return a

    def _quality(self, quality: ArrayLike) -> NDArray[np.uint8]:
        a = np.asarray(quality)
        if a.shape != (self.n_drums,):
            raise ValueError(f"quality must have {self.n_drums} codes, got shape {a.shape}")
        if a.dtype.kind not in "iu" or np.any(a < 0) or np.any(a > max(QUALITY_CODES.values())):
            raise ValueError(f"quality codes must be among {QUALITY_CODES}, got {a}")
        return np.ascontiguousarray(a, dtype=np.uint8)

    def _guarded(self, what: str, action: Callable[[], _T]) -> _T:
        with stop_signals_held():
            try:
                return action()
            except Exception as exc:
                raise self._fail(what, exc) from exc

    def _commit(self) -> None:
        """Journal first, then the HDF5 data, then the counters: each flushed and fsynced."""
        stats = self.stats
        durable = self._durable
        t0 = time.perf_counter()
        self._journal.commit()
        t1 = time.perf_counter()
        if durable:
            self._f.flush()
        t2 = time.perf_counter()
        if durable:
            os.fsync(self._fd)
        t3 = time.perf_counter()
        stats.journal_s += t1 - t0
        stats.flush_s += t2 - t1
        stats.fsync_s += t3 - t2
        changed = False
        av = self._av
        if av is not None and av.committed != av.rows:
            av.group.attrs.modify(N_COMMITTED, np.int64(av.rows))
            changed = True
        if av is not None and av.stage_committed != av.stage_rows:
            av.stage_group.attrs.modify(N_COMMITTED, np.int64(av.stage_rows))
            changed = True
        if self._events_committed != self._events_rows:
            self._f[EVENTS].attrs.modify(N_COMMITTED, np.int64(self._events_rows))
            changed = True
        n_av = self._n_avalanches if av is None else av.index
        if self._n_avalanches_on_disk != n_av:
            self._f.attrs.modify(N_AVALANCHES, np.int64(n_av))
            changed = True
        if changed and durable:
            t4 = time.perf_counter()
            self._f.flush()
            t5 = time.perf_counter()
            os.fsync(self._fd)
            t6 = time.perf_counter()
            stats.flush_s += t5 - t4
            stats.fsync_s += t6 - t5
        if av is not None:
            av.committed = av.rows
            av.stage_committed = av.stage_rows
        self._events_committed = self._events_rows
        self._n_avalanches_on_disk = n_av

    def _append_event(
        self, t: float, step: str, message: str, av_index: int, utc: str | None = None
    ) -> None:
        ev = self._f[EVENTS]
        row = self._events_rows
        utc = utc_now_iso() if utc is None else utc
        for name, value in (
            ("time_s", t),
            ("utc", utc),
            ("avalanche", av_index),
            ("step", step),
            ("message", message),
        ):
            ds = ev[name]
            ds.resize(row + 1, axis=0)
            ds[row] = value
        self._events_rows = row + 1
        self._journal.add(
            {
                "k": "event",
                "time_s": t,
                "utc": utc,
                "av": av_index,
                "step": step,
                "message": message,
            }
        )

    def _end_avalanche(self, av: AvalancheState, end_iso: str | None = None) -> None:
        end_iso = utc_now_iso() if end_iso is None else end_iso
        av.group.attrs.modify("end_time", end_iso)
        self._journal.add({"k": "end_avalanche", "av": av.index, "end_time": end_iso})
        self._commit()
        self._av = None

    def _finish(self, status: RunStatus, reason: str, end_iso: str | None = None) -> None:
        end_iso = utc_now_iso() if end_iso is None else end_iso
        self._journal.add(close_fields(status, reason, end_iso))
        a = self._f.attrs
        a.modify("status", status)
        a.modify("reason", reason)
        a.modify("end_time", end_iso)
        self._commit()
        self._f.close()
        fsync_path(self.path)
        self._journal.close()
        self._release_reserve()
        fsync_dir(self.run_dir)
        self._status = status
        self._state = "closed"

    def _release_reserve(self) -> None:
        with suppress(FileNotFoundError):
            self._reserve_path.unlink()

    def _committed_text(self) -> str:
        return f"{self._frames_total} committed frames (avalanches: {self._n_avalanches})"

    def _disk_full_before_write(self, free: int, needed: int) -> None:
        reason = f"disk full: {free / 1e6:.1f} MB free, the next frame needs {needed / 1e6:.1f} MB"
        closed = self._close_after_failure(reason)
        raise DiskSpaceError(self._failure_message(reason, closed))

    def _fail(self, what: str, exc: Exception) -> RunFileError:
        disk_full = is_disk_full(exc)
        if disk_full:
            reason = f"disk full while {what}"
        else:
            reason = f"write failed while {what}: {type(exc).__name__}: {exc}"
        closed = self._close_after_failure(reason)
        cls = DiskSpaceError if disk_full else RunFileError
        return cls(self._failure_message(reason, closed))

    def _failure_message(self, reason: str, closed: bool) -> str:
        if closed:
            return (
                f"{self.path}: {reason}; the file holds {self._committed_text()} and is "
                "closed with status 'failed'"
            )
        return (
            f"{self.path}: {reason}; the file holds {self._committed_text()} (its last "
            "committed state) with status 'running'; free disk space, then run "
            "labctl.store.mark_failed() on it"
        )

    def _roll_back_uncommitted(self) -> None:
        """Trim rows beyond the committed counts and rewrite the counters themselves (one
        may have reached the page cache before its fsync failed)."""
        av = self._av
        if av is not None:
            for col in av.columns.values():
                col.truncate(av.committed)
            if av.truth is not None:
                av.truth.truncate(av.committed)
            for col in av.stage_columns.values():
                col.truncate(av.stage_committed)
            av.rows, av.stage_rows = av.committed, av.stage_committed
            av.group.attrs.modify(N_COMMITTED, np.int64(av.committed))
            av.stage_group.attrs.modify(N_COMMITTED, np.int64(av.stage_committed))
            self._f.attrs.modify(N_AVALANCHES, np.int64(av.index))
        ev = self._f[EVENTS]
        for name in ("time_s", "utc", "avalanche", "step", "message"):
            if ev[name].shape[0] > self._events_committed:
                ev[name].resize(self._events_committed, axis=0)
        ev.attrs.modify(N_COMMITTED, np.int64(self._events_committed))
        self._events_rows = self._events_committed

    def _mark_status_failed(self, reason: str) -> None:
        a = self._f.attrs
        a.modify("status", "failed")
        a.modify("reason", reason)
        a.modify("end_time", utc_now_iso())

    def _close_after_failure(self, reason: str) -> bool:
        """Trim uncommitted rows, mark the run failed and close; True if that worked."""
        self._state = "broken"
        self._status = "failed"
        self._journal.discard_pending()
        self._release_reserve()
        ok = False
        for step in (self._roll_back_uncommitted, lambda: self._mark_status_failed(reason)):
            with suppress(Exception):
                step()
        # After a failed flush HDF5 refuses the next one ("slist already enabled"), then
        # recovers; three attempts cover that.
        for _ in range(3):
            try:
                self._f.flush()
                os.fsync(self._fd)
                ok = True
                break
            except Exception:
                continue
        try:
            self._f.close()
            if ok:
                fsync_path(self.path)
        except Exception:
            ok = False
        try:
            if ok:
                self._journal.add(close_fields("failed", reason, utc_now_iso()))
                self._journal.commit()
        except Exception:
            self._journal.discard_pending()
        self._journal.close()
        self._state = "closed"
        return ok


# -- recovery ---------------------------------------------------------------------------


def close_fields(status: RunStatus, reason: str, end_iso: str) -> dict[str, Any]:
    return {"k": "close", "status": status, "reason": reason, "end_time": end_iso}
