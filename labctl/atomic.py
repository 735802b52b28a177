"""Files that other processes read while they change: replaced whole, never seen in part.

Standard library only, so that the commands that must answer fast (device ownership) can use
it before any heavy import.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path


def write_atomic(path: Path, data: bytes, *, mode: int | None = None) -> None:
    """Replace ``path`` by ``data`` so that a reader sees the old or the new file, never a part.

    The bytes go to a temporary file beside ``path`` (named after this process and thread,
    so concurrent writers never share one), which then replaces ``path``; ``mode`` sets its
    permission bits first. ``OSError`` propagates, and the temporary file is removed on any
    failure or interruption.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
