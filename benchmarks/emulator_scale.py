"""How many emulated vehicles one core carries: achieved LOCAL_POSITION_NED rate and CPU share.

Starts ``python -m sitl`` as a separate process for fleets of 50, 100 and 200 vehicles at
the default stream rates, listens on every vehicle's port, counts LOCAL_POSITION_NED per
vehicle from the raw MAVLink 2 header (no decoding, so the listener stays cheap) over a
fixed wall-clock window, and reads the emulator's own CPU share from its stats file.

A fleet of more than 254 vehicles is several MAVLink networks (``--networks K``, default
ceil(N/254), as ``python -m sitl`` splits it), each numbering its vehicles from system id
1: a vehicle is then counted by (network, system id), the network being the one of the
port the frame arrived on (vehicle i sends to BASE_PORT + i, so network k is the port
range of its vehicles); the header's system id alone would merge vehicle 1 of every network.

    .venv/bin/python benchmarks/emulator_scale.py [--sizes 50 100 200] [--seconds 10]
                                                  [--networks K]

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

from commander.link.ids import vehicle_id, vehicle_name
from commander.swarm import free_port_base
from sitl.fleet import network_layout

LPN = 32  # LOCAL_POSITION_NED

Vehicle = tuple[int, int]
"""(network, system id)."""


class Counting(asyncio.DatagramProtocol):
    """Counts LOCAL_POSITION_NED by (network, header system id) on one port of ``network``;
    ``heard`` collects every vehicle seen, window open or not."""

    def __init__(self, counts: Counter, window: list[bool], network: int = 0,
                 heard: set[Vehicle] | None = None):
        self.counts = counts
        self.window = window
        self.network = network
        self.heard = heard if heard is not None else set()

    def datagram_received(self, data: bytes, addr) -> None:
        # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit LE)
        if len(data) >= 10 and data[0] == 0xFD \
                and data[7] | (data[8] << 8) | (data[9] << 16) == LPN:
            key = (self.network, data[5])
            if self.window[0]:
                self.counts[key] += 1
            self.heard.add(key)


def fleet_layout(n: int, networks: int | None = None) -> list[Vehicle]:
    """(network, system id) of each vehicle, as ``python -m sitl -n N --networks K`` numbers
    them; ValueError naming ``--networks`` (or the size) when the split cannot be made."""
    try:
        return network_layout(n, networks)
    except ValueError as e:
        raise ValueError(f"--networks {networks}: {e}" if networks is not None
                         else f"--sizes {n}: {e}") from None


def rates(counts: Counter, layout: list[Vehicle], elapsed: float) -> list[float]:
    """LOCAL_POSITION_NED per second of each vehicle of ``layout``, in its order."""
    return [counts.get(v, 0) / elapsed for v in layout]


async def measure(n: int, seconds: float, warmup: float, networks: int | None = None,
                  start_timeout: float = 60.0) -> dict:
    """Run the emulator with ``n`` vehicles; the window opens ``warmup`` s after every
    vehicle has been heard (RuntimeError naming the silent ones after ``start_timeout``)."""
    layout = fleet_layout(n, networks)
    base = free_port_base(n)
    loop = asyncio.get_running_loop()
    counts: Counter = Counter()
    heard: set[Vehicle] = set()
    window = [False]
    transports = []
    for i, (net, _) in enumerate(layout):
        t, _ = await loop.create_datagram_endpoint(
            lambda net=net: Counting(counts, window, net, heard),
            local_addr=("127.0.0.1", base + i))
        transports.append(t)
    stats_file = tempfile.NamedTemporaryFile(suffix=".json", delete=False).name
    split = ["--networks", str(networks)] if networks is not None else []
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base),
        "--bind-port", "0", "--quiet", "--stats", stats_file, *split,
        env={**os.environ, "PX4_SIM_SPEED_FACTOR": "1"})
    try:
        deadline = loop.time() + start_timeout
        while len(heard) < n and loop.time() < deadline and proc.returncode is None:
            await asyncio.sleep(0.05)
        if len(heard) < n:
            silent = [vehicle_name(vehicle_id(net, s)) for net, s in layout
                      if (net, s) not in heard]
            raise RuntimeError(f"{len(silent)} of {n} emulated vehicles not heard within "
                               f"{start_timeout:g} s: {', '.join(silent[:10])}"
                               + (" ..." if len(silent) > 10 else ""))
        await asyncio.sleep(warmup)
        window[0] = True
        t0 = time.perf_counter()
        await asyncio.sleep(seconds)
        window[0] = False
        elapsed = time.perf_counter() - t0
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
        await proc.wait()
        for t in transports:
            t.close()
    with open(stats_file, encoding="utf-8") as f:
        stats = json.load(f)
    os.unlink(stats_file)
    r = rates(counts, layout, elapsed)
    return {
        "vehicles": n,
        "networks": layout[-1][0] + 1,
        "lpn_hz_min": min(r),
        "lpn_hz_median": statistics.median(r),
        "cpu_share": stats["cpu_share"],
        "overruns": stats["overruns"],
        "sim_time": stats["sim_time"],
    }


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--seconds", type=float, default=10.0, help="measurement window [s]")
    ap.add_argument("--warmup", type=float, default=3.0,
                    help="seconds after every vehicle is heard before the window opens")
    ap.add_argument("--networks", type=int, default=None, metavar="K",
                    help="MAVLink networks the emulator splits each fleet into (default "
                         "ceil(N/254), as python -m sitl)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args()
    for n in args.sizes:
        try:
            fleet_layout(n, args.networks)
        except ValueError as e:
            ap.error(str(e))
    if args.seconds <= 0:
        ap.error(f"--seconds {args.seconds:g}: must be > 0")
    rows = []
    print(f"{'vehicles':>8} {'networks':>8} {'LPN Hz min':>10} {'LPN Hz median':>13} "
          f"{'CPU % of a core':>15} {'overruns':>8}")
    for n in args.sizes:
        r = await measure(n, args.seconds, args.warmup, args.networks)
        rows.append(r)
        print(f"{n:>8} {r['networks']:>8} {r['lpn_hz_min']:>10.1f} {r['lpn_hz_median']:>13.1f} "
              f"{100 * r['cpu_share']:>15.1f} {r['overruns']:>8}", flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    asyncio.run(main())
