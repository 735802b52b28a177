"""α, θ_c and τ the way the experiment determines them, knowing nothing of the simulator.

The experiment's procedure for α: model curves of the creep law started at θ_c, their
slopes in the logarithmic regime, compared with the measured slopes. Here, per drum:

* the **creep window** (:func:`creep_window`) starts once the fast avalanche is well over
  (t ≥ ``LOG_START_FACTOR`` · t_c, t_c the onset the two-law fit found) and ends where |θ|
  first falls below ``FLOOR_FRACTION`` · θ_c (the exponential end of the creep). Over it,
  two straight lines: θ against log₁₀ t (the creep slope the experiment plots, its
  Fig. 4c) and θ against log₁₀(t − t_c), the time since the creep began;
* the **model slope** (:func:`model_slope_deg_per_decade`) is the slope of the tan-law
  creep θ(t) started at θ_c, against log₁₀ t, over the same range of angles as the window.
  The law depends on time only through t/τ, so a range of angles fixes the curve's piece
  whatever τ is, and its slope against log t does not depend on τ; nothing of the fast
  avalanche enters. α of the drum solves model slope = measured slope
  (:func:`alpha_from_slope`).

Intervals. α of a batch is the mean of ln α over its accepted drums, with the standard
error of that mean (Student t) and the Péclet number's uncertainty: Pe ∝ d⁴, so a diameter
known to ±σ_d gives ln Pe ± 4σ_d/d, and since the slopes fix αPe, ln α inherits it
(:func:`batch_alpha`). The joint α (:func:`joint_alpha`) is the weighted mean of the batches'
ln α with both errors (the Pe error is independent between batches), rescaled when their
scatter exceeds them. Batches whose creep is over within a decade of the fast phase (low
Pe: the measurable window is the tail of the fast phase and the exponential end, there is no
logarithmic regime) are left out by default, with the reason.

τ by the experiment's comparison of times to flat (:func:`tau_from_flat`): the time the
pile takes from θ_c to the flat threshold, measured, over the model's time for the same
angles in units of τ.

Robust summaries (:func:`robust_summary`): drums whose value lies more than
``OUTLIER_Z`` robust standard deviations (1.4826 · MAD) from the median are outliers.

Angles in degrees, times in seconds at every edge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from labctl.physics import CreepLaw, creep_time_law_s

FloatArray = NDArray[np.float64]

LOG_START_FACTOR = 3.0
"""The creep window starts at this multiple of the onset time t_c."""
FLOOR_FRACTION = 0.2
"""The creep window ends where |θ| first falls below this fraction of θ_c."""
MIN_WINDOW_POINTS = 6
END_POINTS = 7
"""Points at each end of a creep window that fix its end angles."""
MIN_CREEP_DECADES = 1.0
"""A batch needs its creep to last this many decades beyond the onset (t_floor ≥ 10 t_c)
for its slope to be a logarithmic-regime slope."""
OUTLIER_Z = 4.0
MODEL_LEVELS = 160
"""Angles at which the model curve is evaluated over a window."""

_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179)
"""Two-sided 95 % Student t quantiles for 1–12 degrees of freedom (1.96 beyond ~60)."""


def t95(dof: int) -> float:
    """Two-sided 95 % quantile of Student's t with ``dof`` degrees of freedom."""
    if dof < 1:
        return math.inf
    if dof <= len(_T95):
        return _T95[dof - 1]
    return 1.96 + 2.4 / dof  # within 0.3 % of the exact quantile for dof > 12


@dataclass(frozen=True)
class CreepWindow:
    """One drum's creep window and the two straight lines over it.

    ``slope_deg_per_decade`` against log₁₀ t (t since the tilt), ``onset_slope_deg_per_decade``
    against log₁₀(t − t_c); σ of each from the residuals; ``theta_from_deg`` and
    ``theta_to_deg`` θ at the window's ends from lines through its first and last points
    (signed)."""

    t_from_s: float
    t_to_s: float
    n_points: int
    slope_deg_per_decade: float
    sigma_deg_per_decade: float
    onset_slope_deg_per_decade: float
    onset_sigma_deg_per_decade: float
    theta_from_deg: float
    theta_to_deg: float


