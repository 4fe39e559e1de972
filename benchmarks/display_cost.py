"""What the live fleet table costs: drawing time per refresh, and the control loop's lateness.

Two figures:

1. Drawing time of one refresh (snapshot to terminal bytes, as ``Display.status`` does it)
   for fleets of 20 and 100 vehicles, on a 120x50 terminal (rows capped by its height, as
   in a run) and on a 120x200 one (every row drawn), with rich's ``Table`` for comparison
   (what the display does not use, and why).
2. Tick lateness (p50 / p99) and overruns of a 50 Hz asyncio loop that does what the
   mission loop does around the display (a tick's work, ``due`` with the idle time left,
   a snapshot, a drawing), without and with the table: the display's own effect, free of
   the emulator and the network.
3. The same for a real 50 Hz flight against the emulator in another process
   (``commander_scale.py``'s flight), without and with the table (``--no-flights`` skips
   it; at 100 vehicles the emulator needs a core of its own).

    .venv/bin/python benchmarks/display_cost.py [--sizes 20 100] [--seconds 15]
        [--tick-ms 3] [--no-flights] [--json FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import io
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import commander_scale  # beside this file (the script's directory is on sys.path)
import numpy as np
from rich.console import Console
from rich.table import Table

from commander.dialect.px4 import MODE_IDS, encode_custom_mode
from commander.failsafe import Status
from commander.swarm.display import Display, FleetSnapshot


def snapshot(n: int, rng: np.random.Generator) -> FleetSnapshot:
    status = np.full(n, Status.FORMATION)
    status[rng.choice(n, size=max(1, n // 20), replace=False)] = Status.RELEASED
    err = rng.uniform(0.0, 0.3, n)
    why = tuple("left OFFBOARD for POSCTL" if s == Status.RELEASED else "" for s in status)
    return FleetSnapshot(
        phase="mission", t=12.3, arrival_time=20.0, hold=1.0, sysid=np.arange(1, n + 1),
        custom_mode=np.full(n, encode_custom_mode(*MODE_IDS["OFFBOARD"])),
        armed=np.ones(n, dtype=bool), status=status, why=why,
        slot_error=np.where(status == Status.FORMATION, err, np.nan),
        on_slot=(status == Status.FORMATION) & (err < 0.2), link_age=rng.uniform(0, 0.1, n),
        link_loss=rng.uniform(0, 0.02, n), battery=rng.uniform(0.5, 1.0, n),
        min_separation=0.9, solver_ms=3.0, overruns=0, stale_timeout=1.0, low_battery=0.2)


def draw_ms(n: int, height: int, repeats: int = 30) -> tuple[float, float]:
    """(median, max) [ms] of one refresh through ``Display.status``."""
    snap = snapshot(n, np.random.default_rng(0))
    console = Console(file=io.StringIO(), force_terminal=True, width=120, height=height)
    d = Display("live", console=console)
    costs = []
    for k in range(repeats):
        d.status(k, snap)
        costs.append(d.cost * 1e3)
        console.file.seek(0)
        console.file.truncate()
    d.close()
    return statistics.median(costs), max(costs)


def rich_table_ms(n: int, repeats: int = 10) -> float:
    """Median [ms] of the same rows as a rich ``Table`` (every cell measured each time)."""
    snap = snapshot(n, np.random.default_rng(0))
    console = Console(file=io.StringIO(), force_terminal=True, width=120)
    costs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        t = Table()
        for c in ("sys", "mode", "armed", "formation", "slot err", "age s", "loss", "batt"):
            t.add_column(c)
        for i in range(n):
            t.add_row(str(i + 1), "OFFBOARD", "yes", snap.why[i] or "in formation",
                      f"{snap.slot_error[i]:.3f}", f"{snap.link_age[i]:.2f}",
                      f"{snap.link_loss[i]:.1%}", f"{snap.battery[i]:.0%}")
        console.print(t)
        costs.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(costs)


async def loop_lateness(n: int, table: bool, seconds: float, work_ms: float) -> dict:
    """A 50 Hz loop as ``SwarmRun.fly_mission`` paces it, with ``work_ms`` of computing per
    tick, drawing in the idle time after it; lateness of every tick [ms]."""
    snap = snapshot(n, np.random.default_rng(0))
    console = Console(file=open(os.devnull, "w"), force_terminal=True, width=120, height=50)
    d = Display("live", console=console) if table else Display("quiet")
    loop = asyncio.get_running_loop()
    dt = 0.02
    t0 = loop.time()
    late, overruns, k = [], 0, 0
    while k * dt < seconds:
        target = t0 + k * dt
        await asyncio.sleep(max(0.0, target - loop.time()))
        lateness = loop.time() - target
        late.append(lateness * 1e3)
        if lateness > dt:
            overruns += 1
            k = int((loop.time() - t0) / dt) + 1
            continue
        end = time.perf_counter() + work_ms / 1e3
        while time.perf_counter() < end:  # the tick's work (solver, link, recorder)
            pass
        idle = target + dt - loop.time()
        if d.due(time.monotonic(), idle):
            d.status(time.monotonic(), dataclasses.replace(snap, t=k * dt,
                                                           slot_error=snap.slot_error.copy()))
        k += 1
    d.close()
    return {"vehicles": n, "display": "table" if table else "none",
            "late_ms_p50": float(np.percentile(late, 50)),
            "late_ms_p99": float(np.percentile(late, 99)), "overruns": overruns,
            "ticks": len(late), "draws": d.draws}


async def flights(sizes: list[int], seconds: float, out: Path) -> list[dict]:
    rows = []
    for n in sizes:
        for display in ("quiet", "table"):
            r = await commander_scale.one(n, seconds, "apf", out, display)
            rows.append(r)
            print(f"{n:>8} {display:>7} {r['jitter_ms_p50']:>10.2f} {r['jitter_ms_p99']:>10.2f} "
                  f"{r['overruns']:>8} {r['draws']:>6} {r['ticks']:>6} "
                  f"{100 * r['commander_cpu']:>9.1f} {r['outcome']:>9}", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 100])
    ap.add_argument("--seconds", type=float, default=15.0, help="mission-loop length [s]")
    ap.add_argument("--tick-ms", type=float, default=3.0,
                    help="computing per tick of the paced loop [ms]")
    ap.add_argument("--no-flights", action="store_true")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    out: dict = {"draw": [], "flights": []}
    print(f"{'vehicles':>8} {'120x50 med ms':>13} {'max ms':>7} {'120x200 med ms':>14} "
          f"{'max ms':>7} {'rich Table ms':>13}")
    for n in args.sizes:
        med, mx = draw_ms(n, 50)
        med_all, mx_all = draw_ms(n, 200)
        tab = rich_table_ms(n)
        out["draw"].append({"vehicles": n, "ms_median": med, "ms_max": mx,
                            "ms_median_all_rows": med_all, "ms_max_all_rows": mx_all,
                            "rich_table_ms": tab})
        print(f"{n:>8} {med:>13.2f} {mx:>7.2f} {med_all:>14.2f} {mx_all:>7.2f} {tab:>13.1f}",
              flush=True)
    print(f"\n{'vehicles':>8} {'display':>7} {'late p50 ms':>11} {'late p99 ms':>11} "
          f"{'overruns':>8} {'draws':>6} {'ticks':>6}   (paced 50 Hz loop, {args.tick_ms:g} ms "
          "work per tick)")
    for n in args.sizes:
        for table in (False, True):
            r = asyncio.run(loop_lateness(n, table, args.seconds, args.tick_ms))
            out.setdefault("loop", []).append(r)
            print(f"{n:>8} {r['display']:>7} {r['late_ms_p50']:>11.2f} {r['late_ms_p99']:>11.2f} "
                  f"{r['overruns']:>8} {r['draws']:>6} {r['ticks']:>6}", flush=True)
    if not args.no_flights:
        print(f"\n{'vehicles':>8} {'display':>7} {'jit p50 ms':>10} {'jit p99 ms':>10} "
              f"{'overruns':>8} {'draws':>6} {'ticks':>6} {'cmdr CPU%':>9} {'outcome':>9}")
        with tempfile.TemporaryDirectory() as tmp:
            out["flights"] = asyncio.run(flights(args.sizes, args.seconds, Path(tmp)))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
