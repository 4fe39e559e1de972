"""Unsigned links: pinned sources and the vehicle clock, in memory and over real UDP.

The attack of issue 10: while a mission flies, a second program sends LOCAL_POSITION_NED
(with GLOBAL_POSITION_INT and HEARTBEAT) claiming system id 2 from another address, with
a larger time_boot_ms. The station must believe only the route vehicle 2 was discovered
on, say so once, and keep taking the genuine stream.
"""

from __future__ import annotations

import asyncio
import json
import socket
from pathlib import Path

import numpy as np
import pytest

from commander.dialect import Codec, mavlink
from commander.dialect.constants import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from commander.link.events import RouteChanged, SecondSource, VehicleRebooted
from commander.link.protocol import Station
from commander.link.transport import mav_factory
from commander.mission import load_mission
from commander.record import read_telemetry
from commander.swarm import RunOptions
from commander.swarm.run import SwarmRun

MISSION = Path(__file__).parent / "missions" / "quick_3.yaml"
VEHICLE = ("127.0.0.1", 14541)
FORGER = ("127.0.0.1", 40000)


class Sender:
    """Frames as system ``sysid`` sends them, decoded as the station receives them."""

    def __init__(self, sysid: int = 2):
        self.tx, self.rx = Codec(sysid, 1), Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)

    def __call__(self, build) -> mavlink.MAVLink_message:
        (msg,) = self.rx.decode(self.tx.encode(build(self.tx.mav)))
        return msg

    def position(self, boot_ms: int, x: float, y: float = 0.0, z: float = -1.5):
        return self(lambda m: m.local_position_ned_encode(boot_ms, x, y, z, 0.0, 0.0, 0.0))

    def heartbeat(self):
        return self(lambda m: m.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink.MAV_STATE_STANDBY))


def events_of(station: Station, kind: type) -> list:
    out = []
    while (ev := station.next_event()) is not None:
        if isinstance(ev, kind):
            out.append(ev)
    return out


def genuine_and_forged(station: Station, seconds: float, *, forged_from=FORGER,
                       start: float = 0.0) -> Sender:
    """Vehicle 2 at x = t on VEHICLE (20 Hz); a forger at x = t + 5, 100 s ahead on its
    clock, at 20 Hz with heartbeats, from ``forged_from``."""
    vehicle, forger = Sender(), Sender()
    for k in range(int(seconds * 20)):
        t = start + k / 20
        boot = int(t * 1000) + 5000
        if k % 20 == 0:
            station.receive(vehicle.heartbeat(), t, VEHICLE)
        station.receive(vehicle.position(boot, t), t, VEHICLE)
        station.receive(forger.heartbeat(), t + 0.01, forged_from)
        station.receive(forger.position(boot + 100_000, t + 5.0), t + 0.01, forged_from)
    return vehicle


# --- the station in memory -------------------------------------------------------------

def test_frames_from_a_second_source_are_dropped_counted_and_reported_once():
    station = Station(mav_factory())
    station.expect([1, 2, 3])
    genuine_and_forged(station, 3.0)
    lk = station.links[2]
    # The genuine stream goes on: the last sample is the vehicle's, not the forger's.
    assert lk.telemetry.position[0] == pytest.approx(2.95)
    assert station.view is not None and station.view.position[1, 0] == pytest.approx(2.95)
    assert lk.counters.rx_second_source == 120  # 60 heartbeats + 60 positions
    assert lk.other_sources == {FORGER: 120}
    assert lk.source == VEHICLE
    (ev,) = events_of(station, SecondSource)
    assert ev.text == "vehicle 2: frames from a second source 127.0.0.1:40000 ignored"
    # A live vehicle keeps its route whatever the forger's heartbeats say.
    assert lk.counters.rx_ahead == 0 and lk.counters.rx_out_of_order == 0


def test_a_vehicle_that_reconnects_from_a_new_address_is_followed_after_its_old_route_died():
    station = Station(mav_factory(), route_timeout=3.0)
    v = Sender()
    station.receive(v.heartbeat(), 0.0, VEHICLE)
    station.receive(v.position(1000, 1.0), 0.0, VEHICLE)
    moved = ("127.0.0.1", 50000)
    # The old route falls silent at t = 0; the same vehicle talks from a new port.
    for k, t in enumerate([0.5, 1.5, 2.5]):
        assert station.receive(v.heartbeat(), t, moved) is None, k  # old route not dead yet
    assert station.receive(v.position(3600, 9.0), 2.6, moved) is None
    assert station.links[2].telemetry.position[0] == 1.0
    # Past the route timeout, three heartbeats in a row on the new route move it.
    assert station.receive(v.heartbeat(), 3.5, moved) is not None
    (ev,) = events_of(station, RouteChanged)
    assert (ev.old, ev.new) == ("127.0.0.1:14541", "127.0.0.1:50000")
    assert station.receive(v.position(4600, 7.0), 3.6, moved) is not None
    assert station.links[2].telemetry.position[0] == 7.0
    # ... and now the old address is the second source.
    assert station.receive(v.position(4700, 1.0), 3.7, VEHICLE) is None
    assert [e.source for e in events_of(station, SecondSource)] == ["127.0.0.1:14541"]


