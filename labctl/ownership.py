"""One owner per device: a labctl process that uses the stage or the camera owns it.

A claim is an exclusive ``flock`` on a lock file in the lock folder
(``$LABCTL_LOCK_DIR``, else ``/run/lock/labctl``, else ``<tmp>/labctl-locks``), named after
the device (``stage-dev-ttyUSB0.lock``, ``stage-tcp-127.0.0.1-50000.lock``,
``camera-nikon-dsc-d7100.lock``), and for a serial stage also a ``flock`` on the device node
itself, which keeps out other programs that lock the port the same way (pyserial's
``exclusive=True``). The lock file holds the owner's pid, command line and start time, so a
second process is refused at once, before it opens the device, with one line naming the
owner: ``stage in use by pid 4242: labctl run …``. The kernel drops the locks when the owner
exits, however it exits; a stale file without a lock means nothing.

Stopping through the owner (``labctl stage stop`` while another labctl process owns the
stage): :func:`request_stop` sends the owner SIGINT — the same path as Ctrl-C, which halts
the stage from a helper thread within milliseconds — and waits for the owner's report.
The owner, once its stage is at rest, calls :meth:`Claim.report_stopped`, which writes
``<lock name>.stopped.json`` (pid, position in degrees, wall time, or the error if the stop
could not go out). Simulated devices (the simulated stage, an emulator a run starts for
itself, the simulated camera) live inside one process and are never claimed.

Times are seconds; waiting is done on an injected :class:`~labctl.clock.Clock`.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import fcntl
import json
import os
import re
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from labctl.atomic import write_atomic
from labctl.clock import Clock, WallClock
from labctl.errors import UserError

if TYPE_CHECKING:
    from drivers.stage import Stage
    from labctl.lab import CameraSection, Lab, StageSection

LOCK_DIR_ENV = "LABCTL_LOCK_DIR"
"""Environment variable naming the lock folder (tests point it at a temporary folder)."""
SYSTEM_LOCK_DIR = Path("/run/lock/labctl")
EXIT_IN_USE = 3
"""Exit code of a command refused because another process owns the device."""
STOP_WAIT_S = 10.0
"""How long ``stage stop`` waits for the owner's report, s."""
AT_REST_TIMEOUT_S = 5.0
"""How long an owner waits for its stage to come to rest after a stop, s."""
_POLL_S = 0.01


def lock_dir() -> Path:
    """The lock folder: ``$LABCTL_LOCK_DIR``, else ``/run/lock/labctl`` where ``/run/lock``
    is writable, else ``<tmp>/labctl-locks``."""
    env = os.environ.get(LOCK_DIR_ENV)
    if env:
        return Path(env)
    if os.access(SYSTEM_LOCK_DIR.parent, os.W_OK) or os.access(SYSTEM_LOCK_DIR, os.W_OK):
        return SYSTEM_LOCK_DIR
    return Path(tempfile.gettempdir()) / "labctl-locks"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.]+", "-", text).strip("-").lower() or "device"


@dataclass(frozen=True)
class Device:
    """A device that can be claimed: its kind, lock name and (serial stage) device node."""

    kind: str
    """``"stage"`` or ``"camera"``."""
    key: str
    """Lock name, unique per physical device (the resolved port, the camera's serial)."""
    label: str
    """How the operator names it (``/dev/ttyUSB0``, ``Nikon DSC D7100``)."""
    node: str | None = None
    """Device node also locked (serial ports)."""


def stage_device(section: StageSection) -> Device | None:
    """The claimable device of a lab's stage section (None for simulated stages)."""
    if section.backend == "c867":
        node = os.path.realpath(section.port)
        return Device("stage", f"stage-{_slug(node)}", section.port, node)
    if section.backend == "c867-tcp":
        where = f"{section.host}:{section.tcp_port}"
        return Device("stage", f"stage-tcp-{_slug(where)}", where)
    return None


