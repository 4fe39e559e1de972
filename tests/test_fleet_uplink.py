"""The emulator's slow vehicle side (``FleetConfig.uplink_rate``, ``uplink_queue``) over
real UDP sockets, with pymavlink clients as the ground station.

The fleet runs on a clock the test can hold still (``HeldClock``): a burst of datagrams is
sent and read by the fleet's sockets while the emulator's clock stands, so which of them
were served at once, which wait and which are dropped is decided by the model alone, not
by how quickly a loaded machine reads them. Service times, waits and counts are checked on
the emulator's own clock (``Fleet.now``), never in wall time.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import MavClient, free_udp_ports
from pymavlink import mavutil

from sitl import cli
from sitl.fleet import Fleet, FleetConfig, _Uplink

mav = mavutil.mavlink
SPEED = 4.0
CMD = mav.MAV_CMD_GET_MESSAGE_INTERVAL
"""Every vehicle ACKs it (and answers MESSAGE_INTERVAL); it changes nothing."""


class HeldClock:
    """The loop's clock, which the test can hold still (``hold``) and let run on
    (``release``) from where it stood."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self._time = loop.time
        self._offset = 0.0
        self._held: float | None = None

    def __call__(self) -> float:
        return self._held if self._held is not None else self._time() - self._offset

    def hold(self) -> None:
        self._held = self()

    def release(self) -> None:
        assert self._held is not None
        self._offset = self._time() - self._held
        self._held = None


class Taps:
    """What the fleet's sockets read (arrival order, emulator time) and what reached the
    vehicles after the bottleneck (``_inbound``: order, the uplink's service time)."""

    def __init__(self, fleet: Fleet):
        self.fleet = fleet
        self.arrived: list[tuple[int, bytes, float]] = []
        self.served: list[tuple[int, bytes, float]] = []
        self.inbound_calls = 0
        self.direct = 0
        """Datagrams handed to the vehicles in the same callback that read them."""
        self._want = 0
        self._all_read = asyncio.Event()
        inbound = fleet._inbound

        def tap_inbound(i, ep, data, addr):
            self.inbound_calls += 1
            up = fleet._uplink
            self.served.append((i, data, up.served_at if up is not None else fleet.now()))
            inbound(i, ep, data, addr)

        fleet._inbound = tap_inbound  # type: ignore[method-assign]
        for ep in fleet.endpoints:
            ep.datagram_received = self._tap_endpoint(ep)  # type: ignore[method-assign]

    def _tap_endpoint(self, ep) -> Callable:
        received = ep.datagram_received

        def tap(data: bytes, addr) -> None:
            self.arrived.append((ep.indices[0], data, self.fleet.now()))
            before = self.inbound_calls
            received(data, addr)
            self.direct += self.inbound_calls > before
            if len(self.arrived) >= self._want:
                self._all_read.set()
        return tap

    async def all_read(self, count: int, timeout: float = 10.0) -> None:
        self._want = count
        if len(self.arrived) < count:
            self._all_read.clear()
            await asyncio.wait_for(self._all_read.wait(), timeout)


@pytest.fixture
async def rig():
    """``await rig(count, **FleetConfig fields)`` -> (fleet, clients, clock); a client per
    vehicle, each heard from its vehicle (so it knows where to send); stopped after."""
    made: list[tuple[Fleet, list[MavClient]]] = []

    async def start(count: int, **kw):
        clock = HeldClock(asyncio.get_running_loop())
        base = free_udp_ports(count)
        fleet = Fleet(FleetConfig(count=count, base_port=base, bind_base_port=0, speed=SPEED,
                                  **kw), clock=clock)
        clients = [MavClient(base + k) for k in range(count)]
        made.append((fleet, clients))
        await fleet.start()
        for k, c in enumerate(clients):
            await c.heartbeat(1 + k, timeout=5.0)
        return fleet, clients, clock

    yield start
    for fleet, clients in made:
        await fleet.stop()
        for c in clients:
            c.close()


def burst(clients: list[MavClient], per_vehicle: int) -> int:
    """``per_vehicle`` COMMAND_LONGs to each vehicle, all sent at once, round-robin;
    returns how many."""
    for _ in range(per_vehicle):
        for k, c in enumerate(clients):
            c.mav.command_long_send(1 + k, 1, CMD, 0, mav.MAVLINK_MSG_ID_HEARTBEAT,
                                    0, 0, 0, 0, 0, 0)
    return per_vehicle * len(clients)


def acks(clients: list[MavClient], marks: list[int]) -> int:
    return sum(len(c.messages("COMMAND_ACK", since=m)) for c, m in zip(clients, marks,
                                                                        strict=True))


async def until_acks(clients: list[MavClient], marks: list[int], count: int,
                     timeout: float = 10.0) -> None:
    await clients[0].until(lambda: acks(clients, marks) >= count, timeout=timeout,
                           what=f"{count} COMMAND_ACKs")


