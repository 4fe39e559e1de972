"""The per-tick game: exact costs, pruning, closed-form best response, Nash gap."""

import numpy as np
import pytest

from commander.game import FormationGame, GameParams
from commander.obstacles import Box, Cylinder, ObstacleSet, ShapeTable, Sphere

OBSTACLES = [Sphere((0.0, 0.0, -1.0), 0.4), Cylinder((1.0, 1.0), 0.3, -3.0, 0.0),
             Box((-1.2, -1.0, -1.5), (-0.6, 0.2, -0.5))]


def dense_costs(p, vp, slots, obstacles, dt, prm, v, w=None):
    """J_i and Phi straight from DESIGN §5.2, O(N^2), no pruning."""
    n = p.shape[0]
    w = np.ones(n) if w is None else w
    q = p + dt * v
    own = (prm.eta1 / n) * w * ((v - vp) ** 2).sum(-1) \
        + (prm.eta2 / n) * w * ((slots - q) ** 2).sum(-1)
    d = np.linalg.norm(q[:, None] - q[None], axis=-1)
    phi = np.maximum(prm.d_sep - d, 0.0) ** 2
    np.fill_diagonal(phi, 0.0)
    if len(obstacles):
        dist, _ = ObstacleSet(obstacles).distance(q)
        phi_o = np.maximum(prm.d_obs - dist, 0.0) ** 2
    else:
        phi_o = np.zeros((n, 0))
    j = own + prm.eta3 * phi.sum(1) + prm.eta4 * phi_o.sum(1)
    pot = own.sum() + prm.eta3 * phi.sum() / 2 + prm.eta4 * phi_o.sum()
    return j, pot


DEFAULT = GameParams()


def random_game(rng, n=25, spread=1.2, params=DEFAULT, obstacles=OBSTACLES, w=None):
    p = rng.uniform(-spread, spread, (n, 3)) + np.array([0.0, 0.0, -1.0])
    vp = rng.normal(0.0, 0.3, (n, 3))
    slots = p + rng.normal(0.0, 0.3, (n, 3))
    return FormationGame(p, vp, slots, obstacles, dt=0.05, params=params, weights=w)


def test_pruned_costs_equal_dense_computation():
    rng = np.random.default_rng(0)
    w = rng.uniform(0.5, 2.0, 25)
    g = random_game(rng, w=w, params=GameParams(d_sep=0.8))
    assert len(g.pairs) > 5 and g.near_obstacle.sum() > 3  # the test exercises both terms
    pop = g.project(rng.uniform(-1.0, 1.0, (6, g.n, 3)) * 1.5)
    pop[0] = g.project(np.ones((g.n, 3)) * 10.0)  # everyone at full speed
    for v in pop:
        j, pot = dense_costs(g.positions, g.velocities, g.slots, OBSTACLES, g.dt, g.params, v, w)
        np.testing.assert_allclose(g.costs(v), j, rtol=1e-12, atol=1e-14)
        assert g.potential(v) == pytest.approx(pot, rel=1e-12)
    np.testing.assert_allclose(g.fitness(pop), [g.potential(v) for v in pop], rtol=1e-12)
    np.testing.assert_allclose(g.costs_batch(pop), [g.costs(v) for v in pop], rtol=1e-12)


def test_pruning_is_exact_at_the_interaction_radius():
    # Two vehicles just beyond d_sep + 2 v_max dt, flying straight at each other.
    prm = GameParams()
    gap = prm.d_sep + 2 * prm.v_max * 0.05 + 1e-6
    p = np.array([[0.0, 0.0, -1.0], [gap, 0.0, -1.0], [gap - 0.01, 0.0, -1.0]])
    g = FormationGame(p, np.zeros((3, 3)), p, dt=0.05, params=prm)
    pairs = {tuple(x) for x in g.pairs}
    assert (0, 1) not in pairs and (1, 2) in pairs and (0, 2) in pairs
    v = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    j, pot = dense_costs(p, np.zeros((3, 3)), p, [], 0.05, prm, v)
    np.testing.assert_allclose(g.costs(v), j, rtol=1e-12)
    assert g.potential(v) == pytest.approx(pot, rel=1e-12)
    assert g.potential(v) > g.potential(np.zeros((3, 3)))  # the close pair does interact


def test_fast_signed_distance_matches_obstacle_set():
    rng = np.random.default_rng(1)
    obs = ObstacleSet(OBSTACLES)
    q = rng.uniform(-2.0, 2.0, (5000, 3)) + np.array([0.0, 0.0, -1.0])
    dist, _ = obs.distance(q)  # (P, K)
    assert (dist < 0).sum(0).min() > 10  # points inside every shape too
    shapes = [obs.obstacles[i] for i in obs.order]
    geom = ShapeTable(shapes)
    got = geom.sdf(np.repeat(q[:, None], len(shapes), axis=1)[:, geom.order])
    np.testing.assert_allclose(got, dist[:, geom.order], atol=1e-12)


