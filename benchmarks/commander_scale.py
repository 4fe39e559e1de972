"""How many vehicles the commander drives at 50 Hz: setpoint rate, tick jitter, CPU.

For fleets of 20, 50 and 100 vehicles the emulator runs as a separate process
(``python -m sitl``) and the commander flies a straight-line grid mission at a 50 Hz
control rate against it over UDP, exactly as it would fly real vehicles. Printed per
fleet: setpoints per vehicle per second (min / median), control-tick lateness p50 / p99
(the time between a tick's due time and its start), overruns, and the CPU share of the
commander process and of the emulator process.

    .venv/bin/python benchmarks/commander_scale.py [--sizes 20 50 100] [--solver apf]
        [--seconds 20] [--display quiet|table]

The default solver is ``apf`` (no game) so that the figures measure the commander and
its link; ``--solver ivya-nash`` measures the whole tick. Target: 100 vehicles at 50 Hz
with p99 jitter < 5 ms. ``--display table`` draws the live fleet table as in a terminal
(to a discarded 120x50 one), to see what drawing costs the loop.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from commander.mission import parse_mission
from commander.swarm import Display, RunOptions, SwarmRun, free_port_base


def grid_mission(n: int, seconds: float, solver: str) -> dict:
    # The grid must hold exactly n slots: the divisor of n nearest to its square root.
    cols = min((c for c in range(1, n + 1) if n % c == 0), key=lambda c: abs(c - math.sqrt(n)))
    rows = n // cols
    speed = 0.5
    return {
        "name": f"scale_{n}",
        "vehicles": {"count": n, "radius": 0.15,
                     "layout": {"type": "grid", "rows": rows, "columns": cols,
                                "spacing": 2.0}},
        "formations": [{"shape": "grid", "rows": rows, "columns": cols, "spacing": 2.0}],
        "leader": {"waypoints": [[0.0, 0.0], [speed * seconds, 0.0]], "speed": speed,
                   "altitude": 2.0},
        "solver": {"name": solver, "population": 20, "iterations": 100},
        "controller": {"rate": 50.0},
        "safety": {"min_vehicles": 1},
        "simulation": {"time_limit": seconds + 30.0},
        "recording": {"tlog": False, "plots": False},
    }


def table_display() -> Display:
    """The live table, drawn as to a 120x50 terminal whose output is thrown away."""
    from rich.console import Console

    console = Console(file=open(os.devnull, "w"), force_terminal=True, width=120, height=50)
    return Display("live", console=console)


async def one(n: int, seconds: float, solver: str, out: Path, display: str = "quiet") -> dict:
    mission = parse_mission(grid_mission(n, seconds, solver), source=f"scale_{n}")
    base = free_port_base(n)
    positions = out / f"positions_{n}.json"
    positions.write_text(json.dumps(mission.initial_positions().tolist()))
    stats_file = out / f"sitl_{n}.json"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base), "--bind-port",
        "0", "--positions", str(positions), "--quiet", "--stats", str(stats_file),
        "--param", "MIS_TAKEOFF_ALT=2.0",
        env={**os.environ, "PX4_SIM_SPEED_FACTOR": "1"})
    run = SwarmRun(mission, RunOptions(connect=[f"udpin://127.0.0.1:{base}+{n}"],
                                       display="quiet", out_dir=out, plots=False),
                   display=table_display() if display == "table" else None)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    result = await run.run()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    proc.send_signal(signal.SIGINT)
    await proc.wait()
    emu = json.loads(stats_file.read_text())
    timing = result.summary["timing"]
    rate = timing.get("setpoint_rate_hz") or {"min": 0.0, "median": 0.0}
    received = sum(v["setpoints"] for v in emu["vehicles"])
    return {
        "vehicles": n, "solver": solver, "outcome": result.outcome, "reason": result.reason,
        "setpoint_hz_min": rate["min"], "setpoint_hz_median": rate["median"],
        "jitter_ms_p50": timing["tick_jitter_ms_p50"],
        "jitter_ms_p99": timing["tick_jitter_ms_p99"], "overruns": timing["overruns"],
        "ticks": timing["mission_ticks"],
        "commander_cpu": cpu / wall, "emulator_cpu": emu["cpu_share"],
        "setpoints_sent": result.summary["link"]["setpoints"], "setpoints_received": received,
        "display": display, "draws": run.display.draws,
    }


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 100])
    ap.add_argument("--solver", default="apf")
    ap.add_argument("--seconds", type=float, default=20.0, help="mission-loop length [s]")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--keep", metavar="DIR", help="keep the run directories here")
    ap.add_argument("--display", choices=["quiet", "table"], default="quiet")
    args = ap.parse_args()
    rows = []
    print(f"{'vehicles':>8} {'solver':>9} {'sp Hz min':>9} {'sp Hz med':>9} "
          f"{'jit p50 ms':>10} {'jit p99 ms':>10} {'overruns':>8} {'cmdr CPU %':>10} "
          f"{'emu CPU %':>9} {'outcome':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep) if args.keep else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        for n in args.sizes:
            r = await one(n, args.seconds, args.solver, out, args.display)
            rows.append(r)
            print(f"{n:>8} {r['solver']:>9} {r['setpoint_hz_min']:>9.1f} "
                  f"{r['setpoint_hz_median']:>9.1f} {r['jitter_ms_p50']:>10.2f} "
                  f"{r['jitter_ms_p99']:>10.2f} {r['overruns']:>8} "
                  f"{100 * r['commander_cpu']:>10.1f} {100 * r['emulator_cpu']:>9.1f} "
                  f"{r['outcome']:>9}", flush=True)
            if r["outcome"] != "completed":
                print(f"         ({r['reason']})", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    asyncio.run(main())