async def test_a_burst_is_served_in_order_no_faster_than_the_rate(rig):
    rate = 4.0
    fleet, clients, clock = await rig(4, uplink_rate=rate, uplink_queue=1000)
    taps = Taps(fleet)
    marks = [c.mark() for c in clients]
    clock.hold()
    k = burst(clients, 3)
    await taps.all_read(k)
    up = fleet.stats()["uplink"]
    # The first found the queue empty and the server free: handed on at once, no wait;
    # the rest wait their turn.
    assert (up["delivered"], up["queued"], up["dropped"]) == (1, k - 1, 0)
    assert up["max_wait_s"] == 0.0 and taps.direct == 1
    clock.release()
    await until_acks(clients, marks, k)
    for j, c in enumerate(clients):
        assert all(m.get_srcSystem() == 1 + j and m.result == mav.MAV_RESULT_ACCEPTED
                   for m in c.messages("COMMAND_ACK", since=marks[j]))
    up = fleet.stats()["uplink"]
    assert up == {"rate": rate, "queue": 1000, "delivered": k, "dropped": 0, "queued": 0,
                  "max_queued": k - 1, "max_wait_s": up["max_wait_s"]}
    assert fleet.dropped["queue"] == 0
    # In arrival order across the sockets, one every 1/rate simulated seconds: the server
    # never idled, so the last came (k - 1) / rate after the first.
    assert [(i, d) for i, d, _ in taps.served] == [(i, d) for i, d, _ in taps.arrived]
    served = np.array([t for _, _, t in taps.served])
    assert np.diff(served) == pytest.approx(np.full(k - 1, 1.0 / rate), abs=1e-9)
    waits = served - np.array([t for _, _, t in taps.arrived])
    assert up["max_wait_s"] == pytest.approx(waits.max(), abs=1e-9)
    # The whole burst arrived within a few physics steps of the emulator's clock.
    assert up["max_wait_s"] == pytest.approx((k - 1) / rate, abs=0.5 / rate)


async def test_a_full_queue_drops_exactly_the_overflow(rig):
    rate, queue = 2.0, 4
    fleet, clients, clock = await rig(3, uplink_rate=rate, uplink_queue=queue)
    taps = Taps(fleet)
    marks = [c.mark() for c in clients]
    clock.hold()
    k = burst(clients, 10)
    await taps.all_read(k)
    # One served at once, `queue` waiting, every other one dropped.
    overflow = k - 1 - queue
    up = fleet.stats()["uplink"]
    assert (up["delivered"], up["queued"], up["dropped"]) == (1, queue, overflow)
    assert fleet.dropped == {"loss": 0, "cut": 0, "queue": overflow}
    clock.release()
    await until_acks(clients, marks, 1 + queue)
    up = fleet.stats()["uplink"]
    assert (up["delivered"], up["queued"], up["dropped"]) == (1 + queue, 0, overflow)
    assert up["max_queued"] == queue
    assert up["max_wait_s"] == pytest.approx(queue / rate, abs=0.5 / rate)
    # The ACKs are the delivered ones: the first 1 + queue datagrams to arrive.
    assert acks(clients, marks) == up["delivered"]
    first = [i for i, _, _ in taps.arrived[:1 + queue]]
    for j, c in enumerate(clients):
        assert len(c.messages("COMMAND_ACK", since=marks[j])) == first.count(j)
    assert [(i, d) for i, d, _ in taps.served] == [(i, d) for i, d, _ in taps.arrived[:1 + queue]]


async def test_stop_discards_what_waits_and_cancels_the_service(rig):
    fleet, clients, clock = await rig(2, uplink_rate=1.0, uplink_queue=50)
    taps = Taps(fleet)
    clock.hold()
    k = burst(clients, 5)
    await taps.all_read(k)
    up = fleet._uplink
    assert up is not None and len(up.queue) == k - 1 and up._timer is not None
    await fleet.stop()
    assert not up.queue and up._timer is None
    assert fleet.stats()["uplink"]["delivered"] == 1
    up.arrive(fleet.endpoints[0] if fleet.endpoints else None, b"", None)  # type: ignore[arg-type]
    assert len(taps.served) == 1  # nothing reaches the vehicles after stop


async def test_off_by_default_datagrams_go_straight_to_the_vehicles(rig):
    fleet, clients, _ = await rig(2)
    assert fleet.config.uplink_rate is None and fleet._uplink is None
    taps = Taps(fleet)
    marks = [c.mark() for c in clients]
    k = burst(clients, 20)
    await until_acks(clients, marks, k)
    # Each handed on in the callback that read it: no queue, no added latency.
    assert taps.direct == len(taps.arrived) == k
    assert fleet.dropped == {"loss": 0, "cut": 0, "queue": 0}
    assert fleet.stats()["uplink"] == {"rate": None, "queue": 256, "delivered": 0,
                                       "dropped": 0, "queued": 0, "max_queued": 0,
                                       "max_wait_s": 0.0}


class _StubFleet:
    """What ``_Uplink`` uses of a fleet: its clock, speed, drop counters and ``_inbound``."""

    def __init__(self, speed: float):
        self.t = 0.0
        self.config = SimpleNamespace(speed=speed)
        self.dropped = {"queue": 0}
        self.got: list[tuple[bytes, float]] = []
        self.uplink: _Uplink | None = None

    def now(self) -> float:
        return self.t

    def _inbound(self, i, ep, data, addr) -> None:
        assert self.uplink is not None
        self.got.append((data, self.uplink.served_at))


