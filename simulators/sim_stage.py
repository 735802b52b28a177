"""A simulated PI M-660 on a C-867: the :class:`~drivers.stage.Stage` interface over the
in-process controller model.

:class:`SimStage` is a thin stage over :class:`~simulators.c867_model.C867Model`, the same
controller rules the emulator serves over the wire (no GCS text in between): it powers up
unreferenced with the servo off, refuses moves with the servo off
(:class:`~drivers.errors.ServoOffError`) or unreferenced
(:class:`~drivers.errors.NotReferencedError`), both GCS code 5, references in a configurable
time on the clock (ending at the reference value, param 0x16), halts with the deceleration on
``stop``, and a motion error stops the axis at once with the servo off (raised as
:class:`~drivers.errors.MotionError` by the next call). Faults are the C-867's
(:class:`~simulators.faults.C867Faults`); each call counts as the command the C-867 driver
sends for it (``MOV`` for a move, ``ONT?`` for on-target, ``FRF`` for a reference …).

State that changes "by itself" (end of referencing) is evaluated lazily on the clock at the
next call, so the simulation runs as fast as a :class:`~labctl.clock.VirtualClock` allows.
Angles are degrees, speeds deg/s, times seconds on the injected clock.
"""

from __future__ import annotations

import threading
from typing import Protocol

from drivers.errors import (
    MotionError,
    NotReferencedError,
    ServoOffError,
    SpeedLimitError,
    StageConnectionError,
)
from drivers.stage import MotionLogic, Stage, StageIdentity, StageLimits
from labctl.clock import Clock
from simulators.c867_model import (
    E_MOTION_ERROR,
    E_MOVE_WITHOUT_REF_OR_SERVO,
    C867Config,
    C867Model,
    GcsError,
    SimTimingSection,
)
from simulators.faults import C867Faults, C867FaultScript
from simulators.kinematics import AxisKinematics

MOTION_ERROR_CODE = E_MOTION_ERROR
"""GCS code of a motion error (following error too large, servo switched off)."""


class SimStageSection(Protocol):
    """The lab file's ``[stage]`` fields the simulated stage reads."""

    @property
    def force_reference(self) -> bool: ...
    def limits(self) -> StageLimits: ...


