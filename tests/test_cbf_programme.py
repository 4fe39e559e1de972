"""Tests of how the CBF filter (commander/cbf.py) lays out its programme for OSQP: the
matrices built directly in compressed-column order against the plain triplet form, and
the caches behind them."""

from __future__ import annotations

import numpy as np
import pytest
from test_cbf import _dense

from commander import cbf
from commander.avoidance import sat
from commander.cbf import cbf_filter, lag_coefficients

OCTAGON = np.array([[1.0, 0.0], [np.sqrt(0.5), np.sqrt(0.5)], [0.0, 1.0],
                    [-np.sqrt(0.5), np.sqrt(0.5)]])


def triplet_programme(slot, ri, rj, nrm, pair, lower_bar, push, un, v_max, slack):
    """The programme of ``cbf._Programme`` written as (row, column, value) triplets and
    sorted column-major: (P, q, A, lo, hi), A as (data, indices, indptr)."""
    q_n, C = un.shape[0], lower_bar.size
    ns = C if slack else 0
    r, qv = np.arange(C), np.arange(q_n)
    base = C + ns
    rows = [np.repeat(r, 3), np.repeat(r[pair], 3), np.repeat(base + np.arange(4 * q_n), 2),
            base + 4 * q_n + qv]
    cols = [(3 * slot[ri][:, None] + np.arange(3)).reshape(-1),
            (3 * slot[rj[pair]][:, None] + np.arange(3)).reshape(-1),
            (3 * np.repeat(qv, 4)[:, None] + np.array([0, 1])).reshape(-1), 3 * qv + 2]
    vals = [nrm.reshape(-1), -nrm[pair].reshape(-1), np.tile(OCTAGON.reshape(-1), q_n),
            np.ones(q_n)]
    if slack:
        rows += [r, C + r]
        cols += [3 * q_n + r, 3 * q_n + r]
        vals += [np.ones(2 * C)]
    rows, cols, vals = (np.concatenate(x) for x in (rows, cols, vals))
    order = np.lexsort((rows, cols))
    indptr = np.zeros(3 * q_n + ns + 1, dtype=np.int32)
    np.cumsum(np.bincount(cols, minlength=3 * q_n + ns), out=indptr[1:])
    oct_nom = (un[:, None, :2] * OCTAGON[None]).sum(-1).reshape(-1)
    lo = np.concatenate([lower_bar, np.zeros(ns), -v_max - oct_nom, -v_max - un[:, 2]])
    hi = np.concatenate([np.full(C + ns, np.inf), v_max - oct_nom, v_max - un[:, 2]])
    diag = np.concatenate([np.full(3 * q_n, 2.0), np.full(ns, 2e4)])
    q = np.concatenate([push.reshape(-1), np.full(ns, 100.0)])
    return diag, q, (vals[order], rows[order].astype(np.int32), indptr), lo, hi


def random_working_set(rng, n_veh, c_rows, fixed_share=0.3):
    """Arguments of ``cbf._Programme`` for c_rows random rows among n_veh vehicles, some
    against fixed points (j = -1), some vehicles in no row."""
    ri = rng.integers(0, n_veh, c_rows)
    rj = (ri + rng.integers(1, n_veh, c_rows)) % n_veh
    rj[rng.random(c_rows) < fixed_share] = -1
    mark = np.zeros(n_veh + 1, dtype=bool)
    mark[ri] = mark[rj] = True
    veh = np.flatnonzero(mark[:n_veh])
    slot = np.full(n_veh + 1, -1)
    slot[veh] = np.arange(veh.size)
    nrm = rng.normal(size=(c_rows, 3))
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    nrm[rng.random(c_rows) < 0.2, 2] = 0.0  # explicit zeros stay entries of A
    un = sat(rng.uniform(-1.0, 1.0, (veh.size, 3)), 1.0)
    push = np.where(rng.random((veh.size, 1)) < 0.2, rng.normal(size=(veh.size, 3)), 0.0)
    return slot, ri, rj, nrm, rj >= 0, rng.normal(size=c_rows), push, un


@pytest.mark.parametrize("seed", range(12))
def test_the_programme_laid_out_directly_is_the_sorted_triplets_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    n_veh = int(rng.integers(2, 40))
    args = random_working_set(rng, n_veh, int(rng.integers(0, 3 * n_veh)))
    prog = cbf._Programme(*args, v_max=1.0)
    # Hard, elastic, then hard again: the forms share one layout, and neither leaks.
    for slack in (False, True, False):
        P, P_native, q, A, lo, hi = prog.matrices(slack)
        diag, q_ref, (data, indices, indptr), lo_ref, hi_ref = triplet_programme(
            *args, v_max=1.0, slack=slack)
        nv = indptr.size - 1
        assert A.shape == (lo_ref.size, nv) and P.shape == (nv, nv)
        for got, want in ((A.data, data), (A.indices, indices), (A.indptr, indptr),
                          (P.data, diag), (q, q_ref), (lo, lo_ref), (hi, hi_ref)):
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
        assert P.indptr.tobytes() == np.arange(nv + 1, dtype=np.int32).tobytes()
        q_n = args[-1].shape[0]
        assert P_native is None or P_native is cbf._cost_matrix(q_n, nv - 3 * q_n)[1]


