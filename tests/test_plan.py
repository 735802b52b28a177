"""The plan is the run: the steps `labctl plan` prints are the steps the engine executes,
with the durations the simulated rig really takes (within 2 %, every step)."""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_engine import FakeCamera, FakeMeter, FakeStage, ListRecorder, StepLog

from labctl.cli import main
from labctl.clock import VirtualClock
from labctl.engine import Engine, EngineOptions
from labctl.lab import load_lab
from labctl.plan import RigTiming, make_plan, plan_steps, record_frame_times_s
from labctl.protocol import load_protocol, pile_model
from labctl.steps import Finish, MakeReady, Step, Stir, build_steps, remaining_steps
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-2.68um.toml")
SERIES = [
    "--set",
    "tilt.theta_start_deg=[10, -12]",
    "--set",
    "sediment.watch=true",
    "--set",
    "sediment.watch_interval_s=100",
    "--set",
    "record.frames=12",
    "--set",
    "record.duration_s=2000",
]
DONE = re.compile(r"done in ([0-9.]+) s \(planned ([0-9.]+) s\)")


def run_cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


def test_planned_step_durations_match_the_simulated_run(tmp_path: Path) -> None:
    code, text = run_cli("plan", PROTOCOL, "--lab", "sim", "--json", *SERIES)
    assert code == 0, text
    planned = [(s["step"], s["duration_s"]) for s in json.loads(text)["steps"]]
    code, text = run_cli("run", PROTOCOL, "--lab", "sim", "--out", str(tmp_path), *SERIES)
    assert code == 0, text
    (path,) = tmp_path.glob("*.h5")
    with open_run(path) as run:
        logged = [
            (e.step, float(m.group(1)))
            for e in run.events
            if (m := DONE.fullmatch(e.message)) is not None
        ]
    assert [name for name, _ in logged] == [name for name, _ in planned]
    for (name, want), (_, got) in zip(planned, logged, strict=True):
        assert got == pytest.approx(want, rel=0.02, abs=1e-9), name
    # The steps where a plan that ignores the stage's history goes wrong: the second stir
    # first turns back from the first tilt, the finish unwinds what is left.
    by_name = [d for n, d in planned if n == "stir"]
    assert by_name[1] > by_name[0]
    assert planned[-1] == ("finish", pytest.approx(0.16, abs=0.011))


def test_the_finish_unwinds_the_stir_turns() -> None:
    lab = load_lab("sim").lab
    p = load_protocol(PROTOCOL).protocol
    plan = make_plan(p, RigTiming.for_lab(lab), 1)
    finish = plan.steps[-1]
    assert finish.name == "finish"
    # 3 turns + 15° = 1095° back at the default 90°/s (ramps of 5000°/s² included).
    assert finish.duration_s == pytest.approx(1095 / 90 + 90 / 5000, abs=0.011)


def test_captures_wait_for_the_camera() -> None:
    # Scheduled every 0.5 s, a 1.5 s camera takes them back to back, then catches up.
    got = record_frame_times_s([0.2, 0.7, 1.2, 1.7, 10.0], 1.5)
    assert got == pytest.approx((0.2, 1.7, 3.2, 4.7, 10.0))


def fake_engine(steps: Sequence[Step]) -> tuple[Engine, FakeStage, StepLog]:
    loaded = load_protocol(PROTOCOL, ["record.frames=5", "record.duration_s=100"])
    clock = VirtualClock()
    stage = FakeStage(clock)
    plan = make_plan(loaded.protocol, RigTiming(stage.motion, 0.0, 0.0), 1, steps=steps)
    rep = StepLog()
    eng = Engine(
        loaded,
        stage,
        FakeCamera(clock, stage),
        clock,
        FakeMeter(clock),
        ListRecorder(),
        rep,
        EngineOptions(queue_size=4),
        plan=plan,
    )
    return eng, stage, rep


def test_the_engine_executes_the_planned_steps_and_nothing_else() -> None:
    p = load_protocol(PROTOCOL, ["tilt.theta_start_deg=[10, 20]"]).protocol
    steps = build_steps(p)
    eng, _, rep = fake_engine(steps)
    eng.run()
    assert [name for _, name in rep.steps] == [s.name for s in steps]
    assert [a for a, _ in rep.steps] == [s.avalanche for s in steps]


def test_the_remaining_steps_resume_at_an_avalanche() -> None:
    p = load_protocol(PROTOCOL, ["tilt.theta_start_deg=[10, 20]"]).protocol
    steps = build_steps(p)
    second = next(i for i, s in enumerate(steps) if isinstance(s, Stir) and s.avalanche == 2)
    rest = remaining_steps(steps, second)
    assert isinstance(rest[0], MakeReady) and isinstance(rest[-1], Finish)
    eng, stage, rep = fake_engine(rest)
    eng.run()
    assert rep.steps[1:] == [(2, n) for n in ("stir", "sediment", "zero", "tilt", "record")] + [
        (None, "finish")
    ]
    # From the origin the second avalanche goes to its base (3 turns) and stirs back by
    # 3 turns (the direction alternates), tilts to 20°, then the finish goes to 0.
    moves = [t for (_, kind, t) in stage.log if kind == "move"]
    assert moves == [1080.0, 0.0, 20.0, 0.0]
    planned = plan_steps(rest, RigTiming(stage.motion, 0.0, 0.0))
    assert planned[1].duration_s > 2 * stage.motion.move_duration_s(1080.0, 720.0)
    with pytest.raises(ValueError, match="does not begin an avalanche"):
        remaining_steps(steps, second + 1)


