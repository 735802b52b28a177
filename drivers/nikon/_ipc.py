"""The parent's end of a worker process: start it, send one request, wait for the reply
with a watchdog, kill or stop it; and camera detection in a short-lived worker."""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
from collections.abc import Callable, Mapping
from multiprocessing.connection import wait
from multiprocessing.context import SpawnContext, SpawnProcess
from typing import Any

from drivers.errors import (
    CameraError,
)
from drivers.nikon._errors import CameraWatchdogError, CameraWorkerDiedError, camera_error
from drivers.nikon._worker import Reply, WorkerSession, worker_main


class WorkerHungError(Exception):
    """The worker did not answer within the watchdog time."""


class WorkerGoneError(Exception):
    """The worker's pipe closed or its process ended during a call."""


def describe_exit(exitcode: int | None) -> str:
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


class Worker:
    """One worker process (``spawn`` start method) and the parent's end of its pipe.

    ``environment`` is applied in the worker before gphoto2 is imported; the worker serves
    requests with a ``session_type`` session. :class:`~drivers.nikon.NikonCamera` makes its
    workers through a :data:`WorkerFactory`, by default this class with the production
    :class:`WorkerSession`.
    """

    def __init__(
        self, environment: Mapping[str, str], session_type: type[WorkerSession] = WorkerSession
    ) -> None:
        ctx: SpawnContext = multiprocessing.get_context("spawn")
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        self.process: SpawnProcess = ctx.Process(
            target=worker_main,
            args=(child_conn, dict(environment), session_type),
            name="labctl-gphoto2",
            daemon=True,
        )
        self.process.start()
        child_conn.close()
        self.conn = parent_conn
        self.pid = self.process.pid

    def exit_description(self) -> str:
        self.process.join(1.0)
        return describe_exit(self.process.exitcode)

    def call(self, op: str, timeout_s: float, kwargs: Mapping[str, Any]) -> Reply:
        """Send one request and wait ``timeout_s`` real seconds for its reply."""
        try:
            self.conn.send((op, dict(kwargs)))
        except OSError as exc:
            raise WorkerGoneError from exc
        ready = wait([self.conn, self.process.sentinel], timeout=timeout_s)
        if self.conn in ready:
            try:
                reply: Reply = self.conn.recv()
            except (EOFError, OSError) as exc:
                raise WorkerGoneError from exc
            return reply
        if ready:
            raise WorkerGoneError
        raise WorkerHungError

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self._finish()

    def stop(self, timeout_s: float) -> None:
        """Ask the worker to end its session and exit; kill it if it does not."""
        if self.process.is_alive():
            with contextlib.suppress(WorkerHungError, WorkerGoneError):
                self.call("quit", timeout_s, {})
            self.process.join(timeout_s)
            if self.process.is_alive():
                self.process.kill()
        self._finish()

    def _finish(self) -> None:
        self.process.join(5.0)
        self.conn.close()
        if self.process.exitcode is not None:
            self.process.close()


WorkerFactory = Callable[[Mapping[str, str]], Worker]
"""Makes one worker process from the environment to apply in it (:class:`Worker` by default)."""


def detect_cameras(
    environment: Mapping[str, str] | None = None, timeout_s: float = 30.0
) -> list[tuple[str, str]]:
    """``(model, port)`` of every camera libgphoto2 detects, asked in a short-lived worker.

    ``environment`` is applied in the worker before gphoto2 is imported (the virtual camera
    feeder provides one). Raises :class:`CameraTimeoutError` if detection hangs longer than
    ``timeout_s`` real seconds.
    """
    worker = Worker(environment or {})
    try:
        reply = worker.call("autodetect", timeout_s, {})
    except WorkerHungError:
        worker.kill()
        raise CameraWatchdogError(
            f"camera detection did not finish within {timeout_s:g} s"
        ) from None
    except WorkerGoneError:
        description = worker.exit_description()
        worker.kill()
        raise CameraWorkerDiedError(f"camera detection crashed ({description})") from None
    worker.stop(5.0)
    if reply[0] == "ok":
        return [(str(name), str(port)) for name, port in reply[1]]
    if reply[0] == "gperr":
        raise camera_error(int(reply[1]), str(reply[2]), context="open")
    raise CameraError(f"camera detection failed: {reply[1]}")
