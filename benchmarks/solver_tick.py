"""Time per control tick of every solver and search mode, with the Nash gap it reaches.

A realistic tick: a grid formation (rows 1.2 m apart, 1 m between neighbours) following a
leader north at 0.3 m/s, every vehicle within ~5 cm of its slot (position noise), previous
commands near the leader's velocity, and one pillar just ahead of the front row. A tick is
building the FormationGame plus one solve (population 20, 100 iterations by default); the
Nash gap of the result is computed afterwards and timed separately (``gap_ms``), since the
commander does not need it to fly.

Each (method, mode, N) first runs one untimed tick: the compiled kernels load from
numba's disk cache (or compile, on a fresh checkout) on first use, once per process;
``first_ms`` reports that tick. ``--threads K`` passes ``threads=K`` to ivya-nash
(per-vehicle mode splits the vehicles over K threads; 1 = serial, the default).

    python benchmarks/solver_tick.py [--methods ivya-nash,ipso] [--sizes 20,100]
        [--repeats 7] [--threads 1] [--json FILE]

JSON: {method: {mode: {N: {"ms_p50", "ms_p90", "nash_gap", "gap_ms", "nfev",
"first_ms"}}}}.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from commander.game import FormationGame, GameParams
from commander.obstacles import Cylinder
from commander.solvers import REGISTRY, available, solve

DT = 0.05
SPEED = 0.3


def tick_problem(n: int, rng: np.random.Generator):
    """(positions, velocities, slots, obstacles) of one tick of an N-vehicle grid."""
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


def run(method: str, mode: str, n: int, repeats: int, population: int, iterations: int,
        seed: int, threads: int = 1) -> dict:
    times, gap_times, gaps, nfev = [], [], [], 0
    options = {"threads": threads} if method == "ivya-nash" else {}
    p, v, slots, obs = tick_problem(n, np.random.default_rng([seed, n, repeats]))
    t0 = time.perf_counter()
    game = FormationGame(p, v, slots, obs, dt=DT, params=GameParams())
    res = solve(game, method, np.random.default_rng(seed), population=population,
                iterations=iterations, mode=mode, **options)
    first = (time.perf_counter() - t0) * 1e3
    for r in range(repeats):
        rng = np.random.default_rng([seed, n, r])
        p, v, slots, obs = tick_problem(n, rng)
        t0 = time.perf_counter()
        game = FormationGame(p, v, slots, obs, dt=DT, params=GameParams())
        res = solve(game, method, np.random.default_rng([seed, r]), population=population,
                    iterations=iterations, mode=mode, compute_gap=False, **options)
        t1 = time.perf_counter()
        gaps.append(game.nash_gap(res.x))
        t2 = time.perf_counter()
        times.append((t1 - t0) * 1e3)
        gap_times.append((t2 - t1) * 1e3)
        nfev = res.nfev
    return {"ms_p50": float(np.percentile(times, 50)), "ms_p90": float(np.percentile(times, 90)),
            "nash_gap": float(np.median(gaps)), "gap_ms": float(np.median(gap_times)),
            "nfev": int(nfev), "first_ms": first}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default=",".join(available()))
    ap.add_argument("--modes", default="joint,per-vehicle")
    ap.add_argument("--sizes", default="20,100,500,1000")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--population", type=int, default=20)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    out: dict = {}
    print(f"{'method':10s} {'mode':12s} {'N':>5s} {'ms_p50':>9s} {'ms_p90':>9s} "
          f"{'nash_gap':>10s} {'gap_ms':>8s} {'nfev':>6s} {'first_ms':>9s}")
    for method in args.methods.split(","):
        spec = REGISTRY[method]
        modes = [m for m in args.modes.split(",") if m in spec.modes] or [spec.default_mode]
        for mode in modes:
            for n in sizes:
                row = run(method, mode, n, args.repeats, args.population, args.iterations,
                          args.seed, args.threads)
                out.setdefault(method, {}).setdefault(mode, {})[n] = row
                print(f"{method:10s} {mode:12s} {n:5d} {row['ms_p50']:9.2f} "
                      f"{row['ms_p90']:9.2f} {row['nash_gap']:10.3g} {row['gap_ms']:8.2f} "
                      f"{row['nfev']:6d} {row['first_ms']:9.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