def closed_form(g):
    prm, dt = g.params, g.dt
    y = (prm.eta1 * g.velocities + prm.eta2 * dt * (g.slots - g.positions)) \
        / (prm.eta1 + prm.eta2 * dt * dt)
    n = np.linalg.norm(y, axis=-1, keepdims=True)
    return np.where(n > prm.v_max, y * prm.v_max / n, y)


def test_best_response_matches_closed_form_without_coupling():
    rng = np.random.default_rng(2)
    g = random_game(rng, n=12, params=GameParams(eta3=0.0, eta4=0.0))
    g.slots[:3] += 5.0  # far slots: the closed form is clipped to the ball
    g = FormationGame(g.positions, g.velocities, g.slots, (), params=g.params)
    y = closed_form(g)
    assert (np.linalg.norm(y, axis=-1) > g.v_max - 1e-12).sum() >= 3
    np.testing.assert_allclose(g.best_response(rng.normal(size=(12, 3))), y, atol=1e-15)
    np.testing.assert_allclose(g.free_response(), y, atol=1e-15)
    # No sampled deviation beats it.
    samples = g.project(rng.uniform(-1, 1, (4000, 12, 3)))
    assert np.all(g.response_costs(samples, y).min(0) >= g.costs(y) - 1e-15)


def test_nash_gap_zero_at_closed_form_positive_elsewhere():
    rng = np.random.default_rng(3)
    g = random_game(rng, n=15, params=GameParams(eta3=0.0, eta4=0.0))
    y = closed_form(g)
    assert g.nash_gap(y) == pytest.approx(0.0, abs=1e-15)
    v = g.project(y + rng.normal(0, 0.2, y.shape))
    eps = g.nash_gap(v)
    assert eps > 1e-4
    # With coupling on but out of reach (vehicles far apart, no obstacle), still exact.
    p = np.stack([3.0 + np.arange(6) * 3.0, np.zeros(6), -np.ones(6)], axis=1)
    g2 = FormationGame(p, np.zeros((6, 3)), p + 0.2, OBSTACLES[:1])
    assert g2.nash_gap(g2.free_response()) == 0.0


def test_best_response_with_coupling_beats_sampling():
    rng = np.random.default_rng(4)
    g = random_game(rng, n=20, spread=0.6, params=GameParams(eta3=40.0, eta4=40.0))
    v = g.project(rng.uniform(-1.0, 1.0, (g.n, 3)))
    y = g.best_response(v)
    assert np.all(np.linalg.norm(y, axis=-1) <= g.v_max + 1e-12)
    jy = g.response_costs(y[None], v)[0]
    samples = g.project(rng.uniform(-1.0, 1.0, (3000, g.n, 3)))
    best_sampled = g.response_costs(samples, v).min(0)
    assert np.all(jy <= best_sampled + 1e-9)
    assert np.any(jy < g.response_costs(closed_form(g)[None], v)[0] - 1e-6)  # refined
    eps = g.nash_gap(v)
    assert eps == pytest.approx(np.max(g.costs(v) - jy), rel=1e-9)


def test_exact_potential_game():
    # A unilateral deviation changes J_i and Phi by the same amount (Monderer-Shapley).
    rng = np.random.default_rng(5)
    g = random_game(rng, n=10, spread=0.5, params=GameParams(eta3=20.0))
    v = g.project(rng.uniform(-1, 1, (10, 3)))
    for i in range(10):
        y = v.copy()
        y[i] = g.project(rng.uniform(-1, 1, 3))
        assert g.costs(y)[i] - g.costs(v)[i] == pytest.approx(
            g.potential(y) - g.potential(v), rel=1e-9, abs=1e-12)


def test_spread_term_and_projection():
    rng = np.random.default_rng(6)
    g = random_game(rng, n=8, params=GameParams(spread=0.7))
    pop = g.project(rng.uniform(-2, 2, (5, 8, 3)))
    assert np.all(np.linalg.norm(pop, axis=-1) <= g.v_max + 1e-12)
    inside = np.array([[0.1, 0.2, -0.3]])
    np.testing.assert_array_equal(g.project(inside), inside)
    expected = g.potential_batch(pop) + 0.7 * g.costs_batch(pop).var(axis=1)
    np.testing.assert_allclose(g.fitness(pop), expected, rtol=1e-12)