def test_a_heartbeat_gap_restarts_the_new_routes_count():
    station = Station(mav_factory(), route_timeout=1.0)
    v = Sender()
    station.receive(v.heartbeat(), 0.0, VEHICLE)
    moved = ("127.0.0.1", 50000)
    for t in (2.0, 3.0, 6.0, 7.0):  # 3 s between the 2nd and 3rd: not a steady stream
        assert station.receive(v.heartbeat(), t, moved) is None
    assert station.receive(v.heartbeat(), 8.0, moved) is not None


def test_a_far_future_time_boot_ms_on_the_vehicles_own_route_does_not_freeze_it():
    station = Station(mav_factory())
    v = Sender()
    for k in range(60):  # 3 s at 20 Hz: the clock offset is learnt
        station.receive(v.position(5000 + 50 * k, k / 20), k / 20, VEHICLE)
    lk = station.links[2]
    # One sample 1000 s ahead, then the genuine stream again.
    assert station.receive(v.position(5000 + 1_000_000, 99.0), 3.0, VEHICLE) is not None
    assert lk.telemetry.position[0] == pytest.approx(2.95)
    assert lk.counters.rx_ahead == 1
    for k in range(60, 80):
        station.receive(v.position(5000 + 50 * k, k / 20), k / 20, VEHICLE)
    assert lk.telemetry.position[0] == pytest.approx(79 / 20)
    # A datagram overtaken by a newer one is dropped as late, not taken as a step back.
    station.receive(v.position(5000 + 50 * 70, -1.0), 4.0, VEHICLE)
    assert lk.telemetry.position[0] == pytest.approx(79 / 20)
    assert lk.counters.rx_out_of_order == 1
    assert events_of(station, VehicleRebooted) == []


def test_an_offset_learnt_while_the_vehicle_clock_lagged_is_relearnt_from_the_stream():
    station = Station(mav_factory())
    v = Sender()
    for k in range(20):  # the first second: the vehicle's clock 3 s behind its pace
        station.receive(v.position(10_000 + 50 * k, 0.0), k / 20, VEHICLE)
    lk = station.links[2]
    # It catches up: ahead of the learnt offset, dropped until a heartbeat shows a steady
    # stream, then followed.
    station.receive(v.position(13_000 + 50 * 20, 1.0), 1.2, VEHICLE)
    station.receive(v.position(13_000 + 50 * 21, 1.0), 1.25, VEHICLE)
    assert lk.telemetry.position[0] == 0.0 and lk.counters.rx_ahead == 2
    station.receive(v.heartbeat(), 1.28, VEHICLE)
    station.receive(v.position(13_000 + 50 * 22, 2.0), 1.3, VEHICLE)
    assert lk.telemetry.position[0] == 2.0 and lk.counters.clock_resyncs == 1
    station.receive(v.position(13_000 + 50 * 23, 2.5), 1.35, VEHICLE)
    assert lk.telemetry.position[0] == 2.5


def test_a_reboot_is_told_by_the_clock_going_back_with_a_heartbeat_between():
    station = Station(mav_factory())
    v = Sender()
    for k in range(100):  # 5 s of flight, 20 s after boot
        station.receive(v.position(20_000 + 50 * k, 1.0), k / 20, VEHICLE)
    lk = station.links[2]
    # Restarted: time_boot_ms from 0. Without a heartbeat the old clock still stands ...
    station.receive(v.position(100, 2.0), 5.1, VEHICLE)
    station.receive(v.position(150, 2.0), 5.15, VEHICLE)
    assert lk.telemetry.position[0] == 1.0 and events_of(station, VehicleRebooted) == []
    # ... a heartbeat, and the next sample on the new clock starts it afresh.
    station.receive(v.heartbeat(), 5.2, VEHICLE)
    station.receive(v.position(300, 3.0), 5.3, VEHICLE)
    assert lk.telemetry.position[0] == 3.0
    (ev,) = events_of(station, VehicleRebooted)
    assert (ev.old_boot_ms, ev.new_boot_ms) == (20_000 + 50 * 99, 300)
    station.receive(v.position(350, 3.5), 5.35, VEHICLE)
    assert lk.telemetry.position[0] == 3.5


def test_non_finite_positions_are_dropped_and_counted():
    station = Station(mav_factory())
    v = Sender()
    station.receive(v.position(1000, 1.0), 0.0, VEHICLE)
    station.receive(v.position(1050, float("nan")), 0.05, VEHICLE)
    station.receive(v.position(1100, 2.0, float("inf")), 0.1, VEHICLE)
    lk = station.links[2]
    assert lk.counters.rx_non_finite == 2
    assert lk.telemetry.position[0] == 1.0 and np.all(np.isfinite(lk.telemetry.position))


