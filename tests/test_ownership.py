"""One owner per device: claims, refusals that send nothing, and ``stage stop`` via the owner.

The claims are tested in this process (a second claim of the same lock conflicts even
here, as ``flock`` locks belong to open files), and for real with two and three labctl
processes against the C-867 emulator on a pty served by this test: ``stage move 900
--speed 30`` owns the stage; ``stage info`` is refused with one line naming it and sends
nothing (the emulator's line log shows only the owner's polls meanwhile); ``stage stop``
makes the owner halt through its Ctrl-C path and exits 0 once the owner reports the stage
at rest. Every lock lives in a temporary folder (``LABCTL_LOCK_DIR``).
"""

from __future__ import annotations

import fcntl
import io
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_motion_only_when_asked import bench_lab

from labctl import ownership
from labctl.cli import main
from labctl.clock import WallClock
from simulators.c867 import C867Config, C867Emulator

#: The camera serial of the bench lab file.
SERIAL = "3012345"

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-4.40um.toml")


@pytest.fixture(autouse=True)
def lock_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "locks"
    monkeypatch.setenv(ownership.LOCK_DIR_ENV, str(folder))
    return folder


@pytest.fixture
def emulator() -> Iterator[C867Emulator]:
    with C867Emulator(WallClock(), config=C867Config(reference_duration_s=0.2)) as em:
        em.start_pty()
        yield em


def labctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "labctl", *args]


def run_labctl(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(labctl(*args), capture_output=True, text=True, timeout=30, env=env)


def env_with(lock_dir: Path) -> dict[str, str]:
    return {**os.environ, ownership.LOCK_DIR_ENV: str(lock_dir)}


# -- claims in one process -------------------------------------------------------------------


def test_a_second_claim_is_refused_naming_the_owner(tmp_path: Path) -> None:
    device = ownership.Device("stage", "stage-dev-ttyusb9", "/dev/ttyUSB9")
    with ownership.claim(device, "labctl run protocols/x.toml --lab rig"):
        with pytest.raises(ownership.DeviceInUseError) as busy:
            ownership.claim(device, "labctl stage info --lab rig")
        assert str(busy.value) == (
            f"stage in use by pid {os.getpid()}: labctl run protocols/x.toml --lab rig"
        )
        assert busy.value.exit_code == ownership.EXIT_IN_USE
        owner = ownership.owner_of(device)
        assert owner is not None and owner.pid == os.getpid()
    assert ownership.owner_of(device) is None  # released; the file left behind is stale
    with ownership.claim(device, "labctl stage info --lab rig") as again:
        assert again.held


def test_the_device_node_is_locked_too(tmp_path: Path) -> None:
    node = tmp_path / "ttyFAKE0"
    node.write_text("")
    device = ownership.Device("stage", "stage-fake", str(node), str(node))
    # Another program holding the port the way pyserial's exclusive=True does.
    fd = os.open(node, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ownership.DeviceInUseError, match=r"is locked by pid \d+"):
            ownership.claim(device, "labctl stage info")
        assert ownership.owner_of(device) is None  # the lock file was given back
    finally:
        os.close(fd)
    with ownership.claim(device, "labctl stage info"):
        fd = os.open(node, os.O_RDONLY)
        try:
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)


def test_lab_devices_are_named_by_port_and_serial(tmp_path: Path) -> None:
    from labctl.lab import load_lab

    lab = load_lab(str(bench_lab(tmp_path, "/dev/ttyUSB7", camera_serial=SERIAL))).lab
    stage, camera = ownership.lab_devices(lab)
    assert stage is not None and stage.key == "stage-dev-ttyusb7"
    assert camera is not None and camera.key == f"camera-{SERIAL}"
    assert ownership.lab_devices(load_lab("sim").lab) == [None, None]
    assert ownership.lab_devices(load_lab("sim-c867").lab) == [None, None]


def test_run_and_camera_are_refused_while_another_process_owns_them(
    tmp_path: Path, emulator: C867Emulator, capsys: pytest.CaptureFixture[str]
) -> None:
    from labctl.lab import load_lab

    lab_path = bench_lab(tmp_path, emulator.slave_path, camera_serial=SERIAL)
    stage, camera = ownership.lab_devices(load_lab(str(lab_path)).lab)
    assert stage is not None and camera is not None
    with ownership.claim(stage, "labctl stage move 900 --speed 30"):
        argv = ["run", PROTOCOL, "--lab", str(lab_path), "--out", str(tmp_path / "runs")]
        assert main(argv, out=io.StringIO()) == ownership.EXIT_IN_USE
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"stage in use by pid {os.getpid()}: labctl stage move 900 --speed 30"]
        assert not (tmp_path / "runs").exists()
    with ownership.claim(camera, "labctl run protocols/x.toml --lab rig"):
        assert main(["camera", "info", "--lab", str(lab_path)], out=io.StringIO()) == 3
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"camera in use by pid {os.getpid()}: labctl run protocols/x.toml --lab rig"]
    assert emulator.received() == []  # neither refused command reached the controller


# -- two processes on the emulated C-867 ------------------------------------------------------


