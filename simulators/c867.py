"""A PI C-867 (GCS 2.0) emulator with one M-660 axis ``"1"``, on a pty or a TCP socket.

Three layers, kept apart:

* :class:`~simulators.c867_model.C867Model` (its own module) is the controller's state and
  rules: error register, servo / reference / motion state, the parameter table. Motion runs
  on an :class:`~simulators.kinematics.AxisKinematics` on the injected clock, so a tilt
  commanded over the wire moves the world that reads the same kinematics. The simulated
  stage uses the same model without any GCS text.
* :class:`C867Controller` is the GCS 2.0 command set over that model. It has no I/O:
  ``execute("POS? 1")`` returns the reply lines.
* :class:`C867Emulator` puts a controller on a wire: a raw-mode pty (give the slave path to
  ``PISerial``) or a localhost TCP server (give the port to ``PISocket``), served by one
  background thread. It frames the byte stream as the controller does (LF-terminated lines,
  single-byte commands acted on at once even when coalesced with the next line, as in
  ``b"\\x18ERR?\\n"``), encodes replies in cp1252 with ``SP LF`` after every line but the
  last, logs every line received and sent with its clock and wall time, and injects wire
  faults (silence, garbage, late replies, disconnect) switchable at run time.

Behaviour follows the lab's C-867 research spec (§9 checklist). Where the real controller's
behaviour is unverified, the choices are documented on
:class:`~simulators.c867_model.C867Config` and in the command handlers. Units: degrees,
deg/s, deg/s², seconds. Motion and settling times are on the injected clock; wire-level
delays (late replies) are in real seconds, because the peer (pipython) times out in real
time.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import signal
import socket
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from types import FrameType, TracebackType
from typing import Literal, Self, TextIO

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
    SimTimingSection,
)
from simulators.faults import C867Faults, C867FaultScript
from simulators.kinematics import AxisKinematics

AXIS = "1"
"""The one axis identifier of a C-867.160."""

CODEPAGE = "cp1252"
"""Codepage of the GCS wire in both directions."""

SINGLE_BYTE_COMMANDS: dict[int, str] = {
    0x04: "#4",
    0x05: "#5",
    0x06: "#6",
    0x07: "#7",
    0x08: "#8",
    0x18: "#24",
}
"""Control bytes the controller acts on at once when no line is pending (0x06 is framed
but not implemented, so it is answered like any unknown command: error 2, no reply)."""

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


def format_reply(lines: Iterable[str]) -> bytes:
    """Encode reply lines for the wire: ``SP LF`` after all but the last, LF after it."""
    return (" \n".join(lines) + "\n").encode(CODEPAGE, errors="replace")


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


class GcsFramer:
    """Splits the received byte stream into GCS commands as the controller does.

    A single-byte command (0x04, 0x05, 0x06, 0x07, 0x08, 0x18) is acted on at once when no
    line is pending, even when the next line follows in the same read; everything else is
    gathered up to LF. CR is ignored; lines are decoded from cp1252.
    """

    def __init__(self) -> None:
        self._pending = bytearray()

    def reset(self) -> None:
        """Forget a partial line (new connection)."""
        self._pending.clear()

    def feed(self, data: bytes) -> list[str]:
        """Consume ``data``; return the complete commands it finishes, in order."""
        out: list[str] = []
        for byte in data:
            if not self._pending and byte in SINGLE_BYTE_COMMANDS:
                out.append(SINGLE_BYTE_COMMANDS[byte])
            elif byte == 0x0A:
                line = self._pending.decode(CODEPAGE, errors="replace")
                self._pending.clear()
                if line.strip():
                    out.append(line)
            elif byte != 0x0D:
                self._pending.append(byte)
        return out


@dataclass(frozen=True)
class LogEntry:
    """One line on the wire: ``"rx"`` received by the emulator, ``"tx"`` sent by it.

    ``clock_s`` is the injected clock's time, ``wall_s`` ``time.monotonic()``. Single-byte
    commands are logged as ``"#24"`` etc.; a reply is logged as decoded text without its
    final LF.
    """

    clock_s: float
    wall_s: float
    direction: Literal["rx", "tx"]
    text: str


@dataclass
class _WireFaults:
    silent_commands: set[str] = field(default_factory=set)
    silence_next: int = 0
    garbage: deque[str] = field(default_factory=deque)
    delay_s: float = 0.0
    delay_next: int = 0


class C867Emulator:
    """A :class:`C867Controller` served on a pty or a localhost TCP port.

    Start it with :meth:`start_pty` (returns the slave path for ``PISerial``) or
    :meth:`start_tcp` (returns the port for ``PISocket``); :meth:`close` (or leaving the
    ``with`` block) stops the thread. The TCP server takes one client at a time; a new
    connection replaces the old one, so a host can reconnect after :meth:`disconnect`.

    Wire faults, switchable while running: :meth:`silence_command`, :meth:`silence_next`,
    :meth:`garble_next`, :meth:`delay_next`, :meth:`send_unsolicited`, :meth:`disconnect`;
    controller faults: :meth:`set_ont_stuck`, :meth:`trigger_motion_error`,
    :meth:`schedule_motion_error`. A silenced or garbled command is still executed; only its
    reply is lost or replaced, as on a faulty line. ``faults`` scripts them for a run: each
    strikes at chosen occurrences of a received command (:meth:`faults_injected` counts
    them).
    """

    def __init__(
        self,
        clock: Clock,
        kinematics: AxisKinematics | None = None,
        config: C867Config | None = None,
        faults: C867Faults | None = None,
    ) -> None:
        self.clock = clock
        self._fault_script = C867FaultScript(faults) if faults is not None else None
        self.controller = C867Controller(clock, kinematics, config, self._fault_script)
        if self._fault_script is not None:
            self._fault_script.attach(self.controller.model, self, self)
        self._framer = GcsFramer()
        self._lock = threading.RLock()
        self._log_changed = threading.Condition(self._lock)
        self._log: list[LogEntry] = []
        self._faults = _WireFaults()
        self._outgoing: deque[tuple[float, bytes]] = deque()
        self._last_due_wall = 0.0
        self._write_buffer = bytearray()
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._mode: Literal["pty", "tcp"] | None = None
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self._slave_path: str | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._disconnect_requested = False
        self._link_dropped = threading.Event()
        self._closed = False

    @classmethod
    def from_section(
        cls, sim: SimTimingSection, kinematics: AxisKinematics, faults: C867Faults | None
    ) -> C867Emulator:
        """The emulated controller the lab describes, on ``kinematics`` (and its clock):
        ``[sim]`` ``reference_duration_s`` and the lab's C-867 ``faults`` (not started)."""
        return cls(
            kinematics.clock,
            kinematics=kinematics,
            config=C867Config(reference_duration_s=sim.reference_duration_s),
            faults=faults,
        )

    # -- lifecycle -----------------------------------------------------------------------
    def start_pty(self) -> str:
        """Open a pty (slave in raw mode), serve it, and return the slave's path."""
        self._check_not_started()
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master_fd, self._slave_fd = master, slave
        self._slave_path = os.ttyname(slave)
        self._mode = "pty"
        self._start_thread()
        return self._slave_path

    def start_tcp(self, port: int = 0, host: str = "127.0.0.1") -> int:
        """Listen on ``host:port`` (0 = an ephemeral port), serve it, return the port."""
        self._check_not_started()
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((host, port))
            listener.listen(1)
        except OSError:
            listener.close()
            raise
        listener.setblocking(False)
        self._listener = listener
        self._mode = "tcp"
        self._start_thread()
        return int(listener.getsockname()[1])

    @property
    def slave_path(self) -> str:
        """The pty device to open (``/dev/pts/N``); only in pty mode."""
        if self._slave_path is None:
            raise RuntimeError("the emulator is not serving a pty")
        return self._slave_path

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` the TCP server listens on; only in TCP mode."""
        if self._listener is None:
            raise RuntimeError("the emulator is not serving TCP")
        host, port = self._listener.getsockname()[:2]
        return str(host), int(port)

    def close(self) -> None:
        """Stop serving and release the pty or sockets (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stopping.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for fd in (self._master_fd, self._slave_fd):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master_fd = self._slave_fd = None
        for sock in (self._client, self._listener):
            if sock is not None:
                sock.close()
        self._client = self._listener = None
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- log -----------------------------------------------------------------------------
    def log(self, since: int = 0) -> list[LogEntry]:
        """Every line received and sent, from entry ``since`` on (see :meth:`log_mark`)."""
        with self._lock:
            return self._log[since:]

    def log_mark(self) -> int:
        """The current length of the log, to pass as ``since`` later."""
        with self._lock:
            return len(self._log)

    def received(self, since: int = 0) -> list[str]:
        """The commands received (single bytes as ``"#5"``), from log entry ``since`` on."""
        return [e.text for e in self.log(since) if e.direction == "rx"]

    def transcript(self, since: int = 0) -> list[tuple[str, str]]:
        """``("->", command)`` / ``("<-", reply)`` pairs as in the spec's transcripts."""
        return [("->" if e.direction == "rx" else "<-", e.text) for e in self.log(since)]

    def wait_for(self, predicate: Callable[[list[LogEntry]], bool], timeout_s: float = 2.0) -> bool:
        """Block until ``predicate(log)`` holds (re-checked at every new log entry) or
        ``timeout_s`` real seconds pass; return whether it held. For tests and tools that
        wait for a host's traffic."""
        with self._log_changed:
            return self._log_changed.wait_for(lambda: predicate(list(self._log)), timeout_s)

    # -- faults --------------------------------------------------------------------------
    def silence_command(self, command: str, silent: bool = True) -> None:
        """Drop every reply to ``command`` (a mnemonic such as ``"POS?"`` or ``"#7"``)."""
        with self._lock:
            if silent:
                self._faults.silent_commands.add(command.upper())
            else:
                self._faults.silent_commands.discard(command.upper())

    def silence_next(self, count: int) -> None:
        """Drop the next ``count`` replies."""
        with self._lock:
            self._faults.silence_next = count

    def garble_next(self, text: str = "\x7f#?garbage", count: int = 1) -> None:
        """Replace the next ``count`` replies by ``text`` sent as is (LF added if missing).

        ``text`` may carry any shape of garbage, e.g. ``"1=12.5\\n2=3\\n"`` or a CRLF reply.
        """
        raw = text if text.endswith("\n") else text + "\n"
        with self._lock:
            self._faults.garbage.extend([raw] * count)

    def delay_next(self, delay_s: float, count: int = 1) -> None:
        """Send the next ``count`` replies ``delay_s`` real seconds late (order is kept)."""
        with self._lock:
            self._faults.delay_s = delay_s
            self._faults.delay_next = count

    def send_unsolicited(self, text: str) -> None:
        """Send ``text`` now, unasked (a spurious reply); LF added if missing."""
        raw = text if text.endswith("\n") else text + "\n"
        with self._lock:
            self._queue_reply(raw.encode(CODEPAGE, errors="replace"), 0.0)
        self._wake()

    def clear_faults(self) -> None:
        """Switch every wire and controller fault off."""
        with self._lock:
            self._faults = _WireFaults()
        self.controller.set_ont_stuck(False)

    def disconnect(self) -> None:
        """Drop the link: close the pty master (for good) or the TCP client socket (the
        server keeps listening and accepts a reconnect). Returns once the link is closed."""
        with self._lock:
            self._disconnect_requested = True
            self._link_dropped.clear()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._link_dropped.wait(timeout=2.0)

    def faults_injected(self) -> dict[str, int]:
        """Scripted faults struck so far, by ``"c867 <kind>"``."""
        return self._fault_script.injected() if self._fault_script is not None else {}

    def set_ont_stuck(self, stuck: bool = True) -> None:
        """ONT? reads 0 whatever the axis does."""
        self.controller.set_ont_stuck(stuck)

    def trigger_motion_error(self) -> None:
        """Motion error now: axis stops, servo drops, error register −1024."""
        self.controller.trigger_motion_error()

    def schedule_motion_error(self, at_s: float) -> None:
        """Motion error at clock time ``at_s``."""
        self.controller.schedule_motion_error(at_s)

    # -- serving -------------------------------------------------------------------------
    def _check_not_started(self) -> None:
        if self._mode is not None or self._closed:
            raise RuntimeError("this emulator is already serving (or closed)")

    def _start_thread(self) -> None:
        self._thread = threading.Thread(target=self._serve, name="c867-emulator", daemon=True)
        self._thread.start()

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"\0")

    def _queue_reply(self, data: bytes, delay_s: float) -> None:
        """Queue ``data`` to send at now + delay, never before an earlier reply (lock held)."""
        due = max(time.monotonic() + delay_s, self._last_due_wall)
        self._last_due_wall = due
        self._outgoing.append((due, data))

    def _handle_command(self, command: str) -> None:
        wall = time.monotonic()
        with self._lock:
            self._log.append(LogEntry(self.clock.now_s(), wall, "rx", command))
            self._log_changed.notify_all()
        reply = self.controller.execute(command)
        if reply is None:
            return
        parts = command.split()
        mnemonic = parts[0].upper() if parts else ""
        with self._lock:
            f = self._faults
            if mnemonic in f.silent_commands:
                return
            if f.silence_next > 0:
                f.silence_next -= 1
                return
            data = f.garbage.popleft().encode(CODEPAGE, "replace") if f.garbage else None
            delay = 0.0
            if f.delay_next > 0:
                f.delay_next -= 1
                delay = f.delay_s
            self._queue_reply(data if data is not None else format_reply(reply), delay)

    def _link_fd(self) -> int | None:
        if self._mode == "pty":
            return self._master_fd
        return self._client.fileno() if self._client is not None else None

    def _drop_link(self) -> None:
        """Close the current link (lock not held)."""
        if self._mode == "pty" and self._master_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._master_fd)
            self._master_fd = None
        elif self._client is not None:
            with contextlib.suppress(OSError):
                self._client.shutdown(socket.SHUT_RDWR)
            self._client.close()
            self._client = None
        self._framer.reset()
        with self._lock:
            self._outgoing.clear()
            self._write_buffer.clear()

    def _serve(self) -> None:
        while not self._stopping.is_set():
            with self._lock:
                drop = self._disconnect_requested
                self._disconnect_requested = False
            if drop:
                self._drop_link()
                self._link_dropped.set()
            link = self._link_fd()
            rlist: list[int] = [self._wake_r]
            if link is not None:
                rlist.append(link)
            if self._listener is not None:
                rlist.append(self._listener.fileno())
            now = time.monotonic()
            timeout: float | None = None
            with self._lock:
                while self._outgoing and self._outgoing[0][0] <= now:
                    _, data = self._outgoing.popleft()
                    self._log.append(
                        LogEntry(
                            self.clock.now_s(),
                            now,
                            "tx",
                            data.decode(CODEPAGE, "replace").removesuffix("\n"),
                        )
                    )
                    self._write_buffer.extend(data)
                    self._log_changed.notify_all()
                if self._outgoing:
                    timeout = max(0.0, self._outgoing[0][0] - now)
                pending_write = bool(self._write_buffer)
            wlist = [link] if (link is not None and pending_write) else []
            try:
                readable, writable, _ = select.select(rlist, wlist, [], timeout)
            except (OSError, ValueError):
                # The link was closed under us; loop to rebuild the fd sets.
                continue
            if self._wake_r in readable:
                with contextlib.suppress(OSError):
                    while os.read(self._wake_r, 512):
                        pass
            if self._listener is not None and self._listener.fileno() in readable:
                self._accept()
            if link is not None and link in readable:
                self._read_link(link)
            if link is not None and link in writable and self._link_fd() == link:
                self._write_link(link)

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            client, _ = self._listener.accept()
        except BlockingIOError:
            return
        if self._client is not None:
            self._drop_link()
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client = client
        self._framer.reset()

    def _read_link(self, fd: int) -> None:
        try:
            data = os.read(fd, 4096) if self._mode == "pty" else self._recv()
        except BlockingIOError:
            return
        except OSError:
            self._drop_link()
            return
        if not data:
            if self._mode == "tcp":
                self._drop_link()  # the client closed its end
            return
        for command in self._framer.feed(data):
            self._handle_command(command)

    def _recv(self) -> bytes:
        assert self._client is not None
        return self._client.recv(4096)

    def _write_link(self, fd: int) -> None:
        with self._lock:
            chunk = bytes(self._write_buffer)
        try:
            if self._mode == "pty":
                sent = os.write(fd, chunk)
            else:
                assert self._client is not None
                sent = self._client.send(chunk)
        except BlockingIOError:
            return
        except OSError:
            self._drop_link()
            return
        with self._lock:
            del self._write_buffer[:sent]


def run_emulator(mode: str, tcp_port: int | None, out: TextIO, clock: Clock) -> int:
    """Serve an emulated C-867 until Ctrl-C or SIGTERM; return the exit status (0).

    ``mode`` is ``"pty"`` or ``"tcp"`` (``tcp_port`` None or 0 = an ephemeral port). The
    first line written to ``out`` is the device path (pty) or ``HOST:PORT`` (tcp), flushed,
    so a caller can start the emulator and read where to connect.
    """
    if mode not in ("pty", "tcp"):
        raise ValueError(f"emulator mode must be 'pty' or 'tcp', got {mode!r}")
    stop = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM)

    def on_sigterm(signum: int, frame: FrameType | None) -> None:
        stop.set()

    if in_main:
        signal.signal(signal.SIGTERM, on_sigterm)
    try:
        with C867Emulator(clock) as emulator:
            if mode == "pty":
                where = emulator.start_pty()
            else:
                port = emulator.start_tcp(tcp_port or 0)
                where = f"127.0.0.1:{port}"
            out.write(where + "\n")
            out.flush()
            with contextlib.suppress(KeyboardInterrupt):
                while not stop.wait(0.5):
                    pass
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
    return 0
