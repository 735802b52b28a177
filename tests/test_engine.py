"""The engine on its own: step order, schedule, early stop, series, halting on errors.

The devices here are small in-memory fakes with exact bookkeeping, so every assertion is
about the engine; the whole simulated rig is exercised in tests/test_run.py.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.camera import Camera, CameraIdentity, CameraSettings, Frame
from drivers.errors import CameraBusyError, CameraError
from drivers.stage import Stage, StageIdentity, StageLimits
from labctl.clock import VirtualClock
from labctl.engine import Calibration, DrumReading, Engine, EngineOptions
from labctl.protocol import Record, load_protocol
from labctl.quality import Quality
from labctl.report import QuietReporter

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "protocols" / "silica-2.68um.toml"


class FakeStage(Stage):
    """Moves take their trapezoid time on the clock; everything is logged."""

    def __init__(self, clock: VirtualClock) -> None:
        super().__init__(StageLimits(), clock)
        self.log: list[tuple[float, str, float]] = []
        self.arrivals: list[float] = []  # clock time each move comes to rest
        self._pos = 0.0
        self._target = 0.0
        self._arrive = 0.0
        self._servo = False
        self._ref = False

    def connect(self) -> None:
        self.log.append((self.clock.now_s(), "connect", 0.0))

    def close(self) -> None:
        self.log.append((self.clock.now_s(), "close", 0.0))

    def identity(self) -> StageIdentity:
        return StageIdentity(backend="fake", model="fake")

    def set_servo(self, on: bool) -> None:
        self._servo = on

    def servo_on(self) -> bool:
        return self._servo

    def reference(self, timeout_s: float = 60.0) -> None:
        self.log.append((self.clock.now_s(), "reference", 0.0))
        self._ref = True

    def is_referenced(self) -> bool:
        return self._ref

    def position_deg(self) -> float:
        return self._target if self.clock.now_s() >= self._arrive else self._pos

    def target_deg(self) -> float:
        return self._target

    def is_moving(self) -> bool:
        return self.clock.now_s() < self._arrive

    def on_target(self) -> bool:
        return not self.is_moving()

    def stop(self) -> None:
        self.log.append((self.clock.now_s(), "stop", self.position_deg()))
        self._arrive = self.clock.now_s()
        self._target = self._pos

    def _start_move(self, target_deg: float, speed_deg_s: float) -> None:
        assert self._servo and self._ref
        self._pos = self.position_deg()
        self._target = target_deg
        self._arrive = self.clock.now_s() + self.motion.move_duration_s(
            target_deg - self._pos, speed_deg_s
        )
        self.log.append((self.clock.now_s(), "move", target_deg))
        self.arrivals.append(self._arrive)


class FakeCamera(Camera):
    """Frames carry the stage angle; optional scripted failures by capture number."""

    def __init__(self, clock: VirtualClock, stage: FakeStage, fail_at: set[int] | None = None):
        self.clock = clock
        self.stage = stage
        self.n = 0
        self.fail_at = fail_at or set()
        self.times: list[float] = []

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def identity(self) -> CameraIdentity:
        return CameraIdentity(backend="fake", model="fake")

    def configure(self, settings: CameraSettings) -> CameraSettings:
        self.settings = settings
        return settings

    def capture(self) -> Frame:
        self.n += 1
        if self.n in self.fail_at:
            raise CameraBusyError("busy", code=-110)
        t = self.clock.now_s()
        self.times.append(t)
        return Frame(
            raw=b"x",
            time_s=t,
            seq=self.n,
            pixels=np.zeros((2, 2), np.uint8),
            stage_angle_deg=self.stage.position_deg(),
        )


class FakeMeter:
    """θ is the tilt (stage angle less the calibrated base) divided by 1 + t/1000 s, t the
    frame's clock time, s; drums are 3."""

    n_drums = 3

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.base = 0.0
        self.t0 = 0.0
        self.calibrations = 0

    def calibrate(self, frame: Frame, stage_angle_deg: float) -> Calibration:
        self.calibrations += 1
        self.base = stage_angle_deg
        return Calibration(centers_px=np.zeros((3, 2)), radii_px=np.ones(3), roll_deg=np.zeros(3))

    def count_piles(self, frame: Frame) -> int:
        # The fake sample settles 120 s after the last stir.
        return 3 if frame.time_s - self.stir_done_s >= 120.0 else 0

    stir_done_s = 0.0

    def measure(self, frame: Frame, stage_angle_deg: float) -> DrumReading:
        tilt = stage_angle_deg - self.base
        th = np.full(3, tilt / (1 + frame.time_s / 1000.0))
        return DrumReading(th, np.full(3, 0.01), (Quality.OK,) * 3)


