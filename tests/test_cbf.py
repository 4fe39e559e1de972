"""Tests of the control-barrier-function safety filter (commander/cbf.py) and of its use by
the total controller."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from commander import cbf
from commander.avoidance import sat
from commander.cbf import cbf_filter, lag_coefficients
from commander.controller import (
    Controller,
    ControllerParams,
    geofence_clamp,
    separation_filter,
)
from commander.obstacles import Box, Cylinder, ObstacleSet, Sphere
from sitl import physics

TAU = 0.25
DT = 0.05
LOOK = (DT, 0.3)
D = 0.5
OCTAGON = np.array([[1.0, 0.0], [np.sqrt(0.5), np.sqrt(0.5)], [0.0, 1.0],
                    [-np.sqrt(0.5), np.sqrt(0.5)]])


def lag_step(p, v, u, dt, tau=TAU):
    """Exact step of the first-order lag under a constant command u over dt."""
    a, b = lag_coefficients(np.array([dt]), tau)
    return p + a[0] * v + b[0] * u, u + (v - u) * np.exp(-dt / tau)


def fly(p, v, nominal, steps, filt=True, substeps=5, **kw):
    """Closed loop of the filter and the exact lag model. nominal(k, p) -> u_nom (N, 3).

    Returns (p, v, smallest pair distance over the flight (also between ticks), reports).
    """
    opts = {"tau": TAU, "lookahead": LOOK, "min_separation": D, "v_max": 1.0, **kw}
    dmin, reports = np.inf, []
    iu = np.triu_indices(len(p), 1)
    for k in range(steps):
        u_nom = nominal(k, p)
        if filt:
            u, rep = cbf_filter(p, v, u_nom, **opts)
            reports.append(rep)
        else:
            u = u_nom
        for _ in range(substeps):  # look between the ticks too
            p, v = lag_step(p, v, u, DT / substeps)
            dist = np.linalg.norm(p[:, None] - p[None], axis=-1)[iu]
            dmin = min(dmin, float(dist.min())) if dist.size else dmin
    return p, v, dmin, reports


def within_limits(u, v_max=1.0, tol=1e-6):
    xy = np.abs(u[:, :2] @ OCTAGON.T).max() if len(u) else 0.0
    return xy <= v_max + tol and np.abs(u[:, 2]).max(initial=0.0) <= v_max + tol


# --- the lag model --------------------------------------------------------------------


def test_lag_coefficients_match_the_first_order_response():
    s = np.array([0.05, 0.3, 2.0])
    a, b = lag_coefficients(s, TAU)
    np.testing.assert_allclose(a + b, s)
    # Fine Euler integration of dv/dt = (u - v)/tau from v = 1 under u = 3.
    p, v, h = 0.0, 1.0, 1e-5
    for _ in range(int(0.3 / h)):
        p += h * v
        v += h * (3.0 - v) / TAU
    assert p == pytest.approx(a[1] * 1.0 + b[1] * 3.0, rel=1e-4)
    a0, b0 = lag_coefficients(s, 0.0)
    np.testing.assert_array_equal(a0, 0.0)
    np.testing.assert_array_equal(b0, s)


# --- pairs ----------------------------------------------------------------------------


def _head_on_nominal(speed):
    def nominal(k, p):
        return np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]])
    return nominal


def test_head_on_pair_at_full_speed_is_kept_apart_through_the_lag():
    p0 = np.array([[0.0, 0.0, -1.0], [4.0, 0.0, -1.0]])
    v0 = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    _, _, dmin, reps = fly(p0, v0, _head_on_nominal(1.0), 120)
    assert dmin >= D - 1e-6
    assert dmin < D + 0.05  # it does get there
    assert sum(r.interventions for r in reps) > 0
    assert not any(r.infeasible for r in reps)
    assert reps[-1].interventions == 2  # both still held apart, half each
    # Without the filter the same flight is a collision.
    _, _, bare, _ = fly(p0, v0, _head_on_nominal(1.0), 120, filt=False)
    assert bare < 0.1


def test_correction_of_a_symmetric_pair_is_equal_and_opposite():
    p = np.array([[0.0, 0.0, -1.0], [0.9, 0.0, -1.0]])
    v = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    u_nom = np.array([[1.0, 0.2, 0.0], [-1.0, -0.2, 0.0]])
    u, rep = cbf_filter(p, v, u_nom, tau=TAU, lookahead=LOOK, min_separation=D)
    assert rep.qp_solved and rep.interventions == 2 and rep.infeasible == 0
    np.testing.assert_allclose(u.sum(0), u_nom.sum(0), atol=1e-6)
    np.testing.assert_allclose(u[:, 1:], u_nom[:, 1:], atol=1e-6)  # only along the line
    assert rep.min_predicted_gap >= -1e-6


def test_the_controller_flies_through_the_emulator_physics():
    """The emulator's velocity loop is a lag with clipped acceleration: 1 m/s head-on."""
    def run(filt, min_sep):
        prm = ControllerParams(alpha=1.0, smoothing=0.5, v_max=1.0, min_separation=min_sep,
                               safety_filter=filt)
        ctl = Controller(2, prm)
        state = physics.initial_state(np.array([[0.0, 0.0, -2.0], [4.0, 0.02, -2.0]]))
        state = replace(state, ground_z=np.zeros(2))
        pp = physics.PhysicsParams(pos_noise=0.0, vel_noise=0.0)
        rng = np.random.default_rng(0)
        vf = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
        dmin = np.inf
        for _ in range(200):
            v = ctl.step(state.pos, vf, vf, velocities=state.vel)
            cmd = physics.Command(
                vel_sp=v, pos_sp=np.full((2, 3), np.nan), yaw_sp=np.full(2, np.nan),
                yaw_rate_sp=np.zeros(2), motors_on=np.ones(2, dtype=bool),
            )
            state = physics.step(state, cmd, prm.dt, pp, rng)
            dmin = min(dmin, float(np.linalg.norm(state.pos[0] - state.pos[1])))
        return dmin, ctl

    dmin, ctl = run("cbf", 0.5)
    assert dmin >= 0.5 - 0.01
    assert ctl.interventions > 0 and ctl.qp_solves > 0
    assert ctl.infeasible_ticks == 0
    assert ctl.last_report is not None
    bare, _ = run("cbf", 0.0)
    assert bare < 0.3


