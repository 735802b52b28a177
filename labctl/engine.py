"""The protocol engine: connect → (stir → sediment → zero → tilt → record)… → finish.

The engine runs on any :class:`~drivers.stage.Stage`, :class:`~drivers.camera.Camera` and
:class:`~labctl.clock.Clock`. It owns the sequence and the schedule; the θ estimation and
the run file are reached through two small interfaces (:class:`ThetaMeter`,
:class:`Recorder`) so that the engine is tested on its own.

Captures keep to the schedule even if estimation is slower: the main thread captures at
the scheduled times and hands each frame to a worker thread that estimates θ and writes
the record (a frame counts as recorded only once it and its θ are on disk). The queue
between them is bounded; estimation may lag, it never blocks the camera unless the lag
exceeds the queue (then the lag is logged as an event).

Any exception, and an interrupt, halts the stage first, then closes the run file with the
status and the step named. An interrupt (SIGINT/SIGTERM, see :meth:`Engine.interrupt`) is
served in two halves so that no exchange with a device is ever cut in the middle (which
would leave the C-867's serial link out of step just when the stop must go out): a helper
thread sends the stage stop at once, as soon as the link is free, and the main thread
raises :class:`Interrupted` at its next safe point (a wait on the clock, a poll of the
stage, the top of the capture loop). After the stop has been requested the engine starts
no further motion.

Device faults are absorbed where the run can go on: a stage operation that fails on the
link (no reply, a garbled reply, a dropped link) is retried after an event, reconnecting
a dropped link; an on-target flag that never comes is checked against the position; a
capture that fails leaves a gap (an event) and a camera that went away is reconnected
before the next capture. Refusals (soft limits, speed, servo, reference) and motion
errors end the run.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import math
import queue
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from drivers.camera import Camera, CameraSettings, Frame
from drivers.errors import (
    CameraDisconnectedError,
    CameraError,
    DeviceError,
    MotionError,
    NotReferencedError,
    ServoOffError,
    SoftLimitError,
    SpeedLimitError,
    StageConnectionError,
    StageError,
    StageTimeoutError,
)
from drivers.stage import Stage
from labctl.clock import Clock
from labctl.protocol import LoadedProtocol, capture_times_s
from labctl.quality import Quality

ON_TARGET_TOLERANCE_DEG = 0.01
"""How far from its target an axis at rest may stand, degrees, for a move to be accepted
when the controller's on-target flag never came (a stuck ``ONT?``)."""

STAGE_REFUSALS: tuple[type[StageError], ...] = (
    SoftLimitError,
    SpeedLimitError,
    NotReferencedError,
    ServoOffError,
    MotionError,
)
"""Stage errors that no retry can cure: the command was refused, or the axis lost its
closed loop. They end the run."""

T = TypeVar("T")

FloatArray = NDArray[np.float64]


class Interrupted(BaseException):
    """The operator (SIGINT) or the system (SIGTERM) asked the run to stop."""

    def __init__(self, signal_name: str) -> None:
        super().__init__(signal_name)
        self.signal_name = signal_name


@dataclass(frozen=True)
class DrumReading:
    """θ of every drum in one frame (arrays of length n_drums), degrees."""

    theta_deg: FloatArray
    sigma_deg: FloatArray
    quality: tuple[Quality, ...]


@dataclass(frozen=True)
class Calibration:
    """What the zero frame taught: drum geometry and camera roll, for the run file."""

    centers_px: FloatArray
    radii_px: FloatArray
    roll_deg: FloatArray
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def drums_found(self) -> int:
        """Drums with a detected position (rows of NaN are drums not found)."""
        return int(np.sum(np.isfinite(self.radii_px)))


class ThetaMeter(Protocol):
    """θ estimation as the engine needs it."""

    n_drums: int

    def calibrate(self, frame: Frame, stage_angle_deg: float) -> Calibration:
        """Detect the drums on the flat-pile frame and learn the camera roll."""
        ...

    def measure(self, frame: Frame, stage_angle_deg: float) -> DrumReading:
        """θ of every calibrated drum in ``frame``."""
        ...

    def count_piles(self, frame: Frame) -> int:
        """How many drums show a settled pile in ``frame`` (no state is changed)."""
        ...


