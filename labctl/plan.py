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
from dataclasses import dataclass, replace

from drivers.stage import MotionLogic
from labctl.lab import Lab
from labctl.predict import design_warnings
from labctl.protocol import Protocol, pile_model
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

FAST_REGIME_MIN_FRAMES = 5
"""Frames a record should take during the fast avalanche (θ_start → θ_c) at least: fewer
cannot show the shape of its law."""

REFERENCE_MOVE_S = 5.0
"""Typical time of the C-867's FRF reference move (estimate; it depends on the start angle)."""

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
            capture_s=lab.camera.capture_cycle_s,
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
    fast_regime_s: float | None = None
    """Records: how long the fast avalanche lasts after the tilt (θ_start → θ_c), s (None
    for other steps, 0 when θ_start is below θ_c)."""

    @property
    def fast_regime_frames(self) -> int:
        """Frames of a record taken during its fast regime."""
        if self.fast_regime_s is None:
            return 0
        return sum(1 for t in self.frame_times_s if t < self.fast_regime_s)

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
    warnings: tuple[str, ...] = ()
    """What will not go as the protocol intends on this rig (one line each)."""

    @property
    def duration_s(self) -> float:
        """Total duration if no record stops early, s."""
        return sum(s.duration_s for s in self.steps)

    @property
    def captures(self) -> int:
        """Total number of frames captured."""
        return sum(s.captures for s in self.steps)

    @property
    def record_frame_times_s(self) -> tuple[float, ...]:
        """When the captures of a record are taken, s after its tilt (every record of a
        series has the same schedule); empty without a record."""
        for s in self.steps:
            if isinstance(s.step, Record):
                return s.frame_times_s
        return ()

    @property
    def disk_bytes(self) -> int:
        """Estimated size of the run file, bytes (frames plus 1 % for series and metadata)."""
        return int(self.captures * self.frame_bytes * 1.01) + 1_000_000

    def as_dict(self, start: dt.datetime | None = None) -> dict[str, object]:
        """JSON form, with end times if ``start`` is given."""
        rows: list[dict[str, object]] = []
        for s in self.steps:
            row: dict[str, object] = {
                "avalanche": s.avalanche,
                "step": s.name,
                "start_s": s.start_s,
                "duration_s": s.duration_s,
                "captures": s.captures,
                "frame_times_s": list(s.frame_times_s),
                "detail": s.detail,
            }
            if s.fast_regime_s is not None:
                row["fast_regime_s"] = s.fast_regime_s
                row["fast_regime_frames"] = s.fast_regime_frames
            rows.append(row)
        out: dict[str, object] = {
            "steps": rows,
            "duration_s": self.duration_s,
            "captures": self.captures,
            "frame_bytes": self.frame_bytes,
            "disk_bytes": self.disk_bytes,
            "warnings": list(self.warnings),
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
    """The plan of a run of ``p`` (its steps unless ``steps`` are given) on ``timing``:
    the records' fast regimes from the protocol's physics, and the warnings."""
    if steps is None:
        steps = build_steps(p, capture_cycle_s=timing.capture_s)
    model = pile_model(p)
    planned: list[PlannedStep] = []
    theta_deg = 0.0
    for s in plan_steps(steps, timing):
        if isinstance(s.step, Tilt):
            theta_deg = s.step.theta_start_deg
        elif isinstance(s.step, Record):
            fast_s = model.fast_phase_duration_s(math.radians(theta_deg))
            s = replace(s, fast_regime_s=fast_s)
            s = replace(s, detail=f"{s.detail}; {_frames_summary(s, timing.capture_s)}")
        planned.append(s)
    return Plan(tuple(planned), frame_bytes, plan_warnings(p, planned, timing))


def _frames_summary(s: PlannedStep, cycle_s: float) -> str:
    """When a record's frames are taken, in a few words."""
    t = s.frame_times_s
    fast = f"{s.fast_regime_frames} in the fast regime (first {s.fast_regime_s or 0.0:.3g} s)"
    text = f"{len(t)} frames, {fast}"
    dense = 0
    while dense + 1 < len(t) and t[dense + 1] - t[dense] <= cycle_s * (1 + 1e-6):
        dense += 1
    if dense >= 2:
        text += f", back to back every {cycle_s:g} s until {format_duration(t[dense])}"
    return f"{text}, the last at {format_duration(t[-1])}"


def plan_warnings(
    p: Protocol, planned: Sequence[PlannedStep], timing: RigTiming
) -> tuple[str, ...]:
    """A schedule faster than the camera, too few frames in a fast regime, a record past
    the sample's lifetime, and the physics warnings of :func:`labctl.predict.design_warnings`
    (a tilt not above θ_c, no logarithmic regime): one line each."""
    out: list[str] = []
    cycle_s = timing.capture_s
    for s in planned:
        step = s.step
        if not isinstance(step, Record):
            continue
        where = f"record {step.avalanche}"
        late = [real - want for real, want in zip(s.frame_times_s, step.times_s, strict=True)]
        n_late = sum(1 for d in late if d > 1e-6)
        if n_late:
            spacing = p.record.min_interval_s
            why = "" if spacing is None else f" (record.min_interval_s = {spacing:g} s)"
            out.append(
                f"{where}: {n_late} of {len(late)} captures are scheduled closer together than "
                f"the camera's {cycle_s:g} s capture cycle{why}: they are taken up to "
                f"{format_duration(max(late))} late"
            )
        last_s = s.frame_times_s[-1]
        if last_s > p.record.duration_s * (1 + 1e-9):
            out.append(
                f"{where}: {len(late)} captures at least {cycle_s:g} s apart do not fit in "
                f"record.duration_s = {p.record.duration_s:g} s: the last is taken at "
                f"{format_duration(last_s)}"
            )
        fast_s = s.fast_regime_s or 0.0
        n_fast = s.fast_regime_frames
        if fast_s > 0 and n_fast < FAST_REGIME_MIN_FRAMES:
            best = _most_frames_within(fast_s, p.record.first_s, cycle_s)
            fix = (
                f"the camera's {cycle_s:g} s cycle allows {best} at most"
                if best < FAST_REGIME_MIN_FRAMES
                else f"as densely as the camera allows it would get {best}: drop "
                "record.min_interval_s or lower record.first_s"
            )
            out.append(
                f"{where}: {n_fast} frames in the fast regime (θ_start → θ_c = "
                f"{p.theta_c_deg:g} deg in {fast_s:.3g} s), fewer than "
                f"{FAST_REGIME_MIN_FRAMES}; {fix}"
            )
        lifetime_s = p.sample.lifetime_s
        record_end_s = s.start_s + s.duration_s
        if record_end_s > lifetime_s:
            after = sum(1 for t in s.frame_times_s if s.start_s + t > lifetime_s)
            out.append(
                f"{where} ends {format_duration(record_end_s)} after the run starts, past the "
                f"sample's lifetime of {format_duration(lifetime_s)} (sample.lifetime_s): "
                f"{after} of its frames come later"
            )
    out.extend(design_warnings(p))
    return tuple(out)


def _most_frames_within(duration_s: float, first_s: float, cycle_s: float) -> int:
    """Captures a camera of ``cycle_s`` can start before ``duration_s``, from ``first_s``."""
    if first_s >= duration_s:
        return 0
    if cycle_s <= 0:
        return FAST_REGIME_MIN_FRAMES
    return math.ceil((duration_s - first_s) / cycle_s - 1e-9)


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
    lines.extend(f"warning: {w}" for w in plan.warnings)
    return "\n".join(lines)