class SimStage(Stage):
    """Simulated M-660 rotation stage: a :class:`Stage` over a :class:`C867Model`.

    ``kinematics`` may be shared with the drum world, which then sees every move; if it is
    omitted, the stage makes its own on ``clock`` at ``power_up_position_deg``. The stage
    sets the kinematics' acceleration and deceleration to those of ``limits`` so that moves
    take exactly the time :class:`~drivers.stage.MotionLogic` predicts.

    ``reference_duration_s`` is the simulated duration of a reference move; referencing
    sets the position to the reference value (0) without turning the axis in the
    kinematics, i.e. the reference switch is assumed at the power-up position.
    ``settling_time_s`` is the controller's settling time (param 0x3F) after the end of a
    move before the axis reports on target. ``faults`` are struck at the commands the calls
    stand for; the wire kinds (silence, garbage, late) need the emulated C-867 and are
    refused with :class:`ValueError`.
    """

    def __init__(
        self,
        clock: Clock | None = None,
        limits: StageLimits | None = None,
        *,
        kinematics: AxisKinematics | None = None,
        faults: C867Faults | None = None,
        reference_duration_s: float = 0.5,
        settling_time_s: float = 0.0,
        power_up_position_deg: float = 0.0,
        motion: MotionLogic | None = None,
    ) -> None:
        if clock is None:
            if kinematics is None:
                raise ValueError("SimStage needs a clock or a kinematics (which has one)")
            clock = kinematics.clock
        limits = limits if limits is not None else StageLimits()
        super().__init__(limits, clock, motion)
        if reference_duration_s < 0 or settling_time_s < 0:
            raise ValueError("reference and settling durations must be >= 0 s")
        if kinematics is None:
            kinematics = AxisKinematics(
                clock,
                power_up_position_deg,
                limits.acceleration_deg_s2,
                limits.deceleration_deg_s2,
            )
        else:
            kinematics.accel_deg_s2 = limits.acceleration_deg_s2
            kinematics.decel_deg_s2 = limits.deceleration_deg_s2
        self.kinematics = kinematics
        self.reference_duration_s = float(reference_duration_s)
        self.settling_time_s = float(settling_time_s)
        self._faults = C867FaultScript(faults) if faults is not None else None
        self.model = C867Model(
            clock,
            kinematics,
            C867Config(
                reference_duration_s=self.reference_duration_s,
                settling_time_s=self.settling_time_s,
            ),
            self._faults,
        )
        if self._faults is not None:
            self._faults.attach(self.model, _Link(self))
        self._lock = threading.RLock()
        self._connected = False

    @classmethod
    def from_section(
        cls,
        stage: SimStageSection,
        sim: SimTimingSection,
        kinematics: AxisKinematics,
        faults: C867Faults | None = None,
    ) -> SimStage:
        """The simulated stage the lab describes, turning ``kinematics`` (on its clock):
        ``[stage]`` soft limits, speeds and ``force_reference``, ``[sim]``
        ``reference_duration_s``, the lab's C-867 ``faults``."""
        stage_ = cls(
            kinematics.clock,
            stage.limits(),
            kinematics=kinematics,
            reference_duration_s=sim.reference_duration_s,
            faults=faults,
        )
        stage_.force_reference = stage.force_reference
        return stage_

    # -- lifecycle ---------------------------------------------------------------------
    def connect(self) -> None:
        """Open the (simulated) link; reads nothing and changes nothing on the axis."""
        with self._lock:
            self._connected = True

    def close(self) -> None:
        """Close the link; the axis keeps its state (as a controller left powered on)."""
        with self._lock:
            self._connected = False

    def identity(self) -> StageIdentity:
        """Identity with backend ``"sim"``."""
        with self._lock:
            self._check("*IDN?")
            return StageIdentity(
                backend="sim",
                model="C-867.160 (simulated)",
                serial="SIM-0001",
                firmware="sim",
                stage="M-660.55",
                extra={"reference_duration_s": f"{self.reference_duration_s:g}"},
            )

    def faults_injected(self) -> dict[str, int]:
        """Scripted faults struck so far, by ``"c867 <kind>"``."""
        return self._faults.injected() if self._faults is not None else {}

    # -- internal state ------------------------------------------------------------------
    def _check(self, command: str) -> None:
        """Send ``command`` to the model (faults strike), then raise for a dropped link or a
        motion error the controller recorded (lock held)."""
        if not self._connected:
            raise StageConnectionError("simulated stage is not connected")
        self.model.received(command)
        if not self._connected:
            raise StageConnectionError(f"simulated stage: link dropped at {command}")
        if self.model.error_code == E_MOTION_ERROR:
            self.model.take_error()
            raise MotionError(
                "motion error: position error too large, servo switched off "
                f"(GCS {MOTION_ERROR_CODE}) at {self.model.position_deg():.4f} deg",
                code=MOTION_ERROR_CODE,
            )

    # -- state -------------------------------------------------------------------------
    def set_servo(self, on: bool) -> None:
        """Switch the closed loop; switching it off stops the axis where it is."""
        with self._lock:
            self._check("SVO")
            self.model.set_servo(bool(on))

    def servo_on(self) -> bool:
        with self._lock:
            self._check("SVO?")
            return self.model.servo_on

    def reference(self, timeout_s: float = 60.0) -> None:
        """Reference (FRF): takes ``reference_duration_s`` on the clock, then position = 0.

        Raises :class:`ServoOffError` (code 5) with the servo off,
        :class:`StageTimeoutError` if ``timeout_s`` is shorter than the reference move, and
        :class:`StageError` when a stop aborts it.
        """
        with self._lock:
            self._check("FRF")
            try:
                self.model.reference()
            except GcsError as refused:
                raise ServoOffError(
                    f"cannot reference with the servo off (GCS {refused.code})", code=refused.code
                ) from None
            stops = self._stop_count
        self._wait_referenced(timeout_s, stops)

    def is_referenced(self) -> bool:
        with self._lock:
            self._check("FRF?")
            return self.model.referenced

    def is_referencing(self) -> bool:
        """True while a reference move is running."""
        with self._lock:
            self._check("#7")
            return self.model.referencing

    def position_deg(self) -> float:
        with self._lock:
            self._check("POS?")
            return self.model.position_deg()

    def target_deg(self) -> float:
        """The commanded target."""
        with self._lock:
            self._check("MOV?")
            return self.model.target_deg()

    def is_moving(self) -> bool:
        with self._lock:
            self._check("#5")
            return self.model.moving()

    def on_target(self) -> bool:
        """Servo on, at rest on the target for at least the settling time (ONT?)."""
        with self._lock:
            self._check("ONT?")
            return self.model.on_target()

    def stop(self) -> None:
        """Halt with the deceleration; aborts a reference move (which stays unreferenced)."""
        with self._lock:
            self._check("HLT")
            self.model.halt()
            self.model.take_error()  # error 10 acknowledges the halt, as the driver reads it
            self._count_stop()

    def _start_move(self, target_deg: float, speed_deg_s: float) -> None:
        with self._lock:
            if speed_deg_s > self.limits.max_speed_deg_s:
                raise SpeedLimitError(f"speed {speed_deg_s:g} deg/s above the maximum")
            self._check("MOV")
            try:
                self.model.move_to([target_deg], speed_deg_s)
            except GcsError as refused:
                if refused.code != E_MOVE_WITHOUT_REF_OR_SERVO:
                    raise
                if not self.model.servo_on:
                    raise ServoOffError("move refused: servo is off (GCS 5)", code=5) from None
                raise NotReferencedError(
                    "move refused: axis is not referenced (GCS 5)", code=5
                ) from None


class _Link:
    """The simulated stage's in-process link, where a scripted ``disconnect`` lands."""

    def __init__(self, stage: SimStage) -> None:
        self._stage = stage

    def disconnect(self) -> None:
        self._stage._connected = False
