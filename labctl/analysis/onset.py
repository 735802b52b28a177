"""θ_c as the angle where the fast avalanche ends: a two-regime fit made of relaxation laws.

Definition. A pile relaxes by a law dθ/dt = −R(θ). Above θ_c it flows (the fast avalanche);
below θ_c it creeps by the Kramers law. θ_c is the angle at which the law changes. The fit
describes |θ(t)| of one drum by

* the **creep branch** (t ≥ t_c): the exact solution of the creep law
  dθ/dt = −(1/τ) e^{−aθ_c} sinh(aθ) started from θ_c at t_c, free a (= αPe) and τ;
* the **fast branch** (t < t_c): a linear flow law above θ_c,
  R(θ) = r_c + (θ − θ_c)/τ_f, where r_c = (1 − e^{−2aθ_c})/(2τ) is the creep law's own rate
  at θ_c, so that R is continuous there (θ(t) is then smooth, as any first-order relaxation
  with a continuous law is): θ(t) = θ_c + r_c τ_f (e^{(t_c − t)/τ_f} − 1), free τ_f.

The fit works in u = tan θ. The experiment's law dθ/dt = −(1/τ)e^{−a tanθ_c}sinh(a tanθ)
reads du/dt = −(1 + u²)(1/τ)e^{−au_c}sinh(au) in u: the small-angle law above, in u, with a
clock 1 + u² faster (1.02 at 8°, nearly constant over a creep). So the branches above are
fitted to tan θ (θ_c, θ standing for u_c, u), a is that of the tan law exactly, τ comes out
divided by about 1 + u_c² (:attr:`OnsetFit.tau_tan_s` undoes it), and θ_c = atan u_c.

The five parameters (θ_c, t_c, τ_f, a, τ) are fitted by least squares. The creep branch has
the creep law's shape, not a straight line in log t: right after θ_c the creep is still fast
(rate 1/(2τ)) and only later settles into its logarithmic regime, which is why a straight-
line hinge in θ vs log t breaks below θ_c at moderate Péclet number. Nothing here uses a
model value of θ_c, α or τ: all of them come out of the curve.

Method. The onset time t_c is profiled: for every t_c of a dense grid the other four
parameters are fitted (Levenberg–Marquardt, all grid points at once), then t_c is freed
from the best grid point and a finer grid is profiled around it. θ estimates carry errors
that vary slowly along a record (the surface texture changes as the top layer flows), so a
first ordinary pass measures the residuals' lag-1 correlation ρ and the result comes from a
second pass under AR(1) errors of that ρ (whitened residuals r_i − ρ r_{i−1}): a slow error
then weighs less than the sharp change of law at θ_c.

Uncertainty. How well θ_c is determined depends on how different the two laws are at θ_c:
the data see dR/dθ change from 1/τ_f to a/(2τ). Where these are close (Pe ≈ 20 with the
simulator's defaults) the onset is poorly defined and the profile is flat; σ is the larger
of the half-width of the profile's Δχ² ≤ 1 interval, half the half-width of its Δχ² ≤ 4
interval, and the linearised standard error.

No fast regime. The fast regime counts as seen when at least two points precede t_c and it
improves the fit over a creep that starts at once (t_c = 0) by more than chance would
(Δχ² > 9.21, two more parameters at 1 %). Otherwise the pile was tilted to no more than
its θ_c, the creep starts at once, and the reported θ_c is the angle the creep starts from:
a lower bound (``fast_regime_seen`` false).

Inputs are arrays of seconds since the tilt ended and degrees; outputs are in degrees and
seconds. Points after |θ| first falls below ``TAIL_FRACTION`` of its early value are not
used (the pile is flat there and only the estimates' noise is left; the creep law's
exponential approach to 0 before that is part of the fit).

Why this module is long (about 600 lines): one numerical method. The model, its Jacobian,
the profiled least squares and the intervals share one parameter layout and one grid; apart,
each part would need the others' internals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from labctl.analysis.fits import two_regime_fit

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]

CHI2_99_3DOF = 11.344866730144373
"""Δχ² exceeded by chance with probability 1 % for three extra parameters."""

COARSE_ITERATIONS = 8
"""Levenberg–Marquardt iterations per point of the coarse onset grid; the best quarter of
the grid then gets up to 40 more, the best point is refined with t_c free, and the fine
grid is started from that refined fit."""

TAIL_FRACTION = 0.02
FAST_SPAN_DEG = 6.0
"""Frames more than this above the straight-line break (a first guess of θ_c) are left
out: the fast branch's simple flow law describes the end of the fast phase, not a pile
flowing down from 45°."""
GRID_POINTS = 32
ONSET_SPAN = 10.0
"""The onset time is searched within this factor of the straight-line break's time."""
FINE_POINTS = 5
MAX_ONSET_S = 1000.0

