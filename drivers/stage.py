"""The rotation-stage interface and the motion logic every stage shares.

A backend subclasses :class:`Stage` and implements the small set of ``_``-prefixed
transport methods; the public methods (``move_to``, ``move_by``, ``wait_on_target``) are
written once here, so soft limits, the speed limit, the timeout computed from distance and
speed, and the waiting loop are identical for the real C-867 and the simulated stage.

Angles are degrees, speeds degrees per second, times seconds. A positive angle turns the
sample counter-clockwise as the camera sees it (which makes a pile's free surface rise
towards the right of the image: θ > 0).
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

from drivers.errors import (
    NotReferencedError,
    SoftLimitError,
    SpeedLimitError,
    StageError,
    StageTimeoutError,
)
from drivers.identity import flat_identity
from labctl.clock import Clock

M660_MAX_SPEED_DEG_S = 720.0
"""Maximum closed-loop velocity of the PI M-660 rotation stage."""


@dataclass(frozen=True)
class StageLimits:
    """What the stage may be asked to do; checked before any byte is sent.

    ``min_deg``/``max_deg`` are soft travel limits (the M-660 turns without end, so these are
    the lab's choice), ``max_speed_deg_s`` the stage's maximum velocity,
    ``acceleration_deg_s2``/``deceleration_deg_s2`` the ramp used to predict move durations.
    """

    min_deg: float = -7200.0
    max_deg: float = 7200.0
    max_speed_deg_s: float = M660_MAX_SPEED_DEG_S
    default_speed_deg_s: float = 90.0
    acceleration_deg_s2: float = 5000.0
    deceleration_deg_s2: float = 5000.0

    def __post_init__(self) -> None:
        if not self.min_deg < self.max_deg:
            raise ValueError(
                f"soft limits must satisfy min < max, got {self.min_deg}, {self.max_deg}"
            )
        if not 0 < self.max_speed_deg_s <= M660_MAX_SPEED_DEG_S:
            raise ValueError(
                f"max speed must be in (0, {M660_MAX_SPEED_DEG_S}] deg/s, "
                f"got {self.max_speed_deg_s}"
            )
        if not 0 < self.default_speed_deg_s <= self.max_speed_deg_s:
            raise ValueError(f"default speed must be in (0, max], got {self.default_speed_deg_s}")
        if self.acceleration_deg_s2 <= 0 or self.deceleration_deg_s2 <= 0:
            raise ValueError("acceleration and deceleration must be > 0")


@dataclass(frozen=True)
class StageIdentity:
    """Who the stage says it is: controller model, serial, firmware, the stage itself."""

    backend: str
    model: str
    serial: str = ""
    firmware: str = ""
    stage: str = ""
    extra: Mapping[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, str]:
        """Flat string mapping, for run files and JSON."""
        return flat_identity(self)


def trapezoid_duration_s(
    distance_deg: float, speed_deg_s: float, accel_deg_s2: float, decel_deg_s2: float
) -> float:
    """Duration of a trapezoidal (or triangular) move from rest to rest, s."""
    d = abs(distance_deg)
    if d == 0:
        return 0.0
    ramp_d = speed_deg_s**2 / (2 * accel_deg_s2) + speed_deg_s**2 / (2 * decel_deg_s2)
    if d >= ramp_d:
        return speed_deg_s / accel_deg_s2 + speed_deg_s / decel_deg_s2 + (d - ramp_d) / speed_deg_s
    # Triangular profile: peak speed v with v²/2a + v²/2d = distance.
    v = math.sqrt(2 * d / (1 / accel_deg_s2 + 1 / decel_deg_s2))
    return v / accel_deg_s2 + v / decel_deg_s2


@dataclass(frozen=True)
class MotionLogic:
    """Limit checks, move-duration prediction, timeouts and waiting, shared by all stages."""

    limits: StageLimits
    timeout_factor: float = 1.5
    """Allowed duration = factor × predicted duration + margin."""
    timeout_margin_s: float = 2.0
    poll_interval_s: float = 0.01
    """On-target poll interval (pitools' 0.1 s default wastes up to 0.1 s per move)."""

    def check_target(self, target_deg: float) -> None:
        """Raise :class:`SoftLimitError` unless ``target_deg`` is finite and within limits."""
        if not math.isfinite(target_deg):
            raise SoftLimitError(f"target {target_deg!r} deg is not a finite number")
        lim = self.limits
        if not lim.min_deg <= target_deg <= lim.max_deg:
            raise SoftLimitError(
                f"target {target_deg:g} deg is outside the soft limits "
                f"[{lim.min_deg:g}, {lim.max_deg:g}] deg"
            )

    def resolve_speed(self, speed_deg_s: float | None) -> float:
        """The speed to use: ``speed_deg_s`` or the default; :class:`SpeedLimitError` if unsafe."""
        speed = self.limits.default_speed_deg_s if speed_deg_s is None else speed_deg_s
        if not math.isfinite(speed) or speed <= 0:
            raise SpeedLimitError(f"speed {speed!r} deg/s must be a positive number")
        if speed > self.limits.max_speed_deg_s:
            raise SpeedLimitError(
                f"speed {speed:g} deg/s is above the stage maximum "
                f"{self.limits.max_speed_deg_s:g} deg/s"
            )
        return speed

    def move_duration_s(self, distance_deg: float, speed_deg_s: float) -> float:
        """Predicted duration of a move of ``distance_deg`` at ``speed_deg_s``, s."""
        return trapezoid_duration_s(
            distance_deg,
            speed_deg_s,
            self.limits.acceleration_deg_s2,
            self.limits.deceleration_deg_s2,
        )

    def timeout_s(self, distance_deg: float, speed_deg_s: float) -> float:
        """How long to wait for a move before declaring a timeout, s."""
        return self.timeout_factor * self.move_duration_s(distance_deg, speed_deg_s) + (
            self.timeout_margin_s
        )

    def wait_until(
        self,
        done: Callable[[], bool],
        clock: Clock,
        timeout_s: float,
        what: str = "stage on target",
    ) -> None:
        """Poll ``done()`` on ``clock`` every ``poll_interval_s`` until true, else time out."""
        deadline = clock.now_s() + timeout_s
        while not done():
            now = clock.now_s()
            if now >= deadline:
                raise StageTimeoutError(f"timed out after {timeout_s:.3g} s waiting for {what}")
            clock.sleep_s(min(self.poll_interval_s, deadline - now))


@dataclass(frozen=True)
class Readiness:
    """What :meth:`Stage.make_ready` found and did."""

    servo_was_on: bool
    was_referenced: bool
    referenced_now: bool
    """True when a reference move (FRF) ran: the axis turned to its reference switch."""
    position_deg: float
    """Position once ready, degrees."""

    def describe(self) -> str:
        """One line: what was found and done."""
        servo = "servo was on" if self.servo_was_on else "servo switched on"
        if self.referenced_now:
            ref = "reference move (FRF) run" + (
                " (forced; it was referenced)" if self.was_referenced else ""
            )
        else:
            ref = "already referenced"
        return f"{servo}, {ref}, at {self.position_deg:.4f} deg"


class Stage(ABC):
    """A one-axis rotation stage (PI M-660 on a C-867, or a simulation of it).

    Subclasses implement the ``_`` methods; they receive only validated arguments. Moves are
    non-blocking: ``move_to`` returns once the controller accepted the target; call
    ``wait_on_target`` to wait for the end of the move.

    Motion only when asked: :meth:`connect` of every backend opens the link and reads the
    state, nothing else (no servo switching, no referencing, no setting that changes the
    controller). The one operation that may turn the axis without a target being given is
    :meth:`make_ready` (servo on, reference when needed), which only the operator's
    ``stage reference``/``stage move`` and a run call.
    """

    force_reference: bool = False
    """Reference in :meth:`make_ready` even when the axis already is (the lab's choice)."""
    reference_timeout_s: float = 60.0
    """How long a reference move may take, s."""

    def __init__(
        self, limits: StageLimits, clock: Clock, motion: MotionLogic | None = None
    ) -> None:
        self.limits = limits
        self.clock = clock
        self.motion = motion if motion is not None else MotionLogic(limits)
        self._last_move: tuple[float, float] | None = None  # (distance_deg, speed_deg_s)
        self._stops = 0
        """Stops sent so far (:meth:`_count_stop`); a reference wait ends on a new one."""

    # -- lifecycle ---------------------------------------------------------------------
    @abstractmethod
    def connect(self) -> None:
        """Open the link to the controller (idempotent)."""

    @abstractmethod
    def close(self) -> None:
        """Close the link (idempotent; never raises for an already closed stage)."""

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc is not None:
                self.stop()
        except StageError:
            pass
        finally:
            self.close()

    @abstractmethod
    def identity(self) -> StageIdentity:
        """Controller and stage identity as the device reports it."""

    # -- state -------------------------------------------------------------------------
    @abstractmethod
    def set_servo(self, on: bool) -> None:
        """Switch the closed loop on or off."""

    @abstractmethod
    def servo_on(self) -> bool:
        """True when the closed loop is on."""

    @abstractmethod
    def reference(self, timeout_s: float = 60.0) -> None:
        """Run the reference move (FRF) and wait until the axis reports referenced."""

    @abstractmethod
    def is_referenced(self) -> bool:
        """True once the axis has been referenced."""

    @abstractmethod
    def position_deg(self) -> float:
        """Current (measured) position, degrees."""

    @abstractmethod
    def target_deg(self) -> float:
        """Commanded target, degrees."""

    @abstractmethod
    def is_moving(self) -> bool:
        """True while the axis is in motion."""

    @abstractmethod
    def on_target(self) -> bool:
        """True when the closed loop has settled on the target."""

    @abstractmethod
    def stop(self) -> None:
        """Halt all motion now (smooth halt, abrupt stop as fallback). Must not raise for
        an expected 'stopped by command' acknowledgement."""

    @abstractmethod
    def _start_move(self, target_deg: float, speed_deg_s: float) -> None:
        """Send the validated velocity and absolute target to the device."""

    def _count_stop(self) -> None:
        """Backends call this once their :meth:`stop` went out, under their link lock."""
        self._stops += 1

    @property
    def _stop_count(self) -> int:
        """Stops sent so far; a backend reads it under its link lock as it starts a
        reference move, and hands it to :meth:`_wait_referenced`."""
        return self._stops

    def _wait_referenced(self, timeout_s: float, stops_at_start: int) -> None:
        """After a backend started the reference move: poll :meth:`is_referenced` on the
        clock until it reads true. A stop sent after the start (Ctrl-C, ``stage stop``)
        aborts the reference move, so the wait ends at the next poll with
        :class:`StageError`; a timeout stops the axis and raises
        :class:`StageTimeoutError`."""

        def done() -> bool:
            if self._stops != stops_at_start:
                raise StageError("the reference move was stopped before the axis was referenced")
            return self.is_referenced()

        try:
            self.motion.wait_until(done, self.clock, timeout_s, "referencing (FRF)")
        except StageTimeoutError:
            with contextlib.suppress(StageError):
                self.stop()
            raise

    def _prepare_axis(self) -> None:  # noqa: B027 - a hook; most backends need nothing
        """Backend settings :meth:`make_ready` applies before the servo goes on; they must
        not move the axis (the C-867: reference mode, the lab's ramp). Default: none."""

    # -- making the axis ready, written once ---------------------------------------------
    def make_ready(
        self,
        *,
        force_reference: bool | None = None,
        notify: Callable[[str], None] | None = None,
    ) -> Readiness:
        """Make the axis ready for moves: servo on, then reference unless already referenced.

        The only operation that turns the axis without a target. ``force_reference`` (default
        :attr:`force_reference`) references even a referenced axis. ``notify`` receives one
        line *before* a reference move starts, so the operator (and a run file) learns that
        the stage is about to turn. Raises :class:`NotReferencedError` if the axis still
        reads unreferenced afterwards.
        """
        force = self.force_reference if force_reference is None else force_reference
        self._prepare_axis()
        servo_was_on = self.servo_on()
        if not servo_was_on:
            self.set_servo(True)
        was_referenced = self.is_referenced()
        referenced_now = force or not was_referenced
        if referenced_now:
            if notify is not None:
                why = "reference forced by the lab" if was_referenced else "axis not referenced"
                notify(
                    f"{why}: running the reference move (FRF) from "
                    f"{self.position_deg():.4f} deg; the stage turns to its reference switch"
                )
            self.reference(self.reference_timeout_s)
            if not self.is_referenced():
                raise NotReferencedError(
                    "the reference move ended but the axis still reads unreferenced", code=5
                )
        return Readiness(servo_was_on, was_referenced, referenced_now, self.position_deg())

    # -- motion, written once ------------------------------------------------------------
    def move_to(self, angle_deg: float, speed_deg_s: float | None = None) -> None:
        """Start an absolute move to ``angle_deg`` at ``speed_deg_s`` (default speed if None).

        Raises :class:`SoftLimitError` or :class:`SpeedLimitError` before anything is sent.
        """
        speed = self.motion.resolve_speed(speed_deg_s)
        self.motion.check_target(angle_deg)
        distance = angle_deg - self.position_deg()
        self._start_move(angle_deg, speed)
        self._last_move = (distance, speed)

    def move_by(self, delta_deg: float, speed_deg_s: float | None = None) -> None:
        """Start a move by ``delta_deg`` relative to the current target."""
        if not math.isfinite(delta_deg):
            raise SoftLimitError(f"relative move {delta_deg!r} deg is not a finite number")
        self.move_to(self.target_deg() + delta_deg, speed_deg_s)

    def wait_on_target(self, timeout_s: float | None = None) -> None:
        """Block (on the stage's clock) until on target.

        The default timeout is computed from the last move's distance and speed.
        """
        if timeout_s is None:
            distance, speed = self._last_move or (0.0, self.limits.default_speed_deg_s)
            timeout_s = self.motion.timeout_s(distance, speed)
        self.motion.wait_until(self.on_target, self.clock, timeout_s)

    def move_and_wait(self, angle_deg: float, speed_deg_s: float | None = None) -> None:
        """``move_to`` then ``wait_on_target`` with the computed timeout."""
        self.move_to(angle_deg, speed_deg_s)
        self.wait_on_target()
