"""The protocol engine: executes the steps of a run on any stage, camera and clock.

The steps (connect → (stir → sediment → zero → tilt → record)… → finish) are data, built
by :mod:`labctl.steps` and timed by :mod:`labctl.plan`; :class:`Engine` executes them one
after the other. The θ estimation and the run file are reached through two small
interfaces (:class:`ThetaMeter`, :class:`Recorder`) so that the engine is tested on its
own. The parts, each a private module:

* ``_executor`` — :class:`Engine`: runs each planned step, announces it with its planned
  duration and logs the duration it took;
* ``_halt`` — the stage stop from any thread and the operator's interrupt, served at safe
  points so that no exchange with a device is cut in the middle;
* ``_stage`` — the stage policy: link failures retried (a dropped link reconnected), moves
  that wait on target, a stuck on-target flag checked against the position;
* ``_camera`` — the camera policy: a failed capture leaves a gap, a camera that went away
  is reconnected and configured before the next capture;
* ``_record`` — the record pipeline: captures on schedule in the main thread, θ and the
  run file in a worker thread behind a bounded queue;
* ``_interfaces`` — what the engine exchanges with the rest of labctl.

Any exception, and an interrupt, halts the stage first, then the caller closes the run file
with the status and the step named (:mod:`labctl.runner`).
"""

from labctl.engine._executor import Engine
from labctl.engine._interfaces import (
    STAGE_REFUSALS,
    Calibration,
    DrumReading,
    EngineOptions,
    FloatArray,
    Interrupted,
    Recorder,
    Rejoin,
    Reporter,
    RunOutcome,
    ThetaMeter,
)
from labctl.engine._record import decade_slopes_deg
from labctl.engine._stage import ON_TARGET_TOLERANCE_DEG

__all__ = [
    "ON_TARGET_TOLERANCE_DEG",
    "STAGE_REFUSALS",
    "Calibration",
    "DrumReading",
    "Engine",
    "EngineOptions",
    "FloatArray",
    "Interrupted",
    "Recorder",
    "Rejoin",
    "Reporter",
    "RunOutcome",
    "ThetaMeter",
    "decade_slopes_deg",
]
