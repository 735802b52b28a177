"""The analysis on simulated 48 h runs of the six shipped batches, against the world's truth.

Makes one simulated run per batch (``labctl run``, a different seed per batch: six
samples), analyses them with :mod:`labctl.analysis` exactly as ``labctl analyze`` does,
and prints per batch: Pe, θ_c (mean ± sd over drums) beside the simulated world's mean
θ_c of the same drums, the straight-line hinge break, the creep slope beside the model's
slope at the fitted α (same extraction procedure) and the asymptote −ln 10/(αPe), τ from
flattening and from the onset fit beside the scaling, and the heat-map levels; then α
fitted on the five water batches and on all six, beside the world's α (the harmonic mean
over the drums, which is what the slopes measure). The truth is read only here, to check.

    python benchmarks/analysis.py [--out DIR] [--reuse] [--figures DIR]

``--out`` keeps the run files (default: a temporary folder, deleted afterwards);
``--reuse`` analyses the runs already in ``--out`` instead of making them; ``--figures``
writes the example figures (docs/analysis-*.png are made with ``--figures docs``; the heat
map there is the 2.68 µm batch's). A 48 h run takes about half a minute; the runs are made
one after the other.
"""

from __future__ import annotations

import argparse
import io
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from labctl.analysis.figures import (
    heatmap_figure,
    regimes_figure,
    save_png,
    slopes_figure,
    theta_figure,
)
from labctl.analysis.runs import Analysis, RunResult, analyze_run, combine
from labctl.backends import sample_config
from labctl.cli import main
from labctl.clock import VirtualClock
from labctl.store import open_run
from simulators.kinematics import AxisKinematics
from simulators.world import World

ROOT = Path(__file__).resolve().parents[1]
BATCHES = {
    "silica-1.55um": 1,
    "silica-2.06um": 2,
    "silica-2.36um": 3,
    "silica-2.68um": 4,
    "silica-4.40um": 5,
    "silica-2.36um-nacl": 6,
}
"""Batch → seed of its simulated sample."""
WATER = [b for b in BATCHES if not b.endswith("nacl")]
HEATMAP_BATCH = "silica-2.68um"


def make_runs(out: Path, reuse: bool) -> dict[str, Path]:
    paths: dict[str, Path] = {}
    for batch, seed in BATCHES.items():
        folder = out / batch
        found = sorted(folder.glob("*.h5")) if folder.is_dir() else []
        if reuse and found:
            paths[batch] = found[-1]
            continue
        t0 = time.perf_counter()
        protocol = str(ROOT / "protocols" / f"{batch}.toml")
        code = main(["run", protocol, "--out", str(folder), "--seed", str(seed)], io.StringIO())
        if code != 0:
            raise SystemExit(f"labctl run {protocol} failed with exit code {code}")
        paths[batch] = sorted(folder.glob("*.h5"))[-1]
        print(f"  made {batch} (seed {seed}) in {time.perf_counter() - t0:.0f} s")
    return paths


def world_truth(path: Path, run: RunResult) -> tuple[float, float, float]:
    """(mean θ_c deg, harmonic mean α, mean α) of the simulated drums."""
    with open_run(path) as rf:
        seed = rf.seed
    clock = VirtualClock()
    world = World(sample_config(run.protocol), AxisKinematics(clock), clock, seed or 0)
    return (
        float(np.degrees(world.theta_c_rad).mean()),
        float(1.0 / np.mean(1.0 / world.alpha)),
        float(world.alpha.mean()),
    )


def fmt(v: float | None, spec: str) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:{spec}}"


def alpha_line(name: str, analysis: Analysis, alphas: list[float]) -> str:
    fit = analysis.alpha
    world = 1.0 / np.mean(1.0 / np.asarray(alphas))
    if fit is None:
        return f"{name}: α not determined (world {world:.4f})"
    lo, hi = fit.ci95
    inside = lo is not None and hi is not None and lo <= world <= hi
    return (
        f"{name}: α = {fit.value:.4f}, 95 % {fmt(lo, '.4f')} – {fmt(hi, '.4f')}, χ² {fit.chi2:.2f}"
        f" | world α (harmonic mean of the drums) {world:.4f}, nominal 2.64 "
        f"({100 * (fit.value / 2.64 - 1):+.2f} %; world inside the interval: {inside})"
    )


