"""Physics of the creeping pile (see ``shared/specs/physics.md``).

Inside this module angles are **radians** and quantities are SI (m, kg, s, Pa·s, K); every
name carries its unit. The user-facing edges (protocol files, CLI, run files) speak degrees.

The model, for a pile angle θ to the horizontal (gravity), a = α·Pe:

* creep (|θ| ≤ θ_c), the Kramers law of the experiment, in tan θ (``law = "tan"``)::

      dθ/dt = −(1/τ) · e^{−a tan θ_c} · sinh(a tan θ)

  solved exactly by :func:`creep_theta_tan_rad` (the substitution u = tan θ turns it into
  the small-angle law with time scaled by 1 + u², see there), or its small-angle limit
  (``law = "small_angle"``, tan θ ≈ θ) with the closed-form solution
  ``tanh(aθ/2) = tanh(aθ₀/2)·e^{−kt}``, ``k = (a/τ)e^{−aθ_c}``, evaluated in a form that is
  finite and accurate for Pe from 1 to 2000 (:func:`creep_theta_rad`);
* fast avalanche (|θ| > θ_c), a documented **assumption** (spec §3): a dense flow that does
  not depend on Pe, as observed ("the fast avalanche regimes ... rather independent of
  Pe")::

      dθ/dt = −(1/τ_f)·(tan θ − tan θ_c)^n − r_c · (1 − (θ − θ_c)/w)²   (second term only
                                                                       for θ < θ_c + w)

  where r_c is the creep law's own rate at θ_c (the Kramers term with its forward barrier
  clipped at zero), handed over to the flow law across a transition of width
  w = ``fast_transition_rad`` (assumption, 0.1°), so that the law is continuous at θ_c and
  nothing explodes, while above θ_c + w the flow is the same for every bead size;
* the pile relaxes towards horizontal from either side: dθ/dt = −sign(θ)·R(|θ|).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

BOLTZMANN_J_K = 1.380649e-23
GRAVITY_M_S2 = 9.80665
"""Standard gravity g_n (the spec's table rounds it to 9.81). With it and T = 298.15 K
(25 °C) the experiment's Pe table is reproduced to its printed precision: 397, 55, 33, 19, 6
(397.40, 54.70, 32.89, 19.10, 6.12); with 9.81 and 298 K the 4.40 µm batch gives 397.7."""

SILICA_DENSITY_KG_M3 = 1850.0
WATER_DENSITY_KG_M3 = 1000.0
WATER_VISCOSITY_PA_S = 1.0e-3
"""Viscosity used by the spec's τ estimate (0.89e-3 at 25 °C; keep it a parameter)."""

ALPHA_DEFAULT = 2.64
THETA_C_WATER_DEG = 8.0
THETA_C_NACL_DEG = 15.0
NACL_REFERENCE_MOL_L = 1.0e-2
TAU_PREFACTOR_DEFAULT = 1.0
TAU_FAST_S_DEFAULT = 8.0
"""Fast-avalanche time scale (assumption): a pile tilted to 45° reaches θ_c + 1° in ≈ 25 s."""
N_FAST_DEFAULT = 1.0
FAST_TRANSITION_DEG_DEFAULT = 0.1
"""Width above θ_c over which the creep law's rate at θ_c is handed over to the flow law
(assumption), degrees; above θ_c + this width the fast regime does not depend on Pe."""
CreepLaw = Literal["tan", "small_angle"]
CREEP_LAWS: tuple[CreepLaw, ...] = ("tan", "small_angle")
LAW_DEFAULT: CreepLaw = "tan"
RICHARDSON_ZAKI_N = 5.0
RANDOM_CLOSE_PACKING = 0.6
"""Volume fraction of the settled pile (assumption), used for the suspension's φ."""

FloatArray = NDArray[np.float64]


def buoyant_mass_kg(diameter_m: float, delta_rho_kg_m3: float) -> float:
    """Buoyant mass m = (π/6) d³ Δρ of one bead, kg."""
    return math.pi / 6.0 * diameter_m**3 * delta_rho_kg_m3


def peclet_number(diameter_m: float, delta_rho_kg_m3: float, temperature_k: float) -> float:
    """Gravitational Péclet number Pe = m g d / (k_B T), dimensionless."""
    m = buoyant_mass_kg(diameter_m, delta_rho_kg_m3)
    return m * GRAVITY_M_S2 * diameter_m / (BOLTZMANN_J_K * temperature_k)


def peclet_range(peclet: float, diameter_um: float, diameter_sd_um: float) -> tuple[float, float]:
    """Pe at the diameter's spread, (Pe(d − sd), Pe(d + sd)): Pe ∝ d⁴ (mass d³ times lift d)."""
    return (
        peclet * ((diameter_um - diameter_sd_um) / diameter_um) ** 4,
        peclet * ((diameter_um + diameter_sd_um) / diameter_um) ** 4,
    )


def gravitational_length_m(
    diameter_m: float, delta_rho_kg_m3: float, temperature_k: float
) -> float:
    """l_g = k_B T / (m g) = d / Pe, the scale of the top beads' vertical jitter, m."""
    m = buoyant_mass_kg(diameter_m, delta_rho_kg_m3)
    return BOLTZMANN_J_K * temperature_k / (m * GRAVITY_M_S2)


def tau_s(
    drum_diameter_m: float,
    viscosity_pa_s: float,
    delta_rho_kg_m3: float,
    diameter_m: float,
    prefactor: float = TAU_PREFACTOR_DEFAULT,
) -> float:
    """Creep time scale τ = prefactor · D² η / (Δρ g d³), s (prefactor 1 by default)."""
    return (
        prefactor
        * drum_diameter_m**2
        * viscosity_pa_s
        / (delta_rho_kg_m3 * GRAVITY_M_S2 * diameter_m**3)
    )


def settling_speed_m_s(diameter_m: float, delta_rho_kg_m3: float, viscosity_pa_s: float) -> float:
    """Stokes settling speed of one bead v_s = Δρ g d² / (18 η), m/s."""
    return delta_rho_kg_m3 * GRAVITY_M_S2 * diameter_m**2 / (18.0 * viscosity_pa_s)


def hindered_settling_speed_m_s(
    diameter_m: float,
    delta_rho_kg_m3: float,
    viscosity_pa_s: float,
    volume_fraction: float,
    n_rz: float = RICHARDSON_ZAKI_N,
) -> float:
    """Richardson–Zaki hindered settling speed v_s (1 − φ)^n, m/s (assumption n ≈ 5)."""
    if not 0.0 <= volume_fraction < 1.0:
        raise ValueError(f"volume fraction must be in [0, 1), got {volume_fraction}")
    hindrance = float((1.0 - volume_fraction) ** n_rz)
    return settling_speed_m_s(diameter_m, delta_rho_kg_m3, viscosity_pa_s) * hindrance


def default_theta_c_deg(salt_mol_l: float) -> float | None:
    """θ_c the experiment measured for this salt concentration, degrees.

    8° in pure water and 15° in 1e-2 mol/L NaCl; ``None`` for any other concentration,
    for which the experiment gives no value (the protocol must then state θ_c).
    """
    if salt_mol_l == 0.0:
        return THETA_C_WATER_DEG
    if math.isclose(salt_mol_l, NACL_REFERENCE_MOL_L, rel_tol=1e-6):
        return THETA_C_NACL_DEG
    return None


def creep_rate_rad_s(
    theta_rad: ArrayLike, a: float, theta_c_rad: float, tau_s: float
) -> FloatArray:
    """Right-hand side of the small-angle creep law dθ/dt, rad/s (valid for |θ| ≤ θ_c).

    Computed as −(1/2τ)(e^{−a(θ_c−θ)} − e^{−a(θ_c+θ)}), which equals
    −(1/τ)e^{−aθ_c}sinh(aθ) without overflowing for large a.
    """
    th = np.asarray(theta_rad, dtype=np.float64)
    return -(np.exp(-a * (theta_c_rad - th)) - np.exp(-a * (theta_c_rad + th))) / (2.0 * tau_s)


def creep_rate_constant_per_s(a: float, theta_c_rad: float, tau_s: float) -> float:
    """k = (a/τ) e^{−aθ_c} of the exact creep solution, 1/s."""
    return a / tau_s * math.exp(-a * theta_c_rad)


def creep_theta_rad(
    t_s: ArrayLike, theta0_rad: float, a: float, theta_c_rad: float, tau_s: float
) -> FloatArray:
    """Exact solution of the creep law from θ(0) = θ₀, rad, for t ≥ 0.

    θ(t) = (2/a)·artanh(tanh(aθ₀/2)·e^{−kt}), evaluated through
    ε = 1 − y = −expm1(−kt) + e^{−kt}·2/(e^{a|θ₀|} + 1) and θ = (1/a)·ln((2 − ε)/ε),
    which stays finite and accurate when e^{−aθ_c} underflows towards 1e-64 (Pe ≈ 400)
    and tanh(aθ₀/2) rounds to 1. Odd in θ₀.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if np.any(t < 0):
        raise ValueError("creep_theta_rad is defined for t >= 0")
    if theta0_rad == 0.0:
        return np.zeros_like(t)
    sign = 1.0 if theta0_rad > 0 else -1.0
    x = a * abs(theta0_rad)
    # Work with ln ε so that Pe up to 2000 (e^{-aθ} below the smallest double) stays exact:
    # ε = −expm1(−kt) + e^{−kt}·2e^{−x}/(1 + e^{−x}).
    log_k = math.log(a / tau_s) - a * theta_c_rad
    with np.errstate(divide="ignore"):
        log_kt = log_k + np.log(t)
    kt = np.exp(np.minimum(log_kt, 700.0))
    # ln(−expm1(−kt)): ≈ ln(kt) when kt is tiny (kt itself may underflow).
    with np.errstate(divide="ignore", invalid="ignore"):  # np.where evaluates both branches
        log_first = np.where(log_kt < -30.0, log_kt + np.log1p(-0.5 * kt), np.log(-np.expm1(-kt)))
    log_second = -kt - x + math.log(2.0) - math.log1p(math.exp(-x))
    log_eps = np.logaddexp(log_first, log_second)
    eps = np.exp(log_eps)
    theta = (np.log(2.0 - eps) - log_eps) / a
    # The formula is exact; clip to the physically guaranteed interval [0, |θ₀|] to remove
    # the last-ulp overshoot of log().
    return np.asarray(sign * np.clip(theta, 0.0, abs(theta0_rad)), dtype=np.float64)


def _artanh_exp_scaled(x: FloatArray, shift: float) -> FloatArray:
    """e^{shift}·artanh(e^{−x}) for x > 0 without overflow (x may be large), elementwise."""
    with np.errstate(divide="ignore"):
        y = np.exp(-x)
        h = np.where(
            x > 18.0,
            1.0 + y * y / 3.0,  # artanh(y)/y to double precision for y < 1.6e-8
            0.5 * (np.log1p(y) - np.log(-np.expm1(-x))) / np.where(y > 0, y, 1.0),
        )
    return np.asarray(np.exp(shift - x) * h, dtype=np.float64)


def creep_time_small_angle_s(
    theta_rad: ArrayLike, theta0_rad: float, a: float, theta_c_rad: float, tau_s: float
) -> FloatArray:
    """Time the small-angle creep law takes from θ₀ down to θ (0 < θ ≤ θ₀), s.

    The inverse of :func:`creep_theta_rad`:
    t = (2τ/a)·[e^{a(θ_c−θ)}·h(e^{−aθ}) − e^{a(θ_c−θ₀)}·h(e^{−aθ₀})], h(y) = artanh(y)/y,
    which is ln(tanh(aθ₀/2)/tanh(aθ/2))/k written so that it is finite for large a.
    Magnitudes are used (the law is odd); θ = 0 takes forever (inf).
    """
    th = np.abs(np.asarray(theta_rad, dtype=np.float64))
    th0 = abs(theta0_rad)
    x = np.maximum(a * th, 1e-300)
    with np.errstate(over="ignore"):
        first = _artanh_exp_scaled(x, a * theta_c_rad)
    second = float(_artanh_exp_scaled(np.array(max(a * th0, 1e-300)), a * theta_c_rad))
    out = 2.0 * tau_s / a * (first - second)
    return np.asarray(np.where(th > 0, np.maximum(out, 0.0), np.inf), dtype=np.float64)


_GL8_X, _GL8_W = np.polynomial.legendre.leggauss(8)


def _tan_correction_s(u: FloatArray, u0: float, a: float, u_c: float, tau_s: float) -> FloatArray:
    """D(u) = ∫_u^{u₀} u'²/(1+u'²) · 2τ e^{a(u_c−u')}/(1 − e^{−2au'}) du', s (elementwise).

    The time the small-angle law in u spends between u and u₀, times u'²/(1+u'²): what the
    factor 1 + u² of the tan law saves. Composite 8-point Gauss–Legendre panels at most 1/a
    wide, over which the integrand changes by at most a factor e (accurate to rounding).
    """
    u = np.asarray(u, dtype=np.float64)
    span = np.maximum(u0 - u, 0.0)
    n_panels = int(min(max(math.ceil(a * float(np.max(span, initial=0.0))), 2), 512))
    edges = u[..., None] + span[..., None] * np.linspace(0.0, 1.0, n_panels + 1)
    half = 0.5 * (edges[..., 1:] - edges[..., :-1])
    mid = 0.5 * (edges[..., 1:] + edges[..., :-1])
    nodes = mid[..., None] + half[..., None] * _GL8_X
    w = nodes * nodes / (1.0 + nodes * nodes)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        body = 2.0 * tau_s * np.exp(a * (u_c - nodes)) / -np.expm1(-2.0 * a * nodes)
        f = np.where(nodes > 0, w * body, 0.0)
        panels = np.where(half > 0, half * np.sum(_GL8_W * f, axis=-1), 0.0)
    return np.asarray(np.sum(panels, axis=-1), dtype=np.float64)


def creep_time_tan_s(
    theta_rad: ArrayLike, theta0_rad: float, a: float, theta_c_rad: float, tau_s: float
) -> FloatArray:
    """Time the tan-law creep takes from θ₀ down to θ (0 < θ ≤ θ₀), s (magnitudes).

    With u = tan θ the law reads du/dt = −(1 + u²)·(1/τ)e^{−au_c} sinh(au): the small-angle
    law in u with time scaled by 1 + u². So t(u) = s(u) − D(u), where s is the small-angle
    time (:func:`creep_time_small_angle_s` in u) and D its share u²/(1 + u²) saved by the
    faster clock (:func:`_tan_correction_s`).
    """
    th = np.abs(np.asarray(theta_rad, dtype=np.float64))
    u, u0, u_c = np.tan(th), math.tan(abs(theta0_rad)), math.tan(theta_c_rad)
    s = creep_time_small_angle_s(u, u0, a, u_c, tau_s)
    d = _tan_correction_s(np.minimum(u, u0), u0, a, u_c, tau_s)
    with np.errstate(invalid="ignore"):  # inf − inf where the pile never gets there
        return np.asarray(np.where(np.isfinite(s), np.maximum(s - d, 0.0), np.inf), np.float64)


def creep_theta_tan_rad(
    t_s: ArrayLike, theta0_rad: float, a: float, theta_c_rad: float, tau_s: float
) -> FloatArray:
    """Exact solution of the tan-law creep dθ/dt = −(1/τ)e^{−a tanθ_c} sinh(a tanθ), rad.

    In u = tan θ the law is the small-angle law with a clock running 1 + u² times faster
    (see :func:`creep_time_tan_s`): u(t) = U(s(t)), U the closed-form small-angle solution
    (:func:`creep_theta_rad` in u) and s the small-angle time, which solves
    s − D(U(s)) = t. g(s) = s − D − t is increasing and convex with g′ = 1/(1 + U²), so
    Newton's method from the upper bound s = t(1 + u₀²) converges monotonically (to
    rounding in a few steps). Odd in θ₀; t ≥ 0.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if np.any(t < 0):
        raise ValueError("creep_theta_tan_rad is defined for t >= 0")
    if theta0_rad == 0.0:
        return np.zeros_like(t)
    sign = 1.0 if theta0_rad > 0 else -1.0
    u0, u_c = math.tan(abs(theta0_rad)), math.tan(theta_c_rad)
    s = t * (1.0 + u0 * u0)
    u = creep_theta_rad(s, u0, a, u_c, tau_s)
    for _ in range(30):
        g = s - _tan_correction_s(u, u0, a, u_c, tau_s) - t
        step = g * (1.0 + u * u)
        s = np.maximum(s - step, t)
        u = creep_theta_rad(s, u0, a, u_c, tau_s)
        if np.all(np.abs(step) <= 1e-15 * np.maximum(s, 1e-300)):
            break
    return np.asarray(sign * np.arctan(u), dtype=np.float64)


