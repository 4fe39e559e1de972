"""One contract for every solver in the registry, plus pinned IVYA-C operators."""

import numpy as np
import pytest
from scipy.special import ndtri

from commander import game as game_module
from commander.avoidance import AvoidanceParams, movf
from commander.game import FormationGame, GameParams
from commander.obstacles import Box, Cylinder, Sphere
from commander.solvers import REGISTRY, SolverResult, available, make_solver, solve
from commander.solvers import base as solver_base
from commander.solvers import ivya as ivya_module
from commander.solvers.base import raw_words
from commander.solvers.ivya import inverse_normal, logistic_seed, word_uniform

GAME_SOLVERS = [name for name in available() if REGISTRY[name].uses_game]
CASES = [(name, mode) for name in GAME_SOLVERS for mode in REGISTRY[name].modes]

# Max |x - closed form| [m/s] reached with population 20 x 100 iterations, 3 vehicles, no
# coupling. Per-vehicle mode is a 3-D search per vehicle and near-exact for the
# swarm-type searchers. IVYA-C moves every individual in proportion to I_i - I_best and
# keeps an exact copy of the best, so its precision comes from the chaotic kicks (0.1 of
# the box); with one chaotic state per coordinate it reaches ~0.004 (0.012 at worst over
# eight seeds) per vehicle. ACO_R's archive contracts in the same way; its bounds record
# that measured behaviour.
CLOSED_FORM_TOL = {
    ("ivya-nash", "per-vehicle"): 0.03, ("ivya-nash", "joint"): 0.15,
    ("ivya", "per-vehicle"): 1e-4, ("ivya", "joint"): 0.3,
    ("ipso", "per-vehicle"): 1e-5, ("ipso", "joint"): 2e-2,
    ("ga", "per-vehicle"): 5e-3, ("ga", "joint"): 0.1,
    ("aco", "per-vehicle"): 0.15, ("aco", "joint"): 0.6,
}


DEFAULT = GameParams()


