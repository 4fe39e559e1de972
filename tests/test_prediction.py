"""Latency-aware prediction (commander.prediction): the lag model, the delay bridge and the
position filter, checked against the emulator physics and against statistics."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from commander.prediction import Predictor, kalman_gain, lag_step
from sitl import physics


def test_lag_step_is_the_exact_solution_of_the_first_order_lag():
    rng = np.random.default_rng(1)
    p, v, u = rng.normal(size=(3, 5, 3))
    h = rng.uniform(0.0, 0.6, 5)
    tau = 0.25
    pe, ve = lag_step(p, v, u, h, tau)
    # Fine explicit Euler of v' = (u - v)/tau, p' = v.
    k = 20000
    pp, vv = p.copy(), v.copy()
    for _ in range(k):
        dt = (h / k)[:, None]
        pp = pp + vv * dt
        vv = vv + (u - vv) / tau * dt
    assert np.allclose(pe, pp, atol=1e-4) and np.allclose(ve, vv, atol=1e-4)
    same, _ = lag_step(p, v, u, np.zeros(5), tau)
    assert np.array_equal(same, p)


def test_without_delay_or_noise_the_prediction_is_the_sample():
    pred = Predictor(3, 0.05, 0.25, 0.0, 0.0)
    pos = np.arange(9.0).reshape(3, 3)
    vel = np.ones((3, 3))
    pred.update(0.0, pos, vel, np.zeros(3))
    p, v = pred.predict(0.0, np.zeros(3))
    assert np.array_equal(p, pos) and np.array_equal(v, vel)


def _fly(delay_up: float, delay_down: float, ticks: int = 80):
    """One vehicle on the emulator physics (no noise, no acceleration limit reached) flown
    a varying setpoint over a delayed link; returns (predicted, true) at effect instants."""
    pp = replace(physics.PhysicsParams(), pos_noise=0.0, vel_noise=0.0, max_substep=0.001)
    rng = np.random.default_rng(0)
    dt = 0.05
    state = replace(physics.initial_state(np.array([[0.0, 0.0, -1.5]])),
                    ground_z=np.array([0.0]))
    pred = Predictor(1, dt, pp.vel_tau, 1e-9, 1e-9)
    history = []  # (t, pos, vel) of the true state every ms
    sent = []  # (t_effect, setpoint)
    t, h = 0.0, 0.001
    out = []
    setpoint = np.zeros((1, 3))
    for k in range(ticks):
        tk = k * dt
        # The newest sample: the true state delay_down ago.
        while t < tk - 1e-12:
            while sent and sent[0][0] <= t + 1e-12:
                setpoint = sent.pop(0)[1]
            cmd = physics.Command(vel_sp=setpoint, pos_sp=np.full((1, 3), np.nan),
                                  yaw_sp=np.zeros(1), yaw_rate_sp=np.zeros(1),
                                  motors_on=np.ones(1, dtype=bool))
            state = physics.step(state, cmd, h, pp, rng)
            t += h
            history.append((round(t, 6), state.pos.copy(), state.vel.copy()))
        times = np.array([s for s, _, _ in history]) if history else np.array([0.0])
        j = int(np.searchsorted(times, tk - delay_down - 1e-9))
        if history and tk - delay_down > 0:
            _, ps, vs = history[min(j, len(history) - 1)]
            pred.update(tk, ps, vs, np.array([tk - history[min(j, len(history) - 1)][0]]))
            out.append((tk, pred.predict(tk, np.array([delay_up]))[0]))
        u = np.array([[np.sin(0.7 * tk), 0.5 * np.cos(1.3 * tk), 0.0]])
        sent.append((tk + delay_up, u))
        pred.sent(tk, u)
    truth = {s: p for s, p, _ in history}
    errs = [np.linalg.norm(p - truth[round(tk + delay_up, 3)])
            for tk, p in out if round(tk + delay_up, 3) in truth and tk > 1.0]
    return np.array(errs)


@pytest.mark.parametrize("delay", [0.02, 0.1, 0.15])
def test_prediction_bridges_the_link_delay_on_the_emulator_physics(delay):
    errs = _fly(delay, delay)
    assert errs.size > 20
    # Where the newest sample is, without prediction, the vehicle moving at ~1 m/s is
    # 2 x delay x speed away; the prediction lands within millimetres of the true state.
    assert errs.max() < 5e-3, errs.max()


def test_the_filter_reduces_white_position_noise_to_the_steady_state_error():
    n, dt, sp, sv = 400, 0.05, 0.1, 0.05
    rng = np.random.default_rng(3)
    pred = Predictor(n, dt, 0.25, sp, sv)
    true_p = np.zeros((n, 3))
    vel = np.tile([0.5, -0.2, 0.0], (n, 1))
    errs = []
    for k in range(200):
        t = k * dt
        true_p = true_p + vel * (dt if k else 0.0)
        z_p = true_p + sp * rng.standard_normal((n, 3))
        z_v = vel + sv * rng.standard_normal((n, 3))
        est = pred.update(t, z_p, z_v, np.zeros(n))
        if k > 100:
            errs.append(est - true_p)
    err = np.std(np.array(errs))
    gain, sigma = kalman_gain(sp, sv, dt)
    assert 0.0 < gain < 0.1
    assert err == pytest.approx(sigma, rel=0.25)
    assert err < 0.3 * sp


def test_a_jump_restarts_the_estimate_and_an_old_sample_changes_nothing():
    pred = Predictor(2, 0.05, 0.25, 0.05, 0.05)
    pred.update(0.0, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2))
    jumped = np.array([[5.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    est = pred.update(0.05, jumped, np.zeros((2, 3)), np.zeros(2))
    assert np.array_equal(est[0], jumped[0]) and pred.resets == 1
    assert 0.0 < est[1, 0] < 0.01  # noise is only partly believed
    again = pred.update(0.10, np.full((2, 3), 9.0), np.zeros((2, 3)), np.full(2, 0.05))
    assert np.array_equal(again, est)  # the same sample instant: no update


def test_inactive_vehicles_keep_their_estimate():
    pred = Predictor(2, 0.05, 0.25, 0.05, 0.05)
    pred.update(0.0, np.ones((2, 3)), np.zeros((2, 3)), np.zeros(2))
    est = pred.update(0.05, np.full((2, 3), 1.1), np.zeros((2, 3)), np.zeros(2),
                      np.array([True, False]))
    assert np.array_equal(est[1], np.ones(3)) and pred.resets == 0


def test_uncertainty_grows_with_the_lead():
    pred = Predictor(2, 0.05, 0.25, 0.05, 0.05)
    m = pred.uncertainty(np.array([0.0, 0.3]))
    assert m[1] - m[0] == pytest.approx(2.0 * 0.05 * 0.3)
    assert kalman_gain(0.0, 0.05, 0.05) == (1.0, 0.0)


@pytest.mark.parametrize("model", ["lag", "px4"])
def test_compiled_filter_is_bit_identical_to_numpy(model, monkeypatch):
    """Predictor.update by the compiled filter and by numpy: the same estimates, bit for
    bit, through first samples, stale and missing samples, inactive vehicles and resets."""
    import commander.prediction as prediction
    from commander.response import lag, px4

    n, dt = 9, 0.05
    fast, ref = (Predictor(n, dt, 0.25, 0.05, 0.05,
                           model=lag(0.25) if model == "lag" else px4()) for _ in range(2))
    r = np.random.default_rng(5)
    truth = r.normal(0.0, 2.0, (n, 3))
    for k in range(60):
        t = k * dt
        truth = truth + r.normal(0.0, 0.05, (n, 3))
        z_p = truth + r.normal(0.0, 0.05, (n, 3))
        z_p[r.random(n) < 0.05] += 3.0  # a jump: the estimate restarts
        z_v = r.normal(0.0, 0.5, (n, 3))
        z_v[r.random((n, 3)) < 0.1] = -0.0
        age = r.choice([0.02, 0.02, 0.07, 0.5], n)  # some samples older than the estimate
        active = r.random(n) < 0.85 if k % 7 else None
        uplink = np.full(n, 0.03)
        cmd = r.normal(0.0, 0.5, (n, 3))
        for pred, accel in ((fast, True), (ref, False)):
            monkeypatch.setattr(prediction, "ACCEL", accel)
            pred.update(t, z_p, z_v, age, active, uplink)
            pred.predict_state(t, uplink)
            pred.sent(t, cmd)
        for name in ("_p", "_v", "_t", "_i"):
            a, b = getattr(fast, name), getattr(ref, name)
            assert np.array_equal(a, b, equal_nan=True), name
            assert np.array_equal(np.signbit(a), np.signbit(b)), name
        assert fast.resets == ref.resets
    assert fast.resets > 0


def test_compiled_lag_prediction_is_bit_identical_to_numpy(monkeypatch):
    """Predictor.predict_state of the lag by the compiled bridge and steps and by numpy:
    the same (p, v, I) bits, for vehicles never sampled (NaN estimate), an infinite
    estimate, samples older than every remembered setpoint (the bridge before the first)
    and newer ones, per-vehicle uplinks and several setpoints still acting."""
    import commander.prediction as prediction

    n, dt = 8, 0.05
    r = np.random.default_rng(12)
    cases = 0
    for trial in range(30):
        pred = Predictor(n, dt, 0.25, 0.05, 0.05, max_lead=0.3 if trial % 3 else 2.0)
        truth = r.normal(0.0, 2.0, (n, 3))
        ticks = int(r.integers(1, 30))
        for k in range(ticks):
            t = k * dt
            z_v = r.normal(0.0, 0.5, (n, 3))
            z_v[r.random((n, 3)) < 0.1] = -0.0
            age = r.choice([0.02, 0.07, 0.3, 1.5], n)
            active = r.random(n) < 0.8
            pred.update(t, truth + r.normal(0.0, 0.05, (n, 3)), z_v, age, active)
            pred.sent(t, r.normal(0.0, 0.5, (n, 3)))
        if trial % 5 == 0:
            pred._p[0] = np.inf  # a non-finite estimate: nan_to_num's bounds
        t = ticks * dt
        for uplink in (np.full(n, 0.03), r.uniform(0.0, 0.4, n), np.zeros(n)):
            out = {}
            for accel in (True, False):
                monkeypatch.setattr(prediction, "ACCEL", accel)
                out[accel] = pred.predict_state(t, uplink)
            for a, b in zip(out[True], out[False], strict=True):
                assert a.shape == b.shape and a.tobytes() == b.tobytes()
            cases += 1
    assert cases == 90
    # The path is taken: a Predictor with setpoints predicts through the kernels.
    monkeypatch.setattr(prediction, "ACCEL", True)
    calls = []
    real = prediction._bridge_kernel
    monkeypatch.setattr(prediction, "_bridge_kernel", lambda *a: calls.append(1) or real(*a))
    pred.predict_state(t, np.full(n, 0.03))
    assert calls


def test_compiled_safety_margin_is_bit_identical_to_numpy(monkeypatch):
    """Predictor.safety_margin compiled and by its numpy expression: the same bits, for
    vehicles never sampled, samples newer than the uplinked instant (lead 0), margins
    clipped at 0, NaN uplinks, inactive vehicles and an accuracy term added."""
    import commander.prediction as prediction

    n = 10
    r = np.random.default_rng(13)
    pred = Predictor(n, 0.05, 0.25, 0.05, 0.05)
    pred.update(1.0, r.normal(0.0, 1.0, (n, 3)), r.normal(0.0, 0.5, (n, 3)),
                r.choice([0.0, 0.02, 0.5, 2.0], n), r.random(n) < 0.8)
    assert np.isinf(pred._t).any() and np.isfinite(pred._t).any()
    seen = set()
    for _ in range(40):
        t = 1.0 + float(r.uniform(-0.5, 0.5))
        uplink = r.uniform(-0.3, 0.3, n)
        uplink[r.random(n) < 0.05] = np.nan
        radius, half = float(r.uniform(0.0, 0.3)), float(r.uniform(0.0, 0.5))
        extras = (None, r.uniform(0.0, 0.4, n) * (r.random(n) < 0.8))
        for active, extra in ((a, e) for a in (None, r.random(n) < 0.7) for e in extras):
            out = {}
            for accel in (True, False):
                monkeypatch.setattr(prediction, "ACCEL", accel)
                out[accel] = pred.safety_margin(t, uplink, radius, half, active, extra)
            assert out[True].tobytes() == out[False].tobytes()
            seen |= {"zero" if (out[False] == 0).any() else "", "positive"
                     if (out[False] > 0).any() else "", "nan" if np.isnan(out[False]).any()
                     else ""}
    assert {"zero", "positive", "nan"} <= seen
