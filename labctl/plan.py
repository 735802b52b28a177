"""The timeline of a run: the steps the engine will execute, with when and how long.

:func:`plan_steps` walks the steps of :mod:`labctl.steps` on a model of the rig's timing
(:class:`RigTiming`: the stage's trapezoidal kinematics polled on target the way the
engine polls, the reference move, the camera's capture cycle) without touching hardware.
The engine announces each step with the duration planned here and logs the duration it
really took, so ``labctl plan`` and a run can be compared step by step. A capture starts
at its scheduled time or as soon as the camera is free, whichever is later: the plan gives
the times frames will really be taken. The disk estimate comes from the number of captures
and the expected size of one frame.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.stage import MotionLogic
from labctl.lab import Lab
from labctl.protocol import Protocol
from labctl.steps import (
    Finish,
    MakeReady,
    Move,
    Record,
    Sediment,
    Step,
    Stir,
    Tilt,
    Zero,
    build_steps,
)

REFERENCE_MOVE_S = 5.0
"""Typical time of the C-867's FRF reference move (estimate; it depends on the start angle)."""
ZERO_FRAME_S = 2.0
"""Time to capture and download one frame on the real D7100 (SDRAM, estimate)."""

FRAME_BYTES_ESTIMATE = {
    "JPEG Fine": 12_000_000,
    "JPEG Normal": 6_000_000,
    "JPEG Basic": 3_000_000,
}
"""Expected size of one D7100 6000 × 4000 JPEG, bytes (estimates; they vary with content)."""


SIM_JPEG_BYTES_PER_PIXEL = 0.19
"""Size of a simulated greyscale frame at JPEG quality ~92, bytes per pixel (measured on the
renderer's default field: 0.186)."""
D7100_PIXELS = 6000 * 4000


def frame_bytes_estimate(image_quality: str, simulated: bool, render_scale: float) -> int:
    """Expected size of one frame, bytes: a D7100 JPEG, or a simulated frame at its scale."""
    if simulated:
        return int(D7100_PIXELS * render_scale**2 * SIM_JPEG_BYTES_PER_PIXEL)
    return FRAME_BYTES_ESTIMATE[image_quality]


@dataclass(frozen=True)
class RigTiming:
    """How long the rig takes for what a step asks, s."""

    motion: MotionLogic
    """The stage's limits, kinematics and on-target poll interval."""
    make_ready_s: float
    """Servo on and reference move of an unreferenced axis."""
    capture_s: float
    """One capture, trigger to image in hand: the camera is busy that long."""

    @classmethod
    def for_lab(cls, lab: Lab) -> RigTiming:
        """The timing of ``lab``'s devices."""
        simulated_stage = lab.stage.backend in ("sim", "c867-emulator")
        return cls(
            motion=MotionLogic(lab.stage.limits()),
            make_ready_s=lab.sim.reference_duration_s if simulated_stage else REFERENCE_MOVE_S,
            capture_s=lab.sim.capture_latency_s if lab.camera.backend == "sim" else ZERO_FRAME_S,
        )

    def polled_s(self, duration_s: float) -> float:
        """When an on-target poll first sees the end of something lasting ``duration_s``."""
        poll = self.motion.poll_interval_s
        if duration_s <= 0 or poll <= 0:
            return max(duration_s, 0.0)
        return math.ceil(duration_s / poll - 1e-9) * poll

    def move_s(self, distance_deg: float, speed_deg_s: float | None) -> float:
        """A move and its wait on target, s (``None``: the stage's default speed)."""
        speed = self.motion.limits.default_speed_deg_s if speed_deg_s is None else speed_deg_s
        return self.polled_s(self.motion.move_duration_s(distance_deg, speed))


@dataclass(frozen=True)
class PlannedStep:
    """One step with when it starts, how long it takes and the frames it takes."""

    step: Step
    start_s: float
    """From the start of the run, s."""
    duration_s: float
    frame_times_s: tuple[float, ...]
    """When each capture of the step starts, s from the step's start (for a record: from
    the end of the tilt), as the camera will really take them."""
    detail: str

    @property
    def name(self) -> str:
        """The step's name (connect, stir, sediment, zero, tilt, record, finish)."""
        return self.step.name

    @property
    def avalanche(self) -> int | None:
        """1-based avalanche number, or None for connect/finish."""
        return self.step.avalanche

    @property
    def captures(self) -> int:
        """Frames the step takes (sediment: at most, the looks stop once the pile formed)."""
        return len(self.frame_times_s)


@dataclass(frozen=True)
class Plan:
    """The whole timeline with its totals."""

    steps: tuple[PlannedStep, ...]
    frame_bytes: int

    @property
    def duration_s(self) -> float:
        """Total duration if no record stops early, s."""
        return sum(s.duration_s for s in self.steps)

    @property
    def captures(self) -> int:
        """Total number of frames captured."""
        return sum(s.captures for s in self.steps)

    @property
    def disk_bytes(self) -> int:
        """Estimated size of the run file, bytes (frames plus 1 % for series and metadata)."""
        return int(self.captures * self.frame_bytes * 1.01) + 1_000_000

    def as_dict(self, start: dt.datetime | None = None) -> dict[str, object]:
        """JSON form, with end times if ``start`` is given."""
        rows: list[dict[str, object]] = [
            {
                "avalanche": s.avalanche,
                "step": s.name,
                "start_s": s.start_s,
                "duration_s": s.duration_s,
                "captures": s.captures,
                "frame_times_s": list(s.frame_times_s),
                "detail": s.detail,
            }
            for s in self.steps
        ]
        out: dict[str, object] = {
            "steps": rows,
            "duration_s": self.duration_s,
            "captures": self.captures,
            "frame_bytes": self.frame_bytes,
            "disk_bytes": self.disk_bytes,
        }
        if start is not None:
            out["start"] = start.isoformat(timespec="seconds")
            out["end"] = (start + dt.timedelta(seconds=self.duration_s)).isoformat(
                timespec="seconds"
            )
        return out


