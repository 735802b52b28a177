"""Clocks: every wait in labctl goes through one of these, so time can be injected.

* :class:`WallClock` — real monotonic time; what the rig uses.
* :class:`VirtualClock` — ``sleep_s`` advances time at once: a simulated 48 h run takes seconds.
* :class:`ScaledClock` — real time multiplied by a factor, for wire-level simulation where an
  emulator in another thread or process must see time pass at the same rate as the run.

All times are seconds. ``now_s`` is monotonic and starts near 0 for the virtual and scaled
clocks; only differences between readings of one clock are meaningful.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """What the engine, drivers and simulators need from time."""

    def now_s(self) -> float:
        """Monotonic time in seconds."""
        ...

    def sleep_s(self, duration_s: float) -> None:
        """Wait ``duration_s`` seconds of this clock's time (no-op for ``<= 0``)."""
        ...


class WallClock:
    """Real time: ``time.monotonic`` and ``time.sleep``."""

    def now_s(self) -> float:
        return time.monotonic()

    def sleep_s(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)


class VirtualClock:
    """Simulated time that jumps forward when slept.

    Thread-safe: several threads may read it and sleep on it; each ``sleep_s`` advances the
    shared time by its duration. ``advance_s`` lets a test move time without a sleeper.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now_s(self) -> float:
        with self._lock:
            return self._t

    def sleep_s(self, duration_s: float) -> None:
        if duration_s > 0:
            self.advance_s(duration_s)

    def advance_s(self, duration_s: float) -> None:
        """Move time forward by ``duration_s`` seconds (negative values are refused)."""
        if duration_s < 0:
            raise ValueError(f"time cannot go backwards (advance by {duration_s} s)")
        with self._lock:
            self._t += duration_s


class ScaledClock:
    """Real time running ``factor`` times faster: ``now_s = factor * (monotonic - t0)``.

    ``sleep_s(d)`` sleeps ``d / factor`` real seconds. With ``factor=100`` a 48 h run takes
    about 29 real minutes; the world and the emulator share one instance so they agree.
    """

    def __init__(self, factor: float, start_s: float = 0.0) -> None:
        if not factor > 0:
            raise ValueError(f"time scale factor must be > 0, got {factor}")
        self.factor = float(factor)
        self._t0 = time.monotonic()
        self._start_s = float(start_s)

    def now_s(self) -> float:
        return self._start_s + (time.monotonic() - self._t0) * self.factor

    def sleep_s(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s / self.factor)

    def advance_s(self, duration_s: float) -> None:
        """Jump forward by ``duration_s`` clock seconds (a simulated rig rebuilt to continue
        an interrupted run); negative values are refused."""
        if duration_s < 0:
            raise ValueError(f"time cannot go backwards (advance by {duration_s} s)")
        self._start_s += duration_s
