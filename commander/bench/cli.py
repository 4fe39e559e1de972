"""``swarm bench`` arguments and their dispatch (``commander.cli`` parses, this runs)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from .conditions import (
    CONVERGENCE_METHODS,
    DEFAULT_OUT,
    SCENARIOS,
    SEED_BASE,
    TABLE2_METHODS,
    TABLE3_METHODS,
    TABLE3_SCENARIOS,
)
from .faults import FAULT_SEEDS, FaultConfig, ProfileError, exit_status, fault_campaign
from .report import write_json
from .tables import BenchConfig, table2, table3
from .tick_convergence import convergence
from .tick_timing import solver_timing


def main(args: Any) -> int:
    """Run ``swarm bench WHAT`` from parsed arguments; prints the Markdown it writes."""
    default_seeds(args)
    what = args.what
    out = None if getattr(args, "no_out", False) else Path(args.out)
    cmd = command_line(args)
    if what in ("table2", "table3"):
        overrides = {k: v for k, v in (("iterations", args.iterations),
                                       ("time_limit", args.time_limit)) if v is not None}
        cfg = BenchConfig(
            seeds=args.seeds, seed_base=args.seed_base,
            methods=tuple(args.methods) if args.methods else
            (TABLE2_METHODS if what == "table2" else TABLE3_METHODS),
            scenarios=tuple(args.mission) if args.mission else
            (SCENARIOS if what == "table2" else TABLE3_SCENARIOS),
            out=out, json_path=Path(args.json) if args.json else
            (out / f"{what}.json" if out is not None else None),
            workers=args.workers, scheduler=args.scheduler, quiet=args.quiet,
            figures=not args.no_figures,
            overrides=overrides)
        data = table2(cfg, cmd) if what == "table2" else table3(cfg, cmd)
        print(data["markdown"])
        return 0
    if what == "convergence":
        data = convergence(args.mission[0] if args.mission else "paper_20", seeds=args.seeds,
                           modes=args.modes.split(","),
                           problems=args.problems, methods=args.methods or CONVERGENCE_METHODS,
                           out=out, iterations=args.iterations, quiet=args.quiet,
                           workers=args.workers, scheduler=args.scheduler)
        if args.json:
            write_json(Path(args.json), data)
        if out is not None:
            print((out / "convergence.md").read_text())
        return 0
    if what == "solver":
        if args.scheduler is not None:
            # Ticks timed side by side on shared cores would time each other.
            print("swarm bench solver times every tick in this process; it takes no "
                  "--scheduler", file=sys.stderr)
            return 2
        data = solver_timing(methods=args.methods or None, modes=args.modes.split(","),
                             sizes=[int(s) for s in args.sizes.split(",")],
                             repeats=args.repeats, out=out, quiet=args.quiet)
        if args.json:
            write_json(Path(args.json), data)
        if out is not None:
            print((out / "solver.md").read_text())
        return 0
    if what == "faults":
        return _faults(args, out, cmd)
    raise ValueError(f"unknown bench {what!r}")


def _faults(args: Any, out: Path | None, cmd: str) -> int:
    """``swarm bench faults``: exit 1 if any run had a contact, 2 on bad input."""
    from commander.mission import MissionError

    if args.methods and len(args.methods) > 1:
        print("swarm bench faults: --methods: one solver at a time (got "
              f"{' '.join(args.methods)})", file=sys.stderr)
        return 2
    overrides = {k: v for k, v in (("iterations", args.iterations),
                                   ("time_limit", args.time_limit)) if v is not None}
    cfg = FaultConfig(
        seeds=args.seeds, seed_base=args.seed_base,
        missions=tuple(args.mission) if args.mission else SCENARIOS,
        profiles=args.profiles, profile_file=args.profile_file,
        method=args.methods[0] if args.methods else None,
        out=out, json_path=Path(args.json) if args.json else None,
        workers=args.workers, scheduler=args.scheduler, quiet=args.quiet,
        overrides=overrides, fresh=args.fresh)
    try:
        data = fault_campaign(cfg, cmd)
    except (ProfileError, MissionError) as e:
        print(f"swarm: bench faults: {e}", file=sys.stderr)
        return 2
    print(data["markdown"])
    return exit_status(data)


def add_arguments(p: Any) -> None:
    """The ``swarm bench`` arguments (kept here so the CLI stays a thin parser)."""
    p.add_argument("what", choices=["table2", "table3", "convergence", "solver", "faults"],
                   help="table2 / table3: the paper's tables; convergence: Figure 9; "
                        "solver: per-tick timing; faults: fault campaigns (exit 1 if any "
                        "run had a contact)")
    p.add_argument("--seeds", type=int, default=None,
                   help="seeds per scenario (default 20; convergence: solver seeds, 10; "
                        f"faults: {FAULT_SEEDS} per mission and profile)")
    p.add_argument("--seed-base", type=int, default=SEED_BASE,
                   help=f"first seed (default {SEED_BASE})")
    p.add_argument("--methods", nargs="+", default=None, help="methods (registry names)")
    p.add_argument("--mission", nargs="+", default=None,
                   help="scenarios: names in missions/, YAML paths or random_obstacles")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="output directory")
    p.add_argument("--no-out", action="store_true", help="write nothing but --json")
    p.add_argument("--json", default=None, help="JSON file of every number (default "
                   "OUT/table2.json, OUT/table3.json, OUT/faults.json)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: one per core; 1: in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="table2, table3, convergence, faults: run on the Dask cluster whose "
                        "scheduler is at ADDRESS (e.g. tcp://10.0.0.5:8786, from `dask "
                        "scheduler` and `dask worker`) instead of a local one")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--iterations", type=int, default=None,
                   help="solver iterations (for quick checks only; committed results use 100)")
    p.add_argument("--time-limit", type=float, default=None, help="mission time limit [s]")
    p.add_argument("--problems", type=int, default=8, help="convergence: tick problems")
    p.add_argument("--sizes", default="20,100,500,1000", help="solver: vehicle counts")
    p.add_argument("--modes", default="joint,per-vehicle",
                   help="convergence, solver: search modes")
    p.add_argument("--repeats", type=int, default=3, help="solver: ticks per size")
    p.add_argument("--profiles", nargs="+", default=None, metavar="NAME",
                   help="faults: profiles to fly (default: defaults loss20 delay100 noise10 "
                        "loss20_delay100_noise10 delay150_loss30, or the --profile-file's "
                        "default; also gusts downwash dropouts false_landing link_cut "
                        "station_lag estimate_error px4_loop px4_loop_delay150_loss30; all: "
                        "every one)")
    p.add_argument("--fresh", action="store_true",
                   help="faults: fly every run again, even those the journal of an "
                        "interrupted campaign (OUT/faults.partial.jsonl) holds")
    p.add_argument("--profile-file", default=None, metavar="FILE",
                   help="faults: YAML file of more profiles (format: "
                        "benchmarks/faults/profiles.yaml)")


def command_line(args: Any) -> str:
    """The ``swarm bench`` command that reproduces a run with these arguments."""
    parts = ["swarm", "bench", args.what]
    if args.seeds != _default_seeds(args.what):
        parts += ["--seeds", str(args.seeds)]
    if args.seed_base != SEED_BASE:
        parts += ["--seed-base", str(args.seed_base)]
    for flag, value in (("--methods", args.methods), ("--mission", args.mission)):
        if value:
            parts += [flag, *value]
    if args.out != str(DEFAULT_OUT):
        parts += ["--out", args.out]
    for flag, value in (("--iterations", args.iterations), ("--time-limit", args.time_limit)):
        if value is not None:
            parts += [flag, f"{value:g}"]
    if args.what == "faults":
        if getattr(args, "profiles", None):
            parts += ["--profiles", *args.profiles]
        if getattr(args, "profile_file", None):
            parts += ["--profile-file", args.profile_file]
    return " ".join(parts)


def _default_seeds(what: str) -> int:
    return {"convergence": 10, "faults": FAULT_SEEDS}.get(what, 20)


def default_seeds(args: Any) -> None:
    """Fill the per-command default of --seeds."""
    if args.seeds is None:
        args.seeds = _default_seeds(args.what)
