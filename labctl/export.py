"""``labctl export``: a run file's θ series as CSV or NetCDF, one row per frame.

Only committed rows are exported (the reader never sees a row a crash cut in half), so a
file left open by a killed run exports exactly what it had acknowledged.

CSV (``--csv FILE``, ``-`` or no option: stdout): one header line, then one line per
frame: ``avalanche, frame, time_s``, then for every drum ``KK`` (01, 02, …)
``theta_deg_KK, sigma_deg_KK, quality_KK`` and, for simulated runs, ``theta_true_deg_KK``.
Angles in degrees, times in seconds since the avalanche's tilt ended; an unmeasurable θ is
an empty field; quality is the label (``ok``, ``suspension``, ``out_of_frame``,
``poor_fit``, ``missing``).

NetCDF (``--netcdf FILE``, netCDF-4 written with h5netcdf): dimensions ``frame`` and
``drum``; coordinates ``drum`` (1…D), ``time_s (frame)``, ``avalanche (frame)``; variables
``theta_deg``, ``sigma_deg`` (frame, drum) in degrees, ``quality`` (frame, drum) as codes
with CF ``flag_values``/``flag_meanings``, and ``theta_true_deg`` for simulated runs; the
run's identity as global attributes. One avalanche: ``ds.swap_dims(frame="time_s")``.
"""

from __future__ import annotations

import csv
import math
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from labctl.errors import UserError


def _avalanches(run: Any, only: int | None) -> list[Any]:
    avalanches = list(run.avalanches)
    if only is None:
        return avalanches
    chosen = [av for av in avalanches if av.index == only]
    if not chosen:
        have = ", ".join(str(av.index) for av in avalanches) or "none"
        raise UserError(f"{run.path}: no avalanche {only} (avalanches: {have})")
    return chosen


def csv_header(n_drums: int, with_truth: bool) -> list[str]:
    """The CSV header: ``avalanche, frame, time_s`` and the per-drum columns."""
    names = ["avalanche", "frame", "time_s"]
    for k in range(1, n_drums + 1):
        names += [f"theta_deg_{k:02d}", f"sigma_deg_{k:02d}", f"quality_{k:02d}"]
        if with_truth:
            names.append(f"theta_true_deg_{k:02d}")
    return names


def _number(v: float) -> str:
    return "" if not math.isfinite(v) else repr(float(v))


def csv_rows(avalanches: Sequence[Any], n_drums: int, with_truth: bool) -> Iterator[list[str]]:
    """One list of fields per committed frame."""
    from labctl.quality import Quality

    labels = {q.code: q.value for q in Quality}
    for av in avalanches:
        truth = av.theta_true_deg
        for i in range(av.n_frames):
            row = [str(av.index), str(i), _number(float(av.time_s[i]))]
            for k in range(n_drums):
                row += [
                    _number(float(av.theta_deg[i, k])),
                    _number(float(av.sigma_deg[i, k])),
                    labels[int(av.quality[i, k])],
                ]
                if with_truth:
                    row.append("" if truth is None else _number(float(truth[i, k])))
            yield row


def write_csv(run: Any, out: TextIO, only: int | None = None) -> int:
    """Write the CSV of ``run`` to ``out``; returns the number of frame rows."""
    avalanches = _avalanches(run, only)
    with_truth = bool(run.simulated)
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(csv_header(run.n_drums, with_truth))
    n = 0
    for row in csv_rows(avalanches, run.n_drums, with_truth):
        writer.writerow(row)
        n += 1
    return n


