"""The experiment's results from run files: per drum, per avalanche, and across batches.

Per drum (frames of quality ``ok`` only): θ(t); θ_c where the fast regime ends
(:mod:`labctl.analysis.onset`, with its σ); the straight-line hinge break of
:func:`~labctl.analysis.fits.two_regime_fit` for comparison; the creep slope in degrees
per decade over the creep window (:func:`~labctl.analysis.fits.creep_slope`); the time to
reach flat, the first time after which the running median of |θ| over ``FLAT_MEDIAN_FRAMES``
frames stays below ``max(0.1°, 3 × the onset fit's rms residual)`` (``None`` when not
reached; the median keeps a single noisy frame late in a long record from moving it).

Per avalanche: mean ± standard deviation over drums (the experiment's error bars are this
dispersion) of θ_c, the slope and the time to flat.

Across runs (:func:`analyze`): α from the avalanches' mean slopes, each compared with the
slope extracted by the same procedure from the model's θ(t) at its batch's Pe
(:func:`~labctl.analysis.fits.fit_alpha`, 95 % interval). The model curve of an avalanche
uses its own θ_start and frame times, the measured mean θ_c (never the protocol's), the τ
of the scaling D²η/(Δρ g d³) (× the protocol's ``tau_prefactor``) and the protocol's fast
law. τ is measured twice: the creep time the onset fit shares between drums, and, for the
drums that reach flat, the creep law fitted to their whole creep at the fitted α
(:func:`~labctl.analysis.fits.fit_tau`); both are compared with the scaling.

Nothing here reads the simulation's truth, so simulated and real runs are analysed alike.
Times are seconds since the tilt ended, angles degrees.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from labctl import physics
from labctl.analysis.fits import (
    AlphaFit,
    BatchSlope,
    SlopeFit,
    TwoRegimeFit,
    creep_slope,
    fit_alpha,
    fit_tau,
    model_slope,
    time_to_flat_s,
    two_regime_fit,
)
from labctl.analysis.heatmap import HeatMap, heat_map
from labctl.analysis.onset import AvalancheOnsets, OnsetFit, avalanche_onsets
from labctl.errors import UserError
from labctl.protocol import Protocol, pile_model, validate_data
from labctl.quality import Quality
from labctl.store import Avalanche, RunFile, open_run

FloatArray = NDArray[np.float64]

FLAT_FLOOR_DEG = 0.1
"""Smallest threshold under which a pile counts as flat, degrees."""
FLAT_MEDIAN_FRAMES = 5
"""Frames in the running median of |θ| that decides when a pile is flat."""
HEATMAP_WINDOW_S = 60.0
HEATMAP_MAX_LAG_S = 5.0


class RunAnalysisError(UserError):
    """A run file that can be read but not analysed; the message starts with its path."""


@dataclass(frozen=True)
class Dispersion:
    """Mean, sample standard deviation (NaN with fewer than two values) and count."""

    mean: float
    sd: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float | None]) -> Dispersion:
        v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
        if v.size == 0:
            return cls(math.nan, math.nan, 0)
        sd = float(np.std(v, ddof=1)) if v.size > 1 else math.nan
        return cls(float(np.mean(v)), sd, int(v.size))


@dataclass(frozen=True)
class DrumResult:
    """One drum of one avalanche (``drum`` counts from 1, as the run file's drum_01…)."""

    drum: int
    n_ok: int
    onset: OnsetFit | None
    hinge: TwoRegimeFit | None
    slope: SlopeFit | None
    flat_threshold_deg: float
    time_to_flat_s: float | None
    tau_flat_s: float | None
    problem: str


@dataclass(frozen=True)
class AvalancheResult:
    """One avalanche: its curves (``theta_deg`` is NaN where a frame is not ``ok``), its
    drums, the dispersions over drums, the model's slope at the fitted α (filled by
    :func:`analyze`), and the heat map (``None`` with ``heatmap_problem`` saying why)."""

    index: int
    theta_start_deg: float
    time_s: FloatArray
    theta_deg: FloatArray
    drums: tuple[DrumResult, ...]
    onsets: AvalancheOnsets
    theta_c: Dispersion
    hinge_theta: Dispersion
    slope: Dispersion
    time_to_flat: Dispersion
    tau_flat: Dispersion
    heatmap: HeatMap | None
    heatmap_problem: str
    model_slope_deg_per_decade: float | None = None
    asymptotic_slope_deg_per_decade: float | None = None

    @property
    def theta_c_lower_bound(self) -> bool:
        """True when no drum showed a fast regime: θ_c is then at least the value given."""
        fits = [d.onset for d in self.drums if d.onset is not None]
        return bool(fits) and not any(f.fast_regime_seen for f in fits)

    @property
    def onset_time(self) -> Dispersion:
        return Dispersion.of(
            [d.onset.t_c_s for d in self.drums if d.onset and d.onset.fast_regime_seen]
        )


@dataclass(frozen=True)
class RunResult:
    """One run file's analysis."""

    path: str
    batch: str
    peclet: float
    tau_scaling_s: float
    simulated: bool
    status: str
    protocol: Protocol
    avalanches: tuple[AvalancheResult, ...]


@dataclass(frozen=True)
class Analysis:
    """Every run, and α across them (``None`` when the runs cannot determine it:
    fewer than two batches of different Pe with measured slopes). ``alpha_model`` is the α
    of the model curves: the fitted one, else the protocols' common α (``None`` if they
    differ)."""

    runs: tuple[RunResult, ...]
    alpha: AlphaFit | None
    alpha_model: float | None


def read_protocol(run: RunFile) -> Protocol:
    """The protocol stored in a run file, validated; :class:`RunAnalysisError` if not."""
    try:
        data = tomllib.loads(run.protocol_text)
    except tomllib.TOMLDecodeError as exc:
        raise RunAnalysisError(f"{run.path}: the stored protocol is not TOML: {exc}") from exc
    proto, problems = validate_data(str(run.path), data)
    if proto is None:
        first = problems[0] if problems else None
        what = f"{first.field}: {first.message}" if first else "invalid"
        raise RunAnalysisError(f"{run.path}: the stored protocol is invalid: {what}")
    return proto


def _ok_theta(av: Avalanche) -> FloatArray:
    return np.asarray(np.where(av.quality == Quality.OK.code, av.theta_deg, np.nan), dtype=float)


def _time_to_flat(t: FloatArray, theta: FloatArray, threshold_deg: float) -> float | None:
    """First time after which the running median of |θ| stays below ``threshold_deg``, s."""
    good = np.isfinite(t) & np.isfinite(theta) & (t > 0)
    tg, th = t[good], np.abs(theta[good])
    if tg.size < FLAT_MEDIAN_FRAMES:
        return time_to_flat_s(tg, th, threshold_deg)
    windows = np.lib.stride_tricks.sliding_window_view(th, FLAT_MEDIAN_FRAMES)
    smooth = np.median(windows, axis=1)
    return time_to_flat_s(tg[FLAT_MEDIAN_FRAMES // 2 :][: smooth.size], smooth, threshold_deg)


def _drum(
    index: int, t: FloatArray, theta: FloatArray, onset: OnsetFit | None, problem: str
) -> DrumResult:
    n_ok = int(np.sum(np.isfinite(theta)))
    hinge: TwoRegimeFit | None = None
    slope: SlopeFit | None = None
    problems = [problem] if problem else []
    try:
        hinge = two_regime_fit(t, theta)
        slope = creep_slope(t, theta, hinge)
    except ValueError as exc:
        problems.append(f"creep slope: {exc}")
    rms = onset.rms_deg if onset is not None else 0.0
    threshold = max(FLAT_FLOOR_DEG, 3.0 * rms)
    flat = _time_to_flat(t, theta, threshold) if n_ok else None
    return DrumResult(
        drum=index + 1,
        n_ok=n_ok,
        onset=onset,
        hinge=hinge,
        slope=slope,
        flat_threshold_deg=threshold,
        time_to_flat_s=flat,
        tau_flat_s=None,
        problem="; ".join(problems),
    )


def analyze_avalanche(av: Avalanche, proto: Protocol, with_heatmap: bool = True) -> AvalancheResult:
    """Per-drum fits and dispersions of one avalanche (α-dependent parts left empty)."""
    t = np.asarray(av.time_s, dtype=float)
    theta = _ok_theta(av)
    onsets = avalanche_onsets(t, theta)
    drums = []
    for d in range(theta.shape[1]):
        fit = onsets.fits[d]
        n_ok = int(np.sum(np.isfinite(theta[:, d])))
        problem = "" if fit is not None else f"θ_c: too few usable frames ({n_ok} ok)"
        drums.append(_drum(d, t, theta[:, d], fit, problem))
    hm: HeatMap | None = None
    hm_problem = ""
    onset_times = [d.onset.t_c_s for d in drums if d.onset and d.onset.fast_regime_seen]
    if with_heatmap:
        start = float(np.median(onset_times)) if onset_times else float(t[0]) if t.size else 0.0
        try:
            hm = heat_map(
                av,
                theta,
                start,
                proto.drum.diameter_um,
                proto.batch.diameter_um,
                HEATMAP_WINDOW_S,
                HEATMAP_MAX_LAG_S,
            )
        except (ValueError, OSError) as exc:
            hm_problem = str(exc)
    return AvalancheResult(
        index=av.index,
        theta_start_deg=av.theta_start_deg,
        time_s=t,
        theta_deg=theta,
        drums=tuple(drums),
        onsets=onsets,
        theta_c=Dispersion.of([d.onset.theta_c_deg if d.onset else None for d in drums]),
        hinge_theta=Dispersion.of([d.hinge.theta_c_deg if d.hinge else None for d in drums]),
        slope=Dispersion.of([d.slope.slope_deg_per_decade if d.slope else None for d in drums]),
        time_to_flat=Dispersion.of([d.time_to_flat_s for d in drums]),
        tau_flat=Dispersion(math.nan, math.nan, 0),
        heatmap=hm,
        heatmap_problem=hm_problem,
    )


def analyze_run(path: str, with_heatmap: bool = True) -> RunResult:
    """Analyse one run file; :class:`RunFileError` or :class:`RunAnalysisError` (messages
    starting with the path) when it cannot be read or analysed."""
    with open_run(path) as run:
        proto = read_protocol(run)
        if not run.avalanches:
            raise RunAnalysisError(f"{run.path}: the run holds no avalanche")
        model = pile_model(proto)
        avalanches = tuple(analyze_avalanche(av, proto, with_heatmap) for av in run.avalanches)
        return RunResult(
            path=str(path),
            batch=proto.batch.name,
            peclet=model.peclet,
            tau_scaling_s=model.tau_s,
            simulated=run.simulated,
            status=run.status,
            protocol=proto,
            avalanches=avalanches,
        )


def batch_slope(run: RunResult, av: AvalancheResult) -> BatchSlope | None:
    """What :func:`~labctl.analysis.fits.fit_alpha` needs from one avalanche (None when
    it has no measured slope or θ_c)."""
    if av.slope.n == 0 or av.theta_c.n == 0:
        return None
    slopes = [d.slope for d in av.drums if d.slope is not None]
    if av.slope.n >= 2:
        sigma = av.slope.sd / math.sqrt(av.slope.n)
    else:
        sigma = slopes[0].sigma_deg_per_decade
    m = run.protocol.model
    return BatchSlope(
        peclet=run.peclet,
        slope_deg_per_decade=av.slope.mean,
        sigma_deg_per_decade=sigma,
        theta_start_deg=av.theta_start_deg,
        theta_c_deg=av.theta_c.mean,
        tau_s=run.tau_scaling_s,
        times_s=av.time_s,
        tau_fast_s=m.tau_fast_s,
        n_fast=m.n_fast,
    )


def _with_model(
    run: RunResult, av: AvalancheResult, alpha: float | None, fitted: bool
) -> AvalancheResult:
    """Fill the model slope (at ``alpha``) and, with a fitted α, τ from flattening."""
    batch = batch_slope(run, av)
    if alpha is None or batch is None:
        return av
    drums = list(av.drums)
    if fitted:
        for k, d in enumerate(drums):
            if d.onset is None or d.time_to_flat_s is None:
                continue
            tau = fit_tau(
                av.time_s,
                av.theta_deg[:, d.drum - 1],
                alpha,
                run.peclet,
                d.onset.theta_c_deg,
                max(d.onset.t_c_s, float(av.time_s[0])),
            )
            drums[k] = dataclasses.replace(d, tau_flat_s=tau)
    return dataclasses.replace(
        av,
        drums=tuple(drums),
        tau_flat=Dispersion.of([d.tau_flat_s for d in drums]),
        model_slope_deg_per_decade=model_slope(batch, alpha),
        asymptotic_slope_deg_per_decade=physics.log_slope_deg_per_decade(alpha, run.peclet)
        * math.copysign(1.0, av.theta_start_deg),
    )


def combine(runs: Sequence[RunResult]) -> Analysis:
    """Fit α across analysed runs and fill each avalanche's model slope and τ."""
    batches = [b for r in runs for av in r.avalanches if (b := batch_slope(r, av)) is not None]
    alpha = fit_alpha(batches) if batches else None
    protocol_alphas = {r.protocol.model.alpha for r in runs}
    if alpha is not None:
        alpha_model: float | None = alpha.value
    else:
        alpha_model = protocol_alphas.pop() if len(protocol_alphas) == 1 else None
    done = tuple(
        dataclasses.replace(
            r,
            avalanches=tuple(
                _with_model(r, av, alpha_model, alpha is not None) for av in r.avalanches
            ),
        )
        for r in runs
    )
    return Analysis(done, alpha, alpha_model)


def analyze(paths: Sequence[str], with_heatmap: bool = True) -> Analysis:
    """Analyse run files and fit α across them (see the module docstring); the first file
    that cannot be read or analysed raises :class:`RunFileError` or
    :class:`RunAnalysisError`."""
    return combine([analyze_run(p, with_heatmap) for p in paths])
