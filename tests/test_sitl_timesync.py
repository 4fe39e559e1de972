"""The vehicle's own TIMESYNC stream, as PX4 v1.15's onboard link sends it: requests
(``tc1 = 0``, ``ts1`` the time since boot [ns]) at 10 Hz, set by SET_MESSAGE_INTERVAL
like every stream (0 stops it), and the ground station's answers taken by the vehicle;
over UDP the commander's own Station and Transport answer them."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from conftest import free_udp_ports

from commander.dialect.codec import Codec, mavlink
from commander.link import urls
from commander.link.protocol import Station
from commander.link.transport import Transport, mav_factory
from sitl.autopilot import DEFAULT_RATES, Sense
from sitl.fleet import Fleet, FleetConfig

TIMESYNC = mavlink.MAVLINK_MSG_ID_TIMESYNC


def _decoded(fleet: Fleet, rx: Codec) -> list:
    out = [m for _, data, _ in fleet.outbox for m in rx.decode(data)]
    fleet.outbox.clear()
    return out


def test_the_vehicle_requests_timesync_at_px4s_rate_on_its_telemetry_clock():
    assert DEFAULT_RATES["TIMESYNC"] == 10.0
    fleet = Fleet(FleetConfig(count=1, rate=50.0))
    rx = Codec(255, 190)
    for _ in range(100):  # 2 s
        fleet.tick(0.02)
    msgs = _decoded(fleet, rx)
    requests = [m for m in msgs if m.get_type() == "TIMESYNC"]
    assert len(requests) == pytest.approx(20, abs=1)
    assert all(m.tc1 == 0 for m in requests)
    stamps = {m.time_boot_ms for m in msgs if m.get_type() == "LOCAL_POSITION_NED"}
    # Each request is stamped on the clock of time_boot_ms, at an update's time.
    assert all(min(abs(m.ts1 / 1e6 - t) for t in stamps) <= 1.0 for m in requests)
    assert [m.ts1 for m in requests] == sorted(m.ts1 for m in requests)


def _command(tx: Codec, msg_id: int, interval_us: float) -> bytes:
    return tx.encode(tx.mav.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                msg_id, interval_us, 0, 0, 0, 0, 0))


def test_set_message_interval_sets_and_stops_the_stream():
    fleet = Fleet(FleetConfig(count=1, rate=50.0))
    tx, rx = Codec(255, 190), Codec(255, 190)

    def requests(seconds: float) -> int:
        for _ in range(round(seconds * 50)):
            fleet.tick(0.02)
        return sum(1 for m in _decoded(fleet, rx) if m.get_type() == "TIMESYNC")

    fleet.receive(0, _command(tx, TIMESYNC, 500_000))  # 2 Hz
    acks = [m for m in _decoded(fleet, rx) if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [
        (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)]
    assert requests(2.0) == pytest.approx(4, abs=1)
    fleet.receive(0, _command(tx, TIMESYNC, -1))  # stop
    assert requests(2.0) == 0
    fleet.receive(0, _command(tx, TIMESYNC, 0))  # the default: PX4's 10 Hz
    assert requests(2.0) == pytest.approx(20, abs=1)
    fleet.receive(0, tx.encode(tx.mav.command_long_encode(
        1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, TIMESYNC, 0, 0, 0, 0, 0, 0)))
    (interval,) = [m for m in _decoded(fleet, rx) if m.get_type() == "MESSAGE_INTERVAL"]
    assert (interval.message_id, interval.interval_us) == (TIMESYNC, 100_000)


def test_an_answer_is_taken_once_and_only_for_a_request_of_the_vehicles():
    fleet = Fleet(FleetConfig(count=1, rate=50.0))
    ap = fleet.autopilots[0]
    tx, rx = Codec(255, 190), Codec(255, 190)
    fleet.tick(0.02)
    (req,) = [m for m in _decoded(fleet, rx) if m.get_type() == "TIMESYNC"]
    fleet.tick(0.02)
    fleet.tick(0.02)
    _decoded(fleet, rx)
    answer = tx.encode(tx.mav.timesync_encode(5_000_000_000, req.ts1))
    fleet.receive(0, answer)
    assert ap.counters["timesync_answers"] == 1
    assert ap.timesync_rtt == pytest.approx(0.04)
    assert not [m for m in _decoded(fleet, rx) if m.get_type() == "TIMESYNC"]  # no reply
    fleet.receive(0, answer)  # the same answer again
    fleet.receive(0, tx.encode(tx.mav.timesync_encode(5_000_000_000, req.ts1 + 1)))
    assert ap.counters["timesync_answers"] == 1
    # A request of the ground station's is still answered.
    fleet.receive(0, tx.encode(tx.mav.timesync_encode(0, 777)))
    (reply,) = [m for m in _decoded(fleet, rx) if m.get_type() == "TIMESYNC"]
    assert reply.ts1 == 777 and reply.tc1 > 0


def test_an_autopilot_alone_streams_requests_too():
    fleet = Fleet(FleetConfig(count=1))
    ap = fleet.autopilots[0]
    sense = Sense(pos=np.zeros(3), vel=np.zeros(3), yaw=0.0)
    ap.update(0.5, sense)
    rx = Codec(255, 190)
    msgs = [m for data, _ in ap.datagrams_to_send() for m in rx.decode(data)]
    (req,) = [m for m in msgs if m.get_type() == "TIMESYNC"]
    assert (req.tc1, req.ts1) == (0, 500_000_000)


async def test_the_commanders_answers_reach_the_vehicles_over_udp():
    n = 3
    base = free_udp_ports(n)
    loop = asyncio.get_running_loop()
    station = Station(mav_factory())
    tr = Transport(urls.parse_all([f"udpin://127.0.0.1:{base}+{n}"]), station,
                   clock=loop.time)
    await tr.open()
    fleet = Fleet(FleetConfig(count=n, base_port=base, bind_base_port=0, rate=50.0))
    await fleet.start()
    try:
        deadline = loop.time() + 10.0
        while loop.time() < deadline and not all(
                ap.counters["timesync_answers"] >= 10 for ap in fleet.autopilots):
            await asyncio.sleep(0.05)
    finally:
        await fleet.stop()
        tr.close()
    for ap in fleet.autopilots:
        assert ap.counters["timesync_answers"] >= 10, ap.counters
        assert 0.0 <= ap.timesync_rtt < 1.0
    assert {lk.sysid for lk in station.links.values()} == {1, 2, 3}
