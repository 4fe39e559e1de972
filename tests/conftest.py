"""Shared fixtures: free UDP ports, an emulated fleet on real sockets, a pymavlink client.

The fleet and the pymavlink client share the test's event loop. The client never blocks
the loop: its socket is watched with ``loop.add_reader`` and every wait is for a message
(or a condition re-checked on each message) with a wall-clock deadline, so a missing
answer fails with a clear assertion instead of a hang, and nothing waits for a fixed time.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import socket
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# pymavlink picks the wire protocol from the environment when a dialect is loaded; the
# emulator speaks MAVLink 2 only, so the test clients must too.
os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink import mavutil

from commander.dialect import GeoPoint, decode_custom_mode, geo_to_ned
from sitl.fleet import Fleet, FleetConfig

CLIENT_SYSID = 255
CLIENT_COMPID = 190

# Below Linux's ephemeral range (32768..60999), where the fleet's own sockets (bind port 0)
# and every other client socket on the machine live.
_PORT_LOW, _PORT_HIGH = 20000, 32000
_handed_out: set[int] = set()


def _port_free(port: int) -> bool:
    """True if nothing is bound to ``port`` (UDP) on any address."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # 0.0.0.0 conflicts with a bind on any address, so this is the strictest probe.
        s.bind(("0.0.0.0", port))
    except OSError:
        return False
    finally:
        s.close()
    return True


def free_udp_ports(n: int, attempts: int = 500) -> int:
    """Base of ``n`` consecutive UDP ports that are free now and not yet given out.

    Random bases keep parallel and repeated runs apart; each port is bind-tested, and a
    port given out once in this process is never given out again (a stopped fleet's late
    datagrams cannot reach the next test).
    """
    rng = random.Random()
    for _ in range(attempts):
        base = rng.randrange(_PORT_LOW, _PORT_HIGH - n)
        ports = range(base, base + n)
        if any(p in _handed_out for p in ports):
            continue
        if all(_port_free(p) for p in ports):
            _handed_out.update(ports)
            return base
    raise RuntimeError(f"no {n} consecutive free UDP ports in {_PORT_LOW}..{_PORT_HIGH}")


@pytest.fixture
def udp_ports() -> Callable[[int], int]:
    """``udp_ports(n)`` -> base of n consecutive free UDP ports."""
    return free_udp_ports


# --- the pymavlink client -------------------------------------------------------------


def px4_mode(msg) -> tuple[int, int]:
    """(main, sub) PX4 mode of a HEARTBEAT."""
    return decode_custom_mode(msg.custom_mode)


def armed(msg) -> bool:
    """Armed flag of a HEARTBEAT."""
    return bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def sim_time(msg) -> float:
    """Vehicle time of a message with ``time_boot_ms`` [s, simulated]."""
    return msg.time_boot_ms / 1000.0


