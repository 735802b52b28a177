"""θ_c where the fast regime ends: the two-law fit on curves with known parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.analysis.fits import two_regime_fit
from labctl.analysis.onset import (
    _ALL_FREE,
    _model_and_jacobian,
    creep_from_onset_deg,
    creep_onset_fit,
)
from labctl.physics import PileModel, creep_theta_rad

# The shipped protocols' schedule: 0.5 s spacing for the first minute and a half, then log.
T = np.concatenate([0.2 + 0.5 * np.arange(178), np.geomspace(89.5, 172800, 222)])
# (Pe, τ s) of the shipped water batches.
BATCHES = {
    "4.40": (397.4, 14.1),
    "2.68": (54.7, 62.3),
    "2.36": (32.9, 91.3),
    "2.06": (19.1, 137.2),
    "1.55": (6.12, 322),
}


def curve(pe: float, tau: float, theta_c_deg: float, alpha: float = 2.64) -> np.ndarray:
    m = PileModel(alpha=alpha, peclet=pe, theta_c_rad=math.radians(theta_c_deg), tau_s=tau)
    return np.degrees(m.curve_rad(T, math.radians(15.0)))


def test_vectorised_creep_is_the_physics_solution() -> None:
    t = np.concatenate([[0.0], np.geomspace(1e-3, 1e6, 200)])
    for a, theta_c, tau in ((16.0, 8.0, 322.0), (1049.0, 8.0, 14.0), (5280.0, 15.0, 3.0)):
        ref = np.degrees(creep_theta_rad(t, math.radians(theta_c), a, math.radians(theta_c), tau))
        got = creep_from_onset_deg(
            t[None, :], np.array([[theta_c]]), np.array([[a]]), np.array([[tau]])
        )[0]
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_analytic_jacobian_matches_finite_differences() -> None:
    t = np.concatenate([0.2 + 0.5 * np.arange(60), np.geomspace(31, 1e5, 80)])
    for row in (
        [8.0, 8.4, 2.05, 4.97, 4.13, -5.0],
        [8.0, 18.0, 2.05, 2.77, 5.77, -3.0],
        [15.0, 0.0, 0.0, 4.5, 4.5, -4.0],
    ):
        p = np.array([row])
        _, jac = _model_and_jacobian(t, p, _ALL_FREE)
        assert jac is not None
        for i in range(6):
            h = 1e-6 * max(1.0, abs(row[i]))
            up, down = p.copy(), p.copy()
            up[0, i] += h
            down[0, i] -= h
            num = _model_and_jacobian(t, up, None)[0] - _model_and_jacobian(t, down, None)[0]
            np.testing.assert_allclose(jac[0, i], num[0] / (2 * h), atol=1e-6)


@pytest.mark.parametrize("batch", sorted(BATCHES))
def test_theta_c_is_recovered_where_the_straight_line_break_is_not(batch: str) -> None:
    pe, tau = BATCHES[batch]
    rng = np.random.default_rng(7)
    y = curve(pe, tau, 8.0) + 0.05 * rng.standard_normal(T.size)
    fit = creep_onset_fit(T, y)
    assert fit.fast_regime_seen
    # The world hands the creep rate over to the flow law within 0.1° above θ_c.
    assert fit.theta_c_deg == pytest.approx(8.0, abs=max(3 * fit.theta_c_sigma_deg, 0.15))
    assert fit.theta_c_sigma_deg < 0.3
    assert fit.a == pytest.approx(2.64 * pe, rel=0.1)
    # The end of the fast phase in the model is where the law changes.
    m = PileModel(alpha=2.64, peclet=pe, theta_c_rad=math.radians(8.0), tau_s=tau)
    assert fit.t_c_s == pytest.approx(m.fast_phase_duration_s(math.radians(15.0)), rel=0.15)
    if pe < 100:
        # The straight-line hinge breaks well away from θ_c at these Pe.
        assert abs(two_regime_fit(T, y).theta_c_deg - 8.0) > 2 * abs(fit.theta_c_deg - 8.0) + 0.2


def test_negative_tilt_mirrors() -> None:
    y = curve(54.7, 62.3, 8.0)
    pos, neg = creep_onset_fit(T, y), creep_onset_fit(T, -y)
    assert neg.sign == -1.0 and pos.sign == 1.0
    assert neg.theta_c_deg == pytest.approx(pos.theta_c_deg, abs=1e-3)
    np.testing.assert_allclose(neg.curve_deg(T), -pos.curve_deg(T), atol=1e-6)


def test_a_pile_tilted_below_theta_c_creeps_at_once() -> None:
    rng = np.random.default_rng(3)
    y = curve(32.9, 91.3, 15.4) + 0.05 * rng.standard_normal(T.size)  # θ_start 15 < θ_c
    fit = creep_onset_fit(T, y)
    assert not fit.fast_regime_seen and fit.n_fast == 0
    assert math.isnan(fit.tau_fast_s)
    # θ_c is then a lower bound: the angle the creep started from.
    assert 14.8 < fit.theta_c_deg < 15.4


def test_too_few_points_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="at least 8"):
        creep_onset_fit(T[:5], curve(54.7, 62.3, 8.0)[:5])
    with pytest.raises(ValueError, match="at least 8"):
        creep_onset_fit(T, np.full(T.size, np.nan))