def creep_theta_large_pe_rad(
    t_s: ArrayLike, a: float, theta_c_rad: float, tau_s: float, theta0_rad: float | None = None
) -> FloatArray:
    """Large-Pe, intermediate-time form θ ≈ θ₀ − (1/a)·ln(1 + a t e^{a(θ₀−θ_c)}/(2τ)), rad.

    With θ₀ = θ_c (the default, creep after a fast avalanche) this is the spec's
    θ_c − (1/a) ln(1 + a t/(2τ)): logarithmic in time with slope −1/a per e-fold.
    """
    th0 = theta_c_rad if theta0_rad is None else theta0_rad
    t = np.asarray(t_s, dtype=np.float64)
    return np.asarray(
        th0 - np.log1p(a * t * math.exp(a * (th0 - theta_c_rad)) / (2.0 * tau_s)) / a,
        dtype=np.float64,
    )


def log_slope_rad_per_decade(a: float) -> float:
    """Asymptotic log-regime slope dθ/d log₁₀ t = −ln 10 / (αPe), rad per decade."""
    return -math.log(10.0) / a


def log_slope_deg_per_decade(alpha: float, peclet: float) -> float:
    """Asymptotic log-regime slope −ln 10 / (αPe), in degrees per decade of time."""
    return math.degrees(log_slope_rad_per_decade(alpha * peclet))


