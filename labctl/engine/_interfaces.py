"""What the engine exchanges with the rest of labctl: θ readings, the zero frame's
calibration, the θ meter, the run file and the operator's screen, the engine's knobs and
how a run ended."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.camera import Frame
from drivers.errors import (
    MotionError,
    NotReferencedError,
    ServoOffError,
    SoftLimitError,
    SpeedLimitError,
    StageError,
)
from labctl.quality import Quality

FloatArray = NDArray[np.float64]

STAGE_REFUSALS: tuple[type[StageError], ...] = (
    SoftLimitError,
    SpeedLimitError,
    NotReferencedError,
    ServoOffError,
    MotionError,
)
"""Stage errors that no retry can cure: the command was refused, or the axis lost its
closed loop. They end the run."""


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
    keep_awake_s: float = 60.0
    """Longest the camera stays idle in a wait, clock s: then a cheap read keeps its session
    awake (the lab's ``camera.keep_awake_s``)."""


@dataclass
class RunOutcome:
    """How the run ended."""

    status: str
    reason: str
    step: str
    frames: int
    """Frames recorded (acknowledged by the run file)."""


@dataclass(frozen=True)
class Rejoin:
    """Where an interrupted run is taken up again (``labctl resume``): the engine moves
    nothing and references nothing; it checks that the stage stands, in closed loop and
    referenced, within ``tolerance_deg`` of ``position_deg``, configures the camera, and
    goes on with its planned steps as if it had never stopped."""

    avalanche: int
    """The avalanche the run was in (its record continues when ``tilt_end_s`` is set)."""
    origin_deg: float
    """The original run's origin: the stage angle read when its axis was made ready, deg."""
    position_deg: float
    """Where the run file left the stage, degrees."""
    tilt_end_s: float
    """Clock time of the avalanche's t = 0 on this rig's clock."""
    tilt_end_utc: dt.datetime
    """The same moment in UTC (the run's times go on from it)."""
    calibration: Calibration | None
    message: str
    """What the run file's events say about the gap."""
    tolerance_deg: float = 0.01
