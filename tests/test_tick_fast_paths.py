"""The control tick's fused calls (commander.prediction.Predictor.plan) give the bits of
the calls they replace, compiled and by numpy."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import commander.prediction as prediction
from commander.prediction import Predictor
from commander.response import lag, px4


def _inputs(r: np.random.Generator, n: int, k: int, truth: np.ndarray):
    z_p = truth + r.normal(0.0, 0.05, (n, 3))
    z_p[r.random(n) < 0.05] += 3.0  # a jump: the estimate restarts
    z_v = r.normal(0.0, 0.5, (n, 3))
    z_v[r.random((n, 3)) < 0.1] = -0.0
    age = r.choice([0.0, 0.02, 0.07, 0.5, 1.5], n)
    active = (r.random(n) < 0.85) if k % 4 else (None if k % 8 else np.ones(n, bool))
    uplink = r.choice([np.full(n, 0.03), r.uniform(0.0, 0.4, n), np.zeros(n)])
    if k % 11 == 5:
        uplink = uplink.copy()
        uplink[0] = np.nan  # not finite: the separate calls
    extra = None if k % 3 else r.uniform(0.0, 0.3, n) * (r.random(n) < 0.7)
    return z_p, z_v, age, active, uplink, extra


@pytest.mark.parametrize("model", ["lag", "px4"])
@pytest.mark.parametrize("accel", [True, False])
def test_plan_is_update_predict_state_and_safety_margin(model, accel, monkeypatch):
    """Predictor.plan against update, predict_state and safety_margin in turn: the same
    (p, v, I, margin) and state bits, over first samples, stale samples, inactive
    vehicles, resets, a ring of setpoints that wraps, non-finite uplinks and an accuracy
    term."""
    monkeypatch.setattr(prediction, "ACCEL", accel)
    n, dt = 7, 0.05
    mk = (lambda: lag(0.25)) if model == "lag" else px4
    fused, ref = (Predictor(n, dt, 0.25, 0.05, 0.05, max_lead=0.3, model=mk())
                  for _ in range(2))
    r = np.random.default_rng(21)
    truth = r.normal(0.0, 2.0, (n, 3))
    for k in range(70):
        t = k * dt
        truth = truth + r.normal(0.0, 0.05, (n, 3))
        z_p, z_v, age, active, uplink, extra = _inputs(r, n, k, truth)
        radius, half = float(r.uniform(0.0, 0.3)), float(r.uniform(0.0, 0.5))
        got = fused.plan(t, z_p, z_v, age, active, uplink, radius, half, extra)
        ref.update(t, z_p, z_v, age, active, uplink)
        want = (*ref.predict_state(t, uplink),
                ref.safety_margin(t, uplink, radius, half, active, extra))
        for a, b in zip(got, want, strict=True):
            assert a.shape == b.shape and a.tobytes() == b.tobytes(), k
        for name in ("_p", "_v", "_t", "_i", "_uplink"):
            assert getattr(fused, name).tobytes() == getattr(ref, name).tobytes(), name
        assert fused.resets == ref.resets
        cmd = r.normal(0.0, 0.5, (n, 3))
        fused.sent(t, cmd)
        ref.sent(t, cmd)
    assert fused.resets > 0


def test_plan_runs_compiled_for_the_lag(monkeypatch):
    """With numba the lag's plan goes through the fused kernel once setpoints exist."""
    if not prediction.ACCEL:
        pytest.skip("numba not in use")
    calls = []
    real = prediction._plan_kernel
    monkeypatch.setattr(prediction, "_plan_kernel", lambda *a: calls.append(1) or real(*a))
    n = 4
    pred = Predictor(n, 0.05, 0.25, 0.05, 0.05)
    z = np.zeros((n, 3))
    pred.plan(0.0, z, z, np.zeros(n), None, np.full(n, 0.03), 0.15, 0.25)
    assert not calls  # no setpoint yet: the separate calls
    pred.sent(0.0, z)
    pred.plan(0.05, z, z, np.zeros(n), None, np.full(n, 0.03), 0.15, 0.25)
    assert len(calls) == 1
    # Arrays that crossed a pickle (their dtype another instance) take it as well.
    z, age, up, on = pickle.loads(pickle.dumps((z, np.zeros(n), np.full(n, 0.03),
                                                 np.ones(n, bool))))
    pred.plan(0.1, z, z, age, on, up, 0.15, 0.25)
    assert len(calls) == 2


