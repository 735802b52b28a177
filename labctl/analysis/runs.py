"""The experiment's results from run files: per drum, per avalanche, and across batches.

Per drum (frames of quality ``ok`` only): θ(t); θ_c where the fast regime ends, with the
onset time t_c, the creep law's a = αPe and τ (:mod:`labctl.analysis.onset`); the
straight-line hinge break of :func:`~labctl.analysis.fits.two_regime_fit` for comparison;
the creep window and its slopes (:func:`~labctl.analysis.alpha.creep_window`); α by the
experiment's procedure (:func:`~labctl.analysis.alpha.alpha_from_slope`) and α from the
drum's own creep fit (a/Pe); the time to reach flat, the first time after which the running
median of |θ| over ``FLAT_MEDIAN_FRAMES`` frames first falls below ``max(0.1°, 3 × the onset
fit's rms residual)`` (``None`` when not reached), and τ from it
(:func:`~labctl.analysis.alpha.tau_from_flat`).

Bad drums. A drum is left out of its avalanche's summaries, with the reasons in ``flags``,
when its fits disagree with its own data or with the other drums: no fit; a θ_c off the
other drums' (a break far above θ_c); a creep window that starts above its θ_c (inside the
fast phase); a creep slope or α off the others' spread; a fit whose rms
residual is many times the others'. "Off" is more than ``OUTLIER_Z`` robust standard
deviations from the median (:func:`~labctl.analysis.alpha.robust_summary`).

Per avalanche: robust summaries over the accepted drums (mean, sd, 95 % interval) of θ_c,
the creep slope, τ from the creep fits, τ from the times to flat, the fast phase's
duration; α of the batch both ways with intervals that include the Péclet number's
uncertainty from ``diameter_sd_um``. An avalanche whose slope is not a logarithmic-regime
slope (its creep is over within a decade of the fast phase, low Pe) or whose θ_c is only a
lower bound (no fast regime) says so in ``alpha_problem`` and is left out of the joint α.

Across runs (:func:`combine`): the joint α (:func:`~labctl.analysis.alpha.joint_alpha`) and,
at that α, each avalanche's model slope over its own window.

Nothing here reads the simulation's truth or the protocol's ``[model]``: simulated and real
runs are analysed alike. Times are seconds since the tilt ended, angles degrees.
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
from labctl.analysis.alpha import (
    EMPTY,
    MIN_CREEP_DECADES,
    OUTLIER_Z,
    AlphaEstimate,
    CreepWindow,
    JointAlpha,
    RobustSummary,
    alpha_from_slope,
    batch_alpha,
    creep_window,
    joint_alpha,
    model_slope_deg_per_decade,
    peclet_sigma_log,
    robust_summary,
    tau_from_flat,
)
from labctl.analysis.fits import TwoRegimeFit, two_regime_fit
from labctl.analysis.heatmap import HeatMap, burst_pairs, heat_map
from labctl.analysis.onset import OnsetFit, creep_onset_fit
from labctl.errors import UserError
from labctl.protocol import Protocol, validate_data
from labctl.quality import Quality
from labctl.store import Avalanche, RunFile, open_run

FloatArray = NDArray[np.float64]

FLAT_FLOOR_DEG = 0.1
"""Smallest threshold under which a pile counts as flat, degrees."""
FLAT_MEDIAN_FRAMES = 5
"""Frames in the running median of |θ| that decides when a pile is flat."""
HEATMAP_WINDOW_S = 60.0
HEATMAP_MAX_LAG_S = 5.0
THETA_C_FLOOR_DEG = 0.3
"""Smallest robust spread of θ_c between drums, degrees: a drum is off only beyond
``OUTLIER_Z`` times the larger of this and the drums' own spread."""
MIN_TAU_DRUMS = 3
"""Fewest drums whose creep fit resolves τ for the avalanche to report it."""
TAU_FRAMES = 2.0
"""The creep fit's τ counts as measured when 2τ/a spans this many frame intervals."""
RMS_FACTOR = 4.0
"""A drum whose fit's rms residual exceeds this many times the median drum's (and 0.2°)
does not follow its data."""


class RunAnalysisError(UserError):
    """A run file that can be read but not analysed; the message starts with its path."""