def describe(step: Step) -> str:
    """One line saying what ``step`` does."""
    match step:
        case MakeReady():
            return "stage: servo on, reference if needed; camera: configure"
        case Stir():
            return f"{step.turns:+g} turns at {step.speed_deg_s:g} deg/s"
        case Sediment():
            watch = step.watch_interval_s
            look = f", a look every {watch:g} s until the pile formed" if watch else ""
            return f"wait for a flat pile{look}"
        case Zero():
            return "flat-pile frame: drums and roll"
        case Tilt():
            return f"to {step.theta_start_deg:+g} deg at {step.move.speed_deg_s:g} deg/s"
        case Record():
            stop = (
                f", stops early below {step.stop_below_deg:g} deg"
                if step.stop_below_deg is not None
                else ""
            )
            return f"{step.schedule} schedule, first capture at {step.times_s[0]:g} s{stop}"
        case Finish():
            return "stage back to 0 deg"


def record_frame_times_s(times_s: Sequence[float], capture_s: float) -> tuple[float, ...]:
    """When the captures scheduled at ``times_s`` really start: each at its time or when
    the camera has finished the previous one (``capture_s`` later), whichever is later."""
    out: list[float] = []
    free_s = 0.0
    for t in times_s:
        start = max(t, free_s)
        out.append(start)
        free_s = start + capture_s
    return tuple(out)


def plan_steps(steps: Sequence[Step], timing: RigTiming) -> tuple[PlannedStep, ...]:
    """Walk ``steps`` on ``timing`` from a stage at 0° (where a completed run leaves it)."""
    out: list[PlannedStep] = []
    origin_deg = 0.0
    position_deg = origin_deg
    t = 0.0

    def moves_s(moves: Sequence[Move]) -> float:
        nonlocal position_deg
        total = 0.0
        for m in moves:
            target = m.target_deg if m.absolute else origin_deg + m.target_deg
            total += timing.move_s(target - position_deg, m.speed_deg_s)
            position_deg = target
        return total

    for step in steps:
        frames: tuple[float, ...] = ()
        match step:
            case MakeReady():
                duration = timing.make_ready_s
            case Stir():
                duration = moves_s(step.moves)
            case Sediment():
                frames = _watch_times_s(step)
                duration = max(step.duration_s, frames[-1] + timing.capture_s if frames else 0.0)
            case Zero():
                frames = (0.0,)
                duration = timing.capture_s
            case Tilt():
                duration = moves_s((step.move,))
            case Record():
                frames = record_frame_times_s(step.times_s, timing.capture_s)
                duration = frames[-1] + timing.capture_s
            case Finish():
                duration = moves_s((step.move,))
        out.append(PlannedStep(step, t, duration, frames, describe(step)))
        t += duration
    return tuple(out)


def _watch_times_s(step: Sediment) -> tuple[float, ...]:
    """The looks of a watched sediment wait, s from its start (none at its very end)."""
    interval = step.watch_interval_s
    if interval is None:
        return ()
    n = math.ceil(step.duration_s / interval - 1e-9) - 1
    return tuple(k * interval for k in range(1, n + 1))


def make_plan(
    p: Protocol, timing: RigTiming, frame_bytes: int, steps: Sequence[Step] | None = None
) -> Plan:
    """The plan of a run of ``p`` (its steps unless ``steps`` are given) on ``timing``."""
    return Plan(plan_steps(build_steps(p) if steps is None else steps, timing), frame_bytes)


def format_duration(duration_s: float) -> str:
    """Human duration: ``0.19 s``, ``5 min 0 s``, ``48 h 0 min``."""
    if duration_s < 60:
        return f"{duration_s:.3g} s"
    if duration_s < 3600:
        m, s = divmod(round(duration_s), 60)
        return f"{m} min {s} s"
    h, rem = divmod(round(duration_s), 3600)
    return f"{h} h {rem // 60} min"


def format_bytes(n: int) -> str:
    """Human size in decimal units."""
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n} B"


def format_plan(plan: Plan, start: dt.datetime) -> str:
    """The human table of ``labctl plan``."""
    lines = [f"{'#':>3}  {'step':<9} {'starts at':>12}  {'duration':>14}  {'frames':>6}  detail"]
    for s in plan.steps:
        n = "" if s.avalanche is None else str(s.avalanche)
        lines.append(
            f"{n:>3}  {s.name:<9} {format_duration(s.start_s):>12}  "
            f"{format_duration(s.duration_s):>14}  {s.captures:>6}  {s.detail}"
        )
    end = start + dt.timedelta(seconds=plan.duration_s)
    lines.append(
        f"total {format_duration(plan.duration_s)}, {plan.captures} frames, about "
        f"{format_bytes(plan.disk_bytes)} on disk; started now it ends "
        f"{end.isoformat(sep=' ', timespec='minutes')}"
    )
    return "\n".join(lines)
