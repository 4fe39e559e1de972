"""Tests of the improved orthogonal vector field (commander/avoidance.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from commander.avoidance import (
    AvoidanceParams,
    _kernel_constants,
    cubic_coefficients,
    influence,
    movf,
    sat,
    sigma,
)
from commander.obstacles import Box, Cylinder, ObstacleSet, Sphere

# Small gains so that nothing saturates unless a test wants it to.
SOFT = AvoidanceParams(k_a=0.2, k_r=0.01, v_m=5.0, d_safe=1.0, mu=-0.3, hard_radius=0.1)


# --- the cubic step -------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(
    d1=st.floats(-0.99, 0.5),
    width=st.floats(0.05, 1.0),
)
def test_sigma_is_a_c1_step_from_one_to_zero(d1, width):
    d2 = d1 + width
    assert sigma(d1 - 0.3, d1, d2) == 1.0
    assert sigma(d1, d1, d2) == 1.0
    assert sigma(d2, d1, d2) == 0.0
    assert sigma(d2 + 0.3, d1, d2) == 0.0
    # Continuity of the value at both ends (the polynomial itself hits 1 and 0).
    a, b, c, d = cubic_coefficients(d1, d2)
    poly = np.poly1d([a, b, c, d])
    assert poly(d1) == pytest.approx(1.0, abs=1e-9)
    assert poly(d2) == pytest.approx(0.0, abs=1e-9)
    # C1: zero slope at both ends, and the step falls monotonically in between.
    dpoly = poly.deriv()
    scale = 1.0 / width
    assert abs(dpoly(d1)) <= 1e-8 * scale**3
    assert abs(dpoly(d2)) <= 1e-8 * scale**3
    x = np.linspace(d1, d2, 201)
    assert np.all(np.diff(sigma(x, d1, d2)) <= 1e-12)
    # Midpoint of a symmetric cubic step is one half.
    assert sigma(0.5 * (d1 + d2), d1, d2) == pytest.approx(0.5)


def test_sigma_matches_smoothstep_and_the_corrected_seed_set_is_its_complement():
    d1, d2 = -0.4, 0.0
    x = np.linspace(d1, d2, 41)
    s = (x - d1) / (d2 - d1)
    np.testing.assert_allclose(sigma(x, d1, d2), 1.0 - (3 * s**2 - 2 * s**3), atol=1e-12)
    # The seed's coefficients with the sign of B restored (DESIGN §5.4).
    k = (d1 - d2) ** 3
    seed = (2 / k) * x**3 - (3 * (d1 + d2) / k) * x**2 + (6 * d1 * d2 / k) * x
    seed += (d1**3 - 3 * d1**2 * d2) / k
    np.testing.assert_allclose(sigma(x, d1, d2), 1.0 - seed, atol=1e-12)


def test_cubic_needs_ordered_ends():
    with pytest.raises(ValueError):
        cubic_coefficients(0.0, 0.0)


def test_sat_limits_length_and_keeps_direction():
    x = np.array([[3.0, 4.0, 0.0], [0.3, 0.0, 0.4], [0.0, 0.0, 0.0]])
    y = sat(x, 1.0)
    np.testing.assert_allclose(y[0], [0.6, 0.8, 0.0])
    np.testing.assert_allclose(y[1], x[1])
    np.testing.assert_allclose(y[2], 0.0)


def test_params_are_validated():
    with pytest.raises(ValueError, match="mu"):
        AvoidanceParams(mu=0.2, d2=0.0)
    with pytest.raises(ValueError, match="d_safe"):
        AvoidanceParams(d_safe=0.0)
    with pytest.raises(ValueError, match="k_r"):
        AvoidanceParams(k_r=-1.0)


# --- the field ------------------------------------------------------------------------


def test_without_obstacles_the_field_is_saturated_attraction():
    p = AvoidanceParams(k_a=0.8, k_v=1.5, v_m=1.0)
    q = np.array([[0.0, 0.0, -1.0], [2.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    slots = np.array([[0.5, 0.0, -1.0], [2.0, 3.0, -1.0], [0.0, 0.0, 0.0]])
    v = movf(q, slots, ObstacleSet(), p)
    np.testing.assert_allclose(v[0], 1.5 * np.array([0.4, 0.0, 0.0]))
    np.testing.assert_allclose(v[1], 1.5 * np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(v[2], 0.0)


def test_repulsion_is_khatibs_from_the_nearest_surface_point():
    obs = ObstacleSet([Sphere((0.0, 0.0, 0.0), 1.0)])
    q = np.array([[1.5, 0.0, 0.0], [0.0, 2.5, 0.0]])  # 0.5 m inside d_safe, 1.5 m outside
    v = movf(q, q, obs, SOFT)  # at the slot: no attraction
    expected = SOFT.k_r * (1 / 0.5 - 1 / SOFT.d_safe) / 0.5**2
    np.testing.assert_allclose(v[0], [expected, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(v[1], 0.0)


def test_push_is_outward_from_inside_an_obstacle():
    obs = ObstacleSet([Box((0.0, 0.0, -2.0), (2.0, 2.0, 0.0))])
    q = np.array([[1.8, 1.0, -1.0]])  # inside, nearest face x = 2
    v = movf(q, q, obs, AvoidanceParams())
    assert v[0, 0] > 0.9 * AvoidanceParams().v_m
    assert abs(v[0, 1]) < 1e-9 and abs(v[0, 2]) < 1e-9


def test_opposing_push_is_projected_orthogonal_to_the_pull():
    obs = ObstacleSet([Sphere((0.0, 0.0, 0.0), 0.5)])
    # Vehicle south-west of the sphere, slot far north: the push (outward) opposes the pull
    # at ~135 deg, beyond mu, so only its sideways part may remain.
    q = np.array([[-0.6, -0.6, 0.0]])
    slot = np.array([[2.4, -0.6, 0.0]])
    a = SOFT.k_a * (slot - q)[0]
    r_dir = q[0] / np.linalg.norm(q[0])
    assert np.dot(a, r_dir) / np.linalg.norm(a) < SOFT.mu
    v = movf(q, slot, obs, SOFT)[0]
    # Along the pull only the pull remains; the push is orthogonal to it.
    assert np.dot(v, a / np.linalg.norm(a)) == pytest.approx(np.linalg.norm(a), rel=1e-9)
    assert v[1] < 0.0  # deflected away from the sphere (west)


def test_aiding_push_is_kept_in_full():
    obs = ObstacleSet([Sphere((0.0, 0.0, 0.0), 0.5)])
    q = np.array([[-0.8, 0.0, 0.0]])
    slot = np.array([[-3.0, 0.0, 0.0]])  # pull away from the sphere, same way as the push
    v = movf(q, slot, obs, SOFT)[0]
    d = 0.3
    push = SOFT.k_r * (1 / d - 1 / SOFT.d_safe) / d**2
    np.testing.assert_allclose(v, [-SOFT.k_a * 2.2 - push, 0.0, 0.0], rtol=1e-12)


def test_field_is_continuous_around_an_obstacle():
    obs = ObstacleSet([Cylinder((0.0, 0.0), 0.4, -5.0, 0.0)])
    prm = AvoidanceParams()
    ang = np.linspace(-np.pi, np.pi, 4001)
    q = np.stack([0.9 * np.cos(ang), 0.9 * np.sin(ang), np.full_like(ang, -1.0)], axis=-1)
    slots = q + np.array([3.0, 0.0, 0.0])
    v = movf(q, slots, obs, prm)
    step = np.linalg.norm(np.diff(v, axis=0), axis=-1)
    # 4001 points on a 0.9 m circle, 1.4 mm apart: the command moves with them in small
    # steps everywhere, including head-on and across the watershed of the tie-break.
    assert step.max() < 0.01
    assert np.linalg.norm(v[0] - v[-1]) < 0.01


def test_field_is_continuous_at_the_slot():
    # Slot 0.6 m from a sphere's surface (inside d_safe); the vehicle crosses its slot along
    # the push direction, so the pull flips from opposing to aiding the push.
    obs = ObstacleSet([Sphere((0.0, 0.0, -1.0), 0.5)])
    slot = np.array([[1.1, 0.0, -1.0]])
    x = np.linspace(1.0, 1.2, 2001)
    q = np.stack([x, np.zeros_like(x), np.full_like(x, -1.0)], axis=-1)
    v = movf(q, np.repeat(slot, x.size, axis=0), obs)
    assert np.linalg.norm(np.diff(v, axis=0), axis=-1).max() < 0.01
    jumpy = movf(q, np.repeat(slot, x.size, axis=0), obs, AvoidanceParams(pull_ramp=0.0))
    assert np.linalg.norm(np.diff(jumpy, axis=0), axis=-1).max() > 0.05


def test_head_on_tie_break_turns_right_of_travel():
    obs = ObstacleSet([Sphere((0.0, 0.0, -1.0), 0.5)])
    north = movf([[-1.0, 0.0, -1.0]], [[0.5, 0.0, -1.0]], obs)[0]
    south = movf([[1.0, 0.0, -1.0]], [[-0.5, 0.0, -1.0]], obs)[0]
    east = movf([[0.0, -1.0, -1.0]], [[0.0, 0.5, -1.0]], obs)[0]
    assert north[1] > 0.1  # heading north -> deflect east
    assert south[1] < -0.1  # heading south -> deflect west
    assert east[0] < -0.1  # heading east -> deflect south
    # Without the tie-break the exactly head-on case has no sideways component at all.
    plain = movf([[-1.0, 0.0, -1.0]], [[0.5, 0.0, -1.0]], obs, AvoidanceParams(tie_break=0.0))
    assert abs(plain[0, 1]) < 1e-12


def test_tie_break_follows_an_existing_lean():
    obs = ObstacleSet([Sphere((0.0, 0.0, -1.0), 0.5)])
    # West of the centre line: the push already leans west, so keep going west ...
    v = movf([[-1.0, -0.15, -1.0]], [[0.5, -0.15, -1.0]], obs)[0]
    assert v[1] < -0.1
    # ... and by more than the plain projection would.
    plain = movf([[-1.0, -0.15, -1.0]], [[0.5, -0.15, -1.0]], obs, AvoidanceParams(tie_break=0))
    assert v[1] < plain[0, 1] - 0.02


def _fly(q0, slot_of_t, obs, prm, steps=600, dt=0.05, **kw):
    """Simple integration of the field alone; returns (positions over time (T, N, 3))."""
    q = np.array(q0, dtype=float)
    out = []
    for k in range(steps):
        q = q + dt * movf(q, slot_of_t(k * dt), obs, prm, **kw)
        out.append(q.copy())
    return np.array(out)


@pytest.mark.parametrize("offset", [0.0, 0.05, -0.2])
def test_vehicle_passes_a_pillar_without_entering_the_hard_radius(offset):
    obs = ObstacleSet([Cylinder((5.0, 0.0), 0.3, -5.0, 0.0)])
    prm = AvoidanceParams()
    start = np.array([[0.0, offset, -1.5]])
    traj = _fly(start, lambda t: start + np.array([min(0.5 * t, 10.0), 0.0, 0.0]), obs, prm)
    clearance = obs.clearance(traj[:, 0])
    assert clearance.min() > prm.hard_radius
    np.testing.assert_allclose(traj[-1, 0], [10.0, offset, -1.5], atol=0.05)


def test_without_tie_break_head_on_stalls_at_the_hard_radius():
    obs = ObstacleSet([Cylinder((5.0, 0.0), 0.3, -5.0, 0.0)])
    prm = AvoidanceParams(tie_break=0.0)
    start = np.array([[0.0, 0.0, -1.5]])
    traj = _fly(start, lambda t: start + np.array([min(0.5 * t, 10.0), 0.0, 0.0]), obs, prm)
    clearance = obs.clearance(traj[:, 0])
    assert traj[-1, 0, 0] < 5.0  # stuck in front of the pillar ...
    assert clearance.min() > prm.hard_radius - 0.01  # ... but never inside the hard radius


def test_inside_the_hard_radius_the_field_never_points_into_the_surface():
    obs = ObstacleSet([Sphere((0.0, 0.0, 0.0), 0.5)])
    prm = AvoidanceParams(k_a=5.0, hard_radius=0.3)
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    q = dirs * rng.uniform(0.55, 0.8, size=(200, 1))  # 0.05 .. 0.3 m from the surface
    slots = rng.uniform(-5, 5, size=(200, 3))  # pulls in all directions, some strongly inward
    v = movf(q, slots, obs, prm)
    assert np.all((v * dirs).sum(-1) >= -1e-9)


def test_vectorised_result_equals_one_vehicle_at_a_time():
    obs = ObstacleSet([Sphere((0.0, 0.0, -1.0), 0.4), Cylinder((2.0, 1.0), 0.3, -3.0, 0.0),
                       Box((-2.0, 1.0, -2.0), (-1.0, 2.0, 0.0))])
    rng = np.random.default_rng(7)
    q = rng.uniform([-3, -2, -2.5], [3, 3, -0.2], size=(40, 3))
    slots = q + rng.normal(scale=1.0, size=(40, 3))
    v = movf(q, slots, obs)
    single = np.array([movf(q[i : i + 1], slots[i : i + 1], obs)[0] for i in range(40)])
    np.testing.assert_allclose(v, single, atol=1e-12)


def test_neighbours_are_spheres_of_vehicle_radius():
    obs = [Cylinder((2.0, 1.0), 0.3, -3.0, 0.0)]
    rng = np.random.default_rng(11)
    q = rng.uniform([0, 0, -1.2], [4, 3, -0.8], size=(25, 3))
    slots = q + rng.normal(scale=0.8, size=(25, 3))
    radius = 0.15
    v = movf(q, slots, obs, neighbours=True, vehicle_radius=radius)
    # Brute force: each vehicle alone, with every other vehicle added as a sphere.
    brute = np.array(
        [
            movf(q[i : i + 1], slots[i : i + 1],
                 obs + [Sphere(tuple(q[j]), radius) for j in range(25) if j != i])[0]
            for i in range(25)
        ]
    )
    np.testing.assert_allclose(v, brute, atol=1e-10)
    assert not np.allclose(v, movf(q, slots, obs))  # the neighbours did matter


def test_two_vehicles_head_on_pass_on_opposite_sides():
    q = np.array([[-0.35, 0.0, -1.0], [0.35, 0.0, -1.0]])
    slots = np.array([[1.0, 0.0, -1.0], [-1.0, 0.0, -1.0]])
    v = movf(q, slots, ObstacleSet(), neighbours=True, vehicle_radius=0.15)
    assert v[0, 1] > 0.05 and v[1, 1] < -0.05
    np.testing.assert_allclose(v[0], -v[1], atol=1e-12)


def test_neighbour_field_scales_to_a_thousand_vehicles():
    side = np.arange(32) * 1.0
    gx, gy = np.meshgrid(side, side)
    q = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.0)], axis=-1)[:1000]
    q = q + np.random.default_rng(0).normal(scale=0.05, size=q.shape)
    v = movf(q, q + np.array([1.0, 0.0, 0.0]), ObstacleSet(), neighbours=True, vehicle_radius=0.15)
    assert v.shape == (1000, 3)
    assert np.all(np.isfinite(v))
    assert np.all(np.linalg.norm(v, axis=1) <= AvoidanceParams().v_m + 1e-9)


def test_influence_marks_vehicles_within_d_safe():
    obs = ObstacleSet([Sphere((0.0, 0.0, 0.0), 1.0)])
    q = np.array([[1.9, 0.0, 0.0], [2.1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(influence(q, obs, AvoidanceParams(d_safe=1.0)),
                                  [True, False, True])
    assert not influence(q, ObstacleSet()).any()


def test_slot_velocity_feed_forward_removes_the_lag_of_a_moving_slot():
    # On its slot and far from anything, the pull alone is zero; the feed-forward makes
    # the vehicle move with the slot instead of trailing it by |v| / k_a.
    q = np.array([[0.0, 0.0, -1.5], [3.0, 0.0, -1.5]])
    v = np.array([[0.3, 0.0, 0.0], [0.0, -0.2, 0.0]])
    params = AvoidanceParams()
    np.testing.assert_allclose(movf(q, q, [], params), 0.0)
    np.testing.assert_allclose(movf(q, q, [], params, slot_velocity=v), v)
    lagging = q - v / params.k_a  # where a pure pull settles behind the slot
    np.testing.assert_allclose(movf(lagging, q, [], params), v, atol=1e-12)


# --- the compiled path ------------------------------------------------------------------


_KERNEL_OBSTACLES = [Cylinder((3.0, 0.0), 0.3, -5.0, 0.0), Cylinder((5.0, 2.0), 0.25, -5.0, 0.0),
                     Sphere((2.0, 3.0, -2.0), 0.4), Box((6.0, -2.0, -3.0), (7.0, -1.0, 0.0))]


@pytest.mark.parametrize("params", [AvoidanceParams(), SOFT,
                                    AvoidanceParams(hard_ramp=0.0, pull_ramp=0.0)])
def test_compiled_movf_has_the_bits_of_the_numpy_path(monkeypatch, params):
    """avoid_kernels.movf_kernel computes the numpy path's operations in its order: the
    same bits, for vehicles inside, outside, on an axis, at a slot and far from all."""
    from commander import avoid_kernels

    if not avoid_kernels.ACCEL:
        pytest.skip("numba path switched off")
    rng = np.random.default_rng(3)
    for trial in range(60):
        n = int(rng.integers(1, 25))
        q = np.column_stack([rng.uniform(0, 8, n), rng.uniform(-3, 4, n),
                             rng.uniform(-4, 0.5, n)])
        q[0] = [3.0, 0.0, -2.0] if trial % 5 == 0 else q[0]  # on a cylinder's axis
        slots = q + rng.normal(size=(n, 3)) * (rng.random((n, 1)) < 0.8)  # some on the slot
        obs = [None, ObstacleSet(_KERNEL_OBSTACLES), _KERNEL_OBSTACLES[:2]][trial % 3]
        sv = rng.normal(scale=0.3, size=(n, 3)) if trial % 2 else None
        fast = movf(q, slots, obs, params, slot_velocity=sv)
        monkeypatch.setattr(avoid_kernels, "ACCEL", False)
        ref = movf(q, slots, obs, params, slot_velocity=sv)
        monkeypatch.setattr(avoid_kernels, "ACCEL", True)
        assert fast.tobytes() == ref.tobytes()


def test_compiled_movf_leaves_a_vehicle_on_a_surface_to_the_numpy_path():
    from commander import avoid_kernels

    if not avoid_kernels.ACCEL:
        pytest.skip("numba path switched off")
    obs = ObstacleSet([Sphere((0.0, 0.0, -2.0), 0.5)])
    q = np.array([[0.5, 0.0, -2.0], [3.0, 0.0, -2.0]])  # the first on the surface
    dist, near = obs.distance(q)
    out = np.empty((2, 3))
    prm, cub = _kernel_constants(AvoidanceParams())
    assert not avoid_kernels.movf_kernel(q, q + 1.0, np.zeros((0, 3)), np.asarray(dist),
                                         np.asarray(near), prm, cub, out)
    v = movf(q, q + 1.0, obs)
    assert np.all(np.isfinite(v))