# --- over real UDP: the attack of the issue ------------------------------------------------

SPEED = 1.0
"""Real time: the emulator, the commander and the forger share the test's process, and a
faster clock makes the control ticks late whenever the cores are shared (the flight then
runs out of its time limit, forger or not)."""
FORGE_HZ = 20.0
ARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED


async def _forge(run: SwarmRun, sent: list[int]) -> None:
    """Once the mission loop runs, send vehicle 2's position 5 m east of the truth, 100 s
    ahead on its clock, from a socket of our own, to the commander's port for vehicle 2."""
    while run.phase != "mission" or run.fleet is None:
        await asyncio.sleep(0.02)
    fleet = run.fleet
    port = fleet.config.base_port + 1
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    tx = Codec(2, 1)
    mav = tx.mav
    try:
        while run.phase == "mission":
            ap = fleet.autopilots[1]
            p = fleet.state.pos[1] - fleet.origins[1]
            boot = ap.time_boot_ms() + 100_000
            for msg in (
                mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                     ARMED, ap.custom_mode, mavlink.MAV_STATE_ACTIVE),
                mav.local_position_ned_encode(boot, float(p[0]), float(p[1]) + 5.0,
                                              float(p[2]), 0.0, 0.0, 0.0),
                mav.global_position_int_encode(boot, 0, 0, 0, 0, 0, 0, 0, 0),
            ):
                sock.sendto(tx.encode(msg), ("127.0.0.1", port))
                sent[0] += 1
            await asyncio.sleep(1.0 / FORGE_HZ)
    finally:
        sock.close()


def test_forged_position_from_a_second_address_cannot_move_a_vehicle(tmp_path):
    # Arrival within 0.5 m instead of 0.2: this test is about what the commander believes,
    # and on shared cores the control ticks run late and the vehicles hover a few tenths
    # off their slots (the flight's precision is tests/test_swarm.py's business).
    mission = load_mission(MISSION).with_overrides(arrival_tolerance=0.5)
    options = RunOptions(speed=SPEED, display="quiet", out_dir=tmp_path, plots=False)

    async def attack():
        run = SwarmRun(mission, options)
        sent = [0]
        forger = asyncio.ensure_future(_forge(run, sent))
        try:
            res = await run.run()
        finally:
            forger.cancel()
        return run, res, sent[0]

    run, res, sent = asyncio.run(attack())
    assert sent > 60, "the forger never got going"
    assert res.outcome == "completed", res.reason
    link = res.summary["link"]
    assert link["second_source"].get("2", link["second_source"].get(2, 0)) >= sent * 0.9
    events = [json.loads(x) for x in (res.run_dir / "events.jsonl").read_text().splitlines()]
    notices = [e for e in events if "second source" in e["text"]]
    assert len(notices) == 1 and notices[0]["sysid"] == 2
    assert notices[0]["text"].startswith("vehicle 2: frames from a second source 127.0.0.1:")
    assert not any("geofence" in e["text"] for e in events)
    # What the commander recorded of vehicle 2 is where the emulator had it, not 5 m east
    # (within the link's latency: under load a sample trails a vehicle at 1 m/s by tenths).
    tel = read_telemetry(res.run_dir)
    rows = tel["phase"] == "mission"
    err = np.hypot(tel["x"][rows, 1] - tel["true_x"][rows, 1],
                   tel["y"][rows, 1] - tel["true_y"][rows, 1])
    assert rows.sum() > 50 and np.median(err) < 0.2 and np.nanmax(err) < 2.0
    assert run.station is not None and run.station.links[2].counters.rx_ahead == 0


async def test_a_flooded_port_is_read_dry_at_each_wake_up(udp_ports):
    """asyncio hands over one datagram per socket per turn of the loop; a flood into a
    vehicle's port must not queue its telemetry behind it, so the transport drains the
    socket itself."""
    from commander.link import urls
    from commander.link.transport import Transport

    port = udp_ports(1)
    station = Station(mav_factory())
    loop = asyncio.get_running_loop()
    tr = Transport(urls.parse_all([f"udpin://127.0.0.1:{port}"]), station, clock=loop.time)
    await tr.open()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx = Codec(2, 1)
        for k in range(40):
            sock.sendto(tx.encode(tx.mav.local_position_ned_encode(
                k, float(k), 0, 0, 0, 0, 0)), ("127.0.0.1", port))
        for _ in range(3):  # a few turns of the loop: without the drain, 3 datagrams
            await asyncio.sleep(0)
        assert tr.conns[0].stats.rx_datagrams == 40
        assert station.links[2].telemetry.position[0] == 39.0
    finally:
        sock.close()
        tr.close()
