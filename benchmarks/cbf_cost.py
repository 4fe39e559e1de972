"""Cost of one call of the safety filters: the CBF programme (commander.cbf) and the older
projection filter (commander.controller.separation_filter), side by side.

Two states per fleet size N (20, 100, 1000 by default), vehicles on a square grid at 2 m
altitude:

* ``flight``: the grid at 2 m spacing, everyone flying the same 0.5 m/s formation
  velocity with small individual differences (the typical tick: nothing is close, the
  CBF takes its fast path and solves nothing);
* ``dense``: the grid at 0.7 m spacing (D = 0.5 m), random nominal commands up to 1 m/s
  and velocities half of them (many close pairs closing: the CBF solves its programme);
* ``crowded``: the same at 0.55 m spacing: some pairs are already closing too fast to be
  stopped (constraints that need slack, the hardest programmes).

Printed per case: median and p90 wall time per call [us], and for the CBF the share of
calls that solved a programme, programmes per call, candidate constraints, vehicles
changed, constraints that needed slack and the share of calls its time budget stopped.
Target: <= 1 ms at N = 20 with the programme.

``--budget MS`` gives the CBF that time budget per call (``cbf_filter(time_budget=)``,
the mission's ``controller.qp_time_budget``): the crowded states, whose programmes run
into OSQP's iteration cap without it, then stop at about the budget plus the set-up of
the rows and of the programme (commander.cbf, Time budget).

    .venv/bin/python benchmarks/cbf_cost.py [--sizes 20 100 1000] [--seconds 1.0]
                                            [--budget MS]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from commander.avoidance import sat
from commander.cbf import cbf_filter
from commander.controller import separation_filter

D = 0.5
TAU = 0.25
LOOK = (0.05, 0.3)


def state(n: int, kind: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p (n, 3) [m], v (n, 3) [m/s], u_nom (n, 3) [m/s]) of the named state."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side), [0.0]), -1).reshape(-1, 3)[:n]
    if kind == "flight":
        p = 2.0 * g + rng.normal(scale=0.05, size=(n, 3)) + np.array([0.0, 0.0, -2.0])
        u = sat(np.array([0.4, 0.3, 0.0]) + rng.normal(scale=0.05, size=(n, 3)), 1.0)
        return p, u.copy(), u
    spacing = 0.7 if kind == "dense" else 0.55
    p = spacing * g + rng.normal(scale=0.02, size=(n, 3)) + np.array([0.0, 0.0, -2.0])
    u = sat(rng.uniform(-1.0, 1.0, (n, 3)), 1.0)
    return p, 0.5 * u, u


def timed(fn, seconds: float) -> tuple[np.ndarray, object]:
    """Per-call wall times [us] over about ``seconds`` (at least 3 calls) and the last result."""
    out = fn()  # warm-up
    times = []
    start = time.perf_counter()
    while len(times) < 3 or (time.perf_counter() - start < seconds and len(times) < 2000):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return np.array(times) * 1e6, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 100, 1000])
    ap.add_argument("--seconds", type=float, default=1.0, help="time budget per case [s]")
    ap.add_argument("--budget", type=float, default=None,
                    help="the CBF's time budget per call [ms] (default: none)")
    args = ap.parse_args()
    budget = None if args.budget is None else 1e-3 * args.budget

    head = (f"{'N':>5} {'state':>8} {'filter':>10} {'median us':>10} {'p90 us':>10} "
            f"{'QP share':>8} {'QPs/call':>8} {'constr':>7} {'changed':>7} {'slack':>5} "
            f"{'budget':>6}")
    print(head)
    print("-" * len(head))
    for n in args.sizes:
        for kind in ("flight", "dense", "crowded"):
            p, v, u = state(n, kind)
            calls = []

            def cbf(p=p, v=v, u=u, calls=calls):
                out = cbf_filter(p, v, u, tau=TAU, lookahead=LOOK, min_separation=D,
                                 v_max=1.0, time_budget=budget)
                calls.append(out[1])
                return out

            t, (_, rep) = timed(cbf, args.seconds)
            share = np.mean([r.qp_solved for r in calls])
            rounds = np.mean([r.qp_rounds for r in calls])
            stopped = np.mean([r.budget_exhausted for r in calls])
            print(f"{n:>5} {kind:>8} {'cbf':>10} {np.median(t):>10.0f} "
                  f"{np.percentile(t, 90):>10.0f} {share:>8.2f} {rounds:>8.1f} "
                  f"{rep.constraints:>7} {rep.interventions:>7} {rep.infeasible:>5} "
                  f"{stopped:>6.2f}")
            t, (_, hit) = timed(lambda p=p, u=u: separation_filter(p, u, D, LOOK[1]),
                                args.seconds)
            print(f"{n:>5} {kind:>8} {'projection':>10} {np.median(t):>10.0f} "
                  f"{np.percentile(t, 90):>10.0f} {'':>8} {'':>8} {'':>7} "
                  f"{int(hit.sum()):>7} {'':>5}")


if __name__ == "__main__":
    main()
