"""Measuring many drums at once gives what measuring them one by one gives.

``measure_surfaces`` stacks the drums' regions and runs every stage on padded arrays of all
drums; ``fit_lines`` and ``ransac_lines_2d`` fit many rows at once. Padding, per-drum band
widths, regions cut by the frame, different reduction factors and the geometry kept from
one frame to the next must not leak from one drum (or row) into another.
"""

from __future__ import annotations

import math

import numpy as np
from test_estimate_synth import Drum, grid_frame, render, scaled_look

from labctl.estimate import (
    OK,
    OUT_OF_FRAME,
    DrumSpec,
    DrumTracker,
    SurfaceFit,
    find_drums,
    measure_surface,
    measure_surfaces,
)
from labctl.estimate.fit import fit_line, fit_lines, ransac_line_2d, ransac_lines_2d

FIELDS = (
    "theta_image_deg",
    "sigma_deg",
    "offset_px",
    "inlier_fraction",
    "residual_rms_px",
    "contrast",
    "edge_width_px",
    "two_phase_eta",
    "theta_area_deg",
)


def _same(a: SurfaceFit, b: SurfaceFit) -> None:
    assert (a.quality, a.reason, a.n_points) == (b.quality, b.reason, b.n_points)
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
        elif math.isnan(x) or math.isnan(y):
            assert math.isnan(x) and math.isnan(y), name
        else:
            assert abs(x - y) <= 1e-9 * max(1.0, abs(x)), (name, x, y)


def _one_by_one(img: np.ndarray, specs: list[DrumSpec]) -> list[SurfaceFit]:
    return [
        measure_surface(
            img,
            s.center_px,
            s.radius_px,
            rim_radius_px=s.rim_radius_px,
            rim_edge_width_px=s.rim_edge_width_px,
        )
        for s in specs
    ]


def _specs(img: np.ndarray) -> list[DrumSpec]:
    return [
        DrumSpec(d.center_px, d.radius_px, d.rim_radius_px, d.edge_width_px)
        for d in find_drums(img)
    ]


def test_batch_with_drums_cut_by_the_frame() -> None:
    thetas = [float(t) for t in np.linspace(-30.0, 30.0, 12)]
    img = grid_frame(thetas=thetas, stage_deg=35.0, axis=(1250.0, 250.0), seed=32).image
    specs = _specs(img)
    # A drum wholly outside the frame and a tiny one refused before any pixel is read.
    specs += [DrumSpec((-200.0, 500.0), 32.0), DrumSpec((700.0, -36.0), 32.0, 33.0)]
    batch = measure_surfaces(img, specs)
    assert len(batch) == len(specs)
    qualities = {f.quality for f in batch}
    assert OK in qualities and OUT_OF_FRAME in qualities
    for a, b in zip(batch, _one_by_one(img, specs), strict=True):
        _same(a, b)


def test_batch_mixes_reduction_factors_and_band_widths() -> None:
    """Radii 29 and 31 px reduce the interior by 1 and by 2; 60 px widens every band."""
    drums = [
        Drum(60.0, 60.0, 29.0, theta_deg=12.0, offset=0.1),
        Drum(150.0, 60.0, 31.0, theta_deg=-20.0, offset=-0.1),
        Drum(290.0, 90.0, 60.0, theta_deg=48.0, offset=0.0),
        Drum(70.0, 160.0, 30.0, theta_deg=-55.0, offset=0.2),
    ]
    look = scaled_look(30.0, saltating=5)
    img = render((240, 380), drums, look, seed=3).image
    specs = [DrumSpec((d.cx, d.cy), d.radius, d.radius + look.wall_px) for d in drums]
    batch = measure_surfaces(img, specs)
    assert all(f.theta_image_deg is not None for f in batch)
    for a, b in zip(batch, _one_by_one(img, specs), strict=True):
        _same(a, b)


