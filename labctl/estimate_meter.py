"""The engine's θ meter on :class:`labctl.estimate.DrumTracker`.

One tracker per run keeps each drum's index across frames and avalanches; the zero frame
of every avalanche (flat pile, θ = 0 by definition) re-detects the drums if the stage
turned and re-learns the camera roll. Readings are arrays of the protocol's drum count,
indexed by the tracker's drum index; a drum the tracker does not report is ``"missing"``.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from drivers.camera import Frame
from labctl.engine import Calibration, DrumReading
from labctl.estimate import DrumTracker, estimate_frame
from labctl.protocol import Protocol
from labctl.quality import Quality


class EstimateMeter:
    """:class:`~labctl.engine.ThetaMeter` for a protocol (``rig`` is unused but accepted so
    that a meter can be chosen per rig)."""

    def __init__(self, p: Protocol, rig: object = None) -> None:
        self.n_drums = p.drum.count
        self.roll_mode = p.estimation.roll
        self.tracker = DrumTracker(
            max_drums=self.n_drums, window_fraction=p.estimation.fit_fraction
        )
        self.last_calibration: dict[str, Any] = {}

    def calibrate(self, frame: Frame, stage_angle_deg: float) -> Calibration:
        """Detect the drums on the flat-pile frame and learn the camera roll from it."""
        self.tracker.detect(frame, stage_angle_deg)
        if self.roll_mode != "none":
            self.tracker.calibrate_roll(frame, stage_angle_deg)
        centers = np.full((self.n_drums, 2), np.nan)
        radii = np.full(self.n_drums, np.nan)
        roll = np.zeros(self.n_drums)
        for tr in self.tracker.drums:
            if tr.index >= self.n_drums or tr.center_px is None:
                continue
            centers[tr.index] = tr.center_px
            radii[tr.index] = tr.radius_px
            roll[tr.index] = self.tracker.roll_for(tr.index)
        self.last_calibration = self.tracker.export_calibration()
        return Calibration(
            centers_px=centers,
            radii_px=radii,
            roll_deg=roll,
            extra={"tracker": json.dumps(self.last_calibration)},
        )

    def restore(self, calibration: dict[str, Any]) -> None:
        """Measure as after the zero frame that produced ``calibration`` (the tracker's
        export, kept beside the run's journal): a resumed run goes on with it."""
        self.tracker = DrumTracker.from_calibration(calibration, max_drums=self.n_drums)
        self.last_calibration = dict(calibration)

    def measure(self, frame: Frame, stage_angle_deg: float) -> DrumReading:
        """θ of every drum in ``frame`` (NaN and "missing" where the tracker has nothing)."""
        est = self.tracker.measure(frame, stage_angle_deg)
        theta = np.full(self.n_drums, np.nan)
        sigma = np.full(self.n_drums, np.nan)
        quality = [Quality.MISSING] * self.n_drums
        for d in est.drums:
            if d.index >= self.n_drums:
                continue
            if d.theta_deg is not None and math.isfinite(d.theta_deg):
                theta[d.index] = d.theta_deg
                sigma[d.index] = d.sigma_deg if d.sigma_deg is not None else np.nan
            quality[d.index] = d.quality
            if d.quality == Quality.OK and not math.isfinite(theta[d.index]):
                quality[d.index] = Quality.POOR_FIT
        return DrumReading(theta, sigma, tuple(quality))

    def count_piles(self, frame: Frame) -> int:
        """Drums whose free surface is measured ("ok") in a one-shot look at ``frame``.

        Used while the suspension settles; the run's tracker and roll are left untouched.
        """
        est = estimate_frame(frame, window_fraction=self.tracker.window_fraction)
        return sum(1 for d in est.drums if d.quality == Quality.OK)