class Recorder(Protocol):
    """The run file as the engine needs it."""

    def begin_avalanche(
        self,
        theta_start_deg: float,
        start_time_utc: dt.datetime,
        calibration: Calibration,
    ) -> None: ...

    def record(
        self,
        *,
        time_s: float,
        frame: Frame,
        reading: DrumReading,
        stage_deg: float,
        theta_true_deg: FloatArray | None,
    ) -> None:
        """Write one frame and its θ; return only once both are on disk."""
        ...

    def log_stage(self, time_s: float, position_deg: float) -> None: ...

    def event(self, time_s: float, step: str, message: str) -> None: ...

    def end_avalanche(self) -> None: ...


class Reporter(Protocol):
    """Where the engine tells the operator what is happening."""

    def step(self, avalanche: int | None, name: str, duration_s: float, detail: str) -> None: ...

    def progress(self, fraction: float, text: str) -> None: ...

    def live(
        self, time_s: float, reading: DrumReading, frames_done: int, frames_total: int
    ) -> None: ...

    def note(self, text: str) -> None: ...


@dataclass
class EngineOptions:
    """Knobs of the engine that are not part of a protocol."""

    queue_size: int = 32
    max_consecutive_capture_failures: int = 5
    sediment_tick_s: float = 1.0
    """Progress granularity of the sediment wait, s (waits are chunked, so an interrupt is
    served within one tick even on a clock whose sleep cannot be interrupted)."""
    stir_alternate: bool = True
    """Alternate the stir direction between avalanches so positions stay bounded."""
    stage_retries: int = 2
    """Link failures (no reply, garbled reply, dropped link) absorbed per stage operation;
    each costs an event, a dropped link also a reconnect."""
    max_consecutive_stage_failures: int = 5
    """Stage readings in a row that may fail during the record (the frame is kept, its
    stage angle recorded as NaN) before the run fails."""
    camera_reconnect_timeout_s: float = 300.0
    """How long a camera that went away may stay away (clock seconds; also at least
    ``max_consecutive_capture_failures`` reconnect attempts) before the run fails."""
    capture_retry_wait_s: float = 1.0
    """Clock seconds between attempts at a frame outside the record schedule (zero, watch)."""


@dataclass
class RunOutcome:
    """How the run ended."""

    status: str
    reason: str
    step: str
    frames: int
    """Frames recorded (acknowledged by the run file)."""