def test_colour_batch_equals_grey_batch() -> None:
    img = grid_frame(seed=4).image
    specs = _specs(img)
    grey = measure_surfaces(img, specs)
    colour = measure_surfaces(np.repeat(img[:, :, None], 3, axis=2), specs)
    for a, b in zip(grey, colour, strict=True):
        assert a.quality == b.quality == OK
        assert a.theta_image_deg is not None and b.theta_image_deg is not None
        assert abs(a.theta_image_deg - b.theta_image_deg) < 1e-6


def test_tracker_frames_reuse_geometry_not_numbers() -> None:
    """Steady state: every frame is measured afresh, as a one-shot measurement would."""
    tracker = DrumTracker()
    tracker.measure(grid_frame(seed=10).image, stage_angle_deg=0.0)
    later = grid_frame(thetas=[float(t) for t in np.linspace(-9, 9, 12)], seed=11).image
    est = tracker.measure(later, stage_angle_deg=0.0)
    assert not est.redetected
    specs = [
        DrumSpec(t.center_px, t.radius_px, t.rim_radius_px, t.edge_width_px)
        for t in tracker.drums
        if t.center_px is not None
    ]
    for d, f in zip(est.drums, _one_by_one(later, specs), strict=True):
        assert d.quality == f.quality
        assert d.theta_deg is not None and f.theta_image_deg is not None
        assert abs(d.theta_deg - f.theta_image_deg) < 1e-9


def test_fit_lines_rows_do_not_mix() -> None:
    rng = np.random.default_rng(8)
    n = 60
    x = np.tile(np.arange(n, dtype=np.float64), (7, 1))
    y = 3.0 + 0.2 * x + rng.normal(0.0, 0.3, x.shape)
    y[1, rng.choice(n, 12, replace=False)] += 8.0  # outliers
    y[2, 35:] = np.nan  # a short row
    x[3, :20] = np.nan  # missing x
    y[4, :] = 5.0  # a flat line, zero residuals
    y[5, 5:] = np.nan  # too few points: no fit
    x[6] = 2.0 * x[6] + 1000.0  # far from the origin, other spacing
    rows = fit_lines(x, y)
    for i in range(x.shape[0]):
        single = fit_line(x[i], y[i])
        batched = rows.row(i)
        if single is None:
            assert batched is None and i == 5
            continue
        assert batched is not None
        for name in ("a", "b", "slope_sigma", "inlier_fraction", "rms_px", "scale_px"):
            u, v = getattr(single, name), getattr(batched, name)
            assert abs(u - v) <= 1e-9 * max(1.0, abs(u)), (i, name, u, v)
        assert np.array_equal(single.weights > 0, batched.weights > 0)
    fit = rows.row(0)
    assert fit is not None and abs(fit.b - 0.2) < 0.01


def test_ransac_rows_do_not_mix() -> None:
    rng = np.random.default_rng(9)
    sets = []
    for k, n in enumerate((40, 9, 25, 3)):
        t = rng.uniform(-10.0, 10.0, n)
        sets.append((t, 0.5 * k * t + k + rng.normal(0.0, 0.2, n)))
    width = max(s[0].size for s in sets)
    xs = np.zeros((len(sets), width))
    ys = np.zeros((len(sets), width))
    for k, (sx, sy) in enumerate(sets):
        xs[k, : sx.size], ys[k, : sy.size] = sx, sy
    res = ransac_lines_2d(xs, ys, np.array([s[0].size for s in sets]), 0.8)
    for k, (sx, sy) in enumerate(sets):
        single = ransac_line_2d(sx, sy, 0.8)
        if single is None:
            assert not res.ok[k] and sx.size < 4
            continue
        assert res.ok[k]
        assert np.allclose(res.centre[k], single[0], atol=1e-9)
        assert np.allclose(res.direction[k], single[1], atol=1e-9)
        assert np.array_equal(res.inliers[k, : sx.size], single[2])