class MavClient:
    """pymavlink's UDP listener (``udpin:127.0.0.1:PORT``), driven by the event loop.

    Every received message is kept with its arrival time (``loop.time()``, wall clock) in
    ``received``; ``wait_for`` scans from a mark, so a test can send, then wait for the
    answer without a race (the fleet runs on the same loop, so nothing arrives before the
    test yields).
    """

    def __init__(self, port: int):
        mavutil.set_dialect("ardupilotmega")  # a superset of common, for foreign messages
        self.port = port
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=CLIENT_SYSID,
            source_component=CLIENT_COMPID,
        )
        self.mav = self.conn.mav
        self.received: list[tuple[float, Any]] = []
        self._loop = asyncio.get_running_loop()
        self._waiters: list[asyncio.Future] = []
        self._hooks: dict[int, tuple[str, Callable[[Any], None]]] = {}
        self._next_hook = 0
        self._fd = self.conn.port.fileno()
        self._loop.add_reader(self._fd, self._readable)

    def close(self) -> None:
        if self._fd >= 0:
            self._loop.remove_reader(self._fd)
            self._fd = -1
            self.conn.close()

    def _readable(self) -> None:
        # One datagram per recv_msg; the reader is level-triggered, so what is left in
        # the socket calls back again.
        got = False
        for _ in range(64):
            msg = self.conn.recv_msg()
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            self.received.append((self._loop.time(), msg))
            got = True
            for mtype, fn in list(self._hooks.values()):
                if msg.get_type() == mtype:
                    fn(msg)
        if got:
            waiters, self._waiters = self._waiters, []
            for w in waiters:
                if not w.done():
                    w.set_result(None)

    # --- hooks and waits --------------------------------------------------------------

    def on(self, mtype: str, fn: Callable[[Any], None]) -> Callable[[], None]:
        """Call ``fn(msg)`` for every received ``mtype``; returns the function that stops it."""
        key = self._next_hook
        self._next_hook += 1
        self._hooks[key] = (mtype, fn)
        return lambda: self._hooks.pop(key, None)

    def mark(self) -> int:
        """Position in ``received`` from which a later wait looks."""
        return len(self.received)

    def messages(self, mtype: str, sysid: int | None = None, since: int = 0) -> list:
        return [m for _, m in self.received[since:]
                if m.get_type() == mtype and (sysid is None or m.get_srcSystem() == sysid)]

    async def _next_batch(self, deadline: float) -> bool:
        remaining = deadline - self._loop.time()
        if remaining <= 0:
            return False
        fut = self._loop.create_future()
        self._waiters.append(fut)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(fut, remaining)
        return True

    async def wait_for(self, mtype: str, pred: Callable[[Any], bool] | None = None, *,
                       sysid: int | None = None, since: int | None = None,
                       timeout: float = 5.0, what: str = "") -> Any:
        """First ``mtype`` (from ``sysid``) after ``since`` satisfying ``pred``."""
        i = self.mark() if since is None else since
        deadline = self._loop.time() + timeout
        last = None
        while True:
            while i < len(self.received):
                _, m = self.received[i]
                i += 1
                if m.get_type() != mtype or (sysid is not None and m.get_srcSystem() != sysid):
                    continue
                last = m
                if pred is None or pred(m):
                    return m
            if not await self._next_batch(deadline):
                raise AssertionError(
                    f"port {self.port}: no {mtype}{f' from {sysid}' if sysid else ''} "
                    f"{what or 'matching'} within {timeout} s wall; last one: {last}")

    async def until(self, cond: Callable[[], bool], *, timeout: float = 5.0,
                    what: str = "condition") -> None:
        """Wait until ``cond()`` holds, re-checking it whenever a message arrives."""
        deadline = self._loop.time() + timeout
        while not cond():
            if not await self._next_batch(deadline):
                raise AssertionError(f"{what}: not reached within {timeout} s wall")

    async def collect(self, mtype: str, count: int, *, sysid: int | None = None,
                      since: int | None = None, timeout: float = 5.0) -> list:
        """``count`` messages of ``mtype`` (from ``sysid``) after ``since``."""
        start = self.mark() if since is None else since
        await self.until(lambda: len(self.messages(mtype, sysid, start)) >= count,
                         timeout=timeout, what=f"{count} x {mtype} on port {self.port}")
        return self.messages(mtype, sysid, start)[:count]

    # --- commands ---------------------------------------------------------------------

    async def command(self, sysid: int, command: int, *params: float,
                      timeout: float = 3.0) -> int:
        """COMMAND_LONG to ``sysid``; returns the COMMAND_ACK's result."""
        p = [*params, *[0.0] * (7 - len(params))]
        since = self.mark()
        self.mav.command_long_send(sysid, 1, command, 0, *p)
        ack = await self.wait_for("COMMAND_ACK", lambda m: m.command == command, sysid=sysid,
                                  since=since, timeout=timeout, what=f"for command {command}")
        assert ack.target_system == CLIENT_SYSID and ack.target_component == CLIENT_COMPID
        return ack.result

    async def set_mode(self, sysid: int, main: int, sub: int = 0) -> int:
        """MAV_CMD_DO_SET_MODE with a PX4 custom mode; returns the result."""
        return await self.command(
            sysid, mavutil.mavlink.MAV_CMD_DO_SET_MODE,
            mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    async def heartbeat(self, sysid: int, pred: Callable[[Any], bool] | None = None, *,
                        timeout: float = 5.0, what: str = "") -> Any:
        return await self.wait_for("HEARTBEAT", pred, sysid=sysid, timeout=timeout, what=what)

    async def ping_rtt(self, sysid: int, seq: int, *, timeout: float = 3.0) -> float:
        """Round trip of one PING to ``sysid`` [s, wall]."""
        since = self.mark()
        t0 = self._loop.time()
        self.mav.ping_send(int(t0 * 1e6), seq, 0, 0)
        await self.wait_for("PING", lambda m: m.seq == seq and m.target_system == CLIENT_SYSID,
                            sysid=sysid, since=since, timeout=timeout, what=f"reply {seq}")
        t1 = next(t for t, m in self.received[since:]
                  if m.get_type() == "PING" and m.seq == seq)
        return t1 - t0


# --- the fleet ------------------------------------------------------------------------


@dataclass
class Rig:
    """A running fleet, the port its streams go to, and pymavlink clients on those ports."""

    fleet: Fleet
    base_port: int
    clients: list[MavClient] = field(default_factory=list)

    @property
    def speed(self) -> float:
        return self.fleet.config.speed

    def wall(self, sim_seconds: float, margin: float = 3.0) -> float:
        """A wall-clock deadline for something that takes ``sim_seconds`` of vehicle time."""
        return sim_seconds / self.speed + margin


@pytest.fixture
async def start_fleet():
    """``await start_fleet(count, clients=True, **FleetConfig fields)`` -> Rig; stopped after.

    Vehicles listen on free ephemeral ports and send to a free block of ports; with
    ``clients`` a pymavlink client is bound on each of those ports (one with
    ``shared_port``) before the fleet starts, so no datagram is lost to a closed port.
    """
    rigs: list[Rig] = []

    async def start(count: int = 1, *, clients: bool = True, **kw) -> Rig:
        kw.setdefault("speed", 4.0)
        n_ports = 1 if kw.get("shared_port") else count
        base = free_udp_ports(n_ports)
        cfg = FleetConfig(count=count, base_port=base, bind_base_port=0, **kw)
        rig = Rig(Fleet(cfg), base)
        rigs.append(rig)
        if clients:
            rig.clients = [MavClient(base + k) for k in range(n_ports)]
        await rig.fleet.start()
        return rig

    yield start
    for rig in rigs:
        await rig.fleet.stop()
        for c in rig.clients:
            c.close()


def geo_offset(lat0: float, lon0: float, lat1: float, lon1: float) -> tuple[float, float]:
    """(north, east) of point 1 from point 0 [m], local tangent plane (as the emulator)."""
    north, east, _ = geo_to_ned(lat1, lon1, 0.0, GeoPoint(lat0, lon0, 0.0))
    return float(north), float(east)


def edited_mission(source: Path, out: Path, edits: Iterable[tuple[str, str]]) -> Path:
    """A copy of the mission file ``source`` written to ``out`` with each ``(old, new)``
    text edit made; every ``old`` must be in the file (a test mission that changed shape
    fails here, not in a flight that no longer tests what it says)."""
    text = source.read_text()
    for old, new in edits:
        assert old in text, f"{source.name}: no {old!r}"
        text = text.replace(old, new)
    out.write_text(text)
    return out


CLOSE_PAIR_EDITS = (("count: 3", "count: 2"),
                    ("columns: 3, spacing: 1.2", "columns: 2, spacing: 0.6"),
                    ("shape: line, spacing: 1.2", "shape: line, spacing: 0.6"),
                    ("[5.0, 0.0]]", "[2.0, 0.0]]"), ("time_limit: 40.0", "time_limit: 14.0"))
"""tests/missions/quick_3.yaml as two vehicles 0.6 m apart in a line on a 2 m leg: a pair
held closer than two estimates 0.5 m off the truth can tell apart."""


def grid_mission(n: int, rows: int, name: str, seconds: float = 4.0,
                 rate: float = 10.0) -> dict:
    """A mission dict: ``n`` vehicles in a grid of ``rows`` rows, 2 m apart, flying half a
    metre per second of ``seconds`` north with the apf solver (no game), no tlog or plots:
    the link and fleet tests' flight, whose subject is not the formation."""
    cols = n // rows
    return {
        "name": name,
        "vehicles": {"count": n, "radius": 0.15,
                     "layout": {"type": "grid", "rows": rows, "columns": cols, "spacing": 2.0}},
        "formations": [{"shape": "grid", "rows": rows, "columns": cols, "spacing": 2.0}],
        "leader": {"waypoints": [[0.0, 0.0], [0.5 * seconds, 0.0]], "speed": 0.5,
                   "altitude": 1.5},
        "solver": {"name": "apf"},
        "controller": {"rate": rate},
        "safety": {"min_vehicles": 1},
        "simulation": {"time_limit": seconds + 25.0},
        "recording": {"tlog": False, "plots": False},
    }
