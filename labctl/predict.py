"""Experiment design: what the model expects of a protocol's batch, before any run.

``labctl predict PROTOCOL [--json] [--angle DEG ...]`` (:func:`run`) gives the model's θ(t)
for the batch (:func:`predict`): the protocol's relaxation law (:func:`labctl.protocol.
pile_model`) from its θ_start, with a band over α in ``ALPHA_RANGE`` (the experiment's
range of reasonable agreement), θ_c ± ``THETA_C_BAND_DEG`` and Pe over the diameter's
spread (Pe ∝ d⁴); the time to reach given angles; the time to flatten (|θ| below
``FLAT_DEG``); and whether that happens within the record and before the sample's
lifetime (``sample.lifetime_s``, counted from the start of the run).

:func:`design_warnings` is the one place for the physics checks of a protocol that
``labctl validate``, ``labctl plan`` and ``labctl predict`` all print: a tilt that does not
exceed θ_c (no fast regime: the analysis could give θ_c only as a lower bound), and a batch
whose creep the model expects to be over within a decade of the fast phase (low Pe: no
logarithmic regime, α from it is left out of the joint fit).

Angles in degrees, times in seconds at every edge.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np

from labctl import physics
from labctl.protocol import Protocol, capture_times_s, pile_model

ALPHA_RANGE = (2.0, 3.0)
"""α over which the experiment found reasonable agreement ("2 < α < 3")."""
THETA_C_BAND_DEG = 0.5
"""Half-width of the θ_c band, degrees (about twice the drum-to-drum spread)."""
FLAT_DEG = 0.1
"""A pile below this |θ| counts as flat, degrees (the analysis' smallest flat threshold)."""
LOG_REGIME_DECADES = 1.0
"""The creep must last this many decades after the fast phase for a logarithmic regime."""
CURVE_POINTS = 60


def _models(p: Protocol) -> tuple[physics.PileModel, list[physics.PileModel]]:
    """The nominal model and the corners of the band (α, θ_c, Pe at their limits)."""
    nominal = pile_model(p)
    pe_limits = physics.peclet_range(nominal.peclet, p.batch.diameter_um, p.batch.diameter_sd_um)
    corners = []
    for alpha in ALPHA_RANGE:
        for dtc in (-THETA_C_BAND_DEG, THETA_C_BAND_DEG):
            for pe in pe_limits:
                theta_c = math.radians(max(p.theta_c_deg + dtc, 0.1))
                corners.append(
                    physics.PileModel(
                        alpha=alpha,
                        peclet=pe,
                        theta_c_rad=theta_c,
                        tau_s=nominal.tau_s,
                        tau_fast_s=nominal.tau_fast_s,
                        n_fast=nominal.n_fast,
                        law=nominal.law,
                        fast_transition_rad=nominal.fast_transition_rad,
                    )
                )
    return nominal, corners


@dataclass(frozen=True)
class Reach:
    """When |θ| first reaches ``angle_deg``: nominal and over the band, s (inf: never)."""

    angle_deg: float
    time_s: float
    band_s: tuple[float, float]


@dataclass(frozen=True)
class Prediction:
    """The model's expectation for one protocol's batch (see the module docstring)."""

    batch: str
    peclet: float
    peclet_range: tuple[float, float]
    tau_s: float
    theta_start_deg: float
    theta_c_deg: float
    law: str
    time_s: tuple[float, ...]
    theta_deg: tuple[float, ...]
    theta_band_deg: tuple[tuple[float, float], ...]
    fast_phase_s: float
    reach: tuple[Reach, ...]
    flat: Reach
    record_s: float
    warnings: tuple[str, ...]

    lifetime_s: float = math.inf
    """The sample's lifetime (``sample.lifetime_s``), s from the start of the run."""
    tilt_at_s: float = 0.0
    """When the tilt comes after the start of the run (stir and sedimentation), s."""

    @property
    def flat_within_record(self) -> bool:
        return self.flat.time_s <= self.record_s

    @property
    def flat_within_lifetime(self) -> bool:
        """Whether the pile flattens before the sample's lifetime is over."""
        return self.tilt_at_s + self.flat.time_s <= self.lifetime_s

    def as_dict(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        def reach(r: Reach) -> dict[str, Any]:
            return {
                "angle_deg": r.angle_deg,
                "time_s": num(r.time_s),
                "band_s": [num(r.band_s[0]), num(r.band_s[1])],
            }

        return {
            "batch": self.batch,
            "peclet": self.peclet,
            "peclet_range": list(self.peclet_range),
            "tau_s": self.tau_s,
            "law": self.law,
            "theta_start_deg": self.theta_start_deg,
            "theta_c_deg": self.theta_c_deg,
            "alpha_range": list(ALPHA_RANGE),
            "theta_c_band_deg": THETA_C_BAND_DEG,
            "fast_phase_s": self.fast_phase_s,
            "curve": [
                {"time_s": t, "theta_deg": th, "band_deg": list(b)}
                for t, th, b in zip(self.time_s, self.theta_deg, self.theta_band_deg, strict=True)
            ],
            "reach": [reach(r) for r in self.reach],
            "flat": reach(self.flat),
            "record_s": self.record_s,
            "flat_within_record": self.flat_within_record,
            "lifetime_s": num(self.lifetime_s),
            "tilt_at_s": self.tilt_at_s,
            "flat_within_lifetime": self.flat_within_lifetime,
            "warnings": list(self.warnings),
        }


def _reach(
    angle_deg: float, theta0_deg: float, nominal: physics.PileModel, corners: list[Any]
) -> Reach:
    start = math.radians(theta0_deg)
    target = np.array([math.radians(angle_deg)])

    def when(m: physics.PileModel) -> float:
        if abs(angle_deg) >= abs(theta0_deg):
            return 0.0
        return float(m.time_to_reach_s(target, start)[0])

    band = [when(m) for m in corners]
    return Reach(angle_deg, when(nominal), (min(band), max(band)))


def design_warnings(p: Protocol) -> list[str]:
    """Physics warnings for a protocol, each ``section.key: what`` (empty when none)."""
    out: list[str] = []
    theta_c = p.theta_c_deg
    for a in p.tilt.angles_deg:
        if abs(a) <= theta_c:
            out.append(
                f"tilt.theta_start_deg: {a:g}° does not exceed θ_c = {theta_c:g}°: no fast "
                "regime, so the analysis can give θ_c only as a lower bound"
            )
    nominal = pile_model(p)
    start = math.radians(max(abs(a) for a in p.tilt.angles_deg))
    if start > nominal.theta_c_rad:
        t_c = nominal.fast_phase_duration_s(start)
        floor = np.array([0.2 * nominal.theta_c_rad])
        t_floor = float(nominal.time_to_reach_s(floor, start)[0])
        if t_c > 0 and math.log10(t_floor / t_c) < LOG_REGIME_DECADES:
            out.append(
                f"batch.diameter_um: at Pe = {nominal.peclet:.3g} the model's creep is over "
                f"{t_floor:.3g} s after the tilt, within a decade of the fast phase "
                f"({t_c:.3g} s): no logarithmic regime, α from this batch would be left out"
            )
    return out


def predict(p: Protocol, angles_deg: tuple[float, ...] = ()) -> Prediction:
    """The model's expectation for ``p``'s batch and first tilt angle."""
    nominal, corners = _models(p)
    theta0 = p.tilt.angles_deg[0]
    start = math.radians(theta0)
    t = np.unique(np.concatenate([np.geomspace(0.1, p.record.duration_s, CURVE_POINTS)]))
    t = np.union1d(t, capture_times_s(p.record)[:: max(1, p.record.frames // CURVE_POINTS)])
    curve = np.degrees(nominal.curve_rad(t, start))
    band = np.degrees(np.array([m.curve_rad(t, start) for m in corners]))
    return Prediction(
        batch=p.batch.name,
        peclet=nominal.peclet,
        peclet_range=physics.peclet_range(
            nominal.peclet, p.batch.diameter_um, p.batch.diameter_sd_um
        ),
        tau_s=nominal.tau_s,
        theta_start_deg=theta0,
        theta_c_deg=p.theta_c_deg,
        law=nominal.law,
        time_s=tuple(float(x) for x in t),
        theta_deg=tuple(float(x) for x in curve),
        theta_band_deg=tuple(
            (float(lo), float(hi)) for lo, hi in zip(band.min(0), band.max(0), strict=True)
        ),
        fast_phase_s=nominal.fast_phase_duration_s(start),
        reach=tuple(_reach(a, theta0, nominal, corners) for a in angles_deg),
        flat=_reach(FLAT_DEG, theta0, nominal, corners),
        record_s=p.record.duration_s,
        warnings=tuple(design_warnings(p)),
        lifetime_s=p.sample.lifetime_s,
        tilt_at_s=_tilt_at_s(p),
    )


def _tilt_at_s(p: Protocol) -> float:
    """When the first tilt comes after the start of the run, s: the stir (turns at its
    speed) and the sedimentation (connecting, zeroing and the tilt itself take seconds)."""
    return p.stir.turns * 360.0 / p.stir.speed_deg_s + p.sediment.duration_s


def _duration(t: float) -> str:
    if not math.isfinite(t):
        return "never"
    if t < 120:
        return f"{t:.3g} s"
    if t < 7200:
        return f"{t / 60:.3g} min"
    return f"{t / 3600:.3g} h"


def format_prediction(pr: Prediction) -> str:
    """The terminal text of ``labctl predict``."""
    lines = [
        f"{pr.batch}: Pe = {pr.peclet:.3g} ({pr.peclet_range[0]:.3g}–{pr.peclet_range[1]:.3g} "
        f"over the diameter's spread), τ = {pr.tau_s:.3g} s, θ_c = {pr.theta_c_deg:g}°, "
        f"{pr.law} law; band: α {ALPHA_RANGE[0]:g}–{ALPHA_RANGE[1]:g}, θ_c ± "
        f"{THETA_C_BAND_DEG:g}°",
        f"tilt to {pr.theta_start_deg:g}°: fast avalanche down to θ_c in "
        f"{_duration(pr.fast_phase_s)}",
    ]
    for r in (*pr.reach, pr.flat):
        label = "flat (|θ| < 0.1°)" if r is pr.flat else f"|θ| = {r.angle_deg:g}°"
        lines.append(
            f"  {label:<18} after {_duration(r.time_s):>9} "
            f"(band {_duration(r.band_s[0])} – {_duration(r.band_s[1])})"
        )
    within = "within" if pr.flat_within_record else "not within"
    alive = "before" if pr.flat_within_lifetime else "after"
    lines.append(
        f"the pile flattens {within} the record ({_duration(pr.record_s)}) and {alive} the "
        f"sample's lifetime ({_duration(pr.lifetime_s)} from the start of the run)"
    )
    lines.append(f"{'t (s)':>10} {'θ (deg)':>8} {'band (deg)':>15}")
    step = max(1, len(pr.time_s) // 12)
    for t, th, (lo, hi) in list(zip(pr.time_s, pr.theta_deg, pr.theta_band_deg, strict=True))[
        ::step
    ]:
        lines.append(f"{t:>10.3g} {th:>8.3f} {lo:>7.3f}–{hi:<7.3f}")
    lines.extend(f"warning: {w}" for w in pr.warnings)
    return "\n".join(lines)


def run(p: Protocol, angles_deg: tuple[float, ...], as_json: bool, out: TextIO) -> int:
    """``labctl predict``: print the prediction (text or JSON); exit code 0."""
    pr = predict(p, angles_deg)
    if as_json:
        json.dump(pr.as_dict(), out, indent=2, ensure_ascii=False)
        out.write("\n")
    else:
        print(format_prediction(pr), file=out)
    return 0
