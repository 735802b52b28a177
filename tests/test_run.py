"""labctl run end to end on the simulated rig: run file, truth, show, interrupts."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from labctl.cli import main
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-2.68um.toml")
SHORT = ["--set", "record.frames=30", "--set", "record.duration_s=20000"]


def run_cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


def only_run_file(out_dir: Path) -> Path:
    (path,) = sorted(out_dir.glob("*.h5"))
    return path


def test_simulated_run_completes_and_agrees_with_truth(tmp_path: Path) -> None:
    code, text = run_cli("run", PROTOCOL, "--out", str(tmp_path), *SHORT)
    assert code == 0, text
    assert text.splitlines()[0].startswith("labctl run: no lab file given: simulated rig")
    path = only_run_file(tmp_path)
    assert text.strip().endswith(str(path))
    with open_run(path) as run:
        assert run.status == "completed"
        assert run.simulated and run.seed == 0
        assert run.stage_identity["model"].startswith("C-867")
        assert run.camera_identity["model"] == "Simulated D7100"
        (av,) = run.avalanches
        assert av.n_frames == 30
        assert av.theta_start_deg == 15.0
        assert av.theta_true_deg is not None
        err = av.theta_deg - av.theta_true_deg
        good = np.isfinite(err)
        assert good.mean() > 0.95  # an occasional poor fit is reported, never a wrong θ
        assert float(np.sqrt(np.mean(err[good] ** 2))) < 0.15
        # Frames are the camera's JPEG bytes.
        assert av.frame(0)[:2] == b"\xff\xd8"
        # The creep brought every pile well below θ_start, none below zero.
        assert np.all(av.theta_deg[-1] < 9.0) and np.all(av.theta_deg[-1] > 0.0)
    code, text = run_cli("show", str(path))
    assert code == 0
    assert "status     completed" in text and "vs truth  RMS" in text
    code, text = run_cli("show", str(path), "--json")
    summary = json.loads(text)
    assert summary["status"] == "completed"
    assert summary["avalanches"][0]["n_frames"] == 30


def test_run_file_has_a_nexus_default_plot(tmp_path: Path) -> None:
    code, _ = run_cli("run", PROTOCOL, "--out", str(tmp_path), *SHORT)
    assert code == 0
    with h5py.File(only_run_file(tmp_path), "r") as f:
        assert f.attrs["NX_class"] == "NXroot"
        entry = f[f.attrs["default"]]
        assert entry.attrs["NX_class"] == "NXentry"
        data = entry[entry.attrs["default"]]
        assert data.attrs["NX_class"] == "NXdata"
        signal_name = data.attrs["signal"]
        axes = list(data.attrs["axes"])
        assert data[signal_name].shape == data[axes[0]].shape
        aux = list(data.attrs["auxiliary_signals"])
        assert len(aux) == 11
        assert "theta_start_deg" in entry.attrs and "start_time" in entry.attrs
        text = f["protocol"][()].decode()
        assert 'name = "silica-2.68um"' in text and "# --set record.frames=30" in text


def test_series_of_avalanches(tmp_path: Path) -> None:
    code, _ = run_cli(
        "run",
        PROTOCOL,
        "--out",
        str(tmp_path),
        "--set",
        "tilt.theta_start_deg=[10, -20]",
        "--set",
        "record.frames=8",
        "--set",
        "record.duration_s=600",
    )
    assert code == 0
    with open_run(only_run_file(tmp_path)) as run:
        assert [a.theta_start_deg for a in run.avalanches] == [10.0, -20.0]
        first, second = run.avalanches
        assert np.all(first.theta_deg[0] > 5) and np.all(second.theta_deg[0] < -5)


def test_ctrl_c_during_record_aborts_cleanly(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", PROTOCOL, "--out", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert proc.stdout is not None
    for line in proc.stdout:  # wait until the record is under way
        if "frame 1/" in line:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "Traceback" not in err
    assert err.strip().count("\n") == 0, err
    assert "aborted: interrupted by SIGINT during record" in err
    with open_run(only_run_file(tmp_path)) as run:
        assert run.status == "aborted"
        assert run.reason == "interrupted by SIGINT during record"
        assert any("stage stop sent" in e.message for e in run.events)
        assert 0 < run.avalanches[0].n_frames < 400


@pytest.mark.parametrize("bad", [["--set", "record.frames=0"], ["--lab", "nowhere"]])
def test_bad_input_is_one_line(tmp_path: Path, bad: list[str]) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "labctl", "run", PROTOCOL, "--out", str(tmp_path), *bad],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 1
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert not list(tmp_path.glob("*.h5"))
