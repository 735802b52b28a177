"""The steps of a run, as data: what moves, what waits, what captures.

A protocol becomes one tuple of steps (:func:`build_steps`): make the rig ready, then per
θ_start of the series stir → sediment → zero → tilt → record, then the finish that turns
the stage back to 0°. The engine (:mod:`labctl.engine`) executes exactly these steps and
``labctl plan`` (:mod:`labctl.plan`) prints them with their durations, so the preview and
the run cannot disagree. The steps are plain frozen dataclasses: a run of the remaining
steps (:func:`remaining_steps`) is a slice of the tuple behind the make-ready step.

Stage targets are degrees relative to the run's origin, the stage angle read when the
axis was made ready (0° after a reference move), except :class:`Move` ``absolute`` ones
(the finish goes back to the stage's own 0°). Times are seconds; capture times of a
record are counted from the end of its tilt (t = 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from labctl.protocol import Protocol, capture_times_s


@dataclass(frozen=True)
class Move:
    """One stage motion: to ``target_deg`` at ``speed_deg_s`` (None: the stage's default)."""

    target_deg: float
    """Degrees from the run's origin (or the stage's own degrees when ``absolute``)."""
    speed_deg_s: float | None = None
    absolute: bool = False


@dataclass(frozen=True)
class MakeReady:
    """Servo on and reference when needed, camera configured; the run's origin is read."""

    name: ClassVar[str] = "connect"
    avalanche: None = None


@dataclass(frozen=True)
class Stir:
    """Back to the flat orientation (the pile settles where the last one did), then turn."""

    name: ClassVar[str] = "stir"
    avalanche: int
    moves: tuple[Move, ...]
    turns: float
    speed_deg_s: float


@dataclass(frozen=True)
class Sediment:
    """Wait for a flat pile; with ``watch_interval_s``, look at it every that many seconds."""

    name: ClassVar[str] = "sediment"
    avalanche: int
    duration_s: float
    watch_interval_s: float | None = None


@dataclass(frozen=True)
class Zero:
    """One frame of the flat pile: drum geometry and camera roll."""

    name: ClassVar[str] = "zero"
    avalanche: int


@dataclass(frozen=True)
class Tilt:
    """Tilt to θ_start; its end is t = 0 of the avalanche's record."""

    name: ClassVar[str] = "tilt"
    avalanche: int
    theta_start_deg: float
    move: Move


@dataclass(frozen=True)
class Record:
    """Captures at ``times_s`` after the tilt (each as soon as the camera is free)."""

    name: ClassVar[str] = "record"
    avalanche: int
    times_s: tuple[float, ...]
    schedule: str
    stop_below_deg: float | None = None


@dataclass(frozen=True)
class Finish:
    """Turn the stage back to its 0°."""

    name: ClassVar[str] = "finish"
    move: Move
    avalanche: None = None


Step = MakeReady | Stir | Sediment | Zero | Tilt | Record | Finish


def build_steps(
    p: Protocol, *, capture_cycle_s: float = 0.0, alternate_stir: bool = True
) -> tuple[Step, ...]:
    """The steps of a run of ``p`` with a camera of ``capture_cycle_s`` (s; it spaces the
    captures of a record without ``min_interval_s``).

    The stir direction alternates between avalanches when ``alternate_stir`` (positions
    stay bounded).
    """
    times = tuple(float(t) for t in capture_times_s(p.record, capture_cycle_s))
    sed = p.sediment
    steps: list[Step] = [MakeReady()]
    base_deg = 0.0
    sign = 1.0
    for i, theta in enumerate(p.tilt.angles_deg, start=1):
        turn_deg = sign * p.stir.turns * 360.0
        steps.append(
            Stir(
                i,
                (Move(base_deg), Move(base_deg + turn_deg, p.stir.speed_deg_s)),
                p.stir.turns * sign,
                p.stir.speed_deg_s,
            )
        )
        base_deg += turn_deg
        if alternate_stir:
            sign = -sign
        steps.append(Sediment(i, sed.duration_s, sed.watch_interval_s if sed.watch else None))
        steps.append(Zero(i))
        steps.append(Tilt(i, theta, Move(base_deg + theta, p.tilt.speed_deg_s)))
        steps.append(Record(i, times, p.record.schedule, p.record.stop_below_deg))
    steps.append(Finish(Move(0.0, None, absolute=True)))
    return tuple(steps)


def remaining_steps(steps: Sequence[Step], start: int) -> tuple[Step, ...]:
    """The make-ready step, then ``steps[start:]``: what a resumed run executes.

    ``start`` must index a stir or the finish (an avalanche is run whole: its record needs
    the zero frame and the tilt before it).
    """
    if not 0 <= start < len(steps) or not isinstance(steps[start], Stir | Finish):
        raise ValueError(f"step {start} does not begin an avalanche or the finish")
    return (MakeReady(), *steps[start:])
