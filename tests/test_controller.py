"""Tests of the total controller (commander/controller.py)."""

from __future__ import annotations

from dataclasses import replace
from itertools import combinations

import numpy as np
import pytest

from commander.controller import (
    Controller,
    ControllerParams,
    geofence_clamp,
    separation_filter,
)
from sitl import physics

FAR = np.array([[0.0, 0.0, -1.0], [10.0, 0.0, -1.0], [0.0, 10.0, -1.0]])


def test_blend_weights_formation_and_avoidance():
    ctl = Controller(3, ControllerParams(alpha=0.25, smoothing=1.0, v_max=2.0))
    vf = np.array([[1.0, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.0, 0.0]])
    vo = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.8], [-0.4, 0.0, 0.0]])
    v = ctl.step(FAR, vf, vo)
    np.testing.assert_allclose(v, 0.25 * vf + 0.75 * vo)


def test_blend_is_saturated_at_v_max():
    ctl = Controller(3, ControllerParams(alpha=0.5, smoothing=1.0, v_max=1.0))
    vf = np.array([[3.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.3, 0.0, 0.0]])
    vo = np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 6.0], [0.3, 0.0, 0.0]])
    v = ctl.step(FAR, vf, vo)
    np.testing.assert_allclose(v[0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(v[1], np.array([0.0, 2.0, 3.0]) / np.sqrt(13.0))
    np.testing.assert_allclose(v[2], [0.3, 0.0, 0.0])


def test_apf_convention_passes_the_field_through():
    ctl = Controller(3, ControllerParams(alpha=0.7, smoothing=1.0, v_max=1.0))
    v_apf = np.array([[0.3, 0.1, 0.0], [-0.5, 0.2, 0.1], [0.0, 0.0, -0.9]])
    np.testing.assert_allclose(ctl.step(FAR, v_apf, v_apf), v_apf)


def test_smoothing_follows_seed_eq_4():
    a_s = 0.3
    ctl = Controller(3, ControllerParams(alpha=1.0, smoothing=a_s, v_max=5.0))
    u1 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    u2 = np.array([[0.0, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    v1 = ctl.step(FAR, u1, np.zeros((3, 3)))
    np.testing.assert_allclose(v1, a_s * u1)
    v2 = ctl.step(FAR, u2, np.zeros((3, 3)))
    np.testing.assert_allclose(v2, a_s * u2 + (1 - a_s) * v1)
    # Held input converges geometrically to it.
    for _ in range(60):
        v = ctl.step(FAR, u2, np.zeros((3, 3)))
    np.testing.assert_allclose(v, u2, atol=1e-8)


def test_inactive_vehicles_get_zero_and_restart_from_rest():
    ctl = Controller(3, ControllerParams(alpha=1.0, smoothing=0.5, v_max=5.0))
    u = np.ones((3, 3))
    ctl.step(FAR, u, u)
    v = ctl.step(FAR, u, u, active=np.array([True, False, True]))
    np.testing.assert_allclose(v[1], 0.0)
    np.testing.assert_allclose(v[0], 0.75)
    v = ctl.step(FAR, u, u)
    np.testing.assert_allclose(v[1], 0.5)  # smoothing restarted from zero
    np.testing.assert_allclose(v[0], 0.875)


def test_reset_changes_the_vehicle_count_and_keeps_the_counters():
    ctl = Controller(2, ControllerParams(smoothing=0.5))
    ctl.interventions = 4
    ctl.reset(5)
    v = ctl.step(np.arange(15.0).reshape(5, 3) * 3, np.ones((5, 3)) * 0.1, np.ones((5, 3)) * 0.1)
    assert v.shape == (5, 3)
    np.testing.assert_allclose(v, 0.05)
    assert ctl.interventions == 4


def test_params_are_validated():
    with pytest.raises(ValueError, match="alpha"):
        ControllerParams(alpha=1.5)
    with pytest.raises(ValueError, match="smoothing"):
        ControllerParams(smoothing=0.0)
    with pytest.raises(ValueError, match="geofence"):
        ControllerParams(geofence=((0.0, 0.0, 0.0), (1.0, -1.0, 1.0)))
    with pytest.raises(ValueError, match="barrier_rate"):
        ControllerParams(barrier_rate=0.0)
    with pytest.raises(ValueError, match="response_time"):
        ControllerParams(response_time=-0.1)


# --- geofence -------------------------------------------------------------------------


def test_geofence_removes_outward_motion_at_and_before_the_fence():
    lo, hi = np.array([0.0, 0.0, -5.0]), np.array([10.0, 10.0, 0.0])
    p = np.array([
        [10.0, 5.0, -1.0],  # on the north face, flying north
        [10.0, 5.0, -1.0],  # on the north face, flying back south
        [9.98, 5.0, -1.0],  # 2 cm short of it at 1 m/s: would cross within 0.05 s
        [5.0, 5.0, -1.0],  # well inside
        [5.0, -0.5, -1.0],  # already outside (west), flying further west and north
    ])
    v = np.array([
        [1.0, 0.2, 0.0],
        [-1.0, 0.2, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, -1.0, 0.5],
        [0.5, -0.3, 0.0],
    ])
    out, clamped = geofence_clamp(p, v, lo, hi, 0.05)
    np.testing.assert_allclose(out[0], [0.0, 0.2, 0.0])
    np.testing.assert_allclose(out[1], v[1])
    np.testing.assert_allclose(out[2], [0.4, 0.0, 0.0])  # arrives exactly on the fence
    np.testing.assert_allclose(out[3], v[3])
    np.testing.assert_allclose(out[4], [0.5, 0.0, 0.0])
    np.testing.assert_array_equal(clamped, [True, False, True, False, True])


@pytest.mark.parametrize("safety", ["projection", "cbf"])
def test_controller_counts_geofence_clamps_and_keeps_vehicles_inside(safety):
    fence = ((0.0, 0.0, -5.0), (10.0, 10.0, 0.0))
    prm = ControllerParams(alpha=1.0, smoothing=1.0, v_max=1.0, geofence=fence,
                           safety_filter=safety, response_time=0.0)
    ctl = Controller(2, prm)
    p = np.array([[9.0, 5.0, -1.0], [5.0, 5.0, -1.0]])
    vf = np.array([[1.0, 0.0, 0.0], [0.0, 0.1, 0.0]])
    for _ in range(60):
        v = ctl.step(p, vf, vf)
        p = p + prm.dt * v
    assert p[0, 0] <= 10.0 + 1e-9
    assert p[0, 0] > 9.99  # it does get to the fence
    assert ctl.geofence_clamps > 0
    assert ctl.last_geofence_clamps == 1
    if safety == "projection":
        assert ctl.interventions == 0
    else:  # the cbf filter also holds the fence, and more gently than the clamp's horizon
        assert ctl.interventions > 0 and ctl.infeasible_ticks == 0


# --- separation filter ----------------------------------------------------------------


def _head_on(ctl, speed, steps=200, dt=0.05):
    """Two vehicles commanded straight at each other; simple integration of the command."""
    p = np.array([[0.0, 0.0, -1.0], [4.0, 0.0, -1.0]])
    vf = np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]])
    dmin = np.inf
    for _ in range(steps):
        v = ctl.step(p, vf, vf)
        p = p + dt * v
        dmin = min(dmin, np.linalg.norm(p[1] - p[0]))
    return dmin


@pytest.mark.parametrize("safety", ["projection", "cbf"])
def test_separation_filter_stops_a_head_on_collision(safety):
    # The plain integration below has no lag: the cbf filter is told so (response_time 0).
    prm = ControllerParams(alpha=1.0, smoothing=1.0, v_max=1.0, min_separation=0.5,
                           safety_filter=safety, response_time=0.0)
    ctl = Controller(2, prm)
    assert _head_on(ctl, 1.0) >= 0.5 - 1e-9
    assert ctl.interventions > 0
    assert ctl.last_interventions == 2  # both vehicles still being held apart
    # Without the filter the same flight ends in a collision.
    bare = Controller(2, replace(prm, min_separation=0.0))
    assert _head_on(bare, 1.0) < 0.3
    assert bare.interventions == 0


@pytest.mark.parametrize("safety", ["projection", "cbf"])
def test_separation_filter_with_the_emulator_physics(safety):
    """Through sitl.physics (velocity lag, acceleration limits) at the paper's speed."""
    radius = 0.15

    def fly(min_sep):
        prm = ControllerParams(alpha=1.0, smoothing=0.5, v_max=0.3, min_separation=min_sep,
                               safety_filter=safety)
        ctl = Controller(2, prm)
        state = physics.initial_state(np.array([[0.0, 0.0, -2.0], [3.0, 0.02, -2.0]]))
        state = replace(state, ground_z=np.zeros(2))
        pp = physics.PhysicsParams(pos_noise=0.0, vel_noise=0.0)
        rng = np.random.default_rng(0)
        vf = np.array([[0.3, 0.0, 0.0], [-0.3, 0.0, 0.0]])
        dmin = np.inf
        for _ in range(300):
            v = ctl.step(state.pos, vf, vf)
            cmd = physics.Command(
                vel_sp=v, pos_sp=np.full((2, 3), np.nan), yaw_sp=np.full(2, np.nan),
                yaw_rate_sp=np.zeros(2), motors_on=np.ones(2, dtype=bool),
            )
            state = physics.step(state, cmd, prm.dt, pp, rng)
            dmin = min(dmin, float(np.linalg.norm(state.pos[0] - state.pos[1])))
        return dmin, ctl.interventions

    dmin, count = fly(0.5)
    assert dmin > 2 * radius
    assert count > 0
    dmin_bare, count_bare = fly(0.0)
    assert dmin_bare < 2 * radius
    assert count_bare == 0


@pytest.mark.parametrize("safety", ["projection", "cbf"])
def test_no_interventions_when_vehicles_are_far_apart(safety):
    prm = ControllerParams(alpha=0.5, smoothing=0.5, v_max=1.0, min_separation=0.5,
                           safety_filter=safety)
    ctl = Controller(3, prm)
    rng = np.random.default_rng(2)
    p = FAR.copy()
    for _ in range(50):
        v = ctl.step(p, rng.uniform(-1, 1, (3, 3)), rng.uniform(-1, 1, (3, 3)))
        p = p + prm.dt * v
    assert ctl.interventions == 0
    assert ctl.last_interventions == 0


def test_filter_is_symmetric_and_only_touches_the_line_of_centres():
    p = np.array([[0.0, 0.0, 0.0], [0.52, 0.0, 0.0]])
    v = np.array([[0.5, 0.3, 0.0], [0.0, -0.1, 0.2]])
    out, affected = separation_filter(p, v, 0.5, 0.05)
    np.testing.assert_array_equal(affected, [True, True])
    np.testing.assert_allclose(out.sum(0), v.sum(0))  # symmetric: equal and opposite
    np.testing.assert_allclose(out[:, 1:], v[:, 1:])  # sideways parts untouched
    # Closing speed cut to what reaches min_separation exactly at the horizon.
    assert out[0, 0] - out[1, 0] == pytest.approx((0.52 - 0.5) / 0.05)


def test_filter_leaves_separating_and_inactive_pairs_alone():
    p = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [5.0, 0.0, 0.0], [5.3, 0.0, 0.0]])
    v = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out, affected = separation_filter(p, v, 0.5, 0.05, active=np.array([1, 1, 1, 0], bool))
    np.testing.assert_allclose(out, v)
    assert not affected.any()