class _StubLoop:
    """Records the timers ``_Uplink`` sets; the test fires them itself, late or not."""

    def __init__(self):
        self.timers: list[tuple[float, Callable[[], None]]] = []

    def call_later(self, delay: float, fn: Callable[[], None]) -> SimpleNamespace:
        self.timers.append((delay, fn))
        return SimpleNamespace(cancel=lambda: None)


def test_a_late_wake_up_serves_all_that_is_due_at_their_nominal_times():
    """Due-time arithmetic: a timer that fires late hands on every datagram due by then,
    each at its own time (no drift below the rate), and an idle server saves no credit
    (no burst above it)."""
    fleet = _StubFleet(speed=2.0)
    up = _Uplink(fleet, rate=10.0, capacity=100)  # type: ignore[arg-type]
    fleet.uplink = up
    loop = _StubLoop()
    up.open(loop)  # type: ignore[arg-type]
    ep = SimpleNamespace(indices=[0])
    for k in range(6):
        up.arrive(ep, bytes([k]), None)  # type: ignore[arg-type]
    assert fleet.got == [(b"\x00", 0.0)] and len(up.queue) == 5
    ((delay, wake),) = loop.timers
    assert delay == pytest.approx(0.1 / 2.0)  # 1/rate of simulated time at speed 2
    fleet.t = 0.35  # the timer fires 0.25 s of simulated time late
    wake()
    assert fleet.got[1:] == [(bytes([k]), pytest.approx(0.1 * k)) for k in (1, 2, 3)]
    assert loop.timers[-1][0] == pytest.approx((0.4 - 0.35) / 2.0)  # the next at 0.4
    fleet.t = 0.4
    loop.timers[-1][1]()
    fleet.t = 0.5
    loop.timers[-1][1]()
    assert [t for _, t in fleet.got] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    assert not up.queue and up.max_wait == pytest.approx(0.5)
    # Idle for a while, then a burst: one at once, the next a full interval later.
    fleet.t = 3.0
    up.arrive(ep, b"a", None)  # type: ignore[arg-type]
    up.arrive(ep, b"b", None)  # type: ignore[arg-type]
    assert fleet.got[-1] == (b"a", 3.0) and len(up.queue) == 1
    fleet.t = 3.1
    loop.timers[-1][1]()
    assert fleet.got[-1] == (b"b", pytest.approx(3.1))
    assert up.delivered == 8 and up.dropped == 0


def test_lockstep_receive_is_not_rate_limited():
    from commander.dialect.codec import Codec

    fleet = Fleet(FleetConfig(count=1, uplink_rate=1.0, uplink_queue=1))
    gcs = Codec(255, 190)
    cmd = gcs.encode(gcs.mav.command_long_encode(1, 1, CMD, 0, 0, 0, 0, 0, 0, 0, 0))
    for _ in range(5):
        fleet.receive(0, cmd)
    assert fleet.autopilots[0].counters["commands"] == 5
    assert fleet.dropped["queue"] == 0 and fleet.stats()["uplink"]["delivered"] == 0


@pytest.mark.parametrize(("rate", "queue"), [(0.0, 1), (1.0, 0), (-3.0, 5)])
def test_fleet_refuses_a_bad_uplink(rate, queue):
    with pytest.raises(ValueError, match="uplink"):
        Fleet(FleetConfig(count=1, uplink_rate=rate, uplink_queue=queue))


# --- the command line -------------------------------------------------------------------

SWARM = Path(sys.executable).with_name("swarm")


@pytest.mark.parametrize("argv0", [[sys.executable, "-m", "sitl"], [str(SWARM), "sitl"]],
                         ids=["python -m sitl", "swarm sitl"])
def test_cli_refuses_a_zero_uplink_rate_naming_it(argv0):
    proc = subprocess.run([*argv0, "--uplink-rate", "0"], capture_output=True, text=True,
                          timeout=30)
    assert proc.returncode == 2
    assert "--uplink-rate" in proc.stderr and "> 0" in proc.stderr


def _parser():
    import argparse

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p


@pytest.mark.parametrize(("argv", "flag"), [
    (["--uplink-rate", "-1"], "--uplink-rate"), (["--uplink-rate", "fast"], "--uplink-rate"),
    (["--uplink-rate", "inf"], "--uplink-rate"), (["--uplink-queue", "0"], "--uplink-queue"),
    (["--uplink-queue", "1.5"], "--uplink-queue"),
])
def test_cli_bad_uplink_values_exit_2(argv, flag, capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(argv)
    assert e.value.code == 2
    assert flag in capsys.readouterr().err


def test_cli_uplink_options_reach_the_fleet_config():
    p = _parser()
    cfg = cli.config_from_args(p.parse_args(["--uplink-rate", "250", "--uplink-queue", "64"]))
    assert (cfg.uplink_rate, cfg.uplink_queue) == (250.0, 64)
    cfg = cli.config_from_args(p.parse_args([]))
    assert (cfg.uplink_rate, cfg.uplink_queue) == (None, 256)