def test_default_weights_give_a_sensible_gain():
    prm, dt = GameParams(), 0.05
    gain = prm.eta2 * dt / (prm.eta1 + prm.eta2 * dt * dt)  # [1/s]
    assert 1.0 <= gain <= 2.0
    with pytest.raises(ValueError, match="v_max"):
        GameParams(v_max=0.0)
    with pytest.raises(ValueError, match="eta3"):
        GameParams(eta3=-1.0)


def test_single_vehicle_and_empty_obstacles():
    g = FormationGame(np.zeros((1, 3)), np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]))
    assert len(g.pairs) == 0
    y = g.best_response(np.zeros((1, 3)))
    assert y[0, 0] > 0 and g.nash_gap(y) == 0.0


def test_compiled_kernels_equal_numpy_path(monkeypatch):
    import commander.game as game_module

    rng = np.random.default_rng(7)
    g = random_game(rng, n=30, spread=0.8, params=GameParams(eta3=40.0, eta4=40.0, d_sep=0.7))
    assert len(g.pairs) > 30 and g.near_obstacle.sum() > 5  # every term is exercised
    pop = g.project(rng.uniform(-1.0, 1.0, (7, g.n, 3)))
    v = pop[0]
    fast = (g.response_costs(pop, v), g.fitness(pop), g.best_response(v), g.nash_gap(v))
    monkeypatch.setattr(game_module, "ACCEL", False)
    ref = (g.response_costs(pop, v), g.fitness(pop), g.best_response(v), g.nash_gap(v))
    np.testing.assert_allclose(fast[0], ref[0], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(fast[1], ref[1], rtol=1e-13)
    # The compiled search stops each vehicle on its own, the numpy one all together: the
    # responses agree to the search's accuracy, and neither is worse than the other by more.
    jf, jr = g.response_costs(np.stack([fast[2], ref[2]]), v)
    np.testing.assert_allclose(jf, jr, rtol=1e-9, atol=1e-12)
    assert fast[3] == pytest.approx(ref[3], rel=1e-8)


def test_coupled_vehicles_and_their_subgame_have_the_same_costs():
    rng = np.random.default_rng(3)
    w = rng.uniform(0.5, 2.0, 40)
    g = random_game(rng, n=40, spread=4.0, w=w, params=GameParams(d_sep=0.8))
    coupled = g.coupled
    assert 0 < coupled.sum() < g.n  # some vehicles are far from everything, some are not
    assert set(np.flatnonzero(coupled)) == set(g.pairs.reshape(-1)) | set(
        np.flatnonzero(g.near_obstacle))
    idx = np.flatnonzero(coupled)
    sub = g.subgame(idx)
    assert sub.n == idx.size and np.array_equal(sub.coupled, np.ones(idx.size, bool))
    for v in g.project(rng.normal(0.0, 1.0, (5, g.n, 3))):
        # A coupled vehicle's cost depends only on the coupled ones: the same in the subgame.
        np.testing.assert_allclose(sub.costs(v[idx]), g.costs(v)[idx], rtol=1e-12)
        # An uncoupled vehicle's cost is its own quadratic: the closed form is its exact
        # best response, whatever the others do.
        free = ~coupled
        best = g.free_response()
        y = v.copy()
        y[free] = best[free]
        assert np.all(g.costs(y)[free] <= g.costs(v)[free] + 1e-15)


@pytest.mark.parametrize("rows", ["coupled", "some", "unsorted"])
def test_subgame_equals_the_game_built_anew(rows):
    # The subgame takes its pairs and near obstacles from the game's; a game built from the
    # same rows finds the same ones, so everything it computes is the same, bit for bit.
    rng = np.random.default_rng(5)
    g = random_game(rng, n=40, spread=4.0, w=rng.uniform(0.5, 2.0, 40),
                    params=GameParams(d_sep=0.8))
    idx = {"coupled": np.flatnonzero(g.coupled), "some": np.arange(0, 40, 3),
           "unsorted": np.array([7, 2, 30, 11])}[rows]
    sub = g.subgame(idx)
    new = FormationGame(g.positions[idx], g.velocities[idx], g.slots[idx], g.obstacles,
                        dt=g.dt, params=g.params, weights=g.weights[idx] * (idx.size / g.n))
    np.testing.assert_array_equal(sub.pairs, new.pairs)
    np.testing.assert_array_equal(sub.coupled, new.coupled)
    for a, b in zip(sub.tables, new.tables, strict=True):
        np.testing.assert_array_equal(a, b)
    v = g.project(rng.normal(0.0, 1.0, (4, idx.size, 3)))
    np.testing.assert_array_equal(sub.costs_batch(v), new.costs_batch(v))
    np.testing.assert_array_equal(sub.best_response(v[0]), new.best_response(v[0]))
    assert sub.nash_gap(v[1]) == new.nash_gap(v[1])
