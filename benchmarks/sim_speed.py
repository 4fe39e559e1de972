"""Speed of the in-process simulator: mission time against wall time (real-time factor).

    python benchmarks/sim_speed.py                       # paper mission, its default solver
    python benchmarks/sim_speed.py --methods             # every registry method
    python benchmarks/sim_speed.py --methods ipso apf --iterations 30 --json out.json
    python benchmarks/sim_speed.py --breakdown           # + where a tick's time goes
    python benchmarks/sim_speed.py --root ../other-tree  # time another checkout, same run
    python benchmarks/sim_speed.py --batch 8 --workers 2 # campaign throughput (simulate_batch)

The target is a real-time factor of at least 30 (a mission simulated 30x faster than it
would fly). Each figure is the wall time of one whole ``simulate`` call, measured around
it with ``time.perf_counter``; the simulation itself never reads a clock. One whole
untimed run of each method before the timed ones loads the compiled kernels, so that
one-off cost (numba's disk cache, seconds on a fresh install) is not in the figures: a
one-tick run would load only the kernels of the first tick, and the kernels of the first
coupled solve and of the first safety-filter programme (about 0.3 s from the cache) would
load inside the timed run.

``--breakdown`` flies one more run of the first method under ``cProfile`` and prints the
time per tick of each part of the loop (solver, game set-up, Nash gap, avoider, safety
filter, prediction, slots, physics, the simulated autopilots, the arrival judge, the own
time of the tick's and of the simulation loop's bodies, the rest). The profiler's own
overhead inflates the Python-heavy parts, so those figures are shares, not the wall times
of the table.

``--batch K`` flies seeds 0..K-1 of the first method in one ``simulate_batch`` call
(``--workers W`` processes) and prints the campaign's throughput: mission seconds flown
per wall second per worker process (with ``--workers`` at most the free cores, per core).
Each worker's first run also loads the compiled kernels, which is in that wall time.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import platform
import pstats
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if "--root" in sys.argv[:-1]:  # before the project is imported: which checkout to time
    ROOT = Path(sys.argv[sys.argv.index("--root") + 1]).resolve()
sys.path.insert(0, str(ROOT))

from commander.mission import load_mission  # noqa: E402
from commander.sim import simulate  # noqa: E402

try:  # a checkout from before batch mode (--root) has no simulate_batch
    from commander.sim import simulate_batch
except ImportError:  # pragma: no cover
    simulate_batch = None
from commander.solvers import available  # noqa: E402

TARGET_RTF = 30.0

PARTS = {  # part of the loop -> (file, function) whose cumulative time it is
    "solver": [("commander/solvers/__init__.py", "solve")],
    "game set-up": [("commander/game.py", "__init__")],
    "Nash gap": [("commander/game.py", "nash_gap")],
    "avoider": [("commander/avoidance.py", "movf")],
    "safety filter": [("commander/controller.py", "step")],
    "prediction": [("commander/prediction.py", name)  # plan: the three of a tick in one
                   for name in ("update", "predict", "predict_state", "safety_margin",
                                "uncertainty", "lead", "sent", "plan")],
    "slots": [("commander/formation.py", "slots")],
    "physics": [("sitl/physics.py", "step"), ("sitl/physics.py", "step_pieces"),
                ("sitl/physics.py", "measure")],
    "autopilots": [("commander/sim.py", name)
                   for name in ("advance", "command", "switch_times", "received", "land",
                                "quiet")],
    "arrival": [("commander/arrival.py", "update")],
}
OWN = {  # part of the loop -> (file, function) whose own time (callees excluded) it is
    "tick glue": ("commander/tick.py", "step"),
    "sim loop": ("commander/sim.py", "simulate"),
}


def breakdown(mission, method: str, overrides: dict) -> dict[str, float]:
    """ms per tick of each part of the loop (PARTS, OWN) in one profiled run, and the rest."""
    prof = cProfile.Profile()
    prof.enable()
    run = simulate(mission, seed=0, solver=method, **overrides)
    prof.disable()
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (cc, nc, tt, ct, callers)
    ticks = len(run.t)

    def part_of(key: tuple) -> str | None:
        path, _, name = key
        path = path.replace("\\", "/")
        for part, keys in PARTS.items():
            if any(path.endswith(f) and name == n for f, n in keys):
                return part
        return None

    cum: dict[str, float] = {}
    total = 0.0
    for key, (_, _, tt, ct, callers) in stats.items():
        path, _, name = key
        path = path.replace("\\", "/")
        if name == "simulate" and path.endswith("commander/sim.py"):
            total = ct
        part = part_of(key)
        if part is not None:  # less what a function of the same part called it for
            inner = sum(c[3] for k, c in callers.items() if part_of(k) == part)
            cum[part] = cum.get(part, 0.0) + ct - inner
        for part, (f, n) in OWN.items():
            if path.endswith(f) and name == n:
                cum[part] = cum.get(part, 0.0) + tt
    out = {part: 1e3 * cum.get(part, 0.0) / ticks for part in [*PARTS, *OWN]}
    out["rest"] = 1e3 * total / ticks - sum(out.values())
    out["total"] = 1e3 * total / ticks
    return out


def run_batch(mission, method: str, overrides: dict, k: int, workers: int) -> dict:
    """Fly seeds 0..k-1 in one simulate_batch call and print its throughput."""
    if simulate_batch is None:
        raise SystemExit(f"{ROOT} has no commander.sim.simulate_batch")
    t0 = time.perf_counter()
    runs = simulate_batch(mission, range(k), method, workers=workers, **overrides)
    wall = time.perf_counter() - t0
    flown = sum(r.mission_time for r in runs)
    out = {"method": method, "seeds": k, "workers": workers, "mission_time_s": flown,
           "wall_time_s": wall, "mission_s_per_wall_s": flown / wall,
           "mission_s_per_wall_s_per_core": flown / wall / workers,
           "completed": sum(bool(r.completed) for r in runs)}
    print(f"\nbatch ({method}, seeds 0..{k - 1}, {workers} worker{'s' * (workers > 1)}): "
          f"{flown:.1f} mission s in {wall:.1f} wall s = {flown / wall:.2f} mission s per "
          f"wall s, {flown / wall / workers:.2f} per core; {out['completed']}/{k} completed")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", default=str(ROOT / "missions" / "paper_20.yaml"))
    ap.add_argument("--methods", nargs="*", default=None,
                    help="methods to time (no names: every registry method); "
                         "default: the mission's solver only")
    ap.add_argument("--seeds", type=int, default=1, help="runs per method (seeds 0..k-1)")
    ap.add_argument("--iterations", type=int, default=None, help="override the solver budget")
    ap.add_argument("--population", type=int, default=None)
    ap.add_argument("--time-limit", type=float, default=None, help="override [s]")
    ap.add_argument("--no-gap", action="store_true",
                    help="skip the per-tick Nash gap (a diagnostic, not part of control)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--breakdown", action="store_true",
                    help="also profile one run: ms per tick of each part of the loop")
    ap.add_argument("--batch", type=int, default=0, metavar="K",
                    help="also fly seeds 0..K-1 in one simulate_batch call: throughput")
    ap.add_argument("--workers", type=int, default=1, help="processes of --batch")
    ap.add_argument("--root", type=Path, default=ROOT,
                    help="project checkout to import and time (default: this one)")
    args = ap.parse_args(argv)

    mission = load_mission(args.mission)
    if args.methods is None:
        methods = [mission.solver.name]
    else:
        methods = args.methods or available()
    overrides = {k: v for k, v in (("iterations", args.iterations),
                                   ("population", args.population),
                                   ("time_limit", args.time_limit)) if v is not None}
    if args.no_gap:
        overrides["nash_gap_every"] = 0
    budget = mission.with_overrides(**overrides).solver if overrides else mission.solver

    print(f"mission {mission.name}: {mission.n} vehicles, control {mission.controller.rate:g} Hz, "
          f"physics {mission.simulation.physics_rate:g} Hz, budget population "
          f"{budget.population} x {budget.iterations} iterations"
          f"{', no Nash gap' if args.no_gap else ''}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
          f"tree {ROOT}")
    head = (f"{'method':<10} {'mission s':>9} {'wall s':>8} {'RTF':>7} {'tick ms':>8} "
            f"{'solver p50':>10} {'p90':>7} {'done':>5} {'coll':>5} {'err cm':>7}")
    print(head)
    print("-" * len(head))
    rows = []
    for method in methods:  # load the compiled kernels (numba's disk cache) before timing
        simulate(mission, seed=0, solver=method, **overrides)
    for method in methods:
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            run = simulate(mission, seed=seed, solver=method, **overrides)
            wall = time.perf_counter() - t0
            m = run.metrics
            row = {
                "method": method,
                "seed": seed,
                "mission_time_s": run.mission_time,
                "wall_time_s": wall,
                "real_time_factor": run.mission_time / wall,
                "ticks": len(run.t),
                "tick_ms": wall / len(run.t) * 1e3,
                "solver_ms_p50": m["solver_ms_p50"],
                "solver_ms_p90": m["solver_ms_p90"],
                "completed": m["completed"],
                "collisions": m["collisions"],
                "terminal_error_mean_m": m["terminal_error_mean_m"],
            }
            rows.append(row)
            print(f"{method:<10} {row['mission_time_s']:>9.1f} {wall:>8.2f} "
                  f"{row['real_time_factor']:>6.1f}x {row['tick_ms']:>8.2f} "
                  f"{row['solver_ms_p50']:>10.2f} {row['solver_ms_p90']:>7.2f} "
                  f"{'yes' if row['completed'] else 'no':>5} {row['collisions']:>5} "
                  f"{100 * row['terminal_error_mean_m']:>7.1f}", flush=True)
    print()
    for method in methods:
        rtf = np.array([r["real_time_factor"] for r in rows if r["method"] == method])
        verdict = "meets" if rtf.mean() >= TARGET_RTF else "misses"
        spread = f" +- {rtf.std():.1f}" if len(rtf) > 1 else ""
        print(f"{method}: real-time factor {rtf.mean():.1f}x{spread} "
              f"({verdict} the {TARGET_RTF:g}x target)")
    batch = None
    if args.batch > 0:
        batch = run_batch(mission, methods[0], overrides, args.batch, args.workers)
    parts = None
    if args.breakdown:
        parts = breakdown(mission, methods[0], overrides)
        print(f"\nwhere a tick goes ({methods[0]}, seed 0, under cProfile), ms per tick:")
        for part, ms in parts.items():
            print(f"  {part:<14} {ms:7.2f}")
    if args.json:
        args.json.write_text(json.dumps({"mission": mission.name, "overrides": overrides,
                                         "no_gap": args.no_gap, "tree": str(ROOT),
                                         "runs": rows, "breakdown_ms": parts,
                                         "batch": batch}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
