"""The stage as the engine uses it: retries, reconnects, moves that wait on target.

A stage operation that fails on the link (no reply, a garbled reply, a dropped link) is
retried after an event, reconnecting a dropped link; an on-target flag that never comes
is checked against the position. Refusals (soft limits, speed, servo, reference) and
motion errors end the run. Every motion command goes out under the halt's motion lock, and
none after the stop was requested.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from typing import TypeVar

from drivers.errors import DeviceError, StageConnectionError, StageError, StageTimeoutError
from drivers.stage import Stage
from labctl.clock import Clock
from labctl.engine._halt import Halt
from labctl.engine._interfaces import STAGE_REFUSALS, EngineOptions

T = TypeVar("T")

ON_TARGET_TOLERANCE_DEG = 0.01
"""How far from its target an axis at rest may stand, degrees, for a move to be accepted
when the controller's on-target flag never came (a stuck ``ONT?``)."""


class StagePolicy:
    """``stage`` with the engine's retry and reconnect rules; ``event`` writes the run
    file's events."""

    def __init__(
        self,
        stage: Stage,
        clock: Clock,
        halt: Halt,
        event: Callable[[str], None],
        options: EngineOptions,
    ) -> None:
        self.stage = stage
        self.clock = clock
        self.halt = halt
        self._event = event
        self.options = options
        self.last_deg = 0.0
        """The last stage angle read, degrees."""
        self._failures = 0

    def op(self, what: str, op: Callable[[], T]) -> T:
        """One stage operation, with up to ``stage_retries`` link failures absorbed.

        A refusal or a motion error propagates at once; a dropped link is reconnected
        before the retry. Every failure absorbed is an event in the run file.
        """
        attempt = 0
        while True:
            try:
                return op()
            except STAGE_REFUSALS:
                raise
            except StageError as exc:
                attempt += 1
                if attempt > self.options.stage_retries:
                    raise
                self._event(f"stage {what} failed ({type(exc).__name__}: {exc}); retrying")
                if isinstance(exc, StageConnectionError):
                    self._reconnect()

    def _reconnect(self) -> None:
        """Close and connect again; a connect only reads, so this never references."""
        with contextlib.suppress(DeviceError):
            self.stage.close()
        try:
            self.stage.connect()
        except DeviceError as exc:
            self._event(f"stage reconnect failed: {type(exc).__name__}: {exc}")
            return
        self._event("stage link reconnected")

    def position_deg(self) -> float:
        """The stage angle now, degrees (link failures absorbed)."""
        return self.op("position read", self.stage.position_deg)

    def make_ready(self, announce: Callable[[str], None]) -> None:
        """Servo on and reference if needed (:meth:`Stage.make_ready
        <drivers.stage.Stage.make_ready>`); ``announce`` hears of a reference move before
        the stage turns. A reference move cut short by the operator's stop ends the run
        as interrupted."""
        try:
            ready = self.stage.make_ready(notify=announce)
        except StageError:
            self.halt.checkpoint()  # an interrupt stopped it: say so, not the stage error
            raise
        self._event(f"stage ready: {ready.describe()}")

    def move(self, target_deg: float, speed_deg_s: float | None) -> list[tuple[float, float]]:
        """Move and wait (``None``: the stage's default speed); returns the stage samples
        (clock time, position) around the move."""
        self.halt.checkpoint()
        speed = self.stage.limits.default_speed_deg_s if speed_deg_s is None else speed_deg_s
        start_deg = self.position_deg()
        samples = [(self.clock.now_s(), start_deg)]
        with self.halt.motion_lock:
            if self.halt.stop_sent:
                self.halt.checkpoint()
                raise StageError("the stage was stopped; no further motion is commanded")
            self.op("move", lambda: self.stage.move_to(target_deg, speed))
        self._wait_on_target(target_deg, target_deg - start_deg, speed)
        end_deg = self.position_deg()
        self.last_deg = end_deg
        samples.append((self.clock.now_s(), end_deg))
        self._event(
            f"stage {samples[0][1]:.4f} -> {samples[-1][1]:.4f} deg at {speed:g} deg/s "
            f"in {samples[-1][0] - samples[0][0]:.3f} s",
        )
        return samples

    def _wait_on_target(self, target_deg: float, distance_deg: float, speed_deg_s: float) -> None:
        """Poll the on-target flag (interrupts are served between polls); if it never comes,
        accept an axis at rest within :data:`ON_TARGET_TOLERANCE_DEG` of the target."""
        motion = self.stage.motion
        timeout_s = motion.timeout_s(distance_deg, speed_deg_s)

        def done() -> bool:
            self.halt.checkpoint()
            return self.op("on-target query", self.stage.on_target)

        try:
            motion.wait_until(
                done, self.clock, timeout_s, f"the stage on target at {target_deg:g} deg"
            )
        except StageTimeoutError as exc:
            position = self.position_deg()
            moving = self.op("motion query", self.stage.is_moving)
            if moving or abs(position - target_deg) > ON_TARGET_TOLERANCE_DEG:
                raise
            self._event(
                f"on-target flag not seen ({exc}); the axis is at rest at {position:.4f} deg, "
                f"target {target_deg:.4f} deg: move accepted"
            )

    def angle_for_frame(self, i: int) -> float:
        """The stage angle at capture ``i`` (degrees), NaN when it could not be read (the
        run fails after ``max_consecutive_stage_failures`` in a row)."""
        try:
            position = self.position_deg()
        except STAGE_REFUSALS:
            raise
        except StageError as exc:
            self._failures += 1
            self._event(f"stage angle at capture {i} not read, recorded as NaN: {exc}")
            if self._failures >= self.options.max_consecutive_stage_failures:
                raise
            return math.nan
        self._failures = 0
        self.last_deg = position
        return position
