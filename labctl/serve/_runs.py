"""The runs of the served folders, read only from what their writers publish for readers.

A run is a side folder ``DIR/<run-id>/`` holding ``journal.jsonl`` (beside the run file
``DIR/<run-id>.h5``, which is never opened here: its writer holds HDF5's lock while the run
goes). The journal is read incrementally (only the bytes appended since the last look), the
progress file and the snapshot image whole; all three are written by appending or by atomic
replacement, so reading them never blocks or slows the run.

Nothing outside a served folder is ever read: run folders and files that are symbolic links
are ignored, every path is resolved and checked to lie inside its served folder, and the
last component is opened with ``O_NOFOLLOW``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import functools
import os
import stat
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labctl.progress import (
    OVERLAY_NAME,
    SNAPSHOT_NAME,
    Verdict,
    judge,
    read_progress,
)
from labctl.store import JOURNAL_NAME, check_run_id, decode_line

LAST_EVENTS = 12
"""Events a run summary carries (the latest ones)."""
MAX_FILE_BYTES = 32 * 1024 * 1024
"""Largest image the server hands out, bytes."""


def read_inside(root: Path, *parts: str) -> bytes | None:
    """The bytes of ``root/parts...`` if it is a regular file that really lies inside
    ``root`` (no symbolic link on the way out, no ``..``), else None."""
    for part in parts:
        if not part or part in (".", "..") or "/" in part or "\0" in part:
            return None
    path = root.joinpath(*parts)
    try:
        real_root = os.path.realpath(root)
        real = os.path.realpath(path)
        if os.path.commonpath([real_root, real]) != real_root or real == real_root:
            return None
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except (OSError, ValueError):
        return None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_FILE_BYTES:
            return None
        chunks: list[bytes] = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        return b"".join(chunks)
    except OSError:
        return None
    finally:
        os.close(fd)


@dataclass
class _Avalanche:
    index: int
    theta_start_deg: float | None = None
    start_time: str | None = None
    rows: dict[int, tuple[float, list[float | None]]] = field(default_factory=dict)

    def series(self) -> dict[str, Any]:
        ordered = [self.rows[k] for k in sorted(self.rows)]
        return {
            "index": self.index,
            "theta_start_deg": self.theta_start_deg,
            "start_time": self.start_time,
            "time_s": [t for t, _ in ordered],
            "theta_deg": [th for _, th in ordered],
        }


class _JournalTail:
    """What one journal says, kept up to date by reading only what was appended."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._reset(None)

    def _reset(self, inode: int | None) -> None:
        self.inode = inode
        self.offset = 0
        self.partial = b""
        self.header: dict[str, Any] | None = None
        self.avalanches: dict[int, _Avalanche] = {}
        self.events: deque[dict[str, Any]] = deque(maxlen=LAST_EVENTS)
        self.closed: dict[str, Any] | None = None
        self.records = 0
        self.bad_lines = 0

    def update(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        except OSError:
            return
        try:
            info = os.fstat(fd)
            if info.st_ino != self.inode or info.st_size < self.offset:
                self._reset(info.st_ino)
            if info.st_size == self.offset:
                return
            os.lseek(fd, self.offset, os.SEEK_SET)
            chunks = [self.partial]
            while chunk := os.read(fd, 1 << 20):
                chunks.append(chunk)
                self.offset += len(chunk)
        finally:
            os.close(fd)
        data = b"".join(chunks)
        lines = data.split(b"\n")
        self.partial = lines.pop()  # an unfinished last line waits for its end
        for raw in lines:
            if raw.strip():
                self._take(raw + b"\n")

    def _take(self, raw: bytes) -> None:
        entry = decode_line(raw)
        if entry is None:
            self.bad_lines += 1
            return
        kind = entry.get("k")
        if kind == "run" and self.header is None:
            self.header = entry
        elif kind == "avalanche":
            av = self._avalanche(entry)
            av.theta_start_deg = _number(entry.get("theta_start_deg"))
            av.start_time = str(entry.get("start_time") or "") or None
        elif kind == "rec":
            av = self._avalanche(entry)
            theta = entry.get("theta_deg")
            if isinstance(theta, list):
                t = _number(entry.get("time_s"))
                row = entry.get("row")
                if t is not None and isinstance(row, int):
                    av.rows[row] = (t, [_number(v) for v in theta])
                    self.records += 1
        elif kind == "event":
            self.events.append(
                {
                    "time_s": _number(entry.get("time_s")),
                    "utc": entry.get("utc"),
                    "avalanche": entry.get("av"),
                    "step": entry.get("step"),
                    "message": entry.get("message"),
                }
            )
        elif kind == "close":
            self.closed = entry

    def _avalanche(self, entry: dict[str, Any]) -> _Avalanche:
        index = entry.get("av")
        index = index if isinstance(index, int) else 0
        if index not in self.avalanches:
            self.avalanches[index] = _Avalanche(index)
        return self.avalanches[index]


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


@dataclass
class _Run:
    root: Path
    run_id: str
    tail: _JournalTail


class RunIndex:
    """The runs of some folders, as the JSON API shows them (thread-safe)."""

    def __init__(self, folders: list[Path]) -> None:
        self.folders = [Path(f) for f in folders]
        self._runs: dict[str, _Run] = {}
        self._lock = threading.Lock()

    def scan(self) -> list[str]:
        """Look for runs in the folders; returns their ids, newest first."""
        found: dict[str, Path] = {}
        for root in self.folders:
            try:
                entries = list(os.scandir(root))
            except OSError:
                continue
            for entry in entries:
                try:
                    check_run_id(entry.name)
                except ValueError:
                    continue
                if entry.name in found or not entry.is_dir(follow_symlinks=False):
                    continue
                journal = Path(entry.path) / JOURNAL_NAME
                with contextlib.suppress(OSError):
                    if stat.S_ISREG(os.lstat(journal).st_mode):
                        found[entry.name] = root
        with self._lock:
            for run_id, root in found.items():
                run = self._runs.get(run_id)
                if run is None or run.root != root:
                    path = root / run_id / JOURNAL_NAME
                    self._runs[run_id] = _Run(root, run_id, _JournalTail(path))
            for gone in set(self._runs) - set(found):
                del self._runs[gone]
        return sorted(found, reverse=True)

    def summaries(self, now_utc: dt.datetime | None = None) -> list[dict[str, Any]]:
        """One summary per run (see :meth:`summary`), newest first."""
        out = []
        for run_id in self.scan():
            doc = self.summary(run_id, now_utc)
            if doc is not None:
                out.append(doc)
        return out

    def summary(
        self, run_id: str, now_utc: dt.datetime | None = None, *, series: bool = False
    ) -> dict[str, Any] | None:
        """What the page shows of one run, None if there is no such run. With ``series``
        also every avalanche's θ series (``time_s`` since its tilt, ``theta_deg`` rows)."""
        self._known(run_id)
        with self._lock:
            run = self._runs.get(run_id)
            if run is None:
                return None
            run.tail.update()
            tail = run.tail
            side = run.root / run_id
            progress = read_progress(side) if _inside(run.root, side) else None
            verdict = self._verdict(tail, progress, side, now_utc or dt.datetime.now(dt.UTC))
            return _summary_doc(run, verdict, progress or {}, series)

    def image(self, run_id: str) -> tuple[bytes, str] | None:
        """The latest frame image of a run and its media type: the estimation's overlay if
        it published one, else the writer's snapshot."""
        self._known(run_id)
        with self._lock:
            run = self._runs.get(run_id)
        if run is None:
            return None
        for name, media in ((OVERLAY_NAME, "image/png"), (SNAPSHOT_NAME, "image/jpeg")):
            data = read_inside(run.root, run_id, name)
            if data is not None:
                return data, media
        return None

    def root_of(self, run_id: str) -> Path | None:
        """The served folder holding ``run_id``, None if there is no such run."""
        with self._lock:
            run = self._runs.get(run_id)
        return None if run is None else run.root

    def _known(self, run_id: str) -> None:
        """Look at the folders again if ``run_id`` is not among the runs seen so far."""
        with self._lock:
            known = run_id in self._runs
        if not known:
            self.scan()

    @staticmethod
    def _verdict(
        tail: _JournalTail, progress: dict[str, Any] | None, side: Path, now: dt.datetime
    ) -> Verdict:
        closed = None if tail.closed is None else str(tail.closed.get("status") or "failed")
        fallback = None
        if progress is None or "heartbeat_utc" not in progress:
            with contextlib.suppress(OSError):
                newest = os.stat(tail.path).st_mtime
                fallback = dt.datetime.fromtimestamp(newest, dt.UTC)
        return judge(closed, progress, now, fallback_heartbeat_utc=fallback)


def _inside(root: Path, path: Path) -> bool:
    real_root = os.path.realpath(root)
    return os.path.commonpath([real_root, os.path.realpath(path)]) == real_root


def _summary_doc(
    run: _Run, verdict: Verdict, progress: dict[str, Any], series: bool
) -> dict[str, Any]:
    tail = run.tail
    header = tail.header or {}
    closed = tail.closed or {}
    batch = _batch_name(str(header.get("protocol_text") or ""))
    frames = progress.get("frames")
    doc: dict[str, Any] = {
        "run_id": run.run_id,
        "status": verdict.status,
        "alive": verdict.alive,
        "reason": closed.get("reason") or progress.get("reason") or "",
        "batch": batch,
        "n_drums": header.get("n_drums"),
        "simulated": header.get("seed") is not None,
        "step": progress.get("step"),
        "avalanche": progress.get("avalanche"),
        "n_avalanches": progress.get("n_avalanches"),
        "frames": frames if isinstance(frames, int) else tail.records,
        "frames_total": progress.get("frames_total"),
        "heartbeat_utc": None
        if verdict.heartbeat_utc is None
        else verdict.heartbeat_utc.isoformat(),
        "heartbeat_age_s": verdict.heartbeat_age_s,
        "heartbeat_s": progress.get("heartbeat_s"),
        "started_utc": progress.get("started_utc") or header.get("created"),
        "ended_utc": closed.get("end_time"),
        "eta_utc": progress.get("eta_utc") if verdict.status == "running" else None,
        "next_capture_utc": (
            progress.get("next_capture_utc") if verdict.status == "running" else None
        ),
        "time_s": progress.get("time_s"),
        "run_file": f"{run.run_id}.h5",
        "events": list(tail.events),
        "journal_bad_lines": tail.bad_lines,
    }
    snapshot = progress.get("snapshot")
    doc["image"] = snapshot if isinstance(snapshot, dict) else None
    doc["image_kind"] = next(
        (
            kind
            for name, kind in ((OVERLAY_NAME, "overlay"), (SNAPSHOT_NAME, "snapshot"))
            if _regular_inside(run.root, run.run_id, name)
        ),
        None,
    )
    if series:
        doc["avalanches"] = [tail.avalanches[k].series() for k in sorted(tail.avalanches) if k]
    return doc


@functools.lru_cache(maxsize=256)
def _batch_name(protocol_text: str) -> str:
    """The batch name of a protocol text ("" if it has none)."""
    import tomllib

    try:
        batch = tomllib.loads(protocol_text).get("batch", {})
    except tomllib.TOMLDecodeError:
        return ""
    name = batch.get("name") if isinstance(batch, dict) else None
    return str(name) if name else ""


def _regular_inside(root: Path, *parts: str) -> bool:
    path = root.joinpath(*parts)
    try:
        return stat.S_ISREG(os.lstat(path).st_mode) and _inside(root, path)
    except OSError:
        return False
