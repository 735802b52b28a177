"""Clocks: virtual time jumps, scaled time runs faster, wall time is real."""

from __future__ import annotations

import threading
import time

import pytest

from labctl.clock import Clock, ScaledClock, VirtualClock, WallClock


def test_virtual_clock_sleeps_instantly() -> None:
    c = VirtualClock()
    t0 = time.monotonic()
    c.sleep_s(48 * 3600)
    assert c.now_s() == 48 * 3600
    assert time.monotonic() - t0 < 0.1
    c.sleep_s(-5)
    assert c.now_s() == 48 * 3600
    with pytest.raises(ValueError):
        c.advance_s(-1)


def test_virtual_clock_is_thread_safe() -> None:
    c = VirtualClock()

    def sleeper() -> None:
        for _ in range(1000):
            c.sleep_s(0.001)

    threads = [threading.Thread(target=sleeper) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c.now_s() == pytest.approx(4.0)


def test_scaled_clock_runs_faster() -> None:
    factor = 100.0
    c = ScaledClock(factor)
    real0 = time.monotonic()
    virtual0 = c.now_s()
    c.sleep_s(20.0)  # 0.2 s of real time
    virtual1 = c.now_s()
    real1 = time.monotonic()
    real_s, virtual_s = real1 - real0, virtual1 - virtual0
    # The sleep lasts its duration divided by the factor: at least 0.2 s real, and far from
    # the 20 s a clock that ignored its factor would sleep (10x margin for a loaded machine).
    assert 0.2 - 1e-3 <= real_s < 2.0, real_s
    assert virtual_s >= 20.0 - 1e-6, virtual_s
    # Virtual time runs `factor` times faster than real time, measured independently. The
    # virtual readings lie inside the real ones, so the ratio is at most the factor; a late
    # wake-up stretches both alike, so only the read gaps (µs) pull it below.
    ratio = virtual_s / real_s
    assert 0.5 * factor <= ratio <= factor * (1 + 1e-6), ratio
    with pytest.raises(ValueError):
        ScaledClock(0)


def test_all_clocks_satisfy_the_protocol() -> None:
    for c in (WallClock(), VirtualClock(), ScaledClock(2)):
        assert isinstance(c, Clock)
