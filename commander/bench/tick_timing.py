"""``swarm bench solver``: time per control tick of every solver and search mode, with
the Nash gap it reaches (``benchmarks/solver_tick.py`` is the same measurement as a
script with its own options).

A realistic tick: a grid formation (rows 1.2 m apart, 1 m between neighbours) following a
leader north at 0.3 m/s, every vehicle within ~5 cm of its slot (position noise), previous
commands near the leader's velocity, and one pillar just ahead of the front row. A tick is
building the FormationGame plus one solve (population 20, 100 iterations by default); the
game's weights and obstacle set are built before the clock starts, as the control tick
builds them once per mission (``FormationControl``); the
Nash gap of the result is computed afterwards and timed separately (``gap_ms``), since the
commander does not need it to fly.

Mode ``decoupled`` is per-vehicle mode as the control tick flies it
(``commander.tick.solve_decoupled``, mission ``solver.uncoupled: closed_form``): vehicles
with no other vehicle and no obstacle within reach take their closed-form best response
and the search runs on the rest (``coupled`` reports how many); ``per-vehicle`` searches
for every vehicle, the cost when every vehicle is coupled.

Each (method, mode, N) first runs one untimed tick: the compiled kernels load from
numba's disk cache (or compile, on a fresh checkout) on first use, once per process;
``first_ms`` reports that tick.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .conditions import BUDGET, DEFAULT_OUT, SEED_BASE
from .report import method_label, write_json
from .runner import Progress, machine_info

DT = 0.05
"""Control period of the tick problem [s]."""
SPEED = 0.3
"""Leader speed of the tick problem [m/s]."""


def tick_problem(n: int, rng: np.random.Generator):
    """(positions, velocities, slots, obstacles) of one tick of an N-vehicle grid."""
    from commander.obstacles import Cylinder

    cols = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    offsets = np.stack([-(idx // cols) * 1.2, (idx % cols - (cols - 1) / 2) * 1.0,
                        np.full(n, -2.0)], axis=1)  # leader frame = NED here (heading north)
    leader = np.array([10.0, 0.0, 0.0])
    vel = np.array([SPEED, 0.0, 0.0])
    slots = leader + vel * DT + offsets  # P_i(t + dt)
    positions = leader + offsets + rng.normal(0.0, 0.05, (n, 3))
    velocities = vel + rng.normal(0.0, 0.05, (n, 3))
    pillar = Cylinder((leader[0] + 0.65, 0.25), 0.3, -6.0, 0.0)  # ahead of the front row
    return positions, velocities, slots, [pillar]


def time_tick(method: str, mode: str, n: int, repeats: int, population: int, iterations: int,
              seed: int, threads: int = 1) -> dict:
    """One untimed tick (kernels load or compile), then ``repeats`` timed ticks of
    :func:`tick_problem` with N = ``n``: {ms_p50, ms_p90, nash_gap, gap_ms, nfev, first_ms}.

    ``threads`` goes to ivya-nash only (per-vehicle mode splits the vehicles over that many
    threads; 1 is serial, as the commander flies).
    """
    from commander.game import FormationGame, GameParams
    from commander.obstacles import ObstacleSet
    from commander.solvers import solve
    from commander.tick import solve_decoupled

    times, gap_times, gaps, nfev, coupled = [], [], [], 0, 0
    options = {"threads": threads} if method == "ivya-nash" else {}

    def one(game: FormationGame, rng: np.random.Generator, **extra) -> tuple[np.ndarray, int]:
        if mode == "decoupled":
            x, _, evals = solve_decoupled(game, method, rng, population=population,
                                          iterations=iterations, mode="per-vehicle",
                                          **extra, **options)
            return x, evals
        res = solve(game, method, rng, population=population, iterations=iterations,
                    mode=mode, **extra, **options)
        return res.x, res.nfev

    params = GameParams()
    p, v, slots, obs = tick_problem(n, np.random.default_rng([seed, n, repeats]))
    t0 = time.perf_counter()
    one(FormationGame(p, v, slots, obs, dt=DT, params=params), np.random.default_rng(seed))
    first = (time.perf_counter() - t0) * 1e3
    for r in range(repeats):
        rng = np.random.default_rng([seed, n, r])
        p, v, slots, obs = tick_problem(n, rng)
        obstacles = ObstacleSet(obs)
        t0 = time.perf_counter()
        game = FormationGame(p, v, slots, obstacles, dt=DT, params=params)
        x, nfev = one(game, np.random.default_rng([seed, r]), compute_gap=False)
        t1 = time.perf_counter()
        gaps.append(game.nash_gap(x))
        t2 = time.perf_counter()
        times.append((t1 - t0) * 1e3)
        gap_times.append((t2 - t1) * 1e3)
        coupled = int(game.coupled.sum())
    return {"ms_p50": float(np.percentile(times, 50)), "ms_p90": float(np.percentile(times, 90)),
            "nash_gap": float(np.median(gaps)), "gap_ms": float(np.median(gap_times)),
            "nfev": int(nfev), "first_ms": first, "coupled": coupled}


def timing_plan(methods: Sequence[str] | None, modes: Sequence[str],
                sizes: Sequence[int]) -> list[tuple[str, str, int]]:
    """(method, mode, N) in measuring order: every registered method when ``methods`` is
    empty; a method offering none of ``modes`` is measured in its default mode."""
    from commander.solvers import REGISTRY, available

    plan = []
    for method in list(methods or available()):
        spec = REGISTRY[method]
        offered = [m for m in modes if m in spec.modes
                   or (m == "decoupled" and "per-vehicle" in spec.modes)]
        for mode in offered or [spec.default_mode]:
            plan += [(method, mode, int(n)) for n in sizes]
    return plan


def solver_timing(*, methods: Sequence[str] | None = None,
                  modes: Sequence[str] = ("joint", "per-vehicle"),
                  sizes: Sequence[int] = (20, 100, 500, 1000), repeats: int = 3,
                  out: Path | None = DEFAULT_OUT, quiet: bool = False) -> dict:
    """Per-tick time of every solver and search mode for N vehicles (:func:`tick_problem`),
    budget population 20 x 100 iterations.

    Returns {method: {mode: {N: {ms_p50, ms_p90, nash_gap, gap_ms, nfev}}}} and writes
    ``solver.json`` / ``solver.md``.
    """
    plan = timing_plan(methods, modes, sizes)
    bar = Progress(len(plan), "solver", quiet)
    res: dict = {}
    t0 = time.perf_counter()
    for method, mode, n in plan:
        row = time_tick(method, mode, n, repeats, BUDGET["population"],
                        BUDGET["iterations"], SEED_BASE)
        res.setdefault(method, {}).setdefault(mode, {})[str(n)] = row
        bar.update(f"{method} {mode} N={n}")
    data = {"meta": {"sizes": list(sizes), "repeats": repeats, "budget": BUDGET,
                     "wall_time_s": time.perf_counter() - t0, "machine": machine_info()},
            "results": res}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "solver.json", data)
        lines = ["### Solver time per control tick", "",
                 f"Regenerate: `swarm bench solver`. One tick = building the game + one "
                 f"solve, population {BUDGET['population']} x {BUDGET['iterations']} "
                 f"iterations; median (p90) of {repeats} ticks [ms]; Nash gap of the "
                 "result (median).", "",
                 "| Method | Mode | " + " | ".join(f"N = {n}" for n in sizes) + " |",
                 "|---|---|" + "---:|" * len(sizes)]
        for method, by_mode in res.items():
            for mode, by_n in by_mode.items():
                cells = [f"{by_n[str(n)]['ms_p50']:.1f} ({by_n[str(n)]['ms_p90']:.1f}); "
                         f"gap {by_n[str(n)]['nash_gap']:.2g}" for n in sizes]
                lines.append(f"| {method_label(method)} | {mode} | " + " | ".join(cells) + " |")
        (out / "solver.md").write_text("\n".join(lines) + "\n")
    return data
