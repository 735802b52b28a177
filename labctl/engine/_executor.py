"""The engine: executes the steps of a plan, one after the other, on one rig."""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable

import numpy as np

from drivers.camera import Camera, CameraSettings, Frame
from drivers.errors import NotReferencedError, StageError
from drivers.stage import Stage
from labctl.clock import Clock
from labctl.engine._camera import CameraPolicy
from labctl.engine._halt import Halt
from labctl.engine._interfaces import (
    Calibration,
    EngineOptions,
    FloatArray,
    Recorder,
    Rejoin,
    Reporter,
    RunOutcome,
    ThetaMeter,
)
from labctl.engine._record import RecordPipeline
from labctl.engine._stage import StagePolicy
from labctl.plan import Plan, PlannedStep, RigTiming, plan_steps
from labctl.protocol import LoadedProtocol
from labctl.steps import (
    Finish,
    MakeReady,
    Move,
    Record,
    Sediment,
    Step,
    Stir,
    Tilt,
    Zero,
    build_steps,
)


class Engine:
    """Runs the steps of one protocol on one rig.

    ``plan`` holds the steps and the durations announced for them (by default the
    protocol's steps timed on the stage's kinematics alone); each step ends with an event
    ``done in X s (planned Y s)``. ``truth`` (simulated rigs) gives the world's true θ
    (degrees) when a frame was taken, stored beside the estimate when the frame itself does
    not carry it.
    """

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
        plan: Plan | None = None,
        rejoin: Rejoin | None = None,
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
        self.planned: tuple[PlannedStep, ...] = (
            plan.steps
            if plan is not None
            else plan_steps(build_steps(self.p), RigTiming(stage.motion, 0.0, 0.0))
        )
        self.rejoin = rejoin
        """Set when the run continues an interrupted one: taken up first, see :class:`Rejoin`."""
        self.step_name = "start"
        self.avalanche = 0
        self._t0_clock = clock.now_s()
        self._t0_utc = wall_start_utc or dt.datetime.now(dt.UTC)
        self.halt_control = Halt(stage, clock, reporter.note)
        self.stage_policy = StagePolicy(stage, clock, self.halt_control, self._event, self.options)
        self.camera_policy = CameraPolicy(
            camera, clock, self.halt_control, self._event, self.options
        )
        self.record_pipeline = RecordPipeline(
            camera=self.camera_policy,
            stage=self.stage_policy,
            halt=self.halt_control,
            meter=meter,
            recorder=recorder,
            reporter=reporter,
            options=self.options,
            event=self._event,
            truth=truth,
        )
        self._origin_deg = 0.0
        self._calibration: Calibration | None = None
        self._tilt_end_s = math.nan

    # -- what the runner and the signal handler use ------------------------------------------
    @property
    def frames_recorded(self) -> int:
        """Frames acknowledged by the run file."""
        return self.record_pipeline.frames_recorded

    @property
    def frames_captured(self) -> int:
        """Frames the camera delivered during the records."""
        return self.record_pipeline.frames_captured

    @property
    def stop_error(self) -> str:
        """Why the last stage stop failed ("" once a stop went out)."""
        return self.halt_control.stop_error

    @property
    def stop_sent(self) -> bool:
        """True once the stage stop was requested."""
        return self.halt_control.stop_sent

    def interrupt(self, signal_name: str) -> bool:
        """Ask the run to stop; see :meth:`Halt.interrupt <labctl.engine._halt.Halt>`."""
        return self.halt_control.interrupt(signal_name)

    def request_halt(self) -> None:
        """Send the stage stop from a helper thread; returns at once (the signal path)."""
        self.halt_control.request()

    def halt(self) -> None:
        """Send the stage stop and return once it went out (from any thread)."""
        self.halt_control.halt()

    def wait_halted(self, timeout_s: float | None = None) -> bool:
        """Wait (real seconds) for a stop sent by :meth:`request_halt`; True once it went out."""
        return self.halt_control.wait(timeout_s)

    def utc_now(self) -> dt.datetime:
        """Wall time on the run's clock: start UTC + elapsed clock time."""
        return self._t0_utc + dt.timedelta(seconds=self.clock.now_s() - self._t0_clock)

    # -- the steps ---------------------------------------------------------------------------
    def run(self) -> RunOutcome:
        """Execute every planned step; exceptions propagate after the stage was halted."""
        try:
            if self.rejoin is not None:
                self._rejoin(self.rejoin)
            for planned in self.planned:
                self._execute(planned)
        except BaseException:
            self.halt_control.halt()
            raise
        return RunOutcome("completed", "protocol completed", "finish", self.frames_recorded)

    def _execute(self, planned: PlannedStep) -> None:
        step = planned.step
        self.halt_control.checkpoint()
        self.step_name = step.name
        self.avalanche = step.avalanche or 0
        self.reporter.step(step.avalanche, step.name, planned.duration_s, planned.detail)
        started_s = self.clock.now_s()
        self._run_step(step)
        self.camera_policy.report_keep_awake()
        self._event(
            f"done in {self.clock.now_s() - started_s:.3f} s (planned {planned.duration_s:.3f} s)"
        )

    def _run_step(self, step: Step) -> None:
        match step:
            case MakeReady():
                self._make_ready()
            case Stir():
                self._stir(step)
            case Sediment():
                self._sediment(step)
            case Zero():
                self._zero()
            case Tilt():
                self._tilt(step)
            case Record():
                self.record_pipeline.run(step, self._tilt_end_s)
            case Finish():
                self._move(step.move)
                self._event("stage at 0 deg")

    def _event(self, message: str) -> None:
        self.recorder.event(self.clock.now_s(), self.step_name, message)

    def _announce(self, message: str) -> None:
        """Tell the operator and the run file before the stage turns by itself; a stop
        asked for meanwhile ends the run here, before the reference move goes out."""
        self.reporter.note(message)
        self._event(message)
        self.halt_control.checkpoint()

    def _camera_settings(self) -> CameraSettings:
        cam = self.p.camera
        return CameraSettings(
            iso=cam.iso,
            shutter_s=cam.shutter_s,
            f_number=cam.f_number,
            image_quality=cam.image_quality,
        )

    def _rejoin(self, r: Rejoin) -> None:
        """Take an interrupted run up again: read the stage, move and reference nothing."""
        self.step_name = "resume"
        self.avalanche = r.avalanche
        self.reporter.step(r.avalanche, "resume", 0.0, "no reference move, no motion")
        self.stage.connect()  # only reads
        if not (self.stage.servo_on() and self.stage.is_referenced()):
            raise NotReferencedError(
                "the stage is not in closed loop and referenced; resuming would need a "
                "reference move, which would turn the sample"
            )
        position = self.stage_policy.position_deg()
        if abs(position - r.position_deg) > r.tolerance_deg:
            raise StageError(
                f"the stage is at {position:.4f} deg, the run file left it at "
                f"{r.position_deg:.4f} deg (more than {r.tolerance_deg:g} deg apart)"
            )
        self.halt_control.checkpoint()
        self.camera_policy.connect(self._camera_settings())
        self._origin_deg = r.origin_deg
        self.stage_policy.last_deg = position
        self._calibration = r.calibration
        self._tilt_end_s = r.tilt_end_s
        self._t0_utc, self._t0_clock = r.tilt_end_utc, r.tilt_end_s
        self._event(
            f"{r.message}; the stage stands at {position:.4f} deg as the run file left it: "
            "no reference move, no motion"
        )

    def _make_ready(self) -> None:
        self.stage.connect()
        self.stage_policy.make_ready(self._announce)
        self.halt_control.checkpoint()
        self.camera_policy.connect(self._camera_settings())
        self._origin_deg = self.stage_policy.position_deg()
        self.stage_policy.last_deg = self._origin_deg
        self._event("stage referenced, camera configured")

    def _target_deg(self, move: Move) -> float:
        return move.target_deg if move.absolute else self._origin_deg + move.target_deg

    def _move(self, move: Move) -> list[tuple[float, float]]:
        return self.stage_policy.move(self._target_deg(move), move.speed_deg_s)

    def _stir(self, step: Stir) -> None:
        """The stir's moves; the first (back to the flat orientation) only when needed."""
        first, *rest = step.moves
        if abs(self.stage_policy.position_deg() - self._target_deg(first)) > 1e-6:
            self._move(first)
        for move in rest:
            self._move(move)

    def _sediment(self, step: Sediment) -> None:
        t_start = self.clock.now_s()
        t_end = t_start + step.duration_s
        formed_at: float | None = None
        watch = step.watch_interval_s
        next_watch = t_start + watch if watch is not None else math.inf
        while (now := self.clock.now_s()) < t_end:
            self.reporter.progress((now - t_start) / step.duration_s, f"{now - t_start:.0f} s")
            if watch is not None and now >= next_watch:
                next_watch += watch
                if formed_at is None and self._pile_formed():
                    formed_at = now - t_start
                    self.reporter.note(f"pile formed after {formed_at:.0f} s")
                    self._event(f"pile formed after {formed_at:.1f} s")
            self.camera_policy.idle_until(min(t_end, next_watch), self.options.sediment_tick_s)
        self.reporter.progress(1.0, f"{step.duration_s:.0f} s")
        if watch is not None and formed_at is None:
            self._event("pile not seen formed while waiting")

    def _pile_formed(self) -> bool:
        """True once every drum of the protocol shows a settled pile (interface at rest)."""
        frame = self.camera_policy.capture_with_retries("watch frame")
        return self.meter.count_piles(frame) >= self.meter.n_drums

    def _zero(self) -> None:
        frame = self.camera_policy.capture_with_retries("zero frame")
        stage_deg = self.stage_policy.position_deg()
        calibration = self.meter.calibrate(frame, stage_deg)
        self.halt_control.checkpoint()
        self._calibration = calibration
        self.reporter.note(
            f"{calibration.drums_found} drums found, "
            f"roll {float(np.nanmedian(calibration.roll_deg)):+.3f} deg"
        )

    def _tilt(self, step: Tilt) -> None:
        if self._calibration is None:
            raise RuntimeError("a tilt step needs the zero frame of its avalanche first")
        samples = self._move(step.move)
        self._tilt_end_s = self.clock.now_s()
        self.recorder.begin_avalanche(step.theta_start_deg, self.utc_now(), self._calibration)
        for t, pos in samples:  # the tilt itself, at t <= 0
            self.recorder.log_stage(t - self._tilt_end_s, pos)
        self._event(f"on target at {step.theta_start_deg:+g} deg; t = 0")
