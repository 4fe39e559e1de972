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
                                                  [--networks K] [--emulators K]
                                                  [--lean] [--setpoints HZ] [--fly]
                                                  [--sim-rate HZ]

Target: 100 vehicles at 50 Hz in real time using <= 60 % of one core.

The load of a large flight without the commander. ``--lean`` boots the emulator with the
streams the commander asks a large fleet for (``LEAN_RATES``: LOCAL_POSITION_NED at
``--position-rate``, HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE and ESTIMATOR_STATUS at
1 Hz, the rest off; ``commander.swarm.phases.LEAN_STREAMS``); the vehicles' own TIMESYNC
requests are left at the emulator's rate unless ``--vehicle-timesync HZ`` sets it, and
``--answer-timesync`` answers them as the commander does. ``--setpoints HZ`` makes the
listener also talk to every vehicle as the commander does, from the port it listens on:
a velocity setpoint (SET_POSITION_TARGET_LOCAL_NED, velocity only) to every vehicle at HZ,
a TIMESYNC request to each at 1 Hz (spread over the setpoint rounds) and the ground
station's HEARTBEAT at 1 Hz. The frames are encoded in one vectorised pass per round
(``Codec.encode_setpoints``) or once at start, and nothing received is decoded, so the
listener stays cheap. ``--fly`` also arms the vehicles and switches them to OFFBOARD
during the warm-up (pre-encoded commands, repeated every second; the setpoints climb at
0.5 m/s for the first seconds, then circle slowly), so that the autopilots fly offboard as
under the commander; the vehicles' last heartbeats say how many did.
``--emulators K`` deals the fleet's networks out to K emulator processes, whole networks
each, as ``benchmarks/commander_scale.py`` does; the CPU share is reported per process and
summed.

    .venv/bin/python benchmarks/emulator_scale.py --sizes 500 1000 --lean --setpoints 10 \
        --fly --sim-rate 5 --emulators 2

(1,000 vehicles are 4 networks, 2 processes of 500 each.)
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

import numpy as np

from commander.dialect.codec import Codec, mavlink
from commander.dialect.constants import TM_ACCEL, TM_POS, TM_YAW, TM_YAW_RATE
from commander.link.ids import vehicle_id, vehicle_name
from commander.swarm import free_port_base
from sitl.fleet import emulator_shares, network_layout

LPN = 32  # LOCAL_POSITION_NED
HEARTBEAT = 0
TIMESYNC = 111
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
OFFBOARD_MAIN = 6
"""PX4's OFFBOARD main mode (``custom_mode`` bits 16..23)."""
GCS_SYSID, GCS_COMPID = 255, 190
"""The commander's system and component id."""
VELOCITY_MASK = TM_POS | TM_ACCEL | TM_YAW | TM_YAW_RATE
"""type_mask of the commander's velocity-only setpoint (``commander.link.protocol``)."""
LEAN_RATES = {"HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0,
              "ESTIMATOR_STATUS": 1.0, "GLOBAL_POSITION_INT": 0.0, "ATTITUDE": 0.0,
              "BATTERY_STATUS": 0.0, "HOME_POSITION": 0.0, "GPS_GLOBAL_ORIGIN": 0.0}
"""Stream rates [Hz] a large fleet flies with under the commander (``LEAN_STREAMS`` and
the ESTIMATOR_STATUS it asks for), LOCAL_POSITION_NED aside (``--position-rate``)."""
CLIMB_FOR = 4.0
"""[s] of the ``--fly`` setpoints climbing before they circle."""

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
        self.peer: tuple[str, int] | None = None
        """Where the vehicle sends from (and listens): the setpoints go there."""
        self.state: dict[Vehicle, tuple[bool, int]] = {}
        """(armed, PX4 main mode) of each vehicle's last HEARTBEAT."""
        self.transport: asyncio.DatagramTransport | None = None
        self.answer: Codec | None = None
        """Answer the vehicle's TIMESYNC requests with this encoder (as the commander)."""
        self.answered = 0

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit LE)
        if len(data) < 10 or data[0] != 0xFD:
            return
        msg_id = data[7] | (data[8] << 8) | (data[9] << 16)
        if msg_id == LPN:
            key = (self.network, data[5])
            if self.window[0]:
                self.counts[key] += 1
            self.heard.add(key)
            self.peer = addr
        elif msg_id == HEARTBEAT and len(data) >= 19 and data[6] == 1:
            # payload: custom_mode (u32, main mode in byte 2), type, autopilot, base_mode
            self.state[(self.network, data[5])] = (bool(data[16] & ARMED), data[12])
        elif msg_id == TIMESYNC and self.answer is not None and self.transport is not None:
            # payload: tc1, ts1 (int64 each), trailing zeros trimmed
            payload = data[10:10 + data[1]].ljust(16, b"\0")
            if not any(payload[:8]):
                c = self.answer
                ts1 = int.from_bytes(payload[8:16], "little", signed=True)
                self.transport.sendto(c.encode(c.mav.timesync_encode(
                    time.monotonic_ns(), ts1)), addr)
                self.answered += 1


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


