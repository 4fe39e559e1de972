"""Emulator physics: limits, ground contact, disturbances, noise and determinism."""

from dataclasses import replace

import numpy as np
import pytest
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


# -- compiled kernels (sitl.physics_kernel) against the numpy reference: the same bits --

needs_numba = pytest.mark.skipif(not ph._kernel.AVAILABLE, reason="numba not installed")


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal bit for bit (signed zeros included); any NaN matches any NaN."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return False
    na, nb = np.isnan(a), np.isnan(b)
    return bool(np.array_equal(na, nb)
                and np.array_equal(a[~na].view(np.int64), b[~nb].view(np.int64)))


def assert_same_states(a: ph.State, b: ph.State) -> None:
    for f in ("pos", "vel", "yaw", "acc", "ground_z", "gust", "vel_int"):
        assert same_bits(getattr(a, f), getattr(b, f)), f


def random_case(seed: int, n: int) -> tuple[ph.State, ph.Command, ph.PhysicsParams, float]:
    """A state and command with every feature on somewhere: NaN and infinite setpoints,
    per-vehicle limits (some zero), motors off, vehicles on the ground, stacked vehicles
    under each other's downwash, yaw around +-pi and far outside, signed zeros."""
    r = np.random.default_rng(seed)
    pos = r.uniform(-3.0, 3.0, (n, 3))
    pos[:, 2] = r.uniform(-4.0, 0.5, n)
    ground = r.choice([0.0, -0.0, 0.3], n)
    pos[:, 2] = np.minimum(pos[:, 2], ground)
    grounded = r.random(n) < 0.2
    pos[grounded, 2] = ground[grounded]
    stack = r.random(n) < 0.4  # under the vehicle before: in its downwash
    for j in np.flatnonzero(stack)[1:]:
        pos[j, :2] = pos[j - 1, :2] + r.normal(0.0, 0.1, 2)
        pos[j, 2] = min(pos[j - 1, 2] + r.uniform(0.05, 1.4), ground[j])
    vel = r.normal(0.0, 1.5, (n, 3))
    vel[grounded] = r.choice([0.0, -0.0, 0.01], (int(grounded.sum()), 3))
    yaw = np.concatenate([r.uniform(-np.pi, np.pi, n - n // 2),
                          r.choice([np.pi, -np.pi, 0.0, -0.0, 1e3, -37.0], n // 2)])
    vel_sp = r.normal(0.0, 4.0, (n, 3))
    vel_sp[r.random((n, 3)) < 0.2] = np.nan
    vel_sp[r.random((n, 3)) < 0.03] = np.inf
    vel_sp[r.random((n, 3)) < 0.05] = -0.0
    pos_sp = pos + r.normal(0.0, 3.0, (n, 3))
    pos_sp[r.random((n, 3)) < 0.5] = np.nan
    pos_sp[r.random((n, 3)) < 0.03] = -np.inf
    yaw_sp = r.uniform(-10.0, 10.0, n)
    yaw_sp[r.random(n) < 0.3] = np.nan
    yaw_sp[r.random(n) < 0.1] = yaw[r.random(n) < 0.1][:1].sum() + np.pi  # at the wrap
    limits = None
    if seed % 2:
        limits = np.abs(r.normal(2.0, 1.5, (n, 3)))
        limits[r.random((n, 3)) < 0.1] = 0.0
    cmd = ph.Command(vel_sp=vel_sp, pos_sp=pos_sp, yaw_sp=yaw_sp,
                     yaw_rate_sp=r.normal(0.0, 5.0, n), motors_on=r.random(n) < 0.8,
                     vel_limits=limits)
    gust = r.normal(0.0, 0.5, (n, 3)) if seed % 3 else np.zeros((0, 3))
    state = ph.State(pos=pos, vel=vel, yaw=yaw, acc=np.zeros((n, 3)), ground_z=ground,
                     gust=gust)
    params = ph.PhysicsParams(gust_sigma=[0.0, 0.7][seed % 5 > 1],
                              downwash_radius=[0.0, 0.3, 1.0][seed % 3],
                              wind_mean=(1.5, -0.5, 0.2), vel_tau=0.3)
    dt = float(r.choice([0.001, 0.0167, 0.02, 0.05, 0.13, 0.5]))
    return state, cmd, params, dt


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the reference on infinite setpoints
@pytest.mark.parametrize("n", [1, 2, 3, 7, 20, 47, 48, 150, 400])
def test_compiled_step_is_bit_identical_to_reference(n):
    for seed in range(12):
        s, cmd, params, dt = random_case(1000 * n + seed, n)
        ra, rb = np.random.default_rng(seed), np.random.default_rng(seed)
        a, b = s, s
        for _ in range(4):  # a few steps, each from the previous state
            a = ph.step(a, cmd, dt, params, ra, accel=False)
            assert ph._step_compiled(b, cmd, 1, 0.0, params, np.random.default_rng(0))
            b = ph.step(b, cmd, dt, params, rb, accel=True)
            assert_same_states(a, b)
        assert ra.random() == rb.random()  # the same random numbers were drawn


def px4_case(seed: int, n: int) -> tuple[ph.State, ph.Command, ph.PhysicsParams, float]:
    """:func:`random_case` flown by the 'px4' velocity loop, from a state with an
    acceleration and an integrator (some at the vertical integrator's clamp, some empty)."""
    s, cmd, params, dt = random_case(seed, n)
    r = np.random.default_rng(seed + 7)
    acc = r.normal(0.0, 3.0, (n, 3))
    vel_int = r.normal(0.0, 2.0, (n, 3)) if seed % 4 else np.zeros((0, 3))
    if vel_int.size:
        vel_int[r.random(n) < 0.2, 2] = r.choice([12.0, -12.0])
    s = replace(s, acc=acc, vel_int=vel_int)
    if seed % 3 == 1:  # per-vehicle gains (each vehicle's MPC_*_VEL_*_ACC)
        gains = np.abs(r.normal([1.8, 0.4, 0.2, 4.0, 2.0, 0.0], 0.5, (n, 6))) + 0.01
        cmd = replace(cmd, loop_gains=gains)
    params = replace(params, velocity_loop="px4", drag=[0.35, 1.0][seed % 2],
                     xy_vel_d_acc=[0.2, 0.0][seed % 3 == 0], z_vel_d_acc=[0.0, 0.1][seed % 2],
                     tilt_max=[np.deg2rad(45.0), 0.3][seed % 5 == 0])
    return s, cmd, params, dt


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the reference on infinite setpoints
@pytest.mark.parametrize("n", [1, 2, 7, 20, 48, 150])
def test_compiled_px4_loop_is_bit_identical_to_reference(n):
    for seed in range(12):
        s, cmd, params, dt = px4_case(1000 * n + seed, n)
        ra, rb = np.random.default_rng(seed), np.random.default_rng(seed)
        a, b = s, s
        for _ in range(4):
            a = ph.step(a, cmd, dt, params, ra, accel=False)
            assert ph._step_compiled(b, cmd, 1, 0.0, params, np.random.default_rng(0))
            b = ph.step(b, cmd, dt, params, rb, accel=True)
            assert_same_states(a, b)
            assert a.vel_int.shape == (n, 3)
        assert ra.random() == rb.random()


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the reference on infinite setpoints
def test_lag_loop_leaves_the_integrator_alone():
    s, cmd, params, dt = random_case(3, 10)
    out = ph.step(s, cmd, dt, params, np.random.default_rng(0), accel=True)
    assert out.vel_int is s.vel_int and out.vel_int.shape == (0, 3)
    ref = ph.step(s, cmd, dt, params, np.random.default_rng(0), accel=False)
    assert ref.vel_int is s.vel_int


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_compiled_step_takes_strided_inputs_and_falls_back_on_other_dtypes():
    s, cmd, params, dt = random_case(5, 30)
    wide = np.zeros((30, 6))
    wide[:, ::2] = cmd.vel_sp
    strided = replace(cmd, vel_sp=wide[:, ::2])
    a = ph.step(s, cmd, dt, params, np.random.default_rng(0), accel=False)
    assert ph._step_compiled(s, strided, 1, dt, params, np.random.default_rng(0))
    assert_same_states(a, ph.step(s, strided, dt, params, np.random.default_rng(0), accel=True))
    f32 = replace(cmd, vel_sp=cmd.vel_sp.astype(np.float32))
    assert ph._step_compiled(s, f32, 1, dt, params, np.random.default_rng(0)) is None
    assert_same_states(ph.step(s, f32, dt, params, np.random.default_rng(0), accel=False),
                       ph.step(s, f32, dt, params, np.random.default_rng(0), accel=True))


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_compiled_step_checks_again_what_it_has_not_checked():
    # A state it returned and a command it took are not checked again; any other state or
    # command is, even right after a checked one, and the chain of steps keeps the
    # reference's bits.
    s, cmd, params, dt = random_case(7, 12)
    ref = got = s
    for _ in range(4):
        ref = ph.step(ref, cmd, dt, params, np.random.default_rng(1), accel=False)
        got = ph.step(got, cmd, dt, params, np.random.default_rng(1), accel=True)
        assert_same_states(ref, got)
    assert isinstance(got, ph.State) and ph._CHECKED[0][0] is got
    assert ph._CHECKED[1][0] is cmd
    f32_state = replace(got, vel=got.vel.astype(np.float32))
    assert ph._step_compiled(f32_state, cmd, 1, dt, params, np.random.default_rng(0)) is None
    f32_cmd = replace(cmd, pos_sp=cmd.pos_sp.astype(np.float32))
    assert ph._step_compiled(got, f32_cmd, 1, dt, params, np.random.default_rng(0)) is None
    short = ph.Command(vel_sp=cmd.vel_sp[:5], pos_sp=cmd.pos_sp[:5], yaw_sp=cmd.yaw_sp[:5],
                       yaw_rate_sp=cmd.yaw_rate_sp[:5], motors_on=cmd.motors_on[:5])
    assert ph._step_compiled(got, short, 1, dt, params, np.random.default_rng(0)) is None
    assert ph._step_compiled(got, cmd, 1, dt, params, np.random.default_rng(0)) is not None


@needs_numba
def test_compiled_step_keeps_the_gust_array_without_gusts():
    s, cmd, params, dt = random_case(1, 10)  # gusts off, a (10, 3) gust state
    assert params.gust_sigma == 0.0 and s.gust.shape == (10, 3)
    assert ph.step(s, cmd, dt, params, np.random.default_rng(0), accel=True).gust is s.gust


def test_ground_contact_keeps_numpys_signed_zeros():
    s = ph.initial_state(np.array([[0.0, 0.0, -0.0], [1.0, 0.0, 0.0]]))
    s = replace(s, ground_z=np.array([0.0, -0.0]), vel=np.array([[0, 0, -0.0], [0, 0, 0.0]]))
    cmd = vel_cmd(np.zeros((2, 3)), on=False)
    a = ph.step(s, cmd, 0.02, P, np.random.default_rng(0), accel=False)
    if ph._kernel.AVAILABLE:
        assert ph._step_compiled(s, cmd, 1, 0.02, P, np.random.default_rng(0))
        assert_same_states(a, ph.step(s, cmd, 0.02, P, np.random.default_rng(0), accel=True))


def stacked_columns(n: int, seed: int, spacing: float = 1.0) -> np.ndarray:
    """``n`` vehicles in columns of up to 5 under each other (within the downwash
    depth), the columns on a grid ``spacing`` apart, jittered."""
    r = np.random.default_rng(seed)
    cols = int(np.ceil(n / 5))
    side = int(np.ceil(np.sqrt(cols)))
    c = np.arange(n) // 5
    pos = np.stack([c // side * spacing, c % side * spacing, -np.arange(n) % 5 * 0.3 - 1.0], 1)
    return pos + r.normal(0.0, 0.08, (n, 3))


@needs_numba
@pytest.mark.parametrize("n", [2, 5, 47, 48, 60, 500, 1200])
@pytest.mark.parametrize("spacing", [0.5, 1.0, 40.0])
def test_downwash_kernel_is_bit_identical_to_reference(n, spacing):
    params = replace(P, downwash_radius=0.3, downwash_depth=1.5, downwash_accel=2.0)
    r = np.random.default_rng(n)
    pos = stacked_columns(n, n, spacing)
    active = r.random(n) < 0.9
    ref = ph._downwash_reference(pos, active, params)
    assert same_bits(ref, ph._kernel.downwash(pos, active, 0.3, 1.5, 2.0))
    assert same_bits(ref, ph.downwash_accel(pos, active, params))
    if n >= 5:
        assert np.count_nonzero(ref) > 0


@needs_numba
def test_downwash_kernel_handles_odd_coordinates():
    params = replace(P, downwash_radius=0.4, downwash_depth=1.5, downwash_accel=2.0)
    for n, odd in [(60, np.nan), (60, np.inf), (60, 1e300), (60, -1e17), (20, np.nan)]:
        pos = stacked_columns(n, 3)
        pos[7, 0] = odd  # one vehicle at a NaN, infinite or huge coordinate
        pos[11, 2] = odd
        active = np.ones(n, bool)
        with np.errstate(invalid="ignore"):
            d = pos[None, :, :] - pos[:, None, :]
            inside = ((np.hypot(d[:, :, 0], d[:, :, 1]) < 0.4) & (d[:, :, 2] > 0.0)
                      & (d[:, :, 2] < 1.5))
            push = np.where(inside, 2.0 * (1.0 - d[:, :, 2] / 1.5), 0.0).sum(axis=0)
        assert same_bits(push, ph._kernel.downwash(pos, active, 0.4, 1.5, 2.0))
        with np.errstate(invalid="ignore"):
            assert same_bits(push, ph._downwash_reference(pos, active, params))


@needs_numba
def test_yaw_wrap_matches_numpys_complex_angle():
    """The reference wraps with np.angle(np.exp(1j * x)); the kernels return sin and cos
    of x + 0 for np.arctan2."""
    r = np.random.default_rng(0)
    x = np.concatenate([
        r.uniform(-10, 10, 20000), r.uniform(-1e6, 1e6, 5000), r.normal(0, 1e-8, 2000),
        10.0 ** r.uniform(-320, 300, 5000) * r.choice([-1, 1], 5000),
        np.pi + np.arange(-40, 40) * 4e-16, -np.pi + np.arange(-40, 40) * 4e-16,
        [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, 1e308, -1e308, 5e-324, -5e-324, np.inf, np.nan],
    ])
    with np.errstate(invalid="ignore"):
        ref = np.angle(np.exp(1j * x))
    zeros = np.zeros_like(x)
    sc = ph._kernel.yaw_error_arg(zeros, -x)  # nan_to_num(0) - (-x) = x
    assert same_bits(ref, np.arctan2(sc[0], sc[1]))
    for n in (1, 2, 3, 5, 8, 13, 20):  # numpy's vector loops have tails
        sc = ph._kernel.yaw_error_arg(zeros[:n], -x[:n])
        assert same_bits(ref[:n], np.arctan2(sc[0], sc[1]))


def test_empty_fleet():
    s = ph.initial_state(np.zeros((0, 3)))
    for accel in (False, True):
        out = ph.step(s, ph.idle_command(0), 0.05, replace(P, gust_sigma=1.0),
                      np.random.default_rng(0), accel=accel)
        assert out.pos.shape == (0, 3) and out.yaw.shape == (0,)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_reference_path_without_numba_flag():
    s, cmd, params, dt = random_case(4, 12)
    a = ph.step(s, cmd, dt, params, np.random.default_rng(1), accel=False)
    saved = ph.ACCEL
    try:
        ph.ACCEL = False
        b = ph.step(s, cmd, dt, params, np.random.default_rng(1))
    finally:
        ph.ACCEL = saved
    assert_same_states(a, b)


@needs_numba
def test_downwash_grid_sums_in_the_references_order():
    """Pushers in two grid cells, the later vehicles in the cell searched first: the
    kernel must still add them in vehicle order, as the reference's sum does."""
    params = replace(P, downwash_radius=0.3, downwash_depth=1.5, downwash_accel=2.0)
    n = 60  # above BRUTE_MAX: the grid
    found_order_sensitive = False
    for seed in range(20):
        r = np.random.default_rng(seed)
        pos = np.column_stack([r.uniform(2.0, 6.0, n), r.uniform(2.0, 6.0, n),
                               np.full(n, -1.0)])  # compact: cells of 2 * radius
        j = 0
        pos[j] = [0.6, 0.0, -1.0]  # on a cell boundary (cells are 0.6 m)
        early, late = [1, 2, 3], [50, 51, 52, 53]
        pos[early] = np.column_stack([r.uniform(0.61, 0.7, 3), r.uniform(-0.1, 0.1, 3),
                                      -1.0 - r.uniform(0.01, 1.4, 3)])
        pos[late] = np.column_stack([r.uniform(0.5, 0.59, 4), r.uniform(-0.1, 0.1, 4),
                                     -1.0 - r.uniform(0.01, 1.4, 4)])
        active = np.ones(n, bool)
        ref = ph._downwash_reference(pos, active, params)
        got = ph._kernel.downwash(pos, active, 0.3, 1.5, 2.0)
        assert same_bits(ref, got)
        pushes = 2.0 * (1.0 - (pos[j, 2] - pos[late + early, 2]) / 1.5)
        cell_order = 0.0
        for p in pushes:  # the order the cells are searched in
            cell_order += p
        found_order_sensitive |= cell_order != ref[j]
    assert found_order_sensitive  # the test can tell the orders apart


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the reference on infinite setpoints
@pytest.mark.parametrize("accel", [False, pytest.param(True, marks=needs_numba)])
def test_step_without_yaw_changes_only_the_yaw(accel):
    """step(yaw=False) leaves the heading where it was; everything else, and the random
    numbers drawn, are those of the full step."""
    for seed in range(6):
        s, cmd, params, dt = random_case(77 + seed, 20)
        ra, rb = np.random.default_rng(seed), np.random.default_rng(seed)
        a = ph.step(s, cmd, dt, params, ra, accel=accel)
        b = ph.step(s, cmd, dt, params, rb, accel=accel, yaw=False)
        assert same_bits(b.yaw, s.yaw)
        assert_same_states(replace(a, yaw=s.yaw), b)
        assert ra.random() == rb.random()