_N_PARAMS = 6
# Internal parameters: θ_c (deg), t_c (s), ln τ_f, ln a, ln τ, ln r_f; their bounds.
_LOWER = np.array([0.01, 0.0, math.log(1e-2), math.log(0.1), math.log(1e-3), math.log(1e-9)])
_UPPER = np.array([89.0, 1e7, math.log(1e4), math.log(1e5), math.log(1e8), math.log(10.0)])
_ALL_FREE = np.arange(_N_PARAMS, dtype=np.intp)


@dataclass(frozen=True)
class OnsetFit:
    """The two-regime relaxation fit of one drum's curve (see the module docstring).

    ``theta_c_deg`` is a magnitude (degrees; the curve's sign is ``sign``);
    ``theta_c_sigma_deg`` its 1σ uncertainty; ``t_c_s`` the onset time (s since the tilt
    ended); ``tau_fast_s`` (NaN when no fast regime was seen), ``a`` (= αPe, per radian) and
    ``tau_s`` the fitted laws; ``rms_deg`` the residual; ``n_points`` the points fitted,
    ``n_fast`` of them before t_c; ``serial_correlation`` the lag-1 correlation ρ allowed
    for; ``shared_laws`` true when τ_f and τ were held at values shared between drums.
    """

    theta_c_deg: float
    theta_c_sigma_deg: float
    t_c_s: float
    fast_regime_seen: bool
    tau_fast_s: float
    a: float
    tau_s: float
    rms_deg: float
    n_points: int
    n_fast: int
    serial_correlation: float
    shared_laws: bool
    sign: float
    fast_rate_rad_s: float = math.nan
    fit_from_s: float = 0.0
    """Time of the first point fitted, s (earlier frames of a steep tilt are left out)."""

    def curve_deg(self, t_s: ArrayLike) -> FloatArray:
        """The fitted θ(t), degrees (signed like the data), at times ``t_s`` (s, ≥ 0)."""
        tau_f = self.tau_fast_s if self.fast_regime_seen else 1.0
        p = np.array(
            [
                float(tan_deg(self.theta_c_deg)),
                self.t_c_s,
                math.log(tau_f),
                math.log(self.a),
                math.log(self.tau_s),
                math.log(self.fast_rate_rad_s) if self.fast_regime_seen else 0.0,
            ]
        )
        t = np.asarray(t_s, dtype=np.float64)
        curve = atan_deg(model_deg(t.reshape(-1), p[None, :])[0])
        return np.asarray(self.sign * curve.reshape(t.shape))

    @property
    def tau_tan_s(self) -> float:
        """τ of the tan law, s: the fit's τ (that of the small-angle law in u = tan θ, whose
        clock runs 1 + u² times slower) times 1 + tan²θ_c; exact in the logarithmic regime
        near θ_c, and at most tan²θ_c (2 % at 8°) off where the pile flattens."""
        return self.tau_s * (1.0 + math.tan(math.radians(self.theta_c_deg)) ** 2)


