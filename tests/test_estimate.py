"""θ estimation: sign convention, suspension, drums cut by the frame, roll, sub-pixel centres.

Images come from the independent generator in ``test_estimate_synth`` (spec §B3 set-up),
so the truth is exact and nothing here depends on the simulators' renderer.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from test_estimate_synth import Drum, Look, grid_frame, render, scaled_look, tile

from labctl.estimate import (
    OK,
    OUT_OF_FRAME,
    SUSPENSION,
    DrumTracker,
    estimate_frame,
    find_drums,
    measure_surface,
    roll_from_measurements,
)
from labctl.estimate.tracker import chi2_limit

R = 60.0
SIZE = 144
LOOK = scaled_look(R)
CLEAN = scaled_look(R, texture_std=0.0, roughness_px=0.0, saltating=0, gradient=0.0, noise=1.0)


def _one(img: np.ndarray) -> tuple[float | None, str]:
    est = estimate_frame(img)
    assert len(est.drums) == 1
    d = est.drums[0]
    return d.theta_deg, d.quality


@pytest.mark.parametrize("theta", [25.0, -25.0, 3.0, -3.0])
def test_sign_convention_positive_rises_to_the_right(theta: float) -> None:
    img = tile(theta, look=LOOK, seed=3, radius=R, size=SIZE).image
    measured, quality = _one(img)
    assert quality == OK
    assert measured is not None
    assert math.copysign(1.0, measured) == math.copysign(1.0, theta)
    assert abs(measured - theta) < 0.3


def test_clean_image_is_measured_to_hundredths() -> None:
    errs = []
    for k, theta in enumerate((-37.0, -12.5, 0.0, 8.25, 33.0)):
        img = tile(
            theta, look=CLEAN, seed=k, radius=R, size=SIZE, dx=0.3 * k, offset=0.05 * k
        ).image
        measured, quality = _one(img)
        assert quality == OK and measured is not None
        errs.append(measured - theta)
    assert float(np.sqrt(np.mean(np.square(errs)))) < 0.03


def test_steep_surfaces_are_read_along_rows() -> None:
    for theta in (55.0, -62.0):
        img = tile(theta, look=LOOK, seed=5, radius=R, size=SIZE).image
        measured, quality = _one(img)
        assert quality == OK and measured is not None
        assert abs(measured - theta) < 0.4


def test_haze_is_a_suspension_not_a_number() -> None:
    img = tile(0.0, look=LOOK, seed=1, radius=R, size=SIZE, phase="suspension").image
    measured, quality = _one(img)
    assert quality == SUSPENSION
    assert measured is None


def test_settling_front_is_a_suspension() -> None:
    img = tile(0.0, look=LOOK, seed=2, radius=R, size=SIZE, phase="front", offset=-0.2).image
    measured, quality = _one(img)
    assert quality == SUSPENSION
    assert measured is None


def test_empty_drum_has_no_surface() -> None:
    """A drum of clear fluid only (no pile, no haze) gives no θ."""
    look = scaled_look(R)
    img = tile(0.0, look=look, seed=4, radius=R, size=SIZE, offset=0.999).image
    d = find_drums(img)[0]
    fit = measure_surface(img, d.center_px, d.radius_px, rim_radius_px=d.rim_radius_px)
    assert fit.theta_image_deg is None
    assert fit.quality != OK


def test_drum_cut_by_the_frame_edge() -> None:
    """A quarter of the drum beyond the left edge: found, flagged, θ still measured."""
    truth = Drum(0.55 * R, 72.0, R, theta_deg=14.0, offset=0.05)
    img = render((SIZE, SIZE + 40), [truth], LOOK, seed=7).image
    drums = find_drums(img)
    assert len(drums) == 1
    d = drums[0]
    assert not d.in_frame
    assert math.hypot(d.center_px[0] - truth.cx, d.center_px[1] - truth.cy) < 0.6
    fit = measure_surface(img, d.center_px, d.radius_px, rim_radius_px=d.rim_radius_px)
    assert fit.quality == OUT_OF_FRAME
    assert fit.theta_image_deg is not None
    assert abs(fit.theta_image_deg - truth.theta_deg) < 0.6


def test_drum_mostly_out_of_frame_gives_no_number() -> None:
    truth = Drum(-0.7 * R, 72.0, R, theta_deg=5.0, offset=0.0)
    img = render((SIZE, SIZE), [truth], LOOK, seed=8).image
    fit = measure_surface(img, (truth.cx, truth.cy), R)
    assert fit.quality == OUT_OF_FRAME
    assert fit.theta_image_deg is None


@settings(max_examples=12, deadline=None)
@given(
    dx=st.floats(-4.0, 4.0),
    dy=st.floats(-4.0, 4.0),
    theta=st.floats(-40.0, 40.0),
)
def test_drum_centre_is_sub_pixel(dx: float, dy: float, theta: float) -> None:
    out = tile(theta, look=LOOK, seed=11, radius=R, size=SIZE, dx=dx, dy=dy)
    truth = out.drums[0]
    drums = find_drums(out.image)
    assert len(drums) == 1
    d = drums[0]
    assert math.hypot(d.center_px[0] - truth.cx, d.center_px[1] - truth.cy) < 0.3
    assert abs(d.radius_px - truth.radius) < 0.4


@settings(max_examples=15, deadline=None)
@given(
    theta=st.floats(-45.0, 45.0),
    dx=st.floats(-3.0, 3.0),
    dy=st.floats(-3.0, 3.0),
    offset=st.floats(-0.3, 0.3),
    seed=st.integers(0, 10_000),
)
def test_theta_over_angle_and_position(
    theta: float, dx: float, dy: float, offset: float, seed: int
) -> None:
    out = tile(theta, look=LOOK, seed=seed, radius=R, size=SIZE, dx=dx, dy=dy, offset=offset)
    est = estimate_frame(out.image)
    assert len(est.drums) == 1
    d = est.drums[0]
    assert d.quality == OK
    assert d.theta_deg is not None and d.sigma_deg is not None
    assert abs(d.theta_deg - theta) < 0.35
    assert 0.0 < d.sigma_deg < 0.6


def test_sigma_is_calibrated_both_ways() -> None:
    """Over many drums the RMS of error/σ lies in [0.7, 1.5]: σ neither too small nor too big.

    Adversarial scenes (sharp and defocused) at the benchmark's 3000 × 2000: a σ 4.7 times
    too large gives RMS(error/σ) ≈ 0.25, one too small by 2 about 2.4.
    """
    from test_estimate_scenes import style_frame

    for style in ("sharp", "defocus"):
        z = []
        for seed in range(2):
            sc = style_frame(style, 40 + seed)
            est = estimate_frame(sc.image)
            for t in sc.drums:
                near = [
                    d
                    for d in est.drums
                    if math.hypot(d.center_px[0] - t.cx, d.center_px[1] - t.cy) < 0.5 * t.radius
                ]
                if near and near[0].theta_deg is not None and near[0].sigma_deg:
                    z.append((near[0].theta_deg - t.theta_deg) / near[0].sigma_deg)
        assert len(z) >= 16, style
        rms_z = float(np.sqrt(np.mean(np.square(z))))
        assert 0.7 <= rms_z <= 1.5, f"{style}: RMS(error/σ) = {rms_z:.2f} over {len(z)} drums"


# --- roll -------------------------------------------------------------------------------


def test_chi2_limit_matches_the_distribution() -> None:
    for dof in (1, 3, 11, 40):
        exact = float(stats.chi2.ppf(0.99, dof))
        assert abs(chi2_limit(dof) - exact) / exact < 0.03
    assert abs(chi2_limit(11, 0.05) - float(stats.chi2.ppf(0.95, 11))) < 0.1


def test_roll_decision_from_numbers() -> None:
    same = [{i: (0.30 + 0.01 * (-1) ** i, 0.05) for i in range(12)}]
    cal = roll_from_measurements(same)
    assert cal.mode == "global"
    assert cal.global_deg == pytest.approx(0.30, abs=1e-9)
    assert cal.global_sigma_deg == pytest.approx(0.05 / math.sqrt(12))
    spread = [{i: (0.1 * i, 0.02) for i in range(12)}]
    cal = roll_from_measurements(spread)
    assert cal.mode == "per_drum"
    assert cal.offset_for(7) == pytest.approx(0.7)
    assert cal.offset_for(99) == pytest.approx(cal.global_deg)
    with pytest.raises(ValueError, match="roll"):
        roll_from_measurements([{}])


def test_roll_calibration_global_then_applied() -> None:
    roll = 0.4
    flat = grid_frame(thetas=[roll] * 12, seed=1).image
    tracker = DrumTracker()
    cal = tracker.calibrate_roll(flat)
    assert cal.mode == "global"
    assert cal.dof == 11
    assert abs(cal.global_deg - roll) < max(0.05, 3.0 * cal.global_sigma_deg)
    thetas = [roll + t for t in np.linspace(-6.0, 6.0, 12)]
    est = tracker.measure(grid_frame(thetas=thetas, seed=2).image)
    err = est.theta_deg() - (np.array(thetas) - roll)
    assert np.all(np.isfinite(err))
    assert float(np.sqrt(np.mean(err**2))) < 0.15
    assert float(abs(np.mean(err))) < 0.08


def test_roll_per_drum_when_the_data_say_so() -> None:
    """Drum-to-drum roll differences well beyond σ (e.g. lens distortion) stay per drum."""
    rolls = [(-1.0) ** i * 1.5 for i in range(12)]
    tracker = DrumTracker()
    flats = [grid_frame(thetas=rolls, seed=s).image for s in (3, 13)]
    cal = tracker.calibrate_roll(flats)
    assert cal.mode == "per_drum" and cal.frames == 2
    assert cal.chi2 > cal.chi2_limit
    for d in tracker.drums:
        assert abs(cal.offset_for(d.index) - rolls[d.index]) < 3.0 * cal.sigmas_deg[d.index]
    est = tracker.measure(grid_frame(thetas=[r + 4.0 for r in rolls], seed=4).image)
    err = est.theta_deg() - 4.0
    assert float(np.sqrt(np.mean(err**2))) < 0.3
    assert float(np.max(np.abs(err))) < 0.6


def test_calibration_round_trips_through_json() -> None:
    tracker = DrumTracker()
    tracker.calibrate_roll(grid_frame(thetas=[0.25] * 12, seed=5).image, stage_angle_deg=0.0)
    frame = grid_frame(thetas=[3.0] * 12, seed=6).image
    before = tracker.measure(frame, stage_angle_deg=0.0)
    data = json.loads(json.dumps(tracker.export_calibration()))
    assert data["version"] == 1 and len(data["drums"]) == 12
    again = DrumTracker.from_calibration(data)
    after = again.measure(frame, stage_angle_deg=0.0)
    assert not after.redetected
    assert np.allclose(before.theta_deg(), after.theta_deg(), atol=1e-9)
    with pytest.raises(ValueError, match="lacks field"):
        DrumTracker.from_calibration({"version": 1})


def test_colour_frames_are_accepted() -> None:
    grey = tile(12.0, look=LOOK, seed=9, radius=R, size=SIZE).image
    rgb = np.repeat(grey[:, :, None], 3, axis=2)
    a, b = _one(grey), _one(rgb)
    assert a[1] == b[1] == OK
    assert a[0] is not None and b[0] is not None
    assert abs(a[0] - b[0]) < 1e-6


def test_bad_input_is_refused_clearly() -> None:
    with pytest.raises(ValueError, match="image"):
        find_drums(np.zeros((4, 4), dtype=np.uint8))
    with pytest.raises(ValueError, match="window_fraction"):
        measure_surface(np.zeros((50, 50), np.uint8), (25.0, 25.0), 20.0, window_fraction=0.0)


def test_plain_look_without_texture_or_rim() -> None:
    """A bare disc in PDMS (no dark wall) still gives centre and θ."""
    look = Look(ring=125.0, wall_px=0.0, texture_std=5.0, saltating=0, roughness_px=0.3)
    out = tile(-18.0, look=look, seed=2, radius=R, size=SIZE, dx=1.2)
    d = find_drums(out.image)[0]
    assert math.hypot(d.center_px[0] - out.drums[0].cx, d.center_px[1] - out.drums[0].cy) < 0.4
    fit = measure_surface(out.image, d.center_px, d.radius_px, rim_radius_px=d.rim_radius_px)
    assert fit.quality == OK and fit.theta_image_deg is not None
    assert abs(fit.theta_image_deg + 18.0) < 0.2
