"""Robustness on drum images the simulators never made (spec §B3 and variations of it).

Each case changes one thing against the nominal look of the independent generator:
inverted contrast, other grain sizes, thick and thin walls, JPEG compression, a bubble on
the surface, a strong illumination gradient, many saltating grains, and the spec's "hard"
scenario. Tolerances are per drum and several times the measured spread, so the tests are
stable across seeds while still catching a broken estimator.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_estimate_synth import Look, scaled_look, tile

from labctl.estimate import OK, POOR_FIT, DrumEstimate, DrumTracker, estimate_frame
from labctl.estimate.drums import FLUID_PDMS_LIMIT_GREY

R = 60.0
SIZE = 144

CASES: dict[str, tuple[Look, dict[str, object], float]] = {
    # name: (look, drum options, θ tolerance in degrees)
    "inverted contrast": (scaled_look(R, fluid=70.0, pile=190.0, ring=30.0, pdms=120.0), {}, 0.35),
    "large grains": (scaled_look(R, grain_px=3.4, texture_std=25.0), {}, 1.0),
    "fine grains": (scaled_look(R, grain_px=0.8, texture_std=30.0), {}, 0.35),
    "thick wall": (scaled_look(R, wall_px=6.0), {}, 0.35),
    "thin wall": (scaled_look(R, wall_px=1.0), {}, 0.35),
    "jpeg q=70": (scaled_look(R, jpeg_quality=70), {}, 0.35),
    "bubble on the surface": (scaled_look(R), {"bubble": (0.25, 0.0, 0.1)}, 0.45),
    "illumination ±20 %": (scaled_look(R, gradient=0.2, gradient_dir_deg=-60.0), {}, 0.35),
    "80 saltating grains": (scaled_look(R, saltating=80), {}, 0.45),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_variant_looks(case: str) -> None:
    look, extra, tol = CASES[case]
    rng = np.random.default_rng(zlib.crc32(case.encode()))
    for seed in range(3):
        theta = float(rng.uniform(-40.0, 40.0))
        dx, dy = (float(v) for v in rng.uniform(-3.0, 3.0, 2))
        out = tile(theta, look=look, seed=seed, radius=R, size=SIZE, dx=dx, dy=dy, **extra)
        est = estimate_frame(out.image)
        assert len(est.drums) == 1, f"{case}: drum not found"
        d = est.drums[0]
        truth = out.drums[0]
        assert math.hypot(d.center_px[0] - truth.cx, d.center_px[1] - truth.cy) < 0.8
        assert d.quality in (OK, POOR_FIT), f"{case}: {d.quality} {d.reason}"
        assert d.theta_deg is not None
        assert abs(d.theta_deg - theta) < tol, f"{case}: θ {d.theta_deg:.3f} vs {theta:.3f}"


def test_spec_nominal_full_size_drum() -> None:
    """The spec's nominal tile: 250 px drum, texture 22, 25 grains, ±10 % light, noise 6."""
    errs = []
    for seed, theta in enumerate((-31.0, 7.5, 22.0)):
        out = tile(theta, look=Look(), seed=seed, dx=1.7 * seed - 1.0, offset=0.1 * seed - 0.1)
        d = estimate_frame(out.image).drums[0]
        assert d.quality == OK and d.theta_deg is not None
        errs.append(d.theta_deg - theta)
    assert float(np.max(np.abs(errs))) < 0.35


def test_spec_hard_scenario_never_lies() -> None:
    """Noise 15, blur 2, roughness 2, 80 grains, ±20 % light: found, and θ when given is close."""
    look = scaled_look(R, noise=15.0, blur_px=1.0, roughness_px=1.0, saltating=80, gradient=0.2)
    given_theta = 0
    for seed, theta in enumerate((-25.0, -4.0, 12.0, 30.0)):
        out = tile(theta, look=look, seed=seed, radius=R, size=SIZE)
        est = estimate_frame(out.image)
        assert len(est.drums) == 1
        d = est.drums[0]
        if d.theta_deg is not None:
            given_theta += 1
            assert abs(d.theta_deg - theta) < 1.0
    assert given_theta >= 2


def _measure_contrast(
    theta: float, fluid: float, contrast: float, inverted: bool, seed: int
) -> tuple[float, tuple[DrumEstimate, ...]]:
    pile = fluid - contrast
    if inverted:
        fluid, pile = pile, fluid
    look = scaled_look(R, fluid=fluid, pile=pile, texture_std=0.15 * contrast)
    out = tile(theta, look=look, seed=seed, radius=R, size=SIZE)
    return fluid, estimate_frame(out.image).drums


