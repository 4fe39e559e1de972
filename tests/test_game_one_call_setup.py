"""The game's one-call compiled set-up (kernels.game_setup, subgame_setup) and its one-call
Nash gap (kernels.nash_gap_kernel) against the numpy path and the separate kernels they
replace, byte for byte (the tables themselves: tests/test_game_setup_kernels.py)."""

import numpy as np
import pytest
from test_game_setup_kernels import games, same

from commander import game as game_module
from commander import kernels
from commander.game import FormationGame

pytestmark = pytest.mark.skipif(game_module.numba is None, reason="numba not installed")


def _build(monkeypatch, accel: bool, p, v, s, obs, prm, w) -> FormationGame:
    monkeypatch.setattr(game_module, "ACCEL", accel)
    return FormationGame(p, v, s, obs, dt=0.05, params=prm, weights=w)


@pytest.mark.parametrize("seed", [0, 1])
def test_free_response_and_coupled_equal_numpy_path(monkeypatch, seed):
    for p, v, s, obs, prm, w in games(seed):
        gc = _build(monkeypatch, True, p, v, s, obs, prm, w)
        gn = _build(monkeypatch, False, p, v, s, obs, prm, w)
        assert same(gc.free_response(), gn.free_response())
        assert same(gc.coupled, gn.coupled)
        assert same(gc.near_obstacle, gn.near_obstacle)
        # a fresh array each call: the caller writes into it
        x = gc.free_response()
        x[:] = 7.0
        assert same(gc.free_response(), gn.free_response())
        idx = np.flatnonzero(gn.coupled)
        sc, sn = gc.subgame(idx), gn.subgame(idx)
        assert same(sc.free_response(), sn.free_response())
        assert same(sc.coupled, sn.coupled)
        assert same(gc.tables.ksum, gn.tables.ksum) and same(sc.tables.ksum, sn.tables.ksum)
        if idx.size > 1:  # not increasing: built anew, the same game
            sr = _build(monkeypatch, True, p, v, s, obs, prm, w).subgame(idx[::-1])
            monkeypatch.setattr(game_module, "ACCEL", False)
            sm = gn.subgame(idx[::-1])
            monkeypatch.setattr(game_module, "ACCEL", True)
            assert same(sr.tables.c, sm.tables.c) and same(sr.pairs, sm.pairs)


@pytest.mark.parametrize("seed", [0, 2])
def test_one_call_nash_gap_equals_separate_kernels(monkeypatch, seed):
    """nash_gap_kernel projects, takes the closed form and the pair base itself: the same
    gap as the projection, free_response and best_response_kernel called one by one."""
    rng = np.random.default_rng(seed)
    monkeypatch.setattr(game_module, "ACCEL", True)
    checked = 0
    for p, v, s, obs, prm, w in games(seed):
        g = FormationGame(p, v, s, obs, dt=0.05, params=prm, weights=w)
        if g.n == 0:
            continue
        for x in (rng.normal(0.0, prm.v_max, (g.n, 3)), g.free_response(),
                  np.asfortranarray(rng.normal(0.0, 2 * prm.v_max, (g.n, 3)))):
            vp = g.project(x)
            ref = g._best_response_compiled(vp, g.free_response(), 40)[1]
            assert g.nash_gap(x) == ref
            checked += ref > 0.0
    assert checked > 5


def test_set_up_defers_to_the_tree(monkeypatch):
    """Pairs the brute-force check cannot settle: the game falls back to the separate
    set-up (the k-d tree), with the same arrays as the numpy path."""
    rng = np.random.default_rng(4)
    prm = game_module.GameParams()
    r = prm.d_sep + 2.0 * prm.v_max * 0.05
    p = np.array([[0.0, 0.0, -2.0], [r, 0.0, -2.0], [5.0, 5.0, -2.0]])
    v = rng.normal(0.0, 0.5, (3, 3))
    monkeypatch.setattr(game_module, "ACCEL", True)
    fb, _, count, _ = kernels.game_setup(
        p, v, p, np.ones(3), 3.0, prm.eta1, prm.eta2, 0.05, prm.v_max, prm.d_sep, prm.d_obs,
        prm.eta3, prm.eta4, True, r,
        kernels.PAIRS_BRUTE_MAX, game_module._NO_DIST, 1.0, game_module._NO_CODES,
        game_module._NO_PACKED, len(game_module.KINDS))
    assert count == -1 and fb.size == 0
    gc = FormationGame(p, v, p, [], params=prm)
    assert "_csr" not in gc.__dict__
    gn = _build(monkeypatch, False, p, v, p, [], prm, None)
    assert same(gc.pairs, gn.pairs) and same(gc.coupled, gn.coupled)
    assert same(gc.free_response(), gn.free_response())


def test_row_sums_are_numpys():
    """kernels.row_sums (the solvers' history) sums each row in numpy's order, bit for
    bit: below 8, up to 128 and above, with -0.0, infinities and NaN."""
    rng = np.random.default_rng(0)
    for k in [*range(0, 140), 200, 255, 256, 257, 300, 513, 1000]:
        for t in (0, 1, 3, 100):
            x = rng.normal(size=(t, k)) * np.exp(rng.normal(size=(t, k)) * 8)
            if t > 2 and k:
                x[0, :] = -0.0
                x[1, rng.integers(k)] = np.inf
                x[2, rng.integers(k)] = np.nan
            out = np.empty(t)
            kernels.row_sums(x, out)
            assert same(out, x.sum(axis=1)), (t, k)


def test_one_call_kernels_see_c_contiguous_arrays_only(monkeypatch):
    """One compiled signature each: the set-up, subgame, potential and gap kernels are
    handed C-contiguous arrays only (another layout would compile mid-flight)."""
    monkeypatch.setattr(game_module, "ACCEL", True)
    for p, v, s, obs, prm, w in games(4):
        g = FormationGame(p, v, s, obs, dt=0.05, params=prm, weights=w)
        sub = g.subgame(np.flatnonzero(g.coupled))
        x = g.free_response()
        g.fitness(x[None])
        g.nash_gap(x)
        if sub.n:
            sub.nash_gap(sub.free_response())
    for kernel in (kernels.game_setup, kernels.subgame_setup, kernels.potential_arrays,
                   kernels.nash_gap_kernel):
        assert kernel.signatures
        for sig in kernel.signatures:
            assert all(t.layout == "C" for t in sig if hasattr(t, "layout")), sig
