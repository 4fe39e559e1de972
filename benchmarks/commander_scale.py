"""How many vehicles the commander drives at a control rate: setpoint rate, tick jitter, CPU.

For fleets of 20, 50 and 100 vehicles the emulator runs as a separate process
(``python -m sitl``) and the commander flies a straight-line grid mission at a 50 Hz
control rate (``--rate HZ``) against it over UDP, exactly as it would fly real vehicles.
The commander asks every vehicle for LOCAL_POSITION_NED at max(rate, 20) Hz (from 255
vehicles on: at the rate, and no GLOBAL_POSITION_INT, ATTITUDE or BATTERY_STATUS,
``commander.swarm.run.LEAN_FROM``). Printed per fleet: setpoints per vehicle per second
(min / median), control-tick lateness p50 / p99 (the time between a tick's due time and
its start), overruns, and the CPU share of the commander process and of the emulator
processes.

More than 254 vehicles fly as ceil(N/254) MAVLink networks (system ids 1..254 each), one
``--connect`` per network; ``--emulators K`` runs the emulator as K processes, the
networks dealt out to them whole (``python -m sitl -n COUNT --networks NETS`` each), and
``--sim-rate HZ`` sets their physics rate (default 50).

    .venv/bin/python benchmarks/commander_scale.py [--sizes 20 50 100] [--solver apf]
        [--rate 50] [--seconds 20] [--display quiet|table] [--profile FILE]
        [--emulators K] [--sim-rate HZ]

The default solver is ``apf`` (no game) so that the figures measure the commander and
its link; ``--solver ivya-nash`` measures the whole tick. Target: 100 vehicles at 50 Hz
with p99 jitter < 5 ms. ``--display table`` draws the live fleet table as in a terminal
(to a discarded 120x50 one), to see what drawing costs the loop. ``--profile FILE`` runs
the commander (this process) under cProfile and writes its statistics to FILE.N (one per
fleet size; ``python -m pstats``), and prints the share of the commander's CPU time spent
decoding, in the link's state machines, solving, encoding and sending.

``--budget`` measures the commander's CPU per second of flight without sockets or an
emulator; ``--receive`` its CPU per datagram received over real sockets, one per vehicle,
from a sender process (nothing else to do); ``--decode-limit`` the frames per second one
core decodes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import cProfile
import json
import math
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import ClassVar

import numpy as np

from commander.dialect.codec import Codec, mavlink
from commander.link import transport
from commander.link.pacing import INITIAL_WINDOW
from commander.link.protocol import Station, VehicleLink
from commander.mission import parse_mission
from commander.swarm import Display, RunOptions, SwarmRun, free_port_base
from commander.swarm.run import LEAN_FROM
from commander.tick import FormationControl
from sitl.fleet import emulator_shares, network_sizes


def grid_mission(n: int, seconds: float, solver: str, rate: float = 50.0,
                 stale_timeout: float | None = None) -> dict:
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
        "controller": {"rate": rate},
        "safety": {"min_vehicles": 1, **({} if stale_timeout is None
                                         else {"stale_timeout": stale_timeout})},
        "simulation": {"time_limit": seconds + 30.0},
        "recording": {"tlog": False, "plots": False},
    }


def table_display() -> Display:
    """The live table, drawn as to a 120x50 terminal whose output is thrown away."""
    from rich.console import Console

    console = Console(file=open(os.devnull, "w"), force_terminal=True, width=120, height=50)
    return Display("live", console=console)


class Accounting:
    """Wall time spent inside the commander's hot paths, by wrapping them (in this process
    only: the emulator runs in its own). Costs about a microsecond per call."""

    PARTS: ClassVar[dict[str, tuple[tuple[type, str], ...]]] = {
        # each with its lean lane (a datagram of one LOCAL_POSITION_NED, a flush's setpoints)
        "decode": ((Codec, "decode"), (Codec, "position_frame")),
        "link_rx": ((Station, "receive"), (Station, "take_position")),
        "solver": ((FormationControl, "step"),),
        "setpoints": ((VehicleLink, "set_velocity"), (Station, "set_velocities")),
        "link_tx": ((Station, "messages_to_send"), (Station, "output")),
        "encode": ((Codec, "encode"), (Codec, "encode_setpoints")),
        "send": ((transport._UdpConn, "send"),),
    }

    def __init__(self, clock=time.perf_counter) -> None:
        self.clock = clock
        self.seconds = dict.fromkeys(self.PARTS, 0.0)
        self.calls = dict.fromkeys(self.PARTS, 0)
        self._saved: list[tuple[type, str, object]] = []
        self.loop: dict = {}
        """The same over the mission loop alone: cpu and wall [s], and seconds by part."""

    def __enter__(self) -> Accounting:
        for part, where in self.PARTS.items():
            for cls, name in where:
                orig = cls.__dict__[name]
                self._saved.append((cls, name, orig))
                setattr(cls, name, self._wrap(part, orig))
        fly = SwarmRun.__dict__["fly_mission"]
        self._saved.append((SwarmRun, "fly_mission", fly))
        acct = self

        async def fly_mission(run):
            parts0 = dict(acct.seconds)
            cpu0, wall0 = time.process_time(), time.perf_counter()
            try:
                return await fly(run)
            finally:
                acct.loop = {"cpu": time.process_time() - cpu0,
                             "wall": time.perf_counter() - wall0,
                             "parts": {k: v - parts0[k] for k, v in acct.seconds.items()}}

        SwarmRun.fly_mission = fly_mission
        return self

    def _wrap(self, part: str, fn):
        seconds, calls, clock = self.seconds, self.calls, self.clock

        def wrapped(*args, **kwargs):
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[part] += clock() - t0
                calls[part] += 1

        return wrapped

    def __exit__(self, *exc) -> None:
        for cls, name, orig in reversed(self._saved):
            setattr(cls, name, orig)
        self._saved = []


async def one(n: int, seconds: float, solver: str, out: Path, display: str = "quiet",
              rate: float = 50.0, profile: str | None = None, emulators: int = 1,
              sim_rate: float = 50.0, stale_timeout: float | None = None,
              command_window: int | None = INITIAL_WINDOW) -> dict:
    mission = parse_mission(grid_mission(n, seconds, solver, rate, stale_timeout),
                            source=f"scale_{n}")
    base = free_port_base(n)
    layout = mission.initial_positions().tolist()
    procs, stats_files, groups = [], [], []
    # A large fleet boots with the streams the commander asks it for (as PX4's MAVLink
    # streams would be configured for one): at PX4's defaults 1,000 vehicles send 45,000
    # messages a second, more than the ground station decodes, before it can ask for less.
    boot_rates = [x for name, hz in [("LOCAL_POSITION_NED", rate)]
                  + [(m, 0.0) for m in LEAN] for x in ("--rate", f"{name}={hz:g}")] \
        if n >= LEAN_FROM else []
    for j, (start, count, nets) in enumerate(emulator_shares(n, emulators)):
        positions = out / f"positions_{n}_{j}.json"
        positions.write_text(json.dumps(layout[start:start + count]))
        stats_files.append(out / f"sitl_{n}_{j}.json")
        procs.append(await asyncio.create_subprocess_exec(
            sys.executable, "-m", "sitl", "-n", str(count), "--networks", str(nets),
            "--base-port", str(base + start), "--bind-port", "0", "--positions",
            str(positions), "--quiet", "--stats", str(stats_files[-1]),
            "--param", "MIS_TAKEOFF_ALT=2.0", "--sim-rate", f"{sim_rate:g}", *boot_rates,
            env={**os.environ, "PX4_SIM_SPEED_FACTOR": "1"},
            stderr=asyncio.subprocess.DEVNULL))
        k0 = start
        for size in network_sizes(count, nets):
            groups.append([f"udpin://127.0.0.1:{base + k0}+{size}"])
            k0 += size
    connect = groups[0] if len(groups) == 1 else groups
    run = SwarmRun(mission, RunOptions(connect=connect, display="quiet", out_dir=out,
                                       plots=False, connect_timeout=30.0,
                                       command_window=command_window),
                   display=table_display() if display == "table" else None)
    prof = cProfile.Profile() if profile else None
    acct = Accounting()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    with acct:
        if prof is not None:
            prof.enable()
        result = await run.run()
        if prof is not None:
            prof.disable()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    if prof is not None:
        prof.dump_stats(f"{profile}.{n}")
    for proc in procs:
        proc.send_signal(signal.SIGINT)
    for proc in procs:
        await proc.wait()
    emus = [json.loads(f.read_text()) for f in stats_files]
    emu = {"vehicles": [v for e in emus for v in e["vehicles"]],
           "cpu_share": sum(e["cpu_share"] for e in emus),
           "overruns": sum(e["overruns"] for e in emus)}
    timing = result.summary["timing"]
    sp_rate = timing.get("setpoint_rate_hz") or {"min": 0.0, "median": 0.0}
    received = sum(v["setpoints"] for v in emu["vehicles"])
    return {
        "vehicles": n, "solver": solver, "outcome": result.outcome, "reason": result.reason,
        "setpoint_hz_min": sp_rate["min"], "setpoint_hz_median": sp_rate["median"],
        "jitter_ms_p50": timing["tick_jitter_ms_p50"],
        "jitter_ms_p99": timing["tick_jitter_ms_p99"], "overruns": timing["overruns"],
        "ticks": timing["mission_ticks"],
        "commander_cpu": cpu / wall, "emulator_cpu": emu["cpu_share"],
        "emulators": len(procs), "networks": len(groups),
        "emulator_overruns": emu["overruns"], "sim_rate": sim_rate,
        "rx_messages_per_s": result.summary["link"].get("rx_messages", 0) / wall,
        "command_retries": result.summary["link"].get("command_retries", 0),
        "command_timeouts": result.summary["link"].get("command_timeouts", 0),
        "pacing": result.summary["link"].get("pacing"),
        "setpoints_sent": result.summary["link"]["setpoints"], "setpoints_received": received,
        "display": display, "draws": run.display.draws, "rate": rate,
        "load_average": os.getloadavg(),
        "cpu_seconds": cpu, "wall_seconds": wall,
        "breakdown_s": dict(acct.seconds), "breakdown_calls": dict(acct.calls),
        "mission_loop": acct.loop,
    }


MAX_SYSID = 254
"""System ids a MAVLink network has for vehicles (255 is the ground station's)."""
STREAMS = {"LOCAL_POSITION_NED": None, "GLOBAL_POSITION_INT": 10.0, "ATTITUDE": 10.0,
           "EXTENDED_SYS_STATE": 2.0, "HEARTBEAT": 1.0, "SYS_STATUS": 1.0,
           "BATTERY_STATUS": 0.5, "HOME_POSITION": 0.5, "GPS_GLOBAL_ORIGIN": 0.2,
           "ESTIMATOR_STATUS": 1.0, "TIMESYNC": 10.0}
"""What each emulated vehicle sends per second (``sitl.autopilot.DEFAULT_RATES``), with
LOCAL_POSITION_NED at the rate the commander asks for (None here)."""
LEAN_RATES = {"LOCAL_POSITION_NED": None, "EXTENDED_SYS_STATE": 1.0, "HEARTBEAT": 1.0,
              "SYS_STATUS": 1.0, "ESTIMATOR_STATUS": 1.0}
"""What a vehicle of a large fleet sends once connect has asked for the lean set
(``commander.swarm.phases.LEAN_STREAMS``), LOCAL_POSITION_NED at the control rate."""
LEAN = ("GLOBAL_POSITION_INT", "ATTITUDE", "BATTERY_STATUS", "TIMESYNC")
"""The streams a fleet of ``LEAN_FROM`` vehicles or more boots without, as the commander
would ask (``commander.swarm.phases.LEAN_STREAMS``; LOCAL_POSITION_NED then comes at the
control rate; TIMESYNC: the vehicle's own requests). The home position and the origin the
commander asks for while connecting, once each."""


def telemetry(sysid: int, rate: float, seconds: float, lean: bool = False) -> list[bytes]:
    """One vehicle's telemetry datagrams (one frame each, as the emulator sends them) for
    ``seconds``, in time order; ``lean``: what the commander asks a large fleet for."""
    c = Codec(sysid, 1)
    build = _builders(c.mav, sysid)
    events = []
    for name, hz in (LEAN_RATES if lean else STREAMS).items():
        hz = (rate if lean else max(rate, 20.0)) if hz is None else hz
        k = 0
        while k / hz < seconds:
            events.append((k / hz, name))
            k += 1
    events.sort()
    return [c.encode(build[name](int(1000 * t) + 5000)) for t, name in events]


def _builders(m: mavlink.MAVLink, sysid: int = 0) -> dict:
    """Each stream's message at a given time_boot_ms [ms], with plausible values."""
    return {
        "LOCAL_POSITION_NED": lambda ms: m.local_position_ned_encode(
            ms, 1.0 + sysid, 2.0, -2.0, 0.5, 0.01, -0.02),
        "GLOBAL_POSITION_INT": lambda ms: m.global_position_int_encode(
            ms, 473977420 + sysid, 85455940, 490000, 2000, 50, 1, -2, 9000),
        "ATTITUDE": lambda ms: m.attitude_encode(ms, 0.01, 0.02, 0.0, 0.0, 0.0, 0.0),
        "EXTENDED_SYS_STATE": lambda ms: m.extended_sys_state_encode(0, 2),
        "HEARTBEAT": lambda ms: m.heartbeat_encode(2, 12, 157, 393216, 4),
        "SYS_STATUS": lambda ms: m.sys_status_encode(1, 1, 1, 100, 16000, -1, 90, 0, 0, 0,
                                                     0, 0, 0),
        "BATTERY_STATUS": lambda ms: m.battery_status_encode(
            0, 1, 1, 2500, [4000] * 10, -1, -1, -1, 90),
        "HOME_POSITION": lambda ms: m.home_position_encode(
            473977420, 85455940, 490000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
        "GPS_GLOBAL_ORIGIN": lambda ms: m.gps_global_origin_encode(473977420, 85455940, 490000),
        "ESTIMATOR_STATUS": lambda ms: m.estimator_status_encode(
            ms * 1000, 0x3FF, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1),
        "TIMESYNC": lambda ms: m.timesync_encode(0, ms * 1_000_000),
    }


async def budget(n: int, rate: float, solver: str, seconds: float = 2.0) -> dict:
    """CPU time of ``seconds`` of flight at ``n`` vehicles, by part, without an emulator:
    the vehicles' telemetry (pre-encoded) goes through the transport's receive path as
    datagrams would, every tick runs the formation control and sends every vehicle's
    setpoint through the transport to a UDP sink. What it measures is the commander's
    cost, not whether an emulator keeps up.

    Flown twice from the same start: once as it is, for the totals, and once with every
    part wrapped by ``Accounting`` for the split. The wrappers read the CPU clock twice a
    call, about as much as the lean receive lane's own work per datagram, so the parts
    are shares of a slower pass and the totals come from the bare one."""
    bare = await _budget_pass(n, rate, solver, seconds, None)
    acct = Accounting(clock=time.process_time)
    await _budget_pass(n, rate, solver, seconds, acct)
    parts = {k: v / seconds for k, v in acct.seconds.items()}
    return {**bare, "parts_per_s": parts}


async def _budget_pass(n: int, rate: float, solver: str, seconds: float,
                       acct: Accounting | None) -> dict:
    import socket

    from commander.link.transport import Transport, mav_factory
    from commander.link.urls import parse

    mission = parse_mission(grid_mission(n, 10.0, solver, rate), source=f"budget_{n}")
    # A MAVLink system id is 8 bits (1..254 for vehicles): a larger fleet needs one network
    # (here: one station and transport) per 254 vehicles, vehicle i being system id
    # 1 + i % 254 on network i // 254.
    sysid = [1 + i % MAX_SYSID for i in range(n)]
    shard = [i // MAX_SYSID for i in range(n)]
    lean = n >= LEAN_FROM
    streams = [telemetry(sysid[i], rate, seconds, lean) for i in range(n)]
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
    t_now = [0.0]
    transports = []
    for k in range(shard[-1] + 1):
        station = Station(mav_factory(), timesync_interval=None)
        station.expect(sorted({sysid[i] for i in range(n) if shard[i] == k}))
        tr = Transport(parse(f"udpin://127.0.0.1:{free_port_base(1)}"), station,
                       clock=lambda: t_now[0])
        await tr.open()
        transports.append(tr)
    conns = [transports[shard[i]].conns[0] for i in range(n)]
    # Every vehicle "sends" from the sink's address: the setpoints go to the sink.
    addrs = [("127.0.0.1", sink.getsockname()[1])] * n
    rng = np.random.default_rng(0)
    control = FormationControl(mission, solver, rng)
    pos0 = mission.initial_positions()
    # Warm up: the first solve of a process loads the compiled solver (SwarmRun does this
    # before connecting, too).
    control.step(0.0, pos0, np.ones(n, dtype=bool), None, velocities=np.zeros((n, 3)),
                 age=np.zeros(n), uplink=np.zeros(n))
    rx_cpu = tick_cpu = 0.0
    per = [len(st) / seconds for st in streams]
    idx = [0] * n
    dt = 1.0 / rate
    with acct if acct is not None else contextlib.nullcontext():
        cpu0 = time.process_time()
        for k in range(int(seconds * rate)):
            t_now[0] = t = k * dt
            # The telemetry sent since the last tick, vehicle after vehicle.
            c0 = time.process_time()
            for i in range(n):
                stop = min(len(streams[i]), int((t + dt) * per[i]))
                conn = conns[i]
                for data in streams[i][idx[i]:stop]:
                    conn.received(data, addrs[i])
                idx[i] = stop
            c1 = time.process_time()
            rx_cpu += c1 - c0
            active = np.ones(n, dtype=bool)
            pos = pos0.copy()  # the layout: the telemetry above is stationary
            out = control.step(t, pos, active, None, velocities=np.zeros((n, 3)),
                               age=np.zeros(n), uplink=np.zeros(n))
            for k_tr, tr in enumerate(transports):  # as SwarmRun's tick, per network
                rows = [i for i in range(n) if shard[i] == k_tr]
                tr.station.set_velocities([sysid[i] for i in rows], out.v_cmd[rows], t)
            for tr in transports:
                tr.flush()
            tick_cpu += time.process_time() - c1
        cpu = time.process_time() - cpu0
    for tr in transports:
        tr.close()
    sink.close()
    return {"vehicles": n, "rate": rate, "solver": solver, "cpu_per_s": cpu / seconds,
            "rx_per_s": rx_cpu / seconds, "tick_per_s": tick_cpu / seconds,
            "messages_per_s": sum(len(st) for st in streams) / seconds,
            "tick_ms": 1e3 * tick_cpu / (seconds * rate), "networks": len(transports),
            "lean_lanes": transport.LEAN_RX and transport.LEAN_TX,
            "load_average": os.getloadavg()}


def _send_telemetry(base: int, n: int, rate: float, seconds: float, ready, go) -> None:
    """A sender process: vehicle i's telemetry (``telemetry``, the lean set from
    ``LEAN_FROM`` vehicles on) from its own socket to port base + i, in real time."""
    import socket

    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    streams = [telemetry(1 + i % MAX_SYSID, rate, seconds, n >= LEAN_FROM) for i in range(n)]
    per = [len(st) / seconds for st in streams]
    ready.set()
    go.wait()
    t0 = time.perf_counter()
    idx = [0] * n
    while (t := time.perf_counter() - t0) < seconds:
        for i in range(n):
            stop = min(len(streams[i]), int(t * per[i]) + 1)
            for data in streams[i][idx[i]:stop]:
                socks[i].sendto(data, ("127.0.0.1", base + i))
            idx[i] = stop
        time.sleep(0.005)


async def receive_cost(n: int, rate: float, seconds: float = 6.0) -> dict:
    """The commander's CPU per datagram received over real UDP sockets, one per vehicle as
    from PX4 instances, with nothing else to do: a sender process sends each vehicle's
    telemetry at ``rate`` (``telemetry``) to the transport's sockets; counted over the
    window after the first second (every vehicle heard by then: the lean lane's case)."""
    import multiprocessing

    from commander.link.transport import Transport, mav_factory
    from commander.link.urls import parse

    base = free_port_base(n)
    station = Station(mav_factory(), timesync_interval=None)
    station.expect(sorted({1 + i % MAX_SYSID for i in range(n)}))
    t_start = time.monotonic()
    tr = Transport(parse(f"udpin://127.0.0.1:{base}+{n}"), station,
                   clock=lambda: time.monotonic() - t_start)
    await tr.open()
    ctx = multiprocessing.get_context("spawn")
    ready, go = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_send_telemetry, args=(base, n, rate, seconds + 1.0, ready, go))
    proc.start()
    try:
        while not ready.is_set():
            await asyncio.sleep(0.05)
        go.set()
        await asyncio.sleep(1.0)
        d0 = sum(c.stats.rx_datagrams for c in tr.conns)
        c0, w0 = time.process_time(), time.perf_counter()
        await asyncio.sleep(seconds - 1.0)
        d1 = sum(c.stats.rx_datagrams for c in tr.conns)
        c1, w1 = time.process_time(), time.perf_counter()
    finally:
        proc.join()
        tr.close()
    return {"vehicles": n, "rate": rate, "datagrams_per_s": (d1 - d0) / (w1 - w0),
            "cpu_share": (c1 - c0) / (w1 - w0),
            "us_per_datagram": 1e6 * (c1 - c0) / max(d1 - d0, 1),
            "load_average": os.getloadavg()}


def decode_limit(rate: float, repeats: int = 20000) -> list[dict]:
    """Frames per CPU second one core decodes, per message type of the emulator's mix
    (``STREAMS``), unsigned and signed: pymavlink's ``parse_buffer`` alone (no CRC-free
    mode: pymavlink always checks the CRC), this project's ``Codec.decode`` through
    pymavlink (the fast path off) and through its fast path; each frame is one datagram.
    With signing, ``Codec.decode`` also checks the signature (SHA-256): a repeated frame
    is a replay and refused, which costs the same check."""
    from commander.dialect import codec as codec_module
    from commander.dialect.signing import Signing

    key = bytes(range(1, 33))
    rows = []
    for signed in (False, True):
        sg = Signing(key if signed else None, time.time)
        tx = Codec(7, 1, signing=sg)
        frames = {name: tx.encode(msg) for name, msg in sample_messages(tx.mav).items()}
        for name, data in frames.items():
            hz = max(rate, 20.0) if STREAMS[name] is None else STREAMS[name]

            def per_s(fn, data=data) -> float:
                t0 = time.process_time()
                for _ in range(repeats):
                    fn(data)
                return repeats / (time.process_time() - t0)

            raw = mavlink.MAVLink(None)
            raw.robust_parsing = True
            fast_types = codec_module.FAST_TYPES
            codec_module.FAST_TYPES = {}
            try:
                slow = per_s(Codec(255, 190, signing=Signing(key, time.time) if signed
                                   else None).decode)
            finally:
                codec_module.FAST_TYPES = fast_types
            fast = per_s(Codec(255, 190, signing=Signing(key, time.time) if signed
                               else None).decode)
            rows.append({"message": name, "signed": signed, "bytes": len(data), "hz": hz,
                         "pymavlink": per_s(raw.parse_buffer), "codec_pymavlink": slow,
                         "codec_fast": fast, "load_average": os.getloadavg()})
    return rows


def sample_messages(m: mavlink.MAVLink) -> dict[str, mavlink.MAVLink_message]:
    """One message of each stream of ``STREAMS``, with plausible values."""
    return {name: build(5000) for name, build in _builders(m).items()}


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 100])
    ap.add_argument("--solver", default="apf")
    ap.add_argument("--seconds", type=float, default=20.0, help="mission-loop length [s]")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--keep", metavar="DIR", help="keep the run directories here")
    ap.add_argument("--display", choices=["quiet", "table"], default="quiet")
    ap.add_argument("--rate", type=float, default=50.0, help="control rate [Hz] (default 50)")
    ap.add_argument("--profile", metavar="FILE",
                    help="cProfile the commander, statistics to FILE.<vehicles>")
    ap.add_argument("--budget", action="store_true",
                    help="no emulator: the commander's CPU per second of flight, by part")
    ap.add_argument("--emulators", type=int, default=1, metavar="K",
                    help="emulator processes (default 1); a fleet of more than 254 is "
                         "ceil(N/254) MAVLink networks, dealt out to them whole")
    ap.add_argument("--sim-rate", type=float, default=50.0, metavar="HZ",
                    help="the emulator's physics and autopilot rate (default 50)")
    ap.add_argument("--command-window", type=int, default=INITIAL_WINDOW, metavar="N",
                    help="the station's requests in flight at first (commander.link.pacing; "
                         f"default {INITIAL_WINDOW}; 0: unpaced, every request at once)")
    ap.add_argument("--stale-timeout", type=float, default=None, metavar="S",
                    help="the mission's safety.stale_timeout (default: the mission default)")
    ap.add_argument("--receive", action="store_true",
                    help="no emulator: the commander's CPU per datagram received over real "
                         "sockets (one per vehicle), a sender process sending at --rate")
    ap.add_argument("--decode-limit", action="store_true",
                    help="frames per CPU second one core decodes, by message type")
    ap.add_argument("--no-lean", action="store_true",
                    help="the link without its lean lanes (every datagram decoded into "
                         "messages, one message object and encode per setpoint), to compare")
    args = ap.parse_args()
    if args.no_lean:
        transport.LEAN_RX = transport.LEAN_TX = False
    if args.decode_limit:
        rows = decode_limit(args.rate)
        print(f"{'message':>20} {'signed':>6} {'bytes':>5} {'Hz':>5} {'pymavlink/s':>11} "
              f"{'Codec (pymavlink)/s':>19} {'Codec (fast)/s':>14}")
        for signed in (False, True):
            mix = [r for r in rows if r["signed"] == signed]
            for r in mix:
                print(f"{r['message']:>20} {signed!s:>6} {r['bytes']:>5} {r['hz']:>5g} "
                      f"{r['pymavlink']:>11.0f} {r['codec_pymavlink']:>19.0f} "
                      f"{r['codec_fast']:>14.0f}")
            total = sum(r["hz"] for r in mix)
            print(f"{'the mix':>20} {signed!s:>6} {'':>5} {total:>5g} " + " ".join(
                f"{total / sum(r['hz'] / r[k] for r in mix):>{w}.0f}" for k, w in
                (("pymavlink", 11), ("codec_pymavlink", 19), ("codec_fast", 14)))
                + "   (vehicles per core, decoding alone on the fast path: "
                f"{1 / sum(r['hz'] / r['codec_fast'] for r in mix):.0f})")
        print("load average", " ".join(f"{x:.2f}" for x in os.getloadavg()))
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return
    if args.receive:
        print(f"{'vehicles':>8} {'datagrams/s':>11} {'CPU %':>6} {'us/datagram':>11}")
        rows = []
        for n in args.sizes:
            r = await receive_cost(n, args.rate, min(args.seconds, 6.0))
            rows.append(r)
            print(f"{n:>8} {r['datagrams_per_s']:>11.0f} {100 * r['cpu_share']:>6.1f} "
                  f"{r['us_per_datagram']:>11.1f}   load "
                  + " ".join(f"{x:.2f}" for x in r["load_average"]), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return
    if args.budget:
        print(f"{'vehicles':>8} {'msg/s':>7} {'CPU s/s':>7} {'rx':>6} {'tick':>6} "
              f"{'tick ms':>7} " + " ".join(f"{k:>9}" for k in Accounting.PARTS))
        rows = []
        for n in args.sizes:
            r = await budget(n, args.rate, args.solver, min(args.seconds, 2.0))
            rows.append(r)
            print(f"{n:>8} {r['messages_per_s']:>7.0f} {r['cpu_per_s']:>7.3f} "
                  f"{r['rx_per_s']:>6.3f} {r['tick_per_s']:>6.3f} {r['tick_ms']:>7.1f} "
                  + " ".join(f"{v:>9.3f}" for v in r["parts_per_s"].values())
                  + "   load " + " ".join(f"{x:.2f}" for x in r["load_average"]), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return
    rows = []
    print(f"{'vehicles':>8} {'solver':>9} {'sp Hz min':>9} {'sp Hz med':>9} "
          f"{'jit p50 ms':>10} {'jit p99 ms':>10} {'overruns':>8} {'cmdr CPU %':>10} "
          f"{'emu CPU %':>9} {'outcome':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep) if args.keep else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        for n in args.sizes:
            r = await one(n, args.seconds, args.solver, out, args.display, args.rate,
                          args.profile, args.emulators, args.sim_rate, args.stale_timeout,
                          args.command_window or None)
            rows.append(r)
            print(f"{n:>8} {r['solver']:>9} {r['setpoint_hz_min']:>9.1f} "
                  f"{r['setpoint_hz_median']:>9.1f} {r['jitter_ms_p50']:>10.2f} "
                  f"{r['jitter_ms_p99']:>10.2f} {r['overruns']:>8} "
                  f"{100 * r['commander_cpu']:>10.1f} {100 * r['emulator_cpu']:>9.1f} "
                  f"{r['outcome']:>9}", flush=True)
            if r["outcome"] != "completed":
                print(f"         ({r['reason']})", flush=True)
            print(f"         {r['networks']} network(s), {r['emulators']} emulator "
                  f"process(es) at {r['sim_rate']:g} Hz ({r['emulator_overruns']} emulator "
                  f"overruns); commander received {r['rx_messages_per_s']:.0f} messages/s; "
                  f"setpoints sent {r['setpoints_sent']}, received "
                  f"{r['setpoints_received']}", flush=True)
            pc = r["pacing"]
            print(f"         commands retried {r['command_retries']}, timed out "
                  f"{r['command_timeouts']}; " + (
                      "unpaced" if pc is None else
                      f"window {pc['window']:g} (smallest {pc['smallest_window']:g}, "
                      f"{pc['cuts']} cuts, at most {pc['max_in_flight']} in flight and "
                      f"{pc['max_waiting']} waiting), round trip {pc['rtt_ms']} ms "
                      f"(at most {pc['max_rtt_ms']:g})"), flush=True)
            lp = r["mission_loop"]
            if lp:
                parts = lp["parts"]
                print(f"         mission loop: commander {lp['cpu']:.2f} CPU s in "
                      f"{lp['wall']:.2f} s; wall s in " + ", ".join(
                          f"{k} {v:.2f}" for k, v in parts.items())
                      + f", other {lp['wall'] - sum(parts.values()):.2f} (incl. idle); "
                      "load average " + " ".join(f"{x:.2f}" for x in r["load_average"]),
                      flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    asyncio.run(main())
