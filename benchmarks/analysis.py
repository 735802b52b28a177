"""The analysis on simulated 48 h runs of the six shipped batches, against the world's truth.

Makes one simulated run per batch (``labctl run``, a different seed per batch: six
samples), with the protocol's ``[model]`` or one of the VARIANTS below (``--set
model.KEY=VALUE`` on every run), analyses them with :mod:`labctl.analysis` exactly as
``labctl analyze`` does (timing each run), and prints per batch the recovered θ_c, α (the
experiment's procedure and the creep fit's a/Pe), τ (creep fit and time to flat) and the
fast phase's duration beside the simulated world's values (the drums' mean θ_c and α, τ of
the law, the fast phase from θ_start of the mean drum); then the joint α of the water
batches beside the world's. The truth is read only here, to check.

    python benchmarks/analysis.py [--variant NAME ...] [--out DIR] [--reuse] [--figures DIR]

``--variant`` (repeatable; default: ``default``) picks the world's ``[model]``; ``--out``
keeps the run files (default: a temporary folder, deleted afterwards); ``--reuse``
analyses runs already in ``--out``; ``--figures`` writes the README's figures of the first
variant (docs/analysis-*.png are made with ``--figures docs --series``); ``--series`` also
runs a θ_start series 10°–50° of one sample (with a burst for the heat map). A 48 h run
takes half a minute to a few minutes to make.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from labctl.analysis.figures import (
    batches_figure,
    model_figure,
    regimes_figure,
    salt_figure,
    save_png,
    slopes_figure,
)
from labctl.analysis.runs import RunResult, analyze_run, combine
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
VARIANTS: dict[str, list[str]] = {
    "default": [],
    "small_angle": ['model.law="small_angle"', "model.alpha=2.2"],
    "tau0.3": ["model.tau_prefactor=0.3", "model.tau_fast_s=3.0", "model.alpha=3.0"],
    "tau3": ["model.tau_prefactor=3.0", "model.tau_fast_s=20.0", "model.theta_c_deg=10.0"],
}
"""The world's [model] per variant (--set overrides; the NaCl batch keeps its θ_c 15°
except where a variant sets θ_c)."""


def make_runs(out: Path, variant: str, reuse: bool) -> dict[str, Path]:
    paths: dict[str, Path] = {}
    for batch, seed in BATCHES.items():
        folder = out / variant / batch
        found = sorted(folder.glob("*.h5")) if folder.is_dir() else []
        if reuse and found:
            paths[batch] = found[-1]
            continue
        t0 = time.perf_counter()
        protocol = str(ROOT / "protocols" / f"{batch}.toml")
        sets = [x for kv in VARIANTS[variant] for x in ("--set", kv)]
        argv = ["run", protocol, "--out", str(folder), "--seed", str(seed), *sets]
        code = main(argv, io.StringIO())
        if code != 0:
            raise SystemExit(f"labctl run {protocol} failed with exit code {code}")
        paths[batch] = sorted(folder.glob("*.h5"))[-1]
        print(f"  made {variant}/{batch} (seed {seed}) in {time.perf_counter() - t0:.0f} s")
    return paths


def world_truth(path: Path, run: RunResult) -> dict[str, float]:
    """The simulated world's drums: mean θ_c, mean α, τ, fast phase from θ_start."""
    with open_run(path) as rf:
        seed = rf.seed
    clock = VirtualClock()
    world = World(sample_config(run.protocol), AxisKinematics(clock), clock, seed or 0)
    start = math.radians(run.avalanches[0].theta_start_deg)
    return {
        "theta_c": float(np.degrees(world.theta_c_rad).mean()),
        "alpha": float(world.alpha.mean()),
        "tau": float(world.models[0].tau_s),
        "fast": float(np.mean([m.fast_phase_duration_s(start) for m in world.models])),
    }


def fmt(v: float | None, spec: str) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:{spec}}"