class Engine:
    """Runs one protocol on one rig."""

    def __init__(
        self,
        loaded: LoadedProtocol,
        stage: Stage,
        camera: Camera,
        clock: Clock,
        meter: ThetaMeter,
        recorder: Recorder,
        reporter: Reporter,
        options: EngineOptions | None = None,
        wall_start_utc: dt.datetime | None = None,
        truth: Callable[[Frame], FloatArray | None] | None = None,
    ) -> None:
        self.loaded = loaded
        self.p = loaded.protocol
        self.stage = stage
        self.camera = camera
        self.clock = clock
        self.meter = meter
        self.recorder = recorder
        self.reporter = reporter
        self.options = options or EngineOptions()
        self.truth = truth
        """For simulated rigs: the world's true θ (degrees) when ``frame`` was taken, stored
        beside the estimate when the frame itself does not carry it."""
        self.step_name = "start"
        self.avalanche = 0
        self.frames_recorded = 0
        self.frames_captured = 0
        """Frames the camera delivered during the records (each is handed to the writer)."""
        self.stop_error = ""
        """Why the last stage stop failed ("" once a stop went out)."""
        self._t0_clock = clock.now_s()
        self._t0_utc = wall_start_utc or dt.datetime.now(dt.UTC)
        self._stop_sent = threading.Event()
        self._stop_ok = False
        self._motion_lock = threading.Lock()
        """Held while a motion command goes out and while the stop goes out, so that no
        move can be commanded after the stop."""
        self._halt_thread: threading.Thread | None = None
        self._interrupt: str | None = None
        self._in_safe_wait = False
        self._worker_error: BaseException | None = None
        self._early_stop = threading.Event()
        self._base_deg = 0.0
        self._last_stage_deg = 0.0
        self._stir_sign = 1.0
        self._settings = CameraSettings()
        self._camera_lost = False
        self._camera_lost_at_s = 0.0
        self._stage_failures = 0

    # -- time helpers ----------------------------------------------------------------------
    def utc_now(self) -> dt.datetime:
        """Wall time on the run's clock: start UTC + elapsed clock time."""
        return self._t0_utc + dt.timedelta(seconds=self.clock.now_s() - self._t0_clock)

    def _sleep_until(self, t_target_s: float, tick_s: float = math.inf) -> None:
        """Wait on the clock until ``t_target_s``; an interrupt is raised here at once."""
        while True:
            self._checkpoint()
            remaining = t_target_s - self.clock.now_s()
            if remaining <= 0:
                return
            self._in_safe_wait = True
            try:
                self._checkpoint()  # an interrupt that came just before the flag was set
                self.clock.sleep_s(min(remaining, tick_s))
            finally:
                self._in_safe_wait = False

    def _begin_step(self, name: str, duration_s: float, detail: str) -> None:
        self._checkpoint()
        self.step_name = name
        self.reporter.step(self.avalanche or None, name, duration_s, detail)

    def _event(self, message: str) -> None:
        self.recorder.event(self.clock.now_s(), self.step_name, message)

    def _announce(self, message: str) -> None:
        """Tell the operator and the run file (before the stage turns by itself)."""
        self.reporter.note(message)
        self._event(message)

    # -- interrupts and the stop -------------------------------------------------------------
    def interrupt(self, signal_name: str) -> bool:
        """Ask the run to stop (the signal handler calls this in the main thread).

        The stage stop goes out at once from a helper thread, as soon as the stage link is
        free; the main thread raises :class:`Interrupted` at its next safe point. Returns
        True when the main thread is at a safe point now (waiting on the clock), in which
        case the caller raises :class:`Interrupted` itself.
        """
        if self._interrupt is None:
            self._interrupt = signal_name
        self.request_halt()
        return self._in_safe_wait

    def _checkpoint(self) -> None:
        """Raise a pending interrupt (a safe point: no device exchange is under way)."""
        if self._interrupt is not None:
            raise Interrupted(self._interrupt)

    def request_halt(self) -> None:
        """Send the stage stop from a helper thread; returns at once (the signal path)."""
        self._stop_sent.set()
        if self._halt_thread is None:
            thread = threading.Thread(target=self.halt, name="labctl-halt", daemon=True)
            self._halt_thread = thread
            thread.start()

    def halt(self) -> None:
        """Send the stage stop and return once it went out (from any thread).

        From the first call on, the engine commands no further motion. A stop that failed
        because the link dropped is sent again after a reconnect (a connect only reads); if
        that fails too, the reason is kept in :attr:`stop_error` and the next call tries
        again.
        """
        self._stop_sent.set()
        with self._motion_lock:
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
                self.reporter.note(f"stage stop failed: {exc}")
                return
            self._stop_ok = True
            self.stop_error = ""

    def wait_halted(self, timeout_s: float | None = None) -> bool:
        """Wait (real seconds) for a stop sent by :meth:`request_halt`; True once a stop
        went out."""
        thread = self._halt_thread
        if thread is not None:
            thread.join(timeout_s)
        return self._stop_ok

    @property
    def stop_sent(self) -> bool:
        """True once the stage stop was requested."""
        return self._stop_sent.is_set()

    # -- the sequence ------------------------------------------------------------------------
    def run(self) -> RunOutcome:
        """Run the whole protocol; exceptions propagate after the stage was halted."""
        try:
            self._connect()
            for i, theta in enumerate(self.p.tilt.angles_deg, start=1):
                self.avalanche = i
                self._early_stop.clear()
                self._stir()
                self._sediment()
                calibration = self._zero()
                self._tilt(theta, calibration)
                self._record()
            self.avalanche = 0
            self._finish()
        except BaseException:
            self.halt()
            raise
        return RunOutcome("completed", "protocol completed", "finish", self.frames_recorded)

    def _connect(self) -> None:
        self._begin_step("connect", 0.0, "stage: servo on, reference; camera: configure")
        self.stage.connect()
        ready = self.stage.make_ready(notify=self._announce)
        self._event(f"stage ready: {ready.describe()}")
        self._checkpoint()
        self.camera.connect()
        cam = self.p.camera
        self._settings = CameraSettings(
            iso=cam.iso,
            shutter_s=cam.shutter_s,
            f_number=cam.f_number,
            image_quality=cam.image_quality,
        )
        self.camera.configure(self._settings)
        self._base_deg = self._stage_op("position read", self.stage.position_deg)
        self._last_stage_deg = self._base_deg
        self._event("stage referenced, camera configured")

    # -- the stage -----------------------------------------------------------------------------
    def _stage_op(self, what: str, op: Callable[[], T]) -> T:
        """One stage operation, with up to ``stage_retries`` link failures absorbed.

        A refusal or a motion error propagates at once; a dropped link is reconnected
        before the retry. Every failure absorbed is an event in the run file.
        """
        attempt = 0
        while True:
            try:
                return op()
            except STAGE_REFUSALS:
                raise
            except StageError as exc:
                attempt += 1
                if attempt > self.options.stage_retries:
                    raise
                self._event(f"stage {what} failed ({type(exc).__name__}: {exc}); retrying")
                if isinstance(exc, StageConnectionError):
                    self._reconnect_stage()

    def _reconnect_stage(self) -> None:
        """Close and connect again; a connect only reads, so this never references."""
        with contextlib.suppress(DeviceError):
            self.stage.close()
        try:
            self.stage.connect()
        except DeviceError as exc:
            self._event(f"stage reconnect failed: {type(exc).__name__}: {exc}")
            return
        self._event("stage link reconnected")

    def _move(self, target_deg: float, speed_deg_s: float) -> list[tuple[float, float]]:
        """Move and wait; returns the stage samples (clock time, position) around the move."""
        self._checkpoint()
        start_deg = self._stage_op("position read", self.stage.position_deg)
        samples = [(self.clock.now_s(), start_deg)]
        with self._motion_lock:
            if self._stop_sent.is_set():
                self._checkpoint()
                raise StageError("the stage was stopped; no further motion is commanded")
            self._stage_op("move", lambda: self.stage.move_to(target_deg, speed_deg_s))
        self._wait_on_target(target_deg, target_deg - start_deg, speed_deg_s)
        end_deg = self._stage_op("position read", self.stage.position_deg)
        self._last_stage_deg = end_deg
        samples.append((self.clock.now_s(), end_deg))
        self._event(
            f"stage {samples[0][1]:.4f} -> {samples[-1][1]:.4f} deg at {speed_deg_s:g} deg/s "
            f"in {samples[-1][0] - samples[0][0]:.3f} s",
        )
        return samples

    def _wait_on_target(self, target_deg: float, distance_deg: float, speed_deg_s: float) -> None:
        """Poll the on-target flag (interrupts are served between polls); if it never comes,
        accept an axis at rest within :data:`ON_TARGET_TOLERANCE_DEG` of the target."""
        motion = self.stage.motion
        timeout_s = motion.timeout_s(distance_deg, speed_deg_s)

        def done() -> bool:
            self._checkpoint()
            return self._stage_op("on-target query", self.stage.on_target)

        try:
            motion.wait_until(
                done, self.clock, timeout_s, f"the stage on target at {target_deg:g} deg"
            )
        except StageTimeoutError as exc:
            position = self._stage_op("position read", self.stage.position_deg)
            moving = self._stage_op("motion query", self.stage.is_moving)
            if moving or abs(position - target_deg) > ON_TARGET_TOLERANCE_DEG:
                raise
            self._event(
                f"on-target flag not seen ({exc}); the axis is at rest at {position:.4f} deg, "
                f"target {target_deg:.4f} deg: move accepted"
            )

    # -- the steps ---------------------------------------------------------------------------
    def _stir(self) -> None:
        s = self.p.stir
        delta = self._stir_sign * s.turns * 360.0
        self._begin_step("stir", self.stage.motion.move_duration_s(delta, s.speed_deg_s), "")
        # Stir from the flat orientation, so the next pile settles where the last one did.
        start = self._base_deg
        if abs(self._stage_op("position read", self.stage.position_deg) - start) > 1e-6:
            self._move(start, self.stage.limits.default_speed_deg_s)
        self._move(start + delta, s.speed_deg_s)
        self._base_deg = start + delta
        if self.options.stir_alternate:
            self._stir_sign = -self._stir_sign

    def _sediment(self) -> None:
        sed = self.p.sediment
        self._begin_step("sediment", sed.duration_s, "waiting for a flat pile")
        t_start = self.clock.now_s()
        t_end = t_start + sed.duration_s
        formed_at: float | None = None
        next_watch = t_start + sed.watch_interval_s if sed.watch else math.inf
        while (now := self.clock.now_s()) < t_end:
            self.reporter.progress((now - t_start) / sed.duration_s, f"{now - t_start:.0f} s")
            if now >= next_watch:
                next_watch += sed.watch_interval_s
                if formed_at is None and self._pile_formed():
                    formed_at = now - t_start
                    self.reporter.note(f"pile formed after {formed_at:.0f} s")
                    self._event(f"pile formed after {formed_at:.1f} s")
            self._sleep_until(min(t_end, next_watch), self.options.sediment_tick_s)
        self.reporter.progress(1.0, f"{sed.duration_s:.0f} s")
        if sed.watch and formed_at is None:
            self._event("pile not seen formed while waiting")

    def _pile_formed(self) -> bool:
        """True once every drum of the protocol shows a settled pile (interface at rest)."""
        frame = self._capture_with_retries("watch frame")
        return self.meter.count_piles(frame) >= self.meter.n_drums

    def _zero(self) -> Calibration:
        self._begin_step("zero", 0.0, "flat pile: detect drums, calibrate roll")
        frame = self._capture_with_retries("zero frame")
        stage_deg = self._stage_op("position read", self.stage.position_deg)
        calibration = self.meter.calibrate(frame, stage_deg)
        self._checkpoint()
        n = calibration.drums_found
        self.reporter.note(
            f"{n} drums found, roll {float(np.nanmedian(calibration.roll_deg)):+.3f} deg"
        )
        return calibration

    def _tilt(self, theta_deg: float, calibration: Calibration) -> None:
        speed = self.p.tilt.speed_deg_s
        self._begin_step(
            "tilt",
            self.stage.motion.move_duration_s(theta_deg, speed),
            f"to {theta_deg:+g} deg at {speed:g} deg/s",
        )
        samples = self._move(self._base_deg + theta_deg, speed)
        self._tilt_end_s = self.clock.now_s()
        self.recorder.begin_avalanche(theta_deg, self.utc_now(), calibration)
        for t, pos in samples:  # the tilt itself, at t <= 0
            self.recorder.log_stage(t - self._tilt_end_s, pos)
        self._event(f"on target at {theta_deg:+g} deg; t = 0")

    # -- the camera ----------------------------------------------------------------------------
    def _capture(self) -> Frame:
        """One capture; a camera that went away is reconnected (and configured) first."""
        if self._camera_lost:
            self.camera.connect()
            self.camera.configure(self._settings)
            self._camera_lost = False
            self._event("camera reconnected and configured")
        try:
            return self.camera.capture()
        except CameraDisconnectedError:
            if not self._camera_lost:
                self._camera_lost = True
                self._camera_lost_at_s = self.clock.now_s()
            raise

    def _capture_failed(self, what: str, exc: CameraError, failures: int) -> int:
        """Log a failed capture; return the failures in a row, or raise ``exc`` when the
        run cannot go on: too many failures in a row of a connected camera, or a camera
        away for longer than ``camera_reconnect_timeout_s``."""
        code = "" if exc.code is None else f" {exc.code}"
        self._event(f"{what} failed, gap recorded: {type(exc).__name__}{code}: {exc}")
        failures += 1
        o = self.options
        if failures < o.max_consecutive_capture_failures:
            return failures
        if self._camera_lost:
            away_s = self.clock.now_s() - self._camera_lost_at_s
            if away_s < o.camera_reconnect_timeout_s:
                return failures
        raise exc

    def _capture_with_retries(self, what: str) -> Frame:
        """A frame outside the record schedule (zero, watch), tried until it comes (with
        ``capture_retry_wait_s`` between attempts) or the camera is given up."""
        failures = 0
        while True:
            self._checkpoint()
            try:
                return self._capture()
            except CameraError as exc:
                failures = self._capture_failed(f"{what} attempt {failures + 1}", exc, failures)
            self._sleep_until(self.clock.now_s() + self.options.capture_retry_wait_s)

    def _stage_angle_for_frame(self, i: int) -> float:
        """The stage angle at capture ``i`` (degrees), NaN when it could not be read."""
        try:
            position = self._stage_op("position read", self.stage.position_deg)
        except STAGE_REFUSALS:
            raise
        except StageError as exc:
            self._stage_failures += 1
            self._event(f"stage angle at capture {i} not read, recorded as NaN: {exc}")
            if self._stage_failures >= self.options.max_consecutive_stage_failures:
                raise
            return math.nan
        self._stage_failures = 0
        self._last_stage_deg = position
        return position

    # -- the record ----------------------------------------------------------------------------
    def _record(self) -> None:
        r = self.p.record
        times = capture_times_s(r)
        self._begin_step("record", float(times[-1]), f"{times.size} captures, {r.schedule}")
        work: queue.Queue[_WorkItem | None] = queue.Queue(maxsize=self.options.queue_size)
        worker = threading.Thread(
            target=self._record_worker, args=(work, times.size), name="labctl-record", daemon=True
        )
        self._worker_error = None
        worker.start()
        try:
            self._capture_loop(times, work)
        except BaseException as exc:
            self.halt()  # the stage first; then the frames already captured are written
            self._finish_worker(work, worker)
            if self._worker_error is not None and not isinstance(exc, Interrupted):
                raise self._worker_error from exc
            raise
        self._finish_worker(work, worker)
        if self._worker_error is not None:
            raise self._worker_error
        self.recorder.end_avalanche()

    def _capture_loop(self, times: FloatArray, work: queue.Queue[_WorkItem | None]) -> None:
        r = self.p.record
        consecutive_failures = 0
        for i, t_rel in enumerate(times):
            if self._early_stop.is_set():
                self.reporter.note(f"every drum below {r.stop_below_deg:g} deg: stopping")
                self._event(f"early stop after {i} captures")
                break
            if self._worker_error is not None:
                break
            self._sleep_until(self._tilt_end_s + float(t_rel))
            try:
                frame = self._capture()
            except CameraError as exc:
                consecutive_failures = self._capture_failed(
                    f"capture {i}", exc, consecutive_failures
                )
                continue
            consecutive_failures = 0
            self.frames_captured += 1
            stage_error: BaseException | None = None
            try:
                stage_deg = self._stage_angle_for_frame(i)
            except StageError as exc:  # the frame is still written before the run ends
                stage_error, stage_deg = exc, math.nan
            item = _WorkItem(
                frame.time_s - self._tilt_end_s, frame, stage_deg, self._last_stage_deg
            )
            try:
                work.put_nowait(item)
            except queue.Full:
                self._event("estimation lagging: capture waits")
                work.put(item)
            if stage_error is not None:
                raise stage_error

    def _finish_worker(self, work: queue.Queue[_WorkItem | None], worker: threading.Thread) -> None:
        """Let the worker write every frame already queued, then stop it."""
        work.put(None)
        worker.join()

    def _record_worker(self, work: queue.Queue[_WorkItem | None], n: int) -> None:
        stop_below = self.p.record.stop_below_deg
        try:
            while (item := work.get()) is not None:
                frame = item.frame
                reading = self.meter.measure(frame, item.meter_stage_deg)
                truth = frame.metadata.get("theta_true_deg")
                if truth is None and self.truth is not None:
                    truth = self.truth(frame)
                self.recorder.record(
                    time_s=item.t_rel_s,
                    frame=frame,
                    reading=reading,
                    stage_deg=item.stage_deg,
                    theta_true_deg=None if truth is None else np.asarray(truth, dtype=float),
                )
                self.frames_recorded += 1
                self.reporter.live(item.t_rel_s, reading, self.frames_recorded, n)
                if stop_below is not None and _all_below(reading, stop_below):
                    self._early_stop.set()
        except BaseException as exc:  # handed to the main thread
            self._worker_error = exc
            while work.get() is not None:  # drain so the producer never blocks
                pass

    def _finish(self) -> None:
        self._begin_step("finish", 0.0, "stage back to 0 deg")
        self._move(0.0, self.stage.limits.default_speed_deg_s)
        self._event("stage at 0 deg")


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
