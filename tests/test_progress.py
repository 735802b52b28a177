"""The progress file a run publishes: heartbeat, ETA, next capture, snapshot, final state."""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from labctl.progress import (
    SNAPSHOT_NAME,
    ProgressPublisher,
    judge,
    process_alive,
    read_progress,
    reduce_frame,
)

T0 = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.UTC)
STEPS: list[tuple[int | None, str, float]] = [
    (None, "connect", 5.0),
    (1, "stir", 2.0),
    (1, "sediment", 300.0),
    (1, "zero", 2.0),
    (1, "tilt", 0.1),
    (1, "record", 1000.0),
    (None, "finish", 10.0),
]


class Clocks:
    def __init__(self) -> None:
        self.wall = T0
        self.run = T0

    def advance(self, seconds: float) -> None:
        self.wall += dt.timedelta(seconds=seconds)
        self.run += dt.timedelta(seconds=seconds)


def near(iso: str, when: dt.datetime) -> bool:
    """Times in the file are given to the millisecond."""
    return abs((dt.datetime.fromisoformat(iso) - when).total_seconds()) <= 0.001


def make(tmp_path: Path, clocks: Clocks, heartbeat_s: float = 30.0) -> ProgressPublisher:
    return ProgressPublisher(
        tmp_path,
        "run-1",
        heartbeat_s=heartbeat_s,
        frames_total=400,
        n_avalanches=1,
        planned_steps=STEPS,
        wall_now=lambda: clocks.wall,
        run_now=lambda: clocks.run,
    )


def test_progress_file_carries_identity_heartbeat_eta_and_next_capture(tmp_path: Path) -> None:
    clocks = Clocks()
    pub = make(tmp_path, clocks)
    pub.beat()
    doc = read_progress(tmp_path)
    assert doc is not None
    assert doc["pid"] == os.getpid() and doc["host"] == socket.gethostname()
    assert doc["status"] == "running" and doc["frames_total"] == 400 and doc["heartbeat_s"] == 30
    assert dt.datetime.fromisoformat(doc["heartbeat_utc"]) == T0
    # ETA before anything ran: the whole plan from now.
    assert near(doc["eta_utc"], T0 + dt.timedelta(seconds=1319.1))

    clocks.advance(400.0)  # the run is late by some 90 s when its record begins
    pub.step(1, "record")
    record_start = clocks.run
    clocks.advance(3.0)
    pub.recorded(frames=1, avalanche=1, row=0, time_s=0.2, next_capture_s=0.7)
    doc = read_progress(tmp_path)
    assert doc is not None
    assert doc["step"] == "record" and doc["frames"] == 1 and doc["row"] == 0
    assert near(doc["eta_utc"], record_start + dt.timedelta(seconds=1010.0))  # record + finish
    assert near(doc["next_capture_utc"], record_start + dt.timedelta(seconds=0.7))
    assert dt.datetime.fromisoformat(doc["heartbeat_utc"]) == clocks.wall

    clocks.advance(25.0)
    pub.beat()  # a heartbeat during a long wait: only the heartbeat moves
    doc2 = read_progress(tmp_path)
    assert doc2 is not None and doc2["frames"] == 1
    assert dt.datetime.fromisoformat(doc2["heartbeat_utc"]) == clocks.wall

    pub.close("completed", "protocol completed")
    final = read_progress(tmp_path)
    assert final is not None and final["status"] == "completed" and final["eta_utc"] is None


def test_the_heartbeat_thread_rewrites_the_file_on_its_own(tmp_path: Path) -> None:
    pub = ProgressPublisher(
        tmp_path, "run-1", heartbeat_s=0.05, frames_total=1, n_avalanches=1, planned_steps=STEPS
    )
    pub.start()
    try:
        first = json.loads((tmp_path / "progress.json").read_text())["heartbeat_utc"]
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            doc = read_progress(tmp_path)
            if doc is not None and doc["heartbeat_utc"] != first:
                break
            time.sleep(0.02)
        else:
            raise AssertionError("the heartbeat never rewrote the progress file")
    finally:
        pub.close("completed", "")


def test_snapshots_are_paced_and_the_last_one_is_not_lost(tmp_path: Path) -> None:
    clocks = Clocks()
    pub = make(tmp_path, clocks)
    frame = np.full((400, 600), 7, dtype=np.uint8)
    pub.snapshot(frame, 1, 0.2, force=False)
    assert read_progress(tmp_path)["snapshot"]["frame"] == 1  # type: ignore[index]
    clocks.advance(0.5)
    pub.snapshot(np.full((400, 600), 200, dtype=np.uint8), 2, 0.7, force=False)
    assert read_progress(tmp_path)["snapshot"]["frame"] == 1  # type: ignore[index]
    pub.flush_snapshot()  # end of the avalanche: the held-back frame goes out
    snap = read_progress(tmp_path)["snapshot"]  # type: ignore[index]
    assert snap["frame"] == 2 and snap["file"] == SNAPSHOT_NAME
    with Image.open(tmp_path / SNAPSHOT_NAME) as img:
        assert img.format == "JPEG" and abs(np.asarray(img).mean() - 200) < 3


def test_reduced_frames_are_small_and_keep_the_aspect() -> None:
    data, scale = reduce_frame(np.zeros((1333, 2000), dtype=np.uint8), width_px=960)
    assert scale == pytest.approx(960 / 2000, abs=0.01)
    assert len(data) < 100_000


def test_judge_needs_both_an_old_heartbeat_and_a_gone_process() -> None:
    now = T0
    old = (now - dt.timedelta(seconds=31)).isoformat()
    fresh = (now - dt.timedelta(seconds=29)).isoformat()
    me = {"pid": os.getpid(), "host": socket.gethostname(), "heartbeat_s": 10.0}
    gone = dict(me, pid=2**22 + 12345)
    assert judge(None, dict(gone, heartbeat_utc=old), now).status == "stalled"
    assert judge(None, dict(gone, heartbeat_utc=fresh), now).status == "running"
    assert judge(None, dict(me, heartbeat_utc=old), now).status == "running"
    assert judge("completed", dict(gone, heartbeat_utc=old), now).status == "completed"
    elsewhere = dict(gone, host="another-host", heartbeat_utc=old)
    verdict = judge(None, elsewhere, now)
    assert verdict.alive is None and verdict.status == "stalled"


def test_a_reused_pid_is_not_the_writer() -> None:
    me = os.getpid()
    assert process_alive(me, None, socket.gethostname()) is True
    assert process_alive(me, -1, socket.gethostname()) is False
    assert process_alive(me, None, "another-host") is None


def test_a_resumed_record_counts_its_eta_from_its_tilt(tmp_path: Path) -> None:
    clocks = Clocks()
    pub = make(tmp_path, clocks)
    tilt_end = T0 - dt.timedelta(seconds=600.0)  # the record began 10 min ago, then stopped
    pub.resumed(1, tilt_end)
    pub.step(1, "record")
    doc = read_progress(tmp_path)
    assert doc is not None
    assert near(doc["eta_utc"], tilt_end + dt.timedelta(seconds=1010.0))  # record + finish
    pub.recorded(frames=5, avalanche=1, row=4, time_s=600.5, next_capture_s=700.0)
    nxt = read_progress(tmp_path)
    assert nxt is not None and near(nxt["next_capture_utc"], tilt_end + dt.timedelta(seconds=700))
