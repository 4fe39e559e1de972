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
