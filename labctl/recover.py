"""``labctl recover RUN.h5``: close a run whose writer died as ``interrupted``.

A run killed with ``kill -9`` (or by a power cut, an OOM kill) leaves its file ``running``
and its disk reserve behind. Recovery checks that the writer is really gone — its progress
file names the process, and HDF5's lock would refuse a live writer anyway — then closes the
run (:func:`labctl.store.mark_interrupted`): every recorded frame and row is checked and
copied byte for byte into a fresh file of the same name, closed as ``interrupted`` with the
time of the last frame in its reason, and ``labctl resume`` can continue the record.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import TextIO

from labctl.errors import UserError
from labctl.lab import LoadedLab
from labctl.notify import Notice, send
from labctl.progress import process_alive, read_progress
from labctl.store import RunFileError, mark_interrupted, run_dir_path


def writer_alive_problem(run_file: Path) -> str | None:
    """A one-line refusal if the process that wrote ``run_file`` still runs, else None."""
    progress = read_progress(run_dir_path(run_file)) or {}
    if progress.get("status", "running") != "running":
        return None  # the writer closed the run: whatever that process does now is not it
    pid, host = progress.get("pid"), progress.get("host")
    if process_alive(pid, progress.get("pid_start"), host):
        return (
            f"{run_file}: its writer (pid {pid}) is still running; stop it first "
            "(Ctrl-C closes the file itself)"
        )
    if (
        isinstance(host, str)
        and host != socket.gethostname()
        and progress.get("status")
        in (
            "running",
            None,
        )
    ):
        return (
            f"{run_file}: it was written on {host}; recover it there (this computer cannot "
            "tell whether its writer still runs)"
        )
    return None


def recover(run_file: Path, lab: LoadedLab | None, out: TextIO) -> int:
    """Close ``run_file`` as interrupted; print what was kept (exit code 0)."""
    problem = writer_alive_problem(run_file)
    if problem is not None:
        raise UserError(problem)
    progress = read_progress(run_dir_path(run_file)) or {}
    pid = progress.get("pid")
    why = f"the writer (pid {pid}) died" if isinstance(pid, int) else "the writer died"
    try:
        done = mark_interrupted(run_file, why)
    except RunFileError as exc:
        raise UserError(str(exc)) from None
    print(f"{run_file}: closed as interrupted: {done.reason}", file=out)
    print(f"  {done.frames} frames kept; continue with: labctl resume {run_file}", file=out)
    if lab is not None:
        notice = Notice("interrupted", run_file.stem, "interrupted", done.reason, run_file)
        for line in send(lab.lab.notify, notice):
            print(f"labctl recover: {line}", file=out)
    return 0
