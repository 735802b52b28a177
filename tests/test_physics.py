"""labctl.physics against the spec: Pe table, τ, the exact creep law vs the ODE."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from labctl import physics
from labctl.physics import PileModel

T_25C = 298.15
DRHO = physics.SILICA_DENSITY_KG_M3 - physics.WATER_DENSITY_KG_M3
H48_S = 48 * 3600.0


def model(
    d_um: float, theta_c_deg: float = 8.0, alpha: float = 2.64, law: physics.CreepLaw = "tan"
) -> PileModel:
    return PileModel.from_particles(
        law=law,
        diameter_m=d_um * 1e-6,
        delta_rho_kg_m3=DRHO,
        temperature_k=T_25C,
        drum_diameter_m=100e-6,
        alpha=alpha,
        theta_c_rad=math.radians(theta_c_deg),
    )


@pytest.mark.parametrize(
    ("d_um", "pe_printed"), [(4.40, 397), (2.68, 55), (2.36, 33), (2.06, 19), (1.55, 6)]
)
def test_peclet_table_of_the_experiment(d_um: float, pe_printed: int) -> None:
    pe = physics.peclet_number(d_um * 1e-6, DRHO, T_25C)
    assert round(pe) == pe_printed


def test_tau_scaling_gives_the_quoted_range() -> None:
    # "between 320 s and 90 s" for 1.55 µm and 2.36 µm with η = 1e-3 Pa·s, prefactor 1.
    assert physics.tau_s(100e-6, 1e-3, DRHO, 1.55e-6) == pytest.approx(320, rel=0.01)
    assert physics.tau_s(100e-6, 1e-3, DRHO, 2.36e-6) == pytest.approx(90, rel=0.02)


def test_gravitational_length_is_d_over_pe() -> None:
    d = 2.68e-6
    pe = physics.peclet_number(d, DRHO, T_25C)
    assert physics.gravitational_length_m(d, DRHO, T_25C) == pytest.approx(d / pe, rel=1e-12)


def test_settling_speeds() -> None:
    v = physics.settling_speed_m_s(2.06e-6, DRHO, 1e-3)
    assert v == pytest.approx(DRHO * 9.80665 * (2.06e-6) ** 2 / 18e-3)
    assert physics.hindered_settling_speed_m_s(2.06e-6, DRHO, 1e-3, 0.3) == pytest.approx(
        v * 0.7**5
    )
    with pytest.raises(ValueError):
        physics.hindered_settling_speed_m_s(2.06e-6, DRHO, 1e-3, 1.0)


def test_theta_c_defaults() -> None:
    assert physics.default_theta_c_deg(0.0) == 8.0
    assert physics.default_theta_c_deg(1e-2) == 15.0
    assert physics.default_theta_c_deg(5e-3) is None


def _ode_solution(m: PileModel, theta0_rad: float, t_eval: np.ndarray) -> np.ndarray:
    sol = solve_ivp(
        lambda _t, y: m.rate_rad_s(y),
        (0.0, float(t_eval[-1])),
        [theta0_rad],
        method="DOP853",
        rtol=1e-13,
        atol=1e-15,
        t_eval=t_eval,
    )
    assert sol.success
    return np.asarray(sol.y[0])


@pytest.mark.parametrize("pe_d_um", [1.55, 2.06, 2.68, 4.40, 5.3])
@pytest.mark.parametrize("theta0_deg", [2.0, 6.0, 8.0])
def test_exact_creep_solution_matches_ode_over_48h(pe_d_um: float, theta0_deg: float) -> None:
    m = model(pe_d_um, law="small_angle")
    t = np.concatenate(([0.0], np.geomspace(1e-3, H48_S, 80)))
    exact = physics.creep_theta_rad(t, math.radians(theta0_deg), m.a, m.theta_c_rad, m.tau_s)
    numeric = _ode_solution(m, math.radians(theta0_deg), t)
    assert np.max(np.abs(exact - numeric)) <= 1e-8


@pytest.mark.parametrize("law", physics.CREEP_LAWS)
@pytest.mark.parametrize("d_um", [1.55, 2.68, 4.40])
def test_full_model_with_fast_avalanche_matches_ode(d_um: float, law: physics.CreepLaw) -> None:
    m = model(d_um, law=law)
    t = np.concatenate((np.linspace(0, 60, 61), np.geomspace(61, H48_S, 40)))
    curve = m.curve_rad(t, math.radians(30.0))
    numeric = _ode_solution(m, math.radians(30.0), t)
    assert np.max(np.abs(curve - numeric)) <= 1e-8


@pytest.mark.parametrize("pe", [1.0, 10.0, 400.0, 1000.0, 2000.0])
def test_exact_solution_is_finite_across_pe(pe: float) -> None:
    a = 2.64 * pe
    t = np.concatenate(([0.0], np.geomspace(1e-6, 1e7, 200)))
    th = physics.creep_theta_rad(t, math.radians(8.0), a, math.radians(8.0), 14.0)
    assert np.all(np.isfinite(th))
    assert th[0] == pytest.approx(math.radians(8.0), abs=1e-15)
    # The naive formula overflows here; the stable one decays monotonically.
    assert np.all(np.diff(th) <= 0)
    tan = physics.creep_theta_tan_rad(t, math.radians(8.0), a, math.radians(8.0), 14.0)
    assert np.all(np.isfinite(tan)) and np.all(np.diff(tan) <= 0)
    assert tan[0] == pytest.approx(math.radians(8.0), abs=1e-15)


def test_published_closed_form_is_not_a_solution() -> None:
    # The experiment's printed form gives θ ≈ 0 already at t = τ; the true solution does not.
    m = model(4.40)
    assert math.degrees(float(m.curve_rad(np.array([m.tau_s]), m.theta_c_rad)[0])) > 7.0


def test_large_pe_form_has_the_log_slope() -> None:
    m = replace(model(4.40), law="small_angle")
    t = np.geomspace(10 * m.tau_s, 1e4 * m.tau_s, 50)
    exact = physics.creep_theta_rad(t, m.theta_c_rad, m.a, m.theta_c_rad, m.tau_s)
    approx = physics.creep_theta_large_pe_rad(t, m.a, m.theta_c_rad, m.tau_s)
    assert np.max(np.abs(exact - approx)) < 1e-6
    slope_rad = np.polyfit(np.log10(t), exact, 1)[0]
    assert slope_rad == pytest.approx(physics.log_slope_rad_per_decade(m.a), rel=1e-3)
    # ≈ 0.13°/decade at Pe ≈ 400 (the figure).
    assert m.log_slope_deg_per_decade() == pytest.approx(-0.126, abs=0.002)


def test_fast_law_is_continuous_at_theta_c() -> None:
    m = model(2.68)
    eps = 1e-9
    below = float(m.rate_rad_s(m.theta_c_rad - eps))
    above = float(m.rate_rad_s(m.theta_c_rad + eps))
    assert above == pytest.approx(below, rel=1e-5)
    creep_at_c = float(physics.creep_rate_rad_s(m.theta_c_rad, m.a, m.theta_c_rad, m.tau_s))
    assert below == pytest.approx(creep_at_c, rel=1e-6)


BATCH_D_UM = (1.55, 2.06, 2.36, 2.68, 4.40)


def _time_to_deg(m: PileModel, theta0_deg: float, theta_deg: float) -> float:
    """Time from θ₀ to θ by integrating the model's own rate (independent of its solver)."""
    sol = solve_ivp(
        lambda _t, y: m.rate_rad_s(y),
        (0.0, 1e4),
        [math.radians(theta0_deg)],
        method="DOP853",
        rtol=1e-11,
        atol=1e-14,
        events=lambda _t, y: y[0] - math.radians(theta_deg),
    )
    return float(sol.t_events[0][0])


