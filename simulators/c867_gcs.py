"""The GCS 2.0 command set of the emulated C-867: :class:`C867Controller` parses one command
line into calls of the controller model (:class:`~simulators.c867_model.C867Model`) and
formats its replies. No I/O: ``execute("POS? 1")`` returns the reply lines; the emulator
(:mod:`simulators.c867`) puts it on a wire. Units: degrees, deg/s, deg/s², seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from labctl.clock import Clock
from simulators.c867_model import (
    E_INVALID_AXIS,
    E_INVALID_REAL,
    E_PARAM_COUNT,
    E_PARAM_OUT_OF_RANGE,
    E_SYNTAX,
    E_UNKNOWN_COMMAND,
    E_UNKNOWN_PARAMETER,
    P_ACCELERATION,
    P_DECELERATION,
    P_HAS_REFERENCE,
    P_MAX_ACCELERATION,
    P_MAX_DECELERATION,
    P_MAX_VELOCITY,
    P_NO_LIMIT_SWITCHES,
    P_STAGE_NAME,
    P_TRAVEL_NEGATIVE,
    P_TRAVEL_POSITIVE,
    P_VELOCITY,
    C867Config,
    C867Model,
    GcsError,
    ParamValue,
)
from simulators.faults import C867FaultScript
from simulators.kinematics import AxisKinematics

AXIS = "1"
"""The one axis identifier of a C-867.160."""

READY_CHAR = "\u00b1"  # '±' = 0xB1 in cp1252
BUSY_CHAR = "\u00b0"  # '°' = 0xB0 in cp1252

_HELP: tuple[tuple[str, str], ...] = (
    ("#4", "Request Status Register"),
    ("#5", "Request Motion Status"),
    ("#7", "Request Controller Ready Status"),
    ("#8", "Query If Macro Is Running"),
    ("#24", "Stop All Axes"),
    ("*IDN?", "Get Device Identification"),
    ("ACC", "<AxisID> <Acceleration> Set Closed-Loop Acceleration"),
    ("ACC?", "[{<AxisID>}] Get Closed-Loop Acceleration"),
    ("CST?", "[{<AxisID>}] Get Assignment Of Stages To Axes"),
    ("CSV?", "Get Current Syntax Version"),
    ("DEC", "<AxisID> <Deceleration> Set Closed-Loop Deceleration"),
    ("DEC?", "[{<AxisID>}] Get Closed-Loop Deceleration"),
    ("ERR?", "Get Error Number"),
    ("FRF", "[{<AxisID>}] Fast Reference Move To Reference Switch"),
    ("FRF?", "[{<AxisID>}] Get Referencing Result"),
    ("HLP?", "Get List Of Available Commands"),
    ("HLT", "[{<AxisID>}] Halt Motion Smoothly"),
    ("HPA?", "Get List Of Available Parameters"),
    ("LIM?", "[{<AxisID>}] Indicate Limit Switches"),
    ("MOV", "{<AxisID> <Position>} Set Target Position"),
    ("MOV?", "[{<AxisID>}] Get Target Position"),
    ("MVR", "{<AxisID> <Distance>} Set Target Relative To Current Target"),
    ("ONT?", "[{<AxisID>}] Get On-Target State"),
    ("POS", "{<AxisID> <Position>} Set Real Position (RON 0 only)"),
    ("POS?", "[{<AxisID>}] Get Real Position"),
    ("RON", "{<AxisID> <ReferenceOn>} Set Reference Mode"),
    ("RON?", "[{<AxisID>}] Get Reference Mode"),
    ("SAI?", "[ALL] Get List Of Current Axis Identifiers"),
    ("SPA", "{<ItemID> <PamID> <PamValue>} Set Volatile Memory Parameters"),
    ("SPA?", "[{<ItemID> <PamID>}] Get Volatile Memory Parameters"),
    ("STP", "Stop All Axes"),
    ("SVO", "{<AxisID> <ServoState>} Set Servo Mode"),
    ("SVO?", "[{<AxisID>}] Get Servo Mode"),
    ("TMN?", "[{<AxisID>}] Get Minimum Commandable Position"),
    ("TMX?", "[{<AxisID>}] Get Maximum Commandable Position"),
    ("TRS?", "[{<AxisID>}] Indicate Reference Switch"),
    ("VEL", "{<AxisID> <Velocity>} Set Closed-Loop Velocity"),
    ("VEL?", "[{<AxisID>}] Get Closed-Loop Velocity"),
    ("VER?", "Get Versions Of Firmware And Drivers"),
)


def _fmt(value: float) -> str:
    """A position/velocity value as the controller prints it (6 decimals)."""
    return f"{value:.6f}"


def _parse_float(token: str) -> float:
    """A GCS real number (exponent form allowed); error 25 if not a finite number."""
    try:
        value = float(token)
    except ValueError:
        raise GcsError(E_INVALID_REAL) from None
    if not math.isfinite(value):
        raise GcsError(E_INVALID_REAL)
    return value


def _parse_bool(token: str) -> bool:
    """``0``/``1``; error 1 if not an integer, 17 if another integer."""
    try:
        value = int(token)
    except ValueError:
        raise GcsError(E_SYNTAX) from None
    if value not in (0, 1):
        raise GcsError(E_PARAM_OUT_OF_RANGE)
    return value == 1


def _parse_param_id(token: str) -> int:
    """A parameter id: decimal as pipython sends it, or ``0x`` hex."""
    try:
        return int(token, 16) if token.lower().startswith("0x") else int(token, 10)
    except ValueError:
        raise GcsError(E_SYNTAX) from None


class C867Controller:
    """The emulated C-867's GCS 2.0 command set over a :class:`C867Model`, without any I/O.

    :meth:`execute` parses one command line, calls the model and formats the reply; a
    refused command sets the model's error register and sends nothing. Thread-safe: one lock
    (the model's) for every command and fault.
    """

    def __init__(
        self,
        clock: Clock,
        kinematics: AxisKinematics | None = None,
        config: C867Config | None = None,
        faults: C867FaultScript | None = None,
    ) -> None:
        self.model = C867Model(clock, kinematics, config, faults)
        self.clock = clock
        self.config = self.model.config
        self.kinematics = self.model.kinematics
        m = self.model
        self._handlers: dict[str, Callable[[list[str]], list[str] | None]] = {
            "#4": self._q_status,
            "#5": self._q_moving,
            "#6": self._unknown,
            "#7": self._q_ready,
            "#8": self._q_macro,
            "#24": self._stop_all,
            "*IDN?": self._q_idn,
            "ACC": self._set_acc,
            "ACC?": lambda a: self._axis_query(a, lambda: _fmt(m.param(P_ACCELERATION))),
            "CST?": lambda a: self._axis_query(a, lambda: str(m.params[P_STAGE_NAME].value)),
            "CSV?": self._q_csv,
            "DEC": self._set_dec,
            "DEC?": lambda a: self._axis_query(a, lambda: _fmt(m.param(P_DECELERATION))),
            "ERR?": self._q_err,
            "FRF": self._frf,
            "FRF?": lambda a: self._axis_query(a, lambda: "1" if m.referenced else "0"),
            "HLP?": self._q_hlp,
            "HLT": self._hlt,
            "HPA?": self._q_hpa,
            "LIM?": lambda a: self._axis_query(
                a, lambda: "0" if m.params[P_NO_LIMIT_SWITCHES].value else "1"
            ),
            "MOV": self._mov,
            "MOV?": lambda a: self._axis_query(a, lambda: _fmt(m.target_deg())),
            "MVR": self._mvr,
            "ONT?": lambda a: self._axis_query(a, lambda: "1" if m.on_target() else "0"),
            "POS": self._pos,
            "POS?": lambda a: self._axis_query(a, lambda: _fmt(m.position_deg())),
            "RON": self._ron_set,
            "RON?": lambda a: self._axis_query(a, lambda: "1" if m.reference_mode else "0"),
            "SAI?": self._q_sai,
            "SPA": self._spa,
            "SPA?": self._q_spa,
            "STP": self._stop_all,
            "SVO": self._svo,
            "SVO?": lambda a: self._axis_query(a, lambda: "1" if m.servo_on else "0"),
            "TMN?": lambda a: self._axis_query(a, lambda: _fmt(-m.param(P_TRAVEL_NEGATIVE))),
            "TMX?": lambda a: self._axis_query(a, lambda: _fmt(m.param(P_TRAVEL_POSITIVE))),
            "TRS?": lambda a: self._axis_query(
                a, lambda: "1" if m.params[P_HAS_REFERENCE].value else "0"
            ),
            "VEL": self._set_vel,
            "VEL?": lambda a: self._axis_query(a, lambda: _fmt(m.param(P_VELOCITY))),
            "VER?": self._q_ver,
        }

    # -- public --------------------------------------------------------------------------
    def execute(self, command: str) -> list[str] | None:
        """Run one command line (or ``"#5"``-style single-byte command).

        Returns the reply lines, or ``None`` when the controller sends nothing (every
        set-command, and failed queries). Errors go to the error register only. Faults
        scripted for the command strike before it is acted on.
        """
        parts = command.split()
        if not parts:
            return None
        mnemonic = parts[0].upper()
        self.model.received(command)
        with self.model.lock:
            handler = self._handlers.get(mnemonic)
            if handler is None or mnemonic in self.config.disabled_commands:
                self.model.set_error(E_UNKNOWN_COMMAND)
                return None
            try:
                return handler(parts[1:])
            except GcsError as fail:
                self.model.set_error(fail.code)
                return None

    @property
    def error_code(self) -> int:
        """The error register, without clearing it."""
        return self.model.error_code

    @property
    def servo_on(self) -> bool:
        return self.model.servo_on

    @property
    def referenced(self) -> bool:
        return self.model.referenced

    @property
    def referencing(self) -> bool:
        """True while FRF keeps the controller busy."""
        return self.model.referencing

    @property
    def velocity_deg_s(self) -> float:
        return self.model.velocity_deg_s

    def on_target(self) -> bool:
        """What ONT? would answer now."""
        return self.model.on_target()

    def set_ont_stuck(self, stuck: bool = True) -> None:
        """Fault: ONT? reads 0 whatever the axis does (seen on a C-867 after a stop)."""
        self.model.set_ont_stuck(stuck)

    def trigger_motion_error(self) -> None:
        """Fault: following error now; the axis stops, the servo drops, error −1024."""
        self.model.trigger_motion_error()

    def schedule_motion_error(self, at_s: float) -> None:
        """Fault: a motion error at clock time ``at_s`` (applied at the first command
        received at or after it)."""
        self.model.schedule_motion_error(at_s)

    def power_up(self, *, servo: bool, referenced: bool) -> None:
        """Put the controller in a given state, as a startup macro would (for tests)."""
        self.model.power_up(servo=servo, referenced=referenced)

    # -- argument helpers ----------------------------------------------------------------
    def _axis_query(self, args: list[str], value: Callable[[], str]) -> list[str] | None:
        axes = args or [AXIS]
        lines = [f"{a}={value()}" if a == AXIS else f"{a}=0" for a in axes]
        if any(a != AXIS for a in axes):
            self.model.set_error(E_INVALID_AXIS)
            return lines if self.config.reply_to_bad_axis else None
        return lines

    @staticmethod
    def _check_axes(args: list[str]) -> None:
        if any(a != AXIS for a in args):
            raise GcsError(E_INVALID_AXIS)

    @staticmethod
    def _pairs(args: list[str]) -> list[tuple[str, str]]:
        if not args or len(args) % 2:
            raise GcsError(E_PARAM_COUNT)
        pairs = list(zip(args[0::2], args[1::2], strict=True))
        if any(a != AXIS for a, _ in pairs):
            raise GcsError(E_INVALID_AXIS)
        return pairs

    @staticmethod
    def _no_args(args: list[str]) -> None:
        if args:
            raise GcsError(E_PARAM_COUNT)

    # -- queries -------------------------------------------------------------------------
    def _unknown(self, args: list[str]) -> list[str] | None:
        raise GcsError(E_UNKNOWN_COMMAND)

    def _q_status(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return [f"0x{self.model.status_bits():04X}"]

    def _q_moving(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return ["1" if self.model.moving() else "0"]

    def _q_ready(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return [BUSY_CHAR if self.model.referencing else READY_CHAR]

    def _q_macro(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return ["0"]

    def _q_idn(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return [self.config.idn]

    def _q_csv(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return ["2.0"]

    def _q_ver(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return list(self.config.firmware_lines)

    def _q_err(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        return [str(self.model.take_error())]

    def _q_hlp(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        body = [f"{cmd} {text}" for cmd, text in _HELP if cmd not in self.config.disabled_commands]
        return ["The following commands are valid:", *body, "end of help"]

    def _q_hpa(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        body = [
            f"0x{pid:X}=\t0\t1\t{p.kind}\tmotorcontroller\t{p.description}"
            for pid, p in sorted(self.model.params.items())
        ]
        return ["The following parameters are valid:", *body, "end of help"]

    def _q_sai(self, args: list[str]) -> list[str] | None:
        if args and [a.upper() for a in args] != ["ALL"]:
            raise GcsError(E_PARAM_COUNT)
        return [AXIS]

    def _format_param(self, pid: int) -> str:
        p = self.model.params[pid]
        if p.kind == "FLOAT":
            return f"{float(p.value):.10g}"
        return str(p.value)

    def _q_spa(self, args: list[str]) -> list[str] | None:
        params = self.model.params
        if len(args) <= 1:
            self._check_axes(args)
            return [f"{AXIS} 0x{pid:X}={self._format_param(pid)}" for pid in sorted(params)]
        if len(args) % 2:
            raise GcsError(E_PARAM_COUNT)
        lines = []
        for item, pid_token in zip(args[0::2], args[1::2], strict=True):
            if item != AXIS:
                raise GcsError(E_INVALID_AXIS)
            pid = _parse_param_id(pid_token)
            if pid not in params:
                raise GcsError(E_UNKNOWN_PARAMETER)
            lines.append(f"{item} 0x{pid:X}={self._format_param(pid)}")
        return lines

    # -- set-commands --------------------------------------------------------------------
    def _mov(self, args: list[str]) -> list[str] | None:
        self.model.move_to([_parse_float(v) for _, v in self._pairs(args)])
        return None

    def _mvr(self, args: list[str]) -> list[str] | None:
        deltas = [_parse_float(v) for _, v in self._pairs(args)]
        base = self.model.target_deg()
        self.model.move_to([base + d for d in deltas])
        return None

    def _svo(self, args: list[str]) -> list[str] | None:
        for on in [_parse_bool(v) for _, v in self._pairs(args)]:
            self.model.set_servo(on)
        return None

    def _ron_set(self, args: list[str]) -> list[str] | None:
        for on in [_parse_bool(v) for _, v in self._pairs(args)]:
            self.model.set_reference_mode(on)
        return None

    def _pos(self, args: list[str]) -> list[str] | None:
        for value in [_parse_float(v) for _, v in self._pairs(args)]:
            self.model.set_position(value)
        return None

    def _frf(self, args: list[str]) -> list[str] | None:
        self._check_axes(args)
        self.model.reference()
        return None

    def _set_limited(self, args: list[str], pid: int, max_pid: int) -> None:
        self.model.set_limited(pid, max_pid, [_parse_float(v) for _, v in self._pairs(args)])

    def _set_vel(self, args: list[str]) -> list[str] | None:
        self._set_limited(args, P_VELOCITY, P_MAX_VELOCITY)
        return None

    def _set_acc(self, args: list[str]) -> list[str] | None:
        self._set_limited(args, P_ACCELERATION, P_MAX_ACCELERATION)
        return None

    def _set_dec(self, args: list[str]) -> list[str] | None:
        self._set_limited(args, P_DECELERATION, P_MAX_DECELERATION)
        return None

    def _spa(self, args: list[str]) -> list[str] | None:
        if not args or len(args) % 3:
            raise GcsError(E_PARAM_COUNT)
        updates: list[tuple[int, ParamValue]] = []
        for item, pid_token, raw in zip(args[0::3], args[1::3], args[2::3], strict=True):
            if item != AXIS:
                raise GcsError(E_INVALID_AXIS)
            pid = _parse_param_id(pid_token)
            if pid not in self.model.params:
                raise GcsError(E_UNKNOWN_PARAMETER)
            kind = self.model.params[pid].kind
            value: ParamValue
            if kind == "FLOAT":
                value = _parse_float(raw)
            elif kind == "INT":
                try:
                    value = int(raw, 16) if raw.lower().startswith("0x") else int(raw)
                except ValueError:
                    raise GcsError(E_SYNTAX) from None
            else:
                value = raw
            updates.append((pid, value))
        self.model.set_params(updates)
        return None

    def _hlt(self, args: list[str]) -> list[str] | None:
        self._check_axes(args)
        self.model.halt()
        return None

    def _stop_all(self, args: list[str]) -> list[str] | None:
        self._no_args(args)
        self.model.stop_all()
        return None