def tan_deg(theta_deg: ArrayLike) -> FloatArray:
    """u = tan θ expressed in "degrees" (degrees(tan(radians(θ)))), elementwise."""
    return np.asarray(np.degrees(np.tan(np.radians(theta_deg))), dtype=np.float64)


def atan_deg(u_deg: ArrayLike) -> FloatArray:
    """The inverse of :func:`tan_deg`: θ in degrees from u = tan θ in "degrees"."""
    return np.asarray(np.degrees(np.arctan(np.radians(u_deg))), dtype=np.float64)


def creep_from_onset_deg(
    dt_s: FloatArray, theta_c_deg: FloatArray, a: FloatArray, tau_s: FloatArray
) -> FloatArray:
    """Exact creep-law solution from θ_c at Δt = 0, degrees, broadcast over parameter sets.

    tanh(aθ/2) = tanh(aθ_c/2)·e^{−kΔt}, k = (a/τ)e^{−aθ_c}, through ε = 1 − tanh(aθ/2);
    where aθ_c ≥ 600 in the log-space form of :func:`labctl.physics.creep_theta_rad`
    (finite for aθ_c in the thousands); ``dt_s`` ≥ 0.
    """
    theta_c = np.radians(theta_c_deg)
    x = a * theta_c
    if np.all(x < 600.0):
        # ε = 1 − y = −expm1(−kt) + e^{−kt}·2e^{−x}/(1 + e^{−x}), θ = ln((2 − ε)/ε)/a: with
        # e^{−x} > 1e-261 nothing underflows, and it is the cheaper form.
        ex = np.exp(-x)
        kt = (a / tau_s * ex) * dt_s
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            eps = -np.expm1(-kt) + np.exp(-kt) * (2.0 * ex / (1.0 + ex))
            theta = np.log((2.0 - eps) / eps) / a
        return np.asarray(np.degrees(np.clip(theta, 0.0, theta_c)), dtype=np.float64)
    shape = np.broadcast_shapes(dt_s.shape, x.shape)
    theta = np.empty(shape)
    direct = np.broadcast_to(x < 600.0, shape)
    if np.any(direct):
        # ε = 1 − y = −expm1(−kt) + e^{−kt}·2e^{−x}/(1 + e^{−x}), θ = ln((2 − ε)/ε)/a: with
        # e^{−x} > 1e-261 nothing underflows, and it is the cheaper form.
        rows = np.broadcast_to(x, shape)[direct]
        a_r = np.broadcast_to(a, shape)[direct]
        kt = a_r / np.broadcast_to(tau_s, shape)[direct] * np.exp(-rows)
        kt = kt * np.broadcast_to(dt_s, shape)[direct]
        ex = np.exp(-rows)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            eps = -np.expm1(-kt) + np.exp(-kt) * (2.0 * ex / (1.0 + ex))
            theta[direct] = np.log((2.0 - eps) / eps) / a_r
    if not np.all(direct):
        far = ~direct
        xf = np.broadcast_to(x, shape)[far]
        af = np.broadcast_to(a, shape)[far]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            log_kt = (
                np.log(af / np.broadcast_to(tau_s, shape)[far])
                - xf
                + np.log(np.broadcast_to(dt_s, shape)[far])
            )
            kt = np.exp(np.minimum(log_kt, 700.0))
            log_first = np.where(
                log_kt < -30.0, log_kt + np.log1p(-0.5 * kt), np.log(-np.expm1(-kt))
            )
            log_second = -kt - xf + math.log(2.0) - np.log1p(np.exp(-xf))
            log_eps = np.logaddexp(log_first, log_second)
            theta[far] = (np.log(2.0 - np.exp(log_eps)) - log_eps) / af
    return np.asarray(np.degrees(np.clip(theta, 0.0, theta_c)), dtype=np.float64)


def model_deg(t_s: FloatArray, params: FloatArray) -> FloatArray:
    """|θ|(t) of the two-branch law, degrees: one row per parameter set.

    ``t_s`` (n,) seconds; ``params`` (m, 5) rows [θ_c (deg), t_c (s), ln τ_f, ln a, ln τ].
    """
    return _model_and_jacobian(t_s, params, None)[0]


