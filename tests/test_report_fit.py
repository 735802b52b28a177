"""The live θ table fits the terminal: no redraw ever needs more lines than the window has,
so a short window shows one table, redrawn in place, never scrolled copies of it."""

from __future__ import annotations

import datetime as dt
import io
import re

import numpy as np
import pytest

from labctl.engine import DrumReading
from labctl.quality import Quality
from labctl.report import TerminalReporter

ETA = dt.datetime(2026, 12, 19, 6, 44, 22, tzinfo=dt.UTC)
NEXT = dt.datetime(2026, 12, 17, 13, 19, 2, tzinfo=dt.UTC)


def draws(columns: int, lines: int, n_drums: int = 12, frames: int = 6) -> list[str]:
    out = io.StringIO()
    rep = TerminalReporter(out, tty=True, size=lambda: (columns, lines))
    rep.step(1, "record", 172800.0, "400 captures")
    out.seek(0)
    out.truncate()
    screens = []
    for i in range(frames):
        rep.show_timing(ETA, NEXT)
        theta = np.linspace(3.0, 4.0, n_drums) - 0.01 * i
        reading = DrumReading(theta, np.full(n_drums, 0.01), (Quality.OK,) * n_drums)
        rep.live(10.0 * (i + 1), reading, i + 1, i + 1)  # the last frame: always drawn
        screens.append(out.getvalue())
        out.seek(0)
        out.truncate()
    return screens


def lines_of(screen: str) -> list[str]:
    body = re.sub(r"\x1b\[\d*F|\x1b\[2K|\x1b\[J|\r", "", screen)
    return body.splitlines()


@pytest.mark.parametrize("columns,lines", [(100, 40), (100, 10), (60, 10), (60, 5), (40, 2)])
def test_every_redraw_fits_the_window(columns: int, lines: int) -> None:
    screens = draws(columns, lines)
    previous = 0
    for screen in screens:
        rows = lines_of(screen)
        assert 1 <= len(rows) <= lines - 1  # the cursor's line stays free: nothing scrolls
        assert all(len(r) < columns for r in rows)
        if previous:  # back to the top of the table it drew before, exactly
            assert screen.startswith(f"\x1b[{previous}F")
        previous = len(rows)


def test_the_table_shows_every_drum_the_eta_and_the_next_capture() -> None:
    tall = lines_of(draws(100, 40)[-1])
    assert "ETA 2026-12-19 06:44:22 UTC" in tall[1] and "2026-12-17 13:19:02 UTC" in tall[1]
    assert len(tall) == 3 + 12  # status, timing, header, one row per drum
    short = lines_of(draws(100, 10)[-1])
    drums = [int(tok) for r in short[3:] for tok in r.split()[::4]]  # drum θ slope quality
    assert len(short) == 9 and sorted(drums) == list(range(1, 13))  # side by side
    tiny = lines_of(draws(60, 5)[-1])
    assert len(tiny) == 3 and "over 12 drums" in tiny[2]
