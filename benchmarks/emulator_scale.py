"""How many emulated vehicles one core carries: achieved LOCAL_POSITION_NED rate and CPU share.

Starts ``python -m sitl`` as a separate process for fleets of 50, 100 and 200 vehicles at
the default stream rates, listens on every vehicle's port, counts LOCAL_POSITION_NED per
system id from the raw MAVLink 2 header (no decoding, so the listener stays cheap) over a
fixed wall-clock window, and reads the emulator's own CPU share from its stats file.

    .venv/bin/python benchmarks/emulator_scale.py [--sizes 50 100 200] [--seconds 10]

Target: 100 vehicles at 50 Hz in real time using <= 60 % of one core.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from collections import Counter

from commander.swarm import free_port_base

LPN = 32  # LOCAL_POSITION_NED


class Counting(asyncio.DatagramProtocol):
    def __init__(self, counts: Counter, window: list[bool]):
        self.counts = counts
        self.window = window

    def datagram_received(self, data: bytes, addr) -> None:
        # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit LE)
        if self.window[0] and len(data) >= 10 and data[0] == 0xFD:
            if data[7] | (data[8] << 8) | (data[9] << 16) == LPN:
                self.counts[data[5]] += 1


async def measure(n: int, seconds: float, warmup: float) -> dict:
    base = free_port_base(n)
    loop = asyncio.get_running_loop()
    counts: Counter = Counter()
    window = [False]
    transports = []
    for i in range(n):
        t, _ = await loop.create_datagram_endpoint(lambda: Counting(counts, window),
                                                   local_addr=("127.0.0.1", base + i))
        transports.append(t)
    stats_file = tempfile.NamedTemporaryFile(suffix=".json", delete=False).name
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base),
        "--bind-port", "0", "--quiet", "--stats", stats_file,
        env={**os.environ, "PX4_SIM_SPEED_FACTOR": "1"})
    await asyncio.sleep(warmup)
    window[0] = True
    t0 = time.perf_counter()
    await asyncio.sleep(seconds)
    window[0] = False
    elapsed = time.perf_counter() - t0
    proc.send_signal(signal.SIGINT)
    await proc.wait()
    for t in transports:
        t.close()
    with open(stats_file, encoding="utf-8") as f:
        stats = json.load(f)
    os.unlink(stats_file)
    rates = [counts.get(sysid, 0) / elapsed for sysid in range(1, n + 1)]
    return {
        "vehicles": n,
        "lpn_hz_min": min(rates),
        "lpn_hz_median": statistics.median(rates),
        "cpu_share": stats["cpu_share"],
        "overruns": stats["overruns"],
        "sim_time": stats["sim_time"],
    }


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--seconds", type=float, default=10.0, help="measurement window [s]")
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args()
    rows = []
    print(f"{'vehicles':>8} {'LPN Hz min':>10} {'LPN Hz median':>13} {'CPU % of a core':>15} "
          f"{'overruns':>8}")
    for n in args.sizes:
        r = await measure(n, args.seconds, args.warmup)
        rows.append(r)
        print(f"{n:>8} {r['lpn_hz_min']:>10.1f} {r['lpn_hz_median']:>13.1f} "
              f"{100 * r['cpu_share']:>15.1f} {r['overruns']:>8}", flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    asyncio.run(main())
