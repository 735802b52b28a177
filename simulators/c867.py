"""A PI C-867 (GCS 2.0) emulator with one M-660 axis ``"1"``, on a pty or a TCP socket.

Three layers, kept apart:

* :class:`~simulators.c867_model.C867Model` (its own module) is the controller's state and
  rules: error register, servo / reference / motion state, the parameter table. Motion runs
  on an :class:`~simulators.kinematics.AxisKinematics` on the injected clock, so a tilt
  commanded over the wire moves the world that reads the same kinematics. The simulated
  stage uses the same model without any GCS text.
* :class:`~simulators.c867_gcs.C867Controller` (its own module) is the GCS 2.0 command set
  over that model. It has no I/O:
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
from simulators.c867_gcs import C867Controller
from simulators.c867_model import (
    C867Config,
    SimTimingSection,
)
from simulators.faults import C867Faults, C867FaultScript
from simulators.kinematics import AxisKinematics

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


def format_reply(lines: Iterable[str]) -> bytes:
    """Encode reply lines for the wire: ``SP LF`` after all but the last, LF after it."""
    return (" \n".join(lines) + "\n").encode(CODEPAGE, errors="replace")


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