def test_the_setpoint_ring_keeps_the_newest():
    """sent() keeps the newest _keep setpoints in order through the ring's moves."""
    pred = Predictor(2, 0.05, 0.25, 0.05, 0.05, max_lead=0.1)
    keep = pred._keep
    for k in range(5 * keep + 3):
        pred.sent(0.05 * k, np.full((2, 3), float(k)))
        times, _ = pred._schedule()
        m = min(k + 1, keep)
        assert times.tolist() == [0.05 * j for j in range(k + 1 - m, k + 1)]
        assert [pred._setpoint(j)[0, 0] for j in range(m)] == list(
            map(float, range(k + 1 - m, k + 1)))


def _report_fields(report) -> tuple:
    return (report.interventions, report.constraints, report.active_constraints,
            report.qp_solved, report.infeasible, report.min_predicted_gap,
            report.qp_vehicles, report.qp_rounds, report.status, report.budget_exhausted,
            report.changed.tobytes())


@pytest.mark.parametrize("accel", [True, False])
def test_the_controllers_fused_fast_step_is_the_general_one(accel, monkeypatch):
    """Controller.step through the fused blend and fast check (Controller._step_fast)
    against the general path (blend, then cbf_filter): the same commands, report and
    counters, over close and far vehicles, obstacles, a fence, margins, measured and
    absent velocities and inactive vehicles (the ticks that need a programme included)."""
    from commander import avoid_kernels
    from commander.controller import Controller, ControllerParams
    from commander.obstacles import Cylinder, ObstacleSet, Sphere

    monkeypatch.setattr(avoid_kernels, "ACCEL", accel)
    rng = np.random.default_rng(8)
    fence = ((-1.0, -1.0, -6.0), (9.0, 9.0, 0.0))
    obs = ObstacleSet([Sphere((2.0, 2.0, -2.0), 0.4), Cylinder((6.0, 3.0), 0.3, -5.0, 0.0)])
    kinds = {"fast": 0, "programme": 0}
    for trial in range(24):
        n = int(rng.integers(1, 14))
        prm = ControllerParams(geofence=fence if trial % 3 else None)
        fused, ref = Controller(n, prm), Controller(n, prm)
        ref._fast = False
        spread = 8.0 if trial % 2 else 2.0
        for k in range(8):
            p = rng.uniform(0.0, spread, (n, 3)) - np.array([0.0, 0.0, spread])
            vf = rng.uniform(-1.2, 1.2, (n, 3))
            vo = rng.uniform(-1.2, 1.2, (n, 3))
            vf[rng.random((n, 3)) < 0.2] = -0.0
            active = (rng.random(n) > 0.2) if k % 3 else None
            kw = {"velocities": None if k % 2 else rng.uniform(-1.0, 1.0, (n, 3)),
                  "margin": None if k % 4 == 1 else rng.uniform(0.0, 0.2, n),
                  "obstacles": obs if trial % 4 else None}
            a = fused.step(p, vf, vo, active, **kw)
            b = ref.step(p, vf, vo, active, **kw)
            assert a.tobytes() == b.tobytes()
            assert fused.v_prev.tobytes() == ref.v_prev.tobytes()
            assert _report_fields(fused.last_report) == _report_fields(ref.last_report)
            for name in ("interventions", "last_interventions", "geofence_clamps",
                         "last_geofence_clamps", "infeasible_ticks", "qp_solves",
                         "qp_budget_ticks"):
                assert getattr(fused, name) == getattr(ref, name), name
            kinds["programme" if ref.last_report.qp_solved else "fast"] += 1
    assert kinds["fast"] > 20 and kinds["programme"] > 5
