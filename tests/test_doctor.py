"""``labctl doctor``: ready only when every item is, with the fix on each failing line.

The stage items run against the C-867 emulator on a pty (the real pipython through the
real driver), the camera items against libgphoto2's virtual camera; each failure is
provoked for real: a missing port, a port owned by another labctl process or locked by
another program, a controller set up for another stage, an unreferenced axis, no camera,
a gvfs volume monitor running, a camera owned by another process, a disk too small for
the plan (its free-space reading made small). Doctor never moves anything: the emulator
receives queries only.
"""

from __future__ import annotations

import fcntl
import io
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from labctl import ownership
from labctl.cli import main
from labctl.clock import WallClock
from labctl.lab import load_lab
from simulators.c867 import C867Config, C867Emulator
from simulators.vcamera import VCAMERA_MODEL, VirtualCameraFeeder, blank_jpeg
from simulators.vcamera import vcamera_unavailable_reason as vcam_reason

needs_vcam = pytest.mark.environment(vcam_reason())


@pytest.fixture
def emulator() -> Iterator[C867Emulator]:
    with C867Emulator(WallClock(), config=C867Config(reference_duration_s=0.05)) as em:
        em.start_pty()
        yield em


def lab_file(tmp_path: Path, port: str, camera: str = 'backend = "sim"') -> Path:
    lab = tmp_path / "bench.toml"
    lab.write_text(
        f'[lab]\nname = "bench"\ndescription = "emulated C-867"\n'
        f'[stage]\nbackend = "c867"\nport = "{port}"\nreply_timeout_s = 1.0\n'
        f"[camera]\n{camera}\n"
    )
    return lab


def doctor(lab: Path, tmp_path: Path, *extra: str) -> tuple[int, list[str]]:
    out = io.StringIO()
    code = main(["doctor", "--lab", str(lab), "--out", str(tmp_path / "runs"), *extra], out=out)
    return code, out.getvalue().splitlines()


def line(lines: list[str], item: str) -> str:
    (found,) = [x for x in lines if x[6:].startswith(item + " ")]
    return found


def only_queries(em: C867Emulator) -> bool:
    return all(c.split()[0].endswith("?") or c.startswith("#") for c in em.received())


def test_ready_only_once_the_axis_is_referenced(tmp_path: Path, emulator: C867Emulator) -> None:
    lab = lab_file(tmp_path, emulator.slave_path)
    code, lines = doctor(lab, tmp_path, "--protocol", "silica-2.68um")
    assert code == 1
    assert line(lines, "controller").startswith("ok    controller        C-867.160 (serial ")
    assert "stage M-660.55" in line(lines, "controller")
    ref = line(lines, "stage reference")
    assert ref.startswith("FAIL  stage reference   not referenced (servo off, at 0.0000 deg)")
    assert f"fix: labctl stage reference --lab {lab}" in ref
    assert lines[-1] == f"rig not ready: 1 of {len(lines) - 2} checks failed"
    assert only_queries(emulator) and not emulator.controller.referenced  # nothing moved
    emulator.controller.power_up(servo=True, referenced=True)
    code, lines = doctor(lab, tmp_path, "--protocol", "silica-2.68um")
    assert code == 0, lines
    assert all(x.startswith("ok    ") for x in lines[1:-1])
    assert "a run of silica-2.68um needs " in line(lines, "output folder")
    assert lines[-1] == f"rig ready: {len(lines) - 2} checks passed"


def test_a_missing_port(tmp_path: Path) -> None:
    code, lines = doctor(lab_file(tmp_path, "/dev/ttyUSB97"), tmp_path)
    assert code == 1
    port = line(lines, "stage port")
    assert port.startswith("FAIL  stage port        /dev/ttyUSB97 does not exist — fix: plug in")
    assert not any(x[6:].startswith("controller") for x in lines)


