"""The simulator's one-call physics of a control tick (``physics.step_pieces``) and its
steady-state fast path: the same bits and draws as the step-by-step path it replaces."""

from dataclasses import replace

import numpy as np
import pytest
from test_physics import assert_same_states, needs_numba, px4_case, random_case

from commander.bench.faults import apply_profile, builtin_profiles
from commander.bench.scenarios import random_obstacle_mission
from commander.sim import simulate
from sitl import physics as ph

PIECES = [[0.02], [0.02, 0.01, 0.02], [0.013, 1e-6, 0.0199, 0.0171], [0.05, 0.0333],
          [0.01] * 5]  # the last flies five setpoints: piece by piece


def _pieces(r: np.random.Generator, cmd: ph.Command, count: int) -> list[np.ndarray]:
    """``count`` velocity setpoints around ``cmd.vel_sp`` (NaN and infinities kept)."""
    return [cmd.vel_sp + r.normal(0.0, 1.0, cmd.vel_sp.shape) * (p > 0) for p in range(count)]


def _one_by_one(state, cmd, sps, durations, params, rng, snap, accel):
    before = None
    for p, (v, d) in enumerate(zip(sps, durations, strict=True)):
        if p == snap:
            before = state
        state = ph.step(state, replace(cmd, vel_sp=v), d, params, rng, accel, yaw=False)
    if snap == len(durations):
        before = state
    return state, before


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the reference on infinite setpoints
@pytest.mark.parametrize("case", [random_case, px4_case])
@pytest.mark.parametrize("n", [1, 3, 20, 60])
def test_pieces_are_the_steps_one_by_one(case, n):
    for seed in range(10):
        s, cmd, params, _ = case(500 * n + seed, n)
        cmd = replace(cmd, vel_limits=None, loop_gains=None)
        r = np.random.default_rng(seed)
        for durations in PIECES:
            sps = _pieces(r, cmd, len(durations))
            for snap in range(-1, len(durations) + 1):
                results = []
                for how in ("compiled", "reference", "steps"):
                    rng = np.random.default_rng(seed)
                    if how == "steps":
                        out = _one_by_one(s, cmd, sps, durations, params, rng, snap, True)
                    else:
                        out = ph.step_pieces(s, cmd, sps, durations, params, rng, snap,
                                             accel=how == "compiled")
                    results.append((out, rng.random()))
                (a, a_snap), a_next = results[0]
                for (b, b_snap), b_next in results[1:]:
                    assert_same_states(a, b)
                    assert (a_snap is None) == (b_snap is None) == (snap < 0)
                    if a_snap is not None:
                        assert_same_states(a_snap, b_snap)
                    assert a_next == b_next  # the same random numbers were drawn


@needs_numba
def test_pieces_chain_from_their_own_states_and_keep_the_input():
    s, cmd, params, _ = px4_case(11, 8)
    cmd = replace(cmd, loop_gains=None, vel_limits=None)
    pos, vel = s.pos.copy(), s.vel.copy()
    a, b = s, s
    ra, rb = np.random.default_rng(1), np.random.default_rng(1)
    for _ in range(5):
        a, _ = ph.step_pieces(a, cmd, [cmd.vel_sp] * 2, [0.02, 0.03], params, ra, accel=True)
        b, _ = _one_by_one(b, cmd, [cmd.vel_sp] * 2, [0.02, 0.03], params, rb, -1, False)
        assert_same_states(a, b)
    assert np.array_equal(s.pos, pos) and np.array_equal(s.vel, vel)


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_pieces_fall_back_on_what_the_kernel_does_not_take():
    s, cmd, params, _ = random_case(1, 5)  # odd seed: per-vehicle speed limits
    assert cmd.vel_limits is not None
    sps = [cmd.vel_sp, cmd.vel_sp * 0.5]
    a, _ = ph.step_pieces(s, cmd, sps, [0.02, 0.01], params, np.random.default_rng(0))
    b, _ = _one_by_one(s, cmd, sps, [0.02, 0.01], params, np.random.default_rng(0), -1,
                       False)
    assert_same_states(a, b)
    same, before = ph.step_pieces(s, cmd, [], [], params, np.random.default_rng(0), 0)
    assert same is s and before is s


def _same_runs(a, b) -> None:
    for x, y in ((a.record.pos, b.record.pos), (a.v_cmd, b.v_cmd),
                 (a.meas_pos, b.meas_pos), (a.record.active, b.record.active)):
        assert np.array_equal(x, y, equal_nan=True)
    assert a.events == b.events
    assert {k: v for k, v in a.metrics.items() if not k.startswith("solver_ms")} == {
        k: v for k, v in b.metrics.items() if not k.startswith("solver_ms")}


@pytest.mark.parametrize("profile", ["delay150_loss30", "px4_loop_delay150_loss30", "gusts",
                                     "dropouts", "false_landing", "link_cut", "station_lag",
                                     "estimate_error"])
def test_fast_path_flies_as_the_step_by_step_path(profile, monkeypatch):
    """The steady ticks' fast path (one physics call, no failsafe bookkeeping) against the
    general path forced on every tick, through each fault's onset (10 to 14 s)."""
    import commander.sim as sim

    mission = apply_profile(random_obstacle_mission(3), builtin_profiles().profiles[profile])
    mission = mission.with_overrides(time_limit=16.0)
    fast = simulate(mission)
    monkeypatch.setattr(sim._Autopilots, "quiet", lambda self, t1: False)
    monkeypatch.setattr(sim, "_STEADY", False)
    slow = simulate(mission)
    _same_runs(fast, slow)
