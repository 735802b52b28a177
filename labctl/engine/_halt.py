"""The stage stop and the operator's interrupt, served so that no device exchange is cut.

An interrupt (SIGINT/SIGTERM, :meth:`Halt.interrupt`) is served in two halves: a helper
thread sends the stage stop at once, as soon as the link is free (a motion command and the
stop are serialised by :attr:`Halt.motion_lock`), and the main thread raises
:class:`~labctl.engine.Interrupted` at its next safe point (:meth:`Halt.checkpoint`: a wait
on the clock, a poll of the stage, the top of the capture loop). After the stop has been
requested the engine starts no further motion.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable

from drivers.errors import DeviceError, StageConnectionError
from drivers.stage import Stage
from labctl.clock import Clock
from labctl.engine._interfaces import Interrupted


class Halt:
    """The stop of ``stage`` (from any thread) and the pending interrupt.

    ``note`` tells the operator when a stop failed. A stop that failed because the link
    dropped is sent again after a reconnect (a connect only reads).
    """

    def __init__(self, stage: Stage, clock: Clock, note: Callable[[str], None]) -> None:
        self.stage = stage
        self.clock = clock
        self._note = note
        self.stop_error = ""
        """Why the last stage stop failed ("" once a stop went out)."""
        self.motion_lock = threading.Lock()
        """Held while a motion command goes out and while the stop goes out, so that no
        move can be commanded after the stop."""
        self._stop_sent = threading.Event()
        self._stop_ok = False
        self._thread: threading.Thread | None = None
        self._interrupt: str | None = None
        self._in_safe_wait = False

    # -- the interrupt --------------------------------------------------------------------
    def interrupt(self, signal_name: str) -> bool:
        """Ask the run to stop (the signal handler calls this in the main thread).

        Returns True when the main thread is at a safe point now (waiting on the clock), in
        which case the caller raises :class:`Interrupted` itself.
        """
        if self._interrupt is None:
            self._interrupt = signal_name
        self.request()
        return self._in_safe_wait

    def checkpoint(self) -> None:
        """Raise a pending interrupt (a safe point: no device exchange is under way)."""
        if self._interrupt is not None:
            raise Interrupted(self._interrupt)

    def sleep_until(self, t_target_s: float, tick_s: float = math.inf) -> None:
        """Wait on the clock until ``t_target_s`` in chunks of at most ``tick_s``; an
        interrupt is raised here at once."""
        while True:
            self.checkpoint()
            remaining = t_target_s - self.clock.now_s()
            if remaining <= 0:
                return
            self._in_safe_wait = True
            try:
                self.checkpoint()  # an interrupt that came just before the flag was set
                self.clock.sleep_s(min(remaining, tick_s))
            finally:
                self._in_safe_wait = False

    # -- the stop -------------------------------------------------------------------------
    def request(self) -> None:
        """Send the stage stop from a helper thread; returns at once (the signal path)."""
        self._stop_sent.set()
        if self._thread is None:
            thread = threading.Thread(target=self.halt, name="labctl-halt", daemon=True)
            self._thread = thread
            thread.start()

    def halt(self) -> None:
        """Send the stage stop and return once it went out (from any thread).

        If it fails, the reason is kept in :attr:`stop_error` and the next call tries again.
        """
        self._stop_sent.set()
        with self.motion_lock:
            if self._stop_ok:
                return
            try:
                try:
                    self.stage.stop()
                except StageConnectionError:
                    with contextlib.suppress(DeviceError):
                        self.stage.close()
                    self.stage.connect()
                    self.stage.stop()
            except DeviceError as exc:
                self.stop_error = f"{type(exc).__name__}: {exc}"
                self._note(f"stage stop failed: {exc}")
                return
            self._stop_ok = True
            self.stop_error = ""

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait (real seconds) for a stop sent by :meth:`request`; True once a stop went out."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
        return self._stop_ok

    @property
    def stop_sent(self) -> bool:
        """True once the stage stop was requested."""
        return self._stop_sent.is_set()
