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

from labctl.analysis.runs import (
    Analysis,
    AvalancheResult,
    Dispersion,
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


def _dispersion(d: Dispersion) -> dict[str, Any]:
    return {"mean": _num(d.mean), "sd": _num(d.sd), "n": d.n}


def _drum_json(d: DrumResult) -> dict[str, Any]:
    o, s, h = d.onset, d.slope, d.hinge
    return {
        "drum": d.drum,
        "n_ok": d.n_ok,
        "theta_c_deg": _num(o.theta_c_deg) if o else None,
        "theta_c_sigma_deg": _num(o.theta_c_sigma_deg) if o else None,
        "t_c_s": _num(o.t_c_s) if o else None,
        "fast_regime_seen": o.fast_regime_seen if o else None,
        "shared_laws": o.shared_laws if o else None,
        "creep_a": _num(o.a) if o else None,
        "hinge_theta_deg": _num(abs(h.theta_c_deg)) if h else None,
        "hinge_t_s": _num(h.t_break_s) if h else None,
        "slope_deg_per_decade": _num(s.slope_deg_per_decade) if s else None,
        "slope_sigma_deg_per_decade": _num(s.sigma_deg_per_decade) if s else None,
        "creep_window_s": [_num(s.t_from_s), _num(s.t_to_s)] if s else None,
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
        "bead_px": _num(hm.bead_px),
        "registration_score": _num(hm.registration_score),
    }


def _avalanche_json(run: RunResult, av: AvalancheResult) -> dict[str, Any]:
    return {
        "index": av.index,
        "theta_start_deg": av.theta_start_deg,
        "theta_c_deg": _num(av.theta_c.mean),
        "theta_c_sd_deg": _num(av.theta_c.sd),
        "theta_c_n": av.theta_c.n,
        "theta_c_lower_bound": av.theta_c_lower_bound,
        "theta_c_systematic_deg": _num(av.onsets.theta_c_systematic_deg),
        "hinge_theta_deg": _num(av.hinge_theta.mean),
        "slope_deg_per_decade": _num(av.slope.mean),
        "slope_sd_deg_per_decade": _num(av.slope.sd),
        "slope_n": av.slope.n,
        "model_slope_deg_per_decade": _num(av.model_slope_deg_per_decade),
        "asymptotic_slope_deg_per_decade": _num(av.asymptotic_slope_deg_per_decade),
        "time_to_flat_s": _dispersion(av.time_to_flat),
        "tau_flat_s": _dispersion(av.tau_flat),
        "tau_creep_s": _num(av.onsets.tau_s),
        "tau_fast_s": _num(av.onsets.tau_fast_s),
        "tau_scaling_s": _num(run.tau_scaling_s),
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
        }
    )
    return {
        "alpha": alpha,
        "alpha_model": _num(analysis.alpha_model),
        "runs": [
            {
                "file": r.path,
                "batch": r.batch,
                "peclet": r.peclet,
                "tau_scaling_s": r.tau_scaling_s,
                "simulated": r.simulated,
                "status": r.status,
                "avalanches": [_avalanche_json(r, av) for av in r.avalanches],
            }
            for r in analysis.runs
        ],
    }


def _pm(d: Dispersion, spec: str) -> str:
    if d.n == 0:
        return "-"
    sd = f" ± {d.sd:{spec}}" if math.isfinite(d.sd) else ""
    return f"{d.mean:{spec}}{sd}"


def _opt(v: float | None, spec: str) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:{spec}}"


def format_table(analysis: Analysis) -> str:
    """The terminal table: one row per avalanche, then α and the heat maps."""
    head = (
        f"{'batch':<20} {'Pe':>6} {'θ_start':>7} {'θ_c (deg)':>15} {'line':>5} "
        f"{'slope (deg/decade)':>18} {'model':>7} {'flat (s)':>12} "
        f"{'τ flat/creep/scaling (s)':>26}"
    )
    lines = [head, "-" * len(head)]
    notes: list[str] = []
    for r in analysis.runs:
        for av in r.avalanches:
            name = r.batch if len(r.avalanches) == 1 else f"{r.batch} #{av.index}"
            theta_c = ("≥" if av.theta_c_lower_bound else "") + _pm(av.theta_c, ".2f")
            flat = f"{av.time_to_flat.mean:.3g} ({av.time_to_flat.n})" if av.time_to_flat.n else "-"
            tau = (
                f"{_opt(av.tau_flat.mean, '.3g')}/{_opt(av.onsets.tau_s, '.3g')}"
                f"/{r.tau_scaling_s:.3g}"
            )
            lines.append(
                f"{name:<20} {r.peclet:>6.3g} {av.theta_start_deg:>7.3g} {theta_c:>15} "
                f"{_opt(av.hinge_theta.mean, '.2f'):>5} {_pm(av.slope, '.3f'):>18} "
                f"{_opt(av.model_slope_deg_per_decade, '.3f'):>7} {flat:>12} {tau:>26}"
            )
            if av.theta_c_lower_bound:
                notes.append(f"{name}: no fast regime seen: the creep starts at once (θ_c ≥ value)")
            problems = [f"drum {d.drum}: {d.problem}" for d in av.drums if d.problem]
            notes.extend(f"{name}: {p}" for p in problems)
            hm = av.heatmap
            if hm is not None:
                band = f"{hm.band_beads:.1f} beads" if math.isfinite(hm.band_beads) else "none"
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
        lines.append("α: not determined (needs slopes of at least two batches of different Pe)")
    else:
        lo, hi = fit.ci95
        lines.append(
            f"α = {fit.value:.4g}, 95 % interval {_opt(lo, '.4g')} – {_opt(hi, '.4g')} "
            f"({fit.n_batches} avalanches, χ² = {fit.chi2:.3g})"
        )
    lines.append(
        "θ_c: mean ± sd over drums of the angle where the fast law gives way to the creep "
        "law; line: the straight-line break in θ vs log t"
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
