"""The arrival judge's compiled update against its numpy path."""

from __future__ import annotations

import numpy as np
import pytest

from commander import arrival
from commander.arrival import ArrivalJudge, ArrivalRule


def _fly(accel: bool, seed: int, n: int = 7, ticks: int = 400) -> tuple[list, ArrivalJudge]:
    """Feed one judge a random sequence (errors falling to the tolerance with noise, NaN
    samples, vehicles leaving and re-joining); -> (answers, judge)."""
    rng = np.random.default_rng(seed)
    rule = ArrivalRule(tolerance=0.2, hold=0.5, share=0.8, tau=0.3)
    judge = ArrivalJudge(n, 0.05, rule, arrival_time=2.0)
    old = arrival.ACCEL
    arrival.ACCEL = accel
    answers = []
    try:
        active = np.ones(n, dtype=bool)
        for k in range(ticks):
            t = 0.05 * k
            err = np.abs(rng.normal(0.0, 0.08, n)) + 2.0 * np.exp(-t)
            err[rng.random(n) < 0.05] = np.nan
            if rng.random() < 0.03:
                active = active.copy()
                active[rng.integers(n)] ^= True
            answers.append((judge.update(t, err, active), judge.end_time,
                            judge.err_f.tobytes(), judge._seen.tobytes(),
                            judge._ok.tobytes()))
    finally:
        arrival.ACCEL = old
    return answers, judge


@pytest.mark.skipif(arrival.numba is None, reason="needs numba")
@pytest.mark.parametrize("seed", range(6))
def test_compiled_update_has_the_numpy_paths_state_and_answers(seed):
    fast, judge = _fly(True, seed)
    ref, _ = _fly(False, seed)
    assert fast == ref
    assert judge.err_f.dtype == np.float64 and judge._seen.dtype == np.int64
    assert any(a for a, *_ in ref) and not all(a for a, *_ in ref)  # both answers occur


def test_nobody_in_the_formation_never_arrives():
    judge = ArrivalJudge(3, 0.05, ArrivalRule(hold=0.1), arrival_time=0.0)
    for k in range(10):
        assert not judge.update(0.05 * k, np.zeros(3), np.zeros(3, dtype=bool))
    assert np.isnan(judge.err_f).all()