# Gauss–Legendre nodes for the fast-phase time integral (fixed order, composite panels).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)


def creep_theta_law_rad(
    law: CreepLaw, t_s: ArrayLike, theta0_rad: float, a: float, theta_c_rad: float, tau_s: float
) -> FloatArray:
    """Exact creep solution of ``law`` ("tan" or "small_angle") from θ₀, rad."""
    if law == "tan":
        return creep_theta_tan_rad(t_s, theta0_rad, a, theta_c_rad, tau_s)
    return creep_theta_rad(t_s, theta0_rad, a, theta_c_rad, tau_s)


def creep_time_law_s(
    law: CreepLaw,
    theta_rad: ArrayLike,
    theta0_rad: float,
    a: float,
    theta_c_rad: float,
    tau_s: float,
) -> FloatArray:
    """Time the creep of ``law`` takes from θ₀ down to θ, s (inf for θ = 0)."""
    if law == "tan":
        return creep_time_tan_s(theta_rad, theta0_rad, a, theta_c_rad, tau_s)
    return creep_time_small_angle_s(theta_rad, theta0_rad, a, theta_c_rad, tau_s)


@dataclass(frozen=True)
class PileModel:
    """The full relaxation law of one pile: fast avalanche above θ_c, exact creep below.

    Attributes are SI/radians. ``law`` is the creep law ("tan", the experiment's, or its
    "small_angle" limit); ``tau_fast_s`` and ``n_fast`` the flow law, ``fast_transition_rad``
    the hand-over width above θ_c (see the module docstring). Build one from a protocol with
    :func:`labctl.protocol.pile_model` or directly from particle properties with
    :meth:`from_particles`.
    """

    alpha: float
    peclet: float
    theta_c_rad: float
    tau_s: float
    tau_fast_s: float = TAU_FAST_S_DEFAULT
    n_fast: float = N_FAST_DEFAULT
    law: CreepLaw = LAW_DEFAULT
    fast_transition_rad: float = math.radians(FAST_TRANSITION_DEG_DEFAULT)

    def __post_init__(self) -> None:
        if self.law not in CREEP_LAWS:
            raise ValueError(f"law must be one of {CREEP_LAWS}, got {self.law!r}")
        if not self.fast_transition_rad > 0:
            raise ValueError("fast_transition_rad must be > 0")

    @property
    def a(self) -> float:
        """Barrier coefficient a = α·Pe (dimensionless, per unit of tan θ or of θ)."""
        return self.alpha * self.peclet

    @classmethod
    def from_particles(
        cls,
        *,
        diameter_m: float,
        delta_rho_kg_m3: float,
        temperature_k: float,
        drum_diameter_m: float,
        viscosity_pa_s: float = WATER_VISCOSITY_PA_S,
        alpha: float = ALPHA_DEFAULT,
        theta_c_rad: float = math.radians(THETA_C_WATER_DEG),
        tau_prefactor: float = TAU_PREFACTOR_DEFAULT,
        tau_fast_s: float = TAU_FAST_S_DEFAULT,
        n_fast: float = N_FAST_DEFAULT,
        law: CreepLaw = LAW_DEFAULT,
        fast_transition_rad: float = math.radians(FAST_TRANSITION_DEG_DEFAULT),
    ) -> PileModel:
        """Model for one particle batch in one drum geometry."""
        return cls(
            alpha=alpha,
            peclet=peclet_number(diameter_m, delta_rho_kg_m3, temperature_k),
            theta_c_rad=theta_c_rad,
            tau_s=tau_s(
                drum_diameter_m, viscosity_pa_s, delta_rho_kg_m3, diameter_m, tau_prefactor
            ),
            tau_fast_s=tau_fast_s,
            n_fast=n_fast,
            law=law,
            fast_transition_rad=fast_transition_rad,
        )

    def _barrier(self, mag_rad: FloatArray | float) -> FloatArray:
        """The creep law's variable: tan θ ("tan") or θ ("small_angle")."""
        x = np.asarray(mag_rad, dtype=np.float64)
        return np.asarray(np.tan(x) if self.law == "tan" else x, dtype=np.float64)

    @property
    def rate_at_theta_c_rad_s(self) -> float:
        """r_c = (1/2τ)(1 − e^{−2a x_c}), the creep law's speed at θ_c, rad/s."""
        x_c = float(self._barrier(self.theta_c_rad))
        return -math.expm1(-2.0 * self.a * x_c) / (2.0 * self.tau_s)

    def rate_rad_s(self, theta_rad: ArrayLike) -> FloatArray:
        """dθ/dt of the full model, rad/s (odd in θ; continuous at ±θ_c)."""
        th = np.asarray(theta_rad, dtype=np.float64)
        mag = np.abs(th)
        return np.asarray(-np.sign(th) * self._relax_speed(mag), dtype=np.float64)

    def _relax_speed(self, mag_rad: FloatArray) -> FloatArray:
        """R(|θ|) ≥ 0, rad/s."""
        a, tc, tau = self.a, self.theta_c_rad, self.tau_s
        x = self._barrier(np.minimum(mag_rad, tc))
        x_c = float(self._barrier(tc))
        creep = (np.exp(-a * (x_c - x)) - np.exp(-a * (x_c + x))) / (2.0 * tau)
        excess = np.maximum(np.tan(np.minimum(mag_rad, 1.5)) - math.tan(tc), 0.0)
        hand_over = np.clip(1.0 - (mag_rad - tc) / self.fast_transition_rad, 0.0, 1.0) ** 2
        fast = excess**self.n_fast / self.tau_fast_s + self.rate_at_theta_c_rad_s * hand_over
        return np.asarray(np.where(mag_rad > tc, fast, creep), dtype=np.float64)

    def creep_rad(self, t_s: ArrayLike, theta0_rad: float) -> FloatArray:
        """The creep law's exact solution from θ₀ (|θ₀| ≤ θ_c), rad, at ``t_s`` ≥ 0 s."""
        return creep_theta_law_rad(self.law, t_s, theta0_rad, self.a, self.theta_c_rad, self.tau_s)

    def creep_time_s(self, theta_rad: ArrayLike, theta0_rad: float) -> FloatArray:
        """Time the creep takes from θ₀ down to θ (magnitudes, |θ| ≤ |θ₀| ≤ θ_c), s."""
        return creep_time_law_s(
            self.law, theta_rad, theta0_rad, self.a, self.theta_c_rad, self.tau_s
        )

    def fast_phase_duration_s(self, theta0_rad: float) -> float:
        """Time the fast avalanche takes from |θ₀| > θ_c down to θ_c, s (0 if |θ₀| ≤ θ_c)."""
        mag = abs(theta0_rad)
        if mag <= self.theta_c_rad:
            return 0.0
        return float(self._time_between_many(mag, np.array([self.theta_c_rad]))[0])

    def time_to_reach_s(self, theta_rad: ArrayLike, theta0_rad: float) -> FloatArray:
        """Time from θ₀ until |θ| first reaches each |θ| ≤ |θ₀| given, s (inf: never)."""
        target = np.abs(np.asarray(theta_rad, dtype=np.float64))
        mag0 = abs(theta0_rad)
        tc = self.theta_c_rad
        out = np.full(target.shape, math.inf)
        flat_t, flat_out = target.reshape(-1), out.reshape(-1)
        fast = flat_t > tc
        if np.any(fast):
            flat_out[fast] = self._time_between_many(mag0, np.minimum(flat_t[fast], mag0))
        slow = ~fast & (flat_t > 0)
        if np.any(slow):
            start = min(mag0, tc)
            flat_out[slow] = self.fast_phase_duration_s(mag0) + self.creep_time_s(
                np.minimum(flat_t[slow], start), start
            )
        return out

    def evolve_rad(self, theta0_rad: float, duration_s: float) -> float:
        """θ after ``duration_s`` seconds of relaxation from θ₀, rad (exact creep below θ_c)."""
        if duration_s < 0:
            raise ValueError(f"duration must be >= 0, got {duration_s}")
        sign = 1.0 if theta0_rad >= 0 else -1.0
        mag = abs(theta0_rad)
        tc = self.theta_c_rad
        if mag > tc:
            t_fast = self.fast_phase_duration_s(mag)
            if duration_s < t_fast:
                return sign * self._invert_fast(mag, duration_s)
            duration_s -= t_fast
            mag = tc
        return sign * float(self.creep_rad(duration_s, mag))

    def _invert_fast(self, mag0_rad: float, t_s: float) -> float:
        """|θ| at time t < fast-phase duration (see :meth:`_invert_fast_many`)."""
        return float(self._invert_fast_many(mag0_rad, np.array([t_s]))[0])

    def _time_between_many(self, hi_rad: float, lo_rad: FloatArray) -> FloatArray:
        """∫_{lo}^{hi} dθ / R(θ) for each lower limit θ_c ≤ lo ≤ hi (fast regime), s.

        Split at θ_c + w, where the hand-over ends; each part by composite Gauss–Legendre
        panels geometric in the distance to θ_c, which resolve the slow end near θ_c."""
        tc, w = self.theta_c_rad, self.fast_transition_rad
        lo = np.clip(np.asarray(lo_rad, dtype=np.float64), tc, hi_rad)
        knee = tc + w
        below = self._geometric_quadrature(lo, np.minimum(np.full(lo.shape, hi_rad), knee))
        above = self._geometric_quadrature(np.maximum(lo, knee), np.full(lo.shape, hi_rad))
        return np.asarray(below + above, dtype=np.float64)

    def _geometric_quadrature(self, lo: FloatArray, hi: FloatArray) -> FloatArray:
        """∫_{lo}^{hi} dθ / R(θ) (0 where hi ≤ lo), panels geometric in θ − θ_c, s."""
        tc = self.theta_c_rad
        d_hi = np.maximum(hi - tc, 0.0)
        d_lo = np.clip(lo - tc, 0.0, d_hi)
        floor = np.maximum(d_hi * 1e-9, 1e-15)
        start = np.maximum(d_lo, floor)[:, None]
        frac = np.linspace(0.0, 1.0, 17)[None, :]
        edges = start * (np.maximum(d_hi[:, None], start) / start) ** frac
        edges[:, 0] = d_lo
        p0, p1 = edges[:, :-1], edges[:, 1:]
        half = 0.5 * (p1 - p0)
        nodes = tc + p0[..., None] + half[..., None] * (_GL_X + 1.0)
        speed = self._relax_speed(nodes)
        return np.asarray(np.sum(half * np.sum(_GL_W / speed, axis=-1), axis=-1))

    def _invert_fast_many(self, mag0_rad: float, t_s: FloatArray) -> FloatArray:
        """|θ| at many times within the fast phase, by vectorised safeguarded Newton."""
        lo = np.full(t_s.shape, self.theta_c_rad)
        hi = np.full(t_s.shape, mag0_rad)
        speed0 = float(self._relax_speed(np.array(mag0_rad)))
        th = np.clip(mag0_rad - speed0 * t_s, lo, hi)
        for _ in range(60):
            f = self._time_between_many(mag0_rad, th) - t_s
            step = f * self._relax_speed(th)
            done = np.abs(step) < 1e-13
            if np.all(done | (hi - lo < 1e-13)):
                break
            lo = np.where(f > 0, th, lo)
            hi = np.where(f > 0, hi, th)
            cand = th + step
            ok = (cand >= lo) & (cand <= hi)
            th = np.where(done, th, np.where(ok, cand, 0.5 * (lo + hi)))
        return th

    def curve_rad(self, t_s: ArrayLike, theta0_rad: float) -> FloatArray:
        """θ(t) at each time of ``t_s`` (seconds since the tilt), rad."""
        t = np.asarray(t_s, dtype=np.float64)
        out = np.empty(t.shape, dtype=np.float64)
        flat_t, flat_out = t.reshape(-1), out.reshape(-1)
        sign = 1.0 if theta0_rad >= 0 else -1.0
        mag = abs(theta0_rad)
        t_fast = self.fast_phase_duration_s(mag)
        creep_mask = flat_t >= t_fast
        start = min(mag, self.theta_c_rad)
        flat_out[creep_mask] = sign * self.creep_rad(flat_t[creep_mask] - t_fast, start)
        fast = ~creep_mask
        if np.any(fast):
            flat_out[fast] = sign * self._invert_fast_many(mag, flat_t[fast])
        return out

    def log_slope_deg_per_decade(self) -> float:
        """Asymptotic creep slope near θ_c, degrees per decade of time: −ln 10/(αPe),
        times cos²θ_c for the tan law (dθ = du·cos²θ)."""
        factor = math.cos(self.theta_c_rad) ** 2 if self.law == "tan" else 1.0
        return math.degrees(log_slope_rad_per_decade(self.a)) * factor
