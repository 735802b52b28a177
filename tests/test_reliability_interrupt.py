"""SIGINT and SIGTERM during stir, sediment, tilt and record, against the emulated C-867.

The runs use the shipped lab ``sim-c867``: the real C-867 driver (pipython) talks GCS over a
pty to the C-867 emulator, which the run starts itself on the simulated world's axis; the
emulator's line log (every line received and sent, with ``time.monotonic()`` wall times)
lands in the run's side folder. ``time.monotonic`` is the system-wide monotonic clock, so
the test can compare the moment it sent the signal with the moment the halt reached the
controller. Each targeted step is made long in wall time with ``--set`` (the others short)
at ``--time-scale 50``; the signal comes while the step is under way.

Each case proves: the halt (``HLT``, ``STP`` or ``#24``) arrived within 100 ms of the signal,
and no motion command after it; during stir and tilt the axis was still moving when it
came; the run file says ``"aborted"`` with the signal and the step; every frame the run
acknowledged is in it; the exit code is 130 (SIGINT) or 143 (SIGTERM); stderr is one calm
line without a traceback.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-4.40um.toml")
"""The heaviest beads: a flat pile after 29 s of sedimentation."""
TIME_SCALE = 50.0
HALT_WITHIN_S = 0.100
HALT_COMMANDS = ("HLT", "STP", "#24")
MOTION_COMMANDS = ("MOV", "MVR", "FRF", "VEL", "SVO")

SHORT = {
    "stir.turns": "1",
    "stir.speed_deg_s": "720",
    "sediment.duration_s": "40",
    "tilt.speed_deg_s": "720",
    "record.frames": "10",
    "record.duration_s": "200",
}
"""Steps that are not the target: over in a blink of wall time."""
LONG: dict[str, tuple[dict[str, str], float]] = {
    "stir": ({"stir.turns": "10", "stir.speed_deg_s": "30"}, 0.5),  # 120 s → 2.4 s wall
    "sediment": ({"sediment.duration_s": "150"}, 0.5),  # 3 s wall
    "tilt": ({"tilt.speed_deg_s": "0.2"}, 0.4),  # 75 s → 1.5 s wall
    "record": ({"record.frames": "20", "record.duration_s": "1000"}, 0.8),  # ~20 s wall
}
"""The targeted step's settings, and how long (wall s) after its start the signal comes."""


def interrupted_run(tmp_path: Path, step: str, sig: signal.Signals) -> dict[str, Any]:
    """Run ``labctl run`` on the emulated C-867, signal it during ``step``; what happened."""
    settings, delay_s = LONG[step]
    overrides: list[str] = []
    for key, value in {**SHORT, **settings}.items():
        overrides += ["--set", f"{key}={value}"]
    command = [sys.executable, "-m", "labctl", "run", PROTOCOL, "--lab", "sim-c867"]
    command += ["--time-scale", str(TIME_SCALE), "--out", str(tmp_path), *overrides]
    proc = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    assert proc.stdout is not None
    seen: list[str] = []
    try:
        for line in proc.stdout:
            seen.append(line)
            if line.startswith(f"[1] {step}"):
                break
        else:
            raise AssertionError(f"the run never reached {step}: {''.join(seen)}")
        time.sleep(delay_s)
        signalled_at = time.monotonic()
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    (path,) = tmp_path.glob("*.h5")
    log_path = tmp_path / path.stem / "c867-emulator.jsonl"
    log = [json.loads(line) for line in log_path.read_text().splitlines()]
    return {
        "code": proc.returncode,
        "stdout": "".join(seen) + stdout,
        "stderr": stderr,
        "path": path,
        "log": log,
        "signalled_at": signalled_at,
    }


def mnemonic(entry: dict[str, Any]) -> str:
    return str(entry["text"]).split()[0] if str(entry["text"]).split() else ""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("step", ["stir", "sediment", "tilt", "record"])
def test_interrupt_halts_the_stage_at_once_and_aborts_cleanly(
    tmp_path: Path, step: str, sig: signal.Signals
) -> None:
    got = interrupted_run(tmp_path, step, sig)
    name = sig.name

    # The halt reached the controller within 100 ms, and nothing moved the axis afterwards.
    log = got["log"]
    rx = [e for e in log if e["dir"] == "rx"]
    assert "*IDN?" in [e["text"] for e in rx]  # the log covers the whole run
    halts = [i for i, e in enumerate(rx) if mnemonic(e) in HALT_COMMANDS]
    assert halts, "no halt reached the controller"
    first = halts[0]
    latency_s = rx[first]["wall_s"] - got["signalled_at"]
    assert 0.0 <= latency_s <= HALT_WITHIN_S, f"halt {latency_s * 1000:.1f} ms after {name}"
    assert not [e["text"] for e in rx[first:] if mnemonic(e) in MOTION_COMMANDS]
    if step in ("stir", "tilt"):
        # The axis was on its way: the last on-target poll before the halt read 0.
        before = log[: log.index(rx[first])]
        answers = [
            before[i + 1]["text"]
            for i, e in enumerate(before[:-1])
            if e["dir"] == "rx" and mnemonic(e) == "ONT?" and before[i + 1]["dir"] == "tx"
        ]
        assert answers and answers[-1] == "1=0", answers[-3:]

    # Exit code, one calm line.
    assert got["code"] == (130 if sig == signal.SIGINT else 143)
    lines = got["stderr"].strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in got["stderr"], got["stderr"]
    assert f"aborted: interrupted by {name} during {step}; stage halted" in lines[0]

    # The run file: aborted with the step named, every acknowledged frame kept.
    progress_path = got["path"].with_name(got["path"].stem) / "progress.json"
    acknowledged = json.loads(progress_path.read_text())["frames"] if progress_path.exists() else 0
    with open_run(got["path"]) as run:
        assert run.status == "aborted"
        assert run.reason == f"interrupted by {name} during {step}"
        assert run.events[-1].step == "end" and "stage stop sent" in run.events[-1].message
        assert run.n_frames >= acknowledged
        report = run.verify()
        assert report.ok, report
        if step == "record":
            assert acknowledged >= 1 and run.n_frames < 20
        else:
            assert run.n_frames == 0