def test_dense_random_swarm_of_20_never_gets_closer_than_min_separation():
    rng = np.random.default_rng(7)
    lo, hi = np.array([0.0, 0.0, -2.5]), np.array([3.0, 3.0, -1.0])
    pts: list[np.ndarray] = []
    while len(pts) < 20:  # random start at least D apart
        c = rng.uniform(lo, hi)
        if all(np.linalg.norm(c - q) >= D + 0.05 for q in pts):
            pts.append(c)
    p0 = np.array(pts)
    goals = rng.uniform(lo, hi, (20, 3))

    def nominal(k, p):
        if k % 20 == 0:
            goals[:] = rng.uniform(lo, hi, (20, 3))
        return sat(2.0 * (goals - p) + rng.normal(scale=0.3, size=p.shape), 1.0)

    _, _, dmin, reps = fly(p0, np.zeros((20, 3)), nominal, 300)
    assert sum(r.qp_solved for r in reps) > 30  # the filter had real work to do
    infeasible = sum(r.infeasible > 0 for r in reps)
    assert infeasible == 0
    assert dmin >= D - 0.005  # tick instants exact; between ticks the bound of the doc


# --- obstacles, fixed vehicles, fence -------------------------------------------------


PILLAR = ObstacleSet([Cylinder((3.0, 0.0), 0.5, -5.0, 0.0)])
R_OBS = 0.25 + 0.05  # radius + obstacle_margin


def _towards(direction):
    def nominal(k, p):
        return np.tile(direction, (len(p), 1))
    return nominal


def test_a_vehicle_flying_at_a_pillar_stops_short():
    p0 = np.array([[0.0, 0.0, -1.0]])
    p, v = p0, np.zeros((1, 3))
    clear = np.inf
    for _ in range(150):
        u, rep = cbf_filter(p, v, np.array([[1.0, 0.0, 0.0]]), tau=TAU, lookahead=LOOK,
                            obstacles=PILLAR, radius=0.25, obstacle_margin=0.05)
        assert rep.infeasible == 0
        for _ in range(5):
            p, v = lag_step(p, v, u, DT / 5)
            clear = min(clear, float(PILLAR.clearance(p)[0]))
    assert clear >= R_OBS - 1e-3
    assert PILLAR.clearance(p)[0] < R_OBS + 0.02  # it stops right there
    assert np.linalg.norm(v) < 0.05


