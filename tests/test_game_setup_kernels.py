"""The game's compiled set-up (kernels.own_terms, game_csr, project_rows) against the
numpy reference path of commander.game, byte for byte."""

import numpy as np
import pytest

from commander import game as game_module
from commander.game import FormationGame, GameParams, project_ball
from commander.obstacles import Box, Cylinder, ObstacleSet, Sphere

pytestmark = pytest.mark.skipif(game_module.numba is None, reason="numba not installed")

PARAMS = [GameParams(), GameParams(eta3=5.0, d_sep=1.0), GameParams(eta1=0.0, v_max=2.0),
          GameParams(eta3=0.0), GameParams(eta4=0.0)]


def shapes(rng, kinds: str, side: float) -> list:
    out = []
    for k in kinds:
        x, y = (float(t) for t in rng.uniform(-side, side, 2))
        if k == "s":
            out.append(Sphere((x, y, -2.0), float(rng.uniform(0.2, 0.8))))
        elif k == "c":
            out.append(Cylinder((x, y), float(rng.uniform(0.2, 0.8)), -6.0, 0.0))
        else:
            size = rng.uniform(0.3, 1.5, 3)
            out.append(Box((x, y, -3.0), (x + size[0], y + size[1], -3.0 + size[2])))
    return out


def games(seed: int):
    """Random games: sizes 0..60, dense and sparse, every mix of shapes, with weights."""
    rng = np.random.default_rng(seed)
    for n in (0, 1, 2, 3, 7, 20, 60):
        for kinds in ("", "c", "scb", "bbs", "ccssbb"):
            side = max(1.0, float(rng.choice([0.3, 1.0, 3.0])) * np.sqrt(max(n, 1)))
            p = np.column_stack([rng.uniform(-side, side, (n, 2)), rng.uniform(-2.5, -1.5, n)])
            v = rng.normal(0.0, 0.6, (n, 3))
            s = p + rng.normal(0.0, 0.5, (n, 3))
            w = rng.uniform(0.5, 2.0, n) if rng.random() < 0.5 else None
            prm = PARAMS[int(rng.integers(len(PARAMS)))]
            yield p, v, s, ObstacleSet(shapes(rng, kinds, side)), prm, w


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def build(monkeypatch, accel: bool, p, v, s, obs, prm, w, idx=None):
    monkeypatch.setattr(game_module, "ACCEL", accel)
    g = FormationGame(p, v, s, obs, dt=0.05, params=prm, weights=w)
    if idx is not None:
        g = g.subgame(idx)
    own = (g._own_a, g._own_c, g._own_k, g.positions, g.velocities, g.slots, g.weights,
           g.pairs, *g._near)
    return g, own, g.tables


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_set_up_and_tables_equal_numpy_path(monkeypatch, seed):
    for p, v, s, obs, prm, w in games(seed):
        for idx in (None, "coupled"):
            if idx == "coupled":
                monkeypatch.setattr(game_module, "ACCEL", False)
                idx = np.flatnonzero(FormationGame(p, v, s, obs, dt=0.05, params=prm,
                                                   weights=w).coupled)
            _, own_c, tab_c = build(monkeypatch, True, p, v, s, obs, prm, w, idx)
            _, own_n, tab_n = build(monkeypatch, False, p, v, s, obs, prm, w, idx)
            for x, y in zip(own_c, own_n, strict=True):
                assert same(x, y)
            for name in tab_n._fields:
                assert same(getattr(tab_c, name), getattr(tab_n, name)), name


def test_strided_velocities_take_the_numpy_path(monkeypatch):
    """A strided v_prev is summed by einsum in index order: the compiled own terms are
    not used for it, and the result is the numpy path's."""
    rng = np.random.default_rng(5)
    p = rng.normal(0.0, 2.0, (40, 3))
    v = np.asfortranarray(rng.normal(0.0, 1.0, (40, 3)) * np.exp(rng.normal(0, 3, (40, 3))))
    s = p + rng.normal(0.0, 0.5, (40, 3))
    _, own_c, _ = build(monkeypatch, True, p, v, s, (), GameParams(), None)
    _, own_n, _ = build(monkeypatch, False, p, v, s, (), GameParams(), None)
    for x, y in zip(own_c, own_n, strict=True):
        assert same(x, y)


def test_projection_equals_numpy_path(monkeypatch):
    rng = np.random.default_rng(3)
    v = rng.normal(size=(2000, 3)) * np.exp(rng.normal(size=(2000, 3)) * 2)
    v[:5] = [[0.6, 0.0, 0.8], [-0.0, 0.0, -0.0], [np.nan, 0.0, 0.0], [np.inf, 1.0, 0.0],
             [1e-300, -1e-300, 0.0]]
    cases = [v, v.reshape(40, 50, 3), v[:0], v[:1], v.reshape(2, 1000, 3)[:, ::3],
             np.asfortranarray(v)]
    for x in cases:
        for vmax in (1.0, 0.7, 3.0):
            with np.errstate(invalid="ignore"):  # inf * 0 on the numpy path
                monkeypatch.setattr(game_module, "ACCEL", True)
                a = project_ball(x, vmax)
                monkeypatch.setattr(game_module, "ACCEL", False)
                b = project_ball(x, vmax)
            assert same(a, b)


