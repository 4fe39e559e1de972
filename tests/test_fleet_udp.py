"""The emulator fleet over real UDP sockets, with pymavlink as the ground station.

Each test starts a fleet on free ports (``start_fleet`` in conftest) at several times real
speed; waits are in wall time, vehicle behaviour is checked in vehicle (simulated) time,
read from the messages' ``time_boot_ms``.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import armed, free_udp_ports, geo_offset, px4_mode, sim_time
from pymavlink import mavutil
from pymavlink.dialects.v20 import common

from commander.dialect.px4 import (
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_TAKEOFF,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
)
from sitl import cli
from sitl.faults import VehicleFaults
from sitl.fleet import Fleet, FleetConfig, network_sizes

mav = mavutil.mavlink
HOLD = (PX4_MAIN_AUTO, PX4_AUTO_LOITER)
VEL_ONLY = 0b110111000111  # type_mask: ignore position, acceleration, yaw and yaw rate
TAKEOFF_DEFAULT = (math.nan, 0, 0, math.nan, math.nan, math.nan, math.nan)
"""MAV_CMD_NAV_TAKEOFF params as MAVSDK sends them: NaN altitude = MIS_TAKEOFF_ALT."""


async def wait_ready(c, sysid: int, rig) -> None:
    """Wait as a client does before arming: PX4 refuses while its estimator settles after
    boot, and SYS_STATUS says when it would accept (PREARM_CHECK in the health bits)."""
    await c.wait_for(
        "SYS_STATUS",
        lambda m: m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK,
        sysid=sysid, since=0, timeout=rig.wall(rig.fleet.config.ready_after + 1.5),
        what="ready to arm")


async def arm_with_home(c, sysid: int, rig):
    """Wait until ready, arm; returns the HOME_POSITION PX4 sends on arming (home moves to
    where the vehicle believes it is), the reference of every height that follows."""
    await wait_ready(c, sysid, rig)
    since = c.mark()
    assert await c.command(sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    return await c.wait_for("HOME_POSITION", sysid=sysid, since=since, timeout=1.0,
                            what="sent on arming")


def _param_float(value: float) -> float:
    return float(np.float32(value))


def _int_to_wire(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def _int_from_wire(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


# --- heartbeats, ports and frames -----------------------------------------------------


async def test_heartbeats_px4_encoding_one_port_per_vehicle(start_fleet):
    rig = await start_fleet(3)
    for i, client in enumerate(rig.clients):
        hbs = await client.collect("HEARTBEAT", 2, since=0, timeout=rig.wall(2.0))
        for hb in hbs:
            assert hb.get_srcSystem() == 1 + i and hb.get_srcComponent() == 1
            assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
            assert hb.type == mav.MAV_TYPE_QUADROTOR
            assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert not armed(hb)
            assert px4_mode(hb) == HOLD
            assert hb.system_status == mav.MAV_STATE_STANDBY
            assert hb.custom_mode == (PX4_MAIN_AUTO << 16) | (PX4_AUTO_LOITER << 24)
        # Only vehicle i reaches port base+i, and it sends from the port it listens on.
        assert {m.get_srcSystem() for _, m in client.received} == {1 + i}
        assert client.conn.clients == {("127.0.0.1", rig.fleet.local_port(i))}


async def test_shared_port_carries_all_systems_and_demuxes_commands(start_fleet):
    rig = await start_fleet(3, shared_port=True)
    (client,) = rig.clients
    for sysid in (1, 2, 3):
        await client.heartbeat(sysid, timeout=rig.wall(2.0))
    assert len({rig.fleet.local_port(i) for i in range(3)}) == 1
    await wait_ready(client, 2, rig)
    assert await client.command(2, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    await client.heartbeat(2, armed, what="armed")
    for sysid in (1, 3):
        hb = await client.heartbeat(sysid)
        assert not armed(hb)
    # Every vehicle got the datagram; only the addressed one acted and answered.
    assert [m.get_srcSystem() for m in client.messages("COMMAND_ACK")] == [2]
    assert [ap.armed for ap in rig.fleet.autopilots] == [False, True, False]


async def test_a_second_ground_station_that_talks_gets_the_streams_too(start_fleet):
    rig = await start_fleet(1)
    (c,) = rig.clients
    await c.heartbeat(1, timeout=rig.wall(1.0))
    loop = asyncio.get_running_loop()
    gcs2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs2.setblocking(False)
    gcs2.bind(("127.0.0.1", 0))
    enc = common.MAVLink(None, srcSystem=254, srcComponent=190)
    parser = common.MAVLink(None)
    try:
        gcs2.sendto(bytes(enc.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                               0, 0, 0).pack(enc)),
                    ("127.0.0.1", rig.fleet.local_port(0)))
        seen: set[str] = set()
        while "HEARTBEAT" not in seen or "LOCAL_POSITION_NED" not in seen:
            data, addr = await asyncio.wait_for(loop.sock_recvfrom(gcs2, 65536), 3.0)
            assert addr == ("127.0.0.1", rig.fleet.local_port(0))
            msgs = parser.parse_buffer(data) or []
            assert all(m.get_srcSystem() == 1 for m in msgs)
            seen.update(m.get_type() for m in msgs)
    finally:
        gcs2.close()
    assert rig.fleet.autopilots[0].last_gcs_heartbeat > 0
    # The first ground station still gets everything.
    await c.wait_for("LOCAL_POSITION_NED")


async def test_own_origins_local_near_zero_global_on_grid(start_fleet):
    spacing = 3.0
    rig = await start_fleet(4, spacing=spacing)  # 2 x 2 grid
    local, geo = [], []
    for i, c in enumerate(rig.clients):
        lp = await c.collect("LOCAL_POSITION_NED", 10, sysid=1 + i, since=0,
                             timeout=rig.wall(1.0))
        gp = await c.collect("GLOBAL_POSITION_INT", 10, sysid=1 + i, since=0,
                             timeout=rig.wall(2.0))
        local.append(np.mean([[m.x, m.y, m.z] for m in lp], axis=0))
        geo.append(np.mean([[m.lat * 1e-7, m.lon * 1e-7] for m in gp], axis=0))
    local = np.array(local)  # (4, 3)
    np.testing.assert_allclose(local, 0.0, atol=0.1)
    grid = np.array([[0, 0], [0, spacing], [spacing, 0], [spacing, spacing]])
    ne = np.array([geo_offset(*geo[0], *g) for g in geo])  # (4, 2)
    np.testing.assert_allclose(ne, grid, atol=0.1)


async def test_shared_origin_local_equals_grid(start_fleet):
    spacing = 2.5
    rig = await start_fleet(4, spacing=spacing, shared_origin=True, shared_port=True)
    (client,) = rig.clients
    grid = np.array([[0, 0], [0, spacing], [spacing, 0], [spacing, spacing]])
    for i in range(4):
        lp = await client.collect("LOCAL_POSITION_NED", 10, sysid=1 + i, timeout=rig.wall(1.0))
        xy = np.mean([[m.x, m.y] for m in lp], axis=0)
        np.testing.assert_allclose(xy, grid[i], atol=0.1)
        origin = await client.wait_for("GPS_GLOBAL_ORIGIN", sysid=1 + i, since=0)
        assert (origin.latitude, origin.longitude) == (
            round(rig.fleet.config.home.lat * 1e7), round(rig.fleet.config.home.lon * 1e7))


# --- flying -----------------------------------------------------------------------------


async def test_arm_takeoff_offboard_land(start_fleet):
    rig = await start_fleet(2)
    c = rig.clients[1]
    sysid = 2
    hb = await c.heartbeat(sysid, timeout=rig.wall(1.0))
    assert not armed(hb)

    since = c.mark()
    c.mav.param_request_read_send(sysid, 1, b"MIS_TAKEOFF_ALT", -1)
    pv = await c.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=since)
    takeoff_alt = pv.param_value
    assert takeoff_alt == pytest.approx(2.5)

    # No setpoint stream yet: PX4 refuses offboard.
    assert await c.set_mode(sysid, PX4_MAIN_OFFBOARD) == mav.MAV_RESULT_TEMPORARILY_REJECTED

    home = await arm_with_home(c, sysid, rig)
    await c.heartbeat(sysid, armed, what="armed")
    result = await c.command(sysid, mav.MAV_CMD_NAV_TAKEOFF, *TAKEOFF_DEFAULT)
    assert result == mav.MAV_RESULT_ACCEPTED
    await c.heartbeat(sysid, lambda m: px4_mode(m) == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
                      what="in TAKEOFF", timeout=rig.wall(1.0))
    # TAKEOFF (spool-up, ramp, climb) ends in HOLD at the takeoff altitude above home.
    await c.heartbeat(sysid, lambda m: px4_mode(m) == HOLD, what="back in HOLD",
                      timeout=rig.wall(12.0))
    lps = await c.collect("LOCAL_POSITION_NED", 25, sysid=sysid)
    assert np.mean([m.z for m in lps]) - home.z == pytest.approx(-takeoff_alt, abs=0.15)
    ext = await c.wait_for("EXTENDED_SYS_STATE", sysid=sysid, timeout=rig.wall(1.0))
    assert ext.landed_state == mav.MAV_LANDED_STATE_IN_AIR
    # The other vehicle never moved.
    assert rig.fleet.autopilots[0].landed and not rig.fleet.autopilots[0].armed

    # Offboard: stream a velocity setpoint (paced by the vehicle's ATTITUDE stream, 10 Hz),
    # then switch.
    def send_setpoint(_msg) -> None:
        c.mav.set_position_target_local_ned_send(
            0, sysid, 1, mav.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)

    stop_stream = c.on("ATTITUDE", send_setpoint)
    await c.until(lambda: rig.fleet.autopilots[1].counters["setpoints"] >= 3,
                  timeout=rig.wall(1.0), what="setpoints arriving")
    x0 = (await c.wait_for("LOCAL_POSITION_NED", sysid=sysid)).x
    assert await c.set_mode(sysid, PX4_MAIN_OFFBOARD) == mav.MAV_RESULT_ACCEPTED
    await c.heartbeat(sysid, lambda m: px4_mode(m) == (PX4_MAIN_OFFBOARD, 0),
                      what="in OFFBOARD")
    lp = await c.wait_for("LOCAL_POSITION_NED", lambda m: m.x > x0 + 2.0, sysid=sysid,
                          timeout=rig.wall(5.0), what="2 m north")
    assert lp.vx == pytest.approx(1.0, abs=0.25)
    assert abs(lp.y) < 0.3 and lp.z - home.z == pytest.approx(-takeoff_alt, abs=0.3)
    assert await c.set_mode(sysid, PX4_MAIN_AUTO, PX4_AUTO_LOITER) == mav.MAV_RESULT_ACCEPTED
    stop_stream()
    await c.heartbeat(sysid, lambda m: px4_mode(m) == HOLD, what="HOLD after offboard")

    assert await c.command(sysid, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    await c.heartbeat(sysid, lambda m: px4_mode(m) == (PX4_MAIN_AUTO, PX4_AUTO_LAND),
                      what="in LAND")
    # Descent, then PX4's slow land detector (LNDMC_TRIG_TIME plus up to 20 s).
    await c.wait_for("EXTENDED_SYS_STATE",
                     lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND,
                     sysid=sysid, timeout=rig.wall(30.0), what="on the ground")
    # COM_DISARM_LAND (2 s) after the landing is detected.
    hb = await c.heartbeat(sysid, lambda m: not armed(m), what="disarmed",
                           timeout=rig.wall(4.0))
    assert px4_mode(hb) == HOLD  # as PX4, disarming leaves LAND
    z = (await c.wait_for("LOCAL_POSITION_NED", sysid=sysid)).z
    assert abs(z - home.z) < 0.2


async def test_param_set_and_read_float_and_int32_bytewise(start_fleet):
    rig = await start_fleet(2)
    c = rig.clients[1]
    sysid = 2
    await c.heartbeat(sysid, timeout=rig.wall(1.0))

    async def param_value(name: str, since: int):
        return await c.wait_for("PARAM_VALUE", lambda m: m.param_id == name, sysid=sysid,
                                since=since, what=name)

    # REAL32: set, echoed, read back.
    since = c.mark()
    c.mav.param_set_send(sysid, 1, b"MIS_TAKEOFF_ALT", 4.25, mav.MAV_PARAM_TYPE_REAL32)
    pv = await param_value("MIS_TAKEOFF_ALT", since)
    assert pv.param_value == _param_float(4.25) and pv.param_type == mav.MAV_PARAM_TYPE_REAL32
    since = c.mark()
    c.mav.param_request_read_send(sysid, 1, b"MIS_TAKEOFF_ALT", -1)
    assert (await param_value("MIS_TAKEOFF_ALT", since)).param_value == _param_float(4.25)
    assert rig.fleet.autopilots[1].params["MIS_TAKEOFF_ALT"] == pytest.approx(4.25)

    # INT32: PX4 encodes the integer's bytes in the float field.
    since = c.mark()
    c.mav.param_set_send(sysid, 1, b"COM_OBL_RC_ACT", _int_to_wire(5), mav.MAV_PARAM_TYPE_INT32)
    pv = await param_value("COM_OBL_RC_ACT", since)
    assert pv.param_type == mav.MAV_PARAM_TYPE_INT32 and _int_from_wire(pv.param_value) == 5
    since = c.mark()
    c.mav.param_request_read_send(sysid, 1, b"COM_OBL_RC_ACT", -1)
    assert _int_from_wire((await param_value("COM_OBL_RC_ACT", since)).param_value) == 5
    assert rig.fleet.autopilots[1].params["COM_OBL_RC_ACT"] == 5

    # Out of range: refused, the current value comes back.
    since = c.mark()
    c.mav.param_set_send(sysid, 1, b"COM_OBL_RC_ACT", _int_to_wire(99), mav.MAV_PARAM_TYPE_INT32)
    assert _int_from_wire((await param_value("COM_OBL_RC_ACT", since)).param_value) == 5

    # By index, and the system id as an INT32.
    since = c.mark()
    c.mav.param_request_read_send(sysid, 1, b"", 0)
    pv = await c.wait_for("PARAM_VALUE", sysid=sysid, since=since)
    assert pv.param_index == 0 and pv.param_id == "MAV_SYS_ID"
    assert _int_from_wire(pv.param_value) == sysid and pv.param_count >= 10
    # The untouched vehicle keeps its defaults.
    assert rig.fleet.autopilots[0].params["MIS_TAKEOFF_ALT"] == pytest.approx(2.5)


async def test_set_message_interval_changes_local_position_rate(start_fleet):
    rig = await start_fleet(1, speed=8.0)
    (c,) = rig.clients
    lpn = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED

    async def measured_rate(count: int) -> float:
        msgs = await c.collect("LOCAL_POSITION_NED", count, timeout=rig.wall(count / 5.0))
        t = np.array([sim_time(m) for m in msgs])
        return (len(t) - 1) / (t[-1] - t[0])

    assert await measured_rate(40) == pytest.approx(50.0, rel=0.05)
    for hz in (10.0, 25.0):
        result = await c.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e6 / hz)
        assert result == mav.MAV_RESULT_ACCEPTED
        assert await measured_rate(int(2 * hz)) == pytest.approx(hz, rel=0.05)
    since = c.mark()
    assert await c.command(1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, lpn) == mav.MAV_RESULT_ACCEPTED
    mi = await c.wait_for("MESSAGE_INTERVAL", since=since)
    assert mi.message_id == lpn and mi.interval_us == 40000
    # -1 stops the stream.
    assert (await c.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1)
            == mav.MAV_RESULT_ACCEPTED)
    since = c.mark()
    await c.collect("ATTITUDE", 20, timeout=rig.wall(2.0))
    assert not c.messages("LOCAL_POSITION_NED", since=since)


# --- faults -----------------------------------------------------------------------------


async def test_loss_drops_about_the_configured_share(start_fleet):
    rig = await start_fleet(2, speed=8.0, faults=[VehicleFaults(loss=0.3), VehicleFaults()])
    t0, t1 = 0.5, 5.5  # window [s, simulated]: 250 LOCAL_POSITION_NED at 50 Hz
    for c in rig.clients:
        await c.wait_for("LOCAL_POSITION_NED", lambda m: sim_time(m) >= t1, since=0,
                         timeout=rig.wall(t1))

    def share(c) -> float:
        t = np.array([sim_time(m) for m in c.messages("LOCAL_POSITION_NED")])
        return ((t >= t0) & (t < t1)).sum() / ((t1 - t0) * 50.0)

    lossy, clean = (share(c) for c in rig.clients)
    # 250 Bernoulli(0.7) draws: the share's sigma is 0.03.
    assert 0.58 < lossy < 0.82, lossy
    assert clean > 0.97, clean
    assert rig.fleet.dropped["loss"] > 0


async def test_cut_silences_a_vehicle_which_returns_afterwards(start_fleet):
    t_cut, t_back = 1.0, 4.0
    rig = await start_fleet(2, faults=[VehicleFaults(cuts=[(t_cut, t_back)]), VehicleFaults()])
    cut, other = rig.clients
    # In the middle of the cut (read from the other vehicle's clock), a command gets no answer.
    await other.wait_for("LOCAL_POSITION_NED", lambda m: sim_time(m) >= t_cut + 0.5,
                         timeout=rig.wall(t_cut + 0.5))
    since = cut.mark()
    cut.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    with pytest.raises(AssertionError, match="no COMMAND_ACK"):
        await cut.wait_for("COMMAND_ACK", since=since, timeout=0.15)
    # The vehicle comes back after the cut ...
    await cut.wait_for("LOCAL_POSITION_NED", lambda m: sim_time(m) >= t_back + 0.5,
                       timeout=rig.wall(t_back))
    assert not rig.fleet.autopilots[0].armed
    times = np.array([sim_time(m) for m in cut.messages("LOCAL_POSITION_NED")])
    assert (times < t_cut).any() and (times > t_back).any()
    # ... and sent nothing in it; the other vehicle never stopped.
    assert not ((times > t_cut + 0.05) & (times < t_back - 0.05)).any()
    other_times = np.array([sim_time(m) for m in other.messages("LOCAL_POSITION_NED")])
    assert ((other_times > t_cut) & (other_times < t_back)).sum() > 100
    assert rig.fleet.dropped["cut"] > 0
    # Commands work again.
    assert (await cut.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            == mav.MAV_RESULT_ACCEPTED)


async def test_fail_at_makes_the_vehicle_fall(start_fleet):
    t_fail = 14.0  # ready at 4 s, then spool-up, takeoff ramp and climb
    rig = await start_fleet(1, faults=[VehicleFaults(fail_at=t_fail)])
    (c,) = rig.clients
    await c.heartbeat(1, timeout=rig.wall(1.0))
    home = await arm_with_home(c, 1, rig)
    assert await c.command(1, mav.MAV_CMD_NAV_TAKEOFF, *TAKEOFF_DEFAULT) == mav.MAV_RESULT_ACCEPTED
    lp = await c.wait_for("LOCAL_POSITION_NED", lambda m: m.z - home.z < -2.0,
                          timeout=rig.wall(t_fail))
    assert sim_time(lp) < t_fail
    await c.wait_for(
        "EXTENDED_SYS_STATE",
        lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, timeout=rig.wall(t_fail),
        what="on the ground")
    lp = await c.wait_for("LOCAL_POSITION_NED")
    assert abs(lp.z - home.z) < 0.1 and sim_time(lp) > t_fail
    # It fell, it did not land: down faster than any landing.
    falling = [m.vz for m in c.messages("LOCAL_POSITION_NED") if sim_time(m) > t_fail]
    assert max(falling) > 3.0
    hb = await c.heartbeat(1)
    assert hb.system_status == mav.MAV_STATE_EMERGENCY
    texts = [m.text for m in c.messages("STATUSTEXT")]
    assert any("motor failure" in t for t in texts), texts
    assert (await c.command(1, mav.MAV_CMD_NAV_TAKEOFF, *TAKEOFF_DEFAULT)
            == mav.MAV_RESULT_DENIED)


async def test_latency_delays_the_round_trip(start_fleet):
    latency = 0.2  # one way [s, simulated]
    rig = await start_fleet(2, faults=[VehicleFaults(latency=latency), VehicleFaults()])
    slow, fast = rig.clients
    await slow.heartbeat(1, timeout=rig.wall(1.0))
    await fast.heartbeat(2, timeout=rig.wall(1.0))
    bound = 2 * latency / rig.speed  # [s, wall]
    slow_rtt = [await slow.ping_rtt(1, seq) for seq in range(5)]
    fast_rtt = [await fast.ping_rtt(2, seq) for seq in range(5)]
    assert min(slow_rtt) >= bound, slow_rtt
    assert max(slow_rtt) < bound + 1.0, slow_rtt
    assert min(fast_rtt) < bound, fast_rtt
    # TIMESYNC is answered through the same delayed link.
    since = slow.mark()
    slow.mav.timesync_send(0, 123456789)
    ts = await slow.wait_for("TIMESYNC", lambda m: m.ts1 == 123456789, since=since)
    assert ts.tc1 > 0


# --- bad input --------------------------------------------------------------------------


async def test_bad_input_is_counted_and_survived(start_fleet):
    rig = await start_fleet(1)
    (c,) = rig.clients
    ap = rig.fleet.autopilots[0]
    st = ap.codec.stats
    await c.heartbeat(1, timeout=rig.wall(1.0))
    home = await arm_with_home(c, 1, rig)
    assert await c.command(1, mav.MAV_CMD_NAV_TAKEOFF, *TAKEOFF_DEFAULT) == mav.MAV_RESULT_ACCEPTED
    await c.heartbeat(1, lambda m: px4_mode(m) == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
                      timeout=rig.wall(1.5), what="TAKEOFF")
    await c.heartbeat(1, lambda m: px4_mode(m) == HOLD, timeout=rig.wall(12.0), what="HOLD")

    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.bind(("127.0.0.1", 0))
    vehicle = ("127.0.0.1", rig.fleet.local_port(0))
    enc = common.MAVLink(None, srcSystem=255, srcComponent=190)

    def frame(msg) -> bytes:
        return bytes(msg.pack(enc))

    async def send_all(datagrams: list[bytes]) -> None:
        # In bursts the vehicle's socket buffer holds, each delivered before the next.
        for k in range(0, len(datagrams), 20):
            burst = datagrams[k:k + 20]
            n0 = st.rx_datagrams
            for d in burst:
                junk.sendto(d, vehicle)
            await c.until(lambda n0=n0, burst=burst: st.rx_datagrams >= n0 + len(burst),
                          timeout=3.0, what="junk delivered")

    try:
        good = st.rx_messages
        # Bad CRC: each frame counted as bad, none delivered.
        bad0 = st.rx_bad
        arm = frame(enc.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                            0, 21196, 0, 0, 0, 0, 0))
        corrupted = [arm[:-2] + bytes([arm[-2] ^ 0x5A, arm[-1]]) for _ in range(20)]
        await send_all(corrupted)
        assert st.rx_bad - bad0 == 20
        # Truncated frames, and the halves of a frame in separate datagrams: never glued.
        trunc0 = st.rx_truncated
        req = frame(enc.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
        await send_all([arm[:k] for k in range(3, 23)] + [req[:12], req[12:]])
        assert st.rx_truncated - trunc0 == 21
        # Random bytes.
        rng = np.random.default_rng(7)
        noise = [rng.integers(0, 256, size=int(rng.integers(1, 600)), dtype=np.uint8).tobytes()
                 for _ in range(200)]
        before = st.rx_bad + st.rx_truncated + st.rx_unknown
        await send_all([b"", *noise])
        assert st.rx_bad + st.rx_truncated + st.rx_unknown - before >= 150
        assert st.rx_messages == good, "junk decoded as messages"
        assert ap.armed and not ap.landed, "the corrupted disarm went through"
        assert junk.getsockname() not in rig.fleet.endpoints[0].peers
        assert ap.counters["commands"] == 2

        # A foreign dialect (ardupilotmega's MEMINFO, id 152) from the ground station.
        unknown0 = st.rx_unknown
        for _ in range(5):
            c.mav.meminfo_send(1000, 2000)
        await c.until(lambda: st.rx_unknown >= unknown0 + 5, timeout=3.0, what="MEMINFO")
        assert st.rx_messages == good
    finally:
        junk.close()

    # Still flying, still streaming, still answering.
    lp = await c.wait_for("LOCAL_POSITION_NED")
    assert lp.z - home.z == pytest.approx(-2.5, abs=0.3)
    hb = await c.heartbeat(1)
    assert armed(hb) and px4_mode(hb) == HOLD
    sys_status = await c.wait_for("SYS_STATUS", timeout=rig.wall(1.5))
    assert sys_status.errors_comm == min(st.rx_bad + st.rx_truncated, 0xFFFF) > 0
    since = c.mark()
    assert (await c.command(1, mav.MAV_CMD_REQUEST_MESSAGE,
                            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED)
    av = await c.wait_for("AUTOPILOT_VERSION", since=since)
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    # MEMINFO got no answer of any kind.
    assert not [m for m in c.messages("COMMAND_ACK", since=0)
                if m.command not in (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_TAKEOFF,
                                     mav.MAV_CMD_REQUEST_MESSAGE)]


async def test_commands_with_nan_or_extreme_parameters_are_answered(start_fleet):
    """MAVLink clients (MAVSDK among them) send NaN for unused parameters."""
    rig = await start_fleet(1)
    (c,) = rig.clients
    await c.heartbeat(1, timeout=rig.wall(1.0))
    nan = [math.nan] * 7
    for command in (mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND,
                    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_NAV_LOITER_UNLIM,
                    mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                    mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_HOME_POSITION,
                    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
        result = await c.command(1, command, *nan)
        assert result in (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED,
                          mav.MAV_RESULT_UNSUPPORTED), (command, result)
    # Arm, then disarm as MAVSDK does it (param2, the force flag, NaN).
    await wait_ready(c, 1, rig)
    arm = mav.MAV_CMD_COMPONENT_ARM_DISARM
    assert await c.command(1, arm, 1, *nan[1:]) == mav.MAV_RESULT_ACCEPTED
    assert await c.command(1, arm, 0, *nan[1:]) == mav.MAV_RESULT_ACCEPTED
    assert not rig.fleet.autopilots[0].armed
    # A stream slowed beyond MESSAGE_INTERVAL's int32 still reports its interval.
    battery = mav.MAVLINK_MSG_ID_BATTERY_STATUS
    assert (await c.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, battery, 1e30)
            == mav.MAV_RESULT_ACCEPTED)
    since = c.mark()
    assert (await c.command(1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, battery)
            == mav.MAV_RESULT_ACCEPTED)
    mi = await c.wait_for("MESSAGE_INTERVAL", since=since)
    assert mi.message_id == battery and mi.interval_us == 2**31 - 1
    # The NaN SET_MESSAGE_INTERVAL left the streams alone.
    msgs = await c.collect("LOCAL_POSITION_NED", 20, timeout=rig.wall(1.0))
    t = np.array([sim_time(m) for m in msgs])
    assert (len(t) - 1) / (t[-1] - t[0]) == pytest.approx(50.0, rel=0.05)


# --- the command line ---------------------------------------------------------------------

SWARM = Path(sys.executable).with_name("swarm")
COMMANDS = {"python -m sitl": [sys.executable, "-m", "sitl"], "swarm sitl": [str(SWARM), "sitl"]}


def _listen(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(15.0)
    return s


def _wait_heartbeat(sock: socket.socket) -> int:
    """System id of the first HEARTBEAT on ``sock`` (blocking, with the socket's timeout)."""
    parser = common.MAVLink(None)
    parser.robust_parsing = True
    while True:
        data, _ = sock.recvfrom(65536)
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "HEARTBEAT":
                return m.get_srcSystem()


@pytest.mark.parametrize("command", list(COMMANDS))
def test_cli_runs_for_a_duration_and_writes_stats(command, tmp_path):
    base = free_udp_ports(2)
    socks = [_listen(base), _listen(base + 1)]
    stats = tmp_path / "stats.json"
    try:
        proc = subprocess.Popen(
            [*COMMANDS[command], "-n", "2", "--base-port", str(base), "--bind-port", "0",
             "--duration", "2", "--speed", "2", "--stats", str(stats), "-q"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert [_wait_heartbeat(s) for s in socks] == [1, 2]
        _, err = proc.communicate(timeout=30)
    finally:
        for s in socks:
            s.close()
    assert proc.returncode == 0, err
    data = json.loads(stats.read_text())
    assert data["sim_time"] == pytest.approx(2.0, abs=0.1)
    assert data["ticks"] == pytest.approx(100, abs=5)
    assert [v["sysid"] for v in data["vehicles"]] == [1, 2]
    assert all(v["tx_messages"] > 100 for v in data["vehicles"])


@pytest.mark.parametrize(("argv", "field"), [
    (["--loss", "2"], "loss"),
    (["--count", "0"], "--count"),
    (["--count", "255", "--networks", "1"], "--networks"),
    (["--count", "3", "--networks", "4"], "--networks"),
    (["--rate", "FOO=3"], "FOO"),
    (["--rate", "LOCAL_POSITION_NED"], "--rate"),
    (["--speed", "0"], "--speed"),
    (["--cut", "0:5"], "--cut"),
    (["--param", "NOPE=1"], "NOPE"),
    (["--pilot", "0:5:ACRO"], "--pilot"),
    (["--pilot", "0"], "--pilot"),
    (["--pilot", "0:-1"], "pilot"),
    (["--false-landing", "0:soon"], "--false-landing"),
    (["--lose-link", "7:3", "-n", "2"], "out of range"),
    (["--land-delay", "9"], "--land-delay"),
    (["--ready-after", "-1"], "--ready-after"),
])
def test_cli_bad_argument_exits_2_naming_the_field(argv, field, capsys):
    assert cli.run(["--bind-port", "0", *argv]) == 2
    err = capsys.readouterr().err
    assert field in err, err


def test_cli_parse_error_exits_2():
    proc = subprocess.run([*COMMANDS["swarm sitl"], "--loss", "2"], capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2
    assert "loss" in proc.stderr
    proc = subprocess.run([*COMMANDS["python -m sitl"], "--count", "two"], capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2
    assert "--count" in proc.stderr


def test_cli_sigint_stops_cleanly(tmp_path):
    base = free_udp_ports(1)
    sock = _listen(base)
    stats = tmp_path / "stats.json"
    try:
        proc = subprocess.Popen(
            [*COMMANDS["python -m sitl"], "-n", "1", "--base-port", str(base), "--bind-port",
             "0", "--speed", "4", "--stats", str(stats)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            assert _wait_heartbeat(sock) == 1
        except BaseException:
            proc.kill()
            raise
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=15)
    finally:
        sock.close()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert "stopped at" in err
    data = json.loads(stats.read_text())
    assert data["sim_time"] > 0 and data["ticks"] > 0
    (vehicle,) = data["vehicles"]
    assert vehicle["sysid"] == 1 and vehicle["tx_messages"] > 0


# --- ports ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("count", "listen0"), [(1, 14580), (40, 14580), (41, 14581),
                                                 (100, 14640), (255, 14795)])
def test_default_ports_never_overlap_and_keep_px4s_for_up_to_40(count, listen0):
    cfg = FleetConfig(count=count)
    send, listen = cfg.ports()
    assert send == range(14540, 14540 + count)
    assert listen == range(listen0, listen0 + count)
    assert not set(send) & set(listen)
    assert cfg.port_conflict() is None


async def test_a_hundred_vehicles_bind_beside_a_ground_station_on_the_send_ports():
    n = 100
    base = free_udp_ports(2 * n)
    # The ground station listens on every send port first, as `udpin://0.0.0.0:BASE+i`.
    gcs = [_listen(base + i) for i in range(n)]
    fleet = Fleet(FleetConfig(count=n, base_port=base, speed=4.0))
    try:
        await fleet.start()  # PX4's fixed 14580 + i layout would not bind here for N > 40
        ports = [fleet.local_port(i) for i in range(n)]
        assert ports == list(range(base + n, base + 2 * n))
        assert not set(ports) & set(range(base, base + n))
        loop = asyncio.get_running_loop()
        for s in (gcs[0], gcs[-1]):
            s.setblocking(False)
            _, addr = await asyncio.wait_for(loop.sock_recvfrom(s, 65536), 5.0)
            assert addr[1] in ports
    finally:
        await fleet.stop()
        for s in gcs:
            s.close()


def test_an_overlapping_bind_port_is_refused_naming_both_ranges(capsys):
    cfg = FleetConfig(count=100, bind_base_port=14580)
    assert "14580..14679" in cfg.port_conflict() and "14540..14639" in cfg.port_conflict()
    with pytest.raises(ValueError, match="bind_base_port"):
        Fleet(cfg)
    assert cli.run(["-n", "100", "--bind-port", "14580"]) == 2
    err = capsys.readouterr().err
    assert "--bind-port" in err and "14580..14679" in err and "14540..14639" in err
    # Shared port: one listening port, which must not be the one the ground listens on.
    assert cli.run(["--shared-port", "--base-port", "15000", "--bind-port", "15000"]) == 2
    assert "15000..15000" in capsys.readouterr().err


def test_the_port_rule_is_in_the_help():
    for argv in (COMMANDS["python -m sitl"], COMMANDS["swarm sitl"]):
        out = subprocess.run([*argv, "--help"], capture_output=True, text=True, timeout=30)
        assert out.returncode == 0
        text = " ".join(out.stdout.split())
        assert "max(14580, BASE_PORT+N)" in text and "never overlap" in text, text


# --- PX4's behaviour on the wire ----------------------------------------------------------

PREARM = mav.MAV_SYS_STATUS_PREARM_CHECK


def _vehicle_time_before(c, index: int, sysid: int) -> float:
    """Vehicle time [s] of the last LOCAL_POSITION_NED from ``sysid`` received before
    message ``index`` of ``c.received`` (the clock for messages without a timestamp)."""
    for _, m in reversed(c.received[:index]):
        if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == sysid:
            return sim_time(m)
    raise AssertionError("no LOCAL_POSITION_NED before it")


def _index_of(c, msg) -> int:
    return next(k for k, (_, m) in enumerate(c.received) if m is msg)


async def test_not_ready_after_boot_refused_with_chunked_reasons_then_ready(start_fleet):
    rig = await start_fleet(1)
    (c,) = rig.clients
    await c.heartbeat(1, timeout=rig.wall(1.0))
    since = c.mark()
    assert (await c.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            == mav.MAV_RESULT_TEMPORARILY_REJECTED)
    await c.collect("STATUSTEXT", 3, since=since)
    said = c.messages("STATUSTEXT", since=since)
    assert said[0].text == "Preflight Fail: ekf2 missing data" and said[0].id == 0
    assert [(m.text, m.chunk_seq) for m in said[1:]] == [
        ("Arming denied: Resolve system health failures firs", 0), ("t", 1)]
    assert said[1].id == said[2].id != 0
    early = await c.wait_for("SYS_STATUS", since=0, timeout=rig.wall(1.5))
    assert not early.onboard_control_sensors_health & PREARM
    assert not early.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_GPS
    ready = await c.wait_for("SYS_STATUS", lambda m: m.onboard_control_sensors_health & PREARM,
                             since=0, timeout=rig.wall(6.0), what="ready")
    assert _vehicle_time_before(c, _index_of(c, ready), 1) >= 3.9
    assert await c.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED


async def test_armed_flag_comes_with_the_next_regular_heartbeat_after_the_ack(start_fleet):
    rig = await start_fleet(1)
    (c,) = rig.clients
    await wait_ready(c, 1, rig)
    # Arm half-way between two heartbeats (vehicle time), then time ACK and flag.
    hb = await c.heartbeat(1)
    t_hb = _vehicle_time_before(c, _index_of(c, hb), 1)
    await c.wait_for("LOCAL_POSITION_NED", lambda m: sim_time(m) >= t_hb + 0.5)
    since = c.mark()
    c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    ack = await c.wait_for("COMMAND_ACK", since=since)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    flagged = await c.heartbeat(1, armed, timeout=rig.wall(1.5), what="armed")
    beats = c.messages("HEARTBEAT", sysid=1, since=since)
    assert beats[0] is flagged  # no heartbeat in between, no extra one with the ACK
    i_ack, i_hb = _index_of(c, ack), _index_of(c, flagged)
    assert i_ack < i_hb
    delay = _vehicle_time_before(c, i_hb, 1) - _vehicle_time_before(c, i_ack, 1)
    assert 0.0 < delay <= 1.05, delay
    # The regular 1 Hz cadence, undisturbed by the arming.
    prev = c.messages("HEARTBEAT", sysid=1)[-2]
    period = _vehicle_time_before(c, i_hb, 1) - _vehicle_time_before(c, _index_of(c, prev), 1)
    assert period == pytest.approx(1.0, abs=0.05)


async def test_home_moves_to_the_height_estimate_at_arming(start_fleet):
    rig = await start_fleet(1)
    (c,) = rig.clients
    before = await c.wait_for("HOME_POSITION", since=0, timeout=rig.wall(2.5))
    origin = await c.wait_for("GPS_GLOBAL_ORIGIN", since=0, timeout=rig.wall(5.5))
    assert before.z == 0.0
    home = await arm_with_home(c, 1, rig)
    # Home is one noisy estimate (sigma 5 cm), so compare it with the mean of many.
    lps = await c.collect("LOCAL_POSITION_NED", 25, sysid=1, timeout=rig.wall(2.0))
    z = float(np.mean([m.z for m in lps]))
    assert abs(home.z) > 0.26 and home.z == pytest.approx(z, abs=0.15)
    assert home.altitude == pytest.approx(before.altitude - 1000 * home.z, abs=2)
    later = await c.wait_for("GPS_GLOBAL_ORIGIN", timeout=rig.wall(5.5))
    assert later.altitude == origin.altitude


async def test_false_landing_pilot_and_lost_link_over_udp(start_fleet):
    t = 20.0
    rig = await start_fleet(3, speed=6.0, faults=[
        VehicleFaults(false_landing_at=t), VehicleFaults(pilot_at=t),
        VehicleFaults(lose_link_at=t)])
    fl, pilot, lost = rig.clients
    homes, marks = [], []
    for sysid, c in enumerate(rig.clients, start=1):
        homes.append(await arm_with_home(c, sysid, rig))
        marks.append(c.mark())
        assert (await c.command(sysid, mav.MAV_CMD_NAV_TAKEOFF, *TAKEOFF_DEFAULT)
                == mav.MAV_RESULT_ACCEPTED)
    for sysid, c in enumerate(rig.clients, start=1):
        took_off = await c.wait_for(
            "HEARTBEAT", lambda m: px4_mode(m) == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
            sysid=sysid, since=marks[sysid - 1], timeout=rig.wall(1.5), what="TAKEOFF")
        await c.wait_for("HEARTBEAT", lambda m: px4_mode(m) == HOLD, sysid=sysid,
                         since=_index_of(c, took_off), timeout=rig.wall(12.0),
                         what="HOLD after takeoff")
    # Vehicle 3 flies offboard when its link dies.
    stop = lost.on("ATTITUDE", lambda _m: lost.mav.set_position_target_local_ned_send(
        0, 3, 1, mav.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    await lost.until(lambda: rig.fleet.autopilots[2].counters["setpoints"] >= 3,
                     timeout=rig.wall(1.0), what="setpoints")
    assert await lost.set_mode(3, PX4_MAIN_OFFBOARD) == mav.MAV_RESULT_ACCEPTED
    assert sim_time(await lost.wait_for("LOCAL_POSITION_NED")) < t

    # 1: "landed" in the air, then auto-disarm after COM_DISARM_LAND and a fall.
    ground = await fl.wait_for("EXTENDED_SYS_STATE",
                               lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND,
                               timeout=rig.wall(t), what="false landing")
    k = _index_of(fl, ground)
    lp = next(m for _, m in reversed(fl.received[:k]) if m.get_type() == "LOCAL_POSITION_NED")
    assert sim_time(lp) >= t - 0.05 and lp.z - homes[0].z < -2.0  # ON_GROUND, 2 m up
    await fl.heartbeat(1, lambda m: not armed(m), timeout=rig.wall(3.5), what="disarmed")
    await fl.wait_for("LOCAL_POSITION_NED", lambda m: m.vz > 3.0, since=k,
                      timeout=rig.wall(2.0), what="falling")
    assert {"Landing detected", "Disarmed by landing"} <= {
        m.text for m in fl.messages("STATUSTEXT")}

    # 2: the pilot's POSCTL shows in the heartbeat; offboard is refused from then on.
    await pilot.heartbeat(2, lambda m: px4_mode(m) == (3, 0), timeout=rig.wall(2.0),
                          what="POSCTL")
    assert "Pilot took over using sticks" in {m.text for m in pilot.messages("STATUSTEXT")}
    pilot.mav.set_position_target_local_ned_send(
        0, 2, 1, mav.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)
    assert await pilot.set_mode(2, PX4_MAIN_OFFBOARD) == mav.MAV_RESULT_TEMPORARILY_REJECTED

    # 3: silence both ways from t on, and a vehicle that hovers on (position mode).
    await pilot.wait_for("LOCAL_POSITION_NED", lambda m: sim_time(m) >= t + 9.0,
                         timeout=rig.wall(10.0))
    stop()
    times = [sim_time(m) for m in lost.messages("LOCAL_POSITION_NED")]
    assert max(times) < t + 0.05
    since = lost.mark()
    lost.mav.command_long_send(3, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    with pytest.raises(AssertionError, match="no COMMAND_ACK"):
        await lost.wait_for("COMMAND_ACK", since=since, timeout=0.3)
    ap = rig.fleet.autopilots[2]
    assert ap.mode.name == "POSCTL" and ap.armed and not ap.landed
    assert rig.fleet.state.height[2] > 2.0


def test_a_network_has_at_most_254_vehicles():
    # System ids are 8 bits and 255 is the ground station: one network holds 254.
    with pytest.raises(ValueError, match="at most 254"):
        Fleet(FleetConfig(count=255, networks=1))


def test_a_larger_fleet_is_several_networks_with_system_ids_from_1():
    assert network_sizes(254) == [254]
    assert network_sizes(255) == [128, 127]
    assert network_sizes(1000) == [250] * 4
    assert network_sizes(10, 3) == [4, 3, 3]
    cfg = FleetConfig(count=300, base_port=20000)
    assert cfg.layout()[0] == (0, 1) and cfg.layout()[149] == (0, 150)
    assert cfg.layout()[150] == (1, 1) and cfg.layout()[-1] == (1, 150)
    assert cfg.connect_urls() == ["udpin://127.0.0.1:20000+150", "udpin://127.0.0.1:20150+150"]
    shared = FleetConfig(count=300, base_port=20000, shared_port=True, bind_base_port=21000)
    assert shared.connect_urls() == ["udpin://127.0.0.1:20000", "udpin://127.0.0.1:20001"]
    assert shared.ports() == (range(20000, 20002), range(21000, 21002))
    fleet = Fleet(cfg)
    assert [ap.sysid for ap in fleet.autopilots[148:152]] == [149, 150, 1, 2]
    assert fleet.name(0) == "1" and fleet.name(150) == "1:1"
    # One network: nothing changes.
    small = FleetConfig(count=254)
    assert small.connect_urls() == ["udpin://127.0.0.1:14540+254"]
    assert [ap.sysid for ap in Fleet(small).autopilots] == list(range(1, 255))
