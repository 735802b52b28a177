"""Curve fits and the experiment's α procedure on curves with known parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.analysis.alpha import (
    AlphaEstimate,
    alpha_from_slope,
    batch_alpha,
    creep_window,
    joint_alpha,
    model_slope_deg_per_decade,
    peclet_sigma_log,
    robust_summary,
    tau_from_flat,
)
from labctl.analysis.fits import time_to_flat_s, two_regime_fit
from labctl.physics import PileModel

T = np.geomspace(0.2, 172800, 400)


def test_two_regime_fit_finds_a_known_break() -> None:
    rng = np.random.default_rng(3)
    x = np.log10(T)
    xb = 1.2
    y = (
        9.0
        + np.where(x < xb, -12.0 * (x - xb), -0.4 * (x - xb))
        + 0.02 * rng.standard_normal(x.size)
    )
    f = two_regime_fit(T, y)
    assert f.theta_c_deg == pytest.approx(9.0, abs=3 * f.theta_c_sigma_deg + 0.01)
    assert f.t_break_s == pytest.approx(10**xb, rel=0.05)
    assert f.fast_slope_deg_per_decade == pytest.approx(-12.0, rel=0.02)
    assert f.creep_slope_deg_per_decade == pytest.approx(-0.4, abs=0.01)
    assert 0 < f.theta_c_sigma_deg < 0.2


def test_time_to_flat() -> None:
    t = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert time_to_flat_s(t, [5.0, 2.0, 0.05, 0.3, 0.01], 0.2) == 5.0
    assert time_to_flat_s(t, [5.0, 2.0, 0.05, 0.03, 0.01], 0.2) == 3.0
    assert time_to_flat_s(t, [5.0, 2.0, 1.0, 0.5, 0.4], 0.2) is None


@pytest.mark.parametrize("pe", [6.12, 19.1, 54.7, 397.4])
def test_model_slope_does_not_depend_on_tau_and_recovers_alpha(pe: float) -> None:
    # Exact creep curves from θ_c with two very different τ: the same α comes back.
    for tau in (10.0, 300.0):
        m = PileModel(alpha=2.64, peclet=pe, theta_c_rad=math.radians(8.0), tau_s=tau)
        t_c = 2.0
        t = t_c + np.geomspace(1e-2, 1e6, 400) * tau
        th = np.degrees(m.creep_rad(t - t_c, m.theta_c_rad))
        w = creep_window(t, th, t_c, 8.0)
        assert not isinstance(w, str)
        alpha = alpha_from_slope(
            w.onset_slope_deg_per_decade, pe, 8.0, w.theta_from_deg, w.theta_to_deg
        )
        assert alpha == pytest.approx(2.64, rel=5e-3)
    a = model_slope_deg_per_decade(2.64, pe, 8.0, 7.0, 5.0)
    b = model_slope_deg_per_decade(2.0, pe, 8.0, 7.0, 5.0)
    assert a < 0 and b < 0 and abs(b) > abs(a)  # steeper at smaller α
    assert model_slope_deg_per_decade(2.64, pe, 8.0, -7.0, -5.0) == pytest.approx(-a)


def test_tau_from_the_time_to_flat() -> None:
    m = PileModel(alpha=2.64, peclet=6.12, theta_c_rad=math.radians(8.0), tau_s=320.0)
    t_flat = float(m.creep_time_s(np.radians([0.1]), m.theta_c_rad)[0])
    assert tau_from_flat(30.0 + t_flat, 30.0, m.a, 8.0, 0.1) == pytest.approx(320.0, rel=1e-9)
    assert tau_from_flat(10.0, 30.0, m.a, 8.0, 0.1) is None
    assert tau_from_flat(100.0, 30.0, m.a, 8.0, 9.0) is None


def test_robust_summary_leaves_out_the_outlier() -> None:
    values = [8.1, 7.9, 8.0, 8.2, 7.8, 37.0, None, float("nan")]
    s = robust_summary(values)
    assert s.outliers == (5,) and s.n == 5
    assert s.mean == pytest.approx(8.0)
    assert s.ci95[0] < 8.0 < s.ci95[1]
    assert robust_summary([]).n == 0


def test_alpha_intervals_include_the_peclet_uncertainty() -> None:
    # 4.40 ± 0.24 µm: Pe 318–492, i.e. σ(ln Pe) = 4·0.24/4.40.
    sigma_pe = peclet_sigma_log(4.40, 0.24)
    assert sigma_pe == pytest.approx(0.218, abs=1e-3)
    tight = batch_alpha([2.64] * 6 + [2.65] * 6, sigma_pe)
    assert tight is not None
    lo, hi = tight.ci95
    assert math.log(hi / lo) == pytest.approx(2 * 1.96 * sigma_pe, rel=0.02)
    no_pe = batch_alpha([2.64] * 6 + [2.65] * 6, 0.0)
    assert no_pe is not None and no_pe.ci95[1] - no_pe.ci95[0] < 0.02
    # Jointly: two batches of equal weight narrow the interval by √2.
    one = AlphaEstimate(2.6, (2.0, 3.3), 0.01, 0.1, 12)
    two = AlphaEstimate(2.7, (2.1, 3.4), 0.01, 0.1, 12)
    joint = joint_alpha([("a", one), ("b", two)], [("c", "low Pe")])
    assert joint is not None and joint.used == ("a", "b")
    assert joint.excluded == (("c", "low Pe"),)
    width = math.log(joint.ci95[1] / joint.ci95[0])
    assert width == pytest.approx(2 * 1.96 * math.hypot(0.01, 0.1) / math.sqrt(2), rel=0.01)
    assert joint_alpha([("a", one)]) is None
