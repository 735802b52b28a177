"""Disk full and unwritable output: a clear line before the run starts, a clean stop during it.

Before the run: an output folder that is a file, lies under a file, or is on a read-only
filesystem, and one that cannot hold the planned frames (the store's estimate plus its
disk reserve), each give exit 1 and one line before anything is touched (no step starts,
no run file appears). During the run: a small tmpfs that held the plan is filled up behind
the run's back; the run stops cleanly (status ``"failed"`` with the reason, every
acknowledged frame kept, the stage halted as the emulated C-867's log shows, exit 1, one
line). The tmpfs cases need root (to mount) and are skipped otherwise (failed under
``LABCTL_REQUIRE_ALL_TESTS``, as in CI).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NoReturn

import pytest

from labctl.protocol import load_protocol
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-4.40um.toml")
QUICK = ["--set", "sediment.duration_s=40", "--set", "record.frames=40"]
QUICK += ["--set", "record.duration_s=400"]


def labctl_run(out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "labctl", "run", PROTOCOL, "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=100,
    )


def assert_refused_before_start(res: subprocess.CompletedProcess[str], text: str) -> None:
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert text in lines[0], lines
    assert "connect:" not in res.stdout and "[1]" not in res.stdout  # nothing started


@pytest.fixture
def tmpfs(
    environment_unavailable: Callable[[str], NoReturn],
) -> Callable[..., contextlib.AbstractContextManager[Path]]:
    """``tmpfs(where, size, *options)``: a tmpfs mounted at ``where`` for a ``with`` block.

    Mounting needs root: elsewhere the test is skipped (a failure under
    ``LABCTL_REQUIRE_ALL_TESTS``, see conftest).
    """

    @contextlib.contextmanager
    def mount_tmpfs(where: Path, size: str, *options: str) -> Iterator[Path]:
        if os.geteuid() != 0:
            environment_unavailable("mounting a tmpfs needs root")
        where.mkdir()
        how = ",".join([f"size={size}", *options])
        mount = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", how, "tmpfs", str(where)],
            capture_output=True,
            text=True,
        )
        if mount.returncode != 0:
            environment_unavailable(f"cannot mount a tmpfs: {mount.stderr.strip()}")
        try:
            yield where
        finally:
            subprocess.run(["umount", "-l", str(where)], check=True)

    return mount_tmpfs


@pytest.mark.parametrize("kind", ["a file", "under a file"])
def test_output_that_is_not_a_folder_is_refused_before_the_run(tmp_path: Path, kind: str) -> None:
    blocker = tmp_path / "runs"
    blocker.write_text("not a folder")
    out = blocker if kind == "a file" else blocker / "sub"
    res = labctl_run(out, "--sim", *QUICK)
    assert_refused_before_start(res, f"{out}: cannot write run files there")
    assert blocker.read_text() == "not a folder"


def test_read_only_output_is_refused_before_the_run(
    tmp_path: Path, tmpfs: Callable[..., contextlib.AbstractContextManager[Path]]
) -> None:
    with tmpfs(tmp_path / "ro", "4m", "ro") as out:
        res = labctl_run(out, "--lab", "sim-c867", *QUICK)
        assert_refused_before_start(res, "cannot write run files there (Read-only file system)")


@pytest.fixture(scope="module")
def sim_c867_frame_bytes(tmp_path_factory: pytest.TempPathFactory) -> tuple[float, float]:
    """(JPEG bytes per frame, run-file bytes per frame) of a real 6-frame sim-c867 run: the
    frames' bytes as read back, and the run file plus its side folder on disk."""
    out = tmp_path_factory.mktemp("measure")
    short = ["--set", "sediment.duration_s=40", "--set", "record.frames=6"]
    short += ["--set", "record.duration_s=30", "--set", "record.min_interval_s=2"]
    res = labctl_run(out, "--lab", "sim-c867", "--time-scale", "50", *short)
    assert res.returncode == 0, res.stderr
    (path,) = out.glob("*.h5")
    with open_run(path) as run:
        n = run.n_frames
        jpeg_bytes = sum(len(raw) for av in run.avalanches for raw in av.frames())
    disk_bytes = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    assert n == 6
    return jpeg_bytes / n, disk_bytes / n