def rig_plan(*overrides: str) -> dict[str, Any]:
    sets = [a for o in overrides for a in ("--set", o)]
    code, text = run_cli("plan", PROTOCOL, "--lab", "rig", "--json", *sets)
    assert code == 0, text
    doc: dict[str, Any] = json.loads(text)
    return doc


def record_row(doc: dict[str, Any]) -> dict[str, Any]:
    (row,) = [s for s in doc["steps"] if s["step"] == "record"]
    return row


def test_a_schedule_faster_than_the_camera_is_planned_as_the_camera_takes_it() -> None:
    before = rig_plan("record.schedule=log", "record.min_interval_s=0.5")  # the old schedule
    row = record_row(before)
    assert row["frame_times_s"][:4] == pytest.approx([0.2, 1.7, 3.2, 4.7])  # not 0.5 s apart
    fast_s = fast_phase_s(15.0)
    assert row["fast_regime_s"] == pytest.approx(fast_s)
    assert row["fast_regime_frames"] == camera_frames_within(fast_s)
    slow = [w for w in before["warnings"] if "closer together than the camera's 1.5 s" in w]
    assert len(slow) == 1 and "record.min_interval_s = 0.5 s" in slow[0]


def test_the_shipped_schedule_is_as_dense_as_the_camera_and_warns_of_the_sample_age() -> None:
    after = rig_plan()
    row = record_row(after)
    times = np.asarray(row["frame_times_s"])
    assert row["fast_regime_frames"] == camera_frames_within(fast_phase_s(15.0))
    assert times.size == 400
    assert np.diff(times).min() >= 1.5 - 1e-9
    assert row["duration_s"] == pytest.approx(48 * 3600 + 1.5)
    (warning,) = after["warnings"]  # 48 h of record, samples live 36 h by default
    assert "past the sample's lifetime of 36 h 0 min (sample.lifetime_s)" in warning
    assert rig_plan("sample.lifetime_s=200000")["warnings"] == []
    code, text = run_cli("plan", PROTOCOL, "--lab", "rig")
    assert code == 0 and "warning: record 1 ends 48 h 5 min after the run starts" in text


def test_too_few_frames_in_the_fast_regime() -> None:
    lifetime = "sample.lifetime_s=200000"
    # A small tilt above θ_c: a short fast regime (θ_c is 8° in water).
    theta = next(th for th in np.arange(8.05, 15.0, 0.05) if 4 < fast_phase_s(th) < 7)
    fast_s = fast_phase_s(theta)
    tilt = f"tilt.theta_start_deg={theta:.2f}"
    late_start = rig_plan(lifetime, tilt, "record.first_s=2.5")
    n = camera_frames_within(fast_s, first_s=2.5)
    assert record_row(late_start)["fast_regime_frames"] == n < 5
    (warning,) = late_start["warnings"]
    assert f"{n} frames in the fast regime" in warning and f"allows {n} at most" in warning
    sparse = rig_plan(lifetime, "record.min_interval_s=30")
    (warning,) = sparse["warnings"]
    best = camera_frames_within(fast_phase_s(15.0))
    assert "2 frames in the fast regime" in warning and f"it would get {best}" in warning
    below = rig_plan(lifetime, "tilt.theta_start_deg=6")  # below θ_c: no fast regime
    assert record_row(below)["fast_regime_s"] == 0
    (warning,) = below["warnings"]  # ... which the physics warning says, not a frame count
    assert warning.startswith("tilt.theta_start_deg: 6° does not exceed θ_c = 8°")


def fast_phase_s(theta_deg: float) -> float:
    """θ_start → θ_c of the shipped batch, s, from the physics module."""
    model = pile_model(load_protocol(PROTOCOL).protocol)
    return model.fast_phase_duration_s(math.radians(theta_deg))


def camera_frames_within(duration_s: float, first_s: float = 0.2, cycle_s: float = 1.5) -> int:
    """Captures a camera of ``cycle_s`` starts in [first_s, duration_s) back to back."""
    return sum(1 for k in range(10_000) if first_s + k * cycle_s < duration_s)


def test_a_record_that_cannot_fit_the_camera_is_a_warning() -> None:
    doc = rig_plan("sample.lifetime_s=1e7", "record.frames=200000")
    (warning,) = doc["warnings"]
    assert "200000 captures at least 1.5 s apart do not fit" in warning