@settings(max_examples=10, deadline=None)
@given(
    theta=st.floats(-50.0, 50.0),
    fluid=st.floats(150.0, 230.0),
    contrast=st.floats(60.0, 130.0),
    inverted=st.booleans(),
    seed=st.integers(0, 1000),
)
def test_any_contrast_and_angle(
    theta: float, fluid: float, contrast: float, inverted: bool, seed: int
) -> None:
    """Every look is measured to 0.5°, except inside the documented limit, where a θ may
    be missing (drum not found, or classed a suspension) or flagged, but an ``ok`` θ is
    never wrong."""
    fluid_level, drums = _measure_contrast(theta, fluid, contrast, inverted, seed)
    limited = abs(fluid_level - Look().pdms) < FLUID_PDMS_LIMIT_GREY
    if not limited:
        assert len(drums) == 1
        assert drums[0].quality in (OK, POOR_FIT), drums[0].reason
        assert drums[0].theta_deg is not None and abs(drums[0].theta_deg - theta) < 0.5
    for d in drums:
        if d.quality == OK:
            assert d.theta_deg is not None and abs(d.theta_deg - theta) < 0.5


@pytest.mark.parametrize("seed", range(4))
def test_limit_dark_fluid_at_the_pdms_grey_never_lies(seed: int) -> None:
    """Known limit (``labctl.estimate.drums.FLUID_PDMS_LIMIT_GREY``): a dark fluid at the
    PDMS's own grey level leaves only the thin rim ring to find the drum by. The drum may
    be missed, its pile classed a suspension, or its θ flagged ``poor_fit``; a θ reported
    ``ok`` is right."""
    theta = -35.0 + 23.0 * seed
    fluid_level, drums = _measure_contrast(theta, Look().pdms + 90.0, 90.0, True, seed)
    assert fluid_level == Look().pdms
    for d in drums:
        if d.quality == OK:
            assert d.theta_deg is not None and abs(d.theta_deg - theta) < 0.5


def test_focus_drift_keeps_every_pile_and_never_lies() -> None:
    """A run whose focus drifts (blur σ 0.6 → 4 px at 3000 px width, here at 1500 px): the
    tracker keeps every drum and its pile through the drift — a θ on every frame, flagged
    ``poor_fit`` once the blur makes it imprecise, never ``suspension`` — and an ``ok`` θ
    stays within 0.3°."""
    from test_estimate_scenes import focus_drift

    tracker = DrumTracker()
    for scene, blur in focus_drift(5, 11, shape=(1000, 1500)):
        est = tracker.measure(scene.image, stage_angle_deg=0.0)
        assert len(est.drums) == 12, blur
        for d in est.drums:
            t = min(
                scene.drums, key=lambda t: math.hypot(t.cx - d.center_px[0], t.cy - d.center_px[1])
            )
            assert d.quality in (OK, POOR_FIT), (blur, d.quality, d.reason)
            assert d.theta_deg is not None
            if d.quality == OK:
                assert abs(d.theta_deg - t.theta_deg) < 0.3, (blur, d.theta_deg, t.theta_deg)


def test_slight_defocus_is_still_measured() -> None:
    """A slight defocus (blur σ 1 px at 3000 px width, where a focus drift starts) keeps
    the drums ``ok`` and precise: the edge is read at its level crossing, which the bead
    texture moves half as much as a fitted blurred step does. (With the step fitted from a
    blur of 1 px, 18 of 60 such drums came out ``ok``, one of them 0.49° off.)"""
    from dataclasses import replace

    from test_estimate_scenes import STYLES, style_frame

    errs = []
    n_ok = 0
    for seed in (1, 2):
        sc = style_frame(replace(STYLES["sharp"], blur_px=1.0), seed)
        est = DrumTracker().measure(sc.image, stage_angle_deg=0.0)
        for t in sc.drums:
            d = min(
                est.drums, key=lambda d: math.hypot(t.cx - d.center_px[0], t.cy - d.center_px[1])
            )
            if d.quality == OK:
                assert d.theta_deg is not None
                n_ok += 1
                errs.append(d.theta_deg - t.theta_deg)
    assert n_ok >= 20, n_ok
    assert max(abs(e) for e in errs) < 0.3
    assert float(np.sqrt(np.mean(np.square(errs)))) < 0.15


def test_bead_texture_at_the_surface_is_read_against_the_columns_own_pile() -> None:
    """Sharp frames of 2.4 µm beads (3 px grains, texture σ 20 on a contrast of 120): the
    crossing read against each column's own pile level just below the edge. Two fixed
    frames, 24 drums: RMS 0.089°, below 0.10° (read against the chord's mean pile level
    instead: 0.112° on these frames), every drum ``ok``."""
    from test_estimate_scenes import style_frame

    errs = []
    for seed in (20, 21):
        sc = style_frame("sharp", seed)
        est = DrumTracker().measure(sc.image, stage_angle_deg=0.0)
        for t in sc.drums:
            d = min(
                est.drums, key=lambda d: math.hypot(t.cx - d.center_px[0], t.cy - d.center_px[1])
            )
            assert d.quality == OK and d.theta_deg is not None, d.reason
            errs.append(d.theta_deg - t.theta_deg)
    assert float(np.sqrt(np.mean(np.square(errs)))) < 0.10