@dataclass(frozen=True)
class DrumResult:
    """One drum of one avalanche (``drum`` counts from 1, as the run file's drum_01…).

    ``slope`` is the creep window with its two lines; ``alpha`` by the experiment's
    procedure, ``alpha_creep`` = a/Pe of the creep fit; ``problem`` what could not be
    computed; ``flags`` why the drum is left out of the avalanche's summaries (empty: kept).
    """

    drum: int
    n_ok: int
    onset: OnsetFit | None
    hinge: TwoRegimeFit | None
    slope: CreepWindow | None
    alpha: float | None
    alpha_creep: float | None
    flat_threshold_deg: float
    time_to_flat_s: float | None
    tau_flat_s: float | None
    problem: str
    flags: tuple[str, ...] = ()

    @property
    def accepted(self) -> bool:
        return not self.flags


@dataclass(frozen=True)
class AvalancheResult:
    """One avalanche: its curves (``theta_deg`` is NaN where a frame is not ``ok``), its
    drums, robust summaries over the accepted drums, α of the batch both ways, why it is
    left out of the joint α (``alpha_problem``, empty if not), the model's slope at the joint
    α over the mean window (filled by :func:`combine`), and the heat map (``None`` with
    ``heatmap_problem`` saying why)."""

    index: int
    theta_start_deg: float
    time_s: FloatArray
    theta_deg: FloatArray
    drums: tuple[DrumResult, ...]
    theta_c: RobustSummary
    hinge_theta: RobustSummary
    slope: RobustSummary
    fast_phase_s: RobustSummary
    tau: RobustSummary
    time_to_flat: RobustSummary
    tau_flat: RobustSummary
    alpha: AlphaEstimate | None
    alpha_creep: AlphaEstimate | None
    alpha_problem: str
    heatmap: HeatMap | None
    heatmap_problem: str
    model_slope_deg_per_decade: float | None = None

    @property
    def theta_c_lower_bound(self) -> bool:
        """True when no drum showed a fast regime: θ_c is then at least the value given."""
        fits = [d.onset for d in self.drums if d.onset is not None]
        return bool(fits) and not any(f.fast_regime_seen for f in fits)

    @property
    def accepted(self) -> tuple[DrumResult, ...]:
        return tuple(d for d in self.drums if d.accepted)


@dataclass(frozen=True)
class RunResult:
    """One run file's analysis. ``peclet_range`` is Pe at d ∓ σ_d; ``tau_scaling_s`` the
    scaling D²η/(Δρ g d³) for comparison."""

    path: str
    batch: str
    peclet: float
    peclet_range: tuple[float, float]
    tau_scaling_s: float
    simulated: bool
    status: str
    protocol: Protocol
    avalanches: tuple[AvalancheResult, ...]