class ListRecorder:
    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.records: list[dict[str, Any]] = []

    def begin_avalanche(
        self, theta_start_deg: float, start_time_utc: dt.datetime, calibration: Calibration
    ) -> None:
        self.calls.append(("begin", theta_start_deg))

    def record(self, **kw: Any) -> None:
        self.records.append(kw)

    def log_stage(self, time_s: float, position_deg: float) -> None:
        self.calls.append(("stage", position_deg))

    def event(self, time_s: float, step: str, message: str) -> None:
        self.calls.append(("event", f"{step}: {message}"))

    def end_avalanche(self) -> None:
        self.calls.append(("end", None))


class StepLog(QuietReporter):
    def __init__(self) -> None:
        self.steps: list[tuple[int | None, str]] = []

    def step(self, avalanche: int | None, name: str, duration_s: float, detail: str) -> None:
        self.steps.append((avalanche, name))


def make(overrides: list[str], fail_at: set[int] | None = None) -> tuple[Any, ...]:
    loaded = load_protocol(PROTOCOL, overrides)
    clock = VirtualClock()
    stage = FakeStage(clock)
    camera = FakeCamera(clock, stage, fail_at)
    meter = FakeMeter(clock)
    rec = ListRecorder()
    rep = StepLog()
    eng = Engine(loaded, stage, camera, clock, meter, rec, rep, EngineOptions(queue_size=4))
    return eng, loaded, clock, stage, camera, meter, rec, rep


def expected_log_schedule_s(r: Record) -> list[float]:
    """Capture times of a log schedule: geometric from ``first_s`` to ``duration_s``, each
    pushed to ``min_interval_s`` after the one before where it would come sooner."""
    assert r.schedule == "log"
    ratio = (r.duration_s / r.first_s) ** (1 / (r.frames - 1))
    times: list[float] = []
    for i in range(r.frames):
        t = r.first_s * ratio**i
        gap = r.min_interval_s or 0.0
        times.append(max(t, times[-1] + gap) if times else t)
    return times


def test_step_order_and_schedule() -> None:
    eng, loaded, _clock, stage, camera, _meter, rec, rep = make(
        ["record.frames=40", "record.schedule=log", "record.min_interval_s=0.5"]
    )
    out = eng.run()
    assert out.status == "completed" and out.frames == 40
    assert rep.steps == [
        (None, "connect"),
        (1, "stir"),
        (1, "sediment"),
        (1, "zero"),
        (1, "tilt"),
        (1, "record"),
        (None, "finish"),
    ]
    # Captures at the scheduled times after the tilt ended (zero frame first), the schedule
    # worked out here from the protocol's numbers.
    want = expected_log_schedule_s(loaded.protocol.record)
    assert want[0] == 0.2 and want[-1] == pytest.approx(172_800.0)  # 0.2 s … 48 h
    assert [r["time_s"] for r in rec.records] == pytest.approx(want, abs=1e-9)
    # t = 0 is when the tilt came to rest, seen by one on-target poll (10 ms) at most.
    tilt_end = np.asarray(camera.times[1:]) - np.asarray(want)
    assert np.ptp(tilt_end) < 1e-6
    assert stage.arrivals[1] <= tilt_end[0] <= stage.arrivals[1] + 0.0101
    # Stir by 3 turns, tilt to +15° relative to the stirred base, then back to 0.
    moves = [t for (_, kind, t) in stage.log if kind == "move"]
    assert moves == [1080.0, 1095.0, 0.0]
    # The sediment wait lasted the protocol's duration.
    assert tilt_end[0] > loaded.protocol.sediment.duration_s


def test_series_of_theta_start_stirs_again() -> None:
    eng, _, _, stage, _, meter, rec, rep = make(
        ["tilt.theta_start_deg=[10, -12, 20]", "record.frames=5", "record.duration_s=100"]
    )
    eng.run()
    assert [name for _, name in rep.steps].count("stir") == 3
    assert [c[1] for c in rec.calls if c[0] == "begin"] == [10, -12, 20]
    moves = [t for (_, kind, t) in stage.log if kind == "move"]
    # +3 turns, tilt; back to base, −3 turns, tilt; back, +3 turns, tilt; finish.
    assert moves == [1080, 1090, 1080, 0, -12, 0, 1080, 1100, 0]
    assert meter.calibrations == 3
    assert len(rec.records) == 15


