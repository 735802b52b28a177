"""Simple fits of θ(t) curves: the straight-line hinge and the time to flat.

Everything here works on arrays (times in seconds since the tilt ended, angles in degrees)
and never on simulation truth, so simulated and real runs are analysed the same way.

* :func:`two_regime_fit` — θ vs log₁₀ t as two straight lines joined at a break: the fast
  avalanche (steep) and the creep (shallow). θ at the break is a rough θ_c (shown beside
  the two-law fit of :mod:`labctl.analysis.onset` for comparison); its uncertainty comes
  from the profile of the residual sum of squares over the break position.
* :func:`time_to_flat_s` — the first time after which |θ| stays below a threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

CHI2_95_1DOF = 3.841458820694124
"""Δχ² of a 95 % interval for one parameter."""


@dataclass(frozen=True)
class TwoRegimeFit:
    """Two lines in θ vs log₁₀ t joined at ``log10_t_break``."""

    theta_c_deg: float
    theta_c_sigma_deg: float
    t_break_s: float
    fast_slope_deg_per_decade: float
    creep_slope_deg_per_decade: float
    rms_deg: float
    n_points: int


def _clean(t_s: ArrayLike, theta_deg: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The finite points at t > 0, sorted by time."""
    t = np.asarray(t_s, dtype=float)
    th = np.asarray(theta_deg, dtype=float)
    good = np.isfinite(t) & np.isfinite(th) & (t > 0)
    order = np.argsort(t[good])
    return t[good][order], th[good][order]


def _hinge_design(x: FloatArray, xb: float) -> FloatArray:
    """Columns 1, min(x−xb, 0), max(x−xb, 0) of the two-segment model."""
    return np.column_stack([np.ones_like(x), np.minimum(x - xb, 0.0), np.maximum(x - xb, 0.0)])


def _hinge_lstsq(x: FloatArray, y: FloatArray, xb: float) -> tuple[FloatArray, float]:
    """Continuous two-segment fit y = c + s1·min(x−xb, 0) + s2·max(x−xb, 0)."""
    a = _hinge_design(x, xb)
    coef = np.asarray(np.linalg.lstsq(a, y, rcond=None)[0], dtype=np.float64)
    resid = y - a @ coef
    return coef, float(resid @ resid)


def _hinge_sse_many(x: FloatArray, y: FloatArray, breaks: FloatArray) -> FloatArray:
    """Residual sum of squares of the hinge fit for every break at once (normal equations)."""
    d = x[None, :] - breaks[:, None]
    f1, f2 = np.minimum(d, 0.0), np.maximum(d, 0.0)
    ones = np.ones_like(d)
    feats = np.stack([ones, f1, f2], axis=1)  # (nb, 3, n)
    ata = np.einsum("bin,bjn->bij", feats, feats)
    aty = np.einsum("bin,n->bi", feats, y)
    coef = np.linalg.solve(ata + 1e-12 * np.eye(3), aty[..., None])[..., 0]
    return np.asarray(float(y @ y) - np.einsum("bi,bi->b", coef, aty), dtype=np.float64)


def two_regime_fit(
    t_s: ArrayLike, theta_deg: ArrayLike, min_side: int = 3, tail_fraction: float = 0.15
) -> TwoRegimeFit:
    """Fit the fast and creep regimes of one curve (θ of one drum vs time after the tilt).

    Only the data before the pile approaches flat are used: the fit stops at the first point
    where |θ| falls below ``tail_fraction`` of the largest early |θ| (at low Pe the creep ends
    in an exponential approach to 0, which is neither regime). The break is searched on a
    fine grid of log₁₀ t, keeping at least ``min_side`` points on each side; the sign of θ is
    taken from the data. Raises ``ValueError`` with too few points.
    """
    t, th = _clean(t_s, theta_deg)
    if t.size:
        head = np.abs(th[: max(3, t.size // 20)])
        floor = tail_fraction * float(np.max(head))
        below = np.flatnonzero(np.abs(th) < floor)
        if below.size:
            t, th = t[: below[0]], th[: below[0]]
    if t.size < 2 * min_side + 1:
        raise ValueError(f"need at least {2 * min_side + 1} finite points, got {t.size}")
    x, y = np.log10(t), th
    lo, hi = x[min_side - 1], x[-min_side]
    grid = np.linspace(lo, hi, 120)
    sse = _hinge_sse_many(x, y, grid)
    k = int(np.argmin(sse))
    # Refine around the best grid point.
    fine = np.linspace(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)], 41)
    sse_f = _hinge_sse_many(x, y, fine)
    kf = int(np.argmin(sse_f))
    xb = float(fine[kf])
    coef, sse_min = _hinge_lstsq(x, y, xb)
    dof = max(x.size - 4, 1)
    s2 = max(sse_min / dof, 1e-30)
    # Profile: θ at the break over all breaks with SSE ≤ SSE_min + s² (Δχ² = 1).
    inside = grid[sse <= sse_min + s2]
    thetas = [float(_hinge_lstsq(x, y, g)[0][0]) for g in inside] or [float(coef[0])]
    sigma = 0.5 * (max(thetas) - min(thetas))
    # Add the intercept's own standard error at the best break.
    a = _hinge_design(x, xb)
    cov = s2 * np.linalg.pinv(a.T @ a)
    sigma = math.hypot(sigma, math.sqrt(max(cov[0, 0], 0.0)))
    return TwoRegimeFit(
        theta_c_deg=float(coef[0]),
        theta_c_sigma_deg=sigma,
        t_break_s=float(10**xb),
        fast_slope_deg_per_decade=float(coef[1]),
        creep_slope_deg_per_decade=float(coef[2]),
        rms_deg=math.sqrt(sse_min / x.size),
        n_points=int(x.size),
    )


def time_to_flat_s(t_s: ArrayLike, theta_deg: ArrayLike, threshold_deg: float) -> float | None:
    """First time after which |θ| stays below ``threshold_deg``, s (None if never)."""
    t, th = _clean(t_s, theta_deg)
    above = np.flatnonzero(np.abs(th) >= threshold_deg)
    if above.size == 0:
        return float(t[0]) if t.size else None
    last = above[-1]
    return float(t[last + 1]) if last + 1 < t.size else None
