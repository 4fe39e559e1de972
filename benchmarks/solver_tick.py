"""Time per control tick of every solver and search mode, with the Nash gap it reaches.

The measurement is :mod:`commander.bench.tick_timing` (the tick problem, one untimed tick
while the compiled kernels load, then the timed ticks), the same one ``swarm bench solver``
tabulates; this script prints it row by row with its own options. ``--threads K`` passes
``threads=K`` to ivya-nash (per-vehicle mode splits the vehicles over K threads; 1 =
serial, the default). Mode ``decoupled`` is per-vehicle mode as the control tick flies
it (vehicles nothing couples to take the closed form, the search runs on the others;
``coupled`` is how many); ``per-vehicle`` searches for every vehicle.

    python benchmarks/solver_tick.py [--methods ivya-nash,ipso] [--sizes 20,100]
        [--repeats 7] [--threads 1] [--json FILE]

JSON: {method: {mode: {N: {"ms_p50", "ms_p90", "nash_gap", "gap_ms", "nfev",
"first_ms", "coupled"}}}}.
"""

from __future__ import annotations

import argparse
import json

from commander.bench.tick_timing import time_tick, timing_plan
from commander.solvers import available
from commander.solvers.base import BUDGET


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default=",".join(available()))
    ap.add_argument("--modes", default="joint,per-vehicle,decoupled")
    ap.add_argument("--sizes", default="20,100,500,1000")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--population", type=int, default=BUDGET.population)
    ap.add_argument("--iterations", type=int, default=BUDGET.iterations)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    out: dict = {}
    print(f"{'method':10s} {'mode':12s} {'N':>5s} {'ms_p50':>9s} {'ms_p90':>9s} "
          f"{'nash_gap':>10s} {'gap_ms':>8s} {'nfev':>6s} {'first_ms':>9s} {'coupled':>7s}")
    for method, mode, n in timing_plan(args.methods.split(","), args.modes.split(","), sizes):
        row = time_tick(method, mode, n, args.repeats, args.population, args.iterations,
                        args.seed, args.threads)
        out.setdefault(method, {}).setdefault(mode, {})[n] = row
        print(f"{method:10s} {mode:12s} {n:5d} {row['ms_p50']:9.2f} "
              f"{row['ms_p90']:9.2f} {row['nash_gap']:10.3g} {row['gap_ms']:8.2f} "
              f"{row['nfev']:6d} {row['first_ms']:9.1f} {row['coupled']:7d}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