def camera_device(section: CameraSection) -> Device | None:
    """The claimable device of a lab's camera section (None for the simulated camera).

    The USB address of a camera changes on every replug, so the lock is named after the
    body's serial when the lab file gives one, else after the model."""
    if section.backend != "gphoto2":
        return None
    name = section.serial or section.model
    return Device("camera", f"camera-{_slug(name)}", section.model)


@dataclass(frozen=True)
class Owner:
    """Who holds a device, as its lock file says."""

    pid: int
    command: str
    since_utc: str

    def line(self, device: Device) -> str:
        """``stage in use by pid N: labctl run …``."""
        return f"{device.kind} in use by pid {self.pid}: {self.command or '?'}"


class DeviceInUseError(UserError):
    """Another process owns the device; nothing was sent to it."""

    exit_code = EXIT_IN_USE

    def __init__(self, message: str, device: Device, owner: Owner | None) -> None:
        super().__init__(message)
        self.device = device
        self.owner = owner


@dataclass(frozen=True)
class StopReport:
    """What an owner reported after a stop request."""

    pid: int
    ok: bool
    position_deg: float | None
    message: str
    wall_time_s: float


def _paths(device: Device) -> tuple[Path, Path]:
    folder = lock_dir()
    return folder / f"{device.key}.lock", folder / f"{device.key}.stopped.json"


def _ensure_dir(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if folder == SYSTEM_LOCK_DIR:
            with contextlib.suppress(OSError):
                folder.chmod(0o1777)  # every lab account locks here
    except OSError as exc:
        raise UserError(
            f"{folder}: cannot create the lock folder ({exc.strerror}); set {LOCK_DIR_ENV} "
            "to a writable folder"
        ) from None


def _read_owner(fd: int) -> Owner | None:
    try:
        data = os.pread(fd, 65536, 0)
        doc = json.loads(data.decode("utf-8"))
        return Owner(int(doc["pid"]), str(doc.get("command", "")), str(doc.get("since", "")))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def holders(node: str) -> list[tuple[int, str]]:
    """Processes with ``node`` open (pid, command line), as far as /proc shows them."""
    out: list[tuple[int, str]] = []
    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return out
    for pid in pids:
        fd_dir = f"/proc/{pid}/fd"
        try:
            fds = os.listdir(fd_dir)
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"{fd_dir}/{fd}") == node:
                    out.append((pid, process_command(pid)))
                    break
            except OSError:
                continue
    return out


