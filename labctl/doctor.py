"""``labctl doctor [--lab LAB]``: the pre-flight check of a rig, one line per item.

Stage (C-867 on a serial port): the port is present and readable/writable (else the group
to join, usually ``dialout``), nobody else holds it (a labctl owner, a program that locked
the node, a program that has it open, a UUCP lock file), the controller answers, names
itself a C-867 and its stage an M-660, the lab's limits fit the controller's, and the axis
is referenced. Camera (gphoto2): no gvfs volume monitor grabbing PTP cameras, no other
owner, libgphoto2 sees the lab's model, the session opens (not held by another program),
battery or AC power, the capture target labctl uses (the body's internal RAM). Output
folder: writable, with the free space a run of the protocol needs (the same estimate and
reserve as ``labctl run``; without ``--protocol`` the largest shipped protocol).

Nothing moves: the controller is only asked (connect reads), the camera only read. While
it checks, doctor owns the devices (:mod:`labctl.ownership`), so no run starts under it.
Exit 0 only when every item passed. Times are seconds; angles degrees.
"""

from __future__ import annotations

import contextlib
import grp
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from labctl import ownership
from labctl.clock import WallClock
from labctl.errors import UserError

if TYPE_CHECKING:
    from labctl.lab import Lab, LoadedLab

GVFS_PROCESSES = ("gvfs-gphoto2-volume-monitor", "gvfsd-gphoto2")
"""Desktop services that claim every PTP camera as it appears (spec §2.7)."""
MIN_BATTERY_PERCENT = 40
"""Below this battery level (without AC power) the camera is not ready, %."""
CLAIM_ERRORS = (-53, -60)
"""libgphoto2 codes for a camera another program holds (could not claim, locked)."""


@dataclass(frozen=True)
class Check:
    """One item: passed or not, what was found, and the fix when it failed."""

    item: str
    ok: bool
    detail: str
    fix: str = ""

    def line(self) -> str:
        """``ok    item    detail`` or ``FAIL  item    detail — fix: …``."""
        text = f"{'ok' if self.ok else 'FAIL':<5} {self.item:<17} {self.detail}"
        return text + (f" — fix: {self.fix}" if not self.ok and self.fix else "")


def run(loaded: LoadedLab, protocol: str | None, out_dir: Path, out: TextIO) -> int:
    """Check the rig of ``loaded``; print one line per item; 0 when ready, else 1."""
    print(f"labctl doctor: lab {loaded.source} ({loaded.lab.lab.description})", file=out)
    checks: list[Check] = []
    groups: tuple[Callable[[], list[Check]], ...] = (
        lambda: stage_checks(loaded),
        lambda: camera_checks(loaded),
        lambda: [disk_check(loaded.lab, protocol, out_dir)],
    )
    for group in groups:
        for check in group():
            checks.append(check)
            print(check.line(), file=out, flush=True)
    failed = sum(not c.ok for c in checks)
    if failed:
        print(f"rig not ready: {failed} of {len(checks)} checks failed", file=out)
        return 1
    print(f"rig ready: {len(checks)} checks passed", file=out)
    return 0


# -- the stage ---------------------------------------------------------------------------------


def stage_checks(loaded: LoadedLab) -> list[Check]:
    """The stage items of ``loaded``'s lab."""
    lab = loaded.lab
    s = lab.stage
    if s.backend == "sim":
        return [Check("stage", True, "simulated: nothing to check")]
    if s.backend == "c867-emulator":
        return [Check("stage", True, "emulated C-867, started by each run: nothing to check")]
    out: list[Check] = []
    if s.backend == "c867":
        port_checks = _port_checks(s.port)
        out += port_checks
        if not all(c.ok for c in port_checks):
            return out
    device = ownership.stage_device(s)
    assert device is not None
    owner_check, held = _claim_for_check(device, loaded.source, _stage_holders(s.port, s.backend))
    out.append(owner_check)
    if held is None:
        return out
    with held:
        out += _controller_checks(lab, loaded.source)
    return out


