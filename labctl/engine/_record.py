"""The record: captures on schedule in the main thread, θ and the run file in a worker.

Captures keep to the schedule even if estimation is slower: the main thread captures at
the scheduled times (or as soon as the camera is free, when it is late) and hands each
frame to a worker thread that estimates θ and writes the record (a frame counts as recorded
only once it and its θ are on disk). The queue between them is bounded; estimation may
lag, it never blocks the camera unless the lag exceeds the queue; such a lag is logged
twice, when it starts and when the queue is half empty again, with its size (captures that
waited, for how long). On any error the stage is halted first, then every frame already
captured is written before the error propagates.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from drivers.camera import Frame
from drivers.errors import CameraError, StageError
from labctl.engine._camera import CameraPolicy
from labctl.engine._halt import Halt
from labctl.engine._interfaces import (
    DrumReading,
    EngineOptions,
    FloatArray,
    Interrupted,
    Recorder,
    Reporter,
    ThetaMeter,
)
from labctl.engine._stage import StagePolicy
from labctl.quality import Quality
from labctl.steps import Record


@dataclass(frozen=True)
class _WorkItem:
    """A captured frame on its way to estimation and the run file."""

    t_rel_s: float
    """Capture time since the tilt ended, s."""
    frame: Frame
    stage_deg: float
    """Stage angle read at the capture, degrees (NaN if the read failed)."""
    meter_stage_deg: float
    """Stage angle given to the θ meter: the last one read, degrees."""


@dataclass
class _Lag:
    """One stretch of captures that waited for the estimation (logged at its start and end)."""

    first: int
    """The first capture that waited."""
    captures: int = 0
    waited_s: float = 0.0
    """Clock seconds the captures spent waiting, in all."""
    longest_s: float = 0.0

    def waited(self, duration_s: float) -> None:
        self.captures += 1
        self.waited_s += duration_s
        self.longest_s = max(self.longest_s, duration_s)

    def ended(self, next_capture: int) -> str:
        return (
            f"estimation caught up: {self.captures} of captures {self.first} to "
            f"{next_capture - 1} waited, {self.waited_s:.1f} s in all (clock), the longest "
            f"{self.longest_s:.1f} s"
        )


class RecordPipeline:
    """Runs :class:`~labctl.steps.Record` steps: the capture loop and the record worker."""

    def __init__(
        self,
        *,
        camera: CameraPolicy,
        stage: StagePolicy,
        halt: Halt,
        meter: ThetaMeter,
        recorder: Recorder,
        reporter: Reporter,
        options: EngineOptions,
        event: Callable[[str], None],
        truth: Callable[[Frame], FloatArray | None] | None,
    ) -> None:
        self.camera = camera
        self.stage = stage
        self.halt = halt
        self.meter = meter
        self.recorder = recorder
        self.reporter = reporter
        self.options = options
        self._event = event
        self.truth = truth
        self.frames_recorded = 0
        """Frames acknowledged by the run file."""
        self.frames_captured = 0
        """Frames the camera delivered during the records (each is handed to the writer)."""
        self._worker_error: BaseException | None = None
        self._early_stop = threading.Event()

    def run(self, step: Record, tilt_end_s: float) -> None:
        """Capture at ``tilt_end_s + step.times_s`` (clock s) and record every frame."""
        times = step.times_s
        work: queue.Queue[_WorkItem | None] = queue.Queue(maxsize=self.options.queue_size)
        worker = threading.Thread(
            target=self._worker,
            args=(work, len(times), step.stop_below_deg),
            name="labctl-record",
            daemon=True,
        )
        self._worker_error = None
        self._early_stop.clear()
        worker.start()
        try:
            self._capture_loop(step, tilt_end_s, work)
        except BaseException as exc:
            self.halt.halt()  # the stage first; then the frames already captured are written
            self._finish_worker(work, worker)
            if self._worker_error is not None and not isinstance(exc, Interrupted):
                raise self._worker_error from exc
            raise
        self._finish_worker(work, worker)
        if self._worker_error is not None:
            raise self._worker_error
        self.recorder.end_avalanche()

    def _capture_loop(
        self, step: Record, tilt_end_s: float, work: queue.Queue[_WorkItem | None]
    ) -> None:
        consecutive_failures = 0
        lag: _Lag | None = None
        for i, t_rel in enumerate(step.times_s):
            if self._early_stop.is_set():
                self.reporter.note(f"every drum below {step.stop_below_deg:g} deg: stopping")
                self._event(f"early stop after {i} captures")
                break
            if self._worker_error is not None:
                break
            self.camera.idle_until(tilt_end_s + t_rel)
            try:
                frame = self.camera.capture()
            except CameraError as exc:
                consecutive_failures = self.camera.failed(f"capture {i}", exc, consecutive_failures)
                continue
            consecutive_failures = 0
            self.frames_captured += 1
            stage_error: BaseException | None = None
            try:
                stage_deg = self.stage.angle_for_frame(i)
            except StageError as exc:  # the frame is still written before the run ends
                stage_error, stage_deg = exc, math.nan
            item = _WorkItem(frame.time_s - tilt_end_s, frame, stage_deg, self.stage.last_deg)
            try:
                work.put_nowait(item)
                if lag is not None and work.qsize() <= work.maxsize // 2:
                    self._event(lag.ended(i))  # the queue is half empty again: caught up
                    lag = None
            except queue.Full:
                if lag is None:
                    lag = _Lag(first=i)
                    self._event(
                        f"estimation lagging: capture waits (from capture {i}, "
                        f"{work.maxsize} frames queued)"
                    )
                waited_from = self.halt.clock.now_s()
                work.put(item)
                lag.waited(self.halt.clock.now_s() - waited_from)
            if stage_error is not None:
                raise stage_error
        if lag is not None:
            self._event(lag.ended(len(step.times_s)))

    @staticmethod
    def _finish_worker(work: queue.Queue[_WorkItem | None], worker: threading.Thread) -> None:
        """Let the worker write every frame already queued, then stop it."""
        work.put(None)
        worker.join()

    def _worker(
        self, work: queue.Queue[_WorkItem | None], n: int, stop_below_deg: float | None
    ) -> None:
        done = 0
        try:
            while (item := work.get()) is not None:
                frame = item.frame
                reading = self.meter.measure(frame, item.meter_stage_deg)
                truth = self.truth(frame) if self.truth is not None else None
                self.recorder.record(
                    time_s=item.t_rel_s,
                    frame=frame,
                    reading=reading,
                    stage_deg=item.stage_deg,
                    theta_true_deg=None if truth is None else np.asarray(truth, dtype=float),
                )
                self.frames_recorded += 1
                done += 1
                self.reporter.live(item.t_rel_s, reading, done, n)
                if stop_below_deg is not None and _all_below(reading, stop_below_deg):
                    self._early_stop.set()
        except BaseException as exc:  # handed to the main thread
            self._worker_error = exc
            while work.get() is not None:  # drain so the producer never blocks
                pass


def _all_below(reading: DrumReading, limit_deg: float) -> bool:
    ok = [q == Quality.OK for q in reading.quality]
    if not any(ok):
        return False
    th = reading.theta_deg[np.asarray(ok)]
    return bool(np.all(np.abs(th) < limit_deg))


def decade_slopes_deg(times_s: Sequence[float], theta_deg: FloatArray) -> FloatArray:
    """Change of θ per decade of time over the last decade of data, per drum (NaN if short).

    ``theta_deg`` is (n_frames, n_drums). Used for the live table.
    """
    t = np.asarray(times_s, dtype=float)
    out = np.full(theta_deg.shape[1], np.nan)
    if t.size < 3 or t[-1] <= 0:
        return out
    sel = t >= t[-1] / 10.0
    if sel.sum() < 3:
        sel = np.zeros_like(sel)
        sel[-3:] = True
    x = np.log10(np.maximum(t[sel], 1e-9))
    if np.ptp(x) == 0:
        return out
    for j in range(theta_deg.shape[1]):
        y = theta_deg[sel, j]
        good = np.isfinite(y)
        if good.sum() >= 3:
            out[j] = np.polyfit(x[good], y[good], 1)[0]
    return out
