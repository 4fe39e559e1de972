"""The ground-side MAVLink link: URLs, frames, the sans-IO station against the emulator."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from commander.dialect import Codec, GeoPoint, geo_to_ned, mavlink, ned_to_geo
from commander.dialect.constants import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from commander.link import urls
from commander.link.frames import origin_offset
from commander.link.protocol import (
    CommandDenied,
    CommandTimeout,
    CommandUnsupported,
    Station,
)
from commander.link.transport import Transport, mav_factory
from sitl.fleet import Fleet, FleetConfig
from sitl.physics import PhysicsParams

DT = 0.02


def hovering(t) -> bool:
    # The mode shows with the next 1 Hz heartbeat, so "HOLD" alone may still be the mode
    # from before the takeoff; IN_AIR (not TAKEOFF) says the takeoff is over.
    return t.mode == "HOLD" and t.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR


def height(t) -> float:
    """Height above home [m]: PX4 resets home at arming, and its local z drifts."""
    return float(t.home_local[2] - t.position[2])


class PrearmWatch:
    """Each vehicle's pre-arm verdict, read off the SYS_STATUS the station receives.

    What a client checks before it arms: PX4 refuses to arm while its estimator settles
    after boot, and says so only in the health bits of SYS_STATUS (PREARM_CHECK).
    """

    def __init__(self, station: Station):
        self.ok: dict[int, bool] = {}
        inner = station.receive

        def receive(msg, now, source=None, network=0):
            if msg.get_type() == "SYS_STATUS":
                self.ok[msg.get_srcSystem()] = bool(
                    msg.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
            return inner(msg, now, source, network)

        station.receive = receive

    def ready(self, sysids) -> bool:
        return all(self.ok.get(s, False) for s in sysids)


# --- connection strings ----------------------------------------------------------------

@pytest.mark.parametrize("text, kind, host, port", [
    ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
    ("udpin:0.0.0.0:14541", "udpin", "0.0.0.0", 14541),
    ("udp://:14540", "udpin", "0.0.0.0", 14540),
    ("udpout://10.0.0.5:14555", "udpout", "10.0.0.5", 14555),
    ("udpout:127.0.0.1:18570", "udpout", "127.0.0.1", 18570),
    ("tcpout://127.0.0.1:5760", "tcpout", "127.0.0.1", 5760),
    ("tcp:localhost:5760", "tcpout", "localhost", 5760),
])
def test_connection_strings(text, kind, host, port):
    (ep,) = urls.parse(text)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)


def test_range_and_serial_forms():
    eps = urls.parse("udpin://0.0.0.0:14540+20")
    assert [e.port for e in eps] == list(range(14540, 14560))
    for text in ("serial:///dev/ttyUSB0:57600", "/dev/ttyUSB0:57600", "serial:/dev/ttyUSB0,57600"):
        (ep,) = urls.parse(text)
        assert (ep.kind, ep.device, ep.port) == ("serial", "/dev/ttyUSB0", 57600)


@pytest.mark.parametrize("bad", ["", "http://x:1", "udpin://0.0.0.0", "udpout://:14540",
                                 "udpin://0.0.0.0:70000", "serial:///dev/ttyUSB0"])
def test_bad_connection_strings_name_the_input(bad):
    with pytest.raises(urls.ConnectionStringError, match="connection"):
        urls.parse(bad)


# --- frames ------------------------------------------------------------------------------

def test_geo_round_trip_and_offset():
    ref = GeoPoint(47.397742, 8.545594, 488.0)
    ned = np.array([[10.0, -25.0, -3.0], [0.0, 0.0, 0.0], [250.0, 400.0, 5.0]])
    back = geo_to_ned(*ned_to_geo(ned, ref), ref)
    np.testing.assert_allclose(back, ned, atol=1e-6)
    lat, lon, alt = ned_to_geo(np.array([3.0, 4.0, 0.0]), ref)
    off = origin_offset(GeoPoint(float(lat), float(lon), float(alt)), home_local_z=-0.2,
                        ref=ref)
    np.testing.assert_allclose(off, [3.0, 4.0, 0.2], atol=1e-6)


# --- the station against the emulator, in memory ----------------------------------------

class Pair:
    """Station and a lockstep emulator fleet joined without sockets."""

    def __init__(self, n: int = 3, drop_to_vehicles: bool = False, **cfg):
        cfg.setdefault("physics", PhysicsParams(pos_noise=0.0, vel_noise=0.0))
        self.fleet = Fleet(FleetConfig(count=n, spacing=2.0, **cfg))
        self.station = Station(mav_factory())
        self.codec = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
        self.rx = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
        self.drop = drop_to_vehicles
        self.sent: list = []
        self.prearm = PrearmWatch(self.station)

    @property
    def now(self) -> float:
        return self.fleet.sim_time

    def exchange(self) -> None:
        for msg, sysid in self.station.messages_to_send(self.now):
            self.sent.append(msg)
            if self.drop:
                continue
            data = self.codec.encode(msg)
            targets = range(self.fleet.config.count) if sysid is None else [sysid - 1]
            for i in targets:
                self.fleet.receive(i, data)
        for _, data, _ in self.fleet.outbox:
            for m in self.rx.decode(data):
                self.station.receive(m, self.now)
        self.fleet.outbox.clear()

    def run(self, seconds: float, until=None) -> bool:
        for _ in range(int(round(seconds / DT))):
            self.fleet.tick(DT)
            self.station.handle_timer(self.now)
            self.exchange()
            if until is not None and until():
                return True
        return until is None

    def wait_ready(self, *sysids: int, timeout: float = 10.0) -> None:
        sysids = sysids or tuple(range(1, self.fleet.config.count + 1))
        assert self.run(timeout, until=lambda: self.prearm.ready(sysids)), \
            f"vehicles {sysids} not ready to arm within {timeout} s"


def test_telemetry_and_commands_in_memory():
    p = Pair()
    p.run(1.1)
    assert sorted(p.station.links) == [1, 2, 3]
    lk = p.station.links[2]
    t = lk.telemetry
    assert t.mode == "HOLD" and not t.armed and t.landed
    assert t.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert t.t_position > 1.0 and np.all(np.isfinite(t.position))
    p.wait_ready()
    denied = lk.takeoff(p.now)
    arm = lk.arm(p.now)
    p.exchange()
    assert arm.done and arm.error is None
    assert denied.done and isinstance(denied.error, CommandDenied)
    assert "NAV_TAKEOFF" in str(denied.error) and "vehicle 2" in str(denied.error)
    assert p.run(2.0, until=lambda: t.armed)
    tk = lk.takeoff(p.now)
    p.exchange()
    assert tk.error is None
    assert p.run(15.0, until=lambda: hovering(t))
    assert height(t) == pytest.approx(2.5, abs=0.15)
    unsupported = lk.command(mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500, now=p.now)
    p.exchange()
    assert isinstance(unsupported.error, CommandUnsupported)


def test_command_retries_then_times_out():
    p = Pair(n=1, drop_to_vehicles=True)
    p.run(0.5)
    lk = p.station.links[1]
    pc = lk.arm(p.now)
    t0 = p.now
    assert p.run(10.0, until=lambda: pc.done)
    assert isinstance(pc.error, CommandTimeout)
    cmds = [m for m in p.sent if m.get_type() == "COMMAND_LONG"]
    assert [m.confirmation for m in cmds] == [0, 1, 2, 3, 4]
    # The waits: 0.5 s, then doubled up to 2 s (0.5 + 1 + 2 + 2 + 2 = 7.5 s in all).
    assert p.now - t0 == pytest.approx(7.5, abs=0.1)
    assert lk.counters.command_retries == 4 and lk.counters.command_timeouts == 1
    assert pc.attempts == 5


def test_setpoint_stream_repeats_and_drives_offboard():
    p = Pair(n=1)
    p.wait_ready()
    lk = p.station.links[1]
    lk.arm(p.now)
    p.exchange()
    lk.takeoff(p.now)
    p.exchange()
    assert p.run(15.0, until=lambda: hovering(lk.telemetry))
    lk.set_velocity((0.0, 1.0, 0.0), p.now)
    p.run(0.3)
    mode = lk.set_mode("OFFBOARD", p.now)
    p.exchange()
    assert mode.error is None
    y0 = lk.telemetry.position[1]
    n0 = lk.counters.setpoints
    p.run(2.0)  # the link repeats the last setpoint at 20 Hz on its own
    assert lk.counters.setpoints - n0 == pytest.approx(40, abs=2)
    assert lk.telemetry.position[1] - y0 == pytest.approx(2.0, abs=0.35)
    lk.stop_stream()
    assert p.run(2.0, until=lambda: lk.telemetry.mode == "HOLD")


def test_frame_origin_puts_vehicles_in_one_mission_frame():
    p = Pair(n=4)
    p.run(2.5)  # HOME_POSITION at 0.5 Hz, GPS_GLOBAL_ORIGIN at 0.2 Hz
    ref = p.station.links[1].telemetry.frame_origin()[0]
    grid = p.fleet.start_positions
    for sysid, lk in p.station.links.items():
        origin, home_z = lk.telemetry.frame_origin()
        mission = lk.telemetry.position + origin_offset(origin, home_z, ref)
        # What the vehicle believes: its height estimate has drifted since boot (as PX4's).
        believed = grid[sysid - 1] + [0.0, 0.0, p.fleet.height_bias(lk.telemetry.t_position)[
            sysid - 1]]
        # MAVLink carries lat/lon in 1e-7 degrees: about 1 cm of quantisation.
        np.testing.assert_allclose(mission, believed, atol=0.012)
    # HOME_POSITION alone gives the same origin as GPS_GLOBAL_ORIGIN.
    t = p.station.links[3].telemetry
    by_origin = t.frame_origin()[0]
    t.origin = None
    by_home = t.frame_origin()[0]
    assert by_home.lat == pytest.approx(by_origin.lat, abs=1e-8)
    assert by_home.lon == pytest.approx(by_origin.lon, abs=1e-8)


def test_station_ignores_other_systems_when_expected_is_set():
    p = Pair(n=3)
    p.station.expected = {1, 2}
    p.run(0.5)
    assert sorted(p.station.links) == [1, 2]
    assert p.station.unknown_systems[3] > 0


# --- over real UDP ------------------------------------------------------------------------

async def test_transport_over_udp_arms_and_takes_off_a_fleet(udp_ports):
    n = 3
    base = udp_ports(n)
    speed = 4.0
    fleet = Fleet(FleetConfig(count=n, base_port=base, bind_base_port=0, speed=speed))
    await fleet.start()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    station = Station(mav_factory())
    prearm = PrearmWatch(station)
    tr = Transport(urls.parse(f"udpin://127.0.0.1:{base}+{n}"), station,
                   clock=lambda: (loop.time() - t0) * speed, speed=speed)
    await tr.open()
    try:
        assert await tr.wait_for(lambda: len(station.links) == n, timeout=5.0)
        assert await tr.wait_for(lambda: prearm.ready(station.links), timeout=5.0)
        now = tr.clock()
        res = await tr.run_all([lk.arm(now) for lk in station.links.values()])
        assert res == {1: None, 2: None, 3: None}
        now = tr.clock()
        res = await tr.run_all([lk.takeoff(now) for lk in station.links.values()])
        assert all(v is None for v in res.values())
        links = list(station.links.values())
        assert await tr.wait_for(lambda: all(
            hovering(lk.telemetry) and abs(height(lk.telemetry) - 2.5) < 0.2
            for lk in links), timeout=20.0)
        st = tr.stats()
        assert st["rx_messages"] > 100 and st["malformed"] == 0
        assert sorted(tr.routes) == [1, 2, 3]
        # Routes: each vehicle answered on its own port.
        ports = {tr.routes[s][0].endpoint.port for s in tr.routes}
        assert ports == {base, base + 1, base + 2}
    finally:
        tr.close()
        await fleet.stop()


async def test_unreachable_vehicle_times_out_cleanly(udp_ports):
    base = udp_ports(1)
    loop = asyncio.get_running_loop()
    station = Station(mav_factory(), command_timeout=0.1, command_retries=2)
    tr = Transport(urls.parse(f"udpout://127.0.0.1:{base}"), station, clock=loop.time)
    await tr.open()
    try:
        assert not await tr.wait_for(lambda: bool(station.links), timeout=0.3)
        pc = station.link(1).arm(tr.clock())
        with pytest.raises(CommandTimeout, match="not acknowledged after 3 tries"):
            await asyncio.wait_for(tr.run(pc), timeout=5.0)
    finally:
        tr.close()


def test_mode_names_cover_px4_modes():
    from commander.dialect import MODE_IDS, PX4_MODES

    assert PX4_MODES[(6, 0)] == "OFFBOARD" and MODE_IDS["LAND"] == (4, 6)
    assert math.isnan(Station(mav_factory()).link(1).telemetry.battery_remaining)


async def test_one_shared_connection_is_demultiplexed_by_system_id(udp_ports):
    base = udp_ports(1)
    speed = 4.0
    fleet = Fleet(FleetConfig(count=3, base_port=base, bind_base_port=0, shared_port=True,
                              speed=speed))
    await fleet.start()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    station = Station(mav_factory())
    prearm = PrearmWatch(station)
    tr = Transport(urls.parse(f"udpin:127.0.0.1:{base}"), station,
                   clock=lambda: (loop.time() - t0) * speed, speed=speed)
    await tr.open()
    try:
        assert await tr.wait_for(lambda: len(station.links) == 3, timeout=5.0)
        assert len({id(tr.routes[s][0]) for s in (1, 2, 3)}) == 1  # one connection for all
        assert await tr.wait_for(lambda: prearm.ready([2]), timeout=5.0)
        res = await tr.run_all([station.links[2].arm(tr.clock())])
        assert res == {2: None}
        assert await tr.wait_for(lambda: station.links[2].telemetry.armed, timeout=3.0)
        # Only the addressed vehicle acted.
        assert fleet.autopilots[1].armed
        assert not fleet.autopilots[0].armed and not fleet.autopilots[2].armed
    finally:
        tr.close()
        await fleet.stop()


def test_fleet_view_holds_the_expected_vehicles_telemetry_as_arrays():
    p = Pair(n=3)
    view = p.station.expect([1, 2, 3])
    p.run(1.1)
    for sysid, lk in p.station.links.items():
        row = view.index[sysid]
        np.testing.assert_array_equal(view.position[row], lk.telemetry.position)
        assert view.t_position[row] == lk.telemetry.t_position
        assert view.battery[row] == lk.telemetry.battery_remaining
    p.wait_ready(2)
    lk = p.station.links[2]
    lk.arm(p.now)
    p.exchange()
    assert p.run(2.0, until=lambda: bool(view.armed[1]))
    assert not view.armed[0] and not view.armed[2]


class _Loop:
    """A loop clock set by hand and the one timer armed on it."""

    def __init__(self) -> None:
        self.t = 0.0
        self.armed: list = []

    def time(self) -> float:
        return self.t

    def call_at(self, when, callback):
        loop = self

        class Handle:
            def cancel(self) -> None:
                loop.armed.remove(entry)

        entry = (when, callback)
        self.armed.append(entry)
        return Handle()

    def fire(self) -> None:
        """Run the one armed timer at its time."""
        (entry,) = self.armed
        self.armed.remove(entry)
        self.t = max(self.t, entry[0])
        entry[1]()


async def test_first_messages_of_many_vehicles_arm_the_timer_where_the_station_wants_it():
    # The events of a vehicle heard for the first time (and of its first heartbeat and
    # landed state) re-arm the timer from that vehicle's deadlines alone: it must still
    # be armed exactly at the station's next deadline, as a full look would arm it.
    loop = _Loop()
    station = Station(mav_factory(), stale_timeout=2.0, timesync_interval=0.5)
    tr = Transport([], station, clock=loop.time, loop=loop)
    await tr.open()
    loop.fire()  # the first heartbeat

    class Conn:
        peers = ()
        sent = 0

        def send(self, data, addr) -> None:
            Conn.sent += 1

    conn = Conn()
    for k, sysid in enumerate(range(1, 30)):
        loop.t = 0.01 * (k + 1)
        v = Codec(sysid, 1)
        msgs = v.decode(b"".join([
            v.encode(v.mav.heartbeat_encode(2, 12, 157, 393216, 4)),
            v.encode(v.mav.extended_sys_state_encode(0, 1)),
            v.encode(v.mav.local_position_ned_encode(100 + k, 1.0, 2.0, -3.0, 0, 0, 0))]))
        tr._received(conn, msgs, ("127.0.0.1", 20000 + sysid))
        armed = [w for w, _ in loop.armed]
        assert armed == [pytest.approx(station.get_timer())], sysid
    # Run the timers for a while: always one, always at the station's deadline.
    for _ in range(20):
        loop.fire()
        assert [w for w, _ in loop.armed] == [pytest.approx(station.get_timer())]
    assert Conn.sent > 29  # the TIMESYNC requests went out
    tr.close()