def test_a_vehicle_slides_around_a_pillar():
    p, v = np.array([[0.0, 0.0, -1.0]]), np.zeros((1, 3))
    clear = np.inf
    u_nom = np.array([[0.95, 0.3, 0.0]]) / np.linalg.norm([0.95, 0.3])
    for _ in range(300):
        u, _ = cbf_filter(p, v, u_nom, tau=TAU, lookahead=LOOK, obstacles=PILLAR,
                          radius=0.25, obstacle_margin=0.05)
        for _ in range(5):
            p, v = lag_step(p, v, u, DT / 5)
            clear = min(clear, float(PILLAR.clearance(p)[0]))
    assert clear >= R_OBS - 1e-3
    assert p[0, 0] > 4.0  # past the pillar


def test_obstacles_of_every_shape_and_a_vehicle_on_a_surface():
    obs = ObstacleSet([Sphere((2.0, 0.0, -1.0), 0.4), Box((1.0, 2.0, -3.0), (3.0, 3.0, 0.0))])
    p = np.array([[1.0, 0.0, -1.0], [2.0, 1.7, -1.0], [2.0, 0.4, -1.0]])  # last on the ball
    v = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    u_nom = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    u, rep = cbf_filter(p, v, u_nom, tau=TAU, lookahead=LOOK, obstacles=obs, radius=0.25,
                        obstacle_margin=0.05, min_separation=0.2)
    assert rep.qp_solved and np.all(np.isfinite(u))
    assert u[0, 0] < 1.0 and u[1, 1] < 1.0  # both braked
    assert u[2, 1] > 0.0  # the one on the surface is pushed out, along +east
    assert within_limits(u)
    listed, _ = cbf_filter(p, v, u_nom, tau=TAU, lookahead=LOOK, obstacles=list(obs.obstacles),
                           radius=0.25, obstacle_margin=0.05, min_separation=0.2)
    np.testing.assert_array_equal(listed, u)  # a plain list of shapes is accepted


def test_a_fixed_vehicle_is_kept_clear_of():
    centre, radius = np.array([[2.0, 0.05, -1.0]]), np.array([0.2])
    p, v = np.array([[0.0, 0.0, -1.0]]), np.array([[1.0, 0.0, 0.0]])
    dmin = np.inf
    for _ in range(100):
        u, rep = cbf_filter(p, v, np.array([[1.0, 0.0, 0.0]]), tau=TAU, lookahead=LOOK,
                            min_separation=D, fixed=(centre, radius))
        assert rep.infeasible == 0
        for _ in range(5):
            p, v = lag_step(p, v, u, DT / 5)
            dmin = min(dmin, float(np.linalg.norm(p[0] - centre[0])))
    assert dmin >= D + 0.2 - 1e-3


def test_the_geofence_holds_through_the_lag():
    fence = ((0.0, 0.0, -5.0), (10.0, 10.0, 0.0))
    p, v = np.array([[8.0, 5.0, -1.0]]), np.array([[1.0, 0.0, 0.0]])
    top = -np.inf
    for _ in range(100):
        u, _ = cbf_filter(p, v, np.array([[1.0, 0.0, 0.0]]), tau=TAU, lookahead=LOOK,
                          geofence=fence, margin=np.array([0.1]))
        for _ in range(5):
            p, v = lag_step(p, v, u, DT / 5)
            top = max(top, float(p[0, 0]))
    assert top <= 10.0 - 0.1 + 1e-3
    assert top > 9.85


# --- fast path, limits, infeasibility, pruning, inactive ------------------------------


def test_fast_path_returns_u_nom_exactly():
    rng = np.random.default_rng(3)
    p = np.stack(np.meshgrid(np.arange(4.0) * 3, np.arange(5.0) * 3, [-1.0]), -1).reshape(-1, 3)
    v = rng.uniform(-0.5, 0.5, p.shape)
    u_nom = sat(rng.uniform(-1, 1, p.shape), 1.0)
    far = ObstacleSet([Cylinder((30.0, 30.0), 0.5, -5.0, 0.0)])
    u, rep = cbf_filter(p, v, u_nom, tau=TAU, lookahead=LOOK, min_separation=D,
                        obstacles=far, fixed=(np.array([[50.0, 50.0, -1.0]]), [0.3]))
    np.testing.assert_array_equal(u, u_nom)
    assert u is not u_nom
    assert not rep.qp_solved and rep.interventions == 0 and rep.status != "solved"
    # Close, but flying apart: candidate constraints that all hold.
    p2 = np.array([[0.0, 0.0, -1.0], [0.6, 0.0, -1.0]])
    v2 = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    u2, rep2 = cbf_filter(p2, v2, v2, tau=TAU, lookahead=LOOK, min_separation=D)
    np.testing.assert_array_equal(u2, v2)
    assert rep2.constraints == 2 and not rep2.qp_solved and rep2.status == "fast path"


