"""Robust fits used by the estimator: circles (rims) and lines (free surfaces).

All lengths are pixels. The fits are deterministic: the line initialiser samples point
pairs on a fixed pattern (or with a fixed seed), so one image always gives one answer.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

Floats = NDArray[np.float64]
Bools = NDArray[np.bool_]

_MAD_TO_SIGMA = 1.4826


def median(a: Floats) -> float:
    """Median of a non-empty 1-D array (``np.partition``, without ``np.median``'s overhead)."""
    n = a.size
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return 0.5 * float(p[k - 1] + p[k])


def robust_scale(e: Floats, floor: float = 0.0) -> float:
    """σ estimate from the median absolute deviation (Gaussian-consistent), at least ``floor``."""
    if e.size == 0:
        return floor
    med = median(e)
    return max(floor, _MAD_TO_SIGMA * median(np.abs(e - med)))


@dataclass(frozen=True)
class CircleFit:
    """A fitted circle: centre (x, y) px, radius px, residual RMS px, inlier mask."""

    x_px: float
    y_px: float
    radius_px: float
    rms_px: float
    inliers: Bools


def _kasa(x: Floats, y: Floats) -> tuple[float, float, float]:
    a = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = 0.5 * sol[0], 0.5 * sol[1]
    r2 = sol[2] + cx * cx + cy * cy
    return float(cx), float(cy), float(math.sqrt(max(r2, 1e-12)))


def fit_circle(x: Floats, y: Floats, *, reject_sigma: float = 3.0) -> CircleFit | None:
    """Robust circle through rim points.

    Kåsa's algebraic fit starts it; then, three times, points further than ``reject_sigma``
    robust σ (MAD, at least 0.15 px) from the circle are set aside and the geometric
    (orthogonal-distance) fit is refined by Gauss–Newton on the rest. The geometric step
    removes the Kåsa bias on short arcs. ``None`` with fewer than 5 usable points.
    """
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size < 5:
        return None
    cx, cy, r = _kasa(x, y)
    inl = np.ones(x.size, dtype=bool)
    for _ in range(3):
        d = np.hypot(x - cx, y - cy)
        e = d - r
        s = robust_scale(e[inl], floor=0.15)
        inl = np.abs(e - np.median(e[inl])) <= reject_sigma * s
        if inl.sum() < 5:
            return None
        xi, yi = x[inl], y[inl]
        for _ in range(4):
            dx, dy = xi - cx, yi - cy
            di = np.maximum(np.hypot(dx, dy), 1e-9)
            jac = np.column_stack([-dx / di, -dy / di, -np.ones_like(di)])
            res = di - r
            step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
            cx += float(step[0])
            cy += float(step[1])
            r += float(step[2])
            if float(np.max(np.abs(step))) < 1e-4:
                break
    d = np.hypot(x - cx, y - cy)
    full = np.zeros(ok.size, dtype=bool)
    full[np.flatnonzero(ok)[inl]] = True
    rms = float(np.sqrt(np.mean((d[inl] - r) ** 2)))
    return CircleFit(cx, cy, r, rms, full)


@dataclass(frozen=True)
class LineFit:
    """``y = a + b·x`` fitted robustly.

    ``weights`` are the final IRLS weights (0 for rejected points), ``scale_px`` the robust
    residual σ, ``slope_sigma`` the standard error of ``b`` corrected for residual
    correlation along x (points are assumed ordered in x), ``inlier_fraction`` the share of
    points with non-zero weight, ``rms_px`` the weighted residual RMS.
    """

    a: float
    b: float
    weights: Floats
    residuals: Floats
    scale_px: float
    slope_sigma: float
    inlier_fraction: float
    rms_px: float


def row_median(a: NDArray[Any], valid: Bools, count: NDArray[np.intp] | None = None) -> Floats:
    """Median of the ``valid`` entries of each row of ``a`` (NaN for a row with none).

    Equal to :func:`median` of every row's valid values: the middle value, or the mean of
    the two middle values (in float64 whatever the dtype of ``a``). ``count`` is
    ``valid.sum(axis=1)`` if the caller has it.
    """
    cnt = valid.sum(axis=1) if count is None else count
    lo = (cnt - 1) // 2  # −1 for an empty row: a valid index, the result is replaced
    hi = cnt // 2
    part = np.sort(np.where(valid, a, np.inf), axis=1)
    rows = np.arange(a.shape[0])
    out: Floats = 0.5 * (part[rows, lo].astype(np.float64) + part[rows, hi])
    if cnt.min() == 0:
        out[cnt == 0] = np.nan
    return out


def row_robust_scale(
    e: NDArray[Any], valid: Bools, floor: float = 0.0, count: NDArray[np.intp] | None = None
) -> Floats:
    """:func:`robust_scale` of the ``valid`` entries of each row (``floor`` for a row with none)."""
    cnt = valid.sum(axis=1) if count is None else count
    med = row_median(e, valid, cnt)
    mad = row_median(np.abs(e - med[:, None]), valid, cnt)
    out: Floats = np.maximum(floor, _MAD_TO_SIGMA * mad)
    if cnt.min() == 0:
        out[cnt == 0] = floor
    return out


def _pack_rows(ok: Bools) -> tuple[NDArray[np.intp], NDArray[np.intp], Bools]:
    """Per row, the column order that puts the ``ok`` entries first (stable), their count,
    and the mask of the leading ``count`` positions."""
    order = np.argsort(~ok, axis=1, kind="stable")
    cnt = ok.sum(axis=1)
    lead = np.arange(ok.shape[1])[None, :] < cnt[:, None]
    return order, cnt, lead


def _row_sums(w: Floats, terms: Floats) -> Floats:
    """Σ_j w[i, j] · terms[i, j, k] for every row i and term k: (m, n) × (m, n, t) → (m, t)."""
    sums: Floats = np.matmul(w[:, None, :], terms)[:, 0, :]
    return sums


@dataclass(frozen=True)
class LineFits:
    """Row-wise results of :func:`fit_lines`; ``ok`` is False where :func:`fit_line` would
    give ``None``. Every other field is that of :class:`LineFit`, one entry (or row) per
    fitted row; rows that are not ``ok`` hold meaningless values."""

    ok: Bools
    a: Floats
    b: Floats
    weights: Floats
    residuals: Floats
    scale_px: Floats
    slope_sigma: Floats
    inlier_fraction: Floats
    rms_px: Floats

    def row(self, i: int) -> LineFit | None:
        """Row ``i`` as a :class:`LineFit` (``None`` if it could not be fitted)."""
        if not self.ok[i]:
            return None
        return LineFit(
            a=float(self.a[i]),
            b=float(self.b[i]),
            weights=self.weights[i],
            residuals=self.residuals[i],
            scale_px=float(self.scale_px[i]),
            slope_sigma=float(self.slope_sigma[i]),
            inlier_fraction=float(self.inlier_fraction[i]),
            rms_px=float(self.rms_px[i]),
        )


def _theil_sen_rows(xc: Floats, ys: Floats, cnt: NDArray[np.intp]) -> Floats:
    """Theil–Sen slope per row (pairs half the row apart, breakdown ≈ 29 %); 0 for a row
    without two distinct x. Rows are packed: the first ``cnt`` entries are the points."""
    m, n = xc.shape
    half = np.maximum(1, cnt // 2)
    j = np.arange(n)[None, :]
    partner = np.minimum(j + half[:, None], n - 1)
    rows = np.arange(m)[:, None]
    dx = xc[rows, partner] - xc
    dy = ys[rows, partner] - ys
    good = (j < (cnt - half)[:, None]) & (np.abs(dx) > 1e-9)
    n_good = good.sum(axis=1)
    slope = row_median(dy / np.where(good, dx, 1.0), good, n_good)
    return np.where(n_good > 0, slope, 0.0)


def correlation_factor_rows(e: Floats, w: Floats, max_lag: int = 12) -> Floats:
    """Integrated autocorrelation time 1 + 2 Σ ρ_k of each row's weighted residuals (≥ 1).

    Per row, the residuals of the points with non-zero weight, in order, are the
    sequence; the sum stops at the first non-positive ρ_k (residuals of a rough surface
    sampled every pixel are correlated over the roughness scale, which this accounts for).
    """
    m, n = e.shape
    order, g, lead = _pack_rows(w > 0)
    rows = np.arange(m)[:, None]
    r = np.where(lead, e[rows, order], 0.0)
    mean = r.sum(axis=1) / np.maximum(g, 1)
    r = np.where(lead, r - mean[:, None], 0.0)
    padded = np.concatenate([r, np.zeros((m, max_lag))], axis=1)
    step = padded.strides[1]
    lagged = np.lib.stride_tricks.as_strided(
        padded, shape=(m, n, max_lag + 1), strides=(padded.strides[0], step, step), writeable=False
    )
    prod = _row_sums(r, lagged)
    var = prod[:, 0]
    rho = prod[:, 1:] / var[:, None]
    lags = np.arange(1, max_lag + 1)[None, :]
    counted = np.logical_and.accumulate((rho > 0) & (lags <= (g // 4)[:, None]), axis=1)
    terms = np.concatenate([np.ones((m, 1)), np.where(counted, 2.0 * rho, 0.0)], axis=1)
    tau = np.cumsum(terms, axis=1)[:, -1]
    return np.where((g >= 8) & (var > 0), tau, 1.0)


def fit_lines(x: Floats, y: Floats, *, huber_k: float = 1.345, reject: float = 4.0) -> LineFits:
    """:func:`fit_line` for every row of ``y`` against the same row of ``x`` at once.

    ``x`` and ``y`` are (m, n) (``x`` may be (n,) or (1, n) and is broadcast); NaN marks
    a missing point. Each row is fitted as :func:`fit_line` fits it, the iterations of
    each row stopping when that row has converged; the weighted sums are formed from
    moments (Σw, Σwx, Σwy, Σwx², Σwxy about the row's mean x), which agrees with the
    one-row arithmetic to rounding.
    """
    y = np.atleast_2d(np.asarray(y, dtype=np.float64))
    x = np.broadcast_to(np.atleast_2d(np.asarray(x, dtype=np.float64)), y.shape)
    m, n = y.shape
    order, cnt, lead = _pack_rows(np.isfinite(x) & np.isfinite(y))
    rows = np.arange(m)[:, None]
    xs = np.where(lead, x[rows, order], 0.0)
    ys = np.where(lead, y[rows, order], 0.0)
    alive = cnt >= 6
    cntf = np.maximum(cnt, 1).astype(np.float64)
    x_mid = xs.sum(axis=1) / cntf
    xc = np.where(lead, xs - x_mid[:, None], 0.0)
    # Rows of moments, so that one matrix product gives Σw, Σwx, Σwy, Σwx², Σwxy per row.
    moments = np.stack([lead.astype(np.float64), xc, ys, xc * xc, xc * ys], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):

        def line(w: Floats) -> tuple[Floats, Floats, Floats, Floats]:
            """Weighted least-squares (a, b) about the mean x, Σw and Σw(x − x̄_w)²."""
            s0, sx, sy, sxx, sxy = np.matmul(moments, w[:, :, None])[:, :, 0].T
            xm = sx / s0
            sxx_c = sxx - xm * sx
            b_w = (sxy - xm * sy) / sxx_c
            return sy / s0 - b_w * xm, b_w, s0, sxx_c

        b = _theil_sen_rows(xc, ys, cnt)
        a = row_median(ys - b[:, None] * xc, lead, cnt)
        s = row_robust_scale(ys - (a[:, None] + b[:, None] * xc), lead, 0.02, cnt)
        # Per-row quantities spread over the row once, so the loop has no broadcasting:
        # the residuals come from one matrix product of [1, x] with (a, b).
        design = np.stack([np.ones((m, n)), xc], axis=2)
        coef = np.stack([a, b], axis=1)[:, :, None]
        inv_s = np.repeat((1.0 / s)[:, None], n, axis=1)
        w = lead.astype(np.float64)
        active = alive.copy()
        for it in range(12):
            e = ys - np.matmul(design, coef)[:, :, 0]
            if it in (3, 7):
                # The weights of the previous iteration; only rows still iterating use them.
                s = np.where(active, row_robust_scale(e, w > 0, floor=0.02), s)
                inv_s = np.repeat((1.0 / s)[:, None], n, axis=1)
            u = np.abs(e)
            u *= inv_s
            fit_in = (u <= reject) & lead
            np.maximum(u, 1e-12, out=u)
            w = huber_k / u
            np.minimum(w, 1.0, out=w)
            w *= fit_in
            a_new, b_new, _, _ = line(w)
            dead = active & ((fit_in.sum(axis=1) < 6) | ~np.isfinite(b_new))
            alive ^= dead
            active ^= dead
            a, b = coef[:, 0, 0], coef[:, 1, 0]
            done = (np.abs(b_new - b) < 1e-7) & (np.abs(a_new - a) < 1e-5)
            np.copyto(a, a_new, where=active)
            np.copyto(b, b_new, where=active)
            active &= ~done
            if not active.any():
                break
        a, b = coef[:, 0, 0].copy(), coef[:, 1, 0].copy()
        # Final estimate: ordinary least squares on the points the robust pass kept. The
        # Huber weights served to find the outliers; keeping them would down-weight the
        # real roughness of the surface, whose least-squares line is what θ means.
        for _ in range(2):
            keep = lead & (np.abs(ys - (a[:, None] + b[:, None] * xc)) <= reject * s[:, None])
            nk = keep.sum(axis=1)
            w = keep.astype(np.float64)
            a, b, s0, sxx = line(w)
            alive &= (nk >= 6) & (sxx > 0)
            s = row_robust_scale(ys - (a[:, None] + b[:, None] * xc), keep, 0.02, nk)
        e = np.where(lead, ys - (a[:, None] + b[:, None] * xc), 0.0)
        wee = np.matmul((e * e)[:, None, :], w[:, :, None])[:, 0, 0]
        n_eff = nk.astype(np.float64)
        s2 = wee / np.maximum(s0 - 2.0 * s0 / n_eff, 1e-9)
        tau = correlation_factor_rows(e, w)
        slope_sigma = np.where(sxx > 0, np.sqrt(s2 * tau / sxx), np.inf)
        rms = np.sqrt(wee / s0)
    full_w = np.zeros((m, n))
    full_e = np.full((m, n), np.nan)
    full_w[rows, order] = w
    full_e[rows, order] = np.where(lead, e, np.nan)
    return LineFits(
        ok=alive,
        a=a - b * x_mid,
        b=b,
        weights=full_w,
        residuals=full_e,
        scale_px=s,
        slope_sigma=slope_sigma,
        inlier_fraction=n_eff / cntf,
        rms_px=rms,
    )


def fit_line(
    x: Floats, y: Floats, *, huber_k: float = 1.345, reject: float = 4.0
) -> LineFit | None:
    """Robust regression of ``y`` on ``x``: Theil–Sen start, Huber IRLS, then least squares.

    During the IRLS, points further than ``reject`` robust σ from the current line get
    weight zero (a redescending cut that removes grains, bubbles and rim pixels), the rest
    Huber weights with threshold ``huber_k`` σ. The returned line is the ordinary
    least-squares line through the points within ``reject`` σ of the robust line (σ the
    MAD of their residuals, at least 0.02 px): outliers are removed, but the points kept
    count equally, so the line is the least-squares line of the surface itself.
    ``None`` with fewer than 6 points. Many lines at once: :func:`fit_lines`.
    """
    return fit_lines(x, y, huber_k=huber_k, reject=reject).row(0)


@functools.lru_cache(maxsize=512)
def _ransac_pairs(n: int, trials: int, seed: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The (i, j) point pairs RANSAC tries on ``n`` points (i ≠ j), from the seeded generator."""
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, trials)
    j = rng.integers(0, n, trials)
    keep = i != j
    pairs = i[keep].astype(np.intp), j[keep].astype(np.intp)
    for a in pairs:
        a.flags.writeable = False  # shared by every later call with this n
    return pairs


@dataclass(frozen=True)
class RansacLines:
    """Row-wise results of :func:`ransac_lines_2d`: ``ok`` (False where
    :func:`ransac_line_2d` gives ``None``), ``centre`` (m, 2) a point on each line,
    ``direction`` (m, 2) its unit direction with non-negative x component, ``inliers``
    (m, n)."""

    ok: Bools
    centre: Floats
    direction: Floats
    inliers: Bools


def ransac_lines_2d(
    x: Floats,
    y: Floats,
    counts: NDArray[np.intp],
    threshold: Floats | float,
    *,
    trials: int = 80,
    seed: int = 20240601,
) -> RansacLines:
    """:func:`ransac_line_2d` for many point sets at once.

    Row k of ``x``, ``y`` (m, n) holds ``counts[k]`` points in its leading entries (the
    rest is ignored); ``threshold`` (px) is one number or one per row. Each row gets
    exactly the pairs, consensus and refinement :func:`ransac_line_2d` would give it.
    """
    m, n = x.shape
    thr = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (m,))[:, None]
    counts = np.asarray(counts, dtype=np.intp)
    pts_ok = np.arange(n)[None, :] < counts[:, None]
    pairs = [_ransac_pairs(int(c), trials, seed) if c >= 4 else None for c in counts]
    n_t = max([1] + [p[0].size for p in pairs if p is not None])
    ii = np.zeros((m, n_t), dtype=np.intp)
    jj = np.zeros((m, n_t), dtype=np.intp)
    t_ok = np.zeros((m, n_t), dtype=bool)
    for k, p in enumerate(pairs):
        if p is not None:
            ii[k, : p[0].size], jj[k, : p[0].size], t_ok[k, : p[0].size] = p[0], p[1], True
    xz = np.where(pts_ok, x, 0.0)
    yz = np.where(pts_ok, y, 0.0)
    rows = np.arange(m)[:, None]
    xi, yi = xz[rows, ii], yz[rows, ii]
    dx, dy = xz[rows, jj] - xi, yz[rows, jj] - yi
    norm = np.hypot(dx, dy)
    t_ok &= norm > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        nx, ny = -dy / norm, dx / norm
    dist = np.abs(
        (xz[:, None, :] - xi[:, :, None]) * nx[:, :, None]
        + (yz[:, None, :] - yi[:, :, None]) * ny[:, :, None]
    )
    close = (dist <= thr[:, :, None]) & pts_ok[:, None, :]
    hits = np.where(t_ok, close.sum(axis=2), -1)
    best = np.argmax(hits, axis=1)
    ok = (counts >= 4) & t_ok.any(axis=1)
    inl = close[np.arange(m), best]
    centre = np.zeros((m, 2))
    direction = np.zeros((m, 2))
    for _ in range(3):
        n_in = inl.sum(axis=1)
        ok &= n_in >= 3
        wgt = inl.astype(np.float64)
        nf = np.maximum(n_in, 1).astype(np.float64)
        cx = (wgt * xz).sum(axis=1) / nf
        cy = (wgt * yz).sum(axis=1) / nf
        qx = np.where(inl, xz - cx[:, None], 0.0)
        qy = np.where(inl, yz - cy[:, None], 0.0)
        # np.cov centres again on the mean of the centred points (zero up to rounding).
        qx = np.where(inl, qx - (qx.sum(axis=1) / nf)[:, None], 0.0)
        qy = np.where(inl, qy - (qy.sum(axis=1) / nf)[:, None], 0.0)
        dof = np.maximum(n_in - 1, 1).astype(np.float64)
        cov = np.empty((m, 2, 2))
        cov[:, 0, 0] = np.einsum("ij,ij->i", qx, qx) / dof
        cov[:, 1, 1] = np.einsum("ij,ij->i", qy, qy) / dof
        cov[:, 0, 1] = cov[:, 1, 0] = np.einsum("ij,ij->i", qx, qy) / dof
        evals, evecs = np.linalg.eigh(cov)
        direction = evecs[np.arange(m), :, np.argmax(evals, axis=1)]
        centre = np.stack([cx, cy], axis=1)
        dist_line = np.abs(
            (xz - cx[:, None]) * -direction[:, 1:2] + (yz - cy[:, None]) * direction[:, 0:1]
        )
        inl = (dist_line <= thr) & pts_ok
    flip = (direction[:, 0] < 0) | ((direction[:, 0] == 0) & (direction[:, 1] > 0))
    direction = np.where(flip[:, None], -direction, direction)
    return RansacLines(ok=ok, centre=centre, direction=direction, inliers=inl)


def ransac_line_2d(
    x: Floats, y: Floats, threshold: float, *, trials: int = 80, seed: int = 20240601
) -> tuple[Floats, Floats, Bools] | None:
    """Line through 2-D points in any direction: RANSAC on pairs, then total least squares.

    Returns (point on the line, unit direction with non-negative x component, inlier mask).
    The generator is seeded, so the result is reproducible. Many point sets at once:
    :func:`ransac_lines_2d`.
    """
    n = x.size
    res = ransac_lines_2d(
        x[None, :], y[None, :], np.array([n]), threshold, trials=trials, seed=seed
    )
    if not res.ok[0]:
        return None
    return res.centre[0], res.direction[0], res.inliers[0]
