"""The server's watch for stalled runs: each one is notified once (see :mod:`labctl.notify`)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from labctl.notify import Notice, claim_once, send
from labctl.serve._runs import RunIndex

if TYPE_CHECKING:
    from labctl.lab import NotifySection

WATCH_INTERVAL_S = 5.0
"""Real seconds between two looks at the served runs."""


class StallWatcher:
    """Looks at the runs every ``interval_s`` and sends ``stalled`` for each run that is
    stalled, once per run (the marker in its side folder is created exclusively, so other
    servers and restarts do not send it again). ``report`` gets every failure as a line."""

    def __init__(
        self,
        index: RunIndex,
        section: NotifySection,
        report: Callable[[str], None],
        interval_s: float = WATCH_INTERVAL_S,
    ) -> None:
        self.index = index
        self.section = section
        self.report = report
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def look(self) -> list[str]:
        """One look; returns the ids of the runs notified now."""
        sent: list[str] = []
        for run in self.index.summaries():
            if run["status"] != "stalled":
                continue
            root = self.index.root_of(run["run_id"])
            if root is None or not claim_once(root / run["run_id"]):
                continue
            age = run.get("heartbeat_age_s")
            why = "no heartbeat" + (f" for {age:.0f} s" if isinstance(age, float) else "")
            notice = Notice("stalled", run["run_id"], "stalled", f"{why}, process gone",
                            root / run["run_file"])  # fmt: skip
            for problem in send(self.section, notice):
                self.report(problem)
            sent.append(run["run_id"])
        return sent

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="labctl-stall-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)

    def _loop(self) -> None:
        while True:
            self.look()
            if self._stop.wait(self.interval_s):
                return