def _dense(n, seed, spacing=0.55):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side), [0.0]), -1).reshape(-1, 3)[:n]
    p = g * spacing + rng.normal(scale=0.02, size=(n, 3)) + np.array([0.0, 0.0, -2.0])
    u_nom = sat(rng.uniform(-1, 1, (n, 3)), 1.0)
    return p, 0.5 * u_nom, u_nom


def test_velocity_limits_hold_in_the_output():
    p, v, u_nom = _dense(20, 1)
    u, rep = cbf_filter(p, v, u_nom, tau=TAU, lookahead=LOOK, min_separation=D)
    assert rep.qp_solved and rep.interventions > 3
    assert within_limits(u)
    changed = np.abs(u - u_nom).max(axis=1) > 0
    assert changed.sum() == rep.interventions


def test_an_impossible_case_is_reported_not_raised():
    p = np.array([[0.0, 0.0, -1.0], [0.2, 0.0, -1.0]])  # overlapping (D = 0.5)
    v = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])  # and closing at v_max
    u, rep = cbf_filter(p, v, v, tau=TAU, lookahead=LOOK, min_separation=D)
    assert rep.infeasible > 0 and rep.qp_solved
    assert rep.min_predicted_gap < 0.0
    assert np.all(np.isfinite(u)) and within_limits(u)
    assert u[0, 0] < -0.9 and u[1, 0] > 0.9  # pushes apart as hard as allowed


def test_coincident_vehicles_are_separated_along_north():
    p = np.zeros((2, 3))
    u, rep = cbf_filter(p, np.zeros((2, 3)), np.zeros((2, 3)), tau=TAU, lookahead=LOOK)
    assert rep.infeasible > 0
    assert u[0, 0] > 0.5 and u[1, 0] < -0.5
    np.testing.assert_allclose(u[:, 1:], 0.0, atol=1e-6)


def test_pruning_gives_the_same_answer_as_checking_everything():
    p, v, u_nom = _dense(16, 4, spacing=0.6)
    obs = ObstacleSet([Sphere((1.0, 1.0, -3.0), 0.3), Cylinder((-0.6, 1.0), 0.2, -5.0, 0.0)])
    kw = {"tau": TAU, "lookahead": LOOK, "min_separation": D, "obstacles": obs,
          "fixed": (np.array([[2.6, 0.0, -2.0]]), np.array([0.1])),
          "geofence": ((-1.0, -1.0, -3.0), (2.6, 2.6, -1.0)), "margin": np.full(16, 0.02)}
    u, rep = cbf_filter(p, v, u_nom, **kw)
    u_all, rep_all = cbf_filter(p, v, u_nom, prune=False, **kw)
    assert rep.qp_solved and rep_all.qp_solved
    assert rep_all.constraints > rep.constraints
    np.testing.assert_allclose(u, u_all, atol=1e-5)
    assert rep.infeasible == rep_all.infeasible
    assert rep.min_predicted_gap == pytest.approx(rep_all.min_predicted_gap, abs=1e-5)


def test_inactive_vehicles_get_zero_and_are_not_obstacles():
    p = np.array([[0.0, 0.0, -1.0], [0.6, 0.0, -1.0], [1.2, 0.0, -1.0]])
    v = np.zeros((3, 3))
    u_nom = np.array([[1.0, 0.0, 0.0], [0.3, 0.3, 0.0], [-1.0, 0.0, 0.0]])
    active = np.array([True, False, True])
    u, _ = cbf_filter(p, v, u_nom, active=active, tau=TAU, lookahead=LOOK)
    np.testing.assert_array_equal(u[1], 0.0)
    u2, _ = cbf_filter(p[[0, 2]], v[[0, 2]], u_nom[[0, 2]], tau=TAU, lookahead=LOOK)
    np.testing.assert_allclose(u[[0, 2]], u2, atol=1e-7)


