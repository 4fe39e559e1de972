"""``simulation.estimate_error`` in the in-process simulator: the vehicles' position estimates
off the truth by the emulator's slowly varying bias (``sitl.estimator``), and reported."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import CLOSE_PAIR_EDITS, edited_mission

from commander.cli import build_parser
from commander.mission import MissionError, load_mission, parse_mission
from commander.sim import simulate
from sitl.estimator import POSITION_ERROR_TAU

QUICK = Path(__file__).parent / "missions" / "quick_3.yaml"


# -- the mission fields ---------------------------------------------------------------------


def test_the_fields_default_to_off_and_the_emulators_time_constant():
    sim = load_mission(QUICK).simulation
    assert sim.estimate_error == 0.0 and sim.estimate_error_tau == POSITION_ERROR_TAU == 20.0
    sim = load_mission(QUICK).with_overrides(
        simulation={"estimate_error": 0.3, "estimate_error_tau": 5}).simulation
    assert sim.estimate_error == 0.3 and sim.estimate_error_tau == 5.0


@pytest.mark.parametrize("field, value, expected", [
    ("estimate_error", -0.1, "simulation.estimate_error: must be >= 0 (got -0.1)"),
    ("estimate_error", math.inf, "simulation.estimate_error: must be a finite number (got inf)"),
    ("estimate_error", "big", "simulation.estimate_error: must be a number (got 'big')"),
    ("estimate_error_tau", 0.0, "simulation.estimate_error_tau: must be > 0 (got 0.0)"),
    ("estimate_error_tau", -5.0, "simulation.estimate_error_tau: must be > 0 (got -5.0)"),
    ("estimate_error_tau", math.nan,
     "simulation.estimate_error_tau: must be a finite number (got nan)"),
])
def test_bad_values_name_the_field_and_the_value(field, value, expected):
    with pytest.raises(MissionError) as e:
        load_mission(QUICK).with_overrides(simulation={field: value})
    assert expected in str(e.value)


def test_a_bad_value_in_a_mission_file_exits_2(tmp_path, capsys):
    data = yaml.safe_load(QUICK.read_text())
    data["simulation"]["estimate_error_tau"] = 0
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    args = build_parser().parse_args(["check", str(bad)])
    assert args.func(args) == 2
    assert "simulation.estimate_error_tau: must be > 0 (got 0)" in capsys.readouterr().err


# -- off: the runs of the code before it --------------------------------------------------

# quick_3, seed 1000, 3 iterations, flown by the simulator before it had an estimate error:
# the first sample (the measurement stream alone) and the state 3 s in (physics, link and
# control law together).
MEAS_0 = [[0.025061579735876072, -1.1918665906007346, -1.5222744541708655],
          [0.06125357570149013, 0.02599403306190183, -1.4958200742114804],
          [-0.002157590183354478, 1.322925364556627, -1.5134008296064188]]
POS_3S = [[1.0245267524206079, -1.2305867555545753, -1.4960339141059418],
          [1.0552076858228276, 0.003787957282793575, -1.5079146385587565],
          [1.0324637259223601, 1.1787654517731891, -1.4690725302897027]]


def test_off_flies_the_runs_of_the_code_before_it():
    run = simulate(str(QUICK), seed=1000, iterations=3,
                   simulation={"time_limit": 3.0, "estimate_error": 0.0,
                               "estimate_error_tau": 1.0})
    assert run.estimate_bias is None
    assert run.meas_pos[0].tolist() == MEAS_0
    # The control law may change on purpose; then this moves with it, to 1e-9 or so.
    np.testing.assert_allclose(run.record.pos[-1], POS_3S, rtol=0, atol=1e-9)


def test_on_draws_the_other_streams_as_off_does():
    """The bias has a random stream of its own: the white noise of the first sample is the
    off run's, to the bit, vertically, and horizontally once the bias is taken out."""
    off = simulate(str(QUICK), seed=1000, iterations=3, simulation={"time_limit": 0.5})
    on = simulate(str(QUICK), seed=1000, iterations=3,
                  simulation={"time_limit": 0.5, "estimate_error": 0.3})
    assert on.estimate_bias.shape == (len(on.t), 3, 2)
    np.testing.assert_array_equal(on.meas_pos[0, :, 2], off.meas_pos[0, :, 2])
    np.testing.assert_allclose(on.meas_pos[0, :, :2] - on.estimate_bias[0],
                               off.meas_pos[0, :, :2], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(on.record.pos[0], off.record.pos[0])


# -- on: a bias with the emulator's statistics, judged on the truth ------------------------


def _hover(sigma: float, tau: float, seed: int = 7, time_limit: float = 30.0):
    """Six vehicles hovering ``time_limit`` (the leader waits) with no latency: every sample is the
    truth at its tick plus the bias plus the white noise."""
    data = {
        "name": "hover_6",
        "vehicles": {"count": 6, "radius": 0.15,
                     "layout": {"type": "grid", "rows": 2, "columns": 3, "spacing": 2.0}},
        "formations": [{"shape": "grid", "spacing": 2.0, "columns": 3}],
        "leader": {"waypoints": [[0, 0], [1, 0]], "speed": 0.5, "altitude": 1.5,
                   "start_delay": 40.0},
        "solver": {"name": "ivya-nash", "population": 6, "iterations": 2},
        "simulation": {"seed": seed, "time_limit": time_limit, "delay": 0.0, "pos_noise": 0.05,
                       "estimate_error": sigma, "estimate_error_tau": tau},
        "recording": {"nash_gap_every": 0},
    }
    return simulate(parse_mission(data))


@pytest.fixture(scope="module")
def hover_run():
    return _hover(0.4, 1.0)


def test_reported_positions_are_the_truth_plus_the_bias_plus_the_noise(hover_run):
    run = hover_run
    bias = run.estimate_bias  # (T, N, 2)
    white = run.meas_pos[:, :, :2] - run.record.pos[:, :, :2] - bias
    assert np.std(white) == pytest.approx(0.05, rel=0.05)
    assert np.std(run.meas_pos[:, :, 2] - run.record.pos[:, :, 2]) == pytest.approx(
        0.05, rel=0.05)  # no vertical part
    # Horizontal RMS sigma; about 30 time constants of 6 vehicles on 2 axes.
    rms = math.sqrt(np.mean(np.sum(bias**2, axis=-1)))
    assert rms == pytest.approx(0.4, rel=0.15)
    # A first-order Gauss-Markov process: correlation exp(-lag / tau) per axis.
    lag = int(round(1.0 / run.mission.dt))
    x, y = bias[:-lag].ravel(), bias[lag:].ravel()
    assert np.corrcoef(x, y)[0, 1] == pytest.approx(math.exp(-1.0), abs=0.12)


def test_the_truth_sits_off_the_slots_by_the_bias_and_the_metrics_see_it():
    """The vehicles hold their estimates on the slots, so in truth they sit -bias away;
    the metrics are computed on the truth (the record), where that error shows."""
    run = _hover(0.4, 1000.0, time_limit=12.0)
    settled = run.t > 5.0
    slot_err = run.record.pos[settled, :, :2] - run.record.slots[settled, :, :2]
    np.testing.assert_allclose(slot_err, -run.estimate_bias[settled], atol=0.15)
    err = np.linalg.norm(run.record.pos - run.record.slots, axis=-1)
    assert run.metrics["mean_formation_error_m"] == pytest.approx(float(np.mean(err)),
                                                                  rel=1e-9)
    assert run.metrics["mean_formation_error_m"] > 0.25
    seen = np.linalg.norm(run.meas_pos[settled] - run.record.slots[settled], axis=-1)
    assert np.mean(seen) < 0.15  # the controller believes it holds the slots


def _held_truth(sigma: float) -> np.ndarray:
    """Where vehicle 3 is in truth while it holds after its link was cut, (K, 2)."""
    run = simulate(str(QUICK), seed=1000, iterations=3, simulation={
        "time_limit": 9.0, "delay": 0.0, "estimate_error": sigma, "estimate_error_tau": 2.0,
        "link_cuts": [{"vehicle": 2, "start": 1.0, "end": 9.0}]})
    events = dict((e, t) for t, e in run.events)
    held = events["vehicle 3: no offboard setpoint, hold"]
    landing = events["vehicle 3: failsafe action, land"]
    k0, k1 = np.searchsorted(run.t, [held + 1.0, landing - 0.2])
    return run.record.pos[k0:k1, 2, :2]


def test_hold_flies_in_the_estimate():
    """PX4 holds the position it believes it is at: in truth the vehicle wanders with
    its estimate's bias (without one it stays put)."""
    assert np.ptp(_held_truth(0.0), axis=0).max() < 0.05
    assert np.ptp(_held_truth(0.5), axis=0).max() > 0.15


# -- the pair the feature exists for --------------------------------------------------------


def _close_pair(tmp_path: Path, use_accuracy: bool):
    """Two vehicles held 0.6 m apart, estimates 0.5 m (RMS) off the truth for the whole
    flight; seed 25 draws biases that point them at each other."""
    path = edited_mission(QUICK, tmp_path / "close_2.yaml", CLOSE_PAIR_EDITS)
    return simulate(load_mission(path), seed=25,
                    simulation={"estimate_error": 0.5, "estimate_error_tau": 1000.0},
                    controller={"estimator_accuracy": use_accuracy})


def test_the_reported_accuracy_keeps_the_truth_apart(tmp_path):
    blind = _close_pair(tmp_path, False)
    contact = 2 * blind.mission.vehicles.radius
    # The estimates keep their distance; the truth, off by the bias, touches.
    assert blind.metrics["collisions"] >= 1
    assert blind.metrics["min_separation_m"] < contact
    est = blind.meas_pos[:, 0] - blind.meas_pos[:, 1]
    assert np.linalg.norm(est, axis=-1).min() > contact
    told = _close_pair(tmp_path, True)
    assert told.metrics["collisions"] == 0
    assert told.metrics["min_separation_m"] > contact + 0.2
    np.testing.assert_array_equal(told.estimate_bias[0], blind.estimate_bias[0])
