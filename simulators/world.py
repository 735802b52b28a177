"""The drum world: a physical digital twin of the sample, driven by a clock and the stage.

API summary (other modules build on these names)::

    SampleConfig(...)                           frozen; SI and degree names, validated
    World(config, axis: AxisKinematics, clock: Clock, seed: int = 0)
    world.advance_to(t_s)                       commit the state up to t_s (idempotent)
    world.true_theta_deg(t_s=None) -> (n,)      gravity-referenced θ, NaN where no pile
    world.state(t_s=None) -> WorldState         phase, θ, suspension front, time since stir …
    world.sedimentation_time_s() -> (n,)        stir end → flat pile, from the settling speed
    world.stage_angle_deg(t_s=None) -> float    the stage angle the sample sees
    world.models                                one PileModel per drum (with scatter)
    world.alpha, world.theta_c_rad              (n,) the scattered α and θ_c (rad)
    world.drum_positions_m                      (n, 2) drum centres in the sample frame, m
    world.drum_radius_m, world.chord_height_m   drum radius; settled pile surface height
                                                above the drum centre (fixed by fill fraction)
    world.jitter_amplitude_m                    d/Pe, the top beads' vertical jitter
    world.flowing_layer_m                       thickness of the creeping surface layer
    world.surface_flow_gain_m_per_rad           layer displacement per radian relaxed

``t_s`` is a time on the run's clock in seconds; ``None`` means ``clock.now_s()``.

The model (see ``shared/specs/physics.md`` §3):

* each drum holds either a settled **pile** whose free surface makes an angle θ with the
  horizontal (gravity), positive when it rises to the right of the image, or a
  **suspension** whose clearing front falls from the top of the drum at the hindered
  settling speed v_s (1 − φ)^n_RZ; when it reaches the settled pile's surface height the
  pile is complete and flat (θ = 0);
* between stage moves θ relaxes by the exact law of :class:`labctl.physics.PileModel`
  (fast avalanche above θ_c, exact creep solution below), always evaluated from the last
  event with :meth:`PileModel.evolve_rad`, never by small time steps;
* while the stage turns by Δφ the pile turns with the drum (θ → θ + Δφ). Relaxation during
  a move is interleaved with the rotation by Strang splitting on a few sub-steps chosen
  from the move's duration and the relaxation speed, so a fast tilt is a rigid rotation and
  a slow tilt lets the pile avalanche while it turns;
* a move is a **stir** (assumption, configurable) when its speed reaches
  ``stir_speed_deg_s`` or the angle it sweeps in one segment reaches ``stir_swept_deg``;
  from that instant every drum is a fully mixed suspension (volume fraction
  φ = fill_fraction × packing_fraction), which starts clearing when the move ends;
* each drum has its own α and θ_c, scattered by ``scatter_fraction`` (relative standard
  deviation, Gaussian, seeded).

Queries are lazy and cheap: the world keeps a snapshot after every stage move and
evaluates any time from the snapshot before it, so the answer for a time does not depend
on which other times were asked before. Motion is only committed up to ``clock.now_s()``
(a later halt cannot rewrite committed history); the stage axis's history must not be
pruned beyond the time the world was last advanced to.

Why this module is long (about 650 lines): the world is one physical state (each drum's pile
angle, its suspension front, its stir history) advanced by one clock and the stage; the laws
it evaluates live in :mod:`labctl.physics`.
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from labctl.clock import Clock
from labctl.physics import (
    ALPHA_DEFAULT,
    CREEP_LAWS,
    FAST_TRANSITION_DEG_DEFAULT,
    LAW_DEFAULT,
    N_FAST_DEFAULT,
    RANDOM_CLOSE_PACKING,
    RICHARDSON_ZAKI_N,
    TAU_FAST_S_DEFAULT,
    TAU_PREFACTOR_DEFAULT,
    THETA_C_WATER_DEG,
    WATER_VISCOSITY_PA_S,
    CreepLaw,
    PileModel,
    gravitational_length_m,
    hindered_settling_speed_m_s,
    peclet_number,
)
from simulators.kinematics import AxisKinematics, MotionSegment

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

Phase = Literal["pile", "suspension"]

MAX_DRUMS = 12
_SUBSTEP_RELAX_RAD = 1e-3
"""Largest relaxation (rad) allowed within one rotation sub-step of a move."""
_MAX_SUBSTEPS = 256


@dataclass(frozen=True)
class SampleConfig:
    """One sample: a particle batch in an array of micro-drums, and how it responds.

    Particle and fluid properties are SI (m, kg/m³, K, Pa·s); angles are degrees, speeds
    degrees per second. Defaults are the 2.68 µm batch (Pe ≈ 55) in pure water.

    Assumptions (the experiment does not fix them; each is a parameter):

    * ``fill_fraction`` — area fraction of the drum disc covered by the settled pile; with
      the pile's packing fraction it sets the suspension's volume fraction after a stir;
    * ``drum_pitch_m`` — centre-to-centre spacing of the square drum grid
      (``layout_cols`` × ``layout_rows``, filled row by row from the top left), centred on
      the stage axis plus ``grid_offset_m`` (x right, y down at stage angle 0);
    * ``scatter_fraction`` — relative drum-to-drum standard deviation of α and θ_c;
    * ``stir_speed_deg_s`` / ``stir_swept_deg`` — a move reaching this speed, or sweeping
      this angle in one segment, resuspends the beads;
    * ``packing_fraction`` of the settled pile and the Richardson–Zaki exponent ``n_rz``;
    * ``flowing_layer_beads`` — thickness of the creeping surface layer, in bead diameters;
    * ``law`` — the creep law (``"tan"``, the experiment's, or its ``"small_angle"`` limit);
      ``tau_fast_s``, ``n_fast``, ``fast_transition_deg`` — the Pe-independent flow law
      above θ_c and its hand-over width (see :mod:`labctl.physics`).
    """

    diameter_m: float = 2.68e-6
    diameter_sd_m: float = 0.1e-6
    delta_rho_kg_m3: float = 850.0
    temperature_k: float = 298.0
    viscosity_pa_s: float = WATER_VISCOSITY_PA_S
    alpha: float = ALPHA_DEFAULT
    theta_c_deg: float = THETA_C_WATER_DEG
    tau_prefactor: float = TAU_PREFACTOR_DEFAULT
    tau_fast_s: float = TAU_FAST_S_DEFAULT
    n_fast: float = N_FAST_DEFAULT
    law: CreepLaw = LAW_DEFAULT
    fast_transition_deg: float = FAST_TRANSITION_DEG_DEFAULT
    drum_diameter_m: float = 100e-6
    fill_fraction: float = 0.45
    n_drums: int = 12
    layout_cols: int = 4
    layout_rows: int = 3
    drum_pitch_m: float = 400e-6
    grid_offset_m: tuple[float, float] = (0.0, 0.0)
    scatter_fraction: float = 0.03
    stir_speed_deg_s: float = 600.0
    stir_swept_deg: float = 150.0
    packing_fraction: float = RANDOM_CLOSE_PACKING
    n_rz: float = RICHARDSON_ZAKI_N
    flowing_layer_beads: float = 2.0
    initial_phase: Phase = "pile"
    initial_theta_deg: float = 0.0

    def __post_init__(self) -> None:
        positive = {
            "diameter_m": self.diameter_m,
            "delta_rho_kg_m3": self.delta_rho_kg_m3,
            "temperature_k": self.temperature_k,
            "viscosity_pa_s": self.viscosity_pa_s,
            "alpha": self.alpha,
            "theta_c_deg": self.theta_c_deg,
            "tau_prefactor": self.tau_prefactor,
            "tau_fast_s": self.tau_fast_s,
            "n_fast": self.n_fast,
            "fast_transition_deg": self.fast_transition_deg,
            "drum_diameter_m": self.drum_diameter_m,
            "drum_pitch_m": self.drum_pitch_m,
            "stir_speed_deg_s": self.stir_speed_deg_s,
            "stir_swept_deg": self.stir_swept_deg,
            "n_rz": self.n_rz,
            "flowing_layer_beads": self.flowing_layer_beads,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SampleConfig.{name} must be a finite number > 0, got {value}")
        if not 0 <= self.diameter_sd_m < self.diameter_m:
            raise ValueError(
                f"SampleConfig.diameter_sd_m must be in [0, d), got {self.diameter_sd_m}"
            )
        if not 0 < self.fill_fraction < 1:
            raise ValueError(
                f"SampleConfig.fill_fraction must be in (0, 1), got {self.fill_fraction}"
            )
        if not 0 < self.packing_fraction < 1:
            raise ValueError(
                f"SampleConfig.packing_fraction must be in (0, 1), got {self.packing_fraction}"
            )
        if not 0 <= self.scatter_fraction < 0.3:
            raise ValueError(
                f"SampleConfig.scatter_fraction must be in [0, 0.3), got {self.scatter_fraction}"
            )
        if self.layout_cols < 1 or self.layout_rows < 1:
            raise ValueError("SampleConfig.layout_cols and layout_rows must be >= 1")
        most = min(MAX_DRUMS, self.layout_cols * self.layout_rows)
        if not 1 <= self.n_drums <= most:
            raise ValueError(
                f"SampleConfig.n_drums must be in [1, {most}] for a {self.layout_cols} x "
                f"{self.layout_rows} layout, got {self.n_drums}"
            )
        if self.drum_pitch_m <= self.drum_diameter_m:
            raise ValueError("SampleConfig.drum_pitch_m must exceed drum_diameter_m")
        if self.law not in CREEP_LAWS:
            raise ValueError(f"SampleConfig.law must be one of {CREEP_LAWS}, got {self.law!r}")
        if self.initial_phase not in ("pile", "suspension"):
            raise ValueError(
                "SampleConfig.initial_phase must be 'pile' or 'suspension', "
                f"got {self.initial_phase!r}"
            )
        if not -180.0 < self.initial_theta_deg <= 180.0:
            raise ValueError("SampleConfig.initial_theta_deg must be in (-180, 180]")

    @property
    def peclet(self) -> float:
        """Gravitational Péclet number of the mean bead, dimensionless."""
        return peclet_number(self.diameter_m, self.delta_rho_kg_m3, self.temperature_k)

    @property
    def suspension_volume_fraction(self) -> float:
        """Volume fraction φ of the fully mixed suspension after a stir."""
        return self.fill_fraction * self.packing_fraction

    def drum_positions_m(self) -> FloatArray:
        """(n_drums, 2) drum centres in the sample frame (x right, y down at 0°), m."""
        idx = np.arange(self.n_drums)
        col = idx % self.layout_cols
        row = idx // self.layout_cols
        x = (col - (self.layout_cols - 1) / 2.0) * self.drum_pitch_m + self.grid_offset_m[0]
        y = (row - (self.layout_rows - 1) / 2.0) * self.drum_pitch_m + self.grid_offset_m[1]
        return np.stack([x, y], axis=1).astype(np.float64)


def segment_area_below(height: FloatArray | float, radius: float) -> FloatArray:
    """Area of the part of a disc of ``radius`` below a horizontal chord at ``height``.

    ``height`` is measured from the centre (upwards positive), same length unit as
    ``radius``; the result is in that unit squared (0 at −R, πR² at +R).
    """
    z = np.clip(np.asarray(height, dtype=np.float64), -radius, radius)
    return np.asarray(
        radius**2 * np.arccos(-z / radius) + z * np.sqrt(radius**2 - z**2), dtype=np.float64
    )


def height_for_area_below(area: FloatArray | float, radius: float) -> FloatArray:
    """Inverse of :func:`segment_area_below`: chord height for a given area (bisection)."""
    target = np.clip(np.asarray(area, dtype=np.float64), 0.0, math.pi * radius**2)
    lo = np.full(target.shape, -radius)
    hi = np.full(target.shape, radius)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = segment_area_below(mid, radius) < target
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return np.asarray(0.5 * (lo + hi), dtype=np.float64)


@dataclass(frozen=True)
class WorldState:
    """Every drum's state at ``t_s`` (arrays have one entry per drum).

    * ``phase`` — ``"pile"`` or ``"suspension"``;
    * ``theta_deg`` — gravity-referenced pile angle, degrees (NaN in suspension);
    * ``front_height_m`` — height of the suspension's clearing front above the drum centre
      (gravity frame), m; +R while the drum is still being stirred; NaN for a pile;
    * ``sediment_height_m`` — height of the flat sediment growing at the bottom during
      sedimentation (from mass conservation), m; NaN for a pile;
    * ``time_since_stir_s`` — seconds since the last stir began (inf if never stirred);
    * ``flow_rad`` — signed relaxation accumulated since the pile formed (θ lost to flow,
      positive when a pile rising to the right flowed down to the left), rad; drives the
      surface layer's displacement in the renderer;
    * ``generation`` — number of stirs so far (a new pile after each).
    """

    t_s: float
    stage_angle_deg: float
    phase: tuple[Phase, ...]
    theta_deg: FloatArray
    front_height_m: FloatArray
    sediment_height_m: FloatArray
    time_since_stir_s: FloatArray
    flow_rad: FloatArray
    generation: IntArray

    @property
    def is_pile(self) -> BoolArray:
        """True where the drum holds a settled pile."""
        return np.array([p == "pile" for p in self.phase], dtype=np.bool_)


@dataclass(frozen=True)
class _Snapshot:
    """Internal state at ``t_s``.

    ``settle_start_s`` is when a suspension starts clearing (the end of the stirring move;
    +inf for drums never stirred), ``stir_s`` when the last stir began (−inf: never).
    """

    t_s: float
    pile: BoolArray
    theta_rad: FloatArray
    settle_start_s: FloatArray
    stir_s: FloatArray
    flow_rad: FloatArray
    generation: IntArray
    fast_end_s: FloatArray = field(default_factory=lambda: np.empty(0))
    """Lazily filled: when each drum's fast avalanche from this snapshot reaches θ_c."""

    def __post_init__(self) -> None:
        if self.fast_end_s.shape != self.pile.shape:
            object.__setattr__(self, "fast_end_s", np.full(self.pile.shape, np.nan))


def _rk4_step(model: PileModel, theta_rad: float, dt_s: float) -> float:
    """One classical Runge–Kutta step of dθ/dt = model.rate_rad_s(θ), rad."""

    def f(x: float) -> float:
        return float(model.rate_rad_s(x))

    k1 = f(theta_rad)
    k2 = f(theta_rad + 0.5 * dt_s * k1)
    k3 = f(theta_rad + 0.5 * dt_s * k2)
    k4 = f(theta_rad + dt_s * k3)
    return theta_rad + dt_s * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0


def _wrap_rad(theta: FloatArray) -> FloatArray:
    """Wrap angles into [−π, π)."""
    return np.asarray((theta + math.pi) % (2.0 * math.pi) - math.pi, dtype=np.float64)


class World:
    """N micro-drums on a rotation stage; see the module docstring for the model."""

    def __init__(
        self, config: SampleConfig, axis: AxisKinematics, clock: Clock, seed: int = 0
    ) -> None:
        self.config = config
        self.axis = axis
        self.clock = clock
        self.seed = int(seed)
        n = config.n_drums
        self.n_drums = n
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5752]))
        xi = rng.standard_normal((2, n))
        s = config.scatter_fraction
        self.alpha = np.asarray(config.alpha * np.maximum(1.0 + s * xi[0], 0.1), np.float64)
        self.theta_c_rad = np.asarray(
            math.radians(config.theta_c_deg) * np.maximum(1.0 + s * xi[1], 0.1), np.float64
        )
        self.models: tuple[PileModel, ...] = tuple(
            PileModel.from_particles(
                diameter_m=config.diameter_m,
                delta_rho_kg_m3=config.delta_rho_kg_m3,
                temperature_k=config.temperature_k,
                drum_diameter_m=config.drum_diameter_m,
                viscosity_pa_s=config.viscosity_pa_s,
                alpha=float(self.alpha[i]),
                theta_c_rad=float(self.theta_c_rad[i]),
                tau_prefactor=config.tau_prefactor,
                tau_fast_s=config.tau_fast_s,
                n_fast=config.n_fast,
                law=config.law,
                fast_transition_rad=math.radians(config.fast_transition_deg),
            )
            for i in range(n)
        )
        self.drum_positions_m = config.drum_positions_m()
        self.drum_radius_m = 0.5 * config.drum_diameter_m
        r = self.drum_radius_m
        self.pile_area_m2 = config.fill_fraction * math.pi * r**2
        self.chord_height_m = float(height_for_area_below(self.pile_area_m2, r))
        self.suspension_volume_fraction = config.suspension_volume_fraction
        self.hindered_settling_speed_m_s = hindered_settling_speed_m_s(
            config.diameter_m,
            config.delta_rho_kg_m3,
            config.viscosity_pa_s,
            self.suspension_volume_fraction,
            config.n_rz,
        )
        self._t_sed_s = (r - self.chord_height_m) / self.hindered_settling_speed_m_s
        self.jitter_amplitude_m = gravitational_length_m(
            config.diameter_m, config.delta_rho_kg_m3, config.temperature_k
        )
        self.flowing_layer_m = config.flowing_layer_beads * config.diameter_m
        half_chord = math.sqrt(r**2 - self.chord_height_m**2)
        self.surface_flow_gain_m_per_rad = (2.0 * half_chord) ** 2 / (8.0 * self.flowing_layer_m)
        """Displacement of the flowing layer at mid-chord per radian of relaxation, m/rad.

        Volume conservation: a chord of length L turning by dθ about its middle moves an
        area L²dθ/8 across the middle, carried by a layer of thickness h.
        """
        self._lock = threading.RLock()
        t0 = clock.now_s()
        pile0 = config.initial_phase == "pile"
        self._snaps: list[_Snapshot] = [
            _Snapshot(
                t_s=t0,
                pile=np.full(n, pile0),
                theta_rad=np.full(n, math.radians(config.initial_theta_deg) if pile0 else 0.0),
                settle_start_s=np.full(n, math.inf if pile0 else t0),
                stir_s=np.full(n, -math.inf if pile0 else t0),
                flow_rad=np.zeros(n),
                generation=np.zeros(n, dtype=np.int64),
            )
        ]
        self._snap_times: list[float] = [t0]
        self._cache: tuple[float, WorldState] | None = None

    # ---------------------------------------------------------------- public queries

    @property
    def t_start_s(self) -> float:
        """Clock time at which the world was created, s."""
        return self._snaps[0].t_s

    def sedimentation_time_s(self) -> FloatArray:
        """Per drum: time from the end of a stir until the pile is complete and flat, s.

        (R − z_c) / (v_s (1 − φ)^n_RZ): the clearing front falls from the drum top to the
        settled pile's surface height z_c at the hindered settling speed.
        """
        return np.full(self.n_drums, self._t_sed_s)

    def stage_angle_deg(self, t_s: float | None = None) -> float:
        """Stage angle at ``t_s``, degrees."""
        t = self.clock.now_s() if t_s is None else float(t_s)
        return float(self.axis.state_at(t)[0])

    def true_theta_deg(self, t_s: float | None = None) -> FloatArray:
        """Gravity-referenced pile angle of every drum at ``t_s``, degrees (NaN: no pile)."""
        return self.state(t_s).theta_deg.copy()

    def state(self, t_s: float | None = None) -> WorldState:
        """Full state of every drum at ``t_s`` (see :class:`WorldState`)."""
        now = self.clock.now_s()
        t = now if t_s is None else float(t_s)
        with self._lock:
            if self._cache is not None and self._cache[0] == t:
                return self._cache[1]
            snap = self._evaluate(t)
            ws = self._to_state(snap)
            if t <= now:
                self._cache = (t, ws)
            return ws

    def advance_to(self, t_s: float) -> None:
        """Commit the world's history up to ``min(t_s, clock.now_s())`` (idempotent)."""
        with self._lock:
            self._commit(min(float(t_s), self.clock.now_s()))

    # ---------------------------------------------------------------- internals

    def _commit(self, horizon: float) -> None:
        snap = self._snaps[-1]
        if horizon <= snap.t_s:
            return
        for seg, end in self._motions(snap.t_s, horizon):
            if end > horizon:
                break
            if end <= snap.t_s:
                continue
            snap = self._through_segment(snap, seg, end, end)
            self._snaps.append(snap)
            self._snap_times.append(snap.t_s)

    def _evaluate(self, t: float) -> _Snapshot:
        if t < self._snaps[0].t_s:
            raise ValueError(f"time {t} s is before the world was created ({self._snaps[0].t_s} s)")
        self._commit(min(t, self.clock.now_s()))
        i = bisect.bisect_right(self._snap_times, t) - 1
        snap = self._snaps[i]
        for seg, end in self._motions(snap.t_s, t):
            if end <= snap.t_s:
                continue
            if seg.t0_s > t:
                break
            snap = self._through_segment(snap, seg, end, min(t, end))
        return self._relax(snap, t)

    def _motions(self, t0: float, t1: float) -> list[tuple[MotionSegment, float]]:
        """Moving segments overlapping [t0, t1] with their effective end times."""
        segs = sorted(self.axis.segments_between(t0, t1), key=lambda s: s.t0_s)
        out: list[tuple[MotionSegment, float]] = []
        for k, seg in enumerate(segs):
            nxt = segs[k + 1].t0_s if k + 1 < len(segs) else math.inf
            out.append((seg, self._effective_end(seg, nxt)))
        return out

    def _effective_end(self, seg: MotionSegment, next_t0: float) -> float:
        """When ``seg`` really ended: its planned end, the next move, or an abrupt stop.

        A stop or position redefinition in between leaves a motionless segment that
        :meth:`AxisKinematics.segments_between` does not list; it shows as the first time
        at which the axis no longer follows ``seg``'s own profile, found by bisection.
        """
        t_hi = min(seg.t_end_s, next_t0)
        probe = t_hi if seg.t_end_s < next_t0 else float(np.nextafter(t_hi, -math.inf))

        def follows(t: float) -> bool:
            return self.axis.state_at(t) == seg.state_at(t)

        if probe <= seg.t0_s or follows(probe):
            return t_hi
        lo, hi = seg.t0_s, probe
        while hi - lo > 1e-12 * max(1.0, abs(hi)):
            mid = 0.5 * (lo + hi)
            if follows(mid):
                lo = mid
            else:
                hi = mid
        return hi

    def _stir_time(self, seg: MotionSegment, end: float) -> float | None:
        """First time within [t0, end] at which ``seg`` meets a stir criterion, or None."""
        cfg = self.config
        cands: list[float] = []
        v0 = abs(seg.v0_deg_s)
        if seg.peak_speed_deg_s() >= cfg.stir_speed_deg_s:
            if v0 >= cfg.stir_speed_deg_s:
                cands.append(seg.t0_s)
            else:
                cands.append(seg.t0_s + (cfg.stir_speed_deg_s - v0) / seg.accel_deg_s2)
        if abs(seg.target_deg - seg.start_deg) >= cfg.stir_swept_deg:
            lo, hi = seg.t0_s, seg.t_end_s
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                if abs(seg.state_at(mid)[0] - seg.start_deg) >= cfg.stir_swept_deg:
                    hi = mid
                else:
                    lo = mid
            cands.append(hi)
        if not cands:
            return None
        t = min(cands)
        return t if t <= end else None

    def _relax(self, snap: _Snapshot, t: float, short: bool = False) -> _Snapshot:
        """Evolve without motion from ``snap.t_s`` to ``t``.

        Exact per drum (:meth:`PileModel.evolve_rad`), except for ``short`` intervals inside
        a move, where a pile above θ_c takes one classical Runge–Kutta step of the model's
        own rate (the sub-steps are sized so that it relaxes ~1 mrad, which makes the step
        error negligible and spares the fast-phase inversion on every sub-step).
        """
        dt = t - snap.t_s
        if dt <= 0:
            return snap
        pile = snap.pile.copy()
        theta = snap.theta_rad.copy()
        flow = snap.flow_rad.copy()
        for i, model in enumerate(self.models):
            if pile[i]:
                th = float(theta[i])
                if th == 0.0:
                    continue
                if short and abs(th) > model.theta_c_rad:
                    new = _rk4_step(model, th, dt)
                elif abs(th) > model.theta_c_rad:
                    if math.isnan(snap.fast_end_s[i]):
                        snap.fast_end_s[i] = snap.t_s + model.fast_phase_duration_s(th)
                    creep_s = t - float(snap.fast_end_s[i])
                    if creep_s >= 0.0:
                        # Past the fast phase: the exact creep solution from θ_c.
                        start = math.copysign(model.theta_c_rad, th)
                        new = float(model.creep_rad(creep_s, start))
                    else:
                        new = model.evolve_rad(th, dt)
                else:
                    new = model.evolve_rad(th, dt)
                flow[i] += th - new
                theta[i] = new
            elif t >= snap.settle_start_s[i] + self._t_sed_s:
                # The pile completed during this interval; it is flat, and flat stays flat.
                pile[i] = True
                theta[i] = 0.0
                flow[i] = 0.0
        return replace(
            snap, t_s=t, pile=pile, theta_rad=theta, flow_rad=flow, fast_end_s=np.empty(0)
        )

    def _rotate(self, snap: _Snapshot, dphi_rad: float) -> _Snapshot:
        theta = np.where(snap.pile, _wrap_rad(snap.theta_rad + dphi_rad), snap.theta_rad)
        return replace(snap, theta_rad=np.asarray(theta, dtype=np.float64), fast_end_s=np.empty(0))

    def _n_substeps(self, snap: _Snapshot, dphi_rad: float, duration_s: float) -> int:
        """Sub-steps for a move so that at most ~1 mrad relaxes within each."""
        if duration_s <= 0 or not np.any(snap.pile):
            return 1
        worst = 0.0
        for i, model in enumerate(self.models):
            if snap.pile[i]:
                th = float(snap.theta_rad[i])
                mag = max(abs(th), abs(th + dphi_rad))
                worst = max(worst, abs(float(model.rate_rad_s(mag))))
        n = math.ceil(worst * duration_s / _SUBSTEP_RELAX_RAD)
        return int(min(max(n, 1), _MAX_SUBSTEPS))

    def _through_segment(
        self, snap: _Snapshot, seg: MotionSegment, end: float, stop: float
    ) -> _Snapshot:
        """Carry ``snap`` through ``seg`` (effective end ``end``) up to time ``stop``."""
        t_a = max(seg.t0_s, snap.t_s)
        snap = self._relax(snap, t_a)
        if stop <= t_a:
            return snap
        t_stir = self._stir_time(seg, end)
        t_rot_end = end if t_stir is None else max(t_stir, t_a)
        if t_rot_end > t_a:
            phi_a = seg.state_at(t_a)[0]
            total = math.radians(seg.state_at(t_rot_end)[0] - phi_a)
            n = self._n_substeps(snap, total, t_rot_end - t_a)
            h = (t_rot_end - t_a) / n
            t_prev, phi_prev = t_a, phi_a
            for k in range(1, n + 1):
                t_k = t_a + k * h if k < n else t_rot_end
                if t_k > stop:
                    t_k = stop
                phi_k = seg.state_at(t_k)[0]
                snap = self._relax(snap, 0.5 * (t_prev + t_k), short=True)
                snap = self._rotate(snap, math.radians(phi_k - phi_prev))
                snap = self._relax(snap, t_k, short=True)
                t_prev, phi_prev = t_k, phi_k
                if t_k >= stop:
                    break
        if t_stir is not None and t_stir <= stop:
            snap = self._relax(snap, max(t_stir, snap.t_s))
            n_d = self.n_drums
            snap = replace(
                snap,
                pile=np.zeros(n_d, dtype=np.bool_),
                theta_rad=np.zeros(n_d),
                settle_start_s=np.full(n_d, end),
                stir_s=np.full(n_d, t_stir),
                flow_rad=np.zeros(n_d),
                generation=snap.generation + 1,
                fast_end_s=np.empty(0),
            )
        return self._relax(snap, stop)

    def _to_state(self, snap: _Snapshot) -> WorldState:
        t = snap.t_s
        r = self.drum_radius_m
        pile = snap.pile
        theta_deg = np.where(pile, np.degrees(snap.theta_rad), np.nan)
        settling = np.maximum(t - snap.settle_start_s, 0.0)
        front = np.maximum(r - self.hindered_settling_speed_m_s * settling, self.chord_height_m)
        phi0 = self.suspension_volume_fraction
        phi_p = self.config.packing_fraction
        sediment = np.full(self.n_drums, np.nan)
        if not np.all(pile):
            area_sed = (phi_p * self.pile_area_m2 - phi0 * segment_area_below(front, r)) / (
                phi_p - phi0
            )
            sediment = height_for_area_below(area_sed, r)
        return WorldState(
            t_s=float(t),
            stage_angle_deg=self.stage_angle_deg(t),
            phase=tuple("pile" if p else "suspension" for p in pile),
            theta_deg=np.asarray(theta_deg, dtype=np.float64),
            front_height_m=np.asarray(np.where(pile, np.nan, front), dtype=np.float64),
            sediment_height_m=np.asarray(np.where(pile, np.nan, sediment), dtype=np.float64),
            time_since_stir_s=np.asarray(t - snap.stir_s, dtype=np.float64),
            flow_rad=snap.flow_rad.copy(),
            generation=snap.generation.copy(),
        )