def process_command(pid: int) -> str:
    """The command line of ``pid`` (``labctl …`` for a labctl process), or ""."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return ""
    args = [a.decode("utf-8", "replace") for a in raw.split(b"\0") if a]
    if len(args) >= 3 and args[1] == "-m" and args[2] == "labctl":
        args = ["labctl", *args[3:]]
    return " ".join(args)


class Claim:
    """This process's exclusive claim of one device; :meth:`release` (or leaving the
    ``with`` block, or exiting) gives it up."""

    def __init__(self, device: Device, fd: int, node_fd: int | None) -> None:
        self.device = device
        self._fd: int | None = fd
        self._node_fd = node_fd
        self._reported = False
        self._report_lock = threading.Lock()

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    @property
    def held(self) -> bool:
        """True until released."""
        return self._fd is not None

    def release(self) -> None:
        """Drop the locks (idempotent). The lock file stays; without a lock it is stale."""
        fd, self._fd = self._fd, None
        node_fd, self._node_fd = self._node_fd, None
        for f in (node_fd, fd):
            if f is not None:
                with contextlib.suppress(OSError):
                    os.close(f)

    def report_stopped(self, stage: Stage, clock: Clock | None = None) -> StopReport:
        """Stop ``stage`` (again), wait until it is at rest, and write the stop report that
        a ``stage stop`` of another process waits for. Once per claim; never raises for a
        device error (the report then says the stop failed)."""
        from drivers.errors import DeviceError

        with self._report_lock:
            position: float | None = None
            try:
                stage.stop()
                wait = clock or stage.clock
                stage.motion.wait_until(
                    lambda: not stage.is_moving(), wait, AT_REST_TIMEOUT_S, "the stage at rest"
                )
                position = stage.position_deg()
                ok, message = True, f"stopped at {position:.4f} deg"
            except DeviceError as exc:
                ok, message = False, f"stop not confirmed: {type(exc).__name__}: {exc}"
            report = StopReport(os.getpid(), ok, position, message, wall_now_s())
            if not self._reported:
                self._reported = True
                _write_report(self.device, report)
            return report


def wall_now_s() -> float:
    """Wall time, s since the epoch (the stop report's time stamp)."""
    return dt.datetime.now(dt.UTC).timestamp()


def _write_report(device: Device, report: StopReport) -> None:
    _, path = _paths(device)
    doc = {
        "pid": report.pid,
        "ok": report.ok,
        "position_deg": report.position_deg,
        "message": report.message,
        "wall_time_s": report.wall_time_s,
    }
    with contextlib.suppress(OSError):
        write_atomic(path, (json.dumps(doc) + "\n").encode(), mode=0o666)


def read_report(device: Device) -> StopReport | None:
    """The last stop report for ``device``, if any."""
    _, path = _paths(device)
    try:
        doc = json.loads(path.read_text())
        pos = doc.get("position_deg")
        return StopReport(
            int(doc["pid"]),
            bool(doc["ok"]),
            None if pos is None else float(pos),
            str(doc.get("message", "")),
            float(doc["wall_time_s"]),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None


_early: dict[str, Claim] = {}
"""Claims taken by :func:`early_claims` before the lab file was fully loaded, handed over
to the first :func:`claim` of the same device."""


def claim(device: Device, command: str) -> Claim:
    """Claim ``device`` for this process, or raise :class:`DeviceInUseError` naming the
    owner. Nothing is sent to the device; a serial port is opened only to lock its node
    (no byte is written), and only once the lock file was won."""
    early = _early.pop(device.key, None)
    if early is not None and early.held:
        return early
    folder = lock_dir()
    _ensure_dir(folder)
    path, _ = _paths(device)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except OSError as exc:
        raise UserError(f"{path}: cannot open the lock file ({exc.strerror})") from None
    with contextlib.suppress(OSError):
        os.fchmod(fd, 0o666)  # another lab account may claim the device later
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            os.close(fd)
            raise
        owner = _read_owner(fd)
        for _ in range(20):  # the owner writes its name right after locking
            if owner is not None:
                break
            threading.Event().wait(0.005)
            owner = _read_owner(fd)
        os.close(fd)
        line = owner.line(device) if owner else f"{device.kind} in use by another process"
        raise DeviceInUseError(line, device, owner) from None
    doc = {"pid": os.getpid(), "command": command, "since": _utc_text(), "device": device.label}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(doc) + "\n").encode("utf-8"), 0)
    node_fd = _lock_node(device, fd)
    return Claim(device, fd, node_fd)


