"""Unsafe stage commands are refused before any byte reaches the controller.

Beyond the soft limits, faster than the stage may go (720°/s for the M-660, or the lab's
lower maximum), not a finite number, with the servo off, or while the axis is not
referenced: the C-867 driver refuses, and the C-867 emulator's line log proves that nothing
was sent, at the driver level (any such target or speed, hypothesis) and through the
command line (``labctl stage move ... --lab FILE`` with a lab file pointing at an emulator
this test serves on a pty). A legal move on the same link does show up in the log, so the
log is watching the right wire.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.errors import NotReferencedError, ServoOffError, SoftLimitError, SpeedLimitError
from drivers.pi_c867 import C867Stage
from drivers.stage import M660_MAX_SPEED_DEG_S, StageLimits
from labctl.clock import VirtualClock, WallClock
from simulators.c867 import C867Emulator
from simulators.c867_model import C867Config

LIMITS = StageLimits(min_deg=-100.0, max_deg=100.0, max_speed_deg_s=360.0)


@pytest.fixture
def emulator() -> Iterator[C867Emulator]:
    with C867Emulator(VirtualClock(), config=C867Config(reference_duration_s=0.05)) as em:
        yield em


def connected(emulator: C867Emulator, **kw: object) -> C867Stage:
    stage = C867Stage(
        emulator.start_pty(),
        limits=LIMITS,
        clock=emulator.clock,
        reply_timeout_s=0.5,
        **kw,  # type: ignore[arg-type]
    )
    stage.connect()
    return stage


def nothing_sent(emulator: C867Emulator, since: int) -> bool:
    return emulator.received(since) == []


unsafe_targets = st.one_of(
    st.floats(min_value=LIMITS.max_deg, exclude_min=True, allow_infinity=True),
    st.floats(max_value=LIMITS.min_deg, exclude_max=True, allow_infinity=True),
    st.just(math.nan),
)
unsafe_speeds = st.one_of(
    st.floats(min_value=LIMITS.max_speed_deg_s, exclude_min=True, allow_infinity=True),
    st.floats(max_value=0.0),
    st.just(math.nan),
)


@pytest.fixture
def ready_stage(emulator: C867Emulator) -> Iterator[C867Stage]:
    """Connected, servo on and referenced (make_ready)."""
    stage = connected(emulator)
    try:
        stage.make_ready()
        yield stage
    finally:
        stage.close()


any_target = st.floats(allow_nan=True, allow_infinity=True)
any_speed = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none())


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(move=st.one_of(st.tuples(unsafe_targets, any_speed), st.tuples(any_target, unsafe_speeds)))
def test_unsafe_moves_send_nothing(
    emulator: C867Emulator, ready_stage: C867Stage, move: tuple[float, float | None]
) -> None:
    target, speed = move
    mark = emulator.log_mark()
    with pytest.raises((SoftLimitError, SpeedLimitError)):
        ready_stage.move_to(target, speed)
    with pytest.raises((SoftLimitError, SpeedLimitError)):
        ready_stage.move_and_wait(target, speed)
    assert nothing_sent(emulator, mark), emulator.received(mark)


def test_relative_moves_beyond_the_limits_send_only_the_target_query(
    emulator: C867Emulator,
) -> None:
    stage = connected(emulator)
    try:
        stage.make_ready()
        mark = emulator.log_mark()
        with pytest.raises(SoftLimitError):
            stage.move_by(150.0)
        # move_by reads the current target (MOV?) to know where it would go; nothing moves.
        assert [c.split()[0] for c in emulator.received(mark)] == ["MOV?", "ERR?"]
    finally:
        stage.close()


def test_moves_with_the_servo_off_or_unreferenced_send_nothing(emulator: C867Emulator) -> None:
    stage = connected(emulator)  # power-up: servo off, no ref (connect only reads)
    try:
        mark = emulator.log_mark()
        with pytest.raises(ServoOffError):
            stage.move_to(10.0)
        assert nothing_sent(emulator, mark)
        stage.set_servo(True)
        mark = emulator.log_mark()
        for target in (10.0, -50.0, 0.0):
            with pytest.raises(NotReferencedError):
                stage.move_to(target, 90.0)
        assert nothing_sent(emulator, mark)
        # The positive control: referenced, the same move goes out on this wire.
        stage.reference(timeout_s=5.0)
        mark = emulator.log_mark()
        stage.move_to(10.0, 90.0)
        assert [c for c in emulator.received(mark) if c.startswith(("VEL", "MOV"))] == [
            "VEL 1 90",
            "MOV 1 10",
        ]
    finally:
        stage.close()


# -- through the command line ------------------------------------------------------------


def stage_cli(lab: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "labctl", "stage", "--lab", str(lab), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_cli_refuses_unsafe_moves_before_connecting(tmp_path: Path) -> None:
    with C867Emulator(WallClock(), config=C867Config(reference_duration_s=0.2)) as em:
        lab = tmp_path / "lab.toml"
        lab.write_text(
            '[lab]\nname = "bench"\n'
            f'[stage]\nbackend = "c867"\nport = "{em.start_pty()}"\n'
            "min_deg = -30.0\nmax_deg = 30.0\nmax_speed_deg_s = 360.0\n"
            '[camera]\nbackend = "gphoto2"\n'
        )
        refused = [
            (["move", "45"], "SoftLimitError: target 45 deg is outside the soft limits"),
            (["move", "-31"], "SoftLimitError: target -31 deg is outside"),
            (["move", "nan"], "SoftLimitError: target nan deg is not a finite number"),
            (["move", "10", "--speed", "361"], "SpeedLimitError: speed 361 deg/s is above"),
            (["move", "10", "--speed", f"{M660_MAX_SPEED_DEG_S + 1:g}"], "SpeedLimitError"),
            (
                ["move", "10", "--speed", "0"],
                "SpeedLimitError: speed 0.0 deg/s must be a positive number",
            ),
        ]
        for args, message in refused:
            res = stage_cli(lab, *args)
            assert res.returncode == 1, (args, res.stderr)
            lines = res.stderr.strip().splitlines()
            assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
            assert lines[0].startswith("labctl stage: ") and message in lines[0], lines
            assert em.received() == [], (args, em.received())  # not even *IDN?
        # Unreferenced: the command line references first, so a MOV never goes out to an
        # unreferenced axis; and the legal move shows up on this wire.
        res = stage_cli(lab, "move", "10", "--speed", "90")
        assert res.returncode == 0, res.stderr
        sent = [c.split()[0] for c in em.received()]
        assert "FRF" in sent and "MOV" in sent and sent.index("FRF") < sent.index("MOV")
        assert em.controller.referenced
