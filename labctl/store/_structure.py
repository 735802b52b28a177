"""The HDF5 structure of a run file, created up front: the root, the protocol, the
provenance, the events log and, per avalanche, every group, dataset and attribute (empty,
grown one row per record). Nothing here writes a record; :class:`~labctl.store.RunWriter`
does, through :class:`Column` (layout and guarantees: :mod:`labctl.store`)."""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from h5py import h5f, h5p, h5s, h5t
from numpy.typing import DTypeLike, NDArray

from labctl import __version__
from labctl.quality import QUALITY_CODES, Quality
from labctl.store._h5tune import sized_fcpl, tuning_text
from labctl.store._layout import (
    EVENTS,
    FORMAT_VERSION,
    FRAMES,
    N_AVALANCHES,
    N_COMMITTED,
    PROTOCOL,
    PROVENANCE,
    PROVENANCE_JSON,
    SIMULATION,
    STAGE,
    THETA,
    THETA_MAP,
    DrumGeometry,
    avalanche_name,
    drum_name,
    utc_now_iso,
)
from labctl.store._nexus import (
    create_preview,
    write_instrument,
    write_sample,
)

STR = h5py.string_dtype()
VLEN_U8 = h5py.vlen_dtype(np.uint8)
QUALITY_DTYPE = h5py.enum_dtype(QUALITY_CODES, basetype=np.uint8)
_CHUNK_CACHE_BYTES = 1 << 20
"""Per-dataset chunk cache; set explicitly because HDF5 2.0 changed the default."""
ROWS_1D = 256
ROWS_2D = 128
FRAMES_PER_CHUNK = 256
"""Rows per chunk. Small chunks keep the bytes rewritten per record low (each flush writes
every touched chunk whole); with 256 chunks per index node (:mod:`labctl.store._h5tune`) an
avalanche holds 32,768 frames before any chunk index would split."""
THETA_SIGN = "θ > 0: free surface rising towards the right of the image, as the camera sees it"


def structure_note_text() -> str:
    problem = sized_fcpl()[1]
    return tuning_text() if not problem else f"HDF5 defaults: {problem}"


def create_h5(path: Path) -> h5py.File:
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


def open_h5(path: Path) -> h5py.File:
    """Open an existing run file for writing, with the access settings of
    :func:`create_h5` (the earliest format is kept: nothing is upgraded)."""
    fapl = h5p.create(h5p.FILE_ACCESS)
    fapl.set_fclose_degree(h5f.CLOSE_STRONG)
    fapl.set_libver_bounds(h5f.LIBVER_EARLIEST, h5f.LIBVER_V110)
    fapl.set_cache(0, 521, _CHUNK_CACHE_BYTES, 0.75)
    fid = h5f.open(os.fsencode(path), h5f.ACC_RDWR, fapl=fapl)
    return h5py.File(fid)


def _str_array(values: Sequence[str]) -> NDArray[Any]:
    return np.array(list(values), dtype=STR)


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


class Column:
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


def dims(dset: h5py.Dataset, *scales: h5py.Dataset) -> None:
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


