"""What ``labctl run`` adds around a run: ``--log FILE`` and ``--json``.

``--log FILE`` keeps the terminal's lines in a file: the lines ``labctl run`` prints, the
progress of every step (as plain lines, never the terminal's redrawn table), the notes and
every message on stderr, in the order they appeared. ``--json`` prints one summary object
on stdout once the run has ended; everything meant for the operator then goes to stderr,
so stdout stays machine-readable.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO, cast

from labctl.engine import DrumReading, Reporter
from labctl.errors import UserError
from labctl.report import ShowsTiming
from labctl.runner import RunEnd


class TeeText(io.TextIOBase):
    """A text stream writing to ``primary`` (whose terminal-ness it reports) and ``copy``."""

    def __init__(self, primary: TextIO, copy: TextIO) -> None:
        super().__init__()
        self.primary = primary
        self.copy = copy

    def write(self, text: str) -> int:
        self.primary.write(text)
        self.copy.write(text)
        return len(text)

    def flush(self) -> None:
        self.primary.flush()
        self.copy.flush()

    def isatty(self) -> bool:
        return self.primary.isatty()


class FanoutReporter:
    """Tells every reporter it holds (the terminal's, the log's) the same things."""

    def __init__(self, *reporters: Reporter) -> None:
        self.reporters = reporters

    def step(self, avalanche: int | None, name: str, duration_s: float, detail: str) -> None:
        for r in self.reporters:
            r.step(avalanche, name, duration_s, detail)

    def progress(self, fraction: float, text: str) -> None:
        for r in self.reporters:
            r.progress(fraction, text)

    def live(
        self, time_s: float, reading: DrumReading, frames_done: int, frames_total: int
    ) -> None:
        for r in self.reporters:
            r.live(time_s, reading, frames_done, frames_total)

    def note(self, text: str) -> None:
        for r in self.reporters:
            r.note(text)

    def show_timing(
        self, eta_utc: dt.datetime | None, next_capture_utc: dt.datetime | None
    ) -> None:
        for r in self.reporters:
            if isinstance(r, ShowsTiming):
                r.show_timing(eta_utc, next_capture_utc)


@dataclass
class RunOutput:
    """The streams and reporter of one ``labctl run``, set up by :func:`run_output`."""

    text: TextIO
    """Where ``labctl run`` prints its own lines."""
    reporter: Reporter
    ended: list[RunEnd] = field(default_factory=list)

    def on_end(self, end: RunEnd) -> None:
        self.ended.append(end)


@contextlib.contextmanager
def run_output(out: TextIO, log_path: str | None, as_json: bool) -> Iterator[RunOutput]:
    """The streams of a run: ``out`` (stderr when ``as_json``), copied to ``log_path``."""
    from labctl.report import TerminalReporter

    screen: TextIO = sys.stderr if as_json else out
    if log_path is None:
        yield RunOutput(screen, TerminalReporter(screen))
        return
    with contextlib.ExitStack() as stack:
        try:
            log = stack.enter_context(Path(log_path).open("a", encoding="utf-8"))
        except OSError as exc:
            why = exc.strerror or exc
            raise UserError(f"{log_path}: cannot write the log: {why}") from None
        stack.enter_context(contextlib.redirect_stderr(cast(TextIO, TeeText(sys.stderr, log))))
        # With --json the operator's lines go to stderr, which is now the tee itself.
        text = sys.stderr if as_json else cast(TextIO, TeeText(out, log))
        reporter = FanoutReporter(TerminalReporter(screen), TerminalReporter(log, tty=False))
        yield RunOutput(text, reporter)


def run_summary(end: RunEnd) -> dict[str, Any]:
    """The ``labctl run --json`` object: how the run ended and what the file holds."""
    from labctl.store import open_run

    doc: dict[str, Any] = {
        "run_file": str(end.path) if end.path.exists() else None,
        "status": end.status,
        "reason": end.reason,
        "exit_code": end.exit_code,
    }
    if not end.path.exists():
        return doc
    with open_run(end.path) as run:
        full = run.summary_dict()
    for key in (
        "run_id",
        "simulated",
        "seed",
        "start_time",
        "end_time",
        "n_drums",
        "n_avalanches",
        "n_frames",
        "frame_bytes",
        "avalanches",
        "journal",
    ):
        doc[key] = full.get(key)
    return doc
