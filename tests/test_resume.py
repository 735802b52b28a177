"""labctl resume: a killed, recovered simulated run goes on into the same file.

The record continues on the original time axis with every planned frame, nothing moves
before it continues, the θ still agrees with the simulated truth, and a stage that does not
stand where the file left it is refused before the file is touched.
"""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from labctl import resume as resume_mod
from labctl.cli import main
from labctl.errors import UserError
from labctl.lab import load_lab
from labctl.plan import RigTiming, make_plan
from labctl.progress import read_progress
from labctl.protocol import validate_data
from labctl.report import QuietReporter
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-2.68um.toml")
FRAMES = 40


def killed_run(out: Path, after_frames: int) -> Path:
    """A simulated run SIGKILLed once ``after_frames`` frames are recorded, recovered."""
    out.mkdir(parents=True)
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", PROTOCOL, "--sim", "--out", str(out),
         "--set", f"record.frames={FRAMES}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            sides = [p for p in out.iterdir() if p.is_dir()]
            progress = read_progress(sides[0]) if sides else None
            if progress is not None and progress["frames"] >= after_frames:
                break
            assert proc.poll() is None, "the run ended before it was killed"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    (run_file,) = out.glob("*.h5")
    assert main(["recover", str(run_file)], out=io.StringIO()) == 0
    return run_file


def planned_record_times(protocol_text: str) -> np.ndarray:
    """When the plan of the simulated lab takes the record's frames, s after the tilt."""
    import tomllib

    p, problems = validate_data("protocol", tomllib.loads(protocol_text))
    assert p is not None, problems
    plan = make_plan(p, RigTiming.for_lab(load_lab("sim").lab), 1)
    return np.asarray(plan.record_frame_times_s)


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return killed_run(tmp_path_factory.mktemp("killed") / "runs", 12)


def test_resume_finishes_the_record_into_the_same_file(interrupted: Path, tmp_path: Path) -> None:
    run_file = tmp_path / interrupted.name
    subprocess.run(["cp", "-a", str(interrupted), str(interrupted.with_suffix("")), str(tmp_path)],
                   check=True)  # fmt: skip
    with open_run(run_file) as before:
        kept = before.avalanches[0].n_frames
        kept_theta = before.avalanches[0].theta_deg.copy()
        kept_frames = [before.avalanches[0].frame(i) for i in range(kept)]
    assert 0 < kept < FRAMES

    text = io.StringIO()
    assert main(["resume", str(run_file)], out=text) == 0, text.getvalue()
    with open_run(run_file) as run:
        assert run.status == "completed"
        (av,) = run.avalanches
        assert av.n_frames == FRAMES  # the frame count of the plan
        assert np.array_equal(av.theta_deg[:kept], kept_theta, equal_nan=True)
        assert [av.frame(i) for i in range(kept)] == kept_frames
        assert np.all(np.diff(av.time_s) > 0)  # one time axis, from the original tilt
        # The resumed captures keep the run's schedule. A frame the plan placed before the
        # record could go on (the killed run had taken it, but its write died with the
        # process) is taken as soon as the camera allows; every later one at its planned time.
        planned = planned_record_times(run.protocol_text)
        cycle_s = load_lab("sim").lab.camera.capture_cycle_s
        t = av.time_s
        assert t[kept] >= planned[kept] - 1e-6
        expected = [float(t[kept])]
        for i in range(kept + 1, FRAMES):
            expected.append(max(float(planned[i]), expected[-1] + cycle_s))
        assert np.allclose(t[kept:], expected)
        messages = [(e.step, e.message) for e in run.events]
        i_resume = next(i for i, (step, _m) in enumerate(messages) if step == "resume")
        assert "no frame invented" in messages[i_resume][1]
        assert "no reference move, no motion" in messages[i_resume][1]
        moves_after = [s for s, m in messages[i_resume:] if " deg at " in m and " -> " in m]
        assert moves_after == ["finish"]  # the only move after the resume: back to 0
        assert av.theta_true_deg is not None
        err = av.theta_deg - av.theta_true_deg
        good = np.isfinite(err)
        assert good.mean() > 0.95
        assert float(np.sqrt(np.mean(err[good] ** 2))) < 0.15  # as an uninterrupted run
        after = err[kept:][good[kept:]]
        assert float(np.sqrt(np.mean(after**2))) < 0.15  # the resumed part agrees too
        assert run.verify().ok
    assert main(["resume", str(run_file)]) == 1  # a completed run is not continued


def test_a_stage_not_where_the_file_left_it_is_refused_untouched(
    interrupted: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_file = tmp_path / interrupted.name
    subprocess.run(["cp", "-a", str(interrupted), str(interrupted.with_suffix("")), str(tmp_path)],
                   check=True)  # fmt: skip
    journal = (run_file.with_suffix("") / "journal.jsonl").read_bytes()
    real = resume_mod.read_stop_point

    def elsewhere(path: Path) -> resume_mod.StopPoint:
        stop = real(path)
        return replace(stop, position_deg=stop.position_deg + 0.5)

    monkeypatch.setattr(resume_mod, "read_stop_point", elsewhere)
    with pytest.raises(UserError, match=r"more than 0\.01 deg apart"):
        resume_mod.resume(run_file, None, QuietReporter(), io.StringIO())
    with open_run(run_file) as run:
        assert run.status == "interrupted"
    assert (run_file.with_suffix("") / "journal.jsonl").read_bytes() == journal


def test_resume_refuses_a_run_that_is_still_open(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    assert main(["run", PROTOCOL, "--sim", "--out", str(out), "--set", "record.frames=3"]) == 0
    (run_file,) = out.glob("*.h5")
    err = subprocess.run(
        [sys.executable, "-m", "labctl", "resume", str(run_file)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert err.returncode == 1 and "only an interrupted run" in err.stderr
    assert len(err.stderr.strip().splitlines()) == 1
    assert json.loads((run_file.with_suffix("") / "progress.json").read_text())["frames"] == 3


def test_a_run_ended_by_a_device_fault_prints_the_resume_command(tmp_path: Path) -> None:
    from labctl.lab import shipped_path

    lab = tmp_path / "lab.toml"
    lab.write_text(shipped_path("sim").read_text() + "\n[faults.camera]\nbroken_from = 8\n")
    out = tmp_path / "runs"
    done = subprocess.run(
        [sys.executable, "-m", "labctl", "run", PROTOCOL, "--lab", str(lab), "--out", str(out),
         "--set", f"record.frames={FRAMES}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    (run_file,) = out.glob("*.h5")
    assert done.returncode == 1 and "failed: CameraError" in done.stderr
    assert f"labctl resume {run_file} --lab {lab}" in done.stderr
