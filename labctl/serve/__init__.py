"""``labctl serve``: a live web page and JSON API of the runs in some folders (read-only).

It reads only what a run publishes for readers (journal, progress file, snapshot images;
see :mod:`labctl.progress`), never a live HDF5 file, so it can watch a 48 h run without
touching it. Loopback by default; a bind beyond loopback needs a token. Why Starlette and
uvicorn, and uPlot vendored: ``docs/decisions/0005-live-page.md``.

With ``--lab LAB`` the server also watches for stalled runs and sends each one's
``stalled`` notice once, as the lab file's ``[notify]`` section says.

Public API: :func:`serve`, :func:`build_app`, :class:`RunIndex`, :class:`StallWatcher`,
:func:`is_loopback`.
"""

from __future__ import annotations

import ipaddress
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from labctl.errors import UserError
from labctl.serve._app import build_app
from labctl.serve._runs import RunIndex, read_inside
from labctl.serve._watch import StallWatcher

if TYPE_CHECKING:
    from labctl.lab import NotifySection

__all__ = ["RunIndex", "StallWatcher", "build_app", "is_loopback", "read_inside", "serve"]


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def serve(
    folders: list[Path],
    host: str,
    port: int,
    token: str | None,
    out: TextIO,
    notify: NotifySection | None = None,
) -> int:
    """Serve the page until interrupted; prints the address first (exit code 0). With a
    ``notify`` section, every run seen stalled is notified once."""
    import uvicorn

    for folder in folders:
        if not folder.is_dir():
            raise UserError(f"{folder}: no such folder of runs")
    if not is_loopback(host) and not token:
        raise UserError(
            f"--host {host}: serving beyond this computer needs --token TOKEN "
            "(requests without it are refused)"
        )
    if token is not None and len(token) < 8:
        raise UserError("--token: use at least 8 characters")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except (OSError, OverflowError) as exc:
        sock.close()
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise UserError(f"--host {host} --port {port}: cannot listen there ({why})") from None
    bound_port = sock.getsockname()[1]
    shown = f"[{host}]" if family == socket.AF_INET6 else host
    query = "?token=…" if token else ""
    print(f"http://{shown}:{bound_port}/{query}", file=out, flush=True)
    print(f"serving the runs in {', '.join(str(f) for f in folders)}; Ctrl-C stops", file=out)
    out.flush()
    index = RunIndex(folders)
    app = build_app(index, token)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
    server = uvicorn.Server(config)
    watcher = None
    if notify is not None:
        watcher = StallWatcher(index, notify, _complain)
        watcher.start()
    try:
        server.run(sockets=[sock])
    finally:
        if watcher is not None:
            watcher.stop()
        sock.close()
    return 0


def _complain(line: str) -> None:
    print(f"labctl serve: {line}", file=sys.stderr, flush=True)
