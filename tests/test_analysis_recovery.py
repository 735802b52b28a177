"""The analysis recovers the simulated world's α and θ_c whatever the world's `[model]` is.

The world's θ(t) of every drum (its own law, τ prefactor, fast law, α, θ_c, with the
drum-to-drum scatter) is sampled at the shipped protocols' capture times of a short record,
with slowly varying estimation errors added, and analysed as ``labctl analyze`` analyses
run files. The analysis knows nothing of ``[model]``: only Pe (from the batch) and the
curves.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from labctl.analysis.alpha import peclet_sigma_log
from labctl.analysis.runs import AvalancheResult, RunResult, analyze_curves, combine
from labctl.clock import VirtualClock
from labctl.protocol import Record, capture_times_s, load_protocol
from simulators.kinematics import AxisKinematics
from simulators.world import SampleConfig, World

ROOT = Path(__file__).resolve().parents[1]

DURATION_S = 172800.0
FRAMES = 200
DRUMS = 8
NOISE_DEG = 0.04
DIAMETERS_UM = {"silica-4.40um": (4.40, 0.24), "silica-2.68um": (2.68, 0.08)}
DIAMETERS_UM["silica-2.36um"] = (2.36, 0.07)
DIAMETERS_UM["silica-1.55um"] = (1.55, 0.05)


def times() -> np.ndarray:
    """The capture times of a log record at a camera cycle of 0.5 s."""
    rec = Record(duration_s=DURATION_S, frames=FRAMES, schedule="log")
    return capture_times_s(rec, 0.5)


def simulate(
    batch: str, theta_start_deg: float, seed: int, **model: object
) -> tuple[np.ndarray, World]:
    """(frames × drums) θ with errors, and the world that made them."""
    d_um, sd_um = DIAMETERS_UM[batch]
    clock = VirtualClock()
    cfg = SampleConfig(
        diameter_m=d_um * 1e-6,
        diameter_sd_m=sd_um * 1e-6,
        temperature_k=298.15,
        n_drums=DRUMS,
        initial_theta_deg=theta_start_deg,
        **model,  # type: ignore[arg-type]
    )
    world = World(cfg, AxisKinematics(clock), clock, seed=seed)
    t = times()
    # The world's own law of each drum from the tilt (what true_theta_deg gives, at once).
    start = math.radians(theta_start_deg)
    truth = np.degrees(np.stack([m.curve_rad(t, start) for m in world.models], axis=1))
    rng = np.random.default_rng(seed)
    err = np.empty_like(truth)
    err[0] = rng.standard_normal(DRUMS)
    for i in range(1, t.size):  # AR(1) errors, ρ = 0.6, as the estimator's
        err[i] = 0.6 * err[i - 1] + 0.8 * rng.standard_normal(DRUMS)
    theta = truth + NOISE_DEG * err
    theta[rng.random(theta.shape) < 0.03] = np.nan  # a few unusable frames
    return theta, world


def analyse(batch: str, theta: np.ndarray, theta_start_deg: float) -> AvalancheResult:
    d_um, sd_um = DIAMETERS_UM[batch]
    world_pe = SampleConfig(diameter_m=d_um * 1e-6, temperature_k=298.15).peclet
    return analyze_curves(times(), theta, theta_start_deg, world_pe, peclet_sigma_log(d_um, sd_um))


def as_run(batch: str, av: AvalancheResult) -> RunResult:
    proto = load_protocol(ROOT / "protocols" / f"{batch}.toml").protocol
    d_um, _ = DIAMETERS_UM[batch]
    pe = SampleConfig(diameter_m=d_um * 1e-6, temperature_k=298.15).peclet
    return RunResult(batch, batch, pe, (pe, pe), 1.0, True, "complete", proto, (av,))


VARIANTS = {
    "default": {},
    "small-angle law, α 2.2, θ_c 10°": {"law": "small_angle", "alpha": 2.2, "theta_c_deg": 10.0},
    "τ × 0.3, fast law τ_f 3 s, α 3": {"tau_prefactor": 0.3, "tau_fast_s": 3.0, "alpha": 3.0},
    "τ × 3, τ_f 20 s, θ_c 12°": {"tau_prefactor": 3.0, "tau_fast_s": 20.0, "theta_c_deg": 12.0},
}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_alpha_and_theta_c_are_recovered_whatever_the_world(variant: str) -> None:
    model = VARIANTS[variant]
    theta_start = 25.0 if float(model.get("theta_c_deg", 8.0)) > 9 else 15.0  # type: ignore[arg-type]
    runs, world_alpha = [], []
    for seed, batch in enumerate(("silica-4.40um", "silica-2.68um", "silica-2.36um")):
        theta, world = simulate(batch, theta_start, seed + 1, **model)
        av = analyse(batch, theta, theta_start)
        world_theta_c = float(np.degrees(world.theta_c_rad).mean())
        assert av.theta_c.mean == pytest.approx(world_theta_c, abs=0.3), batch
        assert not av.alpha_problem, av.alpha_problem
        assert av.alpha is not None
        lo, hi = av.alpha.ci95
        assert lo < float(world.alpha.mean()) < hi
        runs.append(as_run(batch, av))
        world_alpha.extend(world.alpha.tolist())
    joint = combine(runs).alpha
    assert joint is not None and joint.n_batches == 3
    assert joint.value == pytest.approx(float(np.mean(world_alpha)), rel=0.05)
    assert joint.ci95[0] < float(np.mean(world_alpha)) < joint.ci95[1]


def test_a_bad_drum_is_flagged_and_left_out() -> None:
    theta, world = simulate("silica-2.68um", 45.0, 7)
    good = analyse("silica-2.68um", theta, 45.0)
    assert all(d.accepted for d in good.drums), [d.flags for d in good.drums]
    # Drum 3 hangs in a slow fast phase (a stuck drum): its break is far above θ_c.
    t = times()
    bad = theta.copy()
    bad[:, 2] = (
        37.0 - 0.6 * np.log10(t) + NOISE_DEG * np.random.default_rng(1).standard_normal(t.size)
    )
    got = analyse("silica-2.68um", bad, 45.0)
    assert not got.drums[2].accepted and got.drums[2].flags
    assert [d.accepted for d in got.drums] == [k != 2 for k in range(DRUMS)]
    assert got.theta_c.n == DRUMS - 1
    world_theta_c = float(np.degrees(np.delete(world.theta_c_rad, 2)).mean())
    assert got.theta_c.mean == pytest.approx(world_theta_c, abs=0.3)
    assert got.slope.mean == pytest.approx(good.slope.mean, rel=0.1)


def test_theta_start_series_gives_the_same_creep() -> None:
    results = []
    for k, start in enumerate((10.0, 20.0, 30.0, 50.0)):
        theta, _ = simulate("silica-2.68um", start, 20 + k)
        results.append(analyse("silica-2.68um", theta, start))
    slopes = [r.slope for r in results]
    thetas = [r.theta_c for r in results]
    ref_slope = float(np.median([s.mean for s in slopes]))
    ref_theta = float(np.median([s.mean for s in thetas]))
    for r, s, th in zip(results, slopes, thetas, strict=True):
        assert s.ci95[0] - 0.02 < ref_slope < s.ci95[1] + 0.02, r.theta_start_deg
        assert th.ci95[0] - 0.1 < ref_theta < th.ci95[1] + 0.1, r.theta_start_deg
        assert all(d.accepted for d in r.drums)


def test_a_low_pe_batch_is_left_out_of_alpha_with_the_reason() -> None:
    theta, world = simulate("silica-1.55um", 15.0, 3)
    av = analyse("silica-1.55um", theta, 15.0)
    assert av.alpha_problem and "low Pe" in av.alpha_problem
    assert av.theta_c.mean == pytest.approx(float(np.degrees(world.theta_c_rad).mean()), abs=0.3)
    # The pile flattens within the record: τ from the time to flat, against the world's.
    assert av.tau_flat.n >= DRUMS // 2
    assert av.tau_flat.mean == pytest.approx(world.models[0].tau_s, rel=0.15)
    others = [as_run("silica-2.68um", analyse("silica-2.68um", *_sim268()))]
    joint = combine([*others, as_run("silica-1.55um", av)]).alpha
    assert joint is None  # one usable batch only
    everything = combine([*others, as_run("silica-1.55um", av)], include_all=True).alpha
    assert everything is None or everything.n_batches <= 2


def _sim268() -> tuple[np.ndarray, float]:
    return simulate("silica-2.68um", 15.0, 4)[0], 15.0