def tick_game(n, rng, params=DEFAULT, obstacle=True):
    """A formation near its slots with a leader moving north and a pillar ahead."""
    cols = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    offsets = np.stack([-(idx // cols) * 1.2, (idx % cols) * 1.0, np.full(n, -2.0)], axis=1)
    lead = np.array([4.0, 0.0, 0.0])
    vel = np.array([0.3, 0.0, 0.0])
    p = lead + offsets + rng.normal(0.0, 0.1, (n, 3))
    obs = [Cylinder((4.5, 0.2), 0.3, -5.0, 0.0)] if obstacle else []
    return FormationGame(p, vel + rng.normal(0.0, 0.05, (n, 3)), lead + offsets + 0.05 * vel,
                         obs, params=params)


@pytest.fixture(scope="module")
def game():
    return tick_game(6, np.random.default_rng(11))


@pytest.mark.parametrize("method,mode", CASES)
def test_bounds_and_result_fields(game, method, mode):
    r = solve(game, method, np.random.default_rng(1), mode=mode)
    assert isinstance(r, SolverResult) and r.method == method and r.mode == mode
    assert r.x.shape == (game.n, 3)
    assert np.all(np.linalg.norm(r.x, axis=-1) <= game.v_max + 1e-9)
    assert r.fun == pytest.approx(game.fitness(r.x[None])[0], rel=1e-12)
    assert r.nit == 100 and r.history.shape == (100,)
    assert r.nfev >= 20 * 100 and not r.warm_started
    assert 0.0 <= r.nash_gap < np.inf
    if mode == "joint":
        assert np.all(np.diff(r.history) <= 1e-12)  # elitist: the best never gets worse
        assert r.history[-1] == pytest.approx(r.fun)


@pytest.mark.parametrize("method,mode", CASES)
def test_same_seed_same_result(game, method, mode):
    a = solve(game, method, np.random.default_rng(5), mode=mode, iterations=30)
    b = solve(game, method, np.random.default_rng(5), mode=mode, iterations=30)
    c = solve(game, method, np.random.default_rng(6), mode=mode, iterations=30)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.history, b.history)
    assert a.fun == b.fun and a.nfev == b.nfev
    assert not np.array_equal(a.x, c.x)


@pytest.mark.parametrize("method,mode", CASES)
def test_improves_on_the_warm_start(game, method, mode):
    bad = game.project(np.tile([-1.0, 0.5, 0.3], (game.n, 1)))  # away from every slot
    r = solve(game, method, np.random.default_rng(2), mode=mode, warm_start=bad)
    assert r.warm_started
    assert r.fun < game.potential(bad) - 1e-3


@pytest.mark.parametrize("method,mode", CASES)
def test_finds_closed_form_without_coupling(method, mode):
    rng = np.random.default_rng(3)
    p = rng.uniform(-1, 1, (3, 3))
    g = FormationGame(p, rng.normal(0, 0.3, (3, 3)), p + rng.normal(0, 0.5, (3, 3)),
                      params=GameParams(eta3=0.0, eta4=0.0))
    r = solve(g, method, np.random.default_rng(0), mode=mode)
    err = np.abs(r.x - g.free_response()).max()
    assert err <= CLOSED_FORM_TOL[(method, mode)]
    assert r.fun >= g.potential(g.free_response()) - 1e-12  # the closed form is optimal


@pytest.mark.parametrize("method,mode", CASES)
@pytest.mark.parametrize("n", [1, 200])
def test_handles_one_and_many_vehicles(method, mode, n):
    g = tick_game(n, np.random.default_rng(n))
    r = solve(g, method, np.random.default_rng(0), mode=mode, iterations=8)
    assert r.x.shape == (n, 3) and np.all(np.isfinite(r.x)) and np.isfinite(r.fun)
    assert np.all(np.linalg.norm(r.x, axis=-1) <= g.v_max + 1e-9)
    assert np.isfinite(r.nash_gap) and r.nit == 8


def test_per_vehicle_mode_reaches_a_small_nash_gap(game):
    joint = solve(game, "ivya", np.random.default_rng(0), mode="joint")
    per = solve(game, "ivya", np.random.default_rng(0), mode="per-vehicle")
    assert per.nash_gap < joint.nash_gap
    assert per.rounds == 4 and per.round_potential.shape == (5,)
    assert per.fun == pytest.approx(per.round_potential.min())


def test_callback_stops_the_run(game):
    seen = []

    def cb(interim):
        seen.append(interim.nit)
        return interim.nit >= 7

    r = solve(game, "ivya-nash", np.random.default_rng(0), callback=cb)
    assert r.nit == 7 and seen == list(range(1, 8)) and r.history.shape == (7,)
    assert "callback" in r.message


def test_registry_and_argument_checks(game):
    assert available() == ["ivya-nash", "ivya", "ipso", "ga", "aco", "apf"]
    assert not REGISTRY["apf"].uses_game and REGISTRY["ivya-nash"].uses_game
    assert REGISTRY["ivya-nash"].default_mode == "per-vehicle"
    with pytest.raises(ValueError, match="unknown solver"):
        solve(game, "simplex")
    with pytest.raises(ValueError, match="mode"):
        solve(game, "ga", mode="sideways")
    with pytest.raises(TypeError, match="Generator"):
        solve(game, "ga", rng=42)
    with pytest.raises(TypeError, match="p_chaos"):
        solve(game, "ipso", p_chaos=0.1)
    r = solve(game, "ipso", iterations=5, compute_gap=False)
    assert np.isnan(r.nash_gap)


def test_one_budget_for_the_solvers_and_the_mission(game):
    """The budget's defaults and range live on Budget; the solvers and the mission's solver
    section take them from there."""
    import inspect

    from commander.mission import Solver as SolverSection
    from commander.solvers import BUDGET, Budget, PopulationSolver
    from commander.solvers.apf import Apf

    assert (BUDGET.population, BUDGET.iterations) == (20, 100)  # the paper's (DESIGN 5.6)
    for fn in (solve, PopulationSolver.__init__, Apf.__init__):
        sig = inspect.signature(fn).parameters
        assert (sig["population"].default, sig["iterations"].default) == (20, 100)
    section = SolverSection()
    assert (section.population, section.iterations) == (BUDGET.population, BUDGET.iterations)
    r = make_solver(game, "ga", np.random.default_rng(0))
    assert (r.m, r.iterations) == (BUDGET.population, BUDGET.iterations)
    with pytest.raises(ValueError, match=r"^population must be >= 2 \(got 1\)$"):
        solve(game, "ga", population=1)
    with pytest.raises(ValueError, match=r"^iterations must be >= 0 \(got -1\)$"):
        Budget(20, -1)


@pytest.mark.parametrize("method,mode", CASES)
def test_stepping_by_hand_equals_solve(game, method, mode):
    # 11 generations: per vehicle, rounds of 3, 3, 3, 2 (a round boundary inside the
    # compiled draw blocks), so stepping crosses every case solve() runs in one block.
    k = 11
    ref = solve(game, method, np.random.default_rng(9), mode=mode, iterations=k)
    s = make_solver(game, method, np.random.default_rng(9), mode=mode, iterations=k)
    seen = [s.step() for _ in range(k)]
    assert s.done and [r.nit for r in seen] == list(range(1, k + 1))
    with pytest.raises(StopIteration):
        s.step()
    got = s.result()
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.history, ref.history)
    np.testing.assert_array_equal(got.round_potential, ref.round_potential)
    assert (got.fun, got.nfev, got.nit, got.rounds) == (ref.fun, ref.nfev, ref.nit, ref.rounds)
    assert got.nash_gap == ref.nash_gap
    # The interim results are the best so far, with the history up to there.
    np.testing.assert_array_equal(seen[-1].history, ref.history)
    assert all(r.fun == ref.history[r.nit - 1] for r in seen)


def test_a_solver_is_an_iterator_of_generations(game):
    s = make_solver(game, "ivya-nash", np.random.default_rng(4), iterations=6)
    interims = list(s)
    assert [r.nit for r in interims] == [1, 2, 3, 4, 5, 6] and s.done
    # Stopped halfway, the result counts the unfinished round's current best.
    half = make_solver(game, "ivya-nash", np.random.default_rng(4), iterations=6, rounds=2)
    for _ in range(4):
        half.step()
    r = half.result()
    assert r.nit == 4 and r.round_potential.shape == (3,) and not half.done
    # ... exactly as a run that a callback stops there.
    cut = solve(game, "ivya-nash", np.random.default_rng(4), iterations=6, rounds=2,
                callback=lambda interim: interim.nit >= 4)
    np.testing.assert_array_equal(r.x, cut.x)
    np.testing.assert_array_equal(r.round_potential, cut.round_potential)
    assert (r.fun, r.nfev) == (cut.fun, cut.nfev)
    assert make_solver(game, "apf").done and list(make_solver(game, "apf")) == []


def test_no_rng_means_fresh_entropy(game):
    a = solve(game, "ipso", iterations=3, compute_gap=False)
    b = solve(game, "ipso", iterations=3, compute_gap=False)
    assert not np.array_equal(a.x, b.x)
    c = solve(game, "ipso", np.random.default_rng(0), iterations=3, compute_gap=False)
    d = solve(game, "ipso", np.random.default_rng(0), iterations=3, compute_gap=False)
    np.testing.assert_array_equal(c.x, d.x)


def test_tick_reads_the_registry_flags_not_the_name(monkeypatch):
    # A second field method registered under another name is flown like apf.
    from commander.mission import load_mission
    from commander.solvers import apf
    from commander.solvers.base import SolverSpec
    from commander.tick import FormationControl

    spec = REGISTRY["apf"]
    assert spec.needs_avoidance and not spec.searches and not spec.uses_game
    assert all(REGISTRY[m].searches and not REGISTRY[m].needs_avoidance for m in GAME_SOLVERS)
    m = load_mission("tests/missions/quick_3.yaml")
    monkeypatch.setitem(REGISTRY, "field2", SolverSpec("field2", apf.Apf, False, ("field",),
                                                       "field", "", True, False))
    ctl = FormationControl(m, "field2", np.random.default_rng(0))
    assert ctl.options["avoidance"] == m.avoidance_params() and "mode" not in ctl.options
    assert ctl.options["vehicle_radius"] == m.vehicles.radius
    ref = FormationControl(m, "apf", np.random.default_rng(0))
    pos = m.initial_positions() + np.array([0.0, 0.0, -1.5])
    active = np.ones(m.n, dtype=bool)
    a, b = ctl.step(0.0, pos, active), ref.step(0.0, pos, active)
    np.testing.assert_array_equal(a.v_cmd, b.v_cmd)
    np.testing.assert_array_equal(a.v_obs, a.v_formation)  # the field is the avoidance


def test_apf_returns_the_movf_velocity(game):
    prm = AvoidanceParams(k_a=0.8)
    r = solve(game, "apf", np.random.default_rng(0), avoidance=prm, vehicle_radius=0.2)
    expect = movf(game.positions, game.slots, game.obstacles, prm, neighbours=True,
                  vehicle_radius=0.2)
    np.testing.assert_allclose(r.x, game.project(expect))
    assert r.nit == 0 and r.nfev == 1 and r.history.shape == (0,)
    assert r.fun == pytest.approx(game.potential(r.x))


# -- IVYA-C operators, pinned by hand ---------------------------------------------------
def test_ivya_c_generation_by_hand():
    g = FormationGame(np.zeros((1, 3)), np.zeros((1, 3)), np.array([[0.02, 0.0, 0.0]]),
                      params=GameParams(eta3=0.0, eta4=0.0))
    s = make_solver(g, "ivya-nash", np.random.default_rng(0), population=3, iterations=1,
                    mode="joint", p_chaos=0.5, compute_gap=False)
    s._init()
    x = np.array([[[0.1, 0.0, 0.0]], [[0.3, -0.2, 0.1]], [[-0.4, 0.5, 0.2]]])  # (3, 1, 3)
    f = g.fitness(x)[:, None]
    assert np.all(np.diff(f[:, 0]) > 0)  # ranked
    c = np.array([[0.2, 0.7, 0.4], [0.6, 0.1, 0.35], [0.9, 0.3, 0.55]])  # per coordinate
    s.X, s.F, s.C = x.copy(), f.copy(), c.reshape(3, 1, 3).copy()
    u = np.array([[0.5, 0.9], [0.25, 0.1], [0.8, 0.6]]).reshape(3, 1, 2)
    z = np.array([[0.3, -1.0, 2.0], [1.5, 0.5, -0.5], [-0.2, 0.4, 1.0]]).reshape(3, 1, 3)
    h = np.array([0.1, 0.9, 0.2])  # rows 0 and 2 drawn for the kick; row 0 is exempt
    seen = []
    evaluate = s.evaluate
    s.evaluate = lambda y: seen.append(y.copy()) or evaluate(y)
    s._generation(h, u, z)

    span = 2.0
    c2 = 4 * c[2] * (1 - c[2])  # one logistic step of each of row 2's coordinates
    x2 = x[2, 0] + 0.1 * span * (c2 - 0.5)
    np.testing.assert_allclose(seen[0], x2[None, None], atol=1e-15)  # only row 2 kicked
    np.testing.assert_allclose(s.C[:, 0], [c[0], c[1], c2])
    xs = np.array([x[0, 0], x[1, 0], x2])
    fs = np.array([f[0, 0], f[1, 0], g.potential(x2[None])])
    best = xs[0]
    kids = []
    for i, ci in enumerate([c[0], c[1], c2]):
        dgv = u[i, 0, 0] * z[i, 0] * (xs[i] - best)
        nb = (i + 1 + int(u[i, 0, 1] * 2)) % 3
        if fs[nb] < fs[i]:
            kid = xs[i] + (2 + ci) / 2 * dgv * (xs[nb] - xs[i])
        else:
            kid = xs[i] + dgv * (ci - 0.5) * span
        kids.append(kid)
    kids = g.project(np.array(kids))
    np.testing.assert_allclose(seen[1][:, 0], kids, atol=1e-15)
    # Elitist merge: the best three of parents and children, ascending.
    pool = np.concatenate([xs, kids])
    fpool = g.fitness(pool[:, None])
    keep = np.argsort(fpool, kind="stable")[:3]
    np.testing.assert_allclose(s.X[:, 0], pool[keep], atol=1e-15)
    np.testing.assert_allclose(s.F[:, 0], fpool[keep])


def test_ivya_c_chaotic_initialisation():
    g = FormationGame(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)),
                      params=GameParams(v_max=10.0))
    s = make_solver(g, "ivya-nash", np.random.default_rng(4), population=4, mode="joint")
    rng = np.random.default_rng(4)
    seeds = 0.01 + 0.98 * rng.random((4, 1))
    chaos = logistic_seed(rng.random((4, 2, 3)))
    s._init()
    x = seeds[:, 0].copy()
    expect = []
    for _ in range(6):  # D = 3N = 6 coordinates along one logistic orbit
        x = 4.0 * x * (1.0 - x)
        expect.append(-10.0 + 20.0 * x)
    expect = np.stack(expect, axis=1).reshape(4, 2, 3)  # in the box [-10, 10]^6
    norm = np.linalg.norm(expect, axis=-1, keepdims=True)
    expect = np.where(norm > 10.0, expect * 10.0 / norm, expect)  # then onto the ball
    order = np.argsort(g.fitness(expect), kind="stable")
    np.testing.assert_allclose(s.X, expect[order], atol=1e-12)
    # One independent chaotic state per coordinate of each rank slot.
    np.testing.assert_array_equal(s.C, chaos)
    assert np.all((s.C > 0.0) & (s.C < 1.0)) and len(np.unique(s.C)) == s.C.size


