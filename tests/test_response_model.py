"""Tests of the station's model of the vehicles' velocity loop (commander/response.py) and
of its use by the prediction (commander/prediction.py) and the CBF (commander/cbf.py):
the first-order lag, bit for bit today's, and PX4's velocity PID with uncompensated drag."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_cbf import _dense

from commander.avoidance import sat
from commander.cbf import cbf_filter, lag_coefficients
from commander.controller import Controller, ControllerParams
from commander.obstacles import Cylinder, ObstacleSet, Sphere
from commander.prediction import Predictor
from commander.response import AxisLoop, ResponseModel, lag, lag_step, px4

S = np.array([0.05, 0.1, 0.3, 0.8, 2.0])


def pid_derivative(loop: AxisLoop, x: np.ndarray, u: float) -> np.ndarray:
    """(p', v', I') of PX4's velocity PID with drag, x = (p, v, I) (3, ...)."""
    _, v, i = x
    a = (loop.p_acc * (u - v) + i - loop.drag * v) / (1.0 + loop.d_acc)
    return np.array([v, a, loop.i_acc * (u - v)])


def rk4(loop: AxisLoop, x: np.ndarray, u: float, t: float, steps: int) -> np.ndarray:
    h = t / steps
    for _ in range(steps):
        k1 = pid_derivative(loop, x, u)
        k2 = pid_derivative(loop, x + 0.5 * h * k1, u)
        k3 = pid_derivative(loop, x + 0.5 * h * k2, u)
        k4 = pid_derivative(loop, x + h * k3, u)
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


LOOPS = [px4(drag=0.35).xy, px4(drag=0.35).z, px4(drag=1.0).xy, px4(drag=1.0).z,
         AxisLoop(1.0, 3.0, 0.5, 0.2)]  # the last one underdamped (complex poles)


@pytest.mark.parametrize("loop", LOOPS)
def test_pid_coefficients_and_step_match_a_fine_integration(loop):
    alpha, gamma, beta = loop.coefficients(S)
    rng = np.random.default_rng(3)
    for _ in range(3):
        p0, v0, i0, u = rng.uniform(-1.0, 1.0, 4)
        for k, s in enumerate(S):
            want = rk4(loop, np.array([p0, v0, i0]), u, float(s), 4000)
            got = loop.propagate(np.array(p0), np.array(v0), np.array(i0), np.array(u),
                                 np.array(s))
            np.testing.assert_allclose(got, want, atol=1e-9)
            affine = p0 + alpha[k] * v0 + gamma[k] * i0 + beta[k] * u
            assert affine == pytest.approx(want[0], abs=1e-9)


def test_underdamped_loop_has_complex_poles():
    assert abs(LOOPS[-1].poles()[0].imag) > 0.0
    for loop in LOOPS[:4]:
        assert all(z.imag == 0.0 and z.real < 0.0 for z in loop.poles())


def test_model_coefficients_per_axis_group_and_step_per_vehicle():
    model = px4(drag=0.6)
    alpha, gamma, beta = model.coefficients(S)
    for axis, loop in ((0, model.xy), (1, model.xy), (2, model.z)):
        want = loop.coefficients(S)
        for got, w in zip((alpha, gamma, beta), want, strict=True):
            np.testing.assert_array_equal(got[:, axis], w)
    assert not np.allclose(beta[:, 0], beta[:, 2])  # the z loop is faster
    rng = np.random.default_rng(0)
    p, v, i, u = (rng.normal(size=(4, 3)) for _ in range(4))
    h = np.array([0.0, 0.05, 0.3, 1.0])
    q, w, j = model.step(p, v, i, u, h)
    np.testing.assert_allclose([q[0], w[0], j[0]], [p[0], v[0], i[0]], atol=1e-15)
    for n in range(1, 4):
        for axis, loop in ((0, model.xy), (1, model.xy), (2, model.z)):
            want = rk4(loop, np.array([p[n, axis], v[n, axis], i[n, axis]]), u[n, axis],
                       float(h[n]), 2000)
            np.testing.assert_allclose([q[n, axis], w[n, axis], j[n, axis]], want, atol=1e-9)


def test_step_response_reaches_p_over_p_plus_d_then_creeps():
    """The consequences the station must know: ~P / (P + d) of a step quickly, the rest
    over seconds; after a stop from a cruise the integrator keeps the vehicle creeping."""
    loop = px4(drag=1.0).xy
    _, v1, _ = loop.propagate(np.array(0.0), np.array(0.0), np.array(0.0), np.array(1.0),
                              np.array(1.5))
    assert 0.55 < v1 < 0.8  # P / (P + d) = 0.64
    _, v10, _ = loop.propagate(np.array(0.0), np.array(0.0), np.array(0.0), np.array(1.0),
                               np.array(20.0))
    assert v10 > 0.95
    # From a cruise at 1 m/s (I = d), stop.
    _, v_stop, _ = loop.propagate(np.array(0.0), np.array(1.0), np.array(1.0), np.array(0.0),
                                  np.array(2.0))
    assert 0.15 < v_stop < 0.4


def test_lag_path_is_bit_for_bit_todays():
    for tau in (0.25, 0.1, 0.0):
        alpha, gamma, beta = lag(tau).coefficients(S)
        a, b = lag_coefficients(S, tau)
        for axis in range(3):
            assert alpha[:, axis].tobytes() == a.tobytes()
            assert beta[:, axis].tobytes() == b.tobytes()
        assert not gamma.any()
    rng = np.random.default_rng(1)
    p, v, u = (rng.normal(size=(5, 3)) for _ in range(3))
    h = rng.uniform(0.0, 0.3, 5)
    q, w, i = lag(0.25).step(p, v, np.zeros((5, 3)), u, h)
    q0, w0 = lag_step(p, v, u, h, 0.25)
    assert q.tobytes() == q0.tobytes() and w.tobytes() == w0.tobytes() and not i.any()
    # The filter given the lag as a model is the filter given tau.
    p, v, u_nom = _dense(16, 2, spacing=0.6)
    kw = {"lookahead": (0.05, 0.3), "min_separation": 0.5,
          "obstacles": [Sphere((1.0, 1.0, -2.0), 0.3)]}
    want, rep_want = cbf_filter(p, v, u_nom, tau=0.25, **kw)
    got, rep_got = cbf_filter(p, v, u_nom, model=lag(0.25), integrator=np.ones((16, 3)), **kw)
    assert rep_want.qp_solved
    assert got.tobytes() == want.tobytes()
    assert rep_got.min_predicted_gap == rep_want.min_predicted_gap
    assert rep_got.constraints == rep_want.constraints


def test_controller_params_choose_the_model():
    assert ControllerParams().response_model() == lag(0.25)
    cp = ControllerParams(vehicle_model="px4", vehicle_drag=1.0, xy_vel_p_acc=2.0)
    model = cp.response_model()
    assert model.kind == "px4" and model.xy == AxisLoop(2.0, 0.4, 0.2, 1.0)
    assert model.z == AxisLoop(4.0, 2.0, 0.0, 1.0)
    assert Controller(2, cp).model == model
    with pytest.raises(ValueError):
        ControllerParams(vehicle_model="px4", xy_vel_i_acc=0.0)
    with pytest.raises(ValueError):
        ResponseModel("pid")


def test_pruning_with_the_pid_model_and_integrators_gives_the_same_answer():
    """The reach, integrator term included, is an upper bound: pruning drops no row that
    matters."""
    p, v, u_nom = _dense(16, 4, spacing=0.6)
    rng = np.random.default_rng(5)
    integ = rng.normal(scale=0.6, size=(16, 3))
    obs = ObstacleSet([Sphere((1.0, 1.0, -3.0), 0.3), Cylinder((-0.6, 1.0), 0.2, -5.0, 0.0)])
    kw = {"model": px4(drag=1.0), "integrator": integ, "lookahead": (0.05, 0.3),
          "min_separation": 0.5, "obstacles": obs,
          "fixed": (np.array([[2.6, 0.0, -2.0]]), np.array([0.1])),
          "geofence": ((-1.0, -1.0, -3.0), (2.6, 2.6, -1.0)), "margin": np.full(16, 0.02)}
    u, rep = cbf_filter(p, v, u_nom, **kw)
    u_all, rep_all = cbf_filter(p, v, u_nom, prune=False, **kw)
    assert rep.qp_solved and rep_all.constraints > rep.constraints
    np.testing.assert_allclose(u, u_all, atol=1e-5)
    assert rep.infeasible == rep_all.infeasible
    assert rep.min_predicted_gap == pytest.approx(rep_all.min_predicted_gap, abs=1e-5)


def test_pid_rows_certify_the_gap_the_model_flies():
    """At the returned command the certified gap h(s) of a pair is the model's own
    prediction of n.(p_i(s) - p_j(s)) less the separation, integrator and per-axis
    command coefficients included."""
    model = px4(drag=1.0)
    p = np.array([[0.0, 0.0, -2.0], [0.62, 0.2, -2.25]])
    v = np.array([[0.6, 0.1, 0.2], [-0.6, 0.0, -0.1]])
    integ = np.array([[0.5, 0.1, 0.3], [-0.4, 0.0, -0.2]])
    u_nom = sat(np.array([[1.0, 0.2, 0.3], [-1.0, -0.1, -0.3]]), 1.0)
    s = (0.05, 0.3)
    u, rep = cbf_filter(p, v, u_nom, model=model, integrator=integ, lookahead=s,
                        min_separation=0.5, rate=5.0)
    assert rep.qp_solved and rep.infeasible == 0
    n = (p[0] - p[1]) / np.linalg.norm(p[0] - p[1])
    h0 = np.linalg.norm(p[0] - p[1]) - 0.5
    gaps = []
    for t in s:
        q, _, _ = model.step(p, v, integ, u, np.full(2, t))
        gap = float(n @ (q[0] - q[1])) - 0.5
        assert gap >= np.exp(-5.0 * t) * h0 - 1e-6
        gaps.append(gap)
    assert rep.min_predicted_gap == pytest.approx(min(gaps), abs=1e-9)


def fly_pid(truth: ResponseModel, x: tuple[np.ndarray, np.ndarray, np.ndarray],
            u: np.ndarray, t: float, h: float = 1e-3):
    """Explicit (semi-implicit Euler) flight of N vehicles under PX4's PID with drag,
    x = (p, v, I) each (N, 3); the closest pair distance seen along the way too."""
    p, v, i = (np.array(y, dtype=float) for y in x)
    loops = truth.loops()
    P = np.array([lp.p_acc for lp in loops])
    KI = np.array([lp.i_acc for lp in loops])
    DD = np.array([lp.d_acc for lp in loops])
    DRAG = np.array([lp.drag for lp in loops])
    closest = np.inf
    for _ in range(round(t / h)):
        a = (P * (u - v) + i - DRAG * v) / (1.0 + DD)
        i = i + h * KI * (u - v)
        v = v + h * a
        p = p + h * v
        if p.shape[0] == 2:
            closest = min(closest, float(np.linalg.norm(p[0] - p[1])))
    return (p, v, i), closest


def head_on(model: ResponseModel, drag: float, use_integrator: bool = True,
            ticks: int = 100) -> tuple[float, int]:
    """Two vehicles cruising head-on at 1 m/s (integrators holding the drag), 3 m apart,
    each commanded on at 1 m/s; the CBF of ``model`` filters every 0.05 s tick from the
    true state; the vehicles fly PX4's PID with ``drag``. -> (closest approach [m],
    ticks needing slack)."""
    truth = px4(drag=drag)
    v = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    x = (np.array([[0.0, 0.0, -2.0], [3.0, 0.0, -2.0]]), v, drag * v)
    closest, slack = np.inf, 0
    for _ in range(ticks):
        u, rep = cbf_filter(x[0], x[1], v, model=model, lookahead=(0.05, 0.3), rate=5.0,
                            min_separation=0.5, integrator=x[2] if use_integrator else None)
        slack += rep.infeasible > 0
        x, c = fly_pid(truth, x, u, 0.05)
        closest = min(closest, c)
    return closest, slack


def test_head_on_pair_flying_px4_is_kept_apart_by_the_pid_model_not_the_lag():
    lag_closest, _ = head_on(lag(0.25), drag=1.0)
    pid_closest, _ = head_on(px4(drag=1.0), drag=1.0)
    blind_closest, _ = head_on(px4(drag=1.0), drag=1.0, use_integrator=False)
    assert lag_closest < 0.47  # the lag's belief lets the pair into min_separation
    assert pid_closest > 0.499  # the vehicles' own model keeps it
    assert lag_closest < blind_closest < pid_closest  # the integrator's share


def synthetic_flight(drag: float, sigma_v: float, seconds: float, uplink: float = 0.1,
                     seed: int = 0) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """One vehicle flying PX4's PID with ``drag`` under a scripted command stream (cruise
    north, stop, climb east, stop), sampled at 20 Hz with velocity noise ``sigma_v``, each
    setpoint acting ``uplink`` after it was sent; a predictor of the same model is fed
    what a station sees. -> [(t, true integrator, estimate)] at each sample."""
    dt = 0.05
    rng = np.random.default_rng(seed)
    truth = px4(drag=drag)
    pred = Predictor(1, dt, 0.25, 0.0, sigma_v, model=truth)
    cruise = np.array([[1.0, 0.0, 0.0]])
    x = (np.zeros((1, 3)), cruise, drag * cruise)
    sent = [cruise] * round(uplink / dt)  # what was flying before the first tick
    est = []
    for k in range(round(seconds / dt)):
        t = k * dt
        z_v = x[1] + rng.normal(scale=sigma_v, size=(1, 3))
        pred.update(t, x[0], z_v, np.zeros(1), uplink=np.full(1, uplink))
        est.append((t, x[2][0].copy(), pred.integrator[0]))
        phase = int(t // 2.0) % 4
        u = np.array([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.8, -0.5],
                       [0.0, 0.0, 0.0]][phase]])
        pred.sent(t, u)
        sent.append(u)
        x, _ = fly_pid(truth, x, sent[k], dt)  # the one sent uplink ago acts now
    return est


def test_integrator_estimate_converges_on_a_noisy_pid_vehicle():
    """The vehicle starts from a cruise whose integrator (d v = 1 m/s^2) the station does
    not know; the estimate converges within a few INTEGRATOR_TIME and then tracks the
    integrator through the command changes."""
    est = synthetic_flight(drag=1.0, sigma_v=0.05, seconds=24.0)
    t = np.array([e[0] for e in est])
    err = np.array([np.abs(e[1] - e[2]).max() for e in est])
    assert err[0] > 0.9  # started at 0
    late = t > 10.0
    assert err[late].max() < 0.15
    assert np.sqrt(np.mean(err[late] ** 2)) < 0.06


def test_predictor_with_the_pid_model_forecasts_the_pid_vehicle():
    """Noise-free: once the integrator estimate has converged, the prediction to the
    effect instant (uplink ahead) matches the vehicle's true state there, where the lag's
    prediction is centimetres off."""
    dt, uplink, drag = 0.05, 0.1, 1.0
    truth = px4(drag=drag)
    preds = {"px4": Predictor(1, dt, 0.25, 0.0, 0.0, model=truth),
             "lag": Predictor(1, dt, 0.25, 0.0, 0.0)}
    x = (np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))
    sent = [np.zeros((1, 3))] * 2
    errors: dict[str, list[float]] = {"px4": [], "lag": []}
    pending = {}
    for k in range(400):
        t = k * dt
        for name, pr in preds.items():
            pr.update(t, x[0], x[1], np.zeros(1), uplink=np.full(1, uplink))
            pending[(name, k)] = pr.predict_state(t, np.full(1, uplink))[0]
        if k >= 2:  # the forecast made 2 ticks ago was for now
            for name in preds:
                errors[name].append(float(np.abs(pending.pop((name, k - 2)) - x[0]).max()))
        phase = int(t // 2.5) % 4
        u = np.array([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, -0.8, 0.5],
                       [0.0, 0.0, 0.0]][phase]])
        for pr in preds.values():
            pr.sent(t, u)
        sent.append(u)
        x, _ = fly_pid(truth, x, sent[k], dt, h=1e-4)
    late_pid = max(errors["px4"][200:])
    late_lag = max(errors["lag"][200:])
    assert late_pid < 2e-3
    assert late_lag > 5 * late_pid


def test_integrator_estimate_is_zero_for_inactive_vehicles_and_the_lag():
    pred = Predictor(2, 0.05, 0.25, 0.0, 0.0, model=px4())
    pred.update(0.0, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2))
    pred.sent(0.0, np.ones((2, 3)))
    pred.update(0.05, np.zeros((2, 3)), np.full((2, 3), 0.1), np.zeros(2),
                active=np.array([True, False]), uplink=np.zeros(2))
    assert np.abs(pred.integrator[0]).max() > 0.0
    assert not pred.integrator[1].any()
    lagp = Predictor(1, 0.05, 0.25, 0.0, 0.0)
    lagp.update(0.0, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1))
    lagp.sent(0.0, np.ones((1, 3)))
    lagp.update(0.05, np.zeros((1, 3)), np.full((1, 3), 0.1), np.zeros(1))
    assert not lagp.integrator.any()


def test_a_mission_picks_the_pid_model_and_the_tick_flies_it(tmp_path, monkeypatch):
    """``controller: {vehicle_model: px4, vehicle_drag: 1.0}`` parses; the tick's
    predictor and filter use the PID model and the filter is given the integrators."""
    from conftest import edited_mission

    from commander.mission import load_mission
    from commander.sim import simulate

    path = edited_mission(Path(__file__).parent / "missions" / "quick_3.yaml",
                          tmp_path / "px4.yaml",
                          [("  rate: 20.0", "  rate: 20.0\n  vehicle_model: px4\n"
                                            "  vehicle_drag: 1.0"),
                           ("time_limit: 40.0", "time_limit: 3.0")])
    mission = load_mission(path)
    cp = mission.controller_params()
    assert cp.vehicle_model == "px4" and cp.response_model() == px4(drag=1.0)
    import commander.controller as controller_module

    seen = []

    def spy(*args, **kw):
        seen.append((kw["model"], kw["integrator"]))
        return cbf_filter(*args, **kw)

    monkeypatch.setattr(controller_module, "cbf_filter", spy)
    run = simulate(mission)
    assert run.metrics["collisions"] == 0
    assert seen and all(m == px4(drag=1.0) for m, _ in seen)
    integ = np.array([i for _, i in seen[-10:]])
    assert np.isfinite(integ).all() and np.abs(integ).max() > 0.0


def test_emulated_px4_vehicles_keep_min_separation_with_the_pid_model_not_the_lag():
    """demo_5 on the emulator's PX4 velocity PID with SIH's drag (1 /s): the station's
    PID model keeps every pair at min_separation (0.5 m); its lag model, which believes
    the vehicles answer 2.4 times faster than they do, lets pairs inside it."""
    import yaml

    from commander.mission import parse_mission
    from commander.sim import simulate

    root = Path(__file__).parent.parent
    seen = {}
    for model in ("lag", "px4"):
        data = yaml.safe_load((root / "missions" / "demo_5.yaml").read_text())
        data.setdefault("controller", {}).update({"vehicle_model": model, "vehicle_drag": 1.0})
        data.setdefault("simulation", {}).setdefault("vehicle", {}).update(
            {"velocity_loop": "px4", "drag": 1.0})
        run = simulate(parse_mission(data, f"demo_5 {model}"))
        assert run.metrics["collisions"] == 0 and run.metrics["completed"]
        seen[model] = run.metrics["min_separation_m"]
    assert seen["px4"] >= 0.5
    assert seen["lag"] < 0.5 < seen["px4"]
