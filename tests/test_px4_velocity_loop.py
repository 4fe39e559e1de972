"""The emulator's 'px4' velocity loop (sitl.physics, velocity_loop = "px4"): PX4's
velocity PID against drag it does not cancel, as PX4 v1.15 SIH SITL flew.

The compiled kernel is held to the numpy reference bit for bit in tests/test_physics.py;
here the behaviour: the closed loop against its continuous-time solution, the slow
integrator after a step and after a stop, the limits, the anti-windup and the resets.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from commander.mission import MissionError, parse_mission
from sitl import physics as ph

DT = 0.05


def hovering(n: int = 1) -> ph.State:
    """Vehicles hovering at 5 m over flat ground at z = 0."""
    s = ph.initial_state(np.tile([0.0, 0.0, -5.0], (n, 1)))
    return replace(s, ground_z=np.zeros(n))


def velocity_command(v: np.ndarray, motors: bool = True) -> ph.Command:
    """Horizontal velocity setpoints v (N, 2), altitude held at 5 m."""
    n = v.shape[0]
    return ph.Command(vel_sp=np.column_stack([v, np.zeros(n)]),
                      pos_sp=np.column_stack([np.full((n, 2), np.nan), np.full(n, -5.0)]),
                      yaw_sp=np.full(n, np.nan), yaw_rate_sp=np.zeros(n),
                      motors_on=np.full(n, motors))


def fly(state: ph.State, vx: float, seconds: float, params: ph.PhysicsParams
        ) -> tuple[ph.State, np.ndarray]:
    """Fly a north velocity setpoint vx for ``seconds``; the north speed after each step."""
    rng = np.random.default_rng(0)
    cmd = velocity_command(np.array([[vx, 0.0]]))
    out = []
    for _ in range(round(seconds / DT)):
        state = ph.step(state, cmd, DT, params, rng)
        out.append(state.vel[0, 0])
    return state, np.array(out)


def continuous_step(t: np.ndarray, p: float, i: float, d: float, drag: float) -> np.ndarray:
    """Speed of the continuous loop a = (P e + I - drag v) / (1 + D), I' = Ki e after a
    unit step from rest, at times t."""
    m = np.array([[-(p + drag) / (1.0 + d), 1.0 / (1.0 + d)], [-i, 0.0]])
    g = np.array([p / (1.0 + d), i])
    big = np.zeros((3, 3))  # (v, I, u) with u held constant
    big[:2, :2], big[:2, 2] = m, g
    return np.array([(expm(big * tk) @ np.array([0.0, 0.0, 1.0]))[0] for tk in t])


PX4_SIH = ph.PhysicsParams(velocity_loop="px4", drag=1.0)


@pytest.mark.parametrize("drag", [0.35, 1.0])
def test_step_follows_the_continuous_pid_loop(drag):
    params = replace(PX4_SIH, drag=drag)
    _, v = fly(hovering(), 1.0, 10.0, params)
    t = DT * np.arange(1, v.size + 1)
    want = continuous_step(t, params.xy_vel_p_acc, params.xy_vel_i_acc, params.xy_vel_d_acc,
                           drag)
    assert np.max(np.abs(v - want)) < 0.02  # the 50 Hz substeps against the exact solution


def test_step_reaches_only_p_over_p_plus_drag_at_once_then_creeps():
    _, v = fly(hovering(), 1.0, 30.0, PX4_SIH)
    fast = PX4_SIH.xy_vel_p_acc / (PX4_SIH.xy_vel_p_acc + PX4_SIH.drag)  # 0.64
    assert abs(v[round(1.0 / DT) - 1] - fast) < 0.05
    assert v[round(5.0 / DT) - 1] < 0.9  # PX4 SIH: 0.87 after 2.7 s, 0.90 after 3.5 s
    assert v[-1] > 0.99  # the integrator closes the rest
    lag = ph.PhysicsParams(drag=1.0)
    _, v_lag = fly(hovering(), 1.0, 2.0, lag)
    assert v_lag[round(1.0 / DT) - 1] > 0.97  # the idealised lag is there within 1 s


def test_stop_leaves_the_vehicle_creeping_while_the_integrator_unwinds():
    cruising, _ = fly(hovering(), 1.0, 30.0, PX4_SIH)
    # In steady flight the integrator holds the drag the loop does not cancel.
    assert cruising.vel_int[0, 0] == pytest.approx(PX4_SIH.drag * cruising.vel[0, 0], abs=0.02)
    _, v = fly(cruising, 0.0, 40.0, PX4_SIH)
    assert v[round(2.0 / DT) - 1] > 0.15  # PX4 SIH: 0.14-0.18 m/s for seconds
    assert v[-1] < 0.02
    lag = ph.PhysicsParams(drag=1.0)
    cruising, _ = fly(hovering(), 1.0, 30.0, lag)
    _, v_lag = fly(cruising, 0.0, 2.0, lag)
    assert abs(v_lag[round(1.0 / DT) - 1]) < 0.03


def test_tilt_and_thrust_limits_and_the_anti_windup():
    params = replace(PX4_SIH, drag=0.35)
    s, rng = hovering(), np.random.default_rng(0)
    cmd = velocity_command(np.array([[100.0, 0.0]]))  # beyond MPC_XY_VEL_MAX
    speeds, thrust = [], []
    h = DT / np.ceil(DT / params.max_substep)  # physics.step's substep
    for _ in range(round(20.0 / DT)):
        s = ph.step(s, cmd, DT, params, rng)
        speeds.append(s.vel[0, 0])
        # Drag acts on top of the thrust, at the speed where the last substep began.
        thrust.append(s.acc[0] + params.drag * (s.vel[0] - s.acc[0] * h))
    a_hor, a_up, a_dn = params.px4_acc_limits()
    thrust = np.array(thrust)
    assert a_hor == pytest.approx(ph.GRAVITY)  # 45 deg
    assert np.max(np.hypot(thrust[:, 0], thrust[:, 1])) <= a_hor + 1e-6
    # Saturated for seconds, the integrator does not wind up: no overshoot of the limit.
    assert max(speeds) < params.xy_vel_max * 1.02
    assert abs(s.vel_int[0, 0]) < params.drag * params.xy_vel_max + 0.5
    # Vertically the thrust range bounds the climb and the sink.
    climb = ph.Command(vel_sp=np.array([[0.0, 0.0, -50.0]]), pos_sp=np.full((1, 3), np.nan),
                       yaw_sp=np.full(1, np.nan), yaw_rate_sp=np.zeros(1),
                       motors_on=np.array([True]))
    s2 = ph.step(hovering(), climb, 0.02, params, rng)
    assert s2.acc[0, 2] == pytest.approx(-a_up, abs=1e-9)
    assert a_up == pytest.approx(ph.GRAVITY) and a_dn == pytest.approx(0.76 * ph.GRAVITY)


def test_integrator_starts_afresh_on_the_ground_and_with_motors_off():
    s, _ = fly(hovering(2), 1.0, 10.0, PX4_SIH)
    assert np.all(s.vel_int[:, 0] > 0.5)
    rng = np.random.default_rng(0)
    off = replace(velocity_command(np.array([[1.0, 0.0], [1.0, 0.0]])),
                  motors_on=np.array([False, True]))
    s = ph.step(s, off, DT, PX4_SIH, rng)
    assert np.all(s.vel_int[0] == 0.0) and s.vel_int[1, 0] > 0.5
    landed = replace(ph.initial_state(np.zeros((1, 3))), vel_int=np.ones((1, 3)))
    down = ph.Command(vel_sp=np.array([[0.5, 0.0, 0.5]]), pos_sp=np.full((1, 3), np.nan),
                      yaw_sp=np.full(1, np.nan), yaw_rate_sp=np.zeros(1),
                      motors_on=np.array([True]))
    assert np.all(ph.step(landed, down, DT, PX4_SIH, rng).vel_int == 0.0)


def test_lag_is_the_default_and_bad_values_are_refused():
    assert ph.PhysicsParams().velocity_loop == "lag"
    with pytest.raises(ValueError, match="velocity_loop"):
        ph.PhysicsParams(velocity_loop="pid")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="thr_min"):
        ph.PhysicsParams(thr_min=0.6)


def small_mission(vehicle: dict) -> dict:
    return {
        "name": "t",
        "vehicles": {"count": 2, "radius": 0.15,
                     "layout": {"type": "explicit", "positions": [[0.0, 0.0], [0.0, 2.0]]}},
        "formations": [{"shape": "line", "spacing": 2.0}],
        "leader": {"waypoints": [[0.0, 0.0], [3.0, 0.0]], "speed": 0.5},
        "simulation": {"vehicle": vehicle},
    }


def test_mission_sets_the_vehicle_model():
    m = parse_mission(small_mission({"velocity_loop": "px4", "drag": 1.0,
                                     "xy_vel_i_acc": 0.5}))
    pp = m.physics_params()
    assert (pp.velocity_loop, pp.drag, pp.xy_vel_i_acc, pp.xy_vel_p_acc) == ("px4", 1.0, 0.5, 1.8)
    assert parse_mission(small_mission({})).physics_params().velocity_loop == "lag"


@pytest.mark.parametrize("vehicle, field", [
    ({"velocity_loop": "pid"}, "simulation.vehicle.velocity_loop"),
    ({"drag": -1.0}, "simulation.vehicle.drag"),
    ({"thr_min": 0.7}, "simulation.vehicle"),
    ({"gains": 1.0}, "simulation.vehicle.gains"),
])
def test_bad_vehicle_model_names_the_field(vehicle, field):
    with pytest.raises(MissionError) as info:
        parse_mission(small_mission(vehicle))
    assert any(field in p for p in info.value.problems), info.value.problems


def test_per_vehicle_gains_are_each_vehicles_own():
    # Two vehicles, one with PX4's defaults given per vehicle, one with a doubled P: the
    # first flies exactly as with the fleet's parameters, the second responds faster.
    s = hovering(2)
    cmd = velocity_command(np.array([[1.0, 0.0], [1.0, 0.0]]))
    p, i, d = PX4_SIH.px4_gains()
    gains = np.array([[p[0], i[0], d[0], p[2], i[2], d[2]]] * 2)
    gains[1, 0] *= 2.0
    a = b = s
    for _ in range(20):
        a = ph.step(a, cmd, DT, PX4_SIH, np.random.default_rng(0))
        b = ph.step(b, replace(cmd, loop_gains=gains), DT, PX4_SIH, np.random.default_rng(0))
    assert np.array_equal(a.vel[0], b.vel[0]) and np.array_equal(a.vel_int[0], b.vel_int[0])
    assert b.vel[1, 0] > a.vel[1, 0] + 0.05