def _model_and_jacobian(
    t_s: FloatArray, params: FloatArray, free: IndexArray | None
) -> tuple[FloatArray, FloatArray | None]:
    """The model (m, n) and, for ``free`` parameters, its analytic Jacobian (m, n_free, n).

    Creep branch, with x = aθ_c, q = e^{−x} sinh(aθ) and Δt = t − t_c (radians inside):
    ∂θ/∂t_c = q/τ, ∂θ/∂ln τ = qΔt/τ, ∂θ/∂θ_c = sinh(aθ)/sinh(x) + aqΔt/τ,
    ∂θ/∂ln a = θ_c sinh(aθ)/sinh(x) − (qΔt/τ)(1 − x) − θ (implicit differentiation of
    tanh(aθ/2) = tanh(x/2)e^{−kΔt}). Fast branch: direct differentiation.
    """
    theta_c_deg, t_c = params[:, 0:1], params[:, 1:2]
    tau_f, a, tau = np.exp(params[:, 2:3]), np.exp(params[:, 3:4]), np.exp(params[:, 4:5])
    rate_f = np.exp(params[:, 5:6])
    theta_c = np.radians(theta_c_deg)
    x = a * theta_c
    dt = t_s[None, :] - t_c
    in_creep = dt >= 0.0
    dt_creep = np.maximum(dt, 0.0)
    theta = np.radians(creep_from_onset_deg(dt_creep, theta_c_deg, a, tau))
    with np.errstate(over="ignore", invalid="ignore"):
        growth = np.exp(np.minimum(-dt / tau_f, 50.0))  # e^{(t_c − t)/τ_f} on the fast side
        fast = theta_c + rate_f * tau_f * (growth - 1.0)
    model = np.degrees(np.where(in_creep, theta, fast))
    if free is None:
        return model, None
    with np.errstate(over="ignore", invalid="ignore"):
        q = 0.5 * (np.exp(a * theta - x) - np.exp(-a * theta - x))
        ratio = 2.0 * q / -np.expm1(-2.0 * x)
        qdt = q * dt_creep / tau
        creep_d = (
            ratio + a * qdt,  # θ_c
            q / tau,  # t_c, rad/s
            np.zeros_like(q),  # ln τ_f
            theta_c * ratio - qdt * (1.0 - x) - theta,  # ln a
            qdt,  # ln τ
            np.zeros_like(q),  # ln r_f
        )
        span = tau_f * (growth - 1.0)
        zero = np.zeros_like(span)
        fast_d = (
            np.ones_like(span),
            rate_f * growth,
            rate_f * (span + growth * dt),
            zero,
            zero,
            rate_f * span,
        )
    jac = np.empty((params.shape[0], free.size, t_s.size))
    for k, i in enumerate(free):
        d = np.where(in_creep, creep_d[i], fast_d[i])
        jac[:, k, :] = d if i == 0 else np.degrees(d)
    return model, jac


