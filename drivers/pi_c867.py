"""The real rotation stage: a PI M-660 on a C-867 controller, driven through pipython.

:class:`C867Stage` talks GCS 2.0 through pipython's ``GCSDevice`` on a ``PISerial`` gateway
(the C-867's USB port is an FTDI serial bridge, ``/dev/ttyUSBn``) or a ``PISocket`` (the
lab's C-867 emulator in TCP mode). No PI native library is needed.

What the driver adds to pipython:

* Safety before the wire: soft limits, the 720°/s ceiling (both in the base class) and the
  servo/reference state known from the last exchange are checked before any byte is sent.
* Errors as the domain names them: a ``GCSError`` becomes a :mod:`drivers.errors` class
  with ``code`` (5 → :class:`ServoOffError` or :class:`NotReferencedError`, decided by
  asking ``SVO?``; 7 → :class:`SoftLimitError`; 8, and 17 from VEL → :class:`SpeedLimitError`;
  ±1024 → :class:`MotionError`; −7 → :class:`StageTimeoutError`; anything else
  :class:`StageError`).
* A session that does not go out of step: pipython never flushes its input between
  commands, so a late reply would be read as the answer to the next command, and a garbled
  reply surfaces as ``ValueError`` rather than ``GCSError``. After any timeout or
  ``ValueError`` the driver drains the port until it stays quiet, then resynchronises with
  an ``ERR?`` round trip whose answer must be a clean integer followed by silence; if that
  fails three times the link is declared down (:class:`StageConnectionError`). Idempotent
  commands (every query, VEL, MOV, SVO, RON, ACC, DEC, HLT) are then retried once;
  referencing (FRF) is not. Before every command a non-blocking read checks that nothing
  is waiting on the line (a spurious or stale reply); if something is, the driver
  resynchronises first. A resynchronising ``ERR?`` that reports an error (e.g. −1024, or 15
  for a query the controller refused silently) raises it.
* pipython quirks: its gateways keep connection callbacks in one class-wide list, so a
  closed or half-built ``GCSDevice`` is unregistered explicitly (else the next connect in
  the process calls it and fails); ``PISocket.close`` is made safe to call twice.
* Waiting on the injected clock: ``wait_on_target`` (inherited) polls ``ONT?`` every
  ``MotionLogic.poll_interval_s`` (10 ms by default, not pitools' 0.1 s); referencing polls
  ``FRF?`` the same way. pipython's own reply timeout and the drain's quiet period are
  real time (``link_clock``), because that is the time the serial line lives in.

Thread safety: one lock serialises every exchange, so ``stop()`` may be called from another
thread while one waits on target; it goes out between two polls. Angles are degrees,
speeds deg/s, accelerations deg/s², times seconds.

Why this module is long (about 700 lines): it is one driver whose every call goes through
the same exchange rules (lock, reply timeout, error register read-back, link retries and
reconnects); the motion rules it shares with the simulated stage are in
:mod:`drivers.stage` (``MotionLogic``, ``make_ready``).

Why this module is long (about 700 lines): one driver class: the safety checks before the
wire, the resynchronising session and the error mapping act on the same link state at every
exchange, so they stay together; the transport itself is pipython's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NoReturn, Protocol, TypeVar

from pipython import GCSDevice, GCSError
from pipython.pidevice.interfaces.pigateway import PIGateway
from pipython.pidevice.interfaces.piserial import PISerial
from pipython.pidevice.interfaces.pisocket import PISocket

from drivers.errors import (
    MotionError,
    NotReferencedError,
    ServoOffError,
    SoftLimitError,
    SpeedLimitError,
    StageConnectionError,
    StageError,
    StageTimeoutError,
)
from drivers.stage import MotionLogic, Stage, StageIdentity, StageLimits
from labctl.clock import Clock, WallClock

T = TypeVar("T")

GCS_TIMEOUT = -7
GCS_UNEXPECTED_RESPONSE = -1004
GCS_STOPPED = 10
RESYNC_ATTEMPTS = 3
P_MAX_VELOCITY = 0x0A


class _SocketGateway(PISocket):  # type: ignore[misc]
    """``PISocket`` whose ``close`` may be called twice (pipython closes again on GC)."""

    def close(self) -> None:
        if not self.connected:
            return
        try:
            super().close()
        except OSError:
            # shutdown() fails on a link the peer already dropped; still release the socket.
            self._connected = False
            self._socket.close()


@dataclass(frozen=True)
class ControllerLimits:
    """What the controller reports at connect: travel range (TMN?/TMX?), closed-loop
    velocity (VEL?) and its maximum (param 0x0A), acceleration and deceleration (ACC?/DEC?,
    updated once the lab's ramp is set)."""

    min_deg: float
    max_deg: float
    velocity_deg_s: float
    max_velocity_deg_s: float
    acceleration_deg_s2: float
    deceleration_deg_s2: float


def stage_error_for(
    code: int, message: str, *, servo_on: bool | None = None, speed_command: bool = False
) -> StageError:
    """The :mod:`drivers.errors` exception for GCS error ``code``, carrying ``code``.

    5 is :class:`ServoOffError` if ``servo_on`` is False, else :class:`NotReferencedError`;
    7 :class:`SoftLimitError`; 8 (and 17 when the command set a velocity,
    ``speed_command``) :class:`SpeedLimitError`; ±1024 :class:`MotionError`; −7
    :class:`StageTimeoutError`; every other code a plain :class:`StageError`.
    """
    if code == 5:
        if servo_on is False:
            return ServoOffError(message + " (servo is off)", code=code)
        return NotReferencedError(message + " (axis is not referenced)", code=code)
    if code == 7:
        return SoftLimitError(message, code=code)
    if code == 8 or (code == 17 and speed_command):
        return SpeedLimitError(message, code=code)
    if code in (1024, -1024):
        return MotionError(
            f"{message}; the servo is off, check the stage for a blockage before switching it on",
            code=code,
        )
    if code == GCS_TIMEOUT:
        return StageTimeoutError(message, code=code)
    return StageError(message, code=code)


class _LinkSilentError(Exception):
    """No complete reply within the reply timeout during a raw exchange."""


class C867Section(Protocol):
    """The lab file's ``[stage]`` fields the C-867 driver reads (``labctl.lab.StageSection``
    has them); times in seconds."""

    @property
    def backend(self) -> str: ...
    @property
    def port(self) -> str: ...
    @property
    def baud(self) -> int: ...
    @property
    def host(self) -> str: ...
    @property
    def tcp_port(self) -> int: ...
    @property
    def reply_timeout_s(self) -> float: ...
    @property
    def force_reference(self) -> bool: ...
    def limits(self) -> StageLimits: ...


class C867Stage(Stage):
    """PI M-660 rotation stage on a C-867 (GCS 2.0) via pipython.

    Give either ``port`` (serial device, e.g. ``/dev/ttyUSB0`` or the emulator's pty) with
    ``baudrate``, or ``host``/``tcp_port`` (``PISocket``). ``connect`` opens the link with a
    reply timeout of ``reply_timeout_s`` and only reads: the identity (``*IDN?``, ``CST?``),
    the controller's limits and ramp (``TMN?``, ``TMX?``, ``VEL?``, ``SPA? 1 10``,
    ``ACC?``, ``DEC?``), the servo and reference state (``SVO?``, ``FRF?``). It changes
    nothing on the controller, so it is safe to repeat (a reconnect, a retried connect, a
    ``stage info``). ``expected_model`` guards against the wrong controller on the port
    (prefix of ``*IDN?`` field 2).

    :meth:`~drivers.stage.Stage.make_ready` then prepares the axis: reference mode on
    (``RON`` if it was off), the lab's ramp (``ACC``/``DEC`` where they differ, so predicted
    durations hold), servo on, ``FRF`` unless referenced (or ``force_reference``). Lab
    limits beyond the controller's (:class:`SoftLimitError` / :class:`SpeedLimitError`)
    are refused there and by every move, before a byte is sent; a stop still works.
    """

    def __init__(
        self,
        port: str | None = None,
        *,
        baudrate: int = 115200,
        host: str | None = None,
        tcp_port: int = 50000,
        limits: StageLimits | None = None,
        clock: Clock | None = None,
        motion: MotionLogic | None = None,
        axis: str = "1",
        reply_timeout_s: float = 2.0,
        force_reference: bool = False,
        reference_timeout_s: float = 60.0,
        drain_quiet_s: float = 0.05,
        retries: int = 1,
        expected_model: str = "C-867",
        link_clock: Clock | None = None,
    ) -> None:
        if (port is None) == (host is None):
            raise ValueError("give exactly one of port (serial) or host (TCP)")
        if reply_timeout_s <= 0 or drain_quiet_s <= 0:
            raise ValueError("reply_timeout_s and drain_quiet_s must be > 0")
        super().__init__(
            limits if limits is not None else StageLimits(),
            clock if clock is not None else WallClock(),
            motion,
        )
        self.port = port
        self.baudrate = baudrate
        self.host = host
        self.tcp_port = tcp_port
        self.axis = axis
        self.reply_timeout_s = reply_timeout_s
        self.force_reference = force_reference
        self.reference_timeout_s = reference_timeout_s
        self.drain_quiet_s = drain_quiet_s
        self.retries = retries
        self.expected_model = expected_model
        self.link_clock = link_clock if link_clock is not None else WallClock()
        self.controller_limits: ControllerLimits | None = None
        self._lock = threading.RLock()
        self._dev: Any = None
        self._gateway: Any = None
        self._identity: StageIdentity | None = None
        self._servo_known: bool | None = None
        self._referenced_known: bool | None = None
        self._needs_resync = False
        self._limit_problem: StageError | None = None
        """Why the lab's limits do not fit the controller's (found at connect, raised by
        make_ready and by every move)."""
        self._ramp_set = False
        """True once the controller's ACC/DEC are the lab's."""

    @classmethod
    def from_section(
        cls,
        section: C867Section,
        clock: Clock,
        *,
        serial_port: str | None = None,
        tcp_port: int | None = None,
        link_clock: Clock | None = None,
    ) -> C867Stage:
        """The driver as the lab's ``[stage]`` section describes it (no connection yet).

        The link is the section's (``c867``: serial ``port`` at ``baud``; ``c867-tcp``:
        ``host``:``tcp_port``) unless ``serial_port`` (a pty) or ``tcp_port`` (on
        127.0.0.1) names an emulator's; ``link_clock`` as in the constructor."""
        make = functools.partial(
            cls,
            limits=section.limits(),
            clock=clock,
            reply_timeout_s=section.reply_timeout_s,
            force_reference=section.force_reference,
            link_clock=link_clock,
        )
        if serial_port is not None:
            return make(serial_port)
        if tcp_port is not None:
            return make(host="127.0.0.1", tcp_port=tcp_port)
        if section.backend == "c867":
            return make(section.port, baudrate=section.baud)
        return make(host=section.host, tcp_port=section.tcp_port)

    @property
    def where(self) -> str:
        """The link as text: the serial port, or ``host:port``."""
        return self.port if self.port is not None else f"{self.host}:{self.tcp_port}"

    # -- lifecycle -----------------------------------------------------------------------
    def connect(self) -> None:
        """Open the link and read identity, limits, ramp, servo and reference state.

        Sends queries only; nothing on the controller changes (idempotent)."""
        with self._lock:
            if self._dev is not None:
                return
            try:
                if self.host is not None:
                    gateway: Any = _SocketGateway(self.host, self.tcp_port)
                else:
                    gateway = PISerial(port=self.port, baudrate=self.baudrate)
            except (OSError, GCSError) as exc:
                raise StageConnectionError(f"cannot open the C-867 at {self.where}: {exc}") from exc
            registered = list(PIGateway._connection_status_changed_callbacks)
            try:
                gateway.settimeout(round(self.reply_timeout_s * 1000))
                dev = GCSDevice(gateway=gateway)
            except (OSError, GCSError, ValueError) as exc:
                # A half-built GCSDevice stays in pipython's class-wide callback list and
                # would be called, and fail, whenever the next gateway connects.
                for callback in list(PIGateway._connection_status_changed_callbacks):
                    if callback not in registered:
                        PIGateway.unregister_connection_status_changed_callback(callback)
                with contextlib.suppress(Exception):
                    gateway.close()
                raise StageConnectionError(
                    f"the device at {self.where} does not speak GCS 2.0 ({exc})"
                ) from exc
            self._dev, self._gateway = dev, gateway
            self._needs_resync = True  # discard anything left from before, clear ERR
            try:
                if type(dev.gcsdevice).__name__ != "GCS2Device":
                    raise StageConnectionError(
                        f"the controller at {self.where} is not a GCS 2.0 device "
                        f"({type(dev.gcsdevice).__name__})"
                    )
                self._identify()
                self._read_controller_limits()
                self.servo_on()
                self.is_referenced()
            except BaseException:
                self.close()
                raise

    def close(self) -> None:
        """Close the link (idempotent); the controller keeps its state."""
        with self._lock:
            dev, self._dev = self._dev, None
            gateway, self._gateway = self._gateway, None
            self._servo_known = self._referenced_known = None
            if dev is not None:
                # Leaving the device's context unregisters its connection callback from
                # pipython's class-wide list (else the next connect calls it on this dead
                # link) and closes the gateway.
                with contextlib.suppress(Exception):
                    dev.__exit__(None, None, None)
            if gateway is not None:
                with contextlib.suppress(Exception):
                    gateway.close()

    def identity(self) -> StageIdentity:
        """Identity read at connect (``*IDN?`` fields and ``CST?``)."""
        if self._identity is None:
            raise StageConnectionError("the C-867 has not been connected yet")
        return self._identity

    def _prepare_axis(self) -> None:
        """For :meth:`make_ready`: refuse lab limits beyond the controller's, reference
        mode on (``RON? <axis>``, ``RON <axis> 1`` if off), the lab's ramp (``ACC``/``DEC``)."""
        with self._lock:
            self._device()
            if self._limit_problem is not None:
                raise self._limit_problem
            ax = self.axis
            ron = self._call(f"RON? {ax}", lambda: bool(self._device().qRON(ax)[ax]))
            if not ron:
                self._call(f"RON {ax} 1", lambda: self._device().RON(ax, True))
            self._set_ramp()

    # -- helpers -------------------------------------------------------------------------
    def _device(self) -> Any:
        if self._dev is None:
            raise StageConnectionError(f"the C-867 at {self.where} is not connected")
        return self._dev

    def _identify(self) -> None:
        idn = str(self._call("*IDN?", lambda: self._device().qIDN())).strip()
        fields = [f.strip() for f in idn.split(",")]
        model = fields[1] if len(fields) > 1 else ""
        if not model.startswith(self.expected_model):
            raise StageConnectionError(
                f"the controller at {self.where} is {model or idn!r}, "
                f"not a {self.expected_model}; check the port in the lab file"
            )
        stage = str(self._call("CST?", lambda: self._device().qCST(self.axis)[self.axis]))
        self._identity = StageIdentity(
            backend="pi_c867",
            model=model,
            serial=fields[2] if len(fields) > 2 else "",
            firmware=fields[3] if len(fields) > 3 else "",
            stage=stage.strip(),
            extra={"idn": idn, "link": self.where, "axis": self.axis},
        )

    def _read_controller_limits(self) -> None:
        """Read travel range, velocities and ramp (queries only); note a lab-limit problem."""
        dev, ax = self._device(), self.axis
        tmn = float(self._call(f"TMN? {ax}", lambda: dev.qTMN(ax)[ax]))
        tmx = float(self._call(f"TMX? {ax}", lambda: dev.qTMX(ax)[ax]))
        vel = float(self._call(f"VEL? {ax}", lambda: dev.qVEL(ax)[ax]))
        vmax = float(
            self._call(f"SPA? {ax} 0x0A", lambda: dev.qSPA(ax, P_MAX_VELOCITY)[ax][P_MAX_VELOCITY])
        )
        acc = float(self._call(f"ACC? {ax}", lambda: dev.qACC(ax)[ax]))
        dec = float(self._call(f"DEC? {ax}", lambda: dev.qDEC(ax)[ax]))
        lim = self.limits
        self._limit_problem = None
        if lim.min_deg < tmn or lim.max_deg > tmx:
            self._limit_problem = SoftLimitError(
                f"the lab's soft limits [{lim.min_deg:g}, {lim.max_deg:g}] deg exceed the "
                f"C-867's travel range [{tmn:g}, {tmx:g}] deg (TMN?/TMX?); narrow them in "
                "the lab file"
            )
        elif lim.max_speed_deg_s > vmax:
            self._limit_problem = SpeedLimitError(
                f"the lab's maximum speed {lim.max_speed_deg_s:g} deg/s exceeds the C-867's "
                f"maximum closed-loop velocity {vmax:g} deg/s (parameter 0x0A)"
            )
        self._ramp_set = acc == lim.acceleration_deg_s2 and dec == lim.deceleration_deg_s2
        self.controller_limits = ControllerLimits(tmn, tmx, vel, vmax, acc, dec)
        assert self._identity is not None
        extra = dict(self._identity.extra)
        extra.update(
            {
                "tmn_deg": f"{tmn:g}",
                "tmx_deg": f"{tmx:g}",
                "max_velocity_deg_s": f"{vmax:g}",
                "acceleration_deg_s2": f"{lim.acceleration_deg_s2:g}",
                "deceleration_deg_s2": f"{lim.deceleration_deg_s2:g}",
            }
        )
        i = self._identity
        self._identity = StageIdentity(i.backend, i.model, i.serial, i.firmware, i.stage, extra)

    @property
    def limit_problem(self) -> StageError | None:
        """Why the lab's limits do not fit this controller (None when they do; read at
        connect). Motion is refused while there is one; a stop is not."""
        return self._limit_problem

    def _set_ramp(self) -> None:
        """``ACC``/``DEC`` to the lab's ramp, unless the controller already has it."""
        if self._ramp_set:
            return
        dev, ax, lim = self._device(), self.axis, self.limits
        self._call(f"ACC {ax}", lambda: dev.ACC(ax, float(lim.acceleration_deg_s2)))
        self._call(f"DEC {ax}", lambda: dev.DEC(ax, float(lim.deceleration_deg_s2)))
        self._ramp_set = True
        if self.controller_limits is not None:
            self.controller_limits = dataclasses.replace(
                self.controller_limits,
                acceleration_deg_s2=lim.acceleration_deg_s2,
                deceleration_deg_s2=lim.deceleration_deg_s2,
            )

    def _call(
        self,
        what: str,
        fn: Callable[[], T],
        *,
        idempotent: bool = True,
        speed_command: bool = False,
    ) -> T:
        """Run one pipython exchange with resynchronisation and error translation."""
        with self._lock:
            self._device()
            if not self._needs_resync:
                # Anything already waiting is a stale or spurious reply: resynchronise
                # before it can be taken as the answer to this command.
                try:
                    stale: str = self._gateway.read()
                except OSError as exc:
                    self._link_lost(what, exc)
                self._needs_resync = bool(stale)
            if self._needs_resync:
                self._resync(what)
            attempts = 1 + (self.retries if idempotent else 0)
            failure: BaseException | None = None
            for _ in range(attempts):
                try:
                    return fn()
                except GCSError as exc:
                    if exc.val != GCS_TIMEOUT:
                        raise self._translate(exc.val, str(exc), what, speed_command) from exc
                    failure = exc
                except ValueError as exc:  # pipython's reaction to a garbled reply
                    failure = exc
                except OSError as exc:
                    self._link_lost(what, exc)
                self._needs_resync = True
                self._resync(what)
            if isinstance(failure, GCSError):
                raise StageTimeoutError(
                    f"C-867 at {self.where} did not answer {what} within "
                    f"{self.reply_timeout_s:g} s ({attempts} attempts; link resynchronised)",
                    code=GCS_TIMEOUT,
                ) from failure
            raise StageError(
                f"C-867 at {self.where} sent a garbled reply to {what} ({failure}; "
                f"{attempts} attempts; link resynchronised)",
                code=GCS_UNEXPECTED_RESPONSE,
            ) from failure

    def _link_lost(self, what: str, exc: BaseException) -> NoReturn:
        self.close()
        raise StageConnectionError(
            f"link to the C-867 at {self.where} lost during {what}: {exc}"
        ) from exc

    def _translate(self, code: int, text: str, what: str, speed_command: bool) -> StageError:
        """Map a controller error to the domain's exception (``what`` names the command).

        For code 5 the servo state decides between servo off and not referenced, so it is
        asked for (``SVO?``) when the link allows.
        """
        servo = self._servo_known
        if code == 5:
            with contextlib.suppress(GCSError, ValueError, OSError):
                servo = bool(self._device().qSVO(self.axis)[self.axis])
            self._servo_known = servo
            if servo is not False:
                self._referenced_known = False
        if code in (1024, -1024):
            self._servo_known = False
        return stage_error_for(
            code, f"C-867 refused {what}: {text}", servo_on=servo, speed_command=speed_command
        )

    # -- resynchronisation ---------------------------------------------------------------
    def _drain(self) -> int:
        """Read and discard until the line has been quiet for ``drain_quiet_s``; returns the
        number of characters discarded."""
        gateway = self._gateway
        clock = self.link_clock
        discarded = 0
        start = last = clock.now_s()
        limit_s = 2 * self.reply_timeout_s + 10 * self.drain_quiet_s
        while True:
            try:
                data: str = gateway.read()
            except OSError as exc:
                self._link_lost("drain", exc)
            now = clock.now_s()
            if data:
                discarded += len(data)
                last = now
            elif now - last >= self.drain_quiet_s:
                return discarded
            if now - start > limit_s:
                self.close()
                raise StageConnectionError(
                    f"the C-867 at {self.where} keeps sending; cannot resynchronise"
                )
            clock.sleep_s(min(0.002, self.drain_quiet_s / 4))

    def _raw_exchange(self, command: str) -> str:
        """Send ``command`` and read one reply by GCS rules, bypassing pipython's parser."""
        gateway = self._gateway
        clock = self.link_clock
        try:
            gateway.send(command)
        except (OSError, GCSError) as exc:
            self._link_lost(command.strip(), exc)
        buffer = ""
        deadline = clock.now_s() + self.reply_timeout_s
        while True:
            try:
                data: str = gateway.read()
            except OSError as exc:
                self._link_lost(command.strip(), exc)
            if data:
                buffer += data
                deadline = clock.now_s() + self.reply_timeout_s
                if buffer.endswith("\n") and not buffer.endswith(" \n"):
                    return buffer
            elif clock.now_s() > deadline:
                raise _LinkSilentError(buffer)
            else:
                clock.sleep_s(0.0005)

    def _resync(self, what: str) -> None:
        """Drain, then ``ERR?`` until it yields a clean integer followed by silence."""
        for _ in range(RESYNC_ATTEMPTS):
            self._drain()
            try:
                reply = self._raw_exchange("ERR?\n")
            except _LinkSilentError:
                continue
            text = reply[:-1]
            if "\n" in text or "\r" in text:
                continue
            try:
                code = int(text.strip())
            except ValueError:
                continue
            if self._drain():
                continue  # something else arrived behind it: still out of step
            self._needs_resync = False
            if code not in (0, GCS_STOPPED):
                raise self._translate(code, f"GCS error {code}", what, False)
            return
        self.close()
        raise StageConnectionError(
            f"the C-867 at {self.where} does not answer ERR? cleanly after {what}; "
            "link closed (check the cable and power, then reconnect)"
        )

    # -- state ---------------------------------------------------------------------------
    def set_servo(self, on: bool) -> None:
        """``SVO <axis> 1|0``."""
        ax = self.axis
        self._call(f"SVO {ax} {int(on)}", lambda: self._device().SVO(ax, bool(on)))
        self._servo_known = bool(on)

    def servo_on(self) -> bool:
        """``SVO? <axis>``."""
        ax = self.axis
        on = bool(self._call(f"SVO? {ax}", lambda: self._device().qSVO(ax)[ax]))
        self._servo_known = on
        return on

    def reference(self, timeout_s: float = 60.0) -> None:
        """``FRF <axis>``, then poll ``FRF? <axis>`` on the clock until it reads 1.

        On timeout the axis is stopped and :class:`StageTimeoutError` raised; a stop
        meanwhile ends the wait with :class:`StageError`.
        """
        ax = self.axis
        with self._lock:
            if self._servo_known is False:
                raise ServoOffError("cannot reference with the servo off (switch it on)", code=5)
            self._call(f"FRF {ax}", lambda: self._device().FRF(ax), idempotent=False)
            self._referenced_known = False
            stops = self._stop_count
        self._wait_referenced(timeout_s, stops)

    def is_referenced(self) -> bool:
        """``FRF? <axis>``."""
        ax = self.axis
        ref = bool(self._call(f"FRF? {ax}", lambda: self._device().qFRF(ax)[ax]))
        self._referenced_known = ref
        return ref

    def position_deg(self) -> float:
        """``POS? <axis>``."""
        ax = self.axis
        return float(self._call(f"POS? {ax}", lambda: self._device().qPOS(ax)[ax]))

    def target_deg(self) -> float:
        """``MOV? <axis>``."""
        ax = self.axis
        return float(self._call(f"MOV? {ax}", lambda: self._device().qMOV(ax)[ax]))

    def is_moving(self) -> bool:
        """``#5`` (pipython maps the bits with ``SAI? ALL`` the first time)."""
        ax = self.axis
        return bool(self._call("#5", lambda: self._device().IsMoving(ax)[ax]))

    def on_target(self) -> bool:
        """``ONT? <axis>``."""
        ax = self.axis
        return bool(self._call(f"ONT? {ax}", lambda: self._device().qONT(ax)[ax]))

    def stop(self) -> None:
        """``HLT <axis>`` (smooth; error 10 is the expected acknowledgement); if HLT fails,
        ``#24`` (stop all, abrupt), again swallowing error 10."""
        ax = self.axis
        with self._lock:
            try:
                self._call(f"HLT {ax}", lambda: self._device().HLT(ax, noraise=True))
            except StageConnectionError:
                raise
            except StageError as first:
                try:
                    self._call("#24", lambda: self._device().StopAll(noraise=True))
                except StageError as second:
                    raise second from first
            self._count_stop()

    # -- motion --------------------------------------------------------------------------
    def move_to(self, angle_deg: float, speed_deg_s: float | None = None) -> None:
        """Start an absolute move; refuses before sending anything when the target or speed
        is unsafe, or when the servo is known to be off or the axis not referenced."""
        with self._lock:
            self.motion.resolve_speed(speed_deg_s)
            self.motion.check_target(angle_deg)
            self._device()
            if self._limit_problem is not None:
                raise self._limit_problem
            if self._servo_known is not True:
                raise ServoOffError(
                    f"move to {angle_deg:g} deg refused: the servo is off (make the axis "
                    "ready first)",
                    code=5,
                )
            if self._referenced_known is not True:
                raise NotReferencedError(
                    f"move to {angle_deg:g} deg refused: the axis is not referenced "
                    "(make the axis ready first)",
                    code=5,
                )
            super().move_to(angle_deg, speed_deg_s)

    def _start_move(self, target_deg: float, speed_deg_s: float) -> None:
        """``VEL <axis> <speed>`` then ``MOV <axis> <target>``."""
        ax, speed, target = self.axis, float(speed_deg_s), float(target_deg)
        with self._lock:
            self._set_ramp()
            self._call(
                f"VEL {ax} {speed:.12g}",
                lambda: self._device().VEL(ax, speed),
                speed_command=True,
            )
            self._call(f"MOV {ax} {target:.12g}", lambda: self._device().MOV(ax, target))
