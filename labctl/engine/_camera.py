"""The camera as the engine uses it: gaps instead of failures, reconnects, retries, and the
backend's own events (reconnects, session recycles …) into the run file's events.

A capture that fails leaves a gap (an event with its cause) and the run goes on; a camera
that went away is reconnected (and configured again) before the next capture. The run fails
only after ``max_consecutive_capture_failures`` in a row of a connected camera, or a camera
away for longer than ``camera_reconnect_timeout_s``.

While the engine waits for the next capture (:meth:`CameraPolicy.idle_until`), the session
is kept awake: after every ``keep_awake_s`` without a capture the backend makes a cheap read
(:meth:`~drivers.camera.Camera.keep_awake`), except in the last :data:`KEEP_AWAKE_GUARD_S`
before a capture. The reads of one gap become one event.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from drivers.camera import Camera, CameraSettings, Frame
from drivers.errors import CameraDisconnectedError, CameraError
from labctl.clock import Clock
from labctl.engine._halt import Halt
from labctl.engine._interfaces import EngineOptions

KEEP_AWAKE_GUARD_S = 5.0
"""No keep-awake read this close before a capture, s (the read must not delay it)."""


class CameraPolicy:
    """``camera`` with the engine's gap and reconnect rules; ``event`` writes the run
    file's events."""

    def __init__(
        self,
        camera: Camera,
        clock: Clock,
        halt: Halt,
        event: Callable[[str], None],
        options: EngineOptions,
    ) -> None:
        self.camera = camera
        self.clock = clock
        self.halt = halt
        self._event = event
        self.options = options
        self.settings = CameraSettings()
        self._lost = False
        self._lost_at_s = 0.0
        self._last_used_s = clock.now_s()
        """When the camera last answered a capture or a keep-awake read, clock s."""
        self._idle_since_s = self._last_used_s
        self._awake_reads = 0
        self._awake_said = ""

    def connect(self, settings: CameraSettings) -> None:
        """Open the session and apply ``settings`` (kept for reconnects)."""
        try:
            self.camera.connect()
            self.settings = settings
            self.camera.configure(settings)
        finally:
            self.record_camera_events()
        self._last_used_s = self._idle_since_s = self.clock.now_s()

    def capture(self) -> Frame:
        """One capture; a camera that went away is reconnected (and configured) first."""
        self.report_keep_awake()
        try:
            if self._lost:
                self.camera.connect()
                self.camera.configure(self.settings)
                self._lost = False
                self._event("camera reconnected and configured")
            try:
                return self.camera.capture()
            except CameraDisconnectedError:
                self._mark_lost()
                raise
        finally:
            self._last_used_s = self._idle_since_s = self.clock.now_s()
            self.record_camera_events()

    def record_camera_events(self) -> None:
        """Write what the camera backend reported (reconnects, session recycles, restarted
        workers …) into the run file's events, one event each."""
        for e in self.camera.pop_events():
            self._event(f"camera {e.kind}: {e.message}")

    def _mark_lost(self) -> None:
        if not self._lost:
            self._lost = True
            self._lost_at_s = self.clock.now_s()

    def idle_until(self, t_target_s: float, tick_s: float = math.inf) -> None:
        """Wait on the clock until ``t_target_s`` (interrupts served), keeping the camera
        session awake on the way."""
        interval_s = self.options.keep_awake_s
        while True:
            due_s = self._last_used_s + interval_s
            if self._lost or due_s > t_target_s - KEEP_AWAKE_GUARD_S:
                self.halt.sleep_until(t_target_s, tick_s)
                return
            self.halt.sleep_until(due_s, tick_s)
            self._keep_awake()

    def _keep_awake(self) -> None:
        try:
            said = self.camera.keep_awake()
        except CameraError as exc:
            self._event(f"camera keep-awake read failed: {type(exc).__name__}: {exc}")
            if isinstance(exc, CameraDisconnectedError):
                self._mark_lost()  # reconnected before the next capture
        else:
            if said:  # "": the backend has nothing to keep awake
                self._awake_reads += 1
                self._awake_said = said
        finally:
            self.record_camera_events()
        self._last_used_s = self.clock.now_s()

    def report_keep_awake(self) -> None:
        """The event of the keep-awake reads since the last capture (if there were any)."""
        if self._awake_reads == 0:
            return
        idle_s = self.clock.now_s() - self._idle_since_s
        self._event(
            f"camera kept awake: {self._awake_reads} read{'s' * (self._awake_reads > 1)} every "
            f"{self.options.keep_awake_s:g} s over {idle_s:.0f} s without a capture "
            f"(last: {self._awake_said})"
        )
        self._awake_reads = 0

    def failed(self, what: str, exc: CameraError, failures: int) -> int:
        """Log a failed capture; return the failures in a row, or raise ``exc`` when the
        run cannot go on."""
        code = "" if exc.code is None else f" {exc.code}"
        self._event(f"{what} failed, gap recorded: {type(exc).__name__}{code}: {exc}")
        failures += 1
        o = self.options
        if failures < o.max_consecutive_capture_failures:
            return failures
        if self._lost:
            away_s = self.clock.now_s() - self._lost_at_s
            if away_s < o.camera_reconnect_timeout_s:
                return failures
        raise exc

    def capture_with_retries(self, what: str) -> Frame:
        """A frame outside the record schedule (zero, watch), tried until it comes (with
        ``capture_retry_wait_s`` between attempts) or the camera is given up."""
        failures = 0
        while True:
            self.halt.checkpoint()
            try:
                return self.capture()
            except CameraError as exc:
                failures = self.failed(f"{what} attempt {failures + 1}", exc, failures)
            self.halt.sleep_until(self.clock.now_s() + self.options.capture_retry_wait_s)