def _port_checks(port: str) -> list[Check]:
    if not os.path.exists(port):
        return [
            Check(
                "stage port",
                False,
                f"{port} does not exist",
                "plug in the C-867's USB cable and switch the controller on (its FTDI bridge, "
                "USB id 1a72:1009, appears as /dev/ttyUSBn: ls /dev/serial/by-id/), then set "
                "stage.port in the lab file",
            )
        ]
    real = os.path.realpath(port)
    shown = port if real == port else f"{port} -> {real}"
    if not os.access(port, os.R_OK | os.W_OK):
        group = _group_of(port)
        return [
            Check(
                "stage port",
                False,
                f"{shown} is not readable and writable for this account",
                f"add the account to the port's group {group}: sudo usermod -aG {group} "
                "$USER, then log out and in",
            )
        ]
    return [Check("stage port", True, f"{shown} present, readable and writable")]


def _group_of(path: str) -> str:
    try:
        return grp.getgrgid(os.stat(path).st_gid).gr_name
    except (OSError, KeyError):
        return "dialout"


def _stage_holders(port: str, backend: str) -> list[str]:
    """Other programs that hold the serial port without labctl's lock: open in a process
    (a pty's other end is its server, so ptys are not scanned) or a UUCP lock file."""
    if backend != "c867":
        return []
    node = os.path.realpath(port)
    found: list[str] = []
    if not node.startswith("/dev/pts/"):
        found += [f"pid {pid} ({cmd or '?'}) has it open" for pid, cmd in ownership.holders(node)]
    uucp = Path("/run/lock") / f"LCK..{os.path.basename(node)}"
    with contextlib.suppress(OSError, ValueError):
        pid = int(uucp.read_text().split()[0])
        if pid > 0 and Path(f"/proc/{pid}").exists():
            found.append(f"pid {pid} ({ownership.process_command(pid) or '?'}) locked it ({uucp})")
    return found


def _claim_for_check(
    device: ownership.Device, lab_source: str, foreign: list[str]
) -> tuple[Check, ownership.Claim | None]:
    """The ownership item, and this process's claim when the device is free."""
    item = f"{device.kind} owner"
    if foreign:
        fix = "close that program (minicom, screen, another script) and run doctor again"
        return Check(item, False, f"{device.label}: " + "; ".join(foreign), fix), None
    try:
        held = ownership.claim(device, f"labctl doctor --lab {lab_source}")
    except ownership.DeviceInUseError as busy:
        fix = "wait for it to end"
        if device.kind == "stage" and busy.owner is not None:
            fix += f", or halt it: labctl stage stop --lab {lab_source}"
        return Check(item, False, str(busy), fix), None
    return Check(item, True, f"{device.label}: no other process holds it"), held


def _controller_checks(lab: Lab, lab_source: str) -> list[Check]:
    from drivers.errors import DeviceError
    from labctl.rig import open_stage

    stage = open_stage(lab, WallClock())
    where = (
        lab.stage.port if lab.stage.backend == "c867" else f"{lab.stage.host}:{lab.stage.tcp_port}"
    )
    try:
        stage.connect()
    except DeviceError as exc:
        return [
            Check(
                "controller",
                False,
                f"{where}: {exc}",
                f"check the controller's power and cable, and stage.baud ({lab.stage.baud}) "
                "against its DIP switches",
            )
        ]
    try:
        ident = stage.identity()
        out: list[Check] = []
        what = (
            f"{ident.model} (serial {ident.serial}, firmware {ident.firmware}), stage {ident.stage}"
        )
        if ident.stage.startswith("M-660"):
            out.append(Check("controller", True, what))
        else:
            out.append(
                Check(
                    "controller",
                    False,
                    f"{what}: not an M-660",
                    "the controller is set up for another stage: select the M-660 on it "
                    "(PIMikroMove, CST) or check which stage is plugged in",
                )
            )
        problem = getattr(stage, "limit_problem", None)
        if problem is not None:
            out.append(Check("soft limits", False, str(problem), "narrow them in the lab file"))
        else:
            lim = lab.stage
            out.append(
                Check(
                    "soft limits",
                    True,
                    f"[{lim.min_deg:g}, {lim.max_deg:g}] deg, up to {lim.max_speed_deg_s:g} "
                    "deg/s: within the controller's",
                )
            )
        out.append(_reference_check(stage, lab_source))
        return out
    except DeviceError as exc:
        return [Check("controller", False, f"{where}: {exc}", "check the cable and power")]
    finally:
        stage.close()