def test_fast_avalanche_is_pe_independent_and_takes_tens_of_seconds() -> None:
    # Batches compared directly: 45° → θ_c + 1° takes the same time at every bead size
    # (the old model, with the Kramers term in the flow, gave 23.2 s at 1.55 µm, 8.5 s at
    # 4.40 µm), by the ODE of the rate and by the model's own inversion.
    by_ode = [_time_to_deg(model(d), 45.0, 9.0) for d in BATCH_D_UM]
    assert max(by_ode) / min(by_ode) - 1.0 < 0.01
    assert 10.0 < by_ode[0] < 60.0
    own = [
        float(model(d).time_to_reach_s(np.radians([9.0]), math.radians(45.0))[0])
        for d in BATCH_D_UM
    ]
    assert own == pytest.approx(by_ode, rel=1e-6)
    # The curves collapse at short times: from 15°, θ after 2 s and 10 s is the same.
    t = np.array([2.0, 10.0])
    curves = np.array([np.degrees(model(d).curve_rad(t, math.radians(15.0))) for d in BATCH_D_UM])
    assert np.ptp(curves, axis=0) == pytest.approx([0.0, 0.0], abs=0.01)
    assert np.all(curves[:, 1] > 9.0)


def test_the_fast_law_does_not_depend_on_tau_away_from_theta_c() -> None:
    slow = PileModel(alpha=2.64, peclet=6.0, theta_c_rad=math.radians(8.0), tau_s=320.0)
    fast = PileModel(alpha=2.64, peclet=400.0, theta_c_rad=math.radians(8.0), tau_s=14.0)
    th = np.radians([8.6, 12.0, 30.0, 45.0])
    assert slow.rate_rad_s(th) == pytest.approx(fast.rate_rad_s(th), rel=1e-12)
    # ... while the creep below θ_c does.
    below = math.radians(7.9)
    assert float(fast.rate_rad_s(below)) != pytest.approx(float(slow.rate_rad_s(below)), rel=0.5)


