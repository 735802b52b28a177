"""Disk rules for run files: the size estimate of a planned run, the free-space check, what
counts as a full disk, the disk reserve, and fsync of files and folders."""

from __future__ import annotations

import errno
import math
import os
import shutil
from pathlib import Path

from labctl.store._layout import (
    DiskSpaceError,
)
from labctl.store._nexus import THUMB_BYTES, THUMB_FRAMES_PER_CHUNK

RECORD_MARGIN_BYTES = 256 * 1024
"""Free space required beyond a frame's size before it is written (metadata, journal)."""
DEFAULT_RESERVE_BYTES = 16 * 1024 * 1024
"""Disk kept back while recording, released to close the file cleanly if the disk fills."""
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_DISK_FULL_TEXT = (
    "errno = 28",
    "errno = 122",
    "errno = 27",
    "No space left",
    "Disk quota",
    "File too large",
)


# -- disk space -----------------------------------------------------------------------


def estimate_run_bytes(
    n_frames: int,
    frame_bytes: int,
    n_drums: int,
    *,
    n_avalanches: int = 1,
    n_stage_samples: int = 0,
    protocol_bytes: int = 64 * 1024,
) -> int:
    """Bytes on disk for a planned run (HDF5 file plus journal), an upper estimate.

    ``frame_bytes`` is the expected (or, to be safe, the largest) frame size. Per frame: the
    bytes themselves, 96 B of heap bookkeeping, 41 B per drum (θ, σ, truth, quality and the
    per-drum viewer copies), 60 B of time, seq, size, CRC and stage, and a journal line of
    200 + 16 B per drum, and its grey preview thumbnail (6 KiB). Per avalanche: object
    headers, first chunks and chunk indexes, 150 KiB + 25 KiB per drum (measured: 172 KiB
    for 1 drum, 442 KiB for 12), and one whole chunk of thumbnails (192 KiB). Per stage
    sample 16 B plus an 80 B journal line. Fixed: 256 KiB plus the protocol. All times
    1.05. The disk reserve (:data:`DEFAULT_RESERVE_BYTES`) is not included.
    """
    if n_frames < 0 or frame_bytes < 0 or n_drums < 1 or n_avalanches < 0:
        raise ValueError("frames, frame size and avalanches must be >= 0, drums >= 1")
    per_frame = frame_bytes + 96 + 41 * n_drums + 60 + (200 + 16 * n_drums) + THUMB_BYTES
    per_avalanche = 150 * 1024 + 25 * 1024 * n_drums + THUMB_BYTES * THUMB_FRAMES_PER_CHUNK
    per_stage = 16 + 80
    fixed = 256 * 1024 + protocol_bytes
    total = n_frames * per_frame + n_avalanches * per_avalanche + n_stage_samples * per_stage
    return math.ceil((fixed + total) * 1.05)


def free_bytes(path: Path) -> int:
    """Bytes available to this user on the filesystem holding ``path``."""
    return int(shutil.disk_usage(path).free)


def check_disk_space(out_dir: str | os.PathLike[str], needed_bytes: int) -> int:
    """Raise :class:`DiskSpaceError` unless ``out_dir`` can hold ``needed_bytes`` more.

    Returns the free bytes found. ``out_dir`` (or its nearest existing parent) is where the
    filesystem is measured.
    """
    p = Path(out_dir)
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = free_bytes(probe)
    if free < needed_bytes:
        raise DiskSpaceError(
            f"{p}: the planned run needs {needed_bytes / 1e9:.3f} GB but only "
            f"{free / 1e9:.3f} GB are free; free space or choose another output folder"
        )
    return free


def is_disk_full(exc: BaseException) -> bool:
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno in DISK_FULL_ERRNOS:
            return True
        text = str(cur)
        if any(t in text for t in _DISK_FULL_TEXT):
            return True
        cur = cur.__cause__ or cur.__context__
    return False


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def make_reserve(path: Path, nbytes: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    try:
        try:
            os.posix_fallocate(fd, 0, nbytes)
        except OSError as exc:
            if exc.errno in DISK_FULL_ERRNOS:
                raise
            block = b"\0" * (1 << 20)
            left = nbytes
            while left > 0:
                left -= os.write(fd, block[: min(left, len(block))])
        os.fsync(fd)
    finally:
        os.close(fd)
