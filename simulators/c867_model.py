"""The PI C-867 with one M-660 axis as an in-process model: the controller's rules, once.

:class:`C867Model` holds what the controller is — servo, reference mode and state, the
reference move, the error register, the parameter table, on-target and motion-error rules —
on an :class:`~simulators.kinematics.AxisKinematics` on the injected clock. It speaks no
GCS text: :class:`simulators.c867.C867Controller` parses GCS lines into calls of this model
(and serves it over a pty or TCP with :class:`~simulators.c867.C867Emulator`), and
:class:`simulators.sim_stage.SimStage` calls it directly as a :class:`~drivers.stage.Stage`.
Both therefore follow the same rules: a motion error stops the axis abruptly and drops the
servo, the reference move ends at the value of parameter 0x16, a refused move raises GCS
error 5, and so on.

A refused operation raises :class:`GcsError` with the controller's error code (the GCS
layer stores it in the error register, the simulated stage raises the matching driver
error); events that happen by themselves (the end of a reference move, a scheduled motion
error) are brought up to date on the clock at every call. Faults scripted for a run
(:class:`~simulators.faults.C867Faults`) are struck by :meth:`C867Model.received`, called
with every command the controller receives before it acts on it.

Units: degrees, deg/s, deg/s², seconds on the injected clock. Thread-safe: one lock
(:attr:`C867Model.lock`, re-entrant) guards the state.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Literal, Protocol

from drivers.stage import M660_MAX_SPEED_DEG_S
from labctl.clock import Clock
from simulators.faults import C867FaultScript
from simulators.kinematics import AxisKinematics

# GCS error codes the controller uses.
E_SYNTAX = 1
E_UNKNOWN_COMMAND = 2
E_MOVE_WITHOUT_REF_OR_SERVO = 5
E_POS_OUT_OF_LIMITS = 7
E_STOPPED = 10
E_INVALID_AXIS = 15
E_PARAM_OUT_OF_RANGE = 17
E_PARAM_COUNT = 24
E_INVALID_REAL = 25
E_NOT_ALLOWED_FOR_STAGE = 34
E_UNKNOWN_PARAMETER = 54
E_MOTION_ERROR = -1024

# Parameter ids (C-863/C-867 family, see spec §5.7).
P_MAX_VELOCITY = 0x0A
P_ACCELERATION = 0x0B
P_DECELERATION = 0x0C
P_HAS_REFERENCE = 0x14
P_TRAVEL_POSITIVE = 0x15
P_REFERENCE_VALUE = 0x16
P_TRAVEL_NEGATIVE = 0x30
P_NO_LIMIT_SWITCHES = 0x32
P_STAGE_NAME = 0x3C
P_SETTLING_TIME = 0x3F
P_VELOCITY = 0x49
P_MAX_ACCELERATION = 0x4A
P_MAX_DECELERATION = 0x4B
P_REFERENCE_VELOCITY = 0x50
P_ON_TARGET_WINDOW = 0x406
P_UNIT = 0x07000601

ParamType = Literal["INT", "FLOAT", "CHAR"]
ParamValue = int | float | str


@dataclass(frozen=True)
class C867Config:
    """How the modelled controller is set up; every field is a documented assumption.

    The real unit's values (IDN text, stage name, TMN/TMX, VEL/ACC/DEC and their maxima,
    settling time) are open questions of the spec; read them on the rig and copy them here.

    * ``travel_min_deg``/``travel_max_deg``: TMN?/TMX? (params 0x30, 0x15). The M-660 turns
      without end, so the defaults are huge and the position is never wrapped.
    * ``acceleration_deg_s2``/``deceleration_deg_s2``: the ramp of the axis the controller
      makes when it is given no kinematics (a shared one keeps its own ramp, which ACC/DEC
      then change). The maxima are params 0x4A/0x4B.
    * ``settling_time_s``: param 0x3F, time at rest before ONT? reads 1.
    * ``reference_duration_s``: how long FRF keeps the controller busy (#7 reads 0xB0, #5
      reads moving). Referencing does not turn the axis in the kinematics: the reference
      switch is assumed at the power-up position, and at the end the position is set to
      param 0x16 (``reference_position_deg``).
    * ``reply_to_bad_axis``: a query naming a bad axis sets error 15 and, by default, sends
      nothing (pipython then waits out its timeout); ``True`` answers ``<axis>=0`` lines so
      that fast tests get the error from the next ``ERR?`` instead.
    * ``velocity_error_code``: VEL/ACC/DEC out of range (17, "parameter out of range"; the
      real code may be 8 "velocity out of limits").
    * ``pos_refused_error_code``: ``POS`` with RON=1 (unknown on the real unit; 34
      "command not allowed for selected stage(s)").
    * ``disabled_commands``: mnemonics (``"HLT"``, ``"#7"`` …) this firmware lacks: they are
      left out of HLP? and answered as unknown (error 2), e.g. to exercise a fallback.
    """

    idn: str = "(c)2019 Physik Instrumente (PI) GmbH & Co. KG, C-867.160, 0000000000, 01.022"
    firmware_lines: tuple[str, ...] = ("FW_ARM: V01.022", "labctl C-867 emulator: 1.0")
    stage_name: str = "M-660.55"
    travel_min_deg: float = -1e9
    travel_max_deg: float = 1e9
    max_velocity_deg_s: float = 720.0
    velocity_deg_s: float = 90.0
    acceleration_deg_s2: float = 5000.0
    deceleration_deg_s2: float = 5000.0
    max_acceleration_deg_s2: float = 20000.0
    max_deceleration_deg_s2: float = 20000.0
    settling_time_s: float = 0.02
    on_target_window_deg: float = 0.001
    reference_duration_s: float = 0.4
    reference_position_deg: float = 0.0
    reference_velocity_deg_s: float = 30.0
    reply_to_bad_axis: bool = False
    velocity_error_code: int = E_PARAM_OUT_OF_RANGE
    pos_refused_error_code: int = E_NOT_ALLOWED_FOR_STAGE
    disabled_commands: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        if not self.travel_min_deg < self.travel_max_deg:
            raise ValueError("travel_min_deg must be below travel_max_deg")
        if not 0 < self.velocity_deg_s <= self.max_velocity_deg_s:
            raise ValueError("velocity must be in (0, max_velocity]")
        if self.settling_time_s < 0 or self.reference_duration_s < 0:
            raise ValueError("settling and reference durations must be >= 0 s")


class SimTimingSection(Protocol):
    """The lab file's ``[sim]`` field the modelled C-867 reads (seconds)."""

    @property
    def reference_duration_s(self) -> float: ...