def _reference_check(stage: Any, lab_source: str) -> Check:
    referenced, servo, position = stage.is_referenced(), stage.servo_on(), stage.position_deg()
    if not referenced:
        return Check(
            "stage reference",
            False,
            f"not referenced (servo {'on' if servo else 'off'}, at {position:.4f} deg): a run "
            "would start with a reference move",
            f"labctl stage reference --lab {lab_source} (the stage turns to its reference "
            "switch: do it before mounting a sample)",
        )
    servo_text = "servo on" if servo else "servo off (a run switches it on; it does not move)"
    return Check("stage reference", True, f"referenced, {servo_text}, at {position:.4f} deg")


# -- the camera --------------------------------------------------------------------------------


def camera_checks(loaded: LoadedLab) -> list[Check]:
    """The camera items of ``loaded``'s lab."""
    lab = loaded.lab
    if lab.camera.backend == "sim":
        return [Check("camera", True, "simulated: nothing to check")]
    out: list[Check] = []
    gvfs = processes_named(GVFS_PROCESSES)
    if gvfs:
        names = ", ".join(f"{name} (pid {pid})" for pid, name in gvfs)
        out.append(
            Check(
                "camera grabbers",
                False,
                f"{names} claims PTP cameras as they appear",
                "gio mount -s gphoto2; systemctl --user stop gvfs-gphoto2-volume-monitor; "
                "systemctl --user mask gvfs-gphoto2-volume-monitor (or remove its execute bit)",
            )
        )
    else:
        out.append(Check("camera grabbers", True, "no gvfs gphoto2 monitor running"))
    seen = _detect(lab)
    out.append(seen)
    if not seen.ok:
        return out
    device = ownership.camera_device(lab.camera)
    assert device is not None
    owner_check, held = _claim_for_check(device, loaded.source, [])
    out.append(owner_check)
    if held is None:
        return out
    with held:
        out += _session_checks(lab)
    return out


def processes_named(names: tuple[str, ...]) -> list[tuple[int, str]]:
    """Running processes whose program is one of ``names`` (pid, name), from /proc."""
    found: list[tuple[int, str]] = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            comm = (entry / "comm").read_text().strip()
            argv0 = (entry / "cmdline").read_bytes().split(b"\0")[0].decode("utf-8", "replace")
        except OSError:
            continue
        for name in names:
            if os.path.basename(argv0) == name or comm == name[:15]:
                found.append((int(entry.name), name))
                break
    return found


def _detect(lab: Lab) -> Check:
    from drivers.errors import DeviceError
    from drivers.nikon import detect_cameras
    from labctl.backends import require_gphoto2

    require_gphoto2()
    try:
        cameras = detect_cameras(timeout_s=30.0)
    except DeviceError as exc:
        return Check("camera seen", False, f"camera detection failed: {exc}", "check the USB link")
    model = lab.camera.model
    ports = [port for name, port in cameras if name == model]
    if ports:
        return Check("camera seen", True, f"{model} at {', '.join(ports)}")
    others = ", ".join(f"{n} at {p}" for n, p in cameras) or "none"
    return Check(
        "camera seen",
        False,
        f"libgphoto2 sees no {model} (cameras seen: {others})",
        "switch the camera on (half-press the shutter to wake it), check the USB cable and "
        "that the body is in PTP mode; gphoto2 --auto-detect lists what the host sees",
    )


