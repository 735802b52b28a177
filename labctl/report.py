"""What the operator sees while a run goes: a progress bar per step and a live θ table.

On a terminal, :class:`TerminalReporter` redraws one progress line per step and, during the
record, a table of every drum (latest θ, change per decade of time, quality) under a line
with the time, the frame count, the run's ETA and the next capture. The table always fits
the terminal: in a short window the drums go side by side, and in a very short one the
table shrinks to a summary line, so redrawing never scrolls copies of it up the screen.
When stdout is not a terminal (a log file, CI), it prints plain lines: one per step, one per
note, and a table line every ``every`` captures.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from typing import Protocol, TextIO, runtime_checkable

import numpy as np

from labctl.engine import DrumReading, decade_slopes_deg
from labctl.plan import format_duration

BAR_WIDTH = 30
CELL_GAP = 3
"""Spaces between two columns of drums."""


@runtime_checkable
class ShowsTiming(Protocol):
    """A reporter that can show the run's ETA and its next capture (UTC, None if unknown)."""

    def show_timing(
        self, eta_utc: dt.datetime | None, next_capture_utc: dt.datetime | None
    ) -> None: ...


def _terminal_size(out: TextIO) -> tuple[int, int]:
    """Columns and lines of the terminal behind ``out`` (80 × 24 when it cannot be told)."""
    try:
        size = os.get_terminal_size(out.fileno())
        return size.columns, size.lines
    except (AttributeError, OSError, ValueError):
        fallback = shutil.get_terminal_size((80, 24))
        return fallback.columns, fallback.lines