@dataclass
class Param:
    """One entry of the parameter table (HPA?/SPA?)."""

    value: ParamValue
    kind: ParamType
    description: str


class GcsError(Exception):
    """The controller refused an operation with GCS error ``code``."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


class C867Model:
    """The C-867's state and rules for its one axis (see the module docstring).

    Power-up state: servo off, RON 1, unreferenced, error register 0. ``faults`` strikes
    the run's scripted faults at the commands :meth:`received` is told about.
    """

    def __init__(
        self,
        clock: Clock,
        kinematics: AxisKinematics | None = None,
        config: C867Config | None = None,
        faults: C867FaultScript | None = None,
    ) -> None:
        self.clock = clock
        self.config = config if config is not None else C867Config()
        cfg = self.config
        if kinematics is None:
            kinematics = AxisKinematics(
                clock, 0.0, cfg.acceleration_deg_s2, cfg.deceleration_deg_s2
            )
        self.kinematics = kinematics
        self.faults = faults
        self.lock = threading.RLock()
        self._error = 0
        self._servo = False
        self._ron = True
        self._referenced = False
        self._referencing_until_s: float | None = None
        self._settle_from_s = clock.now_s()
        self._ont_stuck = False
        self._motion_error_at_s: float | None = None
        self.params: dict[int, Param] = {
            P_MAX_VELOCITY: Param(
                cfg.max_velocity_deg_s, "FLOAT", "Maximum Closed-Loop Velocity (Phys. Unit/s)"
            ),
            P_ACCELERATION: Param(
                kinematics.accel_deg_s2, "FLOAT", "Closed-Loop Acceleration (Phys. Unit/s2)"
            ),
            P_DECELERATION: Param(
                kinematics.decel_deg_s2, "FLOAT", "Closed-Loop Deceleration (Phys. Unit/s2)"
            ),
            P_HAS_REFERENCE: Param(1, "INT", "Has Reference Switch"),
            P_TRAVEL_POSITIVE: Param(
                cfg.travel_max_deg, "FLOAT", "Maximum Travel In Positive Direction"
            ),
            P_REFERENCE_VALUE: Param(
                cfg.reference_position_deg, "FLOAT", "Value At Reference Position"
            ),
            P_TRAVEL_NEGATIVE: Param(
                -cfg.travel_min_deg, "FLOAT", "Maximum Travel In Negative Direction"
            ),
            P_NO_LIMIT_SWITCHES: Param(1, "INT", "Stage Has No Limit Switches"),
            P_STAGE_NAME: Param(cfg.stage_name, "CHAR", "Stage Name"),
            P_SETTLING_TIME: Param(cfg.settling_time_s, "FLOAT", "Settling Time (s)"),
            P_VELOCITY: Param(cfg.velocity_deg_s, "FLOAT", "Closed-Loop Velocity"),
            P_MAX_ACCELERATION: Param(
                cfg.max_acceleration_deg_s2, "FLOAT", "Maximum Closed-Loop Acceleration"
            ),
            P_MAX_DECELERATION: Param(
                cfg.max_deceleration_deg_s2, "FLOAT", "Maximum Closed-Loop Deceleration"
            ),
            P_REFERENCE_VELOCITY: Param(
                cfg.reference_velocity_deg_s, "FLOAT", "Velocity For Reference Moves"
            ),
            P_ON_TARGET_WINDOW: Param(
                cfg.on_target_window_deg, "FLOAT", "On-Target Settling Window"
            ),
            P_UNIT: Param("DEG", "CHAR", "Axis Unit"),
        }

    # -- commands arriving -----------------------------------------------------------------
    def received(self, command: str) -> None:
        """A command reached the controller: strike the faults scripted for it, then bring
        the state up to date on the clock. Call before acting on the command."""
        if self.faults is not None:
            self.faults.before(command)
        with self.lock:
            self.update()

    def update(self) -> None:
        """Apply what happened on the clock since the last call."""
        with self.lock:
            now = self.clock.now_s()
            if self._referencing_until_s is not None and now >= self._referencing_until_s:
                self._referencing_until_s = None
                self.kinematics.set_position(self.param(P_REFERENCE_VALUE))
                self._referenced = True
                self._settle_from_s = now
            if self._motion_error_at_s is not None and now >= self._motion_error_at_s:
                self._motion_error_at_s = None
                self._motion_error()

    # -- state -------------------------------------------------------------------------------
    @property
    def error_code(self) -> int:
        """The error register, without clearing it."""
        with self.lock:
            return self._error

    def take_error(self) -> int:
        """Read and clear the error register (``ERR?``)."""
        with self.lock:
            code, self._error = self._error, 0
            return code

    def set_error(self, code: int) -> None:
        """Store ``code`` in the error register (a refused command)."""
        with self.lock:
            self._error = code

    @property
    def servo_on(self) -> bool:
        with self.lock:
            self.update()
            return self._servo

    @property
    def reference_mode(self) -> bool:
        """RON: moves need a referenced axis (default on)."""
        with self.lock:
            return self._ron

    @property
    def referenced(self) -> bool:
        with self.lock:
            self.update()
            return self._referenced

    @property
    def referencing(self) -> bool:
        """True while a reference move keeps the controller busy."""
        with self.lock:
            self.update()
            return self._referencing_until_s is not None

    @property
    def velocity_deg_s(self) -> float:
        with self.lock:
            return self.param(P_VELOCITY)

    def param(self, pid: int) -> float:
        """A numeric parameter's value."""
        return float(self.params[pid].value)

    def position_deg(self) -> float:
        with self.lock:
            return self.kinematics.position_deg()

    def target_deg(self) -> float:
        """The target the axis is commanded to (where it rests after a stop)."""
        with self.lock:
            return self.kinematics.target_deg()

    def moving(self) -> bool:
        """The axis turns or a reference move runs."""
        with self.lock:
            return self.kinematics.is_moving() or self._referencing_until_s is not None

    def on_target(self) -> bool:
        """Servo on, no reference move, at rest for the settling time (what ONT? answers)."""
        with self.lock:
            self.update()
            if not self._servo or self._ont_stuck or self._referencing_until_s is not None:
                return False
            if self.kinematics.is_moving():
                return False
            settled_from = max(self._settle_from_s, self.kinematics.move_end_s())
            return self.clock.now_s() >= settled_from + self.param(P_SETTLING_TIME)

    def status_bits(self) -> int:
        """The status register (``#4``): error, servo, moving, referencing, on target."""
        with self.lock:
            bits = 0
            if self._error:
                bits |= 0x0100
            if self._servo:
                bits |= 0x1000
            if self.kinematics.is_moving():
                bits |= 0x2000
            if self._referencing_until_s is not None:
                bits |= 0x4000
            if self.on_target():
                bits |= 0x8000
            return bits

    # -- operations ------------------------------------------------------------------------
    def set_servo(self, on: bool) -> None:
        """SVO: switching the loop off stops the axis where it is (and any reference move)."""
        with self.lock:
            if not on and self._servo:
                self.kinematics.stop_abrupt()
                self._abort_referencing()
                self._motion_error_at_s = None
            if on and not self._servo:
                self._settle_from_s = self.clock.now_s()
            self._servo = on

    def set_reference_mode(self, on: bool) -> None:
        """RON."""
        with self.lock:
            self._ron = on

    def set_position(self, value_deg: float) -> None:
        """POS: declare the position (only with RON 0); the axis then counts as referenced."""
        with self.lock:
            if self._ron:
                raise GcsError(self.config.pos_refused_error_code)
            self.kinematics.set_position(value_deg)
            self._referenced = True

    def reference(self) -> None:
        """FRF: a reference move of ``reference_duration_s``; error 5 with the servo off."""
        with self.lock:
            if not self._servo:
                raise GcsError(E_MOVE_WITHOUT_REF_OR_SERVO)
            self.kinematics.halt()
            self._referenced = False
            self._referencing_until_s = self.clock.now_s() + self.config.reference_duration_s

    def move_to(self, targets_deg: list[float], speed_deg_s: float | None = None) -> None:
        """MOV: start moves to ``targets_deg`` at ``speed_deg_s`` (default: VEL).

        Error 5 with the servo off, during a reference move or unreferenced with RON 1;
        error 7 outside the travel range. Re-sending the target of the running move (a host
        retry) changes nothing.
        """
        with self.lock:
            if not self._servo:
                raise GcsError(E_MOVE_WITHOUT_REF_OR_SERVO)
            if self._referencing_until_s is not None or (self._ron and not self._referenced):
                raise GcsError(E_MOVE_WITHOUT_REF_OR_SERVO)
            lo = -self.param(P_TRAVEL_NEGATIVE)
            hi = self.param(P_TRAVEL_POSITIVE)
            if any(not lo <= t <= hi for t in targets_deg):
                raise GcsError(E_POS_OUT_OF_LIMITS)
            speed = self.param(P_VELOCITY) if speed_deg_s is None else speed_deg_s
            kin = self.kinematics
            for target in targets_deg:
                if kin.is_moving() and kin.target_deg() == target:
                    continue
                kin.start_move(target, speed)

    def halt(self) -> None:
        """HLT: stop with the deceleration; aborts a reference move; error 10."""
        with self.lock:
            self.kinematics.halt()
            self._abort_referencing()
            self._error = E_STOPPED

    def stop_all(self) -> None:
        """STP / #24: stop at once; aborts a reference move; error 10."""
        with self.lock:
            self.kinematics.stop_abrupt()
            self._abort_referencing()
            self._error = E_STOPPED

    def set_limited(self, pid: int, max_pid: int, values: list[float]) -> None:
        """VEL/ACC/DEC: each value in (0, the parameter's maximum], else the config's code."""
        with self.lock:
            if any(not 0 < v <= self.param(max_pid) for v in values):
                raise GcsError(self.config.velocity_error_code)
            for v in values:
                self.params[pid].value = v
            self._apply_ramp()

    def set_params(self, updates: list[tuple[int, ParamValue]]) -> None:
        """SPA: set parameters together; error 17 if the stage could not run with them."""
        with self.lock:
            trial = {pid: p.value for pid, p in self.params.items()}
            trial.update(dict(updates))
            _check_param_consistency(trial)
            for pid, value in updates:
                self.params[pid].value = value
            self._apply_ramp()

    # -- faults and test set-ups -----------------------------------------------------------
    def set_ont_stuck(self, stuck: bool = True) -> None:
        """Fault: ONT? reads 0 whatever the axis does (seen on a C-867 after a stop)."""
        with self.lock:
            self._ont_stuck = stuck

    def trigger_motion_error(self) -> None:
        """Fault: following error now; the axis stops, the servo drops, error −1024."""
        with self.lock:
            self._motion_error()

    def schedule_motion_error(self, at_s: float) -> None:
        """Fault: a motion error at clock time ``at_s`` (applied at the first call at or
        after it)."""
        with self.lock:
            self._motion_error_at_s = at_s

    def power_up(self, *, servo: bool, referenced: bool) -> None:
        """Put the controller in a given state, as a startup macro would (for tests)."""
        with self.lock:
            self._servo = servo
            self._referenced = referenced
            self._referencing_until_s = None
            self._settle_from_s = self.clock.now_s()

    # -- internals -------------------------------------------------------------------------
    def _motion_error(self) -> None:
        self.kinematics.stop_abrupt()
        self._servo = False
        self._referencing_until_s = None
        self._error = E_MOTION_ERROR

    def _abort_referencing(self) -> None:
        if self._referencing_until_s is not None:
            self._referencing_until_s = None
            self._referenced = False

    def _apply_ramp(self) -> None:
        self.kinematics.accel_deg_s2 = self.param(P_ACCELERATION)
        self.kinematics.decel_deg_s2 = self.param(P_DECELERATION)


def _check_param_consistency(p: dict[int, ParamValue]) -> None:
    """Refuse (17) parameter sets the stage cannot run with."""

    def f(pid: int) -> float:
        return float(p[pid])

    ok = (
        0 < f(P_MAX_VELOCITY) <= M660_MAX_SPEED_DEG_S
        and 0 < f(P_VELOCITY) <= f(P_MAX_VELOCITY)
        and 0 < f(P_ACCELERATION) <= f(P_MAX_ACCELERATION)
        and 0 < f(P_DECELERATION) <= f(P_MAX_DECELERATION)
        and f(P_SETTLING_TIME) >= 0
        and f(P_TRAVEL_POSITIVE) > -f(P_TRAVEL_NEGATIVE)
    )
    if not ok:
        raise GcsError(E_PARAM_OUT_OF_RANGE)