class _Problem:
    """Least squares of one curve under AR(1) errors of lag-1 correlation ``rho``."""

    def __init__(self, t: FloatArray, y: FloatArray, rho: float) -> None:
        self.t, self.y, self.rho = t, y, rho
        self.y_white = self.white(y[None, :])[0]

    def white(self, v: FloatArray) -> FloatArray:
        """Whiten along the last axis: v_i − ρ v_{i−1}, the first scaled by √(1 − ρ²)."""
        if self.rho == 0.0:
            return v
        out = np.empty_like(v)
        out[..., 0] = v[..., 0] * math.sqrt(1.0 - self.rho**2)
        out[..., 1:] = v[..., 1:] - self.rho * v[..., :-1]
        return out

    def sse(self, params: FloatArray) -> FloatArray:
        """Whitened residual sum of squares of every row of ``params`` (inf if not finite)."""
        with np.errstate(over="ignore", invalid="ignore"):
            r = self.y_white[None, :] - self.white(model_deg(self.t, params))
            s = np.einsum("gn,gn->g", r, r)
        return np.where(np.isfinite(s), s, np.inf)

    def fit(
        self, p0: FloatArray, free: IndexArray, max_iter: int = 40
    ) -> tuple[FloatArray, FloatArray]:
        """Levenberg–Marquardt on every row of ``p0`` (m, 5) at once over the ``free``
        parameters, within the bounds; returns (parameters, SSE) per row."""
        p = np.clip(p0, _LOWER, _UPPER)
        m, nf = p.shape[0], free.size
        sse = self.sse(p)
        lam = np.full(m, 1e-3)
        active = np.isfinite(sse)
        eye = np.eye(nf)
        for _ in range(max_iter):
            if not np.any(active):
                break
            rows = np.flatnonzero(active)
            pa = p[rows]
            model, raw_jac = _model_and_jacobian(self.t, pa, free)
            assert raw_jac is not None
            base, jac = self.white(model), self.white(raw_jac)
            resid = self.y_white[None, :] - base
            with np.errstate(over="ignore", invalid="ignore"):
                grad = np.einsum("gkn,gn->gk", jac, resid)
                hess = np.einsum("gkn,gjn->gkj", jac, jac)
            diag = np.einsum("gkk->gk", hess) + 1e-12
            system = hess + lam[rows, None, None] * diag[:, :, None] * eye
            ok = np.all(np.isfinite(system), axis=(1, 2)) & np.all(np.isfinite(grad), axis=1)
            step = np.zeros((rows.size, nf))
            if np.any(ok):
                try:
                    step[ok] = np.linalg.solve(system[ok], grad[ok][:, :, None])[:, :, 0]
                except np.linalg.LinAlgError:
                    step[ok] = np.einsum("gkj,gj->gk", np.linalg.pinv(system[ok]), grad[ok])
            trial = pa.copy()
            trial[:, free] += step
            trial = np.clip(trial, _LOWER, _UPPER)
            sse_trial = self.sse(trial)
            better = ok & (sse_trial < sse[rows])
            gain = np.where(better, sse[rows] - sse_trial, 0.0)
            p[rows[better]] = trial[better]
            sse[rows[better]] = sse_trial[better]
            lam[rows] = np.where(better, np.maximum(lam[rows] / 3.0, 1e-9), lam[rows] * 4.0)
            small = np.all(np.abs(step) <= 1e-7 * (1.0 + np.abs(pa[:, free])), axis=1)
            converged = (better & (gain <= 1e-7 * sse[rows])) | (small & ~better)
            active[rows[converged | (lam[rows] > 1e6)]] = False
        return p, sse

    def theta_c_sigma(self, p: FloatArray, s2: float, free: IndexArray) -> float:
        """Linearised standard error of θ_c (parameter 0, which must be free) at ``p``."""
        raw_jac = _model_and_jacobian(self.t, p[None, :], free)[1]
        assert raw_jac is not None
        jac = self.white(raw_jac[0])
        cov = s2 * np.linalg.pinv(jac @ jac.T)
        return math.sqrt(max(float(cov[0, 0]), 0.0))


@dataclass(frozen=True)
class _Profile:
    """One pass: the profile (onset time, SSE, parameters) and the best fit."""

    onsets: FloatArray
    sse: FloatArray
    params: FloatArray
    best: FloatArray
    sse_best: float