def _line(x: FloatArray, y: FloatArray) -> tuple[float, float, float]:
    """Least-squares line y = c + s·x: (c, s, σ of s)."""
    xm = float(x.mean())
    dx = x - xm
    sxx = float(dx @ dx)
    s = float(dx @ (y - y.mean())) / sxx
    c = float(y.mean()) - s * xm
    resid = y - (c + s * x)
    dof = max(x.size - 2, 1)
    return c, s, math.sqrt(float(resid @ resid) / dof / sxx)


def creep_window(
    t_s: ArrayLike,
    theta_deg: ArrayLike,
    t_c_s: float,
    theta_c_deg: float,
    start_factor: float = LOG_START_FACTOR,
    floor_fraction: float = FLOOR_FRACTION,
) -> CreepWindow | str:
    """The creep window of one drum (see the module docstring), or why there is none."""
    t = np.asarray(t_s, dtype=np.float64)
    th = np.asarray(theta_deg, dtype=np.float64)
    good = np.isfinite(t) & np.isfinite(th) & (t > 0)
    t, th = t[good], th[good]
    start = max(start_factor * t_c_s, float(t[0]) if t.size else 0.0)
    after = t >= start
    below = np.abs(th) < floor_fraction * theta_c_deg
    first_below = np.flatnonzero(after & below)
    end = float(t[first_below[0]]) if first_below.size else math.inf
    sel = after & (t < end) & (t > t_c_s)
    n = int(sel.sum())
    if n < MIN_WINDOW_POINTS:
        return (
            f"creep window: {n} points between {start_factor:g} t_c = {start:.3g} s and the "
            f"pile's fall below {floor_fraction:g} θ_c (need {MIN_WINDOW_POINTS})"
        )
    tw, yw = t[sel], th[sel]
    _, slope, sigma = _line(np.log10(tw), yw)
    xo = np.log10(tw - t_c_s)
    _, onset_slope, onset_sigma = _line(xo, yw)
    # The window's end angles from a line through the END_POINTS points at each end, in
    # log(t − t_c): less noisy than one frame, and true to a curve that bends (low Pe),
    # where the window's straight line would not be.
    k = min(END_POINTS, n // 3)
    ends = [
        float(np.polyval(np.polyfit(xo[sl], yw[sl], 2), x))
        for sl, x in ((slice(0, k), float(xo[0])), (slice(n - k, n), float(xo[-1])))
    ]
    return CreepWindow(
        t_from_s=float(tw[0]),
        t_to_s=float(tw[-1]),
        n_points=n,
        slope_deg_per_decade=slope,
        sigma_deg_per_decade=sigma,
        onset_slope_deg_per_decade=onset_slope,
        onset_sigma_deg_per_decade=onset_sigma,
        theta_from_deg=float(ends[0]),
        theta_to_deg=float(ends[1]),
    )


def model_slope_deg_per_decade(
    alpha: float,
    peclet: float,
    theta_c_deg: float,
    theta_from_deg: float,
    theta_to_deg: float,
    law: CreepLaw = "tan",
) -> float:
    """Slope dθ/d log₁₀ t of the creep law started at θ_c, between two angles, deg/decade.

    The curve is evaluated in units of τ at ``MODEL_LEVELS`` angles, resampled evenly in
    log t (as log-spaced frames weigh a measured line) and fitted with a straight line.
    Signed like ``theta_from_deg``. Raises ``ValueError`` for an empty range.
    """
    sign = 1.0 if theta_from_deg >= 0 else -1.0
    tc = math.radians(theta_c_deg)
    hi = min(math.radians(abs(theta_from_deg)), tc * (1.0 - 1e-9))
    lo = math.radians(abs(theta_to_deg))
    if not 0.0 < lo < hi:
        raise ValueError(f"no creep between {theta_from_deg:g}° and {theta_to_deg:g}°")
    levels = np.linspace(hi, lo, MODEL_LEVELS)
    x = np.log10(creep_time_law_s(law, levels, tc, alpha * peclet, tc, 1.0))
    if not np.all(np.isfinite(x)):
        raise ValueError(
            f"the creep at αPe = {alpha * peclet:.3g} does not reach {theta_to_deg:g}°"
        )
    grid = np.linspace(float(x[0]), float(x[-1]), MODEL_LEVELS)
    y = np.interp(grid, x, np.degrees(levels))
    return sign * _line(grid, y)[1]


def alpha_from_slope(
    slope_deg_per_decade: float,
    peclet: float,
    theta_c_deg: float,
    theta_from_deg: float,
    theta_to_deg: float,
    law: CreepLaw = "tan",
) -> float:
    """α at which the model's slope over the window's angles equals the measured one.

    Solves ln|s_model(α)| = ln|s| in ln α by the secant method (the slope is nearly ∝ 1/α,
    so the first step from the logarithmic-regime asymptote −ln 10 cos²θ/(αPe) is almost
    exact), falling back to bisection once the root is bracketed. Raises ``ValueError`` when
    the slope points away from flat or no α in (1e-3, 1e3) gives it.
    """
    s = abs(slope_deg_per_decade)
    if s <= 0 or (slope_deg_per_decade > 0) == (theta_from_deg > 0):
        raise ValueError("the creep slope must point towards flat")
    theta_mid = math.radians(0.5 * (abs(theta_from_deg) + abs(theta_to_deg)))

    def g(x: float) -> float:
        try:
            model = model_slope_deg_per_decade(
                math.exp(x), peclet, theta_c_deg, theta_from_deg, theta_to_deg, law
            )
        except ValueError:
            return -50.0  # so large an α that the creep never gets there: far too shallow
        return math.log(abs(model)) - math.log(s)

    lo_x, hi_x = math.log(1e-3), math.log(1e3)
    x0 = math.log(math.degrees(math.log(10.0) * math.cos(theta_mid) ** 2) / (peclet * s))
    x0 = min(max(x0, lo_x), hi_x)
    g0 = g(x0)
    x1 = min(max(x0 + g0, lo_x), hi_x)
    g1 = g(x1)
    bracket: tuple[float, float] | None = None
    for _ in range(60):
        if abs(g1) < 1e-10:
            return math.exp(x1)
        if g0 * g1 < 0:
            bracket = (min(x0, x1), max(x0, x1))
        x2 = x1 - g1 * (x1 - x0) / (g1 - g0) if g1 != g0 else x1 + g1
        if bracket is not None and not bracket[0] < x2 < bracket[1]:
            x2 = 0.5 * (bracket[0] + bracket[1])
        if not lo_x <= x2 <= hi_x:
            raise ValueError("no α in (1e-3, 1e3) gives this slope")
        x0, g0, x1, g1 = x1, g1, x2, g(x2)
        if bracket is not None:
            a, b = bracket
            bracket = (x1, b) if (g(a) > 0) == (g1 > 0) else (a, x1)
    raise ValueError("α does not settle for this slope")


def peclet_sigma_log(diameter_um: float, diameter_sd_um: float) -> float:
    """σ of ln Pe from the diameter's spread: Pe ∝ d⁴, so 4 σ_d / d."""
    return 4.0 * diameter_sd_um / diameter_um


@dataclass(frozen=True)
class RobustSummary:
    """Mean of the values that are not outliers, their sample sd, the 95 % interval of the
    mean (Student t), how many were used, and the indices (into the values given) left out
    as outliers."""

    mean: float
    sd: float
    ci95: tuple[float, float]
    n: int
    outliers: tuple[int, ...]

    @property
    def sem(self) -> float:
        """Standard error of the mean (NaN with fewer than two values)."""
        return self.sd / math.sqrt(self.n) if self.n > 1 else math.nan


EMPTY = RobustSummary(math.nan, math.nan, (math.nan, math.nan), 0, ())


def robust_summary(
    values: Sequence[float | None], floor: float = 0.0, z: float = OUTLIER_Z
) -> RobustSummary:
    """Summary of ``values`` (None/NaN skipped) without the outliers.

    An outlier is more than ``z`` robust standard deviations (1.4826 · median absolute
    deviation, at least ``floor``) from the median.
    """
    idx = [i for i, v in enumerate(values) if v is not None and math.isfinite(v)]
    if not idx:
        return EMPTY
    v = np.array([values[i] for i in idx], dtype=np.float64)
    med = float(np.median(v))
    spread = max(1.4826 * float(np.median(np.abs(v - med))), floor)
    out = (
        np.abs(v - med) > z * spread if v.size >= 3 and spread > 0 else np.zeros(v.size, dtype=bool)
    )
    kept = v[~out]
    mean = float(kept.mean())
    sd = float(kept.std(ddof=1)) if kept.size > 1 else math.nan
    half = t95(kept.size - 1) * sd / math.sqrt(kept.size) if kept.size > 1 else math.nan
    return RobustSummary(
        mean,
        sd,
        (mean - half, mean + half),
        int(kept.size),
        tuple(idx[k] for k in np.flatnonzero(out)),
    )


@dataclass(frozen=True)
class AlphaEstimate:
    """α of one batch (or joint): value, 95 % interval, σ of ln α from the drums' scatter
    and from the Péclet number, how many drums (or batches) it rests on."""

    value: float
    ci95: tuple[float, float]
    sigma_log_stat: float
    sigma_log_peclet: float
    n: int

    @property
    def sigma_log(self) -> float:
        """Total σ of ln α."""
        return math.hypot(self.sigma_log_stat, self.sigma_log_peclet)


def batch_alpha(alphas: Sequence[float], sigma_log_peclet: float) -> AlphaEstimate | None:
    """α of one batch from its drums' α (outliers already removed); None without any.

    ln α: the drums' mean, with Student-t × standard error (the scatter between drums) and
    the Péclet number's σ (common to all drums of the batch) added in quadrature.
    """
    v = np.log(np.asarray([a for a in alphas if a > 0 and math.isfinite(a)], dtype=np.float64))
    if v.size == 0:
        return None
    mean = float(v.mean())
    if v.size > 1:
        sem = float(v.std(ddof=1)) / math.sqrt(v.size)
        stat95 = t95(v.size - 1) * sem
    else:
        sem, stat95 = math.nan, math.inf
    half = math.hypot(stat95, 1.96 * sigma_log_peclet)
    return AlphaEstimate(
        math.exp(mean),
        (math.exp(mean - half), math.exp(mean + half)),
        sem,
        sigma_log_peclet,
        int(v.size),
    )


@dataclass(frozen=True)
class JointAlpha:
    """α across batches: value, 95 % interval, χ² of the batches about it, the batches
    used and the ones left out (label, reason)."""

    value: float
    ci95: tuple[float, float]
    chi2: float
    used: tuple[str, ...]
    excluded: tuple[tuple[str, str], ...]

    @property
    def n_batches(self) -> int:
        return len(self.used)


def joint_alpha(
    batches: Sequence[tuple[str, AlphaEstimate]], excluded: Sequence[tuple[str, str]] = ()
) -> JointAlpha | None:
    """Weighted mean of the batches' ln α (weights 1/σ², σ from the drums and from Pe).

    None with fewer than two batches. The interval is ±1.96 σ of the weighted mean, scaled
    by √(χ²/(N − 1)) when the batches scatter more than their σ allow.
    """
    usable = [(k, e) for k, e in batches if math.isfinite(e.sigma_log) and e.sigma_log > 0]
    if len(usable) < 2:
        return None
    ln = np.array([math.log(e.value) for _, e in usable])
    w = np.array([1.0 / e.sigma_log**2 for _, e in usable])
    mean = float(w @ ln / w.sum())
    chi2 = float(w @ (ln - mean) ** 2)
    sigma = math.sqrt(1.0 / float(w.sum())) * math.sqrt(max(1.0, chi2 / (len(usable) - 1)))
    half = 1.96 * sigma
    return JointAlpha(
        math.exp(mean),
        (math.exp(mean - half), math.exp(mean + half)),
        chi2,
        tuple(k for k, _ in usable),
        tuple(excluded),
    )


def tau_from_flat(
    t_flat_s: float,
    t_c_s: float,
    a: float,
    theta_c_deg: float,
    threshold_deg: float,
    law: CreepLaw = "tan",
) -> float | None:
    """τ from the time the pile took from θ_c (at t_c) to the flat threshold, s.

    The model's time from θ_c to ``threshold_deg`` is ŝ·τ (the law depends on t/τ only), so
    τ = (t_flat − t_c)/ŝ. None when the threshold is not below θ_c or the times are not
    ordered."""
    if not 0 < threshold_deg < theta_c_deg or t_flat_s <= t_c_s:
        return None
    tc = math.radians(theta_c_deg)
    unit = float(creep_time_law_s(law, np.array([math.radians(threshold_deg)]), tc, a, tc, 1.0)[0])
    if not (math.isfinite(unit) and unit > 0):
        return None
    return (t_flat_s - t_c_s) / unit
