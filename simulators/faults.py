"""Fault injection for the simulated devices, configured per run.

A fault is described by *when* it strikes (a :class:`FaultSchedule` over the 1-based
occurrences of an event: the 3rd move, every 10th capture, …) and *what* it does (a field
of the device's fault dataclass). Schedules are pure functions of the occurrence number, so
a run with the same configuration fails at the same places every time, and
:class:`EventCounter` numbers the occurrences thread-safely.

One fault model per device, each the image of its lab-file section (``[faults.c867]``,
``[faults.camera]``) field for field: :class:`C867Faults` for the C-867 (emulated or
modelled in process under the simulated stage), :class:`CameraFaults` for the simulated
camera. ``from_section`` builds each from the section as plain data, so this module knows
nothing of the lab file's classes.
"""

from __future__ import annotations

import random
import threading
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Literal, Protocol

# Shared schedule logic -------------------------------------------------------------------


@dataclass(frozen=True)
class FaultSchedule:
    """Which occurrences (1-based) of an event a fault hits.

    An occurrence ``n`` is hit if it is listed in ``at``, or ``every > 0`` and ``n`` is a
    multiple of ``every``, or ``from_n > 0`` and ``n >= from_n``, or (when ``probability``
    is set) a draw seeded by ``(seed, n)`` falls below ``probability``. The random draw
    depends only on ``seed`` and ``n``, so it is reproducible and independent of how many
    other events happened in between. The default schedule never hits.
    """

    at: frozenset[int] = frozenset()
    every: int = 0
    from_n: int = 0
    probability: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if any(n < 1 for n in self.at):
            raise ValueError(f"fault occurrences are 1-based, got {sorted(self.at)}")
        if self.every < 0 or self.from_n < 0:
            raise ValueError("every and from_n must be >= 0 (0 disables them)")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"probability must be in [0, 1], got {self.probability}")

    @classmethod
    def on(cls, *occurrences: int) -> FaultSchedule:
        """Hit exactly the listed occurrences, e.g. ``FaultSchedule.on(3)`` for the third."""
        return cls(at=frozenset(occurrences))

    @classmethod
    def from_list(cls, occurrences: Iterable[int]) -> FaultSchedule:
        """Hit the occurrences in ``occurrences`` (e.g. a list read from a lab file)."""
        return cls(at=frozenset(occurrences))

    @property
    def active(self) -> bool:
        """True if this schedule can ever hit."""
        return bool(self.at) or self.every > 0 or self.from_n > 0 or self.probability > 0

    def hits(self, n: int) -> bool:
        """True if occurrence ``n`` (1-based) is hit."""
        if n < 1:
            return False
        if n in self.at:
            return True
        if self.every > 0 and n % self.every == 0:
            return True
        if self.from_n > 0 and n >= self.from_n:
            return True
        if self.probability > 0:
            return random.Random(f"{self.seed}:{n}").random() < self.probability
        return False


def schedule_from(entry: Mapping[str, object]) -> FaultSchedule:
    """A :class:`FaultSchedule` from plain data: ``{at, every, from_n, probability, seed}``
    (missing keys keep their defaults; other keys are ignored)."""
    at = entry.get("at", ())
    every = entry.get("every", 0)
    from_n = entry.get("from_n", 0)
    probability = entry.get("probability", 0.0)
    seed = entry.get("seed", 0)
    assert isinstance(at, Iterable) and isinstance(every, int) and isinstance(from_n, int)
    assert isinstance(probability, int | float) and isinstance(seed, int)
    return FaultSchedule(frozenset(int(n) for n in at), every, from_n, float(probability), seed)