@pytest.mark.parametrize("pe_d_um", [1.55, 2.68, 5.3])
@pytest.mark.parametrize("theta0_deg", [6.0, 15.0])
def test_tan_law_exact_solution_matches_ode_over_48h(pe_d_um: float, theta0_deg: float) -> None:
    m = model(pe_d_um, theta_c_deg=max(theta0_deg, 8.0))
    assert m.law == "tan"
    t = np.concatenate(([0.0], np.geomspace(1e-3, H48_S, 80)))
    exact = m.creep_rad(t, math.radians(theta0_deg))
    u_c = math.tan(m.theta_c_rad)

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        u = np.tan(y)
        return -(np.exp(-m.a * (u_c - u)) - np.exp(-m.a * (u_c + u))) / (2.0 * m.tau_s)

    sol = solve_ivp(
        rhs,
        (0.0, H48_S),
        [math.radians(theta0_deg)],
        method="DOP853",
        rtol=1e-13,
        atol=1e-15,
        t_eval=t,
    )
    assert np.max(np.abs(exact - sol.y[0])) <= 1e-8
    # The time to reach an angle inverts the solution.
    inside = (exact > 1e-3) & (math.radians(theta0_deg) - exact > 1e-6)
    back = m.creep_time_s(exact[inside], math.radians(theta0_deg))
    assert back == pytest.approx(t[inside], rel=1e-6)


def test_small_angle_law_is_the_limit_of_the_tan_law() -> None:
    # tan θ − θ ≈ θ³/3 shifts the barrier: the curves differ by about θ_c³/3, so the
    # difference falls about eightfold when θ_c halves; the small-angle model is the closed
    # form.
    t = np.geomspace(1.0, H48_S, 50)
    gaps = {}
    for theta_c_deg in (0.5, 1.0, 8.0):
        tc = math.radians(theta_c_deg)
        tan = PileModel(alpha=2.64, peclet=1000.0, theta_c_rad=tc, tau_s=20.0)
        small = replace(tan, law="small_angle")
        a = small.curve_rad(t, tc)
        assert a == pytest.approx(physics.creep_theta_rad(t, tc, small.a, tc, 20.0), abs=1e-15)
        gaps[theta_c_deg] = float(np.max(np.abs(a - tan.curve_rad(t, tc))))
    assert gaps[0.5] < math.radians(0.5) ** 3
    assert 4.5 < gaps[1.0] / gaps[0.5] < 9.0  # faster than θ_c², about θ_c³
    assert gaps[8.0] > 1e-4


def test_tan_law_log_slope_is_cos2_times_the_small_angle_slope() -> None:
    m = model(4.40)
    t = np.geomspace(10 * m.tau_s, 1e4 * m.tau_s, 50)
    th = m.creep_rad(t, m.theta_c_rad)
    slope_deg = math.degrees(np.polyfit(np.log10(t), th, 1)[0])
    # cos²θ at the window's θ (7.6° here) rather than at θ_c: 0.2 % apart.
    assert slope_deg == pytest.approx(m.log_slope_deg_per_decade(), rel=5e-3)
    small = physics.log_slope_deg_per_decade(2.64, m.peclet)
    assert abs(slope_deg / small - 1.0) > 0.01
    assert m.log_slope_deg_per_decade() == pytest.approx(
        math.cos(m.theta_c_rad) ** 2 * physics.log_slope_deg_per_decade(2.64, m.peclet)
    )


def test_unknown_law_is_refused() -> None:
    with pytest.raises(ValueError, match="law"):
        PileModel(alpha=2.64, peclet=55.0, theta_c_rad=0.14, tau_s=60.0, law="cubic")  # type: ignore[arg-type]


def test_relaxation_is_odd_in_theta() -> None:
    m = model(2.36)
    for th in (0.05, 0.3):
        assert m.evolve_rad(-th, 100.0) == pytest.approx(-m.evolve_rad(th, 100.0), abs=1e-15)
    assert m.evolve_rad(0.0, 1e5) == 0.0


@settings(max_examples=60, deadline=None)
@given(
    pe=st.floats(1.0, 2000.0),
    theta0_deg=st.floats(-60.0, 60.0).filter(lambda x: abs(x) > 1e-6),
    times=st.lists(st.floats(0.0, 2e5), min_size=2, max_size=30),
)
def test_theta_decreases_monotonically_and_stays_in_range(
    pe: float, theta0_deg: float, times: list[float]
) -> None:
    m = PileModel(alpha=2.64, peclet=pe, theta_c_rad=math.radians(8.0), tau_s=60.0)
    t = np.sort(np.asarray(times))
    th0 = math.radians(theta0_deg)
    mag = np.abs(m.curve_rad(t, th0))
    assert np.all(np.isfinite(mag))
    assert np.all(mag <= abs(th0) + 1e-15)
    assert np.all(mag >= 0)
    assert np.all(np.diff(mag) <= 1e-12)
    assert np.all(np.sign(m.curve_rad(t, th0)[mag > 0]) == np.sign(th0))


def test_evolve_composes_in_time() -> None:
    m = model(2.68)
    th0 = math.radians(25.0)
    once = m.evolve_rad(th0, 300.0)
    twice = m.evolve_rad(m.evolve_rad(th0, 7.5), 292.5)
    assert twice == pytest.approx(once, abs=1e-10)
