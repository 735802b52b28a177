"""The simulated drum world: relaxation laws, rigid rotation, stirring and sedimentation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from labctl.clock import VirtualClock
from labctl.physics import (
    CREEP_LAWS,
    GRAVITY_M_S2,
    CreepLaw,
    creep_theta_rad,
    creep_theta_tan_rad,
    peclet_number,
)
from simulators.kinematics import AxisKinematics
from simulators.world import (
    SampleConfig,
    World,
    height_for_area_below,
    segment_area_below,
)

HOUR_S = 3600.0


def make_world(seed: int = 0, **overrides: object) -> tuple[World, AxisKinematics, VirtualClock]:
    clock = VirtualClock()
    axis = AxisKinematics(clock)
    cfg = SampleConfig(**overrides)  # type: ignore[arg-type]
    return World(cfg, axis, clock, seed=seed), axis, clock


def move_and_wait(
    axis: AxisKinematics, clock: VirtualClock, target_deg: float, speed: float
) -> float:
    """Command a move, advance the clock to its end; return the end time."""
    seg = axis.start_move(target_deg, speed)
    clock.advance_s(seg.t_end_s - clock.now_s())
    return seg.t_end_s


def test_segment_area_and_inverse() -> None:
    r = 50e-6
    assert segment_area_below(0.0, r) == pytest.approx(math.pi * r**2 / 2, rel=1e-12)
    assert segment_area_below(-r, r) == pytest.approx(0.0, abs=1e-24)
    assert segment_area_below(r, r) == pytest.approx(math.pi * r**2, rel=1e-12)
    z = np.linspace(-0.9 * r, 0.9 * r, 7)
    assert np.allclose(height_for_area_below(segment_area_below(z, r), r), z, atol=1e-15)


@pytest.mark.parametrize("law", CREEP_LAWS)
def test_creep_follows_the_exact_solution_over_48_hours(law: CreepLaw) -> None:
    world, _, clock = make_world(initial_theta_deg=6.0, law=law)
    times = np.geomspace(1.0, 48 * HOUR_S, 25)
    got = np.array([world.true_theta_deg(t) for t in times])
    for i, m in enumerate(world.models):
        assert m.law == law
        if law == "small_angle":
            want_rad = creep_theta_rad(times, math.radians(6.0), m.a, m.theta_c_rad, m.tau_s)
        else:
            want_rad = creep_theta_tan_rad(times, math.radians(6.0), m.a, m.theta_c_rad, m.tau_s)
        assert np.allclose(got[:, i], np.degrees(want_rad), rtol=0, atol=1e-12)
    # … and that is the creep ODE, integrated numerically for one drum.
    m = world.models[0]
    sol = solve_ivp(
        lambda _t, y: m.rate_rad_s(y),
        (0.0, times[-1]),
        [math.radians(6.0)],
        t_eval=times,
        method="LSODA",
        rtol=1e-11,
        atol=1e-13,
    )
    assert np.max(np.abs(np.radians(got[:, 0]) - sol.y[0])) < 1e-8
    assert clock.now_s() == 0.0  # querying the future does not move time


def test_fast_avalanche_above_theta_c_then_creep() -> None:
    world, _, _ = make_world(initial_theta_deg=40.0)
    m = world.models[3]
    t_fast = m.fast_phase_duration_s(math.radians(40.0))
    assert 5.0 < t_fast < 120.0  # "tens of seconds" down to θ_c
    times = np.concatenate([np.linspace(0.5, t_fast * 0.99, 8), t_fast + np.geomspace(1, 1e5, 6)])
    got = np.array([world.true_theta_deg(t)[3] for t in times])
    want = np.degrees(m.curve_rad(times, math.radians(40.0)))
    assert np.allclose(got, want, rtol=0, atol=1e-9)
    sol = solve_ivp(
        lambda _t, y: m.rate_rad_s(y),
        (0.0, times[-1]),
        [math.radians(40.0)],
        t_eval=times,
        method="LSODA",
        rtol=1e-10,
        atol=1e-12,
    )
    assert np.max(np.abs(np.radians(got) - sol.y[0])) < 1e-6
    # Above θ_c during the fast phase, at θ_c (to 1e-6 rad) when it ends.
    assert np.all(got[times < t_fast] > math.degrees(m.theta_c_rad))
    assert math.radians(world.true_theta_deg(t_fast)[3]) == pytest.approx(m.theta_c_rad, abs=1e-6)


def test_the_fast_phase_is_the_same_for_every_bead_size() -> None:
    # Same seed, so drum i has the same α and θ_c scatter in both samples.
    curves = []
    for d_m in (1.55e-6, 4.40e-6):
        world, axis, clock = make_world(seed=3, diameter_m=d_m, diameter_sd_m=0.05e-6)
        t0 = move_and_wait(axis, clock, 45.0, 720.0)
        clock.advance_s(20.0)
        curves.append(np.array([world.true_theta_deg(t0 + t) for t in (1.0, 5.0, 15.0)]))
    assert np.max(np.abs(curves[0] - curves[1])) < 0.01
    assert np.all(curves[0][-1] > 9.0)


def test_negative_piles_relax_towards_horizontal() -> None:
    world, _, _ = make_world(initial_theta_deg=-20.0)
    th = np.array([world.true_theta_deg(t)[0] for t in (0.0, 10.0, 100.0, 1e4)])
    assert th[0] == -20.0
    assert np.all(np.diff(th) > 0) and th[-1] < 0


def test_answers_do_not_depend_on_query_order() -> None:
    a, axis_a, clock_a = make_world(seed=5)
    b, axis_b, clock_b = make_world(seed=5)
    for axis, clock in ((axis_a, clock_a), (axis_b, clock_b)):
        move_and_wait(axis, clock, 25.0, 90.0)
        clock.advance_s(3 * HOUR_S)
    times = [1.0, 30.0, 600.0, 2 * HOUR_S]
    forward = [a.true_theta_deg(t) for t in times]
    backward = [b.true_theta_deg(t) for t in reversed(times)][::-1]
    for f, r in zip(forward, backward, strict=True):
        assert np.array_equal(f, r)
    a.advance_to(600.0)
    a.advance_to(600.0)
    assert np.array_equal(a.true_theta_deg(600.0), forward[2])


@settings(max_examples=12, deadline=None)
@given(delta_deg=st.floats(-7.0, 7.0).filter(lambda x: abs(x) > 0.05))
def test_a_stage_move_turns_every_pile_by_the_same_angle(delta_deg: float) -> None:
    world, axis, clock = make_world(seed=2)
    before = world.true_theta_deg()
    seg = axis.start_move(delta_deg, 90.0)
    t_end = seg.t_end_s
    clock.advance_s(t_end)
    after = world.true_theta_deg(t_end)
    # The pile turned by Δ, less at most what creep at |Δ| removes during the move.
    lost_deg = (delta_deg - (after - before)) * math.copysign(1.0, delta_deg)
    for i, m in enumerate(world.models):
        bound = math.degrees(abs(float(m.rate_rad_s(math.radians(delta_deg))))) * seg.duration_s
        assert -1e-12 <= lost_deg[i] <= bound + 1e-12
    assert np.all(lost_deg < 1e-3 * abs(delta_deg) + 1e-3)
    # Afterwards each pile creeps from there by the exact law.
    later = world.true_theta_deg(t_end + HOUR_S)
    for i, m in enumerate(world.models):
        want = math.degrees(m.evolve_rad(math.radians(after[i]), HOUR_S))
        assert later[i] == pytest.approx(want, abs=1e-9)


def test_fast_tilt_is_a_rigid_rotation_then_the_avalanche() -> None:
    world, axis, clock = make_world(seed=1)
    seg = axis.start_move(30.0, 720.0)
    mid = seg.t0_s + 0.5 * seg.duration_s
    clock.advance_s(seg.t_end_s)
    pos_mid = axis.state_at(mid)[0]
    assert np.allclose(world.true_theta_deg(mid), pos_mid, atol=0.05)
    after = world.true_theta_deg(seg.t_end_s)
    # The pile turned with the drum; the fast law removed at most a few tenths of a degree
    # during the 0.15 s move.
    assert np.all((after > 29.5) & (after < 30.0))
    t = seg.t_end_s + 20.0
    for i, m in enumerate(world.models):
        want = math.degrees(m.evolve_rad(math.radians(after[i]), 20.0))
        assert world.true_theta_deg(t)[i] == pytest.approx(want, abs=1e-9)


def test_slow_tilt_lets_the_pile_avalanche_while_it_turns() -> None:
    world, axis, clock = make_world(seed=1, n_drums=1, scatter_fraction=0.0)
    end = move_and_wait(axis, clock, 40.0, 1.0)
    m = world.models[0]
    seg = axis.segments_between(0.0, end)[0]
    sol = solve_ivp(
        lambda t, y: math.radians(seg.state_at(t)[1]) + m.rate_rad_s(y),
        (seg.t0_s, end),
        [0.0],
        method="LSODA",
        rtol=1e-9,
        atol=1e-12,
        max_step=0.05,
    )
    got = world.true_theta_deg(end)[0]
    assert got == pytest.approx(math.degrees(sol.y[0][-1]), abs=0.005)
    assert 10.0 < got < 16.0  # 1 °/s of tilting against the fast flow law


def test_abrupt_stop_and_position_redefinition() -> None:
    world, axis, clock = make_world(seed=3)
    seg = axis.start_move(6.0, 20.0)
    clock.advance_s(0.5 * seg.duration_s)
    axis.stop_abrupt()
    stopped_at = axis.position_deg()
    clock.advance_s(1.0)
    assert 1.0 < stopped_at < 5.0
    assert np.allclose(world.true_theta_deg(clock.now_s()), stopped_at, atol=1e-4)
    # Redefining the position does not turn anything.
    axis.set_position(100.0)
    clock.advance_s(1.0)
    assert np.allclose(world.true_theta_deg(), stopped_at, atol=1e-4)
    assert world.stage_angle_deg() == 100.0


def test_stir_resuspends_and_the_pile_reforms_flat_after_the_settling_time() -> None:
    cfg = SampleConfig(diameter_m=2.06e-6)
    world, axis, clock = make_world(seed=4, diameter_m=2.06e-6, initial_theta_deg=5.0)
    end = move_and_wait(axis, clock, 720.0, 720.0)
    st0 = world.state(end)
    assert st0.phase == ("suspension",) * 12
    assert np.all(np.isnan(st0.theta_deg))
    assert np.all(st0.generation == 1)
    # The stir began when the stage reached 600 °/s (accelerating at 5000 °/s²).
    assert st0.time_since_stir_s == pytest.approx(np.full(12, end - 600.0 / 5000.0), abs=1e-9)
    # Independent prediction: Stokes speed, Richardson–Zaki hindrance, front from the top
    # of the drum down to the settled surface height.
    r = 50e-6
    v_s = 850.0 * GRAVITY_M_S2 * 2.06e-6**2 / (18 * 1e-3)
    phi = cfg.fill_fraction * cfg.packing_fraction
    v_h = v_s * (1 - phi) ** 5
    z_c = float(height_for_area_below(cfg.fill_fraction * math.pi * r**2, r))
    t_sed = (r - z_c) / v_h
    assert world.sedimentation_time_s() == pytest.approx(np.full(12, t_sed), rel=1e-12)
    assert 60.0 < t_sed < 300.0  # the experiment: ≈ 3 min for 2.06 µm beads
    half = world.state(end + 0.5 * t_sed)
    assert half.front_height_m == pytest.approx(np.full(12, r - v_h * 0.5 * t_sed), rel=1e-9)
    assert np.all(half.sediment_height_m > -r) and np.all(half.sediment_height_m < z_c)
    just_before = world.state(end + t_sed * (1 - 1e-9))
    assert just_before.phase == ("suspension",) * 12
    clock.advance_s(t_sed + 1.0)
    formed = world.state(end + t_sed)
    assert formed.phase == ("pile",) * 12
    assert np.array_equal(formed.theta_deg, np.zeros(12))
    assert np.array_equal(world.true_theta_deg(end + t_sed + 2 * HOUR_S), np.zeros(12))


def test_a_slow_small_move_does_not_stir() -> None:
    world, axis, clock = make_world()
    move_and_wait(axis, clock, 100.0, 200.0)
    assert world.state().phase == ("pile",) * 12
    move_and_wait(axis, clock, 100.0 + 160.0, 200.0)  # sweeps more than 150°
    assert world.state().phase == ("suspension",) * 12


def test_scatter_is_seeded_and_sized() -> None:
    a, _, _ = make_world(seed=11)
    b, _, _ = make_world(seed=11)
    c, _, _ = make_world(seed=12)
    assert np.array_equal(a.alpha, b.alpha) and np.array_equal(a.theta_c_rad, b.theta_c_rad)
    assert not np.array_equal(a.alpha, c.alpha)
    rel = np.concatenate([a.alpha / 2.64 - 1, a.theta_c_rad / math.radians(8.0) - 1])
    assert 0.01 < float(np.std(rel)) < 0.06
    flat, _, _ = make_world(seed=11, scatter_fraction=0.0)
    assert len({(m.alpha, m.theta_c_rad) for m in flat.models}) == 1
    assert flat.models[0].peclet == pytest.approx(peclet_number(2.68e-6, 850.0, 298.0))
    # Different drums then relax differently from the same start.
    tilted, _, _ = make_world(seed=11, initial_theta_deg=6.0)
    assert np.ptp(tilted.true_theta_deg(HOUR_S)) > 0.05


def test_drum_layout_and_validation() -> None:
    world, _, _ = make_world(n_drums=12)
    pos = world.drum_positions_m
    assert pos.shape == (12, 2)
    assert np.allclose(pos.mean(axis=0), 0.0)
    assert np.allclose(pos[1] - pos[0], [400e-6, 0.0]) and np.allclose(pos[4] - pos[0], [0, 400e-6])
    with pytest.raises(ValueError, match="n_drums"):
        SampleConfig(n_drums=13)
    with pytest.raises(ValueError, match="fill_fraction"):
        SampleConfig(fill_fraction=1.2)
    with pytest.raises(ValueError, match="diameter_m"):
        SampleConfig(diameter_m=-1.0)
    with pytest.raises(ValueError, match="before the world"):
        world.true_theta_deg(-1.0)


def test_initial_suspension_settles() -> None:
    world, _, clock = make_world(initial_phase="suspension")
    t_sed = float(world.sedimentation_time_s()[0])
    assert world.state(0.5 * t_sed).phase[0] == "suspension"
    assert np.all(np.isnan(world.true_theta_deg(0.5 * t_sed)))
    clock.advance_s(2 * t_sed)
    assert np.array_equal(world.true_theta_deg(), np.zeros(12))