def _lock_node(device: Device, lock_fd: int) -> int | None:
    """flock the device node too (None when it cannot be opened: connect then says why)."""
    if device.node is None:
        return None
    try:
        node_fd = os.open(device.node, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(node_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(node_fd)
        os.close(lock_fd)
        found = holders(device.node)
        who = ", ".join(f"pid {p}: {c or '?'}" for p, c in found) or "another program"
        raise DeviceInUseError(
            f"{device.kind} port {device.label} is locked by {who}", device, None
        ) from None
    return node_fd


def _utc_text() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def owner_of(device: Device) -> Owner | None:
    """The current owner of ``device`` (None when nobody holds its lock)."""
    path, _ = _paths(device)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return _read_owner(fd) or Owner(0, "", "")
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def claims(devices: list[Device | None], command: str) -> Iterator[dict[str, Claim]]:
    """Claim every device given (``None`` entries are skipped), by kind; all or none."""
    held: dict[str, Claim] = {}
    try:
        for device in devices:
            if device is not None:
                held[device.kind] = claim(device, command)
        yield held
    finally:
        for c in held.values():
            c.release()


def lab_devices(lab: Lab) -> list[Device | None]:
    """The claimable devices of a lab: its stage and its camera."""
    return [stage_device(lab.stage), camera_device(lab.camera)]


@contextlib.contextmanager
def early_claims(lab_arg: str | None, command: str) -> Iterator[None]:
    """Claim the devices a lab file names explicitly before anything heavy is imported or
    validated, so that a second process is refused at once; the full load then finds its
    claims already held (:func:`claim` takes them over). Leftovers are released on exit.

    Only what the file states is used (``stage.port``, ``stage.host``/``tcp_port``,
    ``camera.serial``/``model``); anything unclear is left to the normal claim.
    """
    try:
        for device in explicit_devices(lab_arg):
            _early[device.key] = claim(device, command)
        yield
    finally:
        for key in list(_early):
            _early.pop(key).release()


def explicit_devices(lab_arg: str | None) -> list[Device]:
    """The devices a lab file (path or shipped name) names explicitly, read with the TOML
    parser alone (fast, no validation); [] when unclear."""
    import tomllib

    if lab_arg is None:
        return []
    path = Path(lab_arg)
    if "/" not in lab_arg and not lab_arg.endswith(".toml"):
        path = Path(__file__).parent / "labs" / f"{lab_arg}.toml"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return []  # the normal load reports it
    stage, camera = data.get("stage"), data.get("camera")
    out: list[Device] = []
    if isinstance(stage, dict):
        backend = stage.get("backend")
        port, host, tcp = stage.get("port"), stage.get("host"), stage.get("tcp_port")
        if backend == "c867" and isinstance(port, str) and port:
            node = os.path.realpath(port)
            out.append(Device("stage", f"stage-{_slug(node)}", port, node))
        elif backend == "c867-tcp" and isinstance(host, str) and isinstance(tcp, int):
            where = f"{host}:{tcp}"
            out.append(Device("stage", f"stage-tcp-{_slug(where)}", where))
    if isinstance(camera, dict) and camera.get("backend") == "gphoto2":
        name = camera.get("serial") or camera.get("model")
        if isinstance(name, str) and name:
            out.append(Device("camera", f"camera-{_slug(name)}", str(camera.get("model", name))))
    return out


# -- stop through the owner -----------------------------------------------------------------


def request_stop(
    device: Device,
    owner: Owner,
    *,
    clock: Clock | None = None,
    timeout_s: float | None = None,
    released: Callable[[], bool] | None = None,
) -> StopReport | None:
    """Ask the owning process to halt (SIGINT, as Ctrl-C) and wait for its stop report.

    Returns the report, or None when the owner let go of the device without one (then the
    caller stops the stage itself). Raises :class:`UserError` when the owner cannot be
    signalled or does not report within ``timeout_s`` (default :data:`STOP_WAIT_S`).
    """
    clock = clock or WallClock()
    timeout_s = STOP_WAIT_S if timeout_s is None else timeout_s
    released = released or (lambda: owner_of(device) is None)
    asked_at = wall_now_s()
    try:
        os.kill(owner.pid, signal.SIGINT)
    except ProcessLookupError:
        return None
    except PermissionError:
        raise UserError(
            f"{owner.line(device)}; cannot ask it to halt (it belongs to another user): "
            "stop it from its own session"
        ) from None
    deadline = clock.now_s() + timeout_s
    while clock.now_s() < deadline:
        report = read_report(device)
        if report is not None and report.pid == owner.pid and report.wall_time_s >= asked_at:
            return report
        if released():
            report = read_report(device)
            if report is not None and report.pid == owner.pid and report.wall_time_s >= asked_at:
                return report
            return None
        clock.sleep_s(_POLL_S)
    raise UserError(
        f"{owner.line(device)}; it was asked to halt (SIGINT) but did not report the stage "
        f"stopped within {timeout_s:g} s: check the stage"
    )