def test_a_port_owned_by_another_process_is_not_touched(
    tmp_path: Path, emulator: C867Emulator
) -> None:
    lab = lab_file(tmp_path, emulator.slave_path)
    device = ownership.stage_device(load_lab(str(lab)).lab.stage)
    assert device is not None
    with ownership.claim(device, "labctl run silica-2.68um --lab bench.toml"):
        code, lines = doctor(lab, tmp_path)
    assert code == 1
    assert line(lines, "stage owner") == (
        f"FAIL  stage owner       stage in use by pid {os.getpid()}: labctl run silica-2.68um "
        f"--lab bench.toml — fix: wait for it to end, or halt it: labctl stage stop --lab {lab}"
    )
    # Another program locked the port node (as pyserial's exclusive=True does).
    fd = os.open(emulator.slave_path, os.O_RDONLY | os.O_NOCTTY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        code, lines = doctor(lab, tmp_path)
    finally:
        os.close(fd)
    assert code == 1
    assert f"is locked by pid {os.getpid()}" in line(lines, "stage owner")
    assert emulator.received() == []  # neither doctor sent a byte


def test_a_controller_set_up_for_another_stage(tmp_path: Path) -> None:
    with C867Emulator(WallClock(), config=C867Config(stage_name="M-110.1DG")) as em:
        code, lines = doctor(lab_file(tmp_path, em.start_pty()), tmp_path)
    assert code == 1
    assert "stage M-110.1DG: not an M-660 — fix: " in line(lines, "controller")


def test_a_disk_too_small_for_the_plan(
    tmp_path: Path, emulator: C867Emulator, monkeypatch: pytest.MonkeyPatch
) -> None:
    import labctl.store._disk as disk

    emulator.controller.power_up(servo=True, referenced=True)
    monkeypatch.setattr(disk, "free_bytes", lambda path: 50_000_000)
    code, lines = doctor(lab_file(tmp_path, emulator.slave_path), tmp_path)
    assert code == 1
    folder = line(lines, "output folder")
    assert folder.startswith(f"FAIL  output folder     {tmp_path / 'runs'}: the planned run needs ")
    assert "but only 0.050 GB are free" in folder and folder.endswith(
        "— fix: free space or choose another --out"
    )
    assert lines[-1].startswith("rig not ready: 1 of ")


# -- the camera (libgphoto2's virtual camera) --------------------------------------------------


VCAM_LAB = f'backend = "gphoto2"\nmodel = "{VCAMERA_MODEL}"'


@needs_vcam
def test_camera_ready_on_the_virtual_camera(
    tmp_path: Path, emulator: C867Emulator, monkeypatch: pytest.MonkeyPatch
) -> None:
    feeder = VirtualCameraFeeder(tmp_path / "feed", blank_jpeg)
    for name, value in feeder.environment().items():
        monkeypatch.setenv(name, value)
    emulator.controller.power_up(servo=True, referenced=True)
    lab = lab_file(tmp_path, emulator.slave_path, VCAM_LAB)
    code, lines = doctor(lab, tmp_path)
    assert code == 0, lines
    assert line(lines, "camera seen") == f"ok    camera seen       {VCAMERA_MODEL} at usb:001,001"
    assert line(lines, "camera session").startswith(f"ok    camera session    {VCAMERA_MODEL}")
    assert line(lines, "camera power").startswith("ok    camera power      battery 50 %")
    assert line(lines, "capture target").startswith("ok    capture target    Internal RAM offered")
    # The same camera, owned by another process: refused, not opened.
    device = ownership.camera_device(load_lab(str(lab)).lab.camera)
    assert device is not None
    with ownership.claim(device, "labctl camera capture --lab bench.toml"):
        code, lines = doctor(lab, tmp_path)
    assert code == 1
    assert line(lines, "camera owner").startswith(
        f"FAIL  camera owner      camera in use by pid {os.getpid()}: labctl camera capture"
    )
    assert not any(" camera session " in x for x in lines)


@needs_vcam
def test_no_camera_and_a_gvfs_monitor(
    tmp_path: Path, emulator: C867Emulator, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("VCAMERADIR", raising=False)  # the real USB port drivers: no camera
    sleep = shutil.which("sleep")
    assert sleep is not None
    monitor = tmp_path / "gvfs-gphoto2-volume-monitor"
    shutil.copy(sleep, monitor)
    grabber = subprocess.Popen([str(monitor), "60"])
    try:
        code, lines = doctor(lab_file(tmp_path, emulator.slave_path, VCAM_LAB), tmp_path)
    finally:
        grabber.kill()
        grabber.wait()
    assert code == 1
    grab = line(lines, "camera grabbers")
    assert grab.startswith(
        f"FAIL  camera grabbers   gvfs-gphoto2-volume-monitor (pid {grabber.pid}) claims PTP"
    )
    assert "fix: gio mount -s gphoto2; systemctl --user stop gvfs-gphoto2-volume-monitor" in grab
    seen = line(lines, "camera seen")
    assert seen.startswith(f"FAIL  camera seen       libgphoto2 sees no {VCAMERA_MODEL}")
    assert "fix: switch the camera on" in seen