def interval(lo: float, hi: float, spec: str) -> str:
    return f"[{fmt(lo, spec)}, {fmt(hi, spec)}]"


def bench_variant(out: Path, variant: str, reuse: bool, figures: Path | None) -> None:
    print(f"\n== variant {variant}: {' '.join(VARIANTS[variant]) or 'the protocols as shipped'}")
    paths = make_runs(out, variant, reuse)
    runs: dict[str, RunResult] = {}
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}
    for b, p in paths.items():
        t0, c0 = time.perf_counter(), time.process_time()
        runs[b] = analyze_run(str(p))
        seconds[b] = time.perf_counter() - t0
        cpu[b] = time.process_time() - c0
    water = combine([runs[b] for b in WATER])
    truth = {b: world_truth(paths[b], runs[b]) for b in runs}
    head = (
        f"{'batch':<19} {'Pe':>5} {'θ_c':>6} {'[95 %]':>15} {'world':>6} {'α paper':>7} "
        f"{'[95 %]':>14} {'α creep':>7} {'world':>6} {'τ fit':>6} {'τ flat':>6} {'world':>6} "
        f"{'fast':>5} {'world':>5} {'drums':>5} {'cpu':>4}"
    )
    print(head)
    print("-" * len(head))
    for b, run in runs.items():
        av = run.avalanches[0]
        w = truth[b]
        a, ac = av.alpha, av.alpha_creep
        bound = "≥" if av.theta_c_lower_bound else ""
        print(
            f"{b:<19} {run.peclet:>5.0f} {bound + fmt(av.theta_c.mean, '.2f'):>6} "
            f"{interval(*av.theta_c.ci95, '.2f'):>15} {w['theta_c']:>6.2f} "
            f"{fmt(a.value if a else None, '.3f'):>7} "
            f"{interval(*(a.ci95 if a else (math.nan, math.nan)), '.2f'):>14} "
            f"{fmt(ac.value if ac else None, '.3f'):>7} {w['alpha']:>6.3f} "
            f"{fmt(av.tau.mean, '.0f'):>6} {fmt(av.tau_flat.mean, '.0f'):>6} {w['tau']:>6.0f} "
            f"{fmt(av.fast_phase_s.mean, '.1f'):>5} {w['fast']:>5.1f} "
            f"{len(av.accepted):>2}/{len(av.drums):<2} {cpu[b]:>4.1f}"
        )
        if av.alpha_problem:
            print(f"{'':<19}   left out of the joint α: {av.alpha_problem}")
    fit = water.alpha
    world_alpha = float(np.mean([truth[b]["alpha"] for b in WATER]))
    if fit is None:
        print(f"joint α (water): not determined; world {world_alpha:.3f}")
    else:
        lo, hi = fit.ci95
        print(
            f"joint α of the water batches: {fit.value:.3f} [{lo:.3f}, {hi:.3f}] from "
            f"{', '.join(fit.used)}; world {world_alpha:.3f} "
            f"({100 * (fit.value / world_alpha - 1):+.1f} %, inside: {lo <= world_alpha <= hi})"
        )
    print(
        f"analysis time per run: {np.mean(list(seconds.values())):.2f} s mean, "
        f"{max(seconds.values()):.2f} s max wall clock; CPU {np.mean(list(cpu.values())):.2f} s "
        f"mean, {max(cpu.values()):.2f} s max (400 frames × 12 drums, heat map included; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)"
    )
    if figures is not None:
        every = combine(list(runs.values()))
        figures.mkdir(parents=True, exist_ok=True)
        written = []
        for name, fig in (
            ("analysis-regimes.png", regimes_figure(every)),
            ("analysis-batches.png", batches_figure(every)),
            ("analysis-model.png", model_figure(every)),
            ("analysis-slopes.png", slopes_figure(every)),
            ("analysis-salt.png", salt_figure(every)),
        ):
            if fig is not None:
                save_png(fig, figures / name)
                written.append(name)
        print(f"figures in {figures}: {', '.join(written)}")