def _excess(p, out, min_sep, horizon):
    """Largest closing speed above the allowed one over pairs predicted too close."""
    worst = 0.0
    for i, j in combinations(range(len(p)), 2):
        rel = p[j] - p[i]
        dist = np.linalg.norm(rel)
        pred = np.linalg.norm(rel + horizon * (out[j] - out[i]))
        closing = np.dot(out[i] - out[j], rel / dist)
        if pred < min_sep:
            worst = max(worst, closing - max(0.0, dist - min_sep) / horizon)
    return worst


def test_filter_iterations_resolve_a_converging_ring():
    # Twelve vehicles on a ring barely wider than min_separation between neighbours, all
    # flying to the centre: fixing one pair disturbs the next, so passes are needed.
    rng = np.random.default_rng(5)
    n = 12
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    p = np.stack([0.6 * np.cos(ang), 0.6 * np.sin(ang), np.zeros(n)], axis=-1)
    p += rng.normal(scale=0.02, size=p.shape)
    v = -p / np.linalg.norm(p, axis=1, keepdims=True)  # everyone to the centre at 1 m/s
    before = _excess(p, v, 0.3, 0.05)
    one, _ = separation_filter(p, v, 0.3, 0.05, iterations=1)
    three, _ = separation_filter(p, v, 0.3, 0.05, iterations=3)
    many, affected = separation_filter(p, v, 0.3, 0.05, iterations=60)
    assert affected.all()
    assert before > _excess(p, one, 0.3, 0.05) > _excess(p, three, 0.3, 0.05)
    assert _excess(p, many, 0.3, 0.05) < 1e-9


