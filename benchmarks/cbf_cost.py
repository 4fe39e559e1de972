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

``--root DIR`` times another checkout (imported instead of this one, as in
``benchmarks/sim_speed.py``). ``--against DIR`` also times the ``commander/cbf.py`` of DIR
(only that file; the rest of the project is the root's) on the same states in the same
run, its calls interleaved with the root's so that both see the same load, and prints the
ratio of the medians; ``--repeat K`` runs every case K times, interleaved case by case.

    .venv/bin/python benchmarks/cbf_cost.py [--sizes 20 100 1000] [--seconds 1.0]
                                            [--budget MS] [--root DIR] [--against DIR]
                                            [--repeat K]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if "--root" in sys.argv[:-1]:  # before the project is imported: which checkout to time
    ROOT = Path(sys.argv[sys.argv.index("--root") + 1]).resolve()
sys.path.insert(0, str(ROOT))

from commander.avoidance import sat  # noqa: E402
from commander.cbf import cbf_filter  # noqa: E402
from commander.controller import separation_filter  # noqa: E402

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
    (t, out), = timed_together([fn], seconds)
    return t, out


def timed_together(fns: list, seconds: float) -> list[tuple[np.ndarray, object]]:
    """``timed`` of several functions at once, their calls interleaved (the order
    alternating) so that a change in the machine's load falls on all of them alike."""
    outs = [fn() for fn in fns]  # warm-up
    times: list[list[float]] = [[] for _ in fns]
    start = time.perf_counter()
    k = 0
    while k < 3 or (time.perf_counter() - start < seconds and k < 2000):
        for m in range(len(fns))[:: 1 if k % 2 else -1]:
            t0 = time.perf_counter()
            outs[m] = fns[m]()
            times[m].append(time.perf_counter() - t0)
        k += 1
    return [(np.array(t) * 1e6, out) for t, out in zip(times, outs, strict=True)]


def load_cbf(tree: Path):
    """``cbf_filter`` of the ``commander/cbf.py`` of another checkout (its imports from the
    rest of the project resolve to this run's)."""
    spec = importlib.util.spec_from_file_location("cbf_against",
                                                  Path(tree) / "commander" / "cbf.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while defined
    spec.loader.exec_module(module)
    return module.cbf_filter


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 100, 1000])
    ap.add_argument("--seconds", type=float, default=1.0, help="time budget per case [s]")
    ap.add_argument("--budget", type=float, default=None,
                    help="the CBF's time budget per call [ms] (default: none)")
    ap.add_argument("--root", type=Path, default=ROOT,
                    help="checkout to time (default: this one)")
    ap.add_argument("--against", type=Path, default=None,
                    help="also time this checkout's commander/cbf.py, interleaved")
    ap.add_argument("--repeat", type=int, default=1, help="runs of every case")
    args = ap.parse_args()
    budget = None if args.budget is None else 1e-3 * args.budget
    filters = {"cbf": cbf_filter}
    if args.against is not None:
        filters["cbf against"] = load_cbf(args.against)
        print(f"cbf: {args.root}  cbf against: {args.against.resolve()}")

    head = (f"{'N':>5} {'state':>8} {'filter':>11} {'median us':>10} {'p90 us':>10} "
            f"{'QP share':>8} {'QPs/call':>8} {'constr':>7} {'changed':>7} {'slack':>5} "
            f"{'budget':>6}")
    print(head)
    print("-" * len(head))
    for n in args.sizes:
        for kind in ("flight", "dense", "crowded"):
            for _ in range(args.repeat):
                case(n, kind, filters, budget, args.seconds)


def case(n: int, kind: str, filters: dict, budget: float | None, seconds: float) -> None:
    """Time and print one fleet size and state: every CBF in ``filters`` (interleaved),
    the ratio of their medians, then the projection filter."""
    p, v, u = state(n, kind)
    calls: dict[str, list] = {name: [] for name in filters}

    def call(name: str):
        out = filters[name](p, v, u, tau=TAU, lookahead=LOOK, min_separation=D, v_max=1.0,
                            time_budget=budget)
        calls[name].append(out[1])
        return out

    results = timed_together([lambda name=name: call(name) for name in filters], seconds)
    medians = []
    for name, (t, (_, rep)) in zip(filters, results, strict=True):
        share = np.mean([r.qp_solved for r in calls[name]])
        rounds = np.mean([r.qp_rounds for r in calls[name]])
        stopped = np.mean([r.budget_exhausted for r in calls[name]])
        medians.append(np.median(t))
        print(f"{n:>5} {kind:>8} {name:>11} {np.median(t):>10.0f} "
              f"{np.percentile(t, 90):>10.0f} {share:>8.2f} {rounds:>8.1f} "
              f"{rep.constraints:>7} {rep.interventions:>7} {rep.infeasible:>5} "
              f"{stopped:>6.2f}")
    if len(medians) == 2:
        print(f"{n:>5} {kind:>8} {'ratio':>11} {medians[0] / medians[1]:>10.2f}")
    t, (_, hit) = timed(lambda: separation_filter(p, u, D, LOOK[1]), seconds)
    print(f"{n:>5} {kind:>8} {'projection':>11} {np.median(t):>10.0f} "
          f"{np.percentile(t, 90):>10.0f} {'':>8} {'':>8} {'':>7} "
          f"{int(hit.sum()):>7} {'':>5}")


if __name__ == "__main__":
    main()