def _clock(when: dt.datetime | None) -> str:
    if when is None:
        return "—"
    return when.astimezone(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


class TerminalReporter:
    """Progress and live table; ANSI redraws on a TTY, plain lines elsewhere."""

    def __init__(
        self,
        out: TextIO | None = None,
        every: int = 50,
        tty: bool | None = None,
        size: Callable[[], tuple[int, int]] | None = None,
    ) -> None:
        self.out = out if out is not None else sys.stdout
        self.tty = self.out.isatty() if tty is None else tty
        self.every = max(1, every)
        self._size = size or (lambda: _terminal_size(self.out))
        """Columns and lines of the terminal, asked at every redraw (windows get resized)."""
        self._eta: dt.datetime | None = None
        self._next: dt.datetime | None = None
        self._times: list[float] = []
        self._theta: list[np.ndarray] = []
        self._table_lines = 0
        self._last_draw = 0.0
        self._step = ""

    # -- Reporter interface ------------------------------------------------------------------
    def step(self, avalanche: int | None, name: str, duration_s: float, detail: str) -> None:
        self._finish_line()
        self._step = name
        if name == "record":
            self._times.clear()
            self._theta.clear()
        prefix = f"[{avalanche}] " if avalanche else ""
        length = f" ({format_duration(duration_s)})" if duration_s > 0 else ""
        self._write(f"{prefix}{name}{length}{': ' + detail if detail else ''}\n")

    def progress(self, fraction: float, text: str) -> None:
        if not self.tty:
            return
        now = time.monotonic()
        if now - self._last_draw < 0.1 and fraction < 1.0:
            return
        self._last_draw = now
        done = int(BAR_WIDTH * min(max(fraction, 0.0), 1.0))
        self._write(f"\r  [{'#' * done}{'.' * (BAR_WIDTH - done)}] {fraction:6.1%} {text}   ")

    def live(
        self, time_s: float, reading: DrumReading, frames_done: int, frames_total: int
    ) -> None:
        self._times.append(time_s)
        self._theta.append(np.asarray(reading.theta_deg, dtype=float))
        last = frames_done == frames_total
        if self.tty:
            now = time.monotonic()
            if now - self._last_draw < 0.2 and not last:
                return
            self._last_draw = now
            self._draw_table(time_s, reading, frames_done, frames_total)
        elif frames_done % self.every == 0 or last or frames_done == 1:
            th = " ".join("  nan" if not np.isfinite(v) else f"{v:5.2f}" for v in reading.theta_deg)
            self._write(
                f"  t = {format_duration(time_s)}, frame {frames_done}/{frames_total}: θ = {th}\n"
            )

    def note(self, text: str) -> None:
        self._finish_line()
        self._write(f"  {text}\n")

    def show_timing(
        self, eta_utc: dt.datetime | None, next_capture_utc: dt.datetime | None
    ) -> None:
        """The run's ETA and the next capture, shown above the table."""
        self._eta, self._next = eta_utc, next_capture_utc

    # -- drawing -----------------------------------------------------------------------------
    def _draw_table(
        self, time_s: float, reading: DrumReading, frames_done: int, frames_total: int
    ) -> None:
        columns, lines = self._size()
        rows = self._table_rows(time_s, reading, frames_done, frames_total, columns, lines - 1)
        up = f"\x1b[{self._table_lines}F" if self._table_lines else "\r"
        width = max(columns - 1, 10)  # a full-width line would wrap on some terminals
        body = "".join(f"\x1b[2K{r[:width]}\n" for r in rows)
        self._write(up + body + "\x1b[J")  # and clear what a taller table left below
        self._table_lines = len(rows)

    def _table_rows(
        self,
        time_s: float,
        reading: DrumReading,
        frames_done: int,
        frames_total: int,
        columns: int,
        budget: int,
    ) -> list[str]:
        """The table in at most ``budget`` lines of ``columns`` characters."""
        slopes = decade_slopes_deg(self._times, np.vstack(self._theta))
        status = f"  t = {format_duration(time_s)}  frame {frames_done}/{frames_total}"
        timing = f"  ETA {_clock(self._eta)}   next capture {_clock(self._next)}"
        cells = []
        for j, (th, q) in enumerate(zip(reading.theta_deg, reading.quality, strict=True)):
            th_s = f"{th:9.3f}" if np.isfinite(th) else f"{'—':>9}"
            sl_s = f"{slopes[j]:10.3f}" if np.isfinite(slopes[j]) else f"{'—':>10}"
            cells.append(f"{j + 1:>4} {th_s} {sl_s}  {q!s:<12}")
        header = f"{'drum':>4} {'θ (deg)':>9} {'Δθ/decade':>10}  {'quality':<12}"
        cell_w = len(header)
        n = len(cells)
        for n_cols in range(1, n + 1):
            per_col = math.ceil(n / n_cols)
            fits_wide = 2 + n_cols * cell_w + (n_cols - 1) * CELL_GAP <= columns
            if n_cols > 1 and not fits_wide:
                break
            if 3 + per_col <= budget:
                gap = " " * CELL_GAP
                grid = [
                    "  " + gap.join(cells[c * per_col + r] for c in range(n_cols)
                                    if c * per_col + r < n)
                    for r in range(per_col)
                ]  # fmt: skip
                heads = "  " + gap.join([header] * min(n_cols, n))
                return [status, timing, heads, *grid]
        # Too short for a table: one summary line under the status (or beside it).
        finite = np.asarray(reading.theta_deg, dtype=float)
        finite = finite[np.isfinite(finite)]
        ok = sum(1 for q in reading.quality if str(q) == "ok")
        if finite.size:
            summary = (
                f"  θ {finite.min():.3f}…{finite.max():.3f} deg, mean {finite.mean():.3f} over "
                f"{finite.size} drums ({ok} ok); enlarge the window for the table"
            )
        else:
            summary = "  θ not measured in this frame"
        if budget >= 3:
            return [status, timing, summary]
        if budget == 2:
            return [status + "  " + timing.strip(), summary]
        return [status + "  " + timing.strip()]

    def _finish_line(self) -> None:
        if self.tty and self._table_lines == 0 and self._last_draw:
            self._write("\n")
        self._table_lines = 0
        self._last_draw = 0.0

    def _write(self, text: str) -> None:
        self.out.write(text)
        self.out.flush()


class QuietReporter:
    """Says nothing (tests, benchmarks)."""

    def step(self, avalanche: int | None, name: str, duration_s: float, detail: str) -> None:
        pass

    def progress(self, fraction: float, text: str) -> None:
        pass

    def live(
        self, time_s: float, reading: DrumReading, frames_done: int, frames_total: int
    ) -> None:
        pass

    def note(self, text: str) -> None:
        pass