def write_netcdf(run: Any, path: Path, only: int | None = None) -> int:
    """Write the NetCDF file of ``run`` to ``path``; returns the number of frames."""
    import h5netcdf

    from labctl.quality import QUALITY_CODES

    avalanches = _avalanches(run, only)
    nd = int(run.n_drums)

    def stack(get: Any, dtype: Any, width: int | None) -> np.ndarray:
        parts = [np.asarray(get(av), dtype=dtype) for av in avalanches]
        if parts:
            return np.concatenate(parts)
        return np.zeros((0,) if width is None else (0, width), dtype=dtype)

    time_s = stack(lambda av: av.time_s, np.float64, None)
    avalanche = stack(lambda av: np.full(av.n_frames, av.index), np.int32, None)
    theta = stack(lambda av: av.theta_deg, np.float64, nd)
    sigma = stack(lambda av: av.sigma_deg, np.float64, nd)
    quality = stack(lambda av: av.quality, np.uint8, nd)
    with h5netcdf.File(path, "w") as nc:
        nc.dimensions = {"frame": int(time_s.shape[0]), "drum": nd}
        attrs: dict[str, Any] = {
            "title": f"labctl run {run.run_id}: θ of every drum per frame",
            "source": str(run.path),
            "run_id": run.run_id,
            "status": run.status,
            "labctl_version": run.labctl_version,
            "start_time": run.start_time,
            "end_time": run.end_time or "",
            "simulated": int(bool(run.simulated)),
            "theta_start_deg": [float(av.theta_start_deg) for av in avalanches],
            "Conventions": "CF-1.8",
        }
        for key, value in attrs.items():
            nc.attrs[key] = value
        drum = nc.create_variable("drum", ("drum",), data=np.arange(1, nd + 1, dtype=np.int32))
        drum.attrs["long_name"] = "drum number"
        t = nc.create_variable("time_s", ("frame",), data=time_s)
        t.attrs.update({"units": "s", "long_name": "time since the tilt ended"})
        a = nc.create_variable("avalanche", ("frame",), data=avalanche)
        a.attrs["long_name"] = "avalanche number"
        for name, values, long_name in (
            ("theta_deg", theta, "free-surface angle θ"),
            ("sigma_deg", sigma, "standard uncertainty of θ"),
        ):
            v = nc.create_variable(name, ("frame", "drum"), data=values, fillvalue=np.nan)
            v.attrs.update({"units": "deg", "long_name": long_name})
        q = nc.create_variable("quality", ("frame", "drum"), data=quality)
        q.attrs["long_name"] = "quality of θ"
        q.attrs["flag_values"] = np.array(list(QUALITY_CODES.values()), dtype=np.uint8)
        q.attrs["flag_meanings"] = " ".join(QUALITY_CODES)
        if run.simulated:
            truth = stack(
                lambda av: (
                    av.theta_true_deg
                    if av.theta_true_deg is not None
                    else np.full((av.n_frames, nd), np.nan)
                ),
                np.float64,
                nd,
            )
            v = nc.create_variable("theta_true_deg", ("frame", "drum"), data=truth)
            v.attrs.update({"units": "deg", "long_name": "true θ of the simulated pile"})
    return int(time_s.shape[0])


def run(run_path: str, csv_target: str | None, netcdf_target: str | None, only: int | None,
        out: TextIO) -> int:  # fmt: skip
    """``labctl export``: CSV to stdout when no target is given."""
    from labctl.store import open_run

    if csv_target is None and netcdf_target is None:
        csv_target = "-"
    with open_run(run_path) as r:
        if netcdf_target is not None:
            target = Path(netcdf_target)
            try:
                n = write_netcdf(r, target, only)
            except OSError as exc:
                raise UserError(f"{target}: cannot write: {exc.strerror or exc}") from None
            print(f"{target}: {n} frames", file=sys.stderr if csv_target == "-" else out)
        if csv_target == "-":
            write_csv(r, out, only)
        elif csv_target is not None:
            try:
                with Path(csv_target).open("w", encoding="utf-8", newline="") as f:
                    n = write_csv(r, f, only)
            except OSError as exc:
                raise UserError(f"{csv_target}: cannot write: {exc.strerror or exc}") from None
            print(f"{csv_target}: {n} frames", file=out)
    return 0
