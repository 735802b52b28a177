"""Workers that misbehave on request, for the Nikon backend's watchdog, retry and restart tests.

Pass a :class:`WorkerFaults` as ``NikonCamera(worker_factory=...)``; ``faults.inject(...)``
then makes the camera's worker misbehave at the start of its next ``count`` requests ``op``
(``"capture"``, ``"open"``, ``"get_widget"`` …): ``"hang"`` sleeps ``duration_s`` seconds (a
library call that does not return), ``"crash"`` raises SIGSEGV in the worker, ``"exit"`` ends
it abruptly, ``"error"`` answers libgphoto2 result ``code`` (-110 busy, -10, -52 …, which the
virtual camera never produces). The fault is handed to the worker before the camera's next
request reaches it. Production workers (:class:`drivers.nikon.WorkerSession`) serve no such
request: only this module, imported by the tests, can make a worker fail.

This module is imported by name in the worker process (the spawn start method pickles the
session type by reference), so it imports nothing from the test modules.
"""

from __future__ import annotations

import os
import signal
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any, Literal

from drivers.nikon import GP_ERRORS, Worker, WorkerError, WorkerSession

FaultAction = Literal["hang", "crash", "exit", "error"]


class FaultySession(WorkerSession):
    """A worker session that also serves ``"fault"`` requests and applies them."""

    def __init__(self, gp: Any) -> None:
        super().__init__(gp)
        self.faults: dict[str, deque[tuple[str, float, int]]] = {}

    def handlers(self) -> dict[str, Callable[..., Any]]:
        return {**super().handlers(), "fault": self.fault}

    def handle(self, op: str, kwargs: Mapping[str, Any]) -> Any:
        pending = self.faults.get(op)
        if pending:
            self._apply_fault(*pending.popleft())
        return super().handle(op, kwargs)

    def fault(self, target_op: str, action: str, duration_s: float, code: int, count: int) -> None:
        queue = self.faults.setdefault(target_op, deque())
        queue.extend([(action, duration_s, code)] * count)

    def _apply_fault(self, action: str, duration_s: float, code: int) -> None:
        if action == "hang":
            time.sleep(duration_s)
        elif action == "crash":
            os.kill(os.getpid(), signal.SIGSEGV)
        elif action == "exit":
            os._exit(3)
        elif action == "error":
            raise WorkerError(code, f"injected fault: {GP_ERRORS.get(code, ('?',))[0]}")


class _FaultyWorker(Worker):
    def __init__(self, environment: Mapping[str, str], faults: WorkerFaults) -> None:
        super().__init__(environment, FaultySession)
        self._faults = faults

    def call(self, op: str, timeout_s: float, kwargs: Mapping[str, Any]) -> tuple[Any, ...]:
        while self._faults.pending:
            reply = super().call("fault", timeout_s, self._faults.pending.pop(0))
            assert reply == ("ok", None), reply
        return super().call(op, timeout_s, kwargs)


class WorkerFaults:
    """A ``worker_factory`` whose workers take the faults given to :meth:`inject`."""

    def __init__(self) -> None:
        self.pending: list[dict[str, Any]] = []

    def __call__(self, environment: Mapping[str, str]) -> Worker:
        return _FaultyWorker(environment, self)

    def inject(
        self,
        op: str,
        action: FaultAction,
        duration_s: float = 0.0,
        *,
        code: int = -1,
        count: int = 1,
    ) -> None:
        """Make the worker misbehave at the start of its next ``count`` requests ``op``."""
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        self.pending.append(
            {
                "target_op": op,
                "action": action,
                "duration_s": duration_s,
                "code": code,
                "count": count,
            }
        )
