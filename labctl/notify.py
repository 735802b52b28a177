"""Notifications: tell someone when a run ends, stalls, or its disk runs low.

The ``[notify]`` section of a lab file names a command (an argument list, no shell) run with
the notice in its environment, and optionally a list of apprise URLs (mail, chat...; needs
``pip install 'labctl[notify]'``)::

    LABCTL_EVENT     completed | failed | aborted | interrupted | stalled | disk_low
    LABCTL_RUN_ID    the run id
    LABCTL_STATUS    the run's status (running for disk_low)
    LABCTL_REASON    why, in one line
    LABCTL_RUN_FILE  the run file's path

Who sends what: ``labctl run`` sends ``completed``, ``failed`` and ``aborted`` when it closes
the run file, and ``disk_low`` once when the output folder's free space falls below
``disk_low_bytes``; ``labctl serve --lab LAB`` sends ``stalled`` once per run (the run's
side folder gets a ``notified-stalled`` marker, created exclusively, so a second server or
a restart does not send it again); ``labctl recover`` sends ``interrupted``. A notification
that fails (the command is missing, exits non-zero, times out; an apprise URL fails) is
reported to the caller and never stops a run.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from labctl.lab import NotifySection

STALL_MARKER = "notified-stalled"


@dataclass(frozen=True)
class Notice:
    """What happened to which run."""

    event: str
    run_id: str
    status: str
    reason: str
    run_file: Path

    def environment(self) -> dict[str, str]:
        return {
            "LABCTL_EVENT": self.event,
            "LABCTL_RUN_ID": self.run_id,
            "LABCTL_STATUS": self.status,
            "LABCTL_REASON": " ".join(self.reason.split()),
            "LABCTL_RUN_FILE": str(self.run_file),
        }

    @property
    def title(self) -> str:
        return f"labctl: run {self.run_id} {self.event}"


def apprise_available() -> bool:
    """True when the optional apprise package can be imported."""
    import importlib.util

    return importlib.util.find_spec("apprise") is not None


def send(section: NotifySection | None, notice: Notice) -> list[str]:
    """Send ``notice`` as ``section`` says (nothing if it does not want this event);
    returns what failed, one line each (empty when everything went out)."""
    if section is None or notice.event not in section.events:
        return []
    problems: list[str] = []
    if section.command:
        problems += _run_command(section.command, notice, section.timeout_s)
    if section.apprise:
        problems += _send_apprise(section.apprise, notice)
    return problems


def _run_command(argv: Sequence[str], notice: Notice, timeout_s: float) -> list[str]:
    env = dict(os.environ, **notice.environment())
    try:
        done = subprocess.run(
            list(argv),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return [f"notify command {argv[0]} did not finish within {timeout_s:g} s"]
    except OSError as exc:
        return [f"notify command {argv[0]} could not be run: {exc.strerror or exc}"]
    if done.returncode != 0:
        tail = done.stderr.decode(errors="replace").strip().splitlines()[-1:]
        why = f": {tail[0]}" if tail else ""
        return [f"notify command {argv[0]} exited with {done.returncode}{why}"]
    return []


def _send_apprise(urls: Sequence[str], notice: Notice) -> list[str]:
    try:
        import apprise  # type: ignore[import-not-found, unused-ignore]
    except ImportError:
        return ["notify.apprise needs the apprise package: pip install 'labctl[notify]'"]
    sender = apprise.Apprise()
    for url in urls:
        sender.add(url)
    body = "\n".join(f"{k}={v}" for k, v in notice.environment().items())
    if not sender.notify(title=notice.title, body=body):
        return [f"apprise could not deliver the {notice.event} notice to every URL"]
    return []


def claim_once(side_dir: Path, marker: str = STALL_MARKER) -> bool:
    """True for the first caller that claims ``marker`` in a run's side folder (created
    exclusively), False for every later one or when the folder cannot be written."""
    try:
        fd = os.open(side_dir / marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    except OSError:
        return False
    os.close(fd)
    return True