def test_the_cost_matrix_and_limit_entries_follow_the_sizes():
    for q_n, ns in ((1, 0), (3, 0), (3, 5), (7, 2), (3, 0)):
        P, _ = cbf._cost_matrix(q_n, ns)
        assert P.shape == (3 * q_n + ns,) * 2
        np.testing.assert_array_equal(P.data, [2.0] * (3 * q_n) + [2e4] * ns)
        end, back, row, value = cbf._limit_entries(q_n)
        assert end.size == back.size == row.size == value.size == 9 * q_n
        want = list(range(4 * q_n)) * 2 + list(range(4 * q_n, 5 * q_n))  # octagon twice, box
        assert sorted(row.tolist()) == sorted(want)
        with pytest.raises(ValueError):  # shared by every call: read-only
            P.data[0] = 1.0


def test_settings_are_cached_per_option_set():
    capped = cbf._native_settings(tuple({**cbf._OSQP_SETTINGS, "max_iter": 20}.items()))
    default = cbf._native_settings(tuple(cbf._OSQP_SETTINGS.items()))
    assert capped.max_iter == 20 and default.max_iter == cbf._OSQP_SETTINGS["max_iter"]
    assert default.eps_abs == cbf._OSQP_SETTINGS["eps_abs"] and not default.verbose


def dense_state(n, seed, spacing=0.6):
    return _dense(n, seed, spacing)


def test_the_filter_answers_the_same_whatever_ran_before():
    # The caches (settings, cost matrices, limit entries, reach) are keyed on everything
    # they depend on: a call gives the same answer after calls of other sizes, caps,
    # look-aheads and speed limits as on its own.
    kw = {"tau": 0.25, "lookahead": (0.05, 0.3), "min_separation": 0.5, "v_max": 1.0}
    cases = [(dense_state(12, 1), {}), (dense_state(30, 2), {"max_iter": 15}),
             (dense_state(12, 1), {"lookahead": (0.05, 0.15, 0.3)}),
             (dense_state(20, 3, 0.55), {"v_max": 1.5}), (dense_state(5, 4), {})]
    first = [cbf_filter(*state, **{**kw, **extra}) for state, extra in cases]
    again = [cbf_filter(*state, **{**kw, **extra}) for state, extra in cases[::-1]][::-1]
    for (u1, r1), (u2, r2) in zip(first, again, strict=True):
        assert u1.tobytes() == u2.tobytes()
        assert (r1.status, r1.qp_rounds, r1.infeasible, r1.active_constraints) == (
            r2.status, r2.qp_rounds, r2.infeasible, r2.active_constraints)
    assert first[1][1].status == "maximum iterations reached"
    assert first[0][1].qp_solved and first[0][1].status == "solved"


def test_reach_at_one_speed_is_the_array_form():
    s = np.array([0.05, 0.3])
    a, b = lag_coefficients(s, 0.25)
    reach = cbf._Reach(a, b, np.exp(-5.0 * s), 1.3)
    for speed in (0.0, 0.3, 1.7, 2.0 * 1.08, 12.0):
        for free in (1, 2):
            assert reach.one(speed, free) == float(reach(np.array([speed]), free)[0])


def test_support_of_a_unit_vector_is_at_least_v_max():
    # The hopeless-row test is skipped for rows within b(s) v_max: it relies on this.
    rng = np.random.default_rng(0)
    n = rng.normal(size=(20000, 3))
    n = np.concatenate([n / np.linalg.norm(n, axis=-1, keepdims=True),
                        np.eye(3), -np.eye(3),
                        np.cos(np.pi / 8) * cbf._VERTICES @ np.eye(2, 3)])
    for v_max in (0.5, 1.0, 3.0):
        assert np.all(cbf._support(n, v_max) >= v_max * cbf._SUPPORT_FLOOR)


def test_a_programme_whose_rows_are_all_hopeless_has_only_the_limits():
    # Every row taken out (hopeless): the vehicles stay, with their pushes and limits.
    rng = np.random.default_rng(5)
    q_n = 4
    none = np.zeros(0, dtype=int)
    args = (np.arange(q_n + 1), none, none, np.zeros((0, 3)), np.zeros(0, dtype=bool),
            np.zeros(0), rng.normal(size=(q_n, 3)), sat(rng.uniform(-1, 1, (q_n, 3)), 1.0))
    for slack in (False, True):
        _, _, q, A, lo, hi = cbf._Programme(*args, v_max=1.0).matrices(slack)
        _, q_ref, (data, indices, indptr), lo_ref, hi_ref = triplet_programme(
            *args, v_max=1.0, slack=slack)
        assert A.shape == (5 * q_n, 3 * q_n)
        for got, want in ((A.data, data), (A.indices, indices), (A.indptr, indptr),
                          (q, q_ref), (lo, lo_ref), (hi, hi_ref)):
            assert got.tobytes() == want.tobytes()