# --- the controller -------------------------------------------------------------------


def _reference_projection(prm, v_prev, p, vf, vo, on, fixed):
    """The controller's tick before the cbf filter existed, written out."""
    u = sat(prm.alpha * vf + (1.0 - prm.alpha) * vo, prm.v_max)
    v = prm.smoothing * u + (1.0 - prm.smoothing) * v_prev
    v[~on] = 0.0
    if prm.geofence is not None:
        v, _ = geofence_clamp(p, v, np.asarray(prm.geofence[0]), np.asarray(prm.geofence[1]),
                              prm.lookahead)
    v, affected = separation_filter(p, v, prm.min_separation, prm.lookahead, on,
                                    prm.filter_iterations, fixed)
    return v, int(affected.sum())


def test_projection_controller_is_bit_identical_to_the_separation_filter():
    prm = ControllerParams(alpha=0.6, smoothing=0.5, v_max=1.0, min_separation=0.5,
                           geofence=((-1.0, -1.0, -4.0), (4.0, 4.0, 0.0)),
                           safety_filter="projection")
    n = 12
    rng = np.random.default_rng(11)
    ctl = Controller(n, prm)
    p = rng.uniform(0.0, 2.0, (n, 3)) + np.array([0.0, 0.0, -2.0])
    v_prev = np.zeros((n, 3))
    total = 0
    for k in range(40):
        vf, vo = rng.uniform(-1, 1, (n, 3)), rng.uniform(-1, 1, (n, 3))
        on = rng.uniform(size=n) > 0.1
        fixed = (rng.uniform(0.0, 2.0, (2, 3)), np.array([0.1, 0.3])) if k % 2 else None
        expect, count = _reference_projection(prm, v_prev, p, vf, vo, on, fixed)
        got = ctl.step(p, vf, vo, on, fixed=fixed, velocities=np.ones((n, 3)),
                       margin=np.ones(n), obstacles=PILLAR)
        assert np.array_equal(got, expect)
        assert ctl.last_interventions == count and ctl.last_report is None
        total += count
        v_prev = expect
        p = p + prm.dt * got
    assert ctl.interventions == total > 0
    assert ctl.qp_solves == 0


def test_controller_cbf_counts_and_reports():
    prm = ControllerParams(alpha=1.0, smoothing=1.0, v_max=1.0, min_separation=D)
    assert prm.safety_filter == "cbf"
    ctl = Controller(3, prm)
    p = np.array([[0.0, 0.0, -1.0], [1.2, 0.0, -1.0], [10.0, 0.0, -1.0]])
    vf = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    v = ctl.step(p, vf, vf, velocities=vf, margin=np.array([0.05, 0.05, 0.0]))
    rep = ctl.last_report
    assert rep is not None and rep.qp_solved and rep.interventions == 2
    assert ctl.last_interventions == 2 and ctl.qp_solves == 1
    np.testing.assert_array_equal(v[2], vf[2])
    assert v[0, 0] < 1.0 and v[1, 0] > -1.0
    # A pair already inside the margin cannot be saved this tick: counted, not raised.
    ctl.step(np.array([[0.0, 0.0, -1.0], [0.3, 0.0, -1.0], [10.0, 0.0, -1.0]]), vf, vf,
             velocities=vf)
    assert ctl.infeasible_ticks == 1 and ctl.qp_solves == 2


def test_controller_passes_obstacles_to_the_cbf_filter():
    prm = ControllerParams(alpha=1.0, smoothing=1.0, v_max=1.0)
    ctl = Controller(1, prm)
    p = np.array([[2.0, 0.0, -1.0]])  # 0.5 m from the pillar's surface, flying at it
    vf = np.array([[1.0, 0.0, 0.0]])
    v = ctl.step(p, vf, vf, velocities=vf, obstacles=PILLAR)
    assert v[0, 0] < 1.0 and ctl.last_interventions == 1
    v = Controller(1, prm).step(p, vf, vf, velocities=vf)
    np.testing.assert_array_equal(v, vf)


def _rows_reach(u_nom, v_max=1.0):
    """The reach cbf_filter gives its row builders."""
    s = np.unique(np.asarray(LOOK))
    a, b = lag_coefficients(s, TAU)
    v_reach = max(cbf._SPEED_BOUND * v_max, float(np.linalg.norm(u_nom, axis=-1).max()))
    return cbf._Reach(a, b, np.exp(-5.0 * s), v_reach)


