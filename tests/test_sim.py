"""The in-process lockstep simulator: determinism, the link model, completion, every method."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from commander.mission import load_mission, parse_mission
from commander.sim import SimRun, simulate
from commander.solvers import available

MISSIONS = Path(__file__).resolve().parent.parent / "missions"

METRIC_KEYS = {
    "avg_path_length_m", "formation_accuracy_pct", "formation_accuracy_invariant_pct",
    "accuracy_within_pct", "terminal_error_mean_m", "terminal_error_median_m",
    "recovery_time_s", "total_time_s", "min_separation_m", "min_obstacle_clearance_m",
    "collisions", "safety_filter_interventions", "nash_gap_mean", "solver_ms_p50",
    "solver_ms_p90", "completed",
}


def tiny(**sections) -> dict:
    """Three vehicles, a short path past a pillar, a small solver budget: ~8 s of flight."""
    data = {
        "name": "tiny",
        "vehicles": {"count": 3, "radius": 0.15,
                     "layout": {"type": "explicit", "positions": [[0, -1.2], [0, 0], [0, 1.2]]}},
        "formations": [{"shape": "line", "spacing": 1.0}],
        "leader": {"waypoints": [[0, 0], [3, 0]], "speed": 0.6, "altitude": 1.5,
                   "start_delay": 1.0},
        "obstacles": [{"type": "pillar", "center": [2.0, 1.6], "radius": 0.2, "height": 3.0}],
        "solver": {"name": "ivya-nash", "population": 10, "iterations": 15},
        "simulation": {"seed": 3, "time_limit": 20.0},
    }
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value}
    return data


@pytest.fixture(scope="module")
def tiny_run() -> SimRun:
    return simulate(parse_mission(tiny()))


def test_tiny_mission_completes_safely(tiny_run):
    run = tiny_run
    m = run.metrics
    assert METRIC_KEYS <= set(m)
    assert m["completed"] is True and run.completed
    assert m["collisions"] == 0 and m["min_separation_m"] > 0.3
    assert m["min_obstacle_clearance_m"] > 0.0
    # Ended because everyone held the final slot, not at the time limit.
    assert run.mission_time < 20.0
    final_err = np.linalg.norm(run.record.pos[-1] - run.record.slots[-1], axis=-1)
    assert np.all(final_err <= run.mission.simulation.arrival_tolerance)
    assert run.record.end_time == pytest.approx(m["total_time_s"])
    assert run.record.end_time >= run.mission.arrival_time
    # Shapes of the per-tick series for plotting.
    t = len(run.t)
    assert run.v_cmd.shape == run.meas_pos.shape == run.v_formation.shape == (t, 3, 3)
    assert run.record.pos.shape == (t, 3, 3)
    assert all(v.shape == (t,) for v in run.solver.values())
    assert np.all(np.linalg.norm(run.v_cmd, axis=-1) <= run.mission.controller.v_max + 1e-9)
    # The search runs its 15 generations on the ticks where a vehicle is coupled (the
    # pillar, a neighbour); on the others every vehicle takes the closed form.
    nit = run.solver["nit"]
    assert set(np.unique(nit)) <= {0.0, 15.0} and np.any(nit == 15)


def test_same_seed_same_trajectory_bit_for_bit(tiny_run):
    again = simulate(parse_mission(tiny()))
    np.testing.assert_array_equal(again.record.pos, tiny_run.record.pos)
    np.testing.assert_array_equal(again.v_cmd, tiny_run.v_cmd)
    np.testing.assert_array_equal(again.meas_pos, tiny_run.meas_pos)
    other = simulate(parse_mission(tiny()), seed=4, time_limit=3.0)
    n = len(other.t)
    assert not np.array_equal(other.record.pos, tiny_run.record.pos[:n])


def test_delay_is_exact_and_measurements_are_delayed():
    """Setpoints act ``delay`` after they are sent; the controller sees the state ``delay`` ago."""
    data = tiny(simulation={"delay": 0.1, "pos_noise": 0.0, "vel_noise": 0.0, "time_limit": 1.0})
    data["vehicles"]["layout"]["positions"] = [[-0.5, -1.2], [-0.5, 0], [-0.5, 1.2]]  # off-slot
    run = simulate(parse_mission(data))
    pos, t = run.record.pos, run.t
    moving = np.linalg.norm(pos - pos[0], axis=-1).max(axis=-1) > 0  # (T,)
    assert not np.any(moving[t <= 0.1 + 1e-9])  # nothing arrived before t = 0.1 s
    assert np.all(moving[t > 0.1 + 1e-9])
    assert np.any(np.linalg.norm(run.v_cmd[0], axis=-1) > 0.05)  # the first command was sent
    lag = 2  # 0.1 s at 20 Hz
    np.testing.assert_array_equal(run.meas_pos[lag:], pos[:-lag])
    np.testing.assert_array_equal(run.meas_pos[:lag], np.broadcast_to(pos[0], (lag, 3, 3)))


def test_packet_loss_keeps_the_previous_setpoint():
    data = tiny(simulation={"packet_loss": 0.5, "time_limit": 2.0})
    run = simulate(parse_mission(data))
    lost = run.solver["lost"]
    assert 0.3 < lost.sum() / (3 * len(lost)) < 0.7
    again = simulate(parse_mission(data))
    np.testing.assert_array_equal(lost, again.solver["lost"])
    clean = simulate(parse_mission(tiny(simulation={"time_limit": 2.0})))
    assert clean.solver["lost"].sum() == 0
    assert not np.array_equal(clean.record.pos, run.record.pos)


def test_dropout_reassigns_the_remaining_vehicles():
    data = tiny(simulation={"dropouts": [{"vehicle": 0, "time": 2.0}], "time_limit": 20.0})
    run = simulate(parse_mission(data))
    rec = run.record
    after = run.t >= 2.0
    assert not rec.active[after, 0].any() and rec.active[after, 1:].all()
    assert np.all(np.isnan(rec.slots[after, 0]))
    # The two remaining vehicles fly a two-slot line, 1 m apart, and complete.
    assert run.completed
    gap = np.linalg.norm(rec.slots[-1, 1] - rec.slots[-1, 2])
    assert gap == pytest.approx(1.0)
    assert rec.pos[-1, 0, 2] > -0.05  # the dropped vehicle landed
    assert any("vehicle 1 leaves" in e for _, e in run.events)  # system id 1 = index 0


def test_formation_change_is_reassigned():
    data = tiny(simulation={"time_limit": 4.0})
    data["formations"].append({"shape": "column", "spacing": 1.0, "at": {"time": 2.0}})
    run = simulate(parse_mission(data))
    assert [e for _, e in run.events if e.startswith("formation")] == [
        "formation 0: line", "formation 1: column"]
    k = int(np.searchsorted(run.t, 2.0))
    slots = run.record.slots[k]
    np.testing.assert_allclose(slots[:, 1], slots[0, 1])  # one file: same east for all
    # Minimum total distance from where the vehicles were: the middle one takes the middle.
    assert np.argsort(slots[:, 0])[1] == 1


def test_warm_start_is_used_and_reported(tiny_run):
    # Every vehicle searched (in the first 2 s nothing is coupled, so the default law
    # would give every vehicle its closed form and search nothing to warm-start).
    solver = {"uncoupled": "search"}
    run = simulate(parse_mission(tiny(solver={**solver, "warm_start": True})), time_limit=2.0)
    cold = simulate(parse_mission(tiny(solver=solver)), time_limit=2.0)
    warm = run.solver["warm_started"]
    assert warm[0] == 0 and np.all(warm[1:] == 1)
    assert np.all(tiny_run.solver["warm_started"] == 0)
    assert not np.array_equal(run.v_formation, cold.v_formation)


def test_nash_gap_is_measured_on_the_ticks_asked_for(tiny_run):
    assert np.all(np.isfinite(tiny_run.record.nash_gap)) and np.all(tiny_run.record.nash_gap >= 0)
    run = simulate(parse_mission(tiny()), time_limit=1.0, nash_gap_every=3)
    gap = run.record.nash_gap
    np.testing.assert_array_equal(np.isfinite(gap), np.arange(len(gap)) % 3 == 0)
    # Measuring the gap does not change the flight.
    np.testing.assert_array_equal(run.record.pos, tiny_run.record.pos[: len(run.t)])


def test_time_limit_means_not_completed():
    run = simulate(parse_mission(tiny()), time_limit=2.0)
    assert not run.completed and run.metrics["completed"] is False
    assert run.mission_time == pytest.approx(2.0)
    assert run.record.end_time is None


@pytest.mark.parametrize("method", available())
def test_paper_mission_flies_with_every_method(method):
    # Reduced budget and a 1.5 s horizon keep the test cheap; the full budget runs from
    # benchmarks/sim_speed.py --methods.
    m = load_mission(MISSIONS / "paper_20.yaml")
    run = simulate(m, solver=method, population=8, iterations=5, time_limit=1.5)
    assert run.method == method
    assert METRIC_KEYS <= set(run.metrics)
    assert run.record.pos.shape == (31, 20, 3)
    assert np.all(np.isfinite(run.record.pos)) and np.all(np.isfinite(run.v_cmd))
    assert run.metrics["collisions"] == 0
    # Hovering at the start, nobody strays from the grid.
    err = np.linalg.norm(run.record.pos[-1] - run.record.slots[-1], axis=-1)
    assert err.max() < 0.5


def test_unknown_method_is_a_mission_error():
    with pytest.raises(ValueError, match="unknown solver"):
        simulate(parse_mission(tiny()), solver="simplex")


def test_uncoupled_vehicles_take_the_closed_form_and_the_rest_are_searched():
    from commander.game import FormationGame
    from commander.tick import FormationControl, solve_decoupled

    mission = load_mission(MISSIONS / "paper_20.yaml")
    control = FormationControl(mission, "ivya-nash", np.random.default_rng(0))
    assert control.decouple
    rng = np.random.default_rng(1)
    p = mission.initial_positions() + np.array([0.0, 0.0, -2.0])
    p[:3] = p[0] + rng.normal(0.0, 0.2, (3, 3))  # three vehicles crowded together

    def game_of(pos):
        return FormationGame(pos, np.zeros_like(pos), pos + 0.3, control.obstacles,
                             dt=control.dt, params=control.game_params)

    game = game_of(p)
    x, nit, nfev = solve_decoupled(game, control.method, control.rng, None, **control.options)
    coupled = game.coupled
    assert coupled[:3].all() and not coupled.all()
    free = ~coupled
    np.testing.assert_array_equal(x[free], game.free_response()[free])
    assert nit > 0 and nfev > 1
    assert game.nash_gap(x) < 1e-3  # an equilibrium of the whole game
    # Nothing coupled: no search at all, the closed form for everyone.
    far = game_of(p[3:])
    assert not far.coupled.any()
    x2, nit2, nfev2 = solve_decoupled(far, control.method, control.rng, None, **control.options)
    assert nit2 == 0 and nfev2 == 0 and far.nash_gap(x2) == 0.0
    np.testing.assert_array_equal(x2, far.free_response())


def test_searching_every_vehicle_is_still_available():
    # solver.uncoupled: search flies the earlier law, every vehicle searched.
    a = simulate(parse_mission(tiny(solver={"uncoupled": "search"})), seed=3)
    b = simulate(parse_mission(tiny()), seed=3)
    assert a.completed and b.completed
    assert not np.array_equal(a.v_cmd, b.v_cmd)
    assert np.nanmean(b.solver["nash_gap"]) <= np.nanmean(a.solver["nash_gap"])


def _same_run(a: SimRun, b: SimRun) -> None:
    for name in ("t", "v_cmd", "v_formation", "v_obs", "meas_pos"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.record.pos, b.record.pos)
    np.testing.assert_array_equal(a.record.slots, b.record.slots)
    for key in a.solver:
        if key != "solver_ms":
            np.testing.assert_array_equal(a.solver[key], b.solver[key])
    assert a.events == b.events and a.seed == b.seed


@pytest.mark.parametrize("workers", [1, 2])
def test_batch_is_simulate_per_seed(workers):
    """simulate_batch flies each seed exactly as simulate does, in order, in one process
    or several."""
    from commander.sim import simulate_batch

    mission = parse_mission(tiny(simulation={"time_limit": 3.0, "packet_loss": 0.1}))
    runs = simulate_batch(mission, [5, 2], workers=workers, iterations=5)
    assert [r.seed for r in runs] == [5, 2]
    for run in runs:
        assert run.mission.to_dict() == mission.with_overrides(iterations=5).to_dict()
        _same_run(run, simulate(mission, run.seed, iterations=5))