def test_output_too_small_for_the_plan_is_refused_before_the_run(
    tmp_path: Path,
    tmpfs: Callable[..., contextlib.AbstractContextManager[Path]],
    sim_c867_frame_bytes: tuple[float, float],
) -> None:
    jpeg_per_frame, disk_per_frame = sim_c867_frame_bytes
    frames = load_protocol(PROTOCOL).protocol.record.frames + 1  # the zero frame too
    # What the planned run really writes, from the measured frames: far more than 24 MiB.
    real_lower, real_upper = frames * jpeg_per_frame, frames * disk_per_frame
    assert real_lower > 24 * 2**20
    with tmpfs(tmp_path / "small", "24m") as out:
        res = labctl_run(out, "--lab", "sim-c867")  # the shipped 400 frames
        assert_refused_before_start(res, "the planned run needs ")
        fs = os.statvfs(out)
        free = fs.f_bavail * fs.f_frsize
        assert list(out.iterdir()) == []
    found = re.search(r"needs (\d+\.\d{3}) GB but only (\d+\.\d{3}) GB are free", res.stderr)
    assert found is not None, res.stderr
    needed_gb, free_gb = map(float, found.groups())
    assert free_gb == pytest.approx(free / 1e9, abs=0.0011)  # the tmpfs, as the OS counts it
    # The plan's need covers the real frames and is not wildly more than the real run
    # (plus the disk reserve kept back while recording, 16 MiB).
    assert real_lower / 1e9 - 0.0005 <= needed_gb <= (1.5 * real_upper + 16 * 2**20) / 1e9
    assert "GB are free; free space or choose another output folder" in res.stderr


def fill(folder: Path) -> int:
    """Write into ``folder`` until the filesystem is full; returns the bytes written."""
    written = 0
    block = b"\0" * (1 << 20)
    with (folder / "filler.bin").open("wb", buffering=0) as f:
        while True:
            try:
                written += f.write(block)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
    with contextlib.suppress(OSError), (folder / "filler-tail.bin").open("wb") as f:
        while True:
            f.write(b"\0" * 4096)
            f.flush()
    return written


def test_disk_filling_during_the_record_stops_the_run_cleanly(
    tmp_path: Path, tmpfs: Callable[..., contextlib.AbstractContextManager[Path]]
) -> None:
    with tmpfs(tmp_path / "disk", "64m") as out:
        command = [sys.executable, "-m", "labctl", "run", PROTOCOL, "--lab", "sim-c867"]
        command += ["--time-scale", "50", "--out", str(out), *QUICK]
        proc = subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            deadline = time.monotonic() + 60
            progress: list[Path] = []
            while time.monotonic() < deadline and proc.poll() is None:
                progress = list(out.glob("*/progress.json"))
                if progress and json.loads(progress[0].read_text())["frames"] >= 3:
                    break
                time.sleep(0.02)
            assert progress, "the record never started"
            fill(out)
            _, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        acknowledged = json.loads(progress[0].read_text())["frames"]
        (path,) = out.glob("*.h5")
        assert proc.returncode == 1
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in stderr, stderr
        assert lines[0].startswith("labctl run: failed: DiskSpaceError during record: ")
        assert "disk full" in lines[0] and "; stage halted; run file" in lines[0]
        with open_run(path) as run:
            assert run.status == "failed" and run.reason.startswith("disk full"), run.reason
            assert 3 <= acknowledged <= run.n_frames < 40
            assert run.verify().ok
        log = [
            json.loads(x)
            for x in (out / path.stem / "c867-emulator.jsonl").read_text().splitlines()
        ]
        rx = [e["text"] for e in log if e["dir"] == "rx"]
        assert rx.count("HLT 1") == 1 and "MOV" not in " ".join(rx[rx.index("HLT 1") :])
