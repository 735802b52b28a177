"""The engine's θ meter on :class:`labctl.estimate.DrumTracker`.

One tracker per run keeps each drum's index across frames and avalanches; the zero frame
of every avalanche (flat pile, θ = 0 by definition) re-detects the drums if the stage
turned and re-learns the camera roll. With the protocol's ``estimation.drum_map`` the
drums of that map are measured (numbered as in it) and never searched for. Readings are
arrays of the protocol's drum count, indexed by the tracker's drum index; a drum the
tracker does not report is ``"missing"``.

With :attr:`EstimateMeter.overlay_dir` set (the run's side folder ``DIR/<run-id>/``) the
meter shows what it saw (:mod:`labctl.estimate.overlay`): ``overlay-zero.png`` from each
zero frame and ``overlay-latest.png`` from the latest measured frame, at most one every
:data:`OVERLAY_EVERY_S` of real time (a simulated run is faster than its clock; drawing
costs about 0.1 s), both replaced atomically.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera import Frame
from labctl.engine import Calibration, DrumReading
from labctl.errors import UserError
from labctl.estimate import DrumTracker, FrameEstimate, estimate_frame
from labctl.protocol import Protocol
from labctl.quality import Quality

#: Least real time between two ``overlay-latest.png``, seconds.
OVERLAY_EVERY_S = 5.0
#: Width of the run's overlays at most, px (drawing and saving one then takes ~0.05 s).
OVERLAY_WIDTH_PX = 1200
OVERLAY_ZERO = "overlay-zero.png"
OVERLAY_LATEST = "overlay-latest.png"


class EstimateMeter:
    """:class:`~labctl.engine.ThetaMeter` for a protocol (``rig`` is unused but accepted so
    that a meter can be chosen per rig). A bad ``estimation.drum_map`` raises
    :class:`~labctl.errors.UserError` with one line naming the file."""

    def __init__(self, p: Protocol, rig: object = None) -> None:
        self.n_drums = p.drum.count
        self.roll_mode = p.estimation.roll
        self.fixed_drums = p.estimation.drum_map is not None
        self.tracker = DrumTracker(
            max_drums=self.n_drums, window_fraction=p.estimation.fit_fraction
        )
        if p.estimation.drum_map is not None:
            from labctl.estimate.drummap import load_drum_map

            try:
                self.tracker = load_drum_map(p.estimation.drum_map, max_drums=self.n_drums)
            except ValueError as exc:
                raise UserError(f"estimation.drum_map: {exc}") from None
            self.tracker.window_fraction = p.estimation.fit_fraction
        self.last_calibration: dict[str, Any] = {}
        self.overlay_dir: Path | None = None
        self.overlay_clock: Callable[[], float] = time.monotonic
        """Real time for the overlays' rate, s (a test gives its own)."""
        self._overlay_time_s = -math.inf

    def _overlay(self, frame: Frame, est: FrameEstimate, name: str) -> None:
        if self.overlay_dir is None:
            return
        from labctl.estimate.overlay import draw_overlay, write_overlay

        picture = draw_overlay(
            frame.pixels,
            est.drums,
            window_fraction=self.tracker.window_fraction,
            max_width_px=OVERLAY_WIDTH_PX,
        )
        with contextlib.suppress(OSError):  # a full disk must not stop the measurement
            write_overlay(self.overlay_dir / name, picture)

    def calibrate(self, frame: Frame, stage_angle_deg: float) -> Calibration:
        """Detect the drums on the flat-pile frame (unless a drum map gives them) and learn
        the camera roll from it."""
        if not self.fixed_drums or not self.tracker.drums:
            self.tracker.detect(frame, stage_angle_deg)
        if self.roll_mode != "none":
            self.tracker.calibrate_roll(frame, stage_angle_deg)
        if self.overlay_dir is not None:
            self._overlay(frame, self.tracker.measure(frame, stage_angle_deg), OVERLAY_ZERO)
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
        if self.overlay_dir is not None:
            now = self.overlay_clock()
            if now - self._overlay_time_s >= OVERLAY_EVERY_S:
                self._overlay_time_s = now
                self._overlay(frame, est, OVERLAY_LATEST)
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
        """Drums with a pile surface in a one-shot look at ``frame``: ``ok``, or ``poor_fit``
        with a θ (a pile seen through a defocus is still a pile, only less precise).

        Used while the suspension settles; the run's tracker and roll are left untouched.
        """
        est = estimate_frame(frame, window_fraction=self.tracker.window_fraction)
        piles = (Quality.OK, Quality.POOR_FIT)
        return sum(1 for d in est.drums if d.quality in piles and d.theta_deg is not None)