def _session_checks(lab: Lab) -> list[Check]:
    from drivers.camera import CameraSettings
    from drivers.errors import CameraError
    from drivers.nikon import NikonCamera, RetryPolicy

    c = lab.camera
    camera = NikonCamera(
        accept_models=(c.model,),
        serial=c.serial or None,
        settings=CameraSettings(image_quality=None, capture_target=None),  # read, set nothing
        retry=RetryPolicy(connect_timeout_s=0.0),  # one attempt: doctor reports, not waits
        clock=WallClock(),
    )
    try:
        with _closing(camera):
            try:
                ident = camera.identity()
            except CameraError as exc:
                if exc.code in CLAIM_ERRORS:
                    return [
                        Check(
                            "camera session",
                            False,
                            f"cannot claim the camera (libgphoto2 {exc.code}): another program "
                            "holds it",
                            "close other camera programs (gvfs, Entangle, darktable, a "
                            "gphoto2 script); gio mount -s gphoto2",
                        )
                    ]
                raise
            out = [
                Check(
                    "camera session",
                    True,
                    f"{ident.model} serial {ident.serial or '?'}, firmware {ident.firmware or '?'}",
                )
            ]
            out.append(_power_check(camera.status()))
            out.append(_target_check(camera.allowed("capture_target"), camera.settings()))
            return out
    except CameraError as exc:
        return [
            Check(
                "camera session",
                False,
                f"{type(exc).__name__}: {exc}",
                "switch the camera off and on, check the cable, then run doctor again",
            )
        ]


@contextlib.contextmanager
def _closing(camera: Any) -> Iterator[None]:
    try:
        yield
    finally:
        camera.close()


def _power_check(status: dict[str, str | None]) -> Check:
    ac = (status.get("acpower") or "").strip().lower()
    level_text = status.get("batterylevel")
    level: int | None = None
    if level_text:
        digits = "".join(ch for ch in level_text if ch.isdigit())
        level = int(digits) if digits else None
    if ac in ("1", "on", "true", "yes"):
        return Check("camera power", True, "on AC power")
    if level is None:
        return Check(
            "camera power",
            False,
            "the body reports neither its battery level nor AC power",
            "use the AC adapter (EH-5b + EP-5B) for long runs and check the battery",
        )
    if level < MIN_BATTERY_PERCENT:
        return Check(
            "camera power",
            False,
            f"battery {level} %, no AC power",
            "charge the battery, or better run on the AC adapter (EH-5b + EP-5B)",
        )
    return Check(
        "camera power",
        True,
        f"battery {level} % (no AC power reported: a run of hours needs the AC adapter)",
    )


def _target_check(choices: tuple[str, ...], settings: Any) -> Check:
    now = getattr(settings, "capture_target", None)
    if "Internal RAM" in choices:
        return Check(
            "capture target",
            True,
            f"Internal RAM offered (labctl captures there; now {now or '?'})",
        )
    return Check(
        "capture target",
        False,
        f"the body offers no Internal RAM capture target (choices: {', '.join(choices) or 'none'})",
        "update libgphoto2, or check that the body is a D7100 in PTP mode",
    )


# -- the output folder ---------------------------------------------------------------------------


def disk_check(lab: Lab, protocol: str | None, out_dir: Path) -> Check:
    """Free space in ``out_dir`` against a run of ``protocol`` (or the largest shipped one)."""
    from labctl.catalog import resolve_protocol, shipped_dir
    from labctl.protocol import load_protocol
    from labctl.runner import run_file_bytes
    from labctl.store import DEFAULT_RESERVE_BYTES, DiskSpaceError, check_disk_space

    probe = out_dir
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not os.access(probe, os.W_OK):
        return Check(
            "output folder",
            False,
            f"{out_dir}: cannot write there ({probe} is not writable)",
            "choose another --out, or fix the folder's permissions",
        )
    paths = (
        [resolve_protocol(protocol)] if protocol else sorted(map(str, shipped_dir().glob("*.toml")))
    )
    if not paths:
        raise UserError("no protocol to plan against: give --protocol")
    needs = [
        (run_file_bytes(load_protocol(path).protocol, lab) + DEFAULT_RESERVE_BYTES, path)
        for path in paths
    ]
    need, path = max(needs)
    name = Path(path).stem
    try:
        free = check_disk_space(out_dir, need)
    except DiskSpaceError as exc:
        return Check(
            "output folder", False, f"{exc} (plan: {name})", "free space or choose another --out"
        )
    return Check(
        "output folder",
        True,
        f"{out_dir}: {free / 1e9:.3f} GB free, a run of {name} needs {need / 1e9:.3f} GB",
    )