class EventCounter:
    """Thread-safe counters of event occurrences, one per event name."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def next(self, event: str) -> int:
        """Count one more ``event`` and return its 1-based occurrence number."""
        with self._lock:
            n = self._counts.get(event, 0) + 1
            self._counts[event] = n
            return n

    def count(self, event: str) -> int:
        """How many times ``event`` has occurred so far."""
        with self._lock:
            return self._counts.get(event, 0)


# C-867 faults -----------------------------------------------------------------------------


C867FaultKind = Literal["silence", "garbage", "late", "disconnect", "ont_stuck", "motion_error"]
C867_FAULT_KINDS: tuple[C867FaultKind, ...] = (
    "silence",
    "garbage",
    "late",
    "disconnect",
    "ont_stuck",
    "motion_error",
)
"""Every kind of C-867 fault, in the order they strike when several hit one command."""
C867_WIRE_KINDS: frozenset[C867FaultKind] = frozenset({"silence", "garbage", "late"})
"""Kinds that act on the replies on a wire, so only an emulated controller has them."""
C867_MOTION_COMMANDS = frozenset({"MOV", "MVR", "FRF"})
"""Commands that end an ``ont_stuck`` fault."""


@dataclass(frozen=True)
class CommandFault:
    """One fault struck at the occurrences ``schedule`` of the received command ``command``
    (a GCS mnemonic such as ``"MOV"`` or ``"POS?"``), acting on ``replies`` replies from
    there on (``silence``, ``garbage``, ``late``), each ``delay_s`` real seconds late
    (``late``)."""

    command: str
    schedule: FaultSchedule = field(default_factory=FaultSchedule)
    replies: int = 1
    delay_s: float = 0.5


@dataclass(frozen=True)
class C867Faults:
    """Faults of the C-867 (emulated over a wire, or modelled in process by the simulated
    stage), struck at occurrences of the commands the controller receives.

    * ``silence``: the next ``replies`` replies are not sent (the host times out);
    * ``garbage``: the next ``replies`` replies are replaced by garbage;
    * ``late``: the next ``replies`` replies are sent ``delay_s`` real seconds late;
    * ``disconnect``: the link drops (the host must reconnect);
    * ``ont_stuck``: ``ONT?`` reads 0 until the next motion command (MOV, MVR, FRF);
    * ``motion_error``: following error: the axis stops at once, the servo drops, GCS error
      −1024.

    The first three act on the wire and exist only for an emulated controller. The simulated
    stage stands for its calls with the commands the C-867 driver sends for them (``MOV``
    for a move, ``ONT?`` for on-target, ``FRF`` for referencing …), so the other three
    strike it at the same kinds of places.
    """

    silence: tuple[CommandFault, ...] = ()
    garbage: tuple[CommandFault, ...] = ()
    late: tuple[CommandFault, ...] = ()
    disconnect: tuple[CommandFault, ...] = ()
    ont_stuck: tuple[CommandFault, ...] = ()
    motion_error: tuple[CommandFault, ...] = ()

    @classmethod
    def from_section(cls, section: Mapping[str, Sequence[Mapping[str, object]]]) -> C867Faults:
        """From a lab file's ``[faults.c867]`` section as plain data (``model_dump()``):
        per kind a list of ``{command, replies, delay_s?, at, every, from_n, probability,
        seed}``."""

        def rule(entry: Mapping[str, object]) -> CommandFault:
            schedule = schedule_from(entry)
            replies = entry.get("replies", 1)
            delay_s = entry.get("delay_s", 0.5)
            assert isinstance(replies, int) and isinstance(delay_s, int | float)
            return CommandFault(str(entry["command"]), schedule, replies, float(delay_s))

        return cls(
            **{kind: tuple(rule(e) for e in section.get(kind, ())) for kind in C867_FAULT_KINDS}
        )

    def rules(self) -> list[tuple[C867FaultKind, CommandFault]]:
        """Every rule with its kind, in :data:`C867_FAULT_KINDS` order."""
        return [(kind, rule) for kind in C867_FAULT_KINDS for rule in getattr(self, kind)]

    @property
    def wire_kinds(self) -> list[C867FaultKind]:
        """The kinds used here that need a wire."""
        return [kind for kind, _ in self.rules() if kind in C867_WIRE_KINDS]


class C867Axis(Protocol):
    """Where axis faults land: the controller model."""

    def set_ont_stuck(self, stuck: bool = True) -> None: ...

    def trigger_motion_error(self) -> None: ...


class C867Link(Protocol):
    """Where ``disconnect`` lands: the emulator's wire or the simulated stage's link."""

    def disconnect(self) -> None: ...


class C867Wire(Protocol):
    """Where the wire kinds land: the emulator's replies."""

    def silence_next(self, count: int) -> None: ...

    def garble_next(self, text: str = ..., count: int = 1) -> None: ...

    def delay_next(self, delay_s: float, count: int = 1) -> None: ...


