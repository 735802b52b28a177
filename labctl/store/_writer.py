"""The run-file writer, :class:`RunWriter` (layout and guarantees: :mod:`labctl.store`)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from contextlib import suppress
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Self, TypeVar

import h5py
import numpy as np
from h5py import h5f, h5p, h5s, h5t
from numpy.typing import ArrayLike, DTypeLike, NDArray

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
from labctl.store._h5tune import sized_fcpl, tuning_text
from labctl.store._journal import JournalWriter
from labctl.store._layout import (
    EVENTS,
    FINAL_STATUSES,
    FORMAT_VERSION,
    FRAMES,
    JOURNAL_NAME,
    N_AVALANCHES,
    N_COMMITTED,
    PROTOCOL,
    PROVENANCE,
    PROVENANCE_JSON,
    RESERVE_NAME,
    SIMULATION,
    STAGE,
    THETA,
    THETA_MAP,
    DiskSpaceError,
    DrumGeometry,
    RunFileError,
    RunStatus,
    as_drum_geometry,
    as_roll_deg,
    avalanche_name,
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
    create_preview,
    thumbnail,
    write_instrument,
    write_sample,
)
from labctl.store._provenance import complete_provenance
from labctl.store._signals import stop_signals_held

_T = TypeVar("_T")

_STR = h5py.string_dtype()
_VLEN_U8 = h5py.vlen_dtype(np.uint8)
_QUALITY_DTYPE = h5py.enum_dtype(QUALITY_CODES, basetype=np.uint8)
_CHUNK_CACHE_BYTES = 1 << 20
"""Per-dataset chunk cache; set explicitly because HDF5 2.0 changed the default."""
_ROWS_1D = 256
_ROWS_2D = 128
_FRAMES_PER_CHUNK = 256
"""Rows per chunk. Small chunks keep the bytes rewritten per record low (each flush writes
every touched chunk whole); with 256 chunks per index node (:mod:`labctl.store._h5tune`) an
avalanche holds 32,768 frames before any chunk index would split."""
_THETA_SIGN = "θ > 0: free surface rising towards the right of the image, as the camera sees it"


def _structure_note() -> str:
    problem = sized_fcpl()[1]
    return tuning_text() if not problem else f"HDF5 defaults: {problem}"


def _create_h5(path: Path) -> h5py.File:
    """Create ``path`` (must not exist) as a run file: HDF5's earliest format (superblock
    without status flags, so a crashed file opens with plain h5py), features capped at
    HDF5 1.10 for older readers (h5wasm, MATLAB), structures sized by
    :func:`labctl.store._h5tune.sized_fcpl`, strong close, explicit chunk cache."""
    fcpl, _ = sized_fcpl()
    fapl = h5p.create(h5p.FILE_ACCESS)
    fapl.set_fclose_degree(h5f.CLOSE_STRONG)
    fapl.set_libver_bounds(h5f.LIBVER_EARLIEST, h5f.LIBVER_V110)
    fapl.set_cache(0, 521, _CHUNK_CACHE_BYTES, 0.75)
    fid = h5f.create(os.fsencode(path), h5f.ACC_EXCL, fapl=fapl, fcpl=fcpl)
    return h5py.File(fid)


def _str_array(values: Sequence[str]) -> NDArray[Any]:
    return np.array(list(values), dtype=_STR)


def _attr_value(value: Any) -> Any:
    """A provenance value as an HDF5 attribute (JSON text for anything structured)."""
    if isinstance(value, bool | int | float | str):
        return value
    if value is None:
        return ""
    if isinstance(value, list | tuple) and value and all(isinstance(v, str) for v in value):
        return _str_array(value)
    return json.dumps(value, ensure_ascii=False, sort_keys=True)


def _h5_name(key: str) -> str:
    name = key.replace("/", "_")
    return name if name not in ("", ".") else f"_{name}"


class _Column:
    """One per-record dataset, grown and written one row at a time through the low-level
    API (about 15 µs per row instead of 50 µs through ``Dataset.__setitem__``)."""

    def __init__(self, dset: h5py.Dataset, *, typed_memory: bool = False) -> None:
        # ``typed_memory``: describe the memory buffer with the dataset's full numpy type
        # (vlen frames as object arrays, the quality enum as uint8), not the bare array's.
        self.dset = dset
        self.tail = tuple(int(v) for v in dset.shape[1:])
        self.row_shape = (1, *self.tail)
        self._mspace = h5s.create_simple(self.row_shape)
        self._mtype = h5t.py_create(dset.dtype) if typed_memory else None
        self._zeros = (0,) * len(self.tail)

    def put(self, row: int, value: NDArray[Any]) -> None:
        self.dset.id.set_extent((row + 1, *self.tail))
        fspace = self.dset.id.get_space()
        fspace.select_hyperslab((row, *self._zeros), self.row_shape)
        self.dset.id.write(self._mspace, fspace, value.reshape(self.row_shape), self._mtype)

    def truncate(self, n_rows: int) -> None:
        if int(self.dset.id.get_space().shape[0]) > n_rows:
            self.dset.id.set_extent((n_rows, *self.tail))


def _dims(dset: h5py.Dataset, *scales: h5py.Dataset) -> None:
    """Attach one dimension scale per axis of ``dset`` (time first, then drum)."""
    for axis, scale in enumerate(scales):
        dset.dims[axis].attach_scale(scale)


def viewer_style(axes_scales: Sequence[str]) -> str:
    """The ``SILX_style`` attribute of an NXdata group: axis scales (``"log"``,
    ``"linear"``) per axis, under both keys viewers read (silx: ``axes_scale_types``,
    h5web: ``axes_scale_type``); the signal (θ) on a linear scale."""
    scales = list(axes_scales)
    return json.dumps(
        {"axes_scale_types": scales, "axes_scale_type": scales, "signal_scale_type": "linear"}
    )


def _grow(
    parent: h5py.Group,
    name: str,
    dtype: DTypeLike,
    tail: tuple[int, ...],
    rows: int,
    **kw: object,
) -> h5py.Dataset:
    return parent.create_dataset(
        name,
        shape=(0, *tail),
        maxshape=(None, *tail),
        chunks=(rows, *tail),
        dtype=dtype,
        **kw,
    )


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


@dataclass
class _AvalancheState:
    index: int
    group: h5py.Group
    theta_group: h5py.Group
    stage_group: h5py.Group
    columns: dict[str, _Column]
    stage_columns: dict[str, _Column]
    rows: int = 0
    committed: int = 0
    stage_rows: int = 0
    stage_committed: int = 0
    last_time_s: float = -math.inf
    last_stage_time_s: float = -math.inf
    truth: _Column | None = None


# -- the writer -------------------------------------------------------------------------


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
        self.run_id = run_id
        self.protocol_text = protocol_text
        self.n_drums = n_drums
        self.out_dir = out_dir
        self.path = run_file_path(self.out_dir, run_id)
        self.run_dir = run_dir_path(self.path)
        self.journal_path = self.run_dir / JOURNAL_NAME
        self.stats = WriterStats()
        self.provenance = provenance
        self.simulated = provenance.get("seed") is not None
        self._durable = durable
        self._structure_note = _structure_note()
        self._reserve_path = self.run_dir / RESERVE_NAME
        self._state = "open"
        self._av: _AvalancheState | None = None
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
            self._f = _create_h5(self.path)
            created.append(self.path)
            self._fd = int(self._f.id.get_vfd_handle())
            self._write_root(protocol_text, start_time or utc_now_iso())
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

    def _write_root(self, protocol_text: str, start_time: str) -> None:
        # Every root attribute exists from the start and is later only modified in place:
        # nothing committed is ever restructured while the run is written.
        f = self._f
        now = utc_now_iso()
        a = f.attrs
        a["default"] = avalanche_name(1)
        a["NX_class"] = "NXroot"
        a["status"] = "running"
        a["reason"] = ""
        a["labctl_version"] = __version__
        a["labctl_run_format"] = FORMAT_VERSION
        a["run_id"] = self.run_id
        a["n_drums"] = np.int64(self.n_drums)
        a[N_AVALANCHES] = np.int64(0)
        a["start_time"] = start_time
        a["end_time"] = ""
        a["recovery"] = ""
        a["file_name"] = self.path.name
        a["file_time"] = now
        a["creator"] = "labctl"
        a["creator_version"] = __version__
        a["HDF5_Version"] = str(h5py.version.hdf5_version)
        a["h5py_version"] = str(h5py.version.version)
        a["simulated"] = self.simulated
        a["hdf5_structure"] = self._structure_note
        proto = f.create_dataset(PROTOCOL, data=protocol_text, dtype=_STR)
        proto.attrs["sha256"] = hashlib.sha256(protocol_text.encode("utf-8")).hexdigest()

        pg = f.create_group(PROVENANCE)
        pg.attrs["NX_class"] = "NXcollection"
        pg.create_dataset(
            PROVENANCE_JSON,
            data=json.dumps(self.provenance, ensure_ascii=False, indent=1, sort_keys=True),
            dtype=_STR,
        )
        for key, value in self.provenance.items():
            name = _h5_name(str(key))
            if name == PROVENANCE_JSON:
                continue
            if isinstance(value, Mapping):
                sub = pg.create_group(name)
                sub.attrs["NX_class"] = "NXcollection"
                for k, v in value.items():
                    sub.attrs[_h5_name(str(k))] = _attr_value(v)
            elif isinstance(value, str) and ("\n" in value or len(value) > 1024):
                pg.create_dataset(name, data=value, dtype=_STR)
            elif value is not None:
                pg.attrs[name] = _attr_value(value)

        ev = f.create_group(EVENTS)
        ev.attrs["NX_class"] = "NXcollection"
        ev.attrs[N_COMMITTED] = np.int64(0)
        t = _grow(ev, "time_s", "f8", (), _ROWS_1D, fillvalue=np.nan)
        t.attrs["units"] = "s"
        t.attrs["long_name"] = "time on the run clock"
        _grow(ev, "utc", _STR, (), _ROWS_1D)
        _grow(ev, "avalanche", "i4", (), _ROWS_1D)
        _grow(ev, "step", _STR, (), _ROWS_1D)
        _grow(ev, "message", _STR, (), _ROWS_1D)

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
            self._av = self._create_avalanche(index, theta0, start_iso, geometry, roll_deg)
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

    def _require_avalanche(self, what: str) -> _AvalancheState:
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

    def _create_avalanche(
        self,
        index: int,
        theta0: float,
        start_iso: str,
        geometry: DrumGeometry,
        roll_deg: NDArray[np.float64],
    ) -> _AvalancheState:
        nd = self.n_drums
        name = avalanche_name(index)
        g = self._f.create_group(name)
        g.attrs["NX_class"] = "NXentry"
        g.attrs["default"] = THETA
        g.attrs["theta_start_deg"] = theta0
        g.attrs["start_time"] = start_iso
        g.attrs["end_time"] = ""
        g.attrs[N_COMMITTED] = np.int64(0)
        g.create_dataset("title", data=f"{self.run_id} avalanche {index}", dtype=_STR)
        g.create_dataset("start_time", data=start_iso, dtype=_STR)
        cols: dict[str, _Column] = {}

        th = g.create_group(THETA)
        drums = [drum_name(k) for k in range(nd)]
        th.attrs["NX_class"] = "NXdata"
        th.attrs["signal"] = drums[0]
        if nd > 1:
            th.attrs["auxiliary_signals"] = _str_array(drums[1:])
        th.attrs["axes"] = _str_array(["time_s"])
        th.attrs["time_s_indices"] = np.int64(0)
        th.attrs["title"] = f"θ of each drum, avalanche {index}"
        th.attrs["SILX_style"] = viewer_style(["log"])
        ts = _grow(th, "time_s", "f8", (), _ROWS_1D, fillvalue=np.nan)
        ts.attrs["units"] = "s"
        ts.attrs["long_name"] = "time since the tilt ended (s)"
        cols["time_s"] = _Column(ts)
        # Dimension scales, attached now (nothing structural happens while recording), so
        # netCDF readers (xarray's h5netcdf engine) see named dimensions and coordinates.
        ts.make_scale("time_s")
        dr = th.create_dataset("drum", data=np.arange(1, nd + 1, dtype=np.int32))
        dr.attrs["long_name"] = "drum number"
        dr.make_scale("drum")
        for key, long_name in (
            ("theta_deg", "free-surface angle θ (deg)"),
            ("sigma_deg", "standard uncertainty of θ (deg)"),
        ):
            ds = _grow(th, key, "f8", (nd,), _ROWS_2D, fillvalue=np.nan)
            ds.attrs["units"] = "deg"
            ds.attrs["long_name"] = long_name
            _dims(ds, ts, dr)
            cols[key] = _Column(ds)
        th["theta_deg"].attrs["sign_convention"] = _THETA_SIGN
        qd = _grow(th, "quality", _QUALITY_DTYPE, (nd,), _ROWS_2D, fillvalue=Quality.MISSING.code)
        qd.attrs["flag_values"] = np.array(list(QUALITY_CODES.values()), dtype=np.uint8)
        qd.attrs["flag_meanings"] = " ".join(QUALITY_CODES)
        qd.attrs["long_name"] = "quality of θ per drum and frame"
        _dims(qd, ts, dr)
        cols["quality"] = _Column(qd, typed_memory=True)
        for k, dname in enumerate(drums):
            ds = _grow(th, dname, "f8", (), _ROWS_1D, fillvalue=np.nan)
            ds.attrs["units"] = "deg"
            ds.attrs["long_name"] = f"θ drum {k + 1:02d} (deg)"
            _dims(ds, ts)
            cols[dname] = _Column(ds)
            es = _grow(th, dname + "_errors", "f8", (), _ROWS_1D, fillvalue=np.nan)
            es.attrs["units"] = "deg"
            _dims(es, ts)
            cols[dname + "_errors"] = _Column(es)

        tm = g.create_group(THETA_MAP)
        tm.attrs["NX_class"] = "NXdata"
        tm.attrs["signal"] = "theta_deg"
        tm.attrs["axes"] = _str_array(["time_s", "drum"])
        tm.attrs["time_s_indices"] = np.int64(0)
        tm.attrs["drum_indices"] = np.int64(1)
        tm.attrs["SILX_style"] = viewer_style(["log", "linear"])
        tm["theta_deg"] = th["theta_deg"]
        tm["time_s"] = ts
        tm["drum"] = dr

        fr = g.create_group(FRAMES)
        fr.attrs["NX_class"] = "NXcollection"
        fr.attrs["description"] = "frames exactly as the camera delivered them (no recompression)"
        data = _grow(fr, "data", _VLEN_U8, (), _FRAMES_PER_CHUNK)
        data.attrs["format"] = "camera file bytes (JPEG for the Nikon and the simulated camera)"
        cols["frames"] = _Column(data, typed_memory=True)
        _dims(data, ts)
        fr["time_s"] = ts
        seq = _grow(fr, "seq", "i8", (), _ROWS_1D, fillvalue=-1)
        seq.attrs["long_name"] = "camera frame counter"
        _dims(seq, ts)
        cols["seq"] = _Column(seq)
        sz = _grow(fr, "size_bytes", "i8", (), _ROWS_1D, fillvalue=-1)
        sz.attrs["units"] = "B"
        _dims(sz, ts)
        cols["size_bytes"] = _Column(sz)
        crc = _grow(fr, "crc32", "u4", (), _ROWS_1D, fillvalue=0)
        crc.attrs["long_name"] = "CRC-32 (zlib) of the frame bytes"
        _dims(crc, ts)
        cols["crc32"] = _Column(crc)
        sd = _grow(fr, "stage_deg", "f8", (), _ROWS_1D, fillvalue=np.nan)
        sd.attrs["units"] = "deg"
        sd.attrs["long_name"] = "stage angle at capture (NaN if not known)"
        _dims(sd, ts)
        cols["stage_deg"] = _Column(sd)

        st = g.create_group(STAGE)
        st.attrs["NX_class"] = "NXcollection"
        st.attrs[N_COMMITTED] = np.int64(0)
        stage_cols: dict[str, _Column] = {}
        for key, units, long_name in (
            ("time_s", "s", "time since the tilt ended (s)"),
            ("position_deg", "deg", "measured stage angle (deg)"),
        ):
            ds = _grow(st, key, "f8", (), _ROWS_1D, fillvalue=np.nan)
            ds.attrs["units"] = units
            ds.attrs["long_name"] = long_name
            stage_cols[key] = _Column(ds)
        # The stage log has its own time axis (stage samples, not frames).
        st_t = st["time_s"]
        st_t.make_scale("time_s")
        _dims(st["position_deg"], st_t)
        st["drum"] = dr
        for key, values, units in (
            ("drum_centre_x_px", geometry.centre_x_px, "pixel"),
            ("drum_centre_y_px", geometry.centre_y_px, "pixel"),
            ("drum_radius_px", geometry.radius_px, "pixel"),
            ("roll_offset_deg", tuple(roll_deg.tolist()), "deg"),
        ):
            ds = st.create_dataset(key, data=np.asarray(values, dtype=np.float64))
            ds.attrs["units"] = units
            _dims(ds, dr)
        st["roll_offset_deg"].attrs["long_name"] = "camera roll relative to gravity (deg)"
        write_instrument(g, self.provenance, st)
        write_sample(g, self.protocol_text)
        cols["preview"] = _Column(create_preview(g, ts))
        state = _AvalancheState(index, g, th, st, cols, stage_cols)
        if self.simulated:
            sim = g.create_group(SIMULATION)
            sim.attrs["NX_class"] = "NXcollection"
            ds = _grow(sim, "theta_true_deg", "f8", (nd,), _ROWS_2D, fillvalue=np.nan)
            ds.attrs["units"] = "deg"
            ds.attrs["long_name"] = "true θ of the simulated pile (deg)"
            _dims(ds, ts, dr)
            sim["time_s"] = ts
            sim["drum"] = dr
            state.truth = _Column(ds)
        return state

    def _end_avalanche(self, av: _AvalancheState, end_iso: str | None = None) -> None:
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