def grow(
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
class AvalancheState:
    index: int
    group: h5py.Group
    theta_group: h5py.Group
    stage_group: h5py.Group
    columns: dict[str, Column]
    stage_columns: dict[str, Column]
    rows: int = 0
    committed: int = 0
    stage_rows: int = 0
    stage_committed: int = 0
    last_time_s: float = -math.inf
    last_stage_time_s: float = -math.inf
    truth: Column | None = None


# -- the writer -------------------------------------------------------------------------


def write_root(
    f: h5py.File,
    *,
    run_id: str,
    n_drums: int,
    file_name: str,
    simulated: bool,
    structure_note: str,
    protocol_text: str,
    provenance: Mapping[str, Any],
    start_time: str,
) -> None:
    """The root attributes, the protocol, the provenance and the (empty) events log."""
    # Every root attribute exists from the start and is later only modified in place:
    # nothing committed is ever restructured while the run is written.
    now = utc_now_iso()
    a = f.attrs
    a["default"] = avalanche_name(1)
    a["NX_class"] = "NXroot"
    a["status"] = "running"
    a["reason"] = ""
    a["labctl_version"] = __version__
    a["labctl_run_format"] = FORMAT_VERSION
    a["run_id"] = run_id
    a["n_drums"] = np.int64(n_drums)
    a[N_AVALANCHES] = np.int64(0)
    a["start_time"] = start_time
    a["end_time"] = ""
    a["recovery"] = ""
    a["file_name"] = file_name
    a["file_time"] = now
    a["creator"] = "labctl"
    a["creator_version"] = __version__
    a["HDF5_Version"] = str(h5py.version.hdf5_version)
    a["h5py_version"] = str(h5py.version.version)
    a["simulated"] = simulated
    a["hdf5_structure"] = structure_note
    proto = f.create_dataset(PROTOCOL, data=protocol_text, dtype=STR)
    proto.attrs["sha256"] = hashlib.sha256(protocol_text.encode("utf-8")).hexdigest()

    pg = f.create_group(PROVENANCE)
    pg.attrs["NX_class"] = "NXcollection"
    pg.create_dataset(
        PROVENANCE_JSON,
        data=json.dumps(provenance, ensure_ascii=False, indent=1, sort_keys=True),
        dtype=STR,
    )
    for key, value in provenance.items():
        name = _h5_name(str(key))
        if name == PROVENANCE_JSON:
            continue
        if isinstance(value, Mapping):
            sub = pg.create_group(name)
            sub.attrs["NX_class"] = "NXcollection"
            for k, v in value.items():
                sub.attrs[_h5_name(str(k))] = _attr_value(v)
        elif isinstance(value, str) and ("\n" in value or len(value) > 1024):
            pg.create_dataset(name, data=value, dtype=STR)
        elif value is not None:
            pg.attrs[name] = _attr_value(value)

    ev = f.create_group(EVENTS)
    ev.attrs["NX_class"] = "NXcollection"
    ev.attrs[N_COMMITTED] = np.int64(0)
    t = grow(ev, "time_s", "f8", (), ROWS_1D, fillvalue=np.nan)
    t.attrs["units"] = "s"
    t.attrs["long_name"] = "time on the run clock"
    grow(ev, "utc", STR, (), ROWS_1D)
    grow(ev, "avalanche", "i4", (), ROWS_1D)
    grow(ev, "step", STR, (), ROWS_1D)
    grow(ev, "message", STR, (), ROWS_1D)


def create_avalanche(
    f: h5py.File,
    *,
    run_id: str,
    n_drums: int,
    provenance: Mapping[str, Any],
    protocol_text: str,
    simulated: bool,
    index: int,
    theta0: float,
    start_iso: str,
    geometry: DrumGeometry,
    roll_deg: NDArray[np.float64],
) -> AvalancheState:
    """Every group, dataset and attribute of avalanche ``index``, created (empty) at once."""
    nd = n_drums
    name = avalanche_name(index)
    g = f.create_group(name)
    g.attrs["NX_class"] = "NXentry"
    g.attrs["default"] = THETA
    g.attrs["theta_start_deg"] = theta0
    g.attrs["start_time"] = start_iso
    g.attrs["end_time"] = ""
    g.attrs[N_COMMITTED] = np.int64(0)
    g.create_dataset("title", data=f"{run_id} avalanche {index}", dtype=STR)
    g.create_dataset("start_time", data=start_iso, dtype=STR)
    cols: dict[str, Column] = {}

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
    ts = grow(th, "time_s", "f8", (), ROWS_1D, fillvalue=np.nan)
    ts.attrs["units"] = "s"
    ts.attrs["long_name"] = "time since the tilt ended (s)"
    cols["time_s"] = Column(ts)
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
        ds = grow(th, key, "f8", (nd,), ROWS_2D, fillvalue=np.nan)
        ds.attrs["units"] = "deg"
        ds.attrs["long_name"] = long_name
        dims(ds, ts, dr)
        cols[key] = Column(ds)
    th["theta_deg"].attrs["sign_convention"] = THETA_SIGN
    qd = grow(th, "quality", QUALITY_DTYPE, (nd,), ROWS_2D, fillvalue=Quality.MISSING.code)
    qd.attrs["flag_values"] = np.array(list(QUALITY_CODES.values()), dtype=np.uint8)
    qd.attrs["flag_meanings"] = " ".join(QUALITY_CODES)
    qd.attrs["long_name"] = "quality of θ per drum and frame"
    dims(qd, ts, dr)
    cols["quality"] = Column(qd, typed_memory=True)
    for k, dname in enumerate(drums):
        ds = grow(th, dname, "f8", (), ROWS_1D, fillvalue=np.nan)
        ds.attrs["units"] = "deg"
        ds.attrs["long_name"] = f"θ drum {k + 1:02d} (deg)"
        dims(ds, ts)
        cols[dname] = Column(ds)
        es = grow(th, dname + "_errors", "f8", (), ROWS_1D, fillvalue=np.nan)
        es.attrs["units"] = "deg"
        dims(es, ts)
        cols[dname + "_errors"] = Column(es)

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
    data = grow(fr, "data", VLEN_U8, (), FRAMES_PER_CHUNK)
    data.attrs["format"] = "camera file bytes (JPEG for the Nikon and the simulated camera)"
    cols["frames"] = Column(data, typed_memory=True)
    dims(data, ts)
    fr["time_s"] = ts
    seq = grow(fr, "seq", "i8", (), ROWS_1D, fillvalue=-1)
    seq.attrs["long_name"] = "camera frame counter"
    dims(seq, ts)
    cols["seq"] = Column(seq)
    sz = grow(fr, "size_bytes", "i8", (), ROWS_1D, fillvalue=-1)
    sz.attrs["units"] = "B"
    dims(sz, ts)
    cols["size_bytes"] = Column(sz)
    crc = grow(fr, "crc32", "u4", (), ROWS_1D, fillvalue=0)
    crc.attrs["long_name"] = "CRC-32 (zlib) of the frame bytes"
    dims(crc, ts)
    cols["crc32"] = Column(crc)
    sd = grow(fr, "stage_deg", "f8", (), ROWS_1D, fillvalue=np.nan)
    sd.attrs["units"] = "deg"
    sd.attrs["long_name"] = "stage angle at capture (NaN if not known)"
    dims(sd, ts)
    cols["stage_deg"] = Column(sd)

    st = g.create_group(STAGE)
    st.attrs["NX_class"] = "NXcollection"
    st.attrs[N_COMMITTED] = np.int64(0)
    stage_cols: dict[str, Column] = {}
    for key, units, long_name in (
        ("time_s", "s", "time since the tilt ended (s)"),
        ("position_deg", "deg", "measured stage angle (deg)"),
    ):
        ds = grow(st, key, "f8", (), ROWS_1D, fillvalue=np.nan)
        ds.attrs["units"] = units
        ds.attrs["long_name"] = long_name
        stage_cols[key] = Column(ds)
    # The stage log has its own time axis (stage samples, not frames).
    st_t = st["time_s"]
    st_t.make_scale("time_s")
    dims(st["position_deg"], st_t)
    st["drum"] = dr
    for key, values, units in (
        ("drum_centre_x_px", geometry.centre_x_px, "pixel"),
        ("drum_centre_y_px", geometry.centre_y_px, "pixel"),
        ("drum_radius_px", geometry.radius_px, "pixel"),
        ("roll_offset_deg", tuple(roll_deg.tolist()), "deg"),
    ):
        ds = st.create_dataset(key, data=np.asarray(values, dtype=np.float64))
        ds.attrs["units"] = units
        dims(ds, dr)
    st["roll_offset_deg"].attrs["long_name"] = "camera roll relative to gravity (deg)"
    write_instrument(g, provenance, st)
    write_sample(g, protocol_text)
    cols["preview"] = Column(create_preview(g, ts))
    state = AvalancheState(index, g, th, st, cols, stage_cols)
    if simulated:
        sim = g.create_group(SIMULATION)
        sim.attrs["NX_class"] = "NXcollection"
        ds = grow(sim, "theta_true_deg", "f8", (nd,), ROWS_2D, fillvalue=np.nan)
        ds.attrs["units"] = "deg"
        ds.attrs["long_name"] = "true θ of the simulated pile (deg)"
        dims(ds, ts, dr)
        sim["time_s"] = ts
        sim["drum"] = dr
        state.truth = Column(ds)
    return state


def reopen_avalanche(f: h5py.File, index: int, n_drums: int) -> AvalancheState:
    """The state of avalanche ``index`` as :func:`create_avalanche` left it, to append to
    (a resumed run): its rows cut to the committed ones, its end time cleared."""
    g = f[avalanche_name(index)]
    th, fr, st = g[THETA], g[FRAMES], g[STAGE]
    cols: dict[str, Column] = {
        "time_s": Column(th["time_s"]),
        "theta_deg": Column(th["theta_deg"]),
        "sigma_deg": Column(th["sigma_deg"]),
        "quality": Column(th["quality"], typed_memory=True),
        "frames": Column(fr["data"], typed_memory=True),
        "seq": Column(fr["seq"]),
        "size_bytes": Column(fr["size_bytes"]),
        "crc32": Column(fr["crc32"]),
        "stage_deg": Column(fr["stage_deg"]),
        "preview": Column(g["preview"]["data"]),
    }
    for k in range(n_drums):
        cols[drum_name(k)] = Column(th[drum_name(k)])
        cols[drum_name(k) + "_errors"] = Column(th[drum_name(k) + "_errors"])
    stage_cols = {key: Column(st[key]) for key in ("time_s", "position_deg")}
    state = AvalancheState(index, g, th, st, cols, stage_cols)
    if SIMULATION in g:
        state.truth = Column(g[SIMULATION]["theta_true_deg"])
    rows = int(g.attrs[N_COMMITTED])
    stage_rows = int(st.attrs[N_COMMITTED])
    for col in cols.values():
        col.truncate(rows)
    if state.truth is not None:
        state.truth.truncate(rows)
    for col in stage_cols.values():
        col.truncate(stage_rows)
    state.rows = state.committed = rows
    state.stage_rows = state.stage_committed = stage_rows
    if rows:
        state.last_time_s = float(th["time_s"][rows - 1])
    if stage_rows:
        state.last_stage_time_s = float(st["time_s"][stage_rows - 1])
    g.attrs.modify("end_time", "")
    return state
