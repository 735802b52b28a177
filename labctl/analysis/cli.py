"""``labctl analyze RUN.h5... [--json] [--figures DIR]``: the experiment's results.

:func:`run` prints a table (or JSON) of θ_c, creep slopes, times to flat and τ per
avalanche, α across the runs, and the heat-map numbers; with ``figures`` it writes the PNG
figures of :mod:`labctl.analysis.figures` into that folder. A file that cannot be read or
analysed gives one line ``FILE: reason`` on stderr and exit code 1 (nothing else is
printed then); so does ``--figures`` without matplotlib.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any, TextIO

import numpy as np

from labctl.analysis.alpha import AlphaEstimate, RobustSummary
from labctl.analysis.runs import (
    Analysis,
    AvalancheResult,
    DrumResult,
    RunAnalysisError,
    RunResult,
    analyze_run,
    combine,
    read_protocol,
)
from labctl.store import RunFileError, open_run

MATPLOTLIB_MISSING = (
    "labctl analyze --figures needs matplotlib, which is not installed: "
    "pip install 'labctl[analysis]'"
)


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _summary(s: RobustSummary) -> dict[str, Any]:
    return {
        "mean": _num(s.mean),
        "sd": _num(s.sd),
        "ci95": [_num(s.ci95[0]), _num(s.ci95[1])],
        "n": s.n,
    }


def _alpha(e: AlphaEstimate | None) -> dict[str, Any] | None:
    if e is None:
        return None
    return {
        "value": _num(e.value),
        "ci95": [_num(e.ci95[0]), _num(e.ci95[1])],
        "sigma_log_drums": _num(e.sigma_log_stat),
        "sigma_log_peclet": _num(e.sigma_log_peclet),
        "n_drums": e.n,
    }


def _drum_json(d: DrumResult) -> dict[str, Any]:
    o, s, h = d.onset, d.slope, d.hinge
    return {
        "drum": d.drum,
        "n_ok": d.n_ok,
        "accepted": d.accepted,
        "flags": list(d.flags),
        "theta_c_deg": _num(o.theta_c_deg) if o else None,
        "theta_c_sigma_deg": _num(o.theta_c_sigma_deg) if o else None,
        "t_c_s": _num(o.t_c_s) if o else None,
        "fast_regime_seen": o.fast_regime_seen if o else None,
        "creep_a": _num(o.a) if o else None,
        "tau_s": _num(o.tau_tan_s) if o else None,
        "rms_deg": _num(o.rms_deg) if o else None,
        "hinge_theta_deg": _num(abs(h.theta_c_deg)) if h else None,
        "hinge_t_s": _num(h.t_break_s) if h else None,
        "slope_deg_per_decade": _num(s.slope_deg_per_decade) if s else None,
        "slope_sigma_deg_per_decade": _num(s.sigma_deg_per_decade) if s else None,
        "onset_slope_deg_per_decade": _num(s.onset_slope_deg_per_decade) if s else None,
        "creep_window_s": [_num(s.t_from_s), _num(s.t_to_s)] if s else None,
        "creep_window_deg": [_num(s.theta_from_deg), _num(s.theta_to_deg)] if s else None,
        "alpha": _num(d.alpha),
        "alpha_creep": _num(d.alpha_creep),
        "flat_threshold_deg": _num(d.flat_threshold_deg),
        "time_to_flat_s": _num(d.time_to_flat_s),
        "tau_flat_s": _num(d.tau_flat_s),
        "problem": d.problem,
    }


def _heatmap_json(av: AvalancheResult) -> dict[str, Any] | None:
    hm = av.heatmap
    if hm is None:
        return None
    return {
        "t_from_s": _num(hm.t_from_s),
        "t_to_s": _num(hm.t_to_s),
        "n_pairs": hm.n_pairs,
        "lag_s": [_num(hm.lag_min_s), _num(hm.lag_max_s)],
        "fluid_dn": _num(hm.fluid_dn),
        "top_dn": _num(hm.top_dn),
        "deep_dn": _num(hm.deep_dn),
        "band_beads": _num(hm.band_beads),
        "band_beads_ci95": [_num(hm.band_beads_ci95[0]), _num(hm.band_beads_ci95[1])],
        "bead_px": _num(hm.bead_px),
        "registration_score": _num(hm.registration_score),
    }


def _avalanche_json(run: RunResult, av: AvalancheResult) -> dict[str, Any]:
    return {
        "index": av.index,
        "theta_start_deg": av.theta_start_deg,
        "theta_c_deg": _summary(av.theta_c),
        "theta_c_lower_bound": av.theta_c_lower_bound,
        "hinge_theta_deg": _num(av.hinge_theta.mean),
        "slope_deg_per_decade": _summary(av.slope),
        "model_slope_deg_per_decade": _num(av.model_slope_deg_per_decade),
        "alpha": _alpha(av.alpha),
        "alpha_creep": _alpha(av.alpha_creep),
        "alpha_problem": av.alpha_problem,
        "fast_phase_s": _summary(av.fast_phase_s),
        "tau_s": _summary(av.tau),
        "time_to_flat_s": _summary(av.time_to_flat),
        "tau_flat_s": _summary(av.tau_flat),
        "tau_scaling_s": _num(run.tau_scaling_s),
        "drums_left_out": [d.drum for d in av.drums if not d.accepted],
        "heatmap": _heatmap_json(av),
        "heatmap_problem": av.heatmap_problem,
        "drums": [_drum_json(d) for d in av.drums],
    }


def analysis_json(analysis: Analysis) -> dict[str, Any]:
    """The JSON document of ``labctl analyze --json`` (NaN written as null)."""
    fit = analysis.alpha
    alpha = (
        None
        if fit is None
        else {
            "value": fit.value,
            "ci95": [_num(fit.ci95[0]), _num(fit.ci95[1])],
            "chi2": _num(fit.chi2),
            "n_batches": fit.n_batches,
            "used": list(fit.used),
            "excluded": [{"avalanche": k, "reason": why} for k, why in fit.excluded],
        }
    )
    return {
        "alpha": alpha,
        "runs": [
            {
                "file": r.path,
                "batch": r.batch,
                "peclet": r.peclet,
                "peclet_range": list(r.peclet_range),
                "tau_scaling_s": r.tau_scaling_s,
                "simulated": r.simulated,
                "status": r.status,
                "avalanches": [_avalanche_json(r, av) for av in r.avalanches],
            }
            for r in analysis.runs
        ],
    }


def _pm(s: RobustSummary, spec: str) -> str:
    if s.n == 0:
        return "-"
    half = 0.5 * (s.ci95[1] - s.ci95[0])
    return f"{s.mean:{spec}} ± {half:{spec}}" if math.isfinite(half) else f"{s.mean:{spec}}"


def _interval(e: AlphaEstimate | None) -> str:
    if e is None:
        return "-"
    return f"{e.value:.3f} [{e.ci95[0]:.2f}, {e.ci95[1]:.2f}]"


def _opt(v: float | None, spec: str) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:{spec}}"


def format_table(analysis: Analysis) -> str:
    """The terminal table: one row per avalanche, then α and the notes."""
    head = (
        f"{'batch':<20} {'Pe':>5} {'θ_start':>7} {'θ_c (deg)':>14} {'slope (°/dec)':>16} "
        f"{'α (paper)':>19} {'α (creep fit)':>19} {'τ (s)':>11} {'τ flat (s)':>11} "
        f"{'fast (s)':>8} {'drums':>5}"
    )
    lines = [head, "-" * len(head)]
    notes: list[str] = []
    for r in analysis.runs:
        for av in r.avalanches:
            name = r.batch if len(r.avalanches) == 1 else f"{r.batch} #{av.index}"
            theta_c = ("≥" if av.theta_c_lower_bound else "") + _pm(av.theta_c, ".2f")
            lines.append(
                f"{name:<20} {r.peclet:>5.3g} {av.theta_start_deg:>7.3g} {theta_c:>14} "
                f"{_pm(av.slope, '.3f'):>16} {_interval(av.alpha):>19} "
                f"{_interval(av.alpha_creep):>19} {_pm(av.tau, '.3g'):>11} "
                f"{_pm(av.tau_flat, '.3g'):>11} {_opt(av.fast_phase_s.mean, '.3g'):>8} "
                f"{len(av.accepted):>2}/{len(av.drums):<2}"
            )
            if av.theta_c_lower_bound:
                notes.append(f"{name}: no fast regime seen: the creep starts at once (θ_c ≥ value)")
            for d in av.drums:
                if d.flags:
                    notes.append(f"{name}: drum {d.drum} left out: {'; '.join(d.flags)}")
                elif d.problem:
                    notes.append(f"{name}: drum {d.drum}: {d.problem}")
            hm = av.heatmap
            if hm is not None:
                lo, hi = hm.band_beads_ci95
                band = (
                    f"{hm.band_beads:.1f} beads (95 % {lo:.1f}–{hi:.1f})"
                    if math.isfinite(hm.band_beads) and math.isfinite(lo)
                    else f"{hm.band_beads:.1f} beads"
                    if math.isfinite(hm.band_beads)
                    else "none"
                )
                lag = f"{hm.lag_min_s:.3g}"
                if hm.lag_max_s > 1.001 * hm.lag_min_s:
                    lag += f"–{hm.lag_max_s:.3g}"
                notes.append(
                    f"{name}: heat map {hm.t_from_s:.3g}–{hm.t_to_s:.3g} s, {hm.n_pairs} pairs "
                    f"at {lag} s lag: top band {hm.top_dn:.2f} DN, "
                    f"deep pile {hm.deep_dn:.2f}, fluid {hm.fluid_dn:.2f}; active band {band}"
                )
            elif av.heatmap_problem:
                notes.append(f"{name}: no heat map: {av.heatmap_problem}")
    lines.append("")
    fit = analysis.alpha
    if fit is None:
        lines.append("α: not determined (needs at least two batches that can give it)")
    else:
        lo, hi = fit.ci95
        lines.append(
            f"α = {fit.value:.4g}, 95 % interval {lo:.4g} – {hi:.4g} ({fit.n_batches} "
            f"avalanches, χ² = {fit.chi2:.3g}; Pe uncertainty from diameter_sd_um included)"
        )
        lines.extend(f"left out of α: {k}: {why}" for k, why in fit.excluded)
    lines.append(
        "θ_c, slope, τ: mean ± 95 % half-interval over the accepted drums; α (paper): the "
        "creep law from θ_c matched to the measured slope; α (creep fit): a/Pe"
    )
    lines.extend(notes)
    return "\n".join(lines)


def _unreadable(path: str) -> str | None:
    """Why ``path`` cannot be analysed, checked cheaply (file and protocol), or None."""
    try:
        with open_run(path) as rf:
            read_protocol(rf)
            if not rf.avalanches:
                return f"{rf.path}: the run holds no avalanche"
    except (RunFileError, RunAnalysisError) as exc:
        return str(exc)
    return None


def report(analysis: Analysis, as_json: bool, figures: str | None, out: TextIO) -> int:
    """Print the table or JSON of ``analysis`` to ``out`` and write the figures into
    ``figures`` (if given); returns the exit code (1 if the figures cannot be written)."""
    if as_json:
        json.dump(analysis_json(analysis), out, indent=2, ensure_ascii=False)
        out.write("\n")
    else:
        print(format_table(analysis), file=out)
    if figures is not None:
        from labctl.analysis.figures import write_figures

        try:
            written = write_figures(analysis, figures)
        except OSError as exc:
            print(f"{figures}: cannot write the figures: {exc}", file=sys.stderr)
            return 1
        if not as_json:
            print(f"figures: {', '.join(str(p) for p in written)}", file=out)
    return 0


def run(paths: list[str], as_json: bool, figures: str | None, out: TextIO) -> int:
    """``labctl analyze``: analyse ``paths``; print a table or JSON to ``out``; with
    ``figures``, write the PNG figures into that folder. Returns the exit code.

    Every file is checked before any is analysed, so that all unreadable ones are named at
    once (one line each on stderr) and nothing else is printed then.
    """
    if figures is not None:
        from labctl.analysis.figures import matplotlib_missing

        if matplotlib_missing():
            print(MATPLOTLIB_MISSING, file=sys.stderr)
            return 1
    if not paths:
        print("labctl analyze: give at least one run file", file=sys.stderr)
        return 1
    failed = [why for p in paths if (why := _unreadable(p)) is not None]
    runs: list[RunResult] = []
    if not failed:
        for path in paths:
            try:
                runs.append(analyze_run(path))
            except (RunFileError, RunAnalysisError) as exc:
                failed.append(str(exc))
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                failed.append(f"{path}: cannot be analysed: {exc}")
    if failed:
        for line in failed:
            print(line.splitlines()[0], file=sys.stderr)
        return 1
    return report(combine(runs), as_json, figures, out)
