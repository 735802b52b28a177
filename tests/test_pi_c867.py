"""The pipython C-867 driver against the GCS emulator: exact protocol, timing, errors, faults.

Every test runs the real pipython ``GCSDevice`` over a pty (or TCP) to the emulator thread.
Motion runs on a :class:`VirtualClock` shared by driver and emulator (the driver's polls
advance it), so waits are exact and instant; pipython's reply timeout is real time and is
set short (0.25 s) so the fault tests stay fast.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator

import pytest
from expected_motion import rest_to_rest_s

from drivers.errors import (
    MotionError,
    NotReferencedError,
    ServoOffError,
    SoftLimitError,
    SpeedLimitError,
    StageConnectionError,
    StageError,
    StageTimeoutError,
)
from drivers.pi_c867 import C867Stage, stage_error_for
from drivers.stage import StageLimits
from labctl.clock import Clock, ScaledClock, VirtualClock
from simulators.c867 import C867Emulator
from simulators.c867_model import C867Config
from simulators.kinematics import AxisKinematics

REPLY_TIMEOUT_S = 0.25
LIMITS = StageLimits(min_deg=-3600.0, max_deg=3600.0)
CONFIG = C867Config(reference_duration_s=0.05)


def _stage(where: str | int, clock: Clock, **kw: object) -> C867Stage:
    opts: dict[str, object] = {
        "clock": clock,
        "limits": LIMITS,
        "reply_timeout_s": REPLY_TIMEOUT_S,
        "drain_quiet_s": 0.03,
    }
    opts.update(kw)
    if isinstance(where, int):
        return C867Stage(host="127.0.0.1", tcp_port=where, **opts)  # type: ignore[arg-type]
    return C867Stage(where, **opts)  # type: ignore[arg-type]


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock()


@pytest.fixture
def kin(clock: VirtualClock) -> AxisKinematics:
    return AxisKinematics(clock, 0.0, 5000.0, 5000.0)


@pytest.fixture
def emu(clock: VirtualClock, kin: AxisKinematics) -> Iterator[C867Emulator]:
    with C867Emulator(clock, kin, CONFIG) as e:
        e.start_pty()
        yield e


@contextlib.contextmanager
def _ready(where: str | int, clock: Clock, **kw: object) -> Iterator[C867Stage]:
    """Connected and made ready (servo on, referenced), closed afterwards."""
    with _stage(where, clock, **kw) as s:
        s.make_ready()
        yield s


@pytest.fixture
def stage(emu: C867Emulator, clock: VirtualClock) -> Iterator[C867Stage]:
    with _ready(emu.slave_path, clock) as s:
        yield s


def _pairs(lines: list[str]) -> list[str]:
    """The commands of a log without the automatic ERR? after each."""
    return [line for line in lines if line != "ERR?"]


def _quiet(emu: C867Emulator, mark: int, window_s: float = 0.05) -> bool:
    """True if no byte reached the emulator after ``mark`` within ``window_s``."""
    return not emu.wait_for(lambda log: len(log) > mark, window_s)


def _is_query(line: str) -> bool:
    return line.split()[0].endswith("?")


def assert_driver_protocol(received: list[str], driver_lines: list[str]) -> None:
    """The lines the driver itself asks for reached the controller in this order, each
    command was followed by an error check, and whatever else was sent is a query.

    pipython adds queries of its own (``CSV?`` at open, ``HPA?`` before a parameter query,
    ``*IDN?`` before FRF, an ``ERR?`` after every line); which and how many depend on its
    version, so they are tolerated but may never change the controller's state.
    """
    extra: list[str] = []
    i = 0
    for line in received:
        if i < len(driver_lines) and line == driver_lines[i]:
            i += 1
        else:
            extra.append(line)
    assert i == len(driver_lines), (driver_lines[i:], received)
    assert all(_is_query(line) for line in extra), extra
    for k, line in enumerate(received):
        if not _is_query(line):
            assert received[k + 1 : k + 2] == ["ERR?"], (line, received)


# -- connect reads, make_ready prepares ------------------------------------------------------
CONNECT_LINES = [
    "ERR?",  # resynchronise, clear the error register
    "*IDN?", "CST? 1",  # which controller and stage
    "TMN? 1", "TMX? 1", "VEL? 1", "SPA? 1 10", "ACC? 1", "DEC? 1",  # its limits
    "SVO? 1", "FRF? 1",  # its state
]  # fmt: skip
"""What the driver asks on connect: queries only."""


def test_connect_only_reads(emu: C867Emulator, clock: VirtualClock) -> None:
    limits = StageLimits(
        min_deg=-10, max_deg=10, acceleration_deg_s2=2000, deceleration_deg_s2=3000
    )
    with _stage(emu.slave_path, clock, limits=limits) as stage:
        assert_driver_protocol(emu.received(), CONNECT_LINES)
        assert all(_is_query(line) for line in emu.received())
        assert not emu.controller.servo_on and not emu.controller.referenced
        ident = stage.identity()
        assert (ident.backend, ident.model, ident.serial, ident.firmware, ident.stage) == (
            "pi_c867",
            "C-867.160",
            "0000000000",
            "01.022",
            "M-660.55",
        )
        assert ident.extra["tmx_deg"] == "1e+09" and ident.extra["max_velocity_deg_s"] == "720"
        assert stage.controller_limits is not None
        assert stage.controller_limits.max_velocity_deg_s == 720.0
        assert stage.controller_limits.acceleration_deg_s2 == 5000.0  # as read, not set
        assert not stage.servo_on() and not stage.is_referenced()
    # A reconnect reads the same again and still changes nothing.
    mark = emu.log_mark()
    with _stage(emu.slave_path, clock, limits=limits):
        assert_driver_protocol(emu.received(mark), CONNECT_LINES)
        assert all(_is_query(line) for line in emu.received(mark))
    assert not emu.controller.servo_on and not emu.controller.referenced


def test_make_ready_protocol(emu: C867Emulator, clock: VirtualClock, kin: AxisKinematics) -> None:
    limits = StageLimits(
        min_deg=-10, max_deg=10, acceleration_deg_s2=2000, deceleration_deg_s2=3000
    )
    with _stage(emu.slave_path, clock, limits=limits) as stage:
        mark = emu.log_mark()
        notes: list[str] = []
        ready = stage.make_ready(notify=notes.append)
        rx = emu.received(mark)
        head = [
            "RON? 1",
            "ACC 1 2000", "DEC 1 3000",  # the lab's ramp
            "SVO? 1", "SVO 1 1", "FRF? 1",
            "POS? 1",  # for the notice before the reference move
            "FRF 1",
        ]  # fmt: skip
        assert_driver_protocol(rx, [*head, "POS? 1"])
        # After FRF: polled every 10 ms of clock until the 0.05 s reference ended, then
        # verified once, then the position read.
        after = [line for line in rx[rx.index("FRF 1") + 1 :] if line != "ERR?"]
        assert after[-1] == "POS? 1" and set(after[:-1]) == {"FRF? 1"}
        assert 7 <= len(after) - 1 <= 9
        assert (kin.accel_deg_s2, kin.decel_deg_s2) == (2000.0, 3000.0)
        assert emu.controller.servo_on and emu.controller.referenced
        assert ready.referenced_now and not ready.servo_was_on and not ready.was_referenced
        assert len(notes) == 1 and "axis not referenced: running the reference move" in notes[0]
        assert ready.describe() == ("servo switched on, reference move (FRF) run, at 0.0000 deg")


def test_already_referenced_skips_frf_unless_forced(emu: C867Emulator, clock: VirtualClock) -> None:
    emu.controller.power_up(servo=True, referenced=True)
    with _stage(emu.slave_path, clock) as stage:
        notes: list[str] = []
        ready = stage.make_ready(notify=notes.append)
        assert "FRF 1" not in emu.received() and "SVO 1 1" not in emu.received()
        assert not ready.referenced_now and notes == []
    mark = emu.log_mark()
    with _stage(emu.slave_path, clock, force_reference=True) as stage:
        stage.make_ready(notify=notes.append)
        assert "FRF 1" in emu.received(mark)
        assert notes and notes[0].startswith("reference forced by the lab")


def test_refuses_lab_limits_beyond_the_controllers(clock: VirtualClock) -> None:
    narrow = C867Config(travel_min_deg=-100.0, travel_max_deg=100.0)
    with C867Emulator(clock, config=narrow) as e, _stage(e.start_pty(), clock) as stage:
        assert stage.limit_problem is not None
        mark = e.log_mark()
        with pytest.raises(SoftLimitError, match=r"exceed the C-867's travel range \[-100, 100\]"):
            stage.make_ready()
        with pytest.raises(SoftLimitError, match="travel range"):
            stage.move_to(10.0)
        assert e.received(mark) == []  # refused before anything was sent
        stage.stop()  # a stop still goes out
        assert e.received(mark)[0] == "HLT 1"
    slow = C867Config(max_velocity_deg_s=360.0)
    with (
        C867Emulator(clock, config=slow) as e,
        _stage(e.start_pty(), clock) as stage,
        pytest.raises(SpeedLimitError, match="360"),
    ):
        stage.make_ready()


def test_refuses_another_controller(clock: VirtualClock) -> None:
    other = C867Config(idn="(c)2019 Physik Instrumente (PI) GmbH & Co. KG, E-861.1A1, 1, 1")
    with C867Emulator(clock, config=other) as e, pytest.raises(StageConnectionError, match="E-861"):
        _stage(e.start_pty(), clock).connect()


def test_silent_port_is_a_connection_error(emu: C867Emulator, clock: VirtualClock) -> None:
    emu.silence_next(10**6)
    t0 = time.monotonic()
    with pytest.raises(StageConnectionError, match="does not answer"):
        _stage(emu.slave_path, clock).connect()
    assert time.monotonic() - t0 < 3.0


# -- moves -----------------------------------------------------------------------------------
def test_move_protocol_and_duration(
    stage: C867Stage, emu: C867Emulator, clock: VirtualClock
) -> None:
    mark = emu.log_mark()
    stage.move_to(45.0, 720.0)
    assert emu.transcript(mark) == [
        ("->", "POS? 1"), ("<-", "1=0.000000"), ("->", "ERR?"), ("<-", "0"),
        ("->", "VEL 1 720"), ("->", "ERR?"), ("<-", "0"),
        ("->", "MOV 1 45"), ("->", "ERR?"), ("<-", "0"),
    ]  # fmt: skip
    t0 = clock.now_s()
    mark = emu.log_mark()
    stage.wait_on_target()
    elapsed = clock.now_s() - t0
    polls = emu.transcript(mark)
    assert polls[-4:] == [("->", "ONT? 1"), ("<-", "1=1"), ("->", "ERR?"), ("<-", "0")]
    assert {t for d, t in polls[:-4] if d == "->"} == {"ONT? 1", "ERR?"}
    assert {t for d, t in polls[:-4] if d == "<-"} == {"1=0", "0"}
    expected = rest_to_rest_s(45, 720, 5000) + CONFIG.settling_time_s
    assert expected == pytest.approx(2 * math.sqrt(45 / 5000) + 0.02)  # triangle + settling
    assert expected - 1e-9 <= elapsed <= expected + 0.0101  # one 10 ms poll at most
    assert stage.position_deg() == 45.0 and stage.target_deg() == 45.0


def test_move_takes_kinematic_time_on_a_scaled_clock() -> None:
    clock = ScaledClock(2.0)
    axis = AxisKinematics(clock, 0.0, 5000.0, 5000.0)
    with C867Emulator(clock, axis, CONFIG) as e, _ready(e.start_pty(), clock) as stage:
        t0 = clock.now_s()
        stage.move_and_wait(45.0, 720.0)
        elapsed = clock.now_s() - t0
        segment = axis.segments_between(t0, clock.now_s())[-1]
        assert segment.target_deg == 45.0
        expected = segment.duration_s + CONFIG.settling_time_s
        assert expected == pytest.approx(0.2097, abs=1e-4)
        # POS? before the move, VEL, MOV and the ONT? polls all run in real time here.
        assert expected <= elapsed <= expected + 0.15


def test_queries_protocol(stage: C867Stage, emu: C867Emulator, clock: VirtualClock) -> None:
    def lines(call: object) -> list[str]:
        mark = emu.log_mark()
        assert callable(call)
        call()
        return emu.received(mark)

    assert lines(stage.position_deg) == ["POS? 1", "ERR?"]
    assert lines(stage.target_deg) == ["MOV? 1", "ERR?"]
    assert lines(stage.on_target) == ["ONT? 1", "ERR?"]
    assert lines(stage.servo_on) == ["SVO? 1", "ERR?"]
    assert lines(stage.is_referenced) == ["FRF? 1", "ERR?"]
    assert lines(stage.is_moving) == ["#5", "ERR?", "SAI? ALL", "ERR?"]
    assert lines(stage.is_moving) == ["#5", "ERR?"]
    stage.move_to(100.0, 100.0)
    clock.advance_s(0.3)
    assert stage.is_moving() and not stage.on_target()
    assert lines(stage.stop) == ["HLT 1", "ERR?"]  # error 10 is the acknowledgement
    stage.wait_on_target()
    assert 0 < stage.position_deg() < 100.0
    assert lines(lambda: stage.set_servo(False)) == ["SVO 1 0", "ERR?"]


def test_stop_falls_back_to_stop_all(clock: VirtualClock) -> None:
    no_hlt = C867Config(reference_duration_s=0.05, disabled_commands=frozenset({"HLT"}))
    with C867Emulator(clock, config=no_hlt) as e, _ready(e.start_pty(), clock) as stage:
        stage.move_to(500.0, 100.0)
        mark = e.log_mark()
        stage.stop()
        assert e.transcript(mark) == [
            ("->", "HLT 1"), ("->", "ERR?"), ("<-", "2"),  # unknown on this firmware
            ("->", "#24"), ("->", "ERR?"), ("<-", "10"),
        ]  # fmt: skip
        assert not stage.is_moving()


def test_hlt_reaches_the_controller_within_100_ms_of_an_interrupt() -> None:
    clock = ScaledClock(1.0)
    axis = AxisKinematics(clock, 0.0, 5000.0, 5000.0)
    with C867Emulator(clock, axis, CONFIG) as e, _ready(e.start_pty(), clock) as stage:
        stage.move_to(3600.0, 90.0)
        interrupted_at: list[float] = []

        def interrupt() -> None:
            threading.Event().wait(0.15)
            interrupted_at.append(time.monotonic())
            stage.stop()

        t = threading.Thread(target=interrupt)
        t.start()
        stage.wait_on_target()  # 40 s of motion without the stop
        t.join()
        hlt = [entry for entry in e.log() if entry.text == "HLT 1"]
        assert len(hlt) == 1
        assert 0 <= hlt[0].wall_s - interrupted_at[0] < 0.1
        assert 10.0 < stage.position_deg() < 90.0  # stopped after ~0.15 s at 90 deg/s


# -- unsafe commands never reach the wire ------------------------------------------------------
def test_unsafe_moves_are_refused_before_any_byte(stage: C867Stage, emu: C867Emulator) -> None:
    mark = emu.log_mark()
    refusals: tuple[tuple[Callable[[], None], type[Exception]], ...] = (
        (lambda: stage.move_to(3600.5), SoftLimitError),
        (lambda: stage.move_to(-1e6, 10.0), SoftLimitError),
        (lambda: stage.move_to(math.nan), SoftLimitError),
        (lambda: stage.move_by(math.inf), SoftLimitError),
        (lambda: stage.move_to(10.0, 720.5), SpeedLimitError),
        (lambda: stage.move_to(10.0, 0.0), SpeedLimitError),
        (lambda: stage.move_to(10.0, -5.0), SpeedLimitError),
    )
    for call, error in refusals:
        with pytest.raises(error):
            call()
    assert _quiet(emu, mark)


def test_moves_while_unreferenced_or_servo_off_are_refused_before_any_byte(
    emu: C867Emulator, clock: VirtualClock
) -> None:
    with _stage(emu.slave_path, clock) as stage:
        mark = emu.log_mark()
        with pytest.raises(ServoOffError) as servo:
            stage.move_to(10.0)
        assert servo.value.code == 5
        assert _quiet(emu, mark)
        stage.set_servo(True)
        mark = emu.log_mark()
        with pytest.raises(NotReferencedError) as ref:
            stage.move_to(10.0)
        assert ref.value.code == 5
        assert _quiet(emu, mark)


# -- controller errors ---------------------------------------------------------------------------
def test_error_5_servo_off_behind_the_drivers_back(stage: C867Stage, emu: C867Emulator) -> None:
    emu.controller.power_up(servo=False, referenced=True)
    mark = emu.log_mark()
    with pytest.raises(ServoOffError) as err:
        stage.move_to(10.0)
    assert err.value.code == 5
    assert emu.transcript(mark)[-7:] == [
        ("->", "MOV 1 10"), ("->", "ERR?"), ("<-", "5"),
        ("->", "SVO? 1"), ("<-", "1=0"), ("->", "ERR?"), ("<-", "0"),
    ]  # fmt: skip
    mark = emu.log_mark()
    with pytest.raises(ServoOffError):
        stage.move_to(10.0)  # now known: refused before sending
    assert _quiet(emu, mark)


def test_error_5_unreferenced_behind_the_drivers_back(stage: C867Stage, emu: C867Emulator) -> None:
    emu.controller.power_up(servo=True, referenced=False)
    with pytest.raises(NotReferencedError) as err:
        stage.move_to(10.0)
    assert err.value.code == 5
    stage.reference()
    stage.move_and_wait(10.0)
    assert stage.position_deg() == 10.0


def test_error_7_and_17_from_the_controller(stage: C867Stage, emu: C867Emulator) -> None:
    # Narrow the controller's travel and velocity after connect, behind the driver's back.
    assert emu.controller.execute("SPA 1 21 10") is None  # 0x15: TMX = 10
    assert emu.controller.execute("SPA 1 73 40 1 10 50") is None  # VEL 40, max 50
    assert emu.controller.execute("ERR?") == ["0"]
    with pytest.raises(SoftLimitError) as limit:
        stage.move_to(20.0, 40.0)
    assert limit.value.code == 7
    with pytest.raises(SpeedLimitError) as speed:
        stage.move_to(5.0, 60.0)
    assert speed.value.code == 17
    assert emu.received()[-2:] == ["VEL 1 60", "ERR?"]


def test_error_10_and_15(stage: C867Stage, emu: C867Emulator, clock: VirtualClock) -> None:
    emu.controller.execute("STP")  # someone else stopped the controller
    with pytest.raises(StageError) as stopped:
        stage.position_deg()
    assert stopped.value.code == 10
    assert stage.position_deg() == 0.0  # the register was read and cleared
    # Wrong axis: the controller stays silent and sets 15; the resync reports it.
    wrong = _stage(emu.slave_path, clock, axis="2")
    with pytest.raises(StageError) as bad_axis:
        wrong.connect()
    assert bad_axis.value.code == 15


def test_motion_error_during_a_move(
    stage: C867Stage, emu: C867Emulator, clock: VirtualClock
) -> None:
    stage.move_to(500.0, 100.0)
    emu.schedule_motion_error(clock.now_s() + 0.5)
    with pytest.raises(MotionError) as err:
        stage.wait_on_target()
    assert err.value.code == -1024
    assert 40.0 < stage.position_deg() < 60.0
    assert not emu.controller.servo_on
    mark = emu.log_mark()
    with pytest.raises(ServoOffError):
        stage.move_to(0.0)
    assert _quiet(emu, mark)
    stage.set_servo(True)
    stage.move_and_wait(0.0, 200.0)
    assert stage.position_deg() == 0.0


def test_driver_does_not_import_simulators() -> None:
    import ast
    from pathlib import Path

    import drivers.pi_c867 as module

    tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert names and not any(name.startswith("simulators") for name in names)


@pytest.mark.parametrize(
    ("code", "servo_on", "speed", "cls"),
    [
        (2, None, False, StageError),
        (5, False, False, ServoOffError),
        (5, True, False, NotReferencedError),
        (7, None, False, SoftLimitError),
        (8, None, False, SpeedLimitError),
        (10, None, False, StageError),
        (15, None, False, StageError),
        (17, None, True, SpeedLimitError),
        (17, None, False, StageError),
        (24, None, False, StageError),
        (25, None, False, StageError),
        (-1024, None, False, MotionError),
        (1024, None, False, MotionError),
        (-7, None, False, StageTimeoutError),
    ],
)
def test_error_table(code: int, servo_on: bool | None, speed: bool, cls: type) -> None:
    err = stage_error_for(code, "C-867 refused X", servo_on=servo_on, speed_command=speed)
    assert type(err) is cls and err.code == code and str(err).startswith("C-867 refused X")


# -- faults on the wire: the session stays in step ------------------------------------------------
def test_one_lost_reply_is_retried(stage: C867Stage, emu: C867Emulator) -> None:
    emu.silence_next(1)
    mark = emu.log_mark()
    assert stage.position_deg() == 0.0
    assert emu.transcript(mark) == [
        ("->", "POS? 1"),  # reply lost; pipython times out after 0.25 s
        ("->", "ERR?"), ("<-", "0"),  # drain, then resynchronise
        ("->", "POS? 1"), ("<-", "1=0.000000"), ("->", "ERR?"), ("<-", "0"),
    ]  # fmt: skip


def test_silent_command_times_out_as_stage_timeout(stage: C867Stage, emu: C867Emulator) -> None:
    emu.silence_command("POS?")
    with pytest.raises(StageTimeoutError) as err:
        stage.position_deg()
    assert err.value.code == -7
    assert _pairs(emu.received()[-4:]) == ["POS? 1", "POS? 1"]
    emu.silence_command("POS?", False)
    assert stage.position_deg() == 0.0 and stage.target_deg() == 0.0


def test_lost_err_reply_after_a_set_command(stage: C867Stage, emu: C867Emulator) -> None:
    emu.silence_next(1)  # SVO has no reply: the ERR? after it is the one lost
    mark = emu.log_mark()
    stage.set_servo(False)
    assert emu.received(mark) == ["SVO 1 0", "ERR?", "ERR?", "SVO 1 0", "ERR?"]
    assert not emu.controller.servo_on


def test_garbled_replies_do_not_desync(stage: C867Stage, emu: C867Emulator) -> None:
    stage.move_and_wait(12.5, 100.0)
    for garbage in ("1=12.5\n2=3\n", "1=0.0\r\n", "1=abc", "\x7f#?garbage"):
        emu.garble_next(garbage)
        mark = emu.log_mark()
        assert stage.position_deg() == 12.5
        assert emu.received(mark)[-2:] == ["POS? 1", "ERR?"]
    emu.garble_next("1=true")
    assert stage.on_target() is True


def test_late_reply_is_drained_not_taken_as_the_next_answer(
    stage: C867Stage, emu: C867Emulator
) -> None:
    stage.move_and_wait(30.0, 100.0)
    emu.delay_next(0.4)  # arrives after pipython's 0.25 s timeout
    assert stage.target_deg() == 30.0
    assert stage.identity().model == "C-867.160"
    assert stage.on_target() is True  # a stale "1=30.000000" would have broken this
    assert stage.position_deg() == 30.0


def test_spurious_line_before_a_command_is_discarded(stage: C867Stage, emu: C867Emulator) -> None:
    emu.send_unsolicited("1=99")
    assert emu.wait_for(lambda log: bool(log) and log[-1].text == "1=99")
    threading.Event().wait(0.01)
    mark = emu.log_mark()
    assert stage.position_deg() == 0.0
    assert emu.received(mark) == ["ERR?", "POS? 1", "ERR?"]


def test_ont_stuck_times_out(stage: C867Stage, emu: C867Emulator) -> None:
    stage.move_to(10.0, 100.0)
    emu.set_ont_stuck()
    with pytest.raises(StageTimeoutError):
        stage.wait_on_target(timeout_s=0.5)
    assert stage.position_deg() == 10.0


def test_pty_disconnect_is_a_connection_error(stage: C867Stage, emu: C867Emulator) -> None:
    emu.disconnect()
    with pytest.raises(StageConnectionError):
        stage.position_deg()
    with pytest.raises(StageConnectionError):
        stage.target_deg()  # the link stays closed


def test_tcp_disconnect_and_reconnect(clock: VirtualClock) -> None:
    with C867Emulator(clock, config=CONFIG) as e:
        port = e.start_tcp(0)
        stage = _stage(port, clock)
        stage.connect()
        try:
            stage.make_ready()
            stage.move_and_wait(20.0, 200.0)
            e.disconnect()
            with pytest.raises(StageConnectionError):
                stage.position_deg()
            mark = e.log_mark()
            stage.connect()  # the server accepts the reconnect; the axis kept its state
            assert "FRF 1" not in e.received(mark)
            assert stage.position_deg() == 20.0
        finally:
            stage.close()