def main_bench() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--reuse", action="store_true")
    parser.add_argument("--figures", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="labctl-analysis-"))
    try:
        print(f"runs in {out}")
        paths = make_runs(out, args.reuse)
        t0 = time.perf_counter()
        runs = {b: analyze_run(str(p)) for b, p in paths.items()}
        water = combine([runs[b] for b in WATER])
        every = combine(list(runs.values()))
        print(f"analysis of {len(runs)} runs: {time.perf_counter() - t0:.0f} s\n")
        truth = {b: world_truth(paths[b], runs[b]) for b in runs}
        head = (
            f"{'batch':<19} {'Pe':>6} {'θ_c (deg)':>13} {'world':>6} {'line':>5} "
            f"{'slope':>15} {'model':>7} {'asym.':>7} {'τ flat':>10} {'τ creep':>7} "
            f"{'τ scal.':>7} {'top/deep/fluid (DN)':>20} {'band':>5}"
        )
        print(head)
        print("-" * len(head))
        by_batch = {r.batch: r for r in every.runs}
        for batch, run in by_batch.items():
            av = run.avalanches[0]
            hm = av.heatmap
            levels = f"{hm.top_dn:.1f}/{hm.deep_dn:.1f}/{hm.fluid_dn:.1f}" if hm else "-"
            band = fmt(hm.band_beads, ".1f") if hm else "-"
            bound = "≥" if av.theta_c_lower_bound else ""
            tau_flat = (
                f"{av.tau_flat.mean:.0f}±{fmt(av.tau_flat.sd, '.0f')} ({av.tau_flat.n})"
                if av.tau_flat.n
                else "-"
            )
            print(
                f"{batch:<19} {run.peclet:>6.1f} "
                f"{bound + f'{av.theta_c.mean:.2f}±{av.theta_c.sd:.2f}':>13} "
                f"{truth[batch][0]:>6.2f} {av.hinge_theta.mean:>5.2f} "
                f"{f'{av.slope.mean:.3f}±{av.slope.sd:.3f}':>15} "
                f"{fmt(av.model_slope_deg_per_decade, '.3f'):>7} "
                f"{fmt(av.asymptotic_slope_deg_per_decade, '.3f'):>7} {tau_flat:>10} "
                f"{fmt(av.onsets.tau_s, '.0f'):>7} {run.tau_scaling_s:>7.0f} {levels:>20} "
                f"{band:>5}"
            )
        print()
        print(alpha_line("five water batches", water, [truth[b][1] for b in WATER]))
        print(alpha_line("all six batches   ", every, [truth[b][1] for b in runs]))
        print(
            "θ_c: mean ± sd over drums where the fast law gives way to the creep law (≥: no "
            "fast regime seen, the creep starts at once); world: the simulated drums' mean; "
            "line: the straight-line hinge break; slopes in deg/decade (model and asymptote "
            "at the six-batch α); τ in s."
        )
        if args.figures is not None:
            args.figures.mkdir(parents=True, exist_ok=True)
            written = []
            for name, fig in (
                ("analysis-theta.png", theta_figure(every)),
                ("analysis-regimes.png", regimes_figure(every)),
                ("analysis-slopes.png", slopes_figure(every)),
            ):
                save_png(fig, args.figures / name)
                written.append(name)
            run = by_batch[HEATMAP_BATCH]
            save_png(heatmap_figure(run, run.avalanches[0]), args.figures / "analysis-heatmap.png")
            written.append("analysis-heatmap.png")
            print(f"figures in {args.figures}: {', '.join(written)}")
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main_bench()
