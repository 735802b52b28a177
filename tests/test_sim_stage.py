"""The simulated M-660 / C-867: controller rules, timing on the clock, scheduled faults."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import pytest
from expected_motion import M660_ACCEL_DEG_S2, rest_to_rest_s
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import (
    MotionError,
    NotReferencedError,
    ServoOffError,
    SoftLimitError,
    SpeedLimitError,
    StageConnectionError,
    StageTimeoutError,
)
from drivers.stage import StageLimits
from labctl.clock import VirtualClock
from simulators.c867_gcs import C867Controller
from simulators.c867_model import C867Config
from simulators.faults import C867Faults, CommandFault, EventCounter, FaultSchedule
from simulators.kinematics import AxisKinematics
from simulators.sim_stage import SimStage

ROOT = Path(__file__).resolve().parents[1]


def _ready(
    faults: C867Faults | None = None, settling_time_s: float = 0.0
) -> tuple[SimStage, VirtualClock]:
    clock = VirtualClock()
    stage = SimStage(
        clock,
        StageLimits(min_deg=-3600, max_deg=3600),
        faults=faults,
        settling_time_s=settling_time_s,
    )
    stage.connect()
    stage.set_servo(True)
    stage.reference()
    return stage, clock


def test_power_up_state_and_refusals() -> None:
    clock = VirtualClock()
    stage = SimStage(clock)
    with pytest.raises(StageConnectionError):
        stage.position_deg()
    stage.connect()
    assert stage.identity().backend == "sim"
    assert not stage.servo_on() and not stage.is_referenced()
    with pytest.raises(ServoOffError) as servo_off:
        stage.move_to(10)
    assert servo_off.value.code == 5
    with pytest.raises(ServoOffError):
        stage.reference()
    stage.set_servo(True)
    with pytest.raises(NotReferencedError) as unreferenced:
        stage.move_to(10)
    assert unreferenced.value.code == 5
    assert stage.position_deg() == 0.0 and clock.now_s() == 0.0
    with pytest.raises(SoftLimitError):
        stage.move_to(1e6)
    with pytest.raises(SpeedLimitError):
        stage.move_to(10, 721)


def test_reference_takes_its_time_and_zeroes() -> None:
    clock = VirtualClock()
    kin = AxisKinematics(clock, position_deg=33.0)
    stage = SimStage(kinematics=kin, reference_duration_s=0.75)
    stage.connect()
    stage.set_servo(True)
    assert stage.position_deg() == 33.0
    stage.reference()
    assert clock.now_s() == pytest.approx(0.75, abs=0.011)
    assert stage.is_referenced() and stage.position_deg() == 0.0
    with pytest.raises(StageTimeoutError):
        stage.reference(timeout_s=0.5)
    assert not stage.is_referenced()  # the timed-out reference was stopped


def test_move_45_deg_at_720_takes_the_trapezoid_time() -> None:
    stage, clock = _ready()
    t0 = clock.now_s()
    stage.move_and_wait(45.0, 720.0)
    expected = 2 * math.sqrt(45 / 5000)  # a triangle: 45° < 720²/5000 = 103.7°
    assert clock.now_s() - t0 == pytest.approx(expected, abs=0.0101)
    assert stage.position_deg() == 45.0 and stage.on_target()
    assert stage.target_deg() == 45.0
    stage.move_by(-15.0, 90.0)
    assert stage.is_moving() and not stage.on_target()
    stage.wait_on_target()
    assert stage.position_deg() == 30.0


@settings(max_examples=40, deadline=None)
@given(
    target=st.floats(-360.0, 360.0),
    speed=st.floats(10.0, 720.0),
)
def test_any_move_ends_on_target_in_predicted_time(target: float, speed: float) -> None:
    stage, clock = _ready(settling_time_s=0.005)
    t0 = clock.now_s()
    stage.move_and_wait(target, speed)
    predicted = rest_to_rest_s(target, speed, M660_ACCEL_DEG_S2) + 0.005  # + settling
    assert stage.position_deg() == pytest.approx(target, abs=1e-9)
    assert predicted - 1e-9 <= clock.now_s() - t0 <= predicted + 0.0101


def test_stop_halts_with_deceleration() -> None:
    stage, clock = _ready()
    stage.move_to(3000.0, 720.0)
    clock.advance_s(1.0)
    x, v = stage.kinematics.state_at(clock.now_s())
    assert v == pytest.approx(720.0)
    stage.stop()
    brake = 720.0**2 / (2 * 5000.0)
    assert stage.target_deg() == pytest.approx(x + brake)
    stage.wait_on_target()
    assert stage.position_deg() == pytest.approx(x + brake)


def test_stop_from_another_thread_ends_the_wait() -> None:
    stage, clock = _ready()
    stage.move_to(3600.0, 10.0)

    def interrupt() -> None:
        while clock.now_s() < 1.0:
            threading.Event().wait(0.001)
        stage.stop()

    t = threading.Thread(target=interrupt)
    t.start()
    stage.wait_on_target()  # would take 360 s of clock time without the stop
    t.join()
    # The stop came at >= 1 s (>= ~10 deg) and the wait ended on the halted target.
    assert 9.0 < stage.position_deg() < 3600.0
    assert stage.position_deg() == stage.target_deg()


def test_servo_off_stops_the_axis_where_it_is() -> None:
    stage, clock = _ready()
    stage.move_to(1000.0, 100.0)
    clock.advance_s(0.5)
    here = stage.position_deg()
    stage.set_servo(False)
    clock.advance_s(1.0)
    assert stage.position_deg() == here and not stage.on_target()


def test_fault_ont_stuck_on_the_second_move() -> None:
    stage, _ = _ready(C867Faults(ont_stuck=(CommandFault("MOV", FaultSchedule.on(2)),)))
    stage.move_and_wait(10.0, 100.0)
    stage.move_to(20.0, 100.0)
    with pytest.raises(StageTimeoutError):
        stage.wait_on_target(timeout_s=1.0)
    assert stage.position_deg() == 20.0  # it got there but never reported on target
    stage.move_and_wait(30.0, 100.0)  # the next move command ends the fault
    assert stage.faults_injected() == {"c867 ont_stuck": 1}


def test_fault_motion_error_stops_the_axis_at_once_and_raises() -> None:
    stage, clock = _ready(C867Faults(motion_error=(CommandFault("ONT?", FaultSchedule.on(1)),)))
    stage.move_to(100.0, 100.0)
    clock.advance_s(0.5)
    with pytest.raises(MotionError) as err:
        stage.on_target()
    assert err.value.code == -1024
    here = stage.position_deg()
    assert 40.0 < here < 60.0
    clock.advance_s(1.0)
    assert stage.position_deg() == here  # stopped abruptly, no deceleration ramp
    assert not stage.servo_on()
    with pytest.raises(ServoOffError):
        stage.move_to(0.0)
    stage.set_servo(True)
    stage.move_and_wait(0.0, 100.0)  # recovered


def test_fault_disconnect_drops_the_link_until_connect() -> None:
    stage, _ = _ready(C867Faults(disconnect=(CommandFault("MOV", FaultSchedule.on(2)),)))
    stage.move_and_wait(5.0, 100.0)
    with pytest.raises(StageConnectionError):
        stage.move_to(6.0, 100.0)
    with pytest.raises(StageConnectionError):
        stage.position_deg()
    stage.connect()
    assert stage.position_deg() == 5.0 and stage.is_referenced()
    assert stage.faults_injected() == {"c867 disconnect": 1}


def test_wire_faults_need_the_emulated_controller() -> None:
    with pytest.raises(ValueError, match="silence act on a wire"):
        SimStage(VirtualClock(), faults=C867Faults(silence=(CommandFault("POS?"),)))


def test_the_simulated_stage_and_the_emulator_follow_the_same_rules() -> None:
    """One controller model: reference position and motion error alike over GCS and in
    process."""
    config = C867Config(reference_position_deg=12.5, settling_time_s=0.0)
    clock = VirtualClock()
    gcs = C867Controller(clock, AxisKinematics(clock), config)
    for line in ("SVO 1 1", "FRF 1"):
        assert gcs.execute(line) is None
    stage = SimStage(clock, StageLimits(min_deg=-3600, max_deg=3600))
    stage.model.set_params([(0x16, 12.5)])
    stage.connect()
    stage.set_servo(True)
    stage.reference()
    assert gcs.execute("POS? 1") == ["1=12.500000"] and stage.position_deg() == 12.5
    for line in ("VEL 1 100", "MOV 1 112.5"):
        assert gcs.execute(line) is None
    stage.move_to(112.5, 100.0)
    clock.advance_s(0.5)
    gcs.trigger_motion_error()
    stage.model.trigger_motion_error()
    with pytest.raises(MotionError):
        stage.position_deg()
    assert gcs.execute("ERR?") == ["-1024"]
    stopped = stage.position_deg()
    assert gcs.execute("POS? 1") == [f"1={stopped:.6f}"]
    clock.advance_s(1.0)
    assert stage.position_deg() == stopped and gcs.execute("POS? 1") == [f"1={stopped:.6f}"]
    assert gcs.execute("SVO? 1") == ["1=0"] and not stage.servo_on()


def test_shared_kinematics_shows_moves_to_the_world() -> None:
    clock = VirtualClock()
    kin = AxisKinematics(clock)
    stage = SimStage(kinematics=kin, limits=StageLimits(acceleration_deg_s2=2000.0))
    assert kin.accel_deg_s2 == 2000.0  # the stage's ramp is applied to the axis
    stage.connect()
    stage.set_servo(True)
    stage.reference()
    t0 = clock.now_s()
    stage.move_and_wait(45.0, 720.0)
    segs = kin.segments_between(t0, clock.now_s())
    assert [s.target_deg for s in segs] == [45.0]


def test_fault_schedule_is_deterministic() -> None:
    s = FaultSchedule(at=frozenset({2}), every=5, probability=0.3, seed=7)
    hits = [n for n in range(1, 101) if s.hits(n)]
    assert hits == [n for n in range(1, 101) if FaultSchedule(**vars(s)).hits(n)]
    assert 2 in hits and all(n in hits for n in range(5, 101, 5))
    assert 20 < len(hits) < 70
    assert not FaultSchedule().active and not FaultSchedule().hits(1)
    assert FaultSchedule(from_n=3).hits(3) and not FaultSchedule(from_n=3).hits(2)
    with pytest.raises(ValueError):
        FaultSchedule.on(0)
    c = EventCounter()
    assert [c.next("move"), c.next("move"), c.next("capture")] == [1, 2, 1]


def test_the_lab_files_c867_faults_strike_the_simulated_stage(tmp_path: Path) -> None:
    """[faults.c867] with stage backend sim reaches SimStage through the backend registry."""
    from labctl.lab import load_lab
    from labctl.protocol import load_protocol
    from labctl.rig import build_rig

    lab_path = tmp_path / "lab.toml"
    lab_path.write_text(
        '[lab]\nname = "sim-faults"\n[stage]\nbackend = "sim"\n[camera]\nbackend = "sim"\n'
        '[faults.c867]\nmotion_error = [{command = "MOV", at = [2]}]\n'
    )
    protocol = load_protocol(str(ROOT / "protocols" / "silica-2.68um.toml")).protocol
    rig = build_rig(protocol, load_lab(str(lab_path)).lab)
    try:
        stage = rig.stage
        stage.connect()
        stage.make_ready()
        stage.move_and_wait(5.0)
        with pytest.raises(MotionError):
            stage.move_to(10.0)
        assert rig.faults_injected() == {"c867 motion_error": 1}
    finally:
        rig.close()