@dataclass(frozen=True)
class _Laws:
    """Which parameters a fit varies: τ_f and τ free, or held at shared values."""

    tau_fast_s: float | None = None
    tau_s: float | None = None

    def at_onset(self) -> IndexArray:
        """Free parameters at a fixed onset time."""
        free = [0, 3, 5]
        if self.tau_fast_s is None:
            free.append(2)
        if self.tau_s is None:
            free.append(4)
        return np.array(sorted(free), dtype=np.intp)

    def with_onset(self) -> IndexArray:
        return np.array(sorted([1, *self.at_onset().tolist()]), dtype=np.intp)

    def creep_only(self) -> IndexArray:
        return np.array([i for i in self.at_onset().tolist() if i not in (2, 5)], dtype=np.intp)

    def apply(self, params: FloatArray) -> FloatArray:
        out = params.copy()
        if self.tau_fast_s is not None:
            out[:, 2] = math.log(self.tau_fast_s)
        if self.tau_s is not None:
            out[:, 4] = math.log(self.tau_s)
        return out


def _first_guesses(t: FloatArray, y: FloatArray, onsets: FloatArray, a0: float) -> FloatArray:
    """Start values for each onset time from the data around it, rows of 6 parameters."""
    out = np.empty((onsets.size, _N_PARAMS))
    step = max(3, t.size // 40)
    for row, t_c in enumerate(onsets):
        k = int(np.searchsorted(t, t_c))
        theta_c = float(np.median(y[max(k - 2, 0) : min(k + 3, t.size)]))
        k = min(k, t.size - 2)
        j = min(k + step, t.size - 1)
        rate_rad_s = max(math.radians(float(y[k] - y[j])) / max(float(t[j] - t[k]), 1e-3), 1e-7)
        i = max(k - step, 0)
        before = math.radians(float(y[i] - y[k])) / max(float(t[k] - t[i]), 1e-3)
        out[row] = [
            theta_c,
            t_c,
            math.log(max(t_c / 2.0, 0.5)),
            math.log(a0),
            math.log(1.0 / (2.0 * rate_rad_s)),
            math.log(min(max(before, 1e-7), 1.0)),
        ]
    return out


def _slope_guess_a(t: FloatArray, y: FloatArray) -> float:
    """a = ln 10 / |slope| (rad per decade) of the second half of the curve in log t."""
    half = t >= math.sqrt(float(t[0]) * float(t[-1]))
    if half.sum() < 3:
        return 50.0
    slope_deg = float(np.polyfit(np.log10(t[half]), y[half], 1)[0])
    if slope_deg >= 0.0:
        return 1e3
    return min(max(math.log(10.0) / math.radians(-slope_deg), 1.0), 1e4)


def _profile(
    problem: _Problem, laws: _Laws, coarse: FloatArray, fine_points: int, a0: float
) -> _Profile:
    """Profile the SSE over the onset time: the coarse grid, then a fine one near the best."""
    t, y = problem.t, problem.y
    starts = laws.apply(_first_guesses(t, y, coarse, a0))
    params, sse = problem.fit(starts, laws.at_onset(), max_iter=COARSE_ITERATIONS)
    # Converge the most promising quarter of the grid further.
    promising = np.argsort(sse)[: max(4, coarse.size // 4)]
    more, more_sse = problem.fit(params[promising], laws.at_onset(), max_iter=40)
    params[promising], sse[promising] = more, more_sse
    k = int(np.argmin(sse))
    freed, sse_freed = problem.fit(params[k : k + 1], laws.with_onset(), max_iter=100)
    best, sse_best = (freed[0], float(sse_freed[0]))
    if sse_best > sse[k]:
        best, sse_best = params[k], float(sse[k])
    if fine_points < 1:
        return _Profile(coarse, sse, params, best, sse_best)
    fine = np.linspace(coarse[max(k - 1, 0)], coarse[min(k + 1, coarse.size - 1)], fine_points)
    fine_starts = np.repeat(best[None, :], fine.size, axis=0)
    fine_starts[:, 1] = fine
    fine_params, fine_sse = problem.fit(fine_starts, laws.at_onset())
    onsets = np.concatenate((coarse, fine))
    all_params = np.concatenate((params, fine_params))
    all_sse = np.concatenate((sse, fine_sse))
    j = int(np.argmin(all_sse))
    if all_sse[j] < sse_best:
        best, sse_best = all_params[j], float(all_sse[j])
    return _Profile(onsets, all_sse, all_params, best, sse_best)


def _lag1_correlation(residuals: FloatArray) -> float:
    """Lag-1 autocorrelation of residuals in time order, clipped to [0, 0.95]."""
    r = residuals - residuals.mean()
    denom = float(r @ r)
    if r.size < 3 or denom <= 0.0:
        return 0.0
    return min(max(float(r[1:] @ r[:-1]) / denom, 0.0), 0.95)


def _half_width(prof: _Profile, best: FloatArray, level: float) -> float:
    """Half the range of θ_c over the profile points whose SSE is at most ``level``."""
    thetas = np.append(prof.params[prof.sse <= level, 0], best[0])
    return 0.5 * float(thetas.max() - thetas.min())


def _prepare(
    t_s: ArrayLike, theta_deg: ArrayLike, tail_fraction: float
) -> tuple[FloatArray, FloatArray, float, float | None]:
    """Sorted finite points before the pile nears flat, |θ|, the curve's sign, and the
    straight-line break's time (s; None without one)."""
    t_all = np.asarray(t_s, dtype=np.float64)
    th_all = np.asarray(theta_deg, dtype=np.float64)
    good = np.isfinite(t_all) & np.isfinite(th_all) & (t_all > 0)
    t, th = t_all[good], th_all[good]
    order = np.argsort(t)
    t, th = t[order], th[order]
    if t.size < 8:
        raise ValueError(f"need at least 8 finite points, got {t.size}")
    head = th[: max(3, t.size // 20)]
    sign = 1.0 if float(np.median(head)) >= 0.0 else -1.0
    y = sign * th
    below = np.flatnonzero(y < tail_fraction * float(np.max(np.abs(head))))
    if below.size:
        t, y = t[: below[0]], y[: below[0]]
    if t.size < 8:
        raise ValueError(f"need at least 8 points before the pile nears flat, got {t.size}")
    # The fast branch describes the end of the fast phase only: drop the early frames of a
    # tilt far above θ_c, more than FAST_SPAN_DEG above the straight-line break.
    try:
        hinge = two_regime_fit(t, y)
    except ValueError:
        return t, y, sign, None
    cut = abs(hinge.theta_c_deg) + FAST_SPAN_DEG
    first = int(np.argmax(y <= cut))
    if y[first] <= cut and t.size - first >= 8:
        t, y = t[first:], y[first:]
    return t, y, sign, hinge.t_break_s


@dataclass(frozen=True)
class _CurveFit:
    """A fit with its whitened residual variance ``s2`` and its whitened SSE in units of
    the reference variance it was given (its own ``s2`` if none), ``chi2``."""

    fit: OnsetFit
    s2: float
    chi2: float


def _fit_curve(
    t_s: ArrayLike,
    theta_deg: ArrayLike,
    laws: _Laws,
    rho_given: float | None,
    s2_given: float | None,
    tail_fraction: float,
    grid_points: int,
    fine_points: int,
    max_onset_s: float,
) -> _CurveFit:
    t, y_theta, sign, t_break = _prepare(t_s, theta_deg, tail_fraction)
    y = tan_deg(y_theta)  # the fit works in u = tan θ (see the module docstring)
    a0 = _slope_guess_a(t, y)
    t_hi = max(min(max_onset_s, float(t[-1]) / 10.0), float(t[min(4, t.size - 1)]))
    t_lo = float(t[0])
    if t_break is not None:
        # The onset lies within a decade of the straight-line break: grid densely there.
        t_lo, t_hi = max(t_lo, t_break / ONSET_SPAN), max(min(t_hi, t_break * ONSET_SPAN), t_lo)
    coarse = np.concatenate(([0.0], np.geomspace(t_lo, t_hi, grid_points - 1)))
    if rho_given is None:
        # The ordinary pass only measures ρ: a coarser grid is enough.
        sparse = coarse[::2]
        ordinary = _profile(_Problem(t, y, 0.0), laws, sparse, 0, a0)
        rho = _lag1_correlation(y - model_deg(t, ordinary.best[None, :])[0])
    else:
        rho = min(max(rho_given, 0.0), 0.95)
    problem = _Problem(t, y, rho)
    prof = _profile(problem, laws, coarse, fine_points, a0)
    best, sse_best = prof.best, prof.sse_best

    n = t.size
    s2 = max(sse_best / max(n - laws.with_onset().size, 1), 1e-30)
    n_fast = int(np.sum(t < best[1]))
    creep_only_sse = float(prof.sse[0])  # the grid starts with t_c = 0
    seen = n_fast >= 2 and (creep_only_sse - sse_best) / s2 > CHI2_99_3DOF
    if seen:
        half_width = max(
            _half_width(prof, best, sse_best + s2),
            0.5 * _half_width(prof, best, sse_best + 4.0 * s2),
        )
        span = float(y.max() - y.min())
        sigma = max(half_width, min(problem.theta_c_sigma(best, s2, laws.with_onset()), span))
        tau_fast = math.exp(float(best[2]))
    else:
        refit, sse_refit = problem.fit(prof.params[0:1], laws.creep_only(), max_iter=100)
        best, sse_best = refit[0], float(sse_refit[0])
        sigma = problem.theta_c_sigma(best, s2, laws.creep_only())
        n_fast, tau_fast = 0, math.nan
    plain = y_theta - atan_deg(model_deg(t, best[None, :])[0])
    theta_c = float(atan_deg(best[0]))
    fit = OnsetFit(
        theta_c_deg=theta_c,
        theta_c_sigma_deg=sigma * math.cos(math.radians(theta_c)) ** 2,
        t_c_s=float(best[1]),
        fast_regime_seen=seen,
        tau_fast_s=tau_fast,
        a=math.exp(float(best[3])),
        tau_s=math.exp(float(best[4])),
        rms_deg=math.sqrt(float(plain @ plain) / n),
        n_points=int(n),
        n_fast=n_fast,
        serial_correlation=rho,
        shared_laws=laws.tau_fast_s is not None or laws.tau_s is not None,
        sign=sign,
        fast_rate_rad_s=math.exp(float(best[5])) if seen else math.nan,
        fit_from_s=float(t[0]),
    )
    return _CurveFit(fit, s2, sse_best / (s2 if s2_given is None else s2_given))


def creep_onset_fit(
    t_s: ArrayLike,
    theta_deg: ArrayLike,
    *,
    tau_fast_s: float | None = None,
    tau_s: float | None = None,
    serial_correlation: float | None = None,
    tail_fraction: float = TAIL_FRACTION,
    grid_points: int = GRID_POINTS,
    fine_points: int = FINE_POINTS,
    max_onset_s: float = MAX_ONSET_S,
) -> OnsetFit:
    """Fit the fast and creep laws to one drum's θ(t) and return θ_c where they meet.

    ``t_s`` seconds since the tilt ended, ``theta_deg`` degrees (NaN for unusable frames).
    ``tau_fast_s`` and ``tau_s`` (s), when given, hold the flow and creep time scales at
    those values; ``serial_correlation``, when given, is
    the ρ of the AR(1) errors (else measured by a first, ordinary least-squares pass).
    The curve is used up to the first point below ``tail_fraction`` of its early |θ|.
    The onset time is profiled over 0 and ``grid_points`` − 1 log-spaced values within a
    factor ``ONSET_SPAN`` of the straight-line break (and between the first frame and the
    earlier of ``max_onset_s`` and a tenth of the record), then over ``fine_points``
    around the best. Raises ``ValueError`` with fewer than 8 usable points.
    """
    return _fit_curve(
        t_s,
        theta_deg,
        _Laws(tau_fast_s, tau_s),
        serial_correlation,
        None,
        tail_fraction,
        grid_points,
        fine_points,
        max_onset_s,
    ).fit