def test_ivya_c_kicks_explore_every_direction():
    # With one chaotic state per coordinate the kicks fill the cube; a single scalar
    # state per individual would move it along (1, 1, 1) only.
    g = FormationGame(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)),
                      params=GameParams(eta3=0.0, eta4=0.0, v_max=5.0))
    s = make_solver(g, "ivya-nash", np.random.default_rng(0), population=20, iterations=1,
                    mode="joint", p_chaos=1.0, compute_gap=False)
    s._init()
    seen = []
    evaluate = s.evaluate
    s.evaluate = lambda y: seen.append(y.copy()) or evaluate(y)
    kicks = []
    for _ in range(20):
        s.X = np.zeros((20, 1, 3))
        s.F = g.fitness(s.X)[:, None]
        seen.clear()
        s._generation(np.zeros(20), np.full((20, 1, 2), 0.5), np.zeros((20, 1, 3)))
        kicks.append(seen[0].reshape(-1, 3) / (0.1 * 2 * g.v_max))  # = C - 0.5, rows 1..19
    kicks = np.concatenate(kicks)
    assert np.all(np.abs(kicks) <= 0.5)
    sv = np.linalg.svd(kicks - kicks.mean(0), compute_uv=False)
    assert sv[-1] > 0.5 * sv[0]  # no dominant direction