class C867FaultScript:
    """Strikes :class:`C867Faults` at the commands a C-867 receives.

    :meth:`before` is called with every received command before the controller acts on
    it, so a fault armed for the struck command applies to its own reply. Occurrences are
    counted per mnemonic; :meth:`injected` counts the faults struck, by ``"c867 <kind>"``.
    Attach where the faults land (:meth:`attach`) before the first command.
    """

    def __init__(self, faults: C867Faults) -> None:
        self.faults = faults
        self._rules = faults.rules()
        self._axis: C867Axis | None = None
        self._link: C867Link | None = None
        self._wire: C867Wire | None = None
        self._counts: Counter[str] = Counter()
        self._injected: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._ont_stuck = False

    def attach(self, axis: C867Axis, link: C867Link, wire: C867Wire | None = None) -> None:
        """Set where the faults land; without a ``wire`` (the simulated stage) the wire
        kinds are refused with :class:`ValueError`."""
        if wire is None and self.faults.wire_kinds:
            kinds = ", ".join(sorted(set(self.faults.wire_kinds)))
            raise ValueError(f"C-867 faults {kinds} act on a wire: they need the emulated C-867")
        self._axis, self._link, self._wire = axis, link, wire

    def before(self, command: str) -> None:
        parts = command.split()
        if not parts:
            return
        mnemonic = parts[0].upper()
        with self._lock:
            self._counts[mnemonic] += 1
            n = self._counts[mnemonic]
            axis, link, wire = self._axis, self._link, self._wire
            assert axis is not None and link is not None, "attach() the script first"
            if self._ont_stuck and mnemonic in C867_MOTION_COMMANDS:
                self._ont_stuck = False
                axis.set_ont_stuck(False)
            for kind, rule in self._rules:
                if rule.command == mnemonic and rule.schedule.hits(n):
                    self._strike(kind, rule, axis, link, wire)
                    self._injected[f"c867 {kind}"] += 1

    def _strike(
        self,
        kind: C867FaultKind,
        rule: CommandFault,
        axis: C867Axis,
        link: C867Link,
        wire: C867Wire | None,
    ) -> None:
        if kind in C867_WIRE_KINDS:
            assert wire is not None  # attach() refuses wire kinds without a wire
            if kind == "silence":
                wire.silence_next(rule.replies)
            elif kind == "garbage":
                wire.garble_next(count=rule.replies)
            else:
                wire.delay_next(rule.delay_s, rule.replies)
        elif kind == "disconnect":
            link.disconnect()
        elif kind == "ont_stuck":
            self._ont_stuck = True
            axis.set_ont_stuck(True)
        elif kind == "motion_error":
            axis.trigger_motion_error()

    def injected(self) -> dict[str, int]:
        """Faults struck so far, by ``"c867 <kind>"``."""
        with self._lock:
            return dict(self._injected)


# End of the C-867 section ------------------------------------------------------------------


# Camera faults ---------------------------------------------------------------------------
#
# The simulated camera (simulators.sim_camera) counts capture attempts, connects and
# configure calls from 1 and asks CameraFaults which fault, if any, hits each; the errors
# carry libgphoto2's result codes (gphoto2 camera spec §3.2), so retry logic can be tested
# against exactly what the real backend raises.

GP_ERROR = -1
"""Unspecified error: PTP GeneralError, AccessDenied, invalid handle …"""
GP_ERROR_BAD_PARAMETERS = -2
GP_ERROR_NO_MEMORY = -3
"""StoreFull during capture (card full)."""
GP_ERROR_IO = -7
GP_ERROR_TIMEOUT = -10
GP_ERROR_IO_USB_FIND = -52
"""Camera unplugged, powered off or crashed."""
GP_ERROR_MODEL_NOT_FOUND = -105
"""No camera detected when opening a session."""
GP_ERROR_CAMERA_BUSY = -110
"""PTP DeviceBusy (0x2019)."""
GP_ERROR_CAMERA_ERROR = -113
"""The camera could not complete the operation."""

CameraFaultKind = str
"""One of ``"hang"``, ``"disconnect"``, ``"busy"``, ``"timeout"``, ``"storage_full"``,
``"error"``, ``"broken"``."""