def test_second_process_is_refused_and_stage_stop_halts_the_owner(
    tmp_path: Path, emulator: C867Emulator, lock_dir: Path
) -> None:
    lab = str(bench_lab(tmp_path, emulator.slave_path, camera_serial=SERIAL))
    env = env_with(lock_dir)
    owner = subprocess.Popen(
        labctl("stage", "move", "900", "--speed", "30", "--lab", lab),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert emulator.wait_for(lambda log: any(e.text == "MOV 1 900" for e in log), 30.0)
        mark = emulator.log_mark()
        info = run_labctl(env, "stage", "info", "--lab", lab)
        during = set(emulator.received(mark))
        assert info.returncode == ownership.EXIT_IN_USE
        assert info.stderr.splitlines() == [
            f"stage in use by pid {owner.pid}: labctl stage move 900 --speed 30 --lab {lab}"
        ]
        assert info.stdout == ""
        assert during <= {"ONT? 1", "ERR?"}, during  # the owner's polls only
        assert owner.poll() is None and emulator.controller.velocity_deg_s == 30.0
        moving_at = emulator.controller.execute("POS? 1")
        assert moving_at is not None
        stop = run_labctl(env, "stage", "stop", "--lab", lab)
        assert stop.returncode == 0, stop.stderr
        out, err = owner.communicate(timeout=30)
    finally:
        if owner.poll() is None:
            owner.kill()
            owner.communicate()
    assert owner.returncode == 130
    line = stop.stdout.strip()
    assert line.startswith("stage stopped at ") and line.endswith(
        f"deg by its owner, pid {owner.pid} (labctl stage move 900 --speed 30 --lab {lab})"
    )
    stopped_deg = float(line.split()[3])
    assert err.splitlines() == [
        f"labctl stage: interrupted by SIGINT; stage stopped at {stopped_deg:.4f} deg"
    ]
    assert "on target" not in out
    rx = emulator.received()
    assert "HLT 1" in rx and rx.count("CSV?") == 1  # only the owner ever connected
    assert float(moving_at[0].split("=")[1]) < stopped_deg < 900.0
    position = emulator.controller.execute("POS? 1")
    assert position is not None and float(position[0].split("=")[1]) == pytest.approx(
        stopped_deg, abs=1e-4
    )
    assert emulator.controller.servo_on and emulator.controller.referenced
    # No owner any more: stage stop sends the stop itself.
    mark = emulator.log_mark()
    again = run_labctl(env, "stage", "stop", "--lab", lab)
    assert again.returncode == 0, again.stderr
    assert again.stdout.strip() == f"stopped at {stopped_deg:.4f} deg"
    assert "HLT 1" in emulator.received(mark)


def test_stage_stop_reports_an_owner_that_does_not_answer(
    tmp_path: Path,
    emulator: C867Emulator,
    lock_dir: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from labctl.lab import load_lab

    lab = str(bench_lab(tmp_path, emulator.slave_path, camera_serial=SERIAL))
    device = ownership.stage_device(load_lab(lab).lab.stage)
    assert device is not None
    monkeypatch.setattr(ownership, "STOP_WAIT_S", 0.5)
    # An owner that ignores SIGINT and never reports (a hung process).
    hung = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import os, signal, sys, time\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "from labctl import ownership\n"
            "d = ownership.Device('stage', sys.argv[1], 'x')\n"
            "c = ownership.claim(d, 'labctl run hung.toml')\n"
            "print('ready', flush=True)\n"
            "time.sleep(60)\n",
            device.key,
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=env_with(lock_dir),
    )
    try:
        assert hung.stdout is not None and hung.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        code = main(["stage", "stop", "--lab", lab], out=io.StringIO())
        assert code == 1 and time.monotonic() - t0 >= 0.5
    finally:
        hung.kill()
        hung.communicate()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"stage in use by pid {hung.pid}: labctl run hung.toml; it was asked to halt (SIGINT) "
        "but did not report the stage stopped within 0.5 s: check the stage"
    ]
    assert emulator.received() == []  # nothing was sent past the owner


def test_the_owner_reports_the_stage_at_rest(tmp_path: Path) -> None:
    from labctl.clock import VirtualClock
    from simulators.sim_stage import SimStage

    clock = VirtualClock()
    stage = SimStage(clock, reference_duration_s=0.1)
    stage.connect()
    stage.make_ready()
    stage.move_to(900.0, 30.0)
    clock.advance_s(2.0)
    device = ownership.Device("stage", "stage-sim-test", "sim")
    with ownership.claim(device, "labctl stage move 900 --speed 30") as held:
        report = held.report_stopped(stage)
    assert report.ok and report.pid == os.getpid()
    assert report.position_deg is not None and 60.0 < report.position_deg < 61.0
    assert not stage.is_moving() and stage.position_deg() == report.position_deg
    assert ownership.read_report(device) == report


def test_a_run_that_owns_the_stage_reports_it_stopped_on_the_ctrl_c_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import signal
    import threading

    import labctl.runner as runner

    # The simulated rig, owned as a real stage would be (the one lock a run of a real lab
    # takes), so the whole signal path of labctl run runs here: SIGINT, the engine's halt,
    # the report written for the `stage stop` that asked.
    device = ownership.Device("stage", "stage-sim-owned", "sim")
    monkeypatch.setattr(runner, "lab_devices", lambda lab: [device, None])
    asked: list[float] = []

    def stage_stop_asks() -> None:  # what `labctl stage stop` does, from another process
        for _ in range(3000):
            owner = ownership.owner_of(device)
            if owner is not None and (tmp_path / "runs").exists():
                break
            threading.Event().wait(0.01)
        threading.Event().wait(1.5)  # into the record
        asked.append(ownership.wall_now_s())
        os.kill(os.getpid(), signal.SIGINT)

    asker = threading.Thread(target=stage_stop_asks)
    asker.start()
    try:
        code = main(["run", PROTOCOL, "--sim", "--out", str(tmp_path / "runs")], out=io.StringIO())
    finally:
        asker.join()
    assert code == 130, capsys.readouterr().err
    report = ownership.read_report(device)
    assert report is not None and report.pid == os.getpid() and report.ok
    assert report.wall_time_s >= asked[0] and report.position_deg is not None
    assert report.message == f"stopped at {report.position_deg:.4f} deg"
    assert ownership.owner_of(device) is None  # released at the end of the run