def test_random_words_and_normal_quantile():
    w = np.array([0, 1, 2**31, 2**32 - 1], dtype=np.uint32)
    u = word_uniform(w)
    assert np.all((u > 0.0) & (u < 1.0)) and u[0] == 2.0**-33 and u[-1] == 1.0 - 2.0**-33
    grid = np.concatenate([np.geomspace(2.0**-33, 0.5, 4000), 1.0 - np.geomspace(2.0**-33,
                                                                                 0.5, 4000)])
    assert np.abs(inverse_normal(grid) - ndtri(grid)).max() < 1e-8  # Acklam: < 4e-9
    z = inverse_normal(word_uniform(np.random.default_rng(0).integers(
        0, 2**32, 200_000, dtype=np.uint32)))
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01


def coupled_game(n=24, seed=4):
    """Vehicles close enough to interact, near all three obstacle kinds."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.8, 0.8, (n, 3)) + np.array([0.0, 0.0, -1.0])
    obs = [Sphere((0.0, 0.0, -1.0), 0.3), Cylinder((0.7, 0.7), 0.2, -3.0, 0.0),
           Box((-0.9, -0.9, -1.4), (-0.5, -0.3, -0.8))]
    g = FormationGame(p, rng.normal(0, 0.3, (n, 3)), p + rng.normal(0, 0.3, (n, 3)), obs,
                      params=GameParams(eta3=40.0, eta4=40.0, d_sep=0.5))
    assert len(g.pairs) > n and g.near_obstacle.sum() > 5
    return g


@pytest.mark.parametrize("method,mode", [("ivya-nash", "per-vehicle"), ("ivya-nash", "joint"),
                                         ("ga", "per-vehicle"), ("ipso", "joint")])
def test_compiled_path_equals_numpy_path(monkeypatch, method, mode):
    g = coupled_game()
    fast = solve(g, method, np.random.default_rng(8), mode=mode, iterations=40)
    monkeypatch.setattr(game_module, "ACCEL", False)
    ref = solve(g, method, np.random.default_rng(8), mode=mode, iterations=40)
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.history, ref.history, rtol=1e-12)
    assert fast.nfev == ref.nfev and fast.nit == ref.nit
    assert fast.nash_gap == pytest.approx(ref.nash_gap, rel=1e-6, abs=1e-12)


@pytest.mark.parametrize("block_words", [None, 6000])
def test_ivya_c_rounds_in_one_call_equal_the_block_driver(monkeypatch, block_words):
    # solve() runs per-vehicle IVYA-C's rounds in one compiled call on all their words;
    # the driver, block by block (more words than ROUNDS_WORDS), gives the same bits, also
    # where a round spans several draw blocks (6000 words: blocks of two generations).
    if block_words is not None:
        monkeypatch.setattr(solver_base, "BLOCK_WORDS", block_words)
    g = coupled_game()
    warm = g.free_response()
    runs = []
    for limit in (ivya_module.ROUNDS_WORDS, 0):
        monkeypatch.setattr(ivya_module, "ROUNDS_WORDS", limit)
        runs.append([solve(g, "ivya-nash", np.random.default_rng(8), iterations=30,
                           warm_start=w) for w in (None, warm)])
    for one, ref in zip(*runs, strict=True):
        np.testing.assert_array_equal(one.x, ref.x)
        np.testing.assert_array_equal(one.history, ref.history)
        np.testing.assert_array_equal(one.round_potential, ref.round_potential)
        assert (one.fun, one.nfev, one.nit, one.nash_gap) == (ref.fun, ref.nfev, ref.nit,
                                                              ref.nash_gap)


@pytest.mark.parametrize("n,warm,rounds", [(24, False, None), (24, True, 3), (1, False, 1),
                                          (5, True, 7)])
def test_ivya_c_whole_solve_in_one_call_equals_the_driver(n, warm, rounds):
    # solve() from the start runs the first population, the start's Phi, every round and
    # the rounds' Phi in one compiled call (kernels.ivya_c_solve); started by hand first,
    # the driver builds the population (_init) and runs the rounds (ivya_c_rounds): the
    # same bits, and the generator left in the same state.
    g = coupled_game(n=24, seed=4) if n == 24 else tick_game(n, np.random.default_rng(n))
    kw = dict(iterations=30, rounds=rounds,
              warm_start=g.free_response() if warm else None)
    ra, rb = np.random.default_rng(8), np.random.default_rng(8)
    one = make_solver(g, "ivya-nash", ra, **kw).solve()
    s = make_solver(g, "ivya-nash", rb, **kw)
    s._start()
    ref = s.solve()
    np.testing.assert_array_equal(one.x, ref.x)
    np.testing.assert_array_equal(one.history, ref.history)
    np.testing.assert_array_equal(one.round_potential, ref.round_potential)
    assert (one.fun, one.nfev, one.nit, one.nash_gap, one.rounds) == (
        ref.fun, ref.nfev, ref.nit, ref.nash_gap, ref.rounds)
    assert ra.bit_generator.state == rb.bit_generator.state


def test_ivya_c_whole_solve_needs_pcg64_and_no_spread():
    # Another bit generator or the spread term: the driver runs it (same bits as stepping).
    g = tick_game(6, np.random.default_rng(1), params=GameParams(spread=0.3))
    for params_game, rng in ((g, np.random.default_rng(3)),
                             (tick_game(6, np.random.default_rng(1)),
                              np.random.Generator(np.random.MT19937(3)))):
        a = solve(params_game, "ivya-nash", rng, iterations=9)
        rng2 = (np.random.default_rng(3) if type(rng.bit_generator) is np.random.PCG64
                else np.random.Generator(np.random.MT19937(3)))
        s = make_solver(params_game, "ivya-nash", rng2, iterations=9)
        for _ in range(9):
            s.step()
        b = s.result()
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.history, b.history)


def test_ivya_c_threads_do_not_change_the_result():
    # 300 vehicles x 20 x 10 generations per round: enough work to take the parallel loop.
    g = tick_game(300, np.random.default_rng(2))
    one = solve(g, "ivya-nash", np.random.default_rng(3), iterations=40, compute_gap=False)
    two = solve(g, "ivya-nash", np.random.default_rng(3), iterations=40, compute_gap=False,
                threads=2)
    np.testing.assert_array_equal(one.x, two.x)
    np.testing.assert_array_equal(one.history, two.history)
    with pytest.raises(ValueError, match="threads"):
        solve(g, "ivya-nash", threads=-1)


def test_compiled_raw_words_are_the_generators_stream(monkeypatch):
    # PCG64 through the compiled step: the same outputs and the same state after, also
    # with a half-used 32-bit buffer in the generator and into a reused, larger buffer.
    a, b = np.random.default_rng([5, 3]), np.random.default_rng([5, 3])
    a.integers(0, 10, 3, dtype=np.int32)
    b.integers(0, 10, 3, dtype=np.int32)
    buf = np.zeros(2000, dtype=np.uint64)
    for count in (0, 1, 7, 1000, 1999):
        np.testing.assert_array_equal(raw_words(a.bit_generator, count, buf),
                                      b.bit_generator.random_raw(count))
    assert a.bit_generator.state == b.bit_generator.state
    np.testing.assert_array_equal(a.integers(0, 10, 5, dtype=np.int32),
                                  b.integers(0, 10, 5, dtype=np.int32))
    assert a.random() == b.random()
    # any other bit generator, or the numpy path: random_raw itself
    c, d = np.random.Generator(np.random.MT19937(4)), np.random.Generator(np.random.MT19937(4))
    np.testing.assert_array_equal(raw_words(c.bit_generator, 9),
                                  d.bit_generator.random_raw(9))
    monkeypatch.setattr(game_module, "ACCEL", False)
    np.testing.assert_array_equal(raw_words(a.bit_generator, 9),
                                  b.bit_generator.random_raw(9))