@dataclass(frozen=True)
class CameraFaults:
    """Faults of the simulated camera, scheduled over capture attempts and connects.

    Capture attempts are numbered from 1, failed attempts included, so
    ``busy=FaultSchedule.on(5, 6)`` fails the 5th and 6th attempts and lets the 7th (the
    second retry) through. At most one fault applies to an attempt, in the order of
    :meth:`capture_fault`.

    * ``hang``: the capture blocks for ``hang_s`` seconds of clock time (beyond any sane
      watchdog; on a virtual clock time jumps), then fails with
      :class:`~drivers.errors.CameraTimeoutError` (−10).
    * ``disconnect``: the camera goes away (−52, :class:`CameraDisconnectedError`); every
      call fails until a ``connect`` succeeds, and connects fail with −105 until
      ``disconnect_s`` seconds have passed on the clock.
    * ``busy``: :class:`CameraBusyError` (−110), transient.
    * ``timeout``: :class:`CameraTimeoutError` (−10) after ``timeout_s`` of clock time.
    * ``storage_full``: :class:`CameraStorageFullError` (−3).
    * ``error``: :class:`CameraError` with ``error_code`` (default −1),
      a transient failure for the attempts it lists.
    * ``broken_from``: from this attempt on (0 = never) every capture fails with −113,
      also after reconnecting: a permanent failure.
    * ``connect_fail``: the listed connect attempts fail with −105.
    * ``config_reject``: the listed ``configure`` calls fail with
      :class:`CameraConfigError` (−1, the camera refused the value).
    """

    hang: FaultSchedule = field(default_factory=FaultSchedule)
    hang_s: float = 600.0
    disconnect: FaultSchedule = field(default_factory=FaultSchedule)
    disconnect_s: float = 0.0
    busy: FaultSchedule = field(default_factory=FaultSchedule)
    timeout: FaultSchedule = field(default_factory=FaultSchedule)
    timeout_s: float = 10.0
    storage_full: FaultSchedule = field(default_factory=FaultSchedule)
    error: FaultSchedule = field(default_factory=FaultSchedule)
    error_code: int = GP_ERROR
    broken_from: int = 0
    connect_fail: FaultSchedule = field(default_factory=FaultSchedule)
    config_reject: FaultSchedule = field(default_factory=FaultSchedule)

    def __post_init__(self) -> None:
        for name in ("hang_s", "disconnect_s", "timeout_s"):
            value = getattr(self, name)
            if not value >= 0.0:
                raise ValueError(f"CameraFaults.{name} must be >= 0 s, got {value}")
        if self.broken_from < 0:
            raise ValueError("CameraFaults.broken_from must be >= 0 (0 disables it)")
        if self.error_code >= 0:
            raise ValueError("CameraFaults.error_code must be a negative gphoto2 code")

    @classmethod
    def from_section(cls, section: Mapping[str, object]) -> CameraFaults:
        """From a lab file's ``[faults.camera]`` section as plain data (``model_dump()``):
        schedules as ``{at, every, from_n, probability, seed}``, the other fields as they
        are (same names as here)."""
        values: dict[str, object] = {}
        for f in fields(cls):
            if f.name not in section:
                continue
            value = section[f.name]
            values[f.name] = schedule_from(value) if isinstance(value, Mapping) else value
        return cls(**values)  # type: ignore[arg-type]

    def capture_fault(self, n: int) -> CameraFaultKind | None:
        """The fault hitting capture attempt ``n`` (1-based), or ``None``."""
        if self.broken_from > 0 and n >= self.broken_from:
            return "broken"
        for kind, schedule in (
            ("hang", self.hang),
            ("disconnect", self.disconnect),
            ("busy", self.busy),
            ("timeout", self.timeout),
            ("storage_full", self.storage_full),
            ("error", self.error),
        ):
            if schedule.hits(n):
                return kind
        return None


def camera_fault_error(kind: CameraFaultKind, n: int, code: int = GP_ERROR) -> Exception:
    """The exception the simulated camera raises for fault ``kind`` on attempt ``n``.

    ``code`` is used for the generic ``"error"`` kind.
    """
    from drivers.errors import (
        CameraBusyError,
        CameraDisconnectedError,
        CameraError,
        CameraStorageFullError,
        CameraTimeoutError,
    )

    where = f"(simulated fault on capture attempt {n})"
    if kind == "hang" or kind == "timeout":
        return CameraTimeoutError(f"capture timed out {where}", GP_ERROR_TIMEOUT)
    if kind == "disconnect":
        return CameraDisconnectedError(f"camera disconnected {where}", GP_ERROR_IO_USB_FIND)
    if kind == "busy":
        return CameraBusyError(f"camera busy: I/O in progress {where}", GP_ERROR_CAMERA_BUSY)
    if kind == "storage_full":
        return CameraStorageFullError(f"camera storage full {where}", GP_ERROR_NO_MEMORY)
    if kind == "broken":
        return CameraError(f"camera could not complete {where}", GP_ERROR_CAMERA_ERROR)
    if kind == "error":
        return CameraError(f"unspecified camera error {where}", code)
    raise ValueError(f"unknown camera fault kind {kind!r}")


# End of the camera section ---------------------------------------------------------------