SERIES_BATCH = "silica-2.68um"
SERIES_DEG = [10.0, 15.0, 20.0, 30.0, 45.0, 50.0]
SERIES_SETS = [
    "record.duration_s=21600.0",
    "record.frames=250",
    "record.bursts=[{at_s = 40.0, frames = 40, interval_s = 1.5}]",
]
"""The θ_start series: one run of six avalanches, 6 h records of 250 frames each, with a
burst of 40 frames 1.5 s apart from 40 s (the experiment's displacement maps)."""


def bench_series(out: Path, reuse: bool, figures: Path | None) -> None:
    """A θ_start series 10°–50° of one sample: creep slope and θ_c per θ_start."""
    folder = out / "series"
    found = sorted(folder.glob("*.h5")) if folder.is_dir() else []
    if not (reuse and found):
        angles = "[" + ", ".join(f"{a:g}" for a in SERIES_DEG) + "]"
        sets = [*SERIES_SETS, f"tilt.theta_start_deg={angles}"]
        argv = ["run", str(ROOT / "protocols" / f"{SERIES_BATCH}.toml"), "--out", str(folder)]
        argv += ["--seed", "7", *[x for kv in sets for x in ("--set", kv)]]
        if main(argv, io.StringIO()) != 0:
            raise SystemExit("the series run failed")
        found = sorted(folder.glob("*.h5"))
    run = analyze_run(str(found[-1]))
    truth = world_truth(found[-1], run)
    print(f"\n== θ_start series of {SERIES_BATCH} (6 h records); world θ_c {truth['theta_c']:.2f}°")
    print(f"{'θ_start':>7} {'slope (°/dec)':>15} {'[95 %]':>17} {'θ_c':>6} {'[95 %]':>15} drums")
    for av in run.avalanches:
        s, th = av.slope, av.theta_c
        print(
            f"{av.theta_start_deg:>7g} {s.mean:>15.3f} {interval(*s.ci95, '.3f'):>17} "
            f"{th.mean:>6.2f} {interval(*th.ci95, '.2f'):>15} {len(av.accepted)}/{len(av.drums)}"
        )
    for av in run.avalanches:
        hm = av.heatmap
        if hm is not None:
            lo, hi = hm.band_beads_ci95
            print(
                f"heat map of θ_start {av.theta_start_deg:g}°: {hm.n_pairs} pairs "
                f"{hm.lag_min_s:.2g}–{hm.lag_max_s:.2g} s apart from {hm.t_from_s:.3g} s: "
                f"flowing layer {hm.band_beads:.2f} bead diameters (95 % {lo:.2f}–{hi:.2f})"
            )
    if figures is not None:
        from labctl.analysis.figures import heatmap_figure, save_png, theta_start_figure

        figures.mkdir(parents=True, exist_ok=True)
        fig = theta_start_figure(combine([run]))
        if fig is not None:
            save_png(fig, figures / "analysis-theta-start.png")
        av = next(a for a in run.avalanches if a.theta_start_deg == 15.0)
        save_png(heatmap_figure(run, av), figures / "analysis-heatmap-burst.png")
        print(f"figures: {figures / 'analysis-theta-start.png'}, analysis-heatmap-burst.png")


def main_bench() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", action="append", choices=sorted(VARIANTS))
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--reuse", action="store_true")
    parser.add_argument("--figures", type=Path, default=None)
    parser.add_argument("--series", action="store_true", help="also the θ_start series")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="labctl-analysis-"))
    try:
        print(f"runs in {out}")
        for k, variant in enumerate(args.variant or ["default"]):
            bench_variant(out, variant, args.reuse, args.figures if k == 0 else None)
        if args.series:
            bench_series(out, args.reuse, args.figures)
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main_bench()
