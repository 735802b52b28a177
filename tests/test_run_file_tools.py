"""The run file in the scientist's tools: xarray (named dimensions), export to CSV and
NetCDF (committed rows only, also from a crash-left file), silx and h5web hints, frame
thumbnails, NXinstrument/NXsample, and the NeXus validator's verdict."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from labctl.cli import main
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 6
SHORT = ["--set", f"record.frames={N_FRAMES}", "--set", "record.duration_s=600"]
GROUPS = ("theta", "theta_map", "simulation", "stage", "frames")


def run_cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


@pytest.fixture(scope="module")
def run_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    code, text = run_cli("run", "silica-2.68um", "--sim", "--out", str(out), *SHORT)
    assert code == 0, text
    (path,) = out.glob("*.h5")
    return path


def test_xarray_sees_named_dimensions_and_coordinates(run_file: Path) -> None:
    import xarray as xr

    with open_run(run_file) as run:
        (av,) = run.avalanches
        theta, truth = np.array(av.theta_deg), np.array(av.theta_true_deg)
    for group in GROUPS:
        with xr.open_dataset(run_file, group=f"avalanche_01/{group}", engine="h5netcdf") as ds:
            assert not [d for d in ds.dims if str(d).startswith("phony")], (group, ds.dims)
    with xr.open_dataset(run_file, group="avalanche_01/theta", engine="h5netcdf") as ds:
        assert dict(ds.sizes) == {"time_s": N_FRAMES, "drum": 12}
        assert {"time_s", "drum"} <= set(ds.coords)
        assert ds["theta_deg"].dims == ("time_s", "drum")
        assert ds["drum_03"].dims == ("time_s",)
        assert ds["quality"].dims == ("time_s", "drum")
        np.testing.assert_array_equal(ds["theta_deg"].values, theta)
        np.testing.assert_array_equal(ds["drum"].values, np.arange(1, 13))
        assert ds["time_s"].attrs["units"] == "s"
    with xr.open_dataset(run_file, group="avalanche_01/theta_map", engine="h5netcdf") as ds:
        assert ds["theta_deg"].dims == ("time_s", "drum")
        # Selection by coordinate value works like in any labelled dataset.
        assert float(ds["theta_deg"].sel(drum=5).isel(time_s=-1)) == theta[-1, 4]
    with xr.open_dataset(run_file, group="avalanche_01/simulation", engine="h5netcdf") as ds:
        np.testing.assert_array_equal(ds["theta_true_deg"].values, truth)


def test_export_csv_one_row_per_frame_with_truth(run_file: Path) -> None:
    code, text = run_cli("export", str(run_file))
    assert code == 0
    rows = list(csv.reader(io.StringIO(text)))
    header, body = rows[0], rows[1:]
    assert header[:6] == ["avalanche", "frame", "time_s", "theta_deg_01", "sigma_deg_01",
                          "quality_01"]  # fmt: skip
    assert header[6] == "theta_true_deg_01" and header[-1] == "theta_true_deg_12"
    assert len(header) == 3 + 4 * 12
    assert len(body) == N_FRAMES
    with open_run(run_file) as run:
        (av,) = run.avalanches
        col = header.index("theta_deg_07")
        for i, row in enumerate(body):
            assert row[:2] == ["1", str(i)]
            assert float(row[2]) == av.time_s[i]
            value = row[col]
            assert (value == "" and np.isnan(av.theta_deg[i, 6])) or float(value) == av.theta_deg[
                i, 6
            ]
            assert row[header.index("quality_07")] in {"ok", "poor_fit", "suspension",
                                                       "out_of_frame", "missing"}  # fmt: skip
            assert float(row[header.index("theta_true_deg_07")]) == av.theta_true_deg[i, 6]


def test_export_netcdf_reads_back_in_xarray(run_file: Path, tmp_path: Path) -> None:
    import xarray as xr

    target = tmp_path / "run.nc"
    code, text = run_cli("export", str(run_file), "--netcdf", str(target), "--avalanche", "1")
    assert code == 0 and f"{target}: {N_FRAMES} frames" in text
    with xr.open_dataset(target, engine="h5netcdf") as ds, open_run(run_file) as run:
        (av,) = run.avalanches
        assert dict(ds.sizes) == {"frame": N_FRAMES, "drum": 12}
        np.testing.assert_array_equal(ds["theta_deg"].values, av.theta_deg)
        np.testing.assert_array_equal(ds["time_s"].values, av.time_s)
        np.testing.assert_array_equal(ds["quality"].values, av.quality)
        assert ds["quality"].attrs["flag_meanings"].split()[0] == "ok"
        assert ds.attrs["run_id"] == run.run_id
        by_time = ds.swap_dims(frame="time_s")
        assert by_time["theta_deg"].dims == ("time_s", "drum")


def test_export_of_an_unknown_avalanche_is_one_line(
    run_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _ = run_cli("export", str(run_file), "--avalanche", "3")
    err = capsys.readouterr().err.strip()
    assert code == 1 and err == f"{run_file}: no avalanche 3 (avalanches: 1)"


_KILLED_WRITER = textwrap.dedent(
    """
    import datetime as dt, os, sys
    import numpy as np
    from labctl.store import RunWriter
    w = RunWriter("crashed", sys.argv[1], "[batch]\\nname = 'x'\\n", {"seed": 3}, 2)
    w.begin_avalanche(15.0, dt.datetime.now(dt.UTC), np.ones((2, 3)), 0.0)
    for i in range(3):
        w.record(0.5 + i, b"not a jpeg", [10.0 - i, 11.0], [0.1, 0.1], [0, 0],
                 theta_true_deg=[10.0, 11.0])
    os._exit(0)  # like a kill: nothing is closed
    """
)


def test_export_of_a_crash_left_file_gives_exactly_the_committed_rows(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(
        [sys.executable, "-c", _KILLED_WRITER, str(tmp_path)], check=True, env=env, timeout=60
    )
    path = tmp_path / "crashed.h5"
    # A torn fourth record: rows grown on disk, the committed-row counter not advanced.
    with h5py.File(path, "r+") as f:
        th = f["avalanche_01/theta"]
        for name in ("time_s", "theta_deg", "sigma_deg"):
            th[name].resize(4, axis=0)
        th["theta_deg"][3] = [99.0, 99.0]
        th["time_s"][3] = 3.5
    code, text = run_cli("export", str(path))
    assert code == 0
    rows = list(csv.reader(io.StringIO(text)))[1:]
    assert [r[1] for r in rows] == ["0", "1", "2"]
    assert [float(r[3]) for r in rows] == [10.0, 9.0, 8.0]
    with open_run(path) as run:
        assert run.status == "running"  # the writer never closed it


def test_silx_and_h5web_get_a_log_time_axis(run_file: Path) -> None:
    import silx.io.nxdata as nxdata

    with h5py.File(run_file, "r") as f:
        for group, scales in (("theta", ["log"]), ("theta_map", ["log", "linear"])):
            style = json.loads(f[f"avalanche_01/{group}"].attrs["SILX_style"])
            assert style["axes_scale_types"] == scales  # silx's key
            assert style["axes_scale_type"] == scales  # h5web's key
            assert style["signal_scale_type"] == "linear"
        default = nxdata.get_default(f)
        assert default is not None and default.group.name == "/avalanche_01/theta"
        assert default.is_curve and len(default.auxiliary_signals_names) == 11
        assert default.plot_style.axes_scale_types == ("log",)
        heat = nxdata.NXdata(f["avalanche_01/theta_map"])
        assert heat.is_image and heat.plot_style.axes_scale_types == ("log", "linear")


def test_frames_have_grey_thumbnails_viewers_show_as_images(run_file: Path) -> None:
    import silx.io.nxdata as nxdata
    from PIL import Image

    with h5py.File(run_file, "r") as f:
        data = f["avalanche_01/preview/data"]
        assert data.shape == (N_FRAMES, 64, 96) and data.dtype == np.uint8
        assert data.attrs["CLASS"] == b"IMAGE"
        assert data.attrs["IMAGE_SUBCLASS"] == b"IMAGE_GRAYSCALE"
        assert data.attrs["interpretation"] == "image"
        preview = nxdata.NXdata(f["avalanche_01/preview"])
        assert preview.is_valid and preview.signal_is_3d
        frame = bytes(f["avalanche_01/frames/data"][2])
        thumb = data[2]
    # The thumbnail is the frame, small: compare with the frame shrunk independently.
    with Image.open(io.BytesIO(frame)) as img:
        full = np.asarray(img.convert("L").resize((96, 64), Image.Resampling.BOX), dtype=float)
    rows = np.flatnonzero(thumb.max(axis=1) > 0)  # letterbox bands are black
    assert rows.size >= 60
    diff = np.abs(thumb[rows].astype(float) - full[rows]).mean()
    assert diff < 12, diff


def test_instrument_and_sample_groups(run_file: Path) -> None:
    with h5py.File(run_file, "r") as f, open_run(run_file) as run:
        inst = f["avalanche_01/instrument"]
        assert inst.attrs["NX_class"] == "NXinstrument"
        stage, camera = inst["stage"], inst["camera"]
        assert stage.attrs["NX_class"] == "NXpositioner"
        assert camera.attrs["NX_class"] == "NXdetector"
        assert stage["fabrication"].attrs["NX_class"] == "NXfabrication"
        assert stage["fabrication/model"][()].decode() == run.stage_identity["model"]
        assert camera["fabrication/model"][()].decode() == run.camera_identity["model"]
        identity = {k: v for k, v in camera["identity"].attrs.items() if k != "NX_class"}
        assert identity == run.camera_identity
        assert stage["soft_limit_max"][()] > stage["soft_limit_min"][()]
        np.testing.assert_array_equal(stage["value"][()], f["avalanche_01/stage/position_deg"])
        sample = f["avalanche_01/sample"]
        assert sample.attrs["NX_class"] == "NXsample"
        assert sample["name"][()].decode() == "silica-2.68um"
        assert sample["temperature"][()] == 298.15 and sample["temperature"].attrs["units"] == "K"
        assert sample["bead_diameter"][()] == 2.68


EXPECTED_ERRORS = {"NXcollection is an invalid class in NXroot"}
"""What the validator still reports as errors (README, "Run files"): ``/events``."""


def test_nexus_validator_reports_only_the_known_remarks(run_file: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-c", "from nexusformat.scripts.nxcheck import main; main()",
         str(run_file)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    text = re.sub(r"\x1b\[[0-9;]*m", "", done.stdout + done.stderr)
    errors = int(re.search(r"Total number of errors: (\d+)", text).group(1))  # type: ignore[union-attr]
    lines = [ln.strip() for ln in text.splitlines()]
    found = {ln for ln in lines if "invalid" in ln or "no NeXus base class" in ln}
    assert found <= EXPECTED_ERRORS, found
    assert errors == 1
    where = [lines[i - 1] for i, ln in enumerate(lines) if ln in EXPECTED_ERRORS]
    assert where == ["NXcollection: /events"]