def test_early_stop_below_threshold() -> None:
    # θ = 15/(1 + t/1000 s) drops below 5° after 2000 s of a 100 000 s record.
    eng, _, _clock, _, _camera, _, rec, _ = make(
        ["record.stop_below_deg=5", "record.frames=200", "record.duration_s=100000"]
    )
    eng.run()
    assert 0 < len(rec.records) < 200
    last = rec.records[-1]
    assert np.all(np.abs(last["reading"].theta_deg) < 5.0)
    assert any("early stop" in str(c[1]) for c in rec.calls if c[0] == "event")


def test_capture_failure_leaves_a_gap_and_goes_on() -> None:
    eng, _, _, _, _camera, _, rec, _ = make(["record.frames=10"], fail_at={4})
    eng.run()
    assert len(rec.records) == 9
    assert any("failed, gap recorded" in str(c[1]) for c in rec.calls)


def test_persistent_camera_failure_halts_the_stage() -> None:
    eng, _, _, stage, _, _, _rec, _ = make(["record.frames=10"], fail_at=set(range(3, 100)))
    with pytest.raises(CameraError):
        eng.run()
    assert stage.log[-1][1] == "stop"
    assert eng.stop_sent


def test_worker_error_propagates_and_halts() -> None:
    eng, _, _, stage, _, meter, _, _ = make(["record.frames=10"])

    def broken(frame: Frame, stage_angle_deg: float) -> DrumReading:
        raise RuntimeError("estimator crashed")

    meter.measure = broken  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="estimator crashed"):
        eng.run()
    assert stage.log[-1][1] == "stop"


def test_sediment_watch_reports_when_the_pile_formed() -> None:
    eng, *_, rec, _ = make(
        [
            "sediment.watch=true",
            "sediment.watch_interval_s=10",
            "record.frames=5",
            "record.duration_s=100",
        ]
    )
    eng.run()
    formed = [c[1] for c in rec.calls if c[0] == "event" and "pile formed" in str(c[1])]
    assert len(formed) == 1
    # The wait starts when the stir ends (~1.7 s on the clock) and looks every 10 s: the
    # look 120 s into the wait is the first at which the fake sample (settled at 120 s on the
    # clock) shows every pile.
    assert "after 120.0 s" in formed[0]


def sleepy_camera_run(keep_awake_s: float) -> tuple[Any, Any]:
    """A 20 000 s record on a simulated D7100 that falls asleep after 10 min idle."""
    from simulators.kinematics import AxisKinematics
    from simulators.render import RenderConfig, Renderer
    from simulators.sim_camera import SimCamera
    from simulators.world import SampleConfig, World

    loaded = load_protocol(PROTOCOL, ["record.frames=12", "record.duration_s=20000"])
    clock = VirtualClock()
    stage = FakeStage(clock)
    world = World(SampleConfig(), AxisKinematics(clock), clock, seed=1)
    camera = SimCamera(Renderer(world, RenderConfig(scale=0.05)), clock, auto_off_s=600.0)
    rec = ListRecorder()
    options = EngineOptions(queue_size=4, keep_awake_s=keep_awake_s)
    eng = Engine(loaded, stage, camera, clock, FakeMeter(clock), rec, StepLog(), options)
    eng.run()
    return camera, rec


def test_the_camera_is_kept_awake_through_long_gaps() -> None:
    camera, rec = sleepy_camera_run(keep_awake_s=60.0)
    events = [str(c[1]) for c in rec.calls if c[0] == "event"]
    assert len(rec.records) == 12
    assert not [e for e in events if "gap recorded" in e]
    assert camera.counter.count("asleep") == 0
    awake = [e for e in events if "camera kept awake" in e]
    assert awake and all("batterylevel 100%" in e for e in awake)
    # Sediment (300 s) and the record's later gaps: about one read a minute of idleness.
    reads = camera.counter.count("keep_awake")
    assert 300 < reads < 20300 / 60
    # Without the reads the body falls asleep: gaps, a reconnect, frames lost.
    camera, rec = sleepy_camera_run(keep_awake_s=1e9)
    events = [str(c[1]) for c in rec.calls if c[0] == "event"]
    assert camera.counter.count("asleep") > 0
    assert [e for e in events if "asleep after" in e and "gap recorded" in e]
    assert len(rec.records) < 12