def _rows(r, keep=slice(None)):
    return [np.asarray(getattr(r, k))[keep] for k in ("i", "j", "n", "h0", "vn")]


def _assert_same_rows(got, want, order=False):
    """Rows bit for bit; ``order``: also in the same order (else sorted by vehicles)."""
    if not order:
        sg, sw = np.lexsort((got[1], got[0])), np.lexsort((want[1], want[0]))
        got, want = [x[sg] for x in got], [x[sw] for x in want]
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and g.tobytes() == w.tobytes()


def test_pruned_rows_are_the_full_rows_within_reach_bit_for_bit():
    # Obstacles near and far (so pruning removes whole obstacles), a vehicle inside a box,
    # one on a ball's surface (normal from the gradient), fixed points and the fence.
    rng = np.random.default_rng(11)
    n = 24
    p = rng.uniform([-1.0, -1.0, -2.5], [6.0, 6.0, -0.5], (n, 3))
    p[0] = (2.0, 0.4, -1.0)  # on the ball
    p[1] = (4.5, 4.5, -1.0)  # inside the box
    p[2] = (0.0, 2.55, -1.0)  # just outside the pillar
    p[3] = (3.4, 3.0, -1.5)  # near a fixed point
    v = rng.uniform(-0.5, 0.5, (n, 3))
    u_nom = sat(rng.uniform(-1.0, 1.0, (n, 3)), 1.0)
    margin = rng.uniform(0.0, 0.05, n)
    obs = ObstacleSet([Sphere((2.0, 0.0, -1.0), 0.4), Cylinder((0.0, 3.0), 0.3, -3.0, 0.0),
                       Box((4.0, 4.0, -3.0), (5.0, 5.0, 0.0)),
                       Cylinder((40.0, 40.0), 0.5, -3.0, 0.0), Sphere((-30.0, 0.0, -1.0), 1.0)])
    fixed = (np.array([[3.0, 3.0, -1.5], [30.0, 0.0, -1.0]]), np.array([0.2, 0.1]))
    fence = ((-1.5, -1.5, -3.0), (6.5, 6.5, -0.2))
    idx = np.flatnonzero(np.arange(n) != 5)  # one inactive
    reach = _rows_reach(u_nom[idx])
    speed = np.linalg.norm(v, axis=-1)

    def half_space(builder, *args):
        full = builder(p, v, idx, margin, *args, reach, False)
        keep = full.h0 <= reach(speed[full.i], 1)
        return builder(p, v, idx, margin, *args, reach, True), full, keep

    pruned, full, keep = half_space(cbf._obstacle_rows, obs, 0.3)
    assert 0 < pruned.i.size < full.i.size and full.i.size == idx.size * len(obs)
    assert {0, 1, 2} <= set(pruned.i.tolist())
    _assert_same_rows(_rows(pruned), _rows(full, keep), order=True)
    pruned, full, keep = half_space(cbf._fence_rows, fence)
    assert 0 < pruned.i.size < full.i.size
    _assert_same_rows(_rows(pruned), _rows(full, keep), order=True)
    pruned, full, keep = half_space(cbf._fixed_rows, fixed, D)
    assert 0 < pruned.i.size < full.i.size
    _assert_same_rows(_rows(pruned), _rows(full, keep))
    pruned = cbf._pair_rows(p, v, idx, margin, D, reach, True)
    full = cbf._pair_rows(p, v, idx, margin, D, reach, False)
    keep = full.h0 <= reach(np.linalg.norm(v[full.i] - v[full.j], axis=-1), 2)
    assert 0 < pruned.i.size < full.i.size
    _assert_same_rows(_rows(pruned), _rows(full, keep))


def _violations(p, v, u, kw, monkeypatch):
    """Constraints the command u breaks by more than 1e-4 m, counted afresh: the report of
    the filter asked to keep u (its programme replaced by one that changes nothing)."""
    with monkeypatch.context() as m:
        m.setattr(cbf, "_solve", lambda u_nom, *args, **kwargs: u_nom.copy())
        kept, rep = cbf_filter(p, v, u, **kw)
    np.testing.assert_array_equal(kept, u)
    return rep.infeasible


