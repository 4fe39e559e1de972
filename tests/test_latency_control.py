"""The control law over a slow link: at 150 ms one way the latency-aware tick stays stable
and arrives, where planning from the newest sample (the old law) rings and never does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from commander.sim import simulate

QUICK = Path(__file__).parent / "missions" / "quick_3.yaml"


def _fly(delay: float, compensate: bool):
    r = simulate(str(QUICK), delay=delay,
                 latency_compensation=compensate)
    err = np.linalg.norm(r.record.pos - r.record.slots, axis=-1)  # (T, N) true slot error
    ringing = np.sqrt(np.mean(np.linalg.norm(np.diff(r.v_cmd, axis=0), axis=-1) ** 2))
    return r, err, ringing


@pytest.mark.parametrize("delay", [0.15])
def test_gains_stay_stable_at_150_ms_one_way(delay):
    r, err, ringing = _fly(delay, True)
    assert r.completed and r.metrics["collisions"] == 0
    assert np.nanmean(err) < 0.12
    assert np.nanmax(err[-20:]) < 0.25  # settled on the slots at the end, not oscillating
    # The cbf filter's work is recorded per tick: a change needs a solved programme.
    solved, changed = r.solver["qp_solved"], r.solver["interventions"]
    assert solved.shape == changed.shape == r.t.shape
    assert np.all(solved[changed > 0] == 1)

    old, err_old, ringing_old = _fly(delay, False)
    # The same link without the prediction: the loop rings (setpoint changes twice as
    # large) and the formation error never falls within the arrival rule.
    assert not old.completed
    assert np.nanmean(err_old) > 2.0 * np.nanmean(err)
    assert ringing_old > 1.5 * ringing


def _fly_lagged(lag, estimated: bool, monkeypatch):
    """quick_3 with a busy ground station: each tick's setpoints leave ``lag`` after its
    samples were read; ``estimated`` False makes the station ignore its own lag."""
    from commander import tick

    if not estimated:
        monkeypatch.setattr(tick.StationLag, "estimate", lambda self: 0.0)
    r = simulate(str(QUICK), station_lag=lag, delay=0.02)
    monkeypatch.undo()
    err = np.linalg.norm(r.record.pos - r.record.slots, axis=-1)
    ringing = np.sqrt(np.mean(np.linalg.norm(np.diff(r.v_cmd, axis=0), axis=-1) ** 2))
    return r, err, ringing


def test_a_busy_station_counts_its_own_lag_in_the_delay(monkeypatch):
    # 0.1-0.3 s between reading a sample and sending the setpoint, drawn every tick: what
    # a ground station whose ticks start late and compute slowly adds to the link.
    r, err, ringing = _fly_lagged([0.1, 0.3], True, monkeypatch)
    assert r.completed and r.metrics["collisions"] == 0
    assert np.nanmean(err) < 0.12
    old, err_old, ringing_old = _fly_lagged([0.1, 0.3], False, monkeypatch)
    assert not old.completed  # planning for the link delay alone: it never settles
    assert np.nanmean(err_old) > 2.0 * np.nanmean(err)
    assert ringing_old > 1.4 * ringing


def test_station_lag_is_the_median_of_recent_ticks():
    from commander.tick import StationLag

    lag = StationLag(window=5)
    assert lag.estimate() == 0.0
    for s in (0.01, 0.5, 0.02, -0.1, 0.03):
        lag.add(s)
    assert lag.estimate() == 0.02  # median of 0.01, 0.5, 0.02, 0 (clamped), 0.03
    for s in (0.2, 0.2, 0.2):
        lag.add(s)  # the oldest fall out of the window
    assert lag.estimate() == 0.2


def test_no_station_lag_flies_as_before():
    # station_lag 0 is the default: the same run bit for bit as a run without the field
    a = simulate(str(QUICK), time_limit=3.0)
    b = simulate(str(QUICK), time_limit=3.0, station_lag=0.0)
    assert np.array_equal(a.v_cmd, b.v_cmd) and np.array_equal(a.record.pos, b.record.pos)
