"""Emulator physics: limits, ground contact, disturbances, noise and determinism."""

from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl import physics as ph

P = ph.PhysicsParams(pos_noise=0.0, vel_noise=0.0)


def flying(n: int, alt: float = 5.0) -> ph.State:
    s = ph.initial_state(np.zeros((n, 3)))
    return replace(s, pos=s.pos + np.array([0.0, 0.0, -alt]))


def vel_cmd(vel: np.ndarray, on: bool = True) -> ph.Command:
    n = vel.shape[0]
    return replace(ph.idle_command(n), vel_sp=vel, motors_on=np.full(n, on))


vec3 = st.lists(st.floats(-30, 30, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=40, deadline=None)
@given(st.lists(vec3, min_size=1, max_size=6), st.floats(0.005, 0.1))
def test_speed_and_acceleration_limits_hold(setpoints, dt):
    sp = np.array(setpoints)
    s = flying(len(sp), alt=50.0)
    rng = np.random.default_rng(0)
    prev = s.vel
    for _ in range(60):
        s = ph.step(s, vel_cmd(sp), dt, P, rng)
        horiz = np.linalg.norm(s.vel[:, :2], axis=1)
        assert np.all(horiz <= P.xy_vel_max + 1e-6)
        assert np.all(s.vel[:, 2] >= -P.z_vel_max_up - 1e-6)
        assert np.all(s.vel[:, 2] <= P.z_vel_max_dn + 1e-6)
        acc = (s.vel - prev) / dt
        assert np.all(np.linalg.norm(acc[:, :2], axis=1) <= P.acc_hor_max + 1e-6)
        assert np.all(acc[:, 2] <= P.acc_down_max + 1e-6)
        assert np.all(acc[:, 2] >= -P.acc_up_max - 1e-6)
        prev = s.vel


def test_velocity_setpoint_is_tracked():
    s = flying(2)
    rng = np.random.default_rng(0)
    sp = np.array([[1.0, -0.5, 0.0], [0.0, 2.0, -0.5]])
    for _ in range(200):
        s = ph.step(s, vel_cmd(sp), 0.02, P, rng)
    np.testing.assert_allclose(s.vel, sp, atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 10.0), st.floats(-3.0, 3.0), st.booleans())
def test_nothing_goes_below_ground(alt, vz_sp, motors):
    s = flying(3, alt=alt)
    rng = np.random.default_rng(1)
    sp = np.tile([0.3, 0.0, abs(vz_sp)], (3, 1))
    for _ in range(150):
        s = ph.step(s, vel_cmd(sp, on=motors), 0.02, P, rng)
        assert np.all(s.pos[:, 2] <= s.ground_z + 1e-12)


def test_unpowered_vehicle_falls_and_rests():
    s = flying(1, alt=3.0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = ph.step(s, vel_cmd(np.zeros((1, 3)), on=False), 0.02, P, rng)
    assert s.pos[0, 2] == 0.0
    assert bool(s.on_ground[0])
    np.testing.assert_allclose(s.vel, 0.0)


def test_position_hold_converges():
    s = flying(1, alt=2.0)
    rng = np.random.default_rng(0)
    cmd = replace(vel_cmd(np.zeros((1, 3))), pos_sp=np.array([[3.0, -2.0, -4.0]]))
    for _ in range(1000):
        s = ph.step(s, cmd, 0.02, P, rng)
    np.testing.assert_allclose(s.pos, [[3.0, -2.0, -4.0]], atol=1e-2)


def test_per_vehicle_speed_limits():
    s = flying(2)
    rng = np.random.default_rng(0)
    cmd = replace(vel_cmd(np.array([[5.0, 0, 0], [5.0, 0, 0]])),
                  vel_limits=np.array([[1.0, 3.0, 1.5], [12.0, 3.0, 1.5]]))
    for _ in range(300):
        s = ph.step(s, cmd, 0.02, P, rng)
    np.testing.assert_allclose(s.vel[:, 0], [1.0, 5.0], atol=1e-3)


def test_downwash_pushes_only_the_vehicle_below():
    params = replace(P, downwash_radius=0.5, downwash_depth=2.0, downwash_accel=3.0)
    pos = np.array([[0.0, 0.0, -3.0], [0.1, 0.0, -2.0], [2.0, 0.0, -2.0]])
    push = ph.downwash_accel(pos, np.ones(3, bool), params)
    assert push[0] == 0.0  # nothing above the top vehicle
    assert push[2] == 0.0  # outside the cylinder
    np.testing.assert_allclose(push[1], 3.0 * (1 - 1.0 / 2.0))
    # An unpowered vehicle above makes no downwash.
    assert ph.downwash_accel(pos, np.array([False, True, True]), params)[1] == 0.0
    # And in flight, the lower vehicle sags below its hold height.
    s = replace(flying(2), pos=pos[:2].copy())
    cmd = replace(vel_cmd(np.zeros((2, 3))), pos_sp=pos[:2].copy())
    rng = np.random.default_rng(0)
    for _ in range(300):
        s = ph.step(s, cmd, 0.02, params, rng)
    assert abs(s.pos[0, 2] - pos[0, 2]) < 1e-3
    assert s.pos[1, 2] - pos[1, 2] > 0.1


def test_gusts_disturb_and_are_seeded():
    params = replace(P, gust_sigma=1.0)
    s0 = flying(4)
    cmd = replace(vel_cmd(np.zeros((4, 3))), pos_sp=s0.pos.copy())
    runs = []
    for seed in (7, 7, 8):
        s = s0
        rng = np.random.default_rng(seed)
        for _ in range(300):
            s = ph.step(s, cmd, 0.02, params, rng)
        runs.append(s.pos)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
    assert np.abs(runs[0] - s0.pos).max() > 0.01


def test_steady_wind_offsets_velocity():
    params = replace(P, wind_mean=(2.0, 0.0, 0.0))
    s = flying(1)
    rng = np.random.default_rng(0)
    for _ in range(300):
        s = ph.step(s, vel_cmd(np.zeros((1, 3))), 0.02, params, rng)
    # A proportional velocity loop leaves drag * wind * tau of error downwind.
    np.testing.assert_allclose(s.vel[0, 0], params.drag * 2.0 * params.vel_tau, rtol=0.05)


def test_measurement_noise_statistics():
    params = ph.PhysicsParams()  # sigma 0.05 m and 0.05 m/s, the paper's values
    s = flying(20000)
    rng = np.random.default_rng(3)
    pos, vel = ph.measure(s, params, rng)
    err_p, err_v = pos - s.pos, vel - s.vel
    np.testing.assert_allclose(err_p.std(axis=0), 0.05, rtol=0.03)
    np.testing.assert_allclose(err_v.std(axis=0), 0.05, rtol=0.03)
    np.testing.assert_allclose(err_p.mean(axis=0), 0.0, atol=2e-3)
    # The true state is left untouched for the metrics.
    assert np.all(s.pos[:, :2] == 0.0)


def test_step_is_deterministic_and_pure():
    s = flying(5)
    cmd = vel_cmd(np.ones((5, 3)))
    before = s.pos.copy()
    a = ph.step(s, cmd, 0.1, replace(P, gust_sigma=0.5), np.random.default_rng(11))
    b = ph.step(s, cmd, 0.1, replace(P, gust_sigma=0.5), np.random.default_rng(11))
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(s.pos, before)


def test_attitude_tilts_into_acceleration():
    s = replace(flying(1), acc=np.array([[2.0, 0.0, 0.0]]))
    roll, pitch = ph.attitude(s)
    assert pitch[0] < 0 and abs(roll[0]) < 1e-12  # nose down to accelerate north