@pytest.mark.parametrize("safety", ["projection", "cbf"])
def test_controller_handles_a_large_swarm_in_one_call(safety):
    side = np.arange(32) * 0.52
    gx, gy = np.meshgrid(side, side)
    p = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.0)], axis=-1)[:1000]
    rng = np.random.default_rng(1)
    ctl = Controller(1000, ControllerParams(alpha=1.0, smoothing=1.0, v_max=1.0,
                                            safety_filter=safety))
    v = ctl.step(p, rng.uniform(-1, 1, (1000, 3)), np.zeros((1000, 3)))
    assert v.shape == (1000, 3) and np.all(np.isfinite(v))
    assert 0 < ctl.last_interventions <= 1000


def test_compiled_blend_gives_the_numpy_paths_bits(monkeypatch):
    """avoid_kernels.blend_kernel: the blend, smoothing, inactive vehicles and the geofence
    clamp with the numpy path's operations (np.maximum's and np.clip's signed zeros and
    NaN included): the same commands and counts."""
    from commander import avoid_kernels
    from commander.cbf import CbfReport

    if not avoid_kernels.ACCEL:
        pytest.skip("numba path switched off")
    rng = np.random.default_rng(5)
    fence = ((-1.0, -1.0, -4.0), (5.0, 5.0, 0.0))
    for trial in range(40):
        n = int(rng.integers(1, 12))
        prm = ControllerParams(geofence=fence if trial % 3 else None,
                               safety_filter="projection" if trial % 2 else "cbf",
                               min_separation=0.5 if trial % 4 else 0.0)
        fast, ref = Controller(n, prm), Controller(n, prm)
        for _ in range(6):
            p = rng.uniform(-1.5, 5.5, (n, 3))
            p[rng.random((n, 3)) < 0.1] = 5.0  # on a face
            vf = rng.uniform(-1.2, 1.2, (n, 3))
            vo = rng.uniform(-1.2, 1.2, (n, 3))
            vf[rng.random((n, 3)) < 0.2] = -0.0
            vo[rng.random((n, 3)) < 0.2] = 0.0
            active = rng.random(n) > 0.2
            p[~active & (rng.random(n) < 0.5)] = np.nan  # no position of an inactive vehicle
            a = fast.step(p, vf, vo, active)
            monkeypatch.setattr(avoid_kernels, "ACCEL", False)
            b = ref.step(p, vf, vo, active)
            monkeypatch.setattr(avoid_kernels, "ACCEL", True)
            assert a.tobytes() == b.tobytes()
            assert (fast.last_geofence_clamps, fast.last_interventions) == (
                ref.last_geofence_clamps, ref.last_interventions)
            ra, rb = fast.last_report, ref.last_report
            assert (ra is None) == (rb is None)
            if isinstance(ra, CbfReport):
                assert ra.status == rb.status and ra.interventions == rb.interventions