def process_cpu(pid: int) -> float | None:
    """CPU time [s] process ``pid`` has used (user + system, Linux ``/proc``), or None."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Load:
    """What the commander sends a flying fleet, pre-encoded (``--setpoints``): velocity
    setpoints to every vehicle at ``hz``, TIMESYNC requests and the ground station's
    HEARTBEAT at 1 Hz, and with ``fly`` the arm and OFFBOARD commands."""

    def __init__(self, layout: list[Vehicle], hz: float, fly: bool):
        self.hz = hz
        self.fly = fly
        self.sysid = np.array([s for _, s in layout], dtype=np.uint8)
        n = len(layout)
        self.codec = Codec(GCS_SYSID, GCS_COMPID)
        mav = self.codec.mav
        self.heartbeat = self.codec.encode(mav.heartbeat_encode(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))
        self.timesync = []
        self.arm = []
        self.offboard = []
        for s in self.sysid.tolist():
            req = mav.timesync_encode(0, 1_000_000_000 + s)
            if hasattr(req, "target_system"):
                req.target_system, req.target_component = s, 1
            self.timesync.append(self.codec.encode(req))
            self.arm.append(self.codec.encode(mav.command_long_encode(
                s, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)))
            self.offboard.append(self.codec.encode(mav.command_long_encode(
                s, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, OFFBOARD_MAIN, 0, 0, 0, 0, 0)))
        self.ones = np.ones(n, dtype=np.uint8)
        self.mask = np.full(n, VELOCITY_MASK, dtype=np.uint16)
        self.nan = np.full(n, np.nan)
        self.sent = Counter()

    def setpoints(self, t: float) -> list[bytes]:
        """Every vehicle's setpoint frame at ``t`` [s since the load began]."""
        n = len(self.sysid)
        v = np.zeros((n, 3))
        if self.fly and t < CLIMB_FOR:
            v[:, 2] = -0.5
        elif self.fly:
            v[:, 0], v[:, 1] = 0.5 * np.cos(0.3 * t), 0.5 * np.sin(0.3 * t)
        buf = self.codec.encode_setpoints(
            np.full(n, int(t * 1000) & 0xFFFFFFFF, dtype=np.uint32), self.sysid, self.ones,
            self.mask, v, self.nan)
        size = len(buf) // n
        return [buf[k * size:(k + 1) * size] for k in range(n)]

    async def run(self, listeners: list[Counting], commanding: list[bool]) -> None:
        """Send until cancelled; the commands only while ``commanding[0]``."""
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        period = 1.0 / self.hz
        rounds_per_s = max(1, round(self.hz))
        k = 0
        n = len(listeners)
        while True:
            t = loop.time() - t0
            frames = self.setpoints(t)
            second = k % rounds_per_s == 0
            part = k % rounds_per_s
            lo, hi = part * n // rounds_per_s, (part + 1) * n // rounds_per_s
            for i, ls in enumerate(listeners):
                peer, tr = ls.peer, ls.transport
                if peer is None or tr is None:
                    continue
                if second:
                    tr.sendto(self.heartbeat, peer)
                    if self.fly and commanding[0]:
                        tr.sendto(self.arm[i], peer)
                        tr.sendto(self.offboard[i], peer)
                        self.sent["commands"] += 2
                    self.sent["heartbeat"] += 1
                if lo <= i < hi:
                    tr.sendto(self.timesync[i], peer)
                    self.sent["timesync"] += 1
                tr.sendto(frames[i], peer)
                self.sent["setpoints"] += 1
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - loop.time()))