@dataclass(frozen=True)
class Analysis:
    """Every run, and the joint α across them (``None`` when fewer than two batches can
    give one); ``alpha_model`` its value (``None`` without it)."""

    runs: tuple[RunResult, ...]
    alpha: JointAlpha | None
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
    """First time the running median of |θ| (``FLAT_MEDIAN_FRAMES`` frames) falls below
    ``threshold_deg``, s (None if it never does). The first crossing, not the last: a pile
    relaxes monotonically, and a late noisy stretch must not move it."""
    good = np.isfinite(t) & np.isfinite(theta) & (t > 0)
    tg, th = t[good], np.abs(theta[good])
    if tg.size < FLAT_MEDIAN_FRAMES:
        below = np.flatnonzero(th < threshold_deg)
        return float(tg[below[0]]) if below.size else None
    smooth = np.median(np.lib.stride_tricks.sliding_window_view(th, FLAT_MEDIAN_FRAMES), axis=1)
    centre = tg[FLAT_MEDIAN_FRAMES // 2 :][: smooth.size]
    below = np.flatnonzero(smooth < threshold_deg)
    return float(centre[below[0]]) if below.size else None


def _tau_resolved(d: DrumResult, t: FloatArray) -> bool:
    """Whether the creep fit's τ is measured: the creep takes ~2τ/a to enter its logarithmic
    regime (before that it runs at 1/(2τ)), which must span ``TAU_FRAMES`` frame intervals
    after the onset; at large Pe it is over within a frame and only θ_c − ln(τ)/a is fixed."""
    o = d.onset
    if o is None or not o.fast_regime_seen:
        return False
    after = t[t > o.t_c_s]
    spacing = float(after[1] - after[0]) if after.size > 1 else math.inf
    return 2.0 * o.tau_s / o.a >= TAU_FRAMES * spacing


def _drum(index: int, t: FloatArray, theta: FloatArray, peclet: float) -> DrumResult:
    """Every fit of one drum on its own (flags against the other drums come later)."""
    n_ok = int(np.sum(np.isfinite(theta)))
    problems: list[str] = []
    onset: OnsetFit | None = None
    try:
        onset = creep_onset_fit(t, theta)
    except ValueError as exc:
        problems.append(f"θ_c: {exc} ({n_ok} ok frames)")
    hinge: TwoRegimeFit | None = None
    try:
        hinge = two_regime_fit(t, theta)
    except ValueError:
        hinge = None
    window: CreepWindow | None = None
    alpha: float | None = None
    alpha_creep: float | None = None
    tau_flat: float | None = None
    flat: float | None = None
    threshold = FLAT_FLOOR_DEG
    if onset is not None:
        got = creep_window(t, theta, onset.t_c_s, onset.theta_c_deg)
        if isinstance(got, str):
            problems.append(got)
        else:
            window = got
            try:
                alpha = alpha_from_slope(
                    window.onset_slope_deg_per_decade,
                    peclet,
                    onset.theta_c_deg,
                    window.theta_from_deg,
                    window.theta_to_deg,
                )
            except ValueError as exc:
                problems.append(f"α: {exc}")
        alpha_creep = onset.a / peclet
        threshold = max(FLAT_FLOOR_DEG, 3.0 * onset.rms_deg)
        flat = _time_to_flat(t, theta, threshold) if n_ok else None
        if flat is not None:
            tau_flat = tau_from_flat(flat, onset.t_c_s, onset.a, onset.theta_c_deg, threshold)
    return DrumResult(
        drum=index + 1,
        n_ok=n_ok,
        onset=onset,
        hinge=hinge,
        slope=window,
        alpha=alpha,
        alpha_creep=alpha_creep,
        flat_threshold_deg=threshold,
        time_to_flat_s=flat,
        tau_flat_s=tau_flat,
        problem="; ".join(problems),
    )


def _flag_drums(drums: list[DrumResult]) -> list[DrumResult]:
    """The drums with ``flags`` set against their own data and the other drums."""
    flags: list[list[str]] = [[] for _ in drums]
    for k, d in enumerate(drums):
        if d.onset is None:
            flags[k].append(f"no fit ({d.problem})")
        elif d.slope is not None and abs(d.slope.theta_from_deg) >= d.onset.theta_c_deg:
            flags[k].append(
                f"creep window starts at {abs(d.slope.theta_from_deg):.2f}°, above its θ_c "
                f"{d.onset.theta_c_deg:.2f}° (inside the fast phase)"
            )
    fitted = [d.onset for d in drums]
    theta_c = robust_summary(
        [f.theta_c_deg if f is not None else None for f in fitted], floor=THETA_C_FLOOR_DEG
    )
    for k in theta_c.outliers:
        f = fitted[k]
        assert f is not None
        flags[k].append(
            f"θ_c {f.theta_c_deg:.2f}° off the other drums' {theta_c.mean:.2f} ± {theta_c.sd:.2f}°"
        )
    rms = [f.rms_deg for f in fitted if f is not None]
    if rms:
        limit = max(RMS_FACTOR * float(np.median(rms)), 0.2)
        for k, f in enumerate(fitted):
            if f is not None and f.rms_deg > limit:
                flags[k].append(f"fit rms {f.rms_deg:.2f}° does not follow its data")
    # Slopes and α against the spread of the drums not flagged so far.
    clean = [not fl for fl in flags]
    for name, values in (
        ("creep slope", [d.slope.slope_deg_per_decade if d.slope else None for d in drums]),
        ("α", [d.alpha for d in drums]),
    ):
        ref = [abs(v) for v, ok in zip(values, clean, strict=True) if ok and v is not None]
        if len(ref) < 3:
            continue
        centre = float(np.median(ref))
        spread = max(1.4826 * float(np.median(np.abs(np.array(ref) - centre))), 0.02 * centre)
        for k, v in enumerate(values):
            if v is not None and abs(abs(v) - centre) > OUTLIER_Z * spread:
                flags[k].append(f"{name} {v:.3g} off the other drums' {centre:.3g} ± {spread:.2g}")
    return [dataclasses.replace(d, flags=tuple(fl)) for d, fl in zip(drums, flags, strict=True)]


def _alpha_problem(drums: Sequence[DrumResult], lower_bound: bool) -> str:
    """Why this avalanche's slope cannot enter the joint α ("" when it can)."""
    if lower_bound:
        return "no fast regime seen: θ_c is only a lower bound and the creep did not start there"
    spans = [
        math.log10(d.slope.t_to_s / d.onset.t_c_s)
        for d in drums
        if d.slope is not None and d.onset is not None and d.onset.t_c_s > 0
    ]
    if not spans:
        return (
            "no drum has a creep window: the pile nears flat before the window could start "
            "(low Pe: the measurable part of the curve is the end of the fast phase)"
        )
    span = float(np.median(spans))
    if span < MIN_CREEP_DECADES:
        return (
            f"the creep window ends {span:.2f} decades after the fast phase (< "
            f"{MIN_CREEP_DECADES:g}): low Pe, the measurable window is the end of the fast "
            "phase and the exponential tail, not a logarithmic regime"
        )
    return ""


def analyze_curves(
    t_s: FloatArray,
    theta_deg: FloatArray,
    theta_start_deg: float,
    peclet: float,
    sigma_log_peclet: float,
    index: int = 1,
) -> AvalancheResult:
    """Per-drum fits, flags and robust summaries of one avalanche's curves.

    ``t_s`` (n,) seconds since the tilt ended; ``theta_deg`` (n, drums) degrees, NaN where a
    frame is not usable; ``sigma_log_peclet`` the σ of ln Pe
    (:func:`~labctl.analysis.alpha.peclet_sigma_log`). No heat map (see
    :func:`analyze_avalanche`); the joint-α part is left empty."""
    t = np.asarray(t_s, dtype=float)
    theta = np.asarray(theta_deg, dtype=float)
    drums = _flag_drums([_drum(d, t, theta[:, d], peclet) for d in range(theta.shape[1])])
    good = [d for d in drums if d.accepted]
    lower_bound = bool(good) and not any(d.onset and d.onset.fast_regime_seen for d in good)
    onset_times = [d.onset.t_c_s for d in good if d.onset and d.onset.fast_regime_seen]
    return AvalancheResult(
        index=index,
        theta_start_deg=theta_start_deg,
        time_s=t,
        theta_deg=theta,
        drums=tuple(drums),
        theta_c=_summary([d.onset.theta_c_deg if d.onset else None for d in good]),
        hinge_theta=_summary([abs(d.hinge.theta_c_deg) if d.hinge else None for d in good]),
        slope=_summary([d.slope.slope_deg_per_decade if d.slope else None for d in good]),
        fast_phase_s=_summary(onset_times),
        tau=_tau_summary([d.onset.tau_tan_s for d in good if d.onset and _tau_resolved(d, t)]),
        time_to_flat=_summary([d.time_to_flat_s for d in good]),
        tau_flat=_summary([d.tau_flat_s for d in good]),
        alpha=batch_alpha([d.alpha for d in good if d.alpha is not None], sigma_log_peclet),
        alpha_creep=batch_alpha(
            [d.alpha_creep for d in good if d.alpha_creep is not None], sigma_log_peclet
        ),
        alpha_problem=_alpha_problem(good, lower_bound),
        heatmap=None,
        heatmap_problem="",
    )


def analyze_avalanche(
    av: Avalanche, proto: Protocol, peclet: float, with_heatmap: bool = True
) -> AvalancheResult:
    """:func:`analyze_curves` of a stored avalanche (``ok`` frames), with its heat map."""
    theta = _ok_theta(av)
    sigma_pe = peclet_sigma_log(proto.batch.diameter_um, proto.batch.diameter_sd_um)
    result = analyze_curves(av.time_s, theta, av.theta_start_deg, peclet, sigma_pe, av.index)
    if not with_heatmap:
        return result
    t = result.time_s
    onset_times = [d.onset.t_c_s for d in result.accepted if d.onset and d.onset.fast_regime_seen]
    start = float(np.median(onset_times)) if onset_times else float(t[0]) if t.size else 0.0
    # The experiment's maps: pairs of a burst of close frames during the creep (the first
    # burst after the fast phase), else consecutive frames in a window after the onset.
    bursts = [b for b in proto.record.bursts if b.at_s >= start]
    pairs = None
    if bursts:
        b = min(bursts, key=lambda x: x.at_s)
        pairs = burst_pairs(t, b.at_s, b.frames, b.interval_s)
    try:
        hm = heat_map(
            av,
            theta,
            start,
            proto.drum.diameter_um,
            proto.batch.diameter_um,
            HEATMAP_WINDOW_S,
            HEATMAP_MAX_LAG_S,
            pairs=pairs,
        )
    except (ValueError, OSError) as exc:
        return dataclasses.replace(result, heatmap_problem=str(exc))
    return dataclasses.replace(result, heatmap=hm)


def _tau_summary(taus: Sequence[float]) -> RobustSummary:
    """τ of the creep fits that resolve it: at least ``MIN_TAU_DRUMS`` drums, outliers (in
    log τ, where a degenerate fit wanders) left out; empty otherwise."""
    if len(taus) < MIN_TAU_DRUMS:
        return EMPTY
    logs = robust_summary([math.log(x) for x in taus])
    kept = [x for k, x in enumerate(taus) if k not in logs.outliers]
    return robust_summary(kept, z=math.inf)


def _summary(values: Sequence[float | None]) -> RobustSummary:
    """Summary of the accepted drums' values (outliers already flagged: none removed)."""
    return robust_summary(values, z=math.inf) if values else EMPTY


def analyze_run(path: str, with_heatmap: bool = True) -> RunResult:
    """Analyse one run file; :class:`RunFileError` or :class:`RunAnalysisError` (messages
    starting with the path) when it cannot be read or analysed."""
    with open_run(path) as run:
        proto = read_protocol(run)
        if not run.avalanches:
            raise RunAnalysisError(f"{run.path}: the run holds no avalanche")
        b = proto.batch
        d_m = b.diameter_um * 1e-6
        peclet = physics.peclet_number(d_m, proto.delta_rho_kg_m3, b.temperature_k)
        pe_range = physics.peclet_range(peclet, b.diameter_um, b.diameter_sd_um)
        avalanches = tuple(
            analyze_avalanche(av, proto, peclet, with_heatmap) for av in run.avalanches
        )
        return RunResult(
            path=str(path),
            batch=proto.batch.name,
            peclet=peclet,
            peclet_range=pe_range,
            tau_scaling_s=physics.tau_s(
                proto.drum.diameter_um * 1e-6, b.viscosity_pa_s, proto.delta_rho_kg_m3, d_m
            ),
            simulated=run.simulated,
            status=run.status,
            protocol=proto,
            avalanches=avalanches,
        )


def _label(run: RunResult, av: AvalancheResult) -> str:
    return run.batch if len(run.avalanches) == 1 else f"{run.batch} #{av.index}"


def _model_slope(av: AvalancheResult, peclet: float, alpha: float) -> float | None:
    """The model's slope at ``alpha`` over the accepted drums' mean window, deg/decade."""
    windows = [d.slope for d in av.accepted if d.slope is not None]
    if not windows or av.theta_c.n == 0:
        return None
    try:
        return model_slope_deg_per_decade(
            alpha,
            peclet,
            av.theta_c.mean,
            float(np.mean([w.theta_from_deg for w in windows])),
            float(np.mean([w.theta_to_deg for w in windows])),
        )
    except ValueError:
        return None


def combine(runs: Sequence[RunResult], include_all: bool = False) -> Analysis:
    """The joint α across analysed runs, and each avalanche's model slope at it.

    Avalanches with an ``alpha_problem`` are left out (with their reason in the result)
    unless ``include_all``."""
    used: list[tuple[str, AlphaEstimate]] = []
    excluded: list[tuple[str, str]] = []
    for r in runs:
        for av in r.avalanches:
            label = _label(r, av)
            if av.alpha is None:
                excluded.append((label, av.alpha_problem or "no drum gave α"))
            elif av.alpha_problem and not include_all:
                excluded.append((label, av.alpha_problem))
            else:
                used.append((label, av.alpha))
    alpha = joint_alpha(used, excluded)
    value = alpha.value if alpha is not None else None
    done = tuple(
        dataclasses.replace(
            r,
            avalanches=tuple(
                dataclasses.replace(
                    av,
                    model_slope_deg_per_decade=(
                        _model_slope(av, r.peclet, value) if value is not None else None
                    ),
                )
                for av in r.avalanches
            ),
        )
        for r in runs
    )
    return Analysis(done, alpha, value)


def analyze(paths: Sequence[str], with_heatmap: bool = True) -> Analysis:
    """Analyse run files and fit α across them (see the module docstring); the first file
    that cannot be read or analysed raises :class:`RunFileError` or
    :class:`RunAnalysisError`."""
    return combine([analyze_run(p, with_heatmap) for p in paths])
