"""A run killed with ``kill -9``: stalled on the page within 3 heartbeats, notified once,
then closed as ``interrupted`` by ``labctl recover`` with every frame and row untouched."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
from test_notify import PROTOCOL, notify_lab, sent

from labctl.cli import main
from labctl.notify import STALL_MARKER
from labctl.progress import PROGRESS_NAME, read_progress
from labctl.serve import RunIndex
from labctl.store import open_run

RESERVE = "disk-reserve.bin"


def test_kill_9_stalled_notified_once_then_recovered_as_interrupted(tmp_path: Path) -> None:
    sink = tmp_path / "sent.jsonl"
    lab = notify_lab(tmp_path, sink, heartbeat_s=1)
    out = tmp_path / "runs"
    out.mkdir()
    run = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", PROTOCOL, "--lab", str(lab), "--out", str(out),
         "--set", "record.frames=400"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    server = subprocess.Popen(
        [sys.executable, "-m", "labctl", "serve", str(out), "--port", "0", "--lab", str(lab)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert server.stdout is not None
        url = server.stdout.readline().strip()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # until a few frames are recorded
            sides = [p for p in out.iterdir() if p.is_dir()]
            progress = read_progress(sides[0]) if sides else None
            if progress is not None and progress["frames"] >= 3:
                break
            assert run.poll() is None, "the run ended before it was killed"
            time.sleep(0.05)
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=30)
        killed_at = time.monotonic()
        (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
        status = ""
        while time.monotonic() < killed_at + 60 and status != "stalled":
            with urllib.request.urlopen(url + "api/runs", timeout=10) as r:
                (doc,) = json.load(r)
            status = doc["status"]
            time.sleep(0.2)
        assert status == "stalled" and doc["alive"] is False
        while time.monotonic() < killed_at + 60 and not sent(sink):
            time.sleep(0.2)
        notices = sent(sink)
        assert [n["LABCTL_EVENT"] for n in notices] == ["stalled"]
        assert notices[0]["LABCTL_RUN_ID"] == run_dir.name
        assert (run_dir / STALL_MARKER).exists()
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        server.terminate()
        server.communicate(timeout=30)

    run_file = out / f"{run_dir.name}.h5"
    show = io.StringIO()
    assert main(["show", str(run_file)], out=show) == 0
    assert "status     stalled" in show.getvalue()
    with open_run(run_file) as before:
        rows = [(av.time_s.copy(), av.theta_deg.copy()) for av in before.avalanches]
        frames = [av.frame(i) for av in before.avalanches for i in range(av.n_frames)]
    assert frames and (run_dir / RESERVE).exists()

    text = io.StringIO()
    assert main(["recover", str(run_file)], out=text) == 0
    assert "closed as interrupted" in text.getvalue()
    with open_run(run_file) as after:
        assert after.status == "interrupted"
        assert f"last frame {len(frames)} at" in after.reason and "died" in after.reason
        assert after.events[-1].step == "recovery"
        for (t, th), av in zip(rows, after.avalanches, strict=True):
            assert np.array_equal(t, av.time_s)
            assert np.array_equal(th, av.theta_deg, equal_nan=True)
        assert [av.frame(i) for av in after.avalanches for i in range(av.n_frames)] == frames
        assert after.avalanches[-1].end_time
    assert not (run_dir / RESERVE).exists()
    assert main(["show", "--verify", str(run_file)], out=io.StringIO()) == 0
    (doc,) = RunIndex([out]).summaries()
    assert doc["status"] == "interrupted"  # on the page too
    assert main(["recover", str(run_file)]) == 1  # once closed, a second recover refuses


def test_recover_refuses_a_run_whose_writer_lives(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    argv = ["run", PROTOCOL, "--sim", "--out", str(out), "--set", "record.frames=3"]
    assert main(argv, out=io.StringIO()) == 0
    (run_file,) = out.glob("*.h5")
    progress = run_file.with_suffix("") / PROGRESS_NAME
    doc = json.loads(progress.read_text())
    doc.update(status="running", pid=os.getpid(), pid_start=None)  # this process: alive
    progress.write_text(json.dumps(doc))
    err = subprocess.run(
        [sys.executable, "-m", "labctl", "recover", str(run_file)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert err.returncode == 1 and "still running" in err.stderr
    assert len(err.stderr.strip().splitlines()) == 1
