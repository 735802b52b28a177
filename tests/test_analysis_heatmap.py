"""Displacement heat maps on synthetic frames whose moving layer is known."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from labctl.analysis.heatmap import burst_pairs, heat_map, select_pairs
from labctl.analysis.runs import analyze_avalanche
from labctl.protocol import load_protocol
from labctl.store import Avalanche, DrumGeometry

ROOT = Path(__file__).resolve().parents[1]
W, H = 320, 220
RADIUS = 30.0
ROLL_DEG = 0.3
THETA_START_DEG = 15.0
BAND_PX = 3.0  # thickness of the layer that moves
CALIBRATION = np.array([[100.0, 110.0], [220.0, 100.0]])  # drum centres on the flat pile
AXIS = np.array([150.0, 120.0])  # where the stage axis appears (not known to the analysis)


def turned(points: np.ndarray, psi_deg: float) -> np.ndarray:
    """Counter-clockwise on screen (image y points down) about the stage axis."""
    c, s = math.cos(math.radians(psi_deg)), math.sin(math.radians(psi_deg))
    d = points - AXIS
    out: np.ndarray = np.column_stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c])
    out += AXIS
    return out


def synthetic_frame(i: int, theta_deg: float, rng: np.random.Generator) -> bytes:
    """Two drums turned by θ_start; in each the top BAND_PX of the pile get a new
    texture every frame, the rest of the pile keeps a fixed one; sensor noise on top."""
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    img = np.full((H, W), 150.0)
    fixed = np.random.default_rng(99).normal(0.0, 12.0, (H, W))
    moving = rng.normal(0.0, 12.0, (H, W))
    beta = math.radians(theta_deg + ROLL_DEG)
    for cx, cy in turned(CALIBRATION, THETA_START_DEG):
        r = np.hypot(xx - cx, yy - cy)
        img[(r >= RADIUS) & (r < RADIUS + 2.0)] = 50.0
        inside = r < RADIUS
        depth = (xx - cx) * math.sin(beta) + (yy - cy) * math.cos(beta) - 4.0
        pile = inside & (depth >= 0)
        img[inside & (depth < 0)] = 210.0
        img[pile] = 90.0 + np.where(depth[pile] < BAND_PX, moving[pile], fixed[pile])
    img += rng.normal(0.0, 2.0, (H, W))
    buf = io.BytesIO()
    Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def synthetic_avalanche(times: np.ndarray) -> tuple[Avalanche, np.ndarray]:
    rng = np.random.default_rng(5)
    n = times.size
    theta = np.column_stack([np.full(n, 7.0), np.full(n, 6.5)])
    frames = [synthetic_frame(i, float(theta[i, 0]), rng) for i in range(n)]
    geometry = DrumGeometry(tuple(CALIBRATION[:, 0]), tuple(CALIBRATION[:, 1]), (RADIUS, RADIUS))
    ones = np.ones(n)
    av = Avalanche(
        index=1,
        name="avalanche_01",
        theta_start_deg=THETA_START_DEG,
        start_time="",
        end_time="",
        time_s=times,
        theta_deg=theta,
        sigma_deg=0.05 * np.ones((n, 2)),
        quality=np.zeros((n, 2), dtype=np.uint8),
        theta_true_deg=None,
        seq=np.arange(n),
        frame_size_bytes=np.array([len(f) for f in frames]),
        frame_crc32=np.zeros(n, dtype=np.uint32),
        stage_deg=THETA_START_DEG * ones,
        stage_time_s=times,
        stage_position_deg=THETA_START_DEG * ones,
        drum_geometry=geometry,
        roll_offset_deg=np.full(2, ROLL_DEG),
        _read_frame=lambda k: frames[k],
    )
    return av, theta


def test_pairs_are_short_lags_in_the_window_or_the_first_ones() -> None:
    t = np.array([0.2, 0.7, 1.2, 1.7, 5.0, 20.0, 60.0, 200.0])
    assert select_pairs(t, 0.5, 2.0, 1.0, 2) == [(1, 2), (2, 3)]
    # Too few short lags: the first pairs from the window start, whatever their lag.
    assert select_pairs(t, 4.0, 60.0, 1.0, 2) == [(4, 5), (5, 6)]


def test_the_moving_top_layer_is_found_and_nothing_else_moves() -> None:
    times = 10.0 + 0.5 * np.arange(8)
    av, theta = synthetic_avalanche(times)
    hm = heat_map(av, theta, 10.0, drum_diameter_um=100.0, bead_diameter_um=2.5)
    assert hm.n_pairs == 7 and hm.lag_min_s == hm.lag_max_s == 0.5
    assert hm.registration_score > 5
    expected = turned(CALIBRATION, THETA_START_DEG)
    assert hm.rotation_deg == THETA_START_DEG
    for d, (x, y) in zip(hm.drums, expected, strict=True):
        assert math.hypot(d.centre_px[0] - x, d.centre_px[1] - y) < 1.5
        assert d.surface_angle_deg == pytest.approx(float(theta[0, d.drum]) + ROLL_DEG)
        # The layer: RMS difference √2·√(12² + 2²) ≈ 17 DN (a new texture each frame);
        # elsewhere only sensor noise, √2·2 ≈ 2.8 DN.
        assert float(d.profile_dn.max()) == pytest.approx(17.2, rel=0.15)
        assert d.deep_dn == pytest.approx(2.83, rel=0.15)
        assert d.top_dn > 3 * d.deep_dn
        assert d.deep_dn == pytest.approx(d.fluid_dn, rel=0.3)
        assert BAND_PX - 1.0 <= d.band_px <= BAND_PX + 2.5
    assert hm.bead_px == pytest.approx(2.5 / (100.0 / (2 * RADIUS)))
    assert hm.band_beads == pytest.approx(np.median([d.band_px for d in hm.drums]) / hm.bead_px)


def test_a_still_pile_has_no_band() -> None:
    times = 10.0 + 0.5 * np.arange(5)
    av, theta = synthetic_avalanche(times)
    frames = [av.frame(0)] * times.size  # the same picture again: nothing moves
    still = Avalanche(**{**av.__dict__, "_read_frame": lambda k: frames[k]})
    hm = heat_map(still, theta, 10.0, drum_diameter_um=100.0, bead_diameter_um=2.5)
    assert all(d.top_dn == 0.0 and math.isnan(d.band_px) for d in hm.drums)
    assert math.isnan(hm.band_beads)


def test_an_avalanche_with_too_few_frames_gives_reasons_not_errors() -> None:
    av, _ = synthetic_avalanche(np.array([10.0]))
    proto = load_protocol(ROOT / "protocols" / "silica-2.68um.toml").protocol
    result = analyze_avalanche(av, proto, 54.7)
    assert result.theta_c.n == 0 and result.slope.n == 0 and result.heatmap is None
    assert "at least two frames" in result.heatmap_problem
    assert all(d.onset is None and "at least 8" in d.problem for d in result.drums)
    assert all(not d.accepted and "no fit" in d.flags[0] for d in result.drums)


def test_burst_pairs_are_the_bursts_consecutive_frames() -> None:
    # A log schedule with a burst of 6 frames 1.5 s apart at 300 s (captured ~0.1 s late).
    times = np.array([10.0, 100.0, 250.0, 300.1, 301.6, 303.1, 304.6, 306.1, 307.6, 400.0])
    assert burst_pairs(times, 300.0, 6, 1.5) == [(3, 4), (4, 5), (5, 6), (6, 7), (7, 8)]
    assert burst_pairs(times, 1000.0, 6, 1.5) == []


def test_the_heat_map_of_a_burst_uses_its_pairs_only() -> None:
    times = np.array([5.0, 40.0, 41.0, 42.0, 43.0, 44.0, 120.0])
    av, theta = synthetic_avalanche(times)
    pairs = burst_pairs(times, 40.0, 5, 1.0)
    hm = heat_map(av, theta, 5.0, 100.0, 2.68, pairs=pairs)
    assert hm.n_pairs == 4 and hm.lag_min_s == pytest.approx(1.0) and hm.t_from_s == 40.0
    assert hm.t_to_s == 44.0
    # The moving layer: a band of about BAND_PX, with an interval over the drums.
    lo, hi = hm.band_beads_ci95
    assert lo <= hm.band_beads * 1.5 and hi >= hm.band_beads / 1.5
    assert hm.top_dn > 2 * hm.deep_dn
    with pytest.raises(ValueError, match="no frame pairs"):
        heat_map(av, theta, 5.0, 100.0, 2.68, pairs=[])
