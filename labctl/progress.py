"""What a run publishes for other processes while it goes, and how a reader judges it.

The HDF5 run file is locked while its writer runs, so everything a live viewer needs is
published in the side folder ``DIR/<run-id>/`` by plain atomic file replacement
(write a temporary file, then ``os.replace``): readers never block or slow the writer.

* ``progress.json`` — replaced after every acknowledged frame, at every step and at least
  every heartbeat interval (also during long waits), see :class:`ProgressPublisher`::

      {"run_id", "status", "reason", "step", "avalanche", "n_avalanches",
       "frames", "frames_total", "row", "time_s",
       "pid", "pid_start", "host", "heartbeat_utc", "heartbeat_s",
       "started_utc", "eta_utc", "next_capture_utc", "snapshot"}

  ``frames`` counts every frame the run file acknowledged (all avalanches), ``frames_total``
  the frames the plan captures; ``time_s`` is the last frame's time since its tilt ended, s;
  ``eta_utc`` the planned end of the run and ``next_capture_utc`` the next scheduled capture
  (times of a simulated run are on its clock, counted from the wall time it began;
  ``heartbeat_utc`` is always the real wall time). ``snapshot`` describes the latest frame
  image: ``{"file", "frame", "time_s", "scale"}`` where ``scale`` is the image's size over
  the raw frame's.
* ``latest-frame.jpg`` — the latest recorded frame, reduced (see :func:`publish_snapshot`).

A reader decides what state a run is in with :func:`judge`: the journal's ``close`` line if
there is one, else ``running`` — or ``stalled`` when the heartbeat is older than
:data:`STALL_HEARTBEATS` intervals and the writing process is gone.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
import math
import os
import socket
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from labctl.atomic import write_atomic

PROGRESS_NAME = "progress.json"
SNAPSHOT_NAME = "latest-frame.jpg"
OVERLAY_NAME = "overlay-latest.png"
"""The latest frame with the detected drums and fitted surfaces drawn, when the θ estimation
publishes one (preferred over :data:`SNAPSHOT_NAME` by viewers)."""

DEFAULT_HEARTBEAT_S = 30.0
STALL_HEARTBEATS = 3
"""A run is ``stalled`` once its heartbeat is older than this many intervals (and its process
is gone)."""
SNAPSHOT_WIDTH_PX = 960
SNAPSHOT_MIN_INTERVAL_S = 2.0
"""Shortest real time between two snapshot images, s (a simulated run records faster)."""

LIVE_STATUSES = ("running", "stalled")


def calibration_name(avalanche: int) -> str:
    """The side-folder file holding the θ estimation's calibration of an avalanche (drum
    positions, camera roll as the tracker learnt them on the zero frame; JSON), which a
    resumed run measures with."""
    return f"calibration-av{avalanche:02d}.json"


def utc_iso(when: dt.datetime) -> str:
    """UTC ISO 8601 with offset, millisecond resolution."""
    return when.astimezone(dt.UTC).isoformat(timespec="milliseconds")


def parse_utc(text: object) -> dt.datetime | None:
    """An aware time from ISO 8601 text, or None if ``text`` is not one."""
    if not isinstance(text, str):
        return None
    try:
        when = dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    return when if when.tzinfo is not None else None


def process_start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks since boot (Linux ``/proc``), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rfind(")") + 2 :].split()
    try:
        return int(fields[19])
    except (IndexError, ValueError):
        return None


def process_alive(pid: object, pid_start: object, host: object) -> bool | None:
    """Whether the process that wrote a progress file still runs: None when it ran on
    another host (cannot be told from here), False when it is gone, a zombie, or its pid
    now belongs to a process that started at another time."""
    if not isinstance(pid, int) or pid <= 0:
        return None
    if host != socket.gethostname():
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc: the pid exists
    if stat[stat.rfind(")") + 2 :].startswith("Z"):
        return False
    return not (isinstance(pid_start, int) and process_start_ticks(pid) != pid_start)


def read_progress(run_dir: Path) -> dict[str, Any] | None:
    """The side folder's ``progress.json``, or None if it is missing or unreadable."""
    try:
        doc = json.loads((run_dir / PROGRESS_NAME).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


@dataclass(frozen=True)
class Verdict:
    """What a reader concludes about a run."""

    status: str
    """``running``, ``stalled``, or the closed status (``completed``, ``aborted``,
    ``failed``, ``interrupted``)."""
    alive: bool | None
    """The writing process runs (None: it ran on another host)."""
    heartbeat_utc: dt.datetime | None
    heartbeat_age_s: float | None


def judge(
    closed_status: str | None,
    progress: Mapping[str, Any] | None,
    now_utc: dt.datetime,
    *,
    fallback_heartbeat_utc: dt.datetime | None = None,
) -> Verdict:
    """The state of a run from its journal's closed status (None while open) and its
    progress file. ``fallback_heartbeat_utc`` (e.g. the progress file's modification time)
    stands in for a progress file written before heartbeats existed."""
    p = progress or {}
    heartbeat = parse_utc(p.get("heartbeat_utc")) or fallback_heartbeat_utc
    age = None if heartbeat is None else max(0.0, (now_utc - heartbeat).total_seconds())
    if closed_status is not None:
        return Verdict(closed_status, False, heartbeat, age)
    alive = process_alive(p.get("pid"), p.get("pid_start"), p.get("host"))
    interval = p.get("heartbeat_s")
    interval_s = float(interval) if isinstance(interval, int | float) else DEFAULT_HEARTBEAT_S
    late = age is not None and age > STALL_HEARTBEATS * interval_s
    status = "stalled" if late and alive is not True else "running"
    return Verdict(status, alive, heartbeat, age)


def reduce_frame(pixels: NDArray[Any], width_px: int = SNAPSHOT_WIDTH_PX) -> tuple[bytes, float]:
    """A small JPEG of a frame (greyscale or RGB pixels) and its scale (image / raw size)."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(pixels))
    scale = min(1.0, width_px / img.width)
    if scale < 1.0:
        img = img.reduce(max(1, math.floor(1 / scale)))
        if img.width > width_px:
            img = img.resize((width_px, round(img.height * width_px / img.width)))
        scale = img.width / pixels.shape[1]
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=80)
    return buf.getvalue(), scale


class ProgressPublisher:
    """Publishes a run's progress file and latest-frame image (thread-safe).

    The runner calls :meth:`step`, :meth:`recorded`, :meth:`snapshot` and :meth:`close`;
    :meth:`start` begins the heartbeat, a thread that rewrites the file every
    ``heartbeat_s`` real seconds whatever the run is doing (and then calls ``on_beat``,
    e.g. a disk-space check). Writes are best effort: a full
    disk must not stop a run the writer can still close. ``wall_now`` gives the real UTC
    time (heartbeats, snapshot pacing), ``run_now`` the run's UTC time (ETA); both are
    injectable for tests.
    """

    def __init__(
        self,
        run_dir: Path,
        run_id: str,
        *,
        heartbeat_s: float = DEFAULT_HEARTBEAT_S,
        frames_total: int,
        n_avalanches: int,
        planned_steps: list[tuple[int | None, str, float]],
        wall_now: Callable[[], dt.datetime] | None = None,
        run_now: Callable[[], dt.datetime] | None = None,
        on_beat: Callable[[], None] | None = None,
    ) -> None:
        if not heartbeat_s > 0:
            raise ValueError(f"heartbeat interval must be > 0 s, got {heartbeat_s}")
        self.run_dir = run_dir
        self.path = run_dir / PROGRESS_NAME
        self.heartbeat_s = float(heartbeat_s)
        self._wall_now = wall_now or (lambda: dt.datetime.now(dt.UTC))
        self._run_now = run_now or self._wall_now
        self._planned = planned_steps
        self._on_beat = on_beat
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_snapshot_wall: dt.datetime | None = None
        self._pending_snapshot: tuple[NDArray[Any], int, float] | None = None
        self.state: dict[str, Any] = {
            "run_id": run_id,
            "status": "running",
            "reason": "",
            "step": "start",
            "avalanche": 0,
            "n_avalanches": n_avalanches,
            "frames": 0,
            "frames_total": frames_total,
            "row": -1,
            "time_s": None,
            "pid": os.getpid(),
            "pid_start": process_start_ticks(os.getpid()),
            "host": socket.gethostname(),
            "heartbeat_utc": None,
            "heartbeat_s": self.heartbeat_s,
            "started_utc": utc_iso(self._run_now()),
            "eta_utc": None,
            "next_capture_utc": None,
            "snapshot": None,
        }
        self._eta_for(None, "connect", self._run_now())

    # -- the heartbeat ---------------------------------------------------------------------
    def start(self) -> None:
        """Write the file now and every ``heartbeat_s`` real seconds until :meth:`close`."""
        self.beat()
        thread = threading.Thread(target=self._beat_loop, name="labctl-heartbeat", daemon=True)
        self._thread = thread
        thread.start()

    def _beat_loop(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            self.beat()
            if self._on_beat is not None:
                self._on_beat()

    def beat(self) -> None:
        """Rewrite the progress file with a fresh heartbeat."""
        with self._lock:
            self._write()

    # -- what the run tells ------------------------------------------------------------------
    def step(self, avalanche: int | None, name: str) -> None:
        """A step began (``avalanche`` 1-based, None outside the avalanches)."""
        with self._lock:
            self.state["step"] = name
            if avalanche:
                self.state["avalanche"] = avalanche
            self.state["next_capture_utc"] = None
            self._eta_for(avalanche, name, self._run_now())
            self._write()

    def recorded(
        self, *, frames: int, avalanche: int, row: int, time_s: float, next_capture_s: float | None
    ) -> None:
        """A frame was acknowledged by the run file (``time_s`` since the tilt, s;
        ``next_capture_s`` the next scheduled capture on the same time axis, or None)."""
        with self._lock:
            self.state.update(frames=frames, avalanche=avalanche, row=row, time_s=time_s)
            if next_capture_s is not None and self._tilt_end_run is not None:
                when = self._tilt_end_run + dt.timedelta(seconds=next_capture_s)
                self.state["next_capture_utc"] = utc_iso(when)
            else:
                self.state["next_capture_utc"] = None
            self._write()

    def snapshot(self, pixels: NDArray[Any], frame: int, time_s: float, *, force: bool) -> None:
        """Publish a reduced image of a recorded frame (at most one per
        :data:`SNAPSHOT_MIN_INTERVAL_S` real seconds unless ``force``; a frame held back is
        published by the next forced call)."""
        now = self._wall_now()
        last = self._last_snapshot_wall
        recent = last is not None and (now - last).total_seconds() < SNAPSHOT_MIN_INTERVAL_S
        if not force and recent:
            self._pending_snapshot = (pixels, frame, time_s)
            return
        self._pending_snapshot = None
        self._last_snapshot_wall = now
        try:
            data, scale = reduce_frame(pixels)
            write_atomic(self.run_dir / SNAPSHOT_NAME, data)
        except (OSError, ValueError):
            return
        with self._lock:
            self.state["snapshot"] = {
                "file": SNAPSHOT_NAME,
                "frame": frame,
                "time_s": time_s,
                "scale": scale,
            }
            self._write()

    def flush_snapshot(self) -> None:
        """Publish a frame that :meth:`snapshot` held back (end of an avalanche)."""
        pending = self._pending_snapshot
        if pending is not None:
            self.snapshot(pending[0], pending[1], pending[2], force=True)

    def timing(self) -> tuple[dt.datetime | None, dt.datetime | None]:
        """The run's ETA and its next scheduled capture (UTC on the run's clock)."""
        with self._lock:
            return parse_utc(self.state["eta_utc"]), parse_utc(self.state["next_capture_utc"])

    def close(self, status: str, reason: str) -> None:
        """The run ended: stop the heartbeat and write the final state."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.flush_snapshot()
        with self._lock:
            self.state.update(status=status, reason=reason, next_capture_utc=None)
            self.state["eta_utc"] = None
            self._write()

    def resumed(self, avalanche: int, tilt_end_utc: dt.datetime) -> None:
        """The run continues the record of ``avalanche`` whose tilt ended at
        ``tilt_end_utc`` (run clock): its ETA and captures count from then."""
        self._resumed_record = (avalanche, tilt_end_utc)

    # -- internals -----------------------------------------------------------------------------
    _tilt_end_run: dt.datetime | None = None
    _resumed_record: tuple[int, dt.datetime] | None = None

    def _eta_for(self, avalanche: int | None, name: str, begun: dt.datetime) -> None:
        """ETA = when this step began + its planned duration + every later planned step
        (a record begins when its tilt ended, also when a resumed run takes it up)."""
        keys = [(a, n) for a, n, _ in self._planned]
        try:
            i = keys.index((avalanche, name))
        except ValueError:
            return
        if name == "record":
            resumed = self._resumed_record
            if resumed is not None and resumed[0] == avalanche:
                begun = resumed[1]
            self._tilt_end_run = begun
        rest = sum(d for _, _, d in self._planned[i:])
        self.state["eta_utc"] = utc_iso(begun + dt.timedelta(seconds=rest))

    def _write(self) -> None:
        self.state["heartbeat_utc"] = utc_iso(self._wall_now())
        with contextlib.suppress(OSError):
            write_atomic(self.path, (json.dumps(self.state) + "\n").encode())