async def measure(n: int, seconds: float, warmup: float, networks: int | None = None,
                  start_timeout: float = 60.0, *, emulators: int = 1, lean: bool = False,
                  position_rate: float = 10.0, setpoints: float | None = None,
                  fly: bool = False, sim_rate: float | None = None,
                  vehicle_timesync: float | None = None, answer_timesync: bool = False
                  ) -> dict:
    """Run the emulator with ``n`` vehicles; the window opens ``warmup`` s after every
    vehicle has been heard (RuntimeError naming the silent ones after ``start_timeout``)."""
    layout = fleet_layout(n, networks)
    base = free_port_base(n)
    loop = asyncio.get_running_loop()
    counts: Counter = Counter()
    heard: set[Vehicle] = set()
    window = [False]
    transports = []
    listeners: list[Counting] = []
    for i, (net, _) in enumerate(layout):
        t, proto = await loop.create_datagram_endpoint(
            lambda net=net: Counting(counts, window, net, heard),
            local_addr=("127.0.0.1", base + i))
        transports.append(t)
        listeners.append(proto)
        if answer_timesync:
            proto.answer = Codec(GCS_SYSID, GCS_COMPID)
    extra = []
    if lean:
        for name, hz in {"LOCAL_POSITION_NED": position_rate, **LEAN_RATES}.items():
            extra += ["--rate", f"{name}={hz:g}"]
    if sim_rate is not None:
        extra += ["--sim-rate", f"{sim_rate:g}"]
    if vehicle_timesync is not None:
        extra += ["--rate", f"TIMESYNC={vehicle_timesync:g}"]
    shares = emulator_shares(n, emulators, networks)
    procs, stats_files = [], []
    for start, count, nets in shares:
        stats_files.append(tempfile.NamedTemporaryFile(suffix=".json", delete=False).name)
        split = ["--networks", str(nets)] if networks is not None or len(shares) > 1 else []
        procs.append(await asyncio.create_subprocess_exec(
            sys.executable, "-m", "sitl", "-n", str(count), "--base-port", str(base + start),
            "--bind-port", "0", "--quiet", "--stats", stats_files[-1], *split, *extra,
            env={**os.environ, "PX4_SIM_SPEED_FACTOR": "1"}))
    load = Load(layout, setpoints, fly) if setpoints else None
    sender: asyncio.Task | None = None
    commanding = [True]
    cpu0 = time.process_time()
    try:
        deadline = loop.time() + start_timeout
        while (len(heard) < n and loop.time() < deadline
               and all(p.returncode is None for p in procs)):
            await asyncio.sleep(0.05)
        if len(heard) < n:
            silent = [vehicle_name(vehicle_id(net, s)) for net, s in layout
                      if (net, s) not in heard]
            raise RuntimeError(f"{len(silent)} of {n} emulated vehicles not heard within "
                               f"{start_timeout:g} s: {', '.join(silent[:10])}"
                               + (" ..." if len(silent) > 10 else ""))
        if load is not None:
            sender = asyncio.create_task(load.run(listeners, commanding))
        await asyncio.sleep(warmup)
        commanding[0] = False
        window[0] = True
        sent0 = Counter(load.sent) if load is not None else Counter()
        answered0 = sum(ls.answered for ls in listeners)
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        emu0 = [process_cpu(p.pid) for p in procs]
        await asyncio.sleep(seconds)
        emu1 = [process_cpu(p.pid) for p in procs]
        window[0] = False
        elapsed = time.perf_counter() - t0
        listener_cpu = (time.process_time() - cpu0) / elapsed
        sent = {k: (v - sent0[k]) / elapsed for k, v in load.sent.items()} \
            if load is not None else {}
        sent["timesync_answers"] = (sum(ls.answered for ls in listeners) - answered0) / elapsed
    finally:
        if sender is not None:
            sender.cancel()
        for p in procs:
            if p.returncode is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            await p.wait()
        for t in transports:
            t.close()
    stats = []
    for path in stats_files:
        with open(path, encoding="utf-8") as f:
            stats.append(json.load(f))
        os.unlink(path)
    r = rates(counts, layout, elapsed)
    state = {}
    for ls in listeners:
        state.update(ls.state)
    # The window's share where /proc tells it (the stats' share runs from the start,
    # the quiet seconds before the load included).
    cpu = [(b - a) / elapsed if a is not None and b is not None else s["cpu_share"]
           for a, b, s in zip(emu0, emu1, stats, strict=True)]
    return {
        "vehicles": n,
        "networks": layout[-1][0] + 1,
        "emulators": len(shares),
        "lpn_hz_min": min(r),
        "lpn_hz_median": statistics.median(r),
        "cpu_share": sum(cpu),
        "cpu_share_per_process": cpu,
        "cpu_share_per_100": 100 * sum(cpu) / n,
        "cpu_share_since_start": [s["cpu_share"] for s in stats],
        "overruns": sum(s["overruns"] for s in stats),
        "sim_time": min(s["sim_time"] for s in stats),
        "armed": sum(1 for a, _ in state.values() if a),
        "offboard": sum(1 for _, m in state.values() if m == OFFBOARD_MAIN),
        "sent_per_s": sent,
        "listener_cpu_share": listener_cpu,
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
    ap.add_argument("--emulators", type=int, default=1, metavar="K",
                    help="emulator processes, the networks dealt out whole (default 1)")
    ap.add_argument("--lean", action="store_true",
                    help="boot the emulator with a large fleet's streams (LEAN_RATES)")
    ap.add_argument("--position-rate", type=float, default=10.0, metavar="HZ",
                    help="LOCAL_POSITION_NED rate with --lean (default 10)")
    ap.add_argument("--setpoints", type=float, default=None, metavar="HZ",
                    help="send every vehicle velocity setpoints at HZ, TIMESYNC requests and "
                         "a GCS HEARTBEAT at 1 Hz, as the commander does")
    ap.add_argument("--fly", action="store_true",
                    help="with --setpoints: arm and switch to OFFBOARD during the warm-up")
    ap.add_argument("--sim-rate", type=float, default=None, metavar="HZ",
                    help="the emulator's physics rate (default: its own, 50)")
    ap.add_argument("--vehicle-timesync", type=float, default=None, metavar="HZ",
                    help="the vehicles' own TIMESYNC stream (default: the emulator's, PX4's "
                         "10 Hz; 0 = off; an emulator without that stream takes no value)")
    ap.add_argument("--answer-timesync", action="store_true",
                    help="answer the vehicles' TIMESYNC requests, as the commander does")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args()
    if args.fly and not args.setpoints:
        ap.error("--fly needs --setpoints HZ")
    if args.setpoints is not None and not args.setpoints > 0:
        ap.error(f"--setpoints {args.setpoints:g}: must be > 0")
    for n in args.sizes:
        try:
            fleet_layout(n, args.networks)
        except ValueError as e:
            ap.error(str(e))
    if args.seconds <= 0:
        ap.error(f"--seconds {args.seconds:g}: must be > 0")
    rows = []
    print(f"{'vehicles':>8} {'networks':>8} {'LPN Hz min':>10} {'LPN Hz median':>13} "
          f"{'CPU % of a core':>15} {'per 100':>7} {'overruns':>8} {'offboard':>8}")
    for n in args.sizes:
        r = await measure(n, args.seconds, args.warmup, args.networks,
                          emulators=args.emulators, lean=args.lean,
                          position_rate=args.position_rate, setpoints=args.setpoints,
                          fly=args.fly, sim_rate=args.sim_rate,
                          vehicle_timesync=args.vehicle_timesync,
                          answer_timesync=args.answer_timesync)
        rows.append(r)
        per = " + ".join(f"{100 * c:.1f}" for c in r["cpu_share_per_process"])
        print(f"{n:>8} {r['networks']:>8} {r['lpn_hz_min']:>10.1f} {r['lpn_hz_median']:>13.1f} "
              f"{100 * r['cpu_share']:>15.1f} {r['cpu_share_per_100'] * 100:>7.2f} "
              f"{r['overruns']:>8} {r['offboard']:>8}"
              + (f"   ({per})" if len(r["cpu_share_per_process"]) > 1 else ""), flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    asyncio.run(main())
