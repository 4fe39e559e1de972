"""Cost of one ``sitl.physics.step`` call against fleet size, in this tree and another.

    git worktree add ../before <commit>                        # the checkout to compare
    python benchmarks/physics_speed.py --other ../before
    python benchmarks/physics_speed.py --sizes 20 100 --rounds 7

Each round times this tree and the other one in fresh processes, alternately (the two
share a noisy machine), and the table gives the median over rounds of each process's own
median time per call, and their ratio. One call is ``dt = 0.05`` s (one 20 Hz tick: 3
substeps of 1/60 s) for N vehicles of the paper mission's physics (downwash on, gusts
on) on a grid 1 m apart, a quarter of them stacked 0.5 m above another so that the
downwash has pairs to push, a few on the ground with motors off; half track a position,
half a velocity. ``--reference`` times this tree's numpy reference path as well
(``IVYSWARM_NO_NUMBA=1``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, statistics, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from sitl import physics as ph

def setup(n):
    r = np.random.default_rng(n)
    side = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    pos = np.stack([idx // side * 1.0, idx % side * 1.0, np.full(n, -2.0)], axis=1)
    stack = idx[: n // 4] * 4 % n
    pos[stack, :2] = pos[(stack + 1) % n, :2] + 0.1
    pos[stack, 2] = -2.5
    ground = np.zeros(n)
    off = idx % 10 == 9
    pos[off, 2] = 0.0
    s = ph.State(pos=pos, vel=r.normal(0, 0.3, (n, 3)) * ~off[:, None], yaw=r.uniform(-3, 3, n),
                 acc=np.zeros((n, 3)), ground_z=ground, gust=np.zeros((n, 3)))
    pos_sp = np.where((idx % 2 == 0)[:, None], pos + r.normal(0, 0.5, (n, 3)), np.nan)
    cmd = ph.Command(vel_sp=np.where(np.isnan(pos_sp), r.normal(0, 1, (n, 3)), 0.0),
                     pos_sp=pos_sp, yaw_sp=np.full(n, 0.3), yaw_rate_sp=np.zeros(n),
                     motors_on=~off)
    p = ph.PhysicsParams(downwash_radius=0.3, downwash_depth=1.5, downwash_accel=2.0,
                         gust_sigma=0.3)
    return s, cmd, p

out = {}
for n in json.loads(sys.argv[2]):
    s, cmd, p = setup(n)
    rng = np.random.default_rng(0)
    for _ in range(3):
        ph.step(s, cmd, 0.05, p, rng)  # compile / warm up
    reps = max(5, int(2000 / n))
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        for _ in range(reps):
            ph.step(s, cmd, 0.05, p, rng)
        times.append((time.perf_counter() - t0) / reps * 1e3)
    out[n] = statistics.median(times)
print(json.dumps(out))
"""


def run(root: Path, sizes: list[int], env: dict[str, str] | None = None) -> dict[int, float]:
    res = subprocess.run([sys.executable, "-c", CHILD, str(root), json.dumps(sizes)],
                         check=True, capture_output=True, text=True,
                         env={**os.environ, **(env or {})})
    return {int(k): v for k, v in json.loads(res.stdout.strip().splitlines()[-1]).items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--other", type=Path, required=True,
                    help="the other checkout (e.g. a git worktree of an older commit)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 100, 1000])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reference", action="store_true",
                    help="also time this tree with IVYSWARM_NO_NUMBA=1")
    args = ap.parse_args()
    trees = {"this": (ROOT, None), "other": (args.other.resolve(), None)}
    if args.reference:
        trees["this, numpy"] = (ROOT, {"IVYSWARM_NO_NUMBA": "1"})
    runs: dict[str, list[dict[int, float]]] = {name: [] for name in trees}
    for _ in range(args.rounds):
        for name, (root, env) in trees.items():
            runs[name].append(run(root, args.sizes, env))
    print(f"ms per physics.step(dt=0.05) call, median of {args.rounds} alternating rounds")
    print(f"this:  {ROOT}\nother: {args.other.resolve()}")
    head = f"{'N':>6} {'other':>10} {'this':>10} {'other/this':>11}"
    if args.reference:
        head += f" {'this, numpy':>12}"
    print(head)
    for n in args.sizes:
        med = {name: statistics.median(r[n] for r in rs) for name, rs in runs.items()}
        ratio = med["other"] / med["this"]
        line = f"{n:>6} {med['other']:>10.4f} {med['this']:>10.4f} {ratio:>10.1f}x"
        if args.reference:
            line += f" {med['this, numpy']:>12.4f}"
        print(line)


if __name__ == "__main__":
    main()