def test_a_spent_time_budget_returns_the_last_iterate_verified_and_counted(monkeypatch):
    p, v, u_nom = _dense(100, 5)  # a crowd at 0.55 m: thousands of OSQP iterations
    kw = {"tau": TAU, "lookahead": LOOK, "min_separation": D, "v_max": 1.0}
    u, rep = cbf_filter(p, v, u_nom, **kw, time_budget=1e-9)
    assert rep.budget_exhausted and rep.status == "run time limit reached"
    assert rep.qp_solved and rep.qp_rounds == 1  # the first programme, and no other
    assert np.all(np.isfinite(u)) and within_limits(u)
    assert rep.infeasible > 0 and rep.infeasible == _violations(p, v, u, kw, monkeypatch)
    # A budget that is not reached changes nothing.
    p2, v2, u2 = _dense(20, 1)
    want, rep_want = cbf_filter(p2, v2, u2, **kw)
    got, rep_got = cbf_filter(p2, v2, u2, **kw, time_budget=60.0)
    assert rep_want.status == rep_got.status == "solved" and not rep_got.budget_exhausted
    np.testing.assert_array_equal(got, want)


def test_an_iteration_cap_stops_osqp_and_is_verified(monkeypatch):
    p, v, u_nom = _dense(100, 5)
    kw = {"tau": TAU, "lookahead": LOOK, "min_separation": D, "v_max": 1.0}
    u, rep = cbf_filter(p, v, u_nom, **kw, max_iter=20)
    assert rep.status == "maximum iterations reached" and not rep.budget_exhausted
    assert np.all(np.isfinite(u)) and within_limits(u)
    assert rep.infeasible == _violations(p, v, u, kw, monkeypatch)


def test_controller_counts_ticks_stopped_by_the_time_budget():
    p, v, u_nom = _dense(100, 5)
    prm = ControllerParams(alpha=1.0, smoothing=1.0, v_max=1.0, min_separation=D,
                           qp_time_budget=1e-9)
    ctl = Controller(100, prm)
    ctl.step(p, u_nom, u_nom, velocities=v)
    assert ctl.last_report.budget_exhausted and ctl.qp_budget_ticks == 1
    ctl.step(p + np.array([0.0, 0.0, -50.0]) * np.arange(100)[:, None], u_nom, u_nom,
             velocities=v)  # spread out: fast path, nothing to stop
    assert not ctl.last_report.budget_exhausted and ctl.qp_budget_ticks == 1
    assert Controller(1).params.qp_time_budget is None  # off by default


# --- the compiled fast path ---------------------------------------------------------------


def _report_items(rep):
    d = dict(rep.__dict__)
    d["changed"] = d["changed"].tobytes()
    return sorted(d.items())


def test_compiled_fast_path_gives_the_numpy_paths_bits(monkeypatch):
    """avoid_kernels.cbf_fast_kernel finds the same candidate rows and values as the numpy
    path: the same command and report, bit for bit, with pairs, obstacles, the fence,
    margins and inactive vehicles, on ticks that take the fast path and ticks that solve."""
    from commander import avoid_kernels

    if not avoid_kernels.ACCEL:
        pytest.skip("numba path switched off")
    rng = np.random.default_rng(7)
    obstacles = ObstacleSet([Cylinder((1.0, 1.0), 0.2, -5.0, 0.0), Sphere((2.0, 0.5, -2.0), 0.3),
                             Box((3.0, -1.0, -3.0), (3.5, 0.0, 0.0))])
    fast_paths = 0
    for trial in range(120):
        n = int(rng.integers(1, 30))
        spacing = [0.55, 0.7, 1.0, 2.0][trial % 4]
        side = int(np.ceil(np.sqrt(n)))
        g = np.stack(np.meshgrid(np.arange(side), np.arange(side), [0.0]), -1).reshape(-1, 3)[:n]
        p = spacing * g + rng.normal(scale=0.03, size=(n, 3)) + [0.0, 0.0, -2.0]
        u = sat(rng.uniform(-1.0, 1.0, (n, 3)) * rng.uniform(0.0, 1.0), 1.0)
        v = 0.5 * u + rng.normal(scale=0.05, size=(n, 3))
        if trial % 9 == 0:
            u[0] = -0.0  # signed zeros in the command
        kw = {}
        if trial % 2:
            kw["obstacles"] = obstacles
        if trial % 3 == 1:
            kw["geofence"] = ((-0.3, -0.3, -3.0), (3.0, 3.0, 0.0))
        if trial % 4 == 1:
            kw["margin"] = rng.uniform(0.0, 0.05, n)
        if trial % 5 == 2:
            kw["active"] = rng.random(n) > 0.2
        call = dict(tau=TAU, lookahead=LOOK, min_separation=D, v_max=1.0, **kw)
        out, rep = cbf_filter(p, v, u, **call)
        monkeypatch.setattr(avoid_kernels, "ACCEL", False)
        ref, ref_rep = cbf_filter(p, v, u, **call)
        monkeypatch.setattr(avoid_kernels, "ACCEL", True)
        assert out.tobytes() == ref.tobytes()
        assert _report_items(rep) == _report_items(ref_rep)
        fast_paths += rep.status == "fast path"
    assert 10 < fast_paths < 110  # both paths taken