def test_set_up_kernels_see_c_contiguous_arrays_only(monkeypatch):
    """np.nonzero's results are strided views: passed as they are, a kernel would load (or
    compile) a second specialisation at the first tick with an obstacle near, mid-flight."""
    from commander import kernels

    for p, v, s, obs, prm, w in games(4):
        monkeypatch.setattr(game_module, "ACCEL", True)
        g = FormationGame(p, v, s, obs, dt=0.05, params=prm, weights=w)
        g.subgame(np.flatnonzero(g.coupled)).tables  # noqa: B018 - built for its kernels
        g.tables  # noqa: B018
    for kernel in (kernels.own_terms, kernels.game_csr):
        for sig in kernel.signatures:
            assert all(t.layout == "C" for t in sig if hasattr(t, "layout")), sig


def test_pairs_within_lists_the_trees_pairs_or_defers_to_it():
    """kernels.pairs_within gives the k-d tree's pairs in their sorted order wherever it
    answers, and defers (-1) near the radius, on non-finite coordinates and huge boxes;
    the game's pairs are the same either way."""
    from scipy.spatial import cKDTree

    from commander import kernels

    rng = np.random.default_rng(10)
    answered = deferred = with_pairs = 0
    r = 0.7
    for n in (2, 3, 5, 20, 40):
        for spacing in (0.3, 0.69, 0.7, 0.701, 0.72, 1.0):
            side = int(np.ceil(np.sqrt(n)))
            grid = np.stack([np.arange(n) // side, np.arange(n) % side, np.zeros(n)], 1)
            for noise in (0.0, 1e-12, 0.01, 0.2):
                p = grid * spacing + rng.normal(0.0, noise, (n, 3)) + rng.uniform(-50, 50, 3)
                tree = cKDTree(p).query_pairs(r, output_type="ndarray")
                tree = tree[np.lexsort((tree[:, 1], tree[:, 0]))] if len(tree) else tree
                buf = np.full((n * (n - 1) // 2, 2), -7, dtype=np.int64)
                count = kernels.pairs_within(p, r, buf)
                if count < 0:
                    deferred += 1
                    continue
                answered += 1
                with_pairs += count > 0
                assert np.array_equal(buf[:count], tree.reshape(-1, 2)), (n, spacing, noise)
    assert answered > 40 and deferred > 5 and with_pairs > 20
    on = np.array([[0.0, 0.0, 0.0], [r, 0.0, 0.0]])
    buf = np.empty((1, 2), dtype=np.int64)
    assert kernels.pairs_within(on, r, buf) == -1
    assert kernels.pairs_within(np.array([[np.nan, 0.0, 0.0], [5.0, 5.0, 5.0]]), r, buf) == -1
    assert kernels.pairs_within(np.array([[0.0, 0.0, 0.0], [2e4, 0.0, 0.0]]), r, buf) == -1
    assert kernels.pairs_within(np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]]), r, buf) == 1
    assert buf.tolist() == [[0, 1]]
    # The game's pairs: the kernel's and the tree's agree, dtype and order included.
    p = rng.normal(0.0, 0.6, (20, 3))
    params = GameParams()
    game = FormationGame(p, np.zeros((20, 3)), p, [], params=params)
    old = kernels.PAIRS_BRUTE_MAX
    kernels.PAIRS_BRUTE_MAX = 0  # the tree
    try:
        ref = FormationGame(p, np.zeros((20, 3)), p, [], params=params)
    finally:
        kernels.PAIRS_BRUTE_MAX = old
    assert len(ref.pairs) > 3
    assert game.pairs.dtype == ref.pairs.dtype and np.array_equal(game.pairs, ref.pairs)


def test_no_pair_within_never_hides_a_pair_the_tree_finds():
    """kernels.no_pair_within lets the game skip the k-d tree only where the tree finds
    no pair: random sets from sparse to dense, pairs at the radius and just beyond it,
    duplicates, non-finite coordinates, huge boxes."""
    from scipy.spatial import cKDTree

    from commander import kernels

    rng = np.random.default_rng(9)
    skipped = 0
    r = 0.7
    for n in (2, 3, 5, 20, 100, 300):
        for spacing in (0.3, 0.69, 0.7, 0.701, 0.72, 1.0, 3.0):
            side = int(np.ceil(np.sqrt(n)))
            grid = np.stack([np.arange(n) // side, np.arange(n) % side, np.zeros(n)], 1)
            for noise in (0.0, 1e-12, 0.01):
                p = grid * spacing + rng.normal(0.0, noise, (n, 3)) + rng.uniform(-50, 50, 3)
                found = len(cKDTree(p).query_pairs(r, output_type="ndarray"))
                if kernels.no_pair_within(p, r):
                    assert found == 0, (n, spacing, noise)
                    skipped += 1
    assert skipped > 20  # the sparse sets do skip the tree
    on = np.array([[0.0, 0.0, 0.0], [r, 0.0, 0.0]])
    assert not kernels.no_pair_within(on, r)
    assert not kernels.no_pair_within(np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]), r)
    assert not kernels.no_pair_within(np.array([[np.nan, 0.0, 0.0], [5.0, 5.0, 5.0]]), r)
    assert not kernels.no_pair_within(np.array([[0.0, 0.0, 0.0], [2e4, 0.0, 0.0]]), r)
    assert kernels.no_pair_within(np.zeros((1, 3)), r)
    assert kernels.no_pair_within(np.array([[0.0, 0.0, 0.0], [r + 2e-3, 0.0, 0.0]]), r)


def test_heap_order_sorts():
    from commander import kernels

    rng = np.random.default_rng(2)
    for n in (0, 1, 2, 3, 8, 33, 200):
        key = rng.integers(0, 5, n).astype(float) if n % 2 else rng.normal(size=n)
        order = kernels._heap_order(key)
        assert sorted(order.tolist()) == list(range(n))
        assert np.all(np.diff(key[order]) >= 0)