def test_compiled_fast_path_leaves_a_vehicle_on_a_surface_to_the_numpy_path(monkeypatch):
    from commander import avoid_kernels

    if not avoid_kernels.ACCEL:
        pytest.skip("numba path switched off")
    obstacles = ObstacleSet([Sphere((0.0, 0.0, -2.0), 0.5)])
    p = np.array([[0.5, 0.0, -2.0], [3.0, 0.0, -2.0]])  # the first on the surface
    u = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    call = dict(tau=TAU, lookahead=LOOK, min_separation=D, obstacles=obstacles)
    out, rep = cbf_filter(p, u, u, **call)
    monkeypatch.setattr(avoid_kernels, "ACCEL", False)
    ref, ref_rep = cbf_filter(p, u, u, **call)
    assert out.tobytes() == ref.tobytes()
    assert _report_items(rep) == _report_items(ref_rep)


def test_compiled_pair_rows_and_programme_give_the_numpy_paths_arrays(monkeypatch):
    """avoid_kernels.pair_rows_kernel, fence_rows_kernel and programme_kernel: the same
    rows in the same order, and the same matrix A (entries, order, explicit zeros), as
    the numpy path."""
    from commander import avoid_kernels

    if not avoid_kernels.ACCEL:
        pytest.skip("numba path switched off")
    rng = np.random.default_rng(11)
    for trial in range(30):
        n = int(rng.integers(2, 40))
        p = rng.uniform(0.0, 0.25 * np.sqrt(n) + 0.5, (n, 3))
        v = rng.uniform(-1.0, 1.0, (n, 3))
        mg = rng.uniform(0.0, 0.05, n)
        idx = np.flatnonzero(rng.random(n) > 0.1) if trial % 2 else np.arange(n)
        reach = cbf._reach_of(LOOK, TAU, 5.0, float(cbf._SPEED_BOUND))
        def same_rows(build, *args):
            got = build(*args)
            monkeypatch.setattr(avoid_kernels, "ACCEL", False)
            ref = build(*args)
            monkeypatch.setattr(avoid_kernels, "ACCEL", True)
            for k in ("i", "j", "n", "h0", "vn"):
                assert getattr(got, k).tobytes() == getattr(ref, k).tobytes()
            return got

        got = same_rows(cbf._pair_rows, p, v, idx, mg, D, reach, True)
        fence = ((0.2, 0.1, 0.05), (1.5, 1.4, 1.3))
        same_rows(cbf._fence_rows, p, v, idx, mg, fence, reach, True)
        if got.i.size == 0:
            continue
        # A programme over these rows, some of them against a fixed point (j = -1).
        rj = np.where(rng.random(got.i.size) < 0.2, -1, got.j)
        mark = np.zeros(n + 1, dtype=bool)
        mark[got.i] = True
        mark[rj] = True
        veh = mark[:n].nonzero()[0]
        slot = np.full(n + 1, -1)
        slot[veh] = np.arange(veh.size)
        c = got.i.size
        args = (slot, got.i, rj, got.n, rj >= 0, rng.normal(size=c), np.zeros((veh.size, 3)),
                rng.uniform(-1.0, 1.0, (veh.size, 3)), 1.0)
        fast = cbf._Programme(*args)
        monkeypatch.setattr(avoid_kernels, "ACCEL", False)
        slow = cbf._Programme(*args)
        monkeypatch.setattr(avoid_kernels, "ACCEL", True)
        for slack in (False, True):
            a, b = fast.matrices(slack)[3], slow.matrices(slack)[3]
            assert a.shape == b.shape
            for k in ("data", "indices", "indptr"):
                x, y = getattr(a, k), getattr(b, k)
                assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
