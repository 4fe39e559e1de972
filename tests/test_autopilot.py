"""The PX4-like autopilot in memory: no sockets, simulated time, a pymavlink codec as GCS."""

from __future__ import annotations

import math
import struct
from dataclasses import replace

import numpy as np
import pytest

from commander.dialect import Codec, decode_custom_mode, mavlink
from commander.dialect.constants import FORCE_DISARM_MAGIC
from sitl.autopilot import (
    PARAMS,
    Mode,
    param_from_wire,
    param_to_wire,
)
from sitl.faults import parse_faults
from sitl.fleet import Fleet, FleetConfig
from sitl.physics import PhysicsParams

DT = 0.02
VEL_ONLY = 0b110111000111  # ignore position, acceleration, yaw, yaw rate
POS_ONLY = 0b110111111000


class Harness:
    """A fleet stepped in lockstep, with a ground station codec on the other side."""

    def __init__(self, n: int = 1, **cfg):
        cfg.setdefault("physics", PhysicsParams(pos_noise=0.0, vel_noise=0.0))
        self.fleet = Fleet(FleetConfig(count=n, **cfg))
        self.gcs = Codec(255, 190)
        self.rx = Codec(255, 190)
        self.inbox: list[tuple[int, object, object]] = []  # (vehicle, message, addr)
        self.sys_status: dict[int, object] = {}
        """The latest SYS_STATUS of each vehicle, whatever ``take`` consumed."""

    @property
    def mav(self):
        return self.gcs.mav

    def t(self) -> float:
        return self.fleet.sim_time

    def send(self, msg, i: int = 0, addr="gcs") -> None:
        self.fleet.receive(i, self.gcs.encode(msg), addr)
        self._collect()

    def _collect(self) -> None:
        for i, data, addr in self.fleet.outbox:
            for m in self.rx.decode(data):
                self.inbox.append((i, m, addr))
                if m.get_type() == "SYS_STATUS":
                    self.sys_status[i] = m
        self.fleet.outbox.clear()

    def prearm_ok(self, i: int = 0) -> bool:
        """PX4's pre-arm verdict as a ground station reads it: SYS_STATUS health bit."""
        m = self.sys_status.get(i)
        return m is not None and bool(m.onboard_control_sensors_health
                                      & mavlink.MAV_SYS_STATUS_PREARM_CHECK)

    def wait_ready(self, i: int = 0, timeout: float = 10.0) -> None:
        """Wait as a client does before arming: until SYS_STATUS says the checks pass."""
        assert self.prearm_ok(i) or self.run(timeout, until=lambda: self.prearm_ok(i)), \
            f"vehicle {i} not ready to arm within {timeout} s"

    def run(self, seconds: float, until=None) -> bool:
        for _ in range(int(round(seconds / DT))):
            self.fleet.tick(DT)
            self._collect()
            if until is not None and until():
                return True
        return until is None

    def take(self, name: str, i: int = 0) -> list:
        found = [m for v, m, _ in self.inbox if v == i and m.get_type() == name]
        self.inbox = [e for e in self.inbox if not (e[0] == i and e[1].get_type() == name)]
        return found

    def command(self, cmd: int, *params: float, i: int = 0, addr="gcs") -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        self.take("COMMAND_ACK", i)
        self.send(self.mav.command_long_encode(1 + i, 1, cmd, 0, *p), i, addr)
        acks = [m for m in self.take("COMMAND_ACK", i) if m.command == cmd]
        assert len(acks) == 1, f"expected one ACK for command {cmd}, got {acks}"
        return acks[0].result

    def ap(self, i: int = 0):
        return self.fleet.autopilots[i]

    def local(self, i: int = 0) -> np.ndarray:
        """True position in the vehicle's local frame [m, NED]."""
        return self.fleet.state.pos[i] - self.fleet.origins[i]

    def est(self, i: int = 0) -> np.ndarray:
        """Where the vehicle believes it is (what it reports and controls on) [m, NED]."""
        return self.local(i) + np.array([0.0, 0.0, self.fleet.height_bias()[i]])

    def arm(self, i: int = 0) -> None:
        self.wait_ready(i)
        result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, i=i)
        assert result == mavlink.MAV_RESULT_ACCEPTED

    def takeoff(self, i: int = 0) -> None:
        self.arm(i)
        res = self.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7, i=i)
        assert res == mavlink.MAV_RESULT_ACCEPTED
        assert self.run(15.0, until=lambda: self.ap(i).mode is Mode.HOLD)

    def velocity(self, v, i: int = 0, frame=mavlink.MAV_FRAME_LOCAL_NED, mask=VEL_ONLY, yaw=0.0):
        self.send(self.mav.set_position_target_local_ned_encode(
            0, 1 + i, 1, frame, mask, 0, 0, 0, *v, 0, 0, 0, yaw, 0), i)

    def stream(self, seconds: float, v, i: int = 0, hz: float = 20.0, **kw) -> None:
        every = max(1, int(round(1.0 / (hz * DT))))
        for k in range(int(round(seconds / DT))):
            if k % every == 0:
                self.velocity(v, i, **kw)
            self.fleet.tick(DT)
            self._collect()

    def set_mode(self, mode: Mode, i: int = 0) -> int:
        main, sub = mode.value
        return self.command(mavlink.MAV_CMD_DO_SET_MODE,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, i=i)


@pytest.fixture
def h() -> Harness:
    return Harness()


def test_heartbeat_is_px4_like(h):
    h.run(1.1)
    hb = h.take("HEARTBEAT")
    assert len(hb) == 2  # 1 Hz: at t=0.02 and t=1.02
    m = hb[-1]
    assert m.type == mavlink.MAV_TYPE_QUADROTOR and m.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert m.get_srcSystem() == 1 and m.get_srcComponent() == 1
    assert m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_custom_mode(m.custom_mode) == (4, 3)  # AUTO.LOITER
    assert m.system_status == mavlink.MAV_STATE_STANDBY
    h.arm()
    h.run(1.0)
    m = h.take("HEARTBEAT")[-1]
    assert m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert m.system_status == mavlink.MAV_STATE_ACTIVE


def test_custom_mode_encoding():
    assert Mode.OFFBOARD.custom_mode == 6 << 16
    assert Mode.LAND.custom_mode == (4 << 16) | (6 << 24)
    assert Mode.RTL.custom_mode == (4 << 16) | (5 << 24)
    assert Mode.TAKEOFF.custom_mode == (4 << 16) | (2 << 24)
    assert Mode.POSCTL.custom_mode == 3 << 16
    for m in Mode:
        assert Mode.from_px4(*decode_custom_mode(m.custom_mode)) is m


def test_ack_goes_to_the_sender_only(h):
    h.wait_ready()
    h.fleet.outbox.clear()
    h.fleet.receive(0, h.gcs.encode(h.mav.command_long_encode(
        1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)), "station-B")
    acks = [(addr, m) for _, data, addr in h.fleet.outbox for m in h.rx.decode(data)
            if m.get_type() == "COMMAND_ACK"]
    assert [a for a, _ in acks] == ["station-B"]
    ack = acks[0][1]
    assert ack.target_system == 255 and ack.target_component == 190
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED


def test_commands_for_other_systems_are_ignored(h):
    h.send(h.mav.command_long_encode(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                     1, 0, 0, 0, 0, 0, 0))
    assert h.take("COMMAND_ACK") == [] and not h.ap().armed


def test_unknown_command_is_unsupported(h):
    assert h.command(mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500) == mavlink.MAV_RESULT_UNSUPPORTED


def test_takeoff_needs_arming_then_reaches_default_altitude(h):
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == mavlink.MAV_RESULT_DENIED
    h.arm()
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == mavlink.MAV_RESULT_ACCEPTED
    assert h.ap().mode is Mode.TAKEOFF
    # Spool-up and the takeoff ramp come first: landed until it leaves the ground.
    assert h.run(5.0, until=lambda: not h.ap().landed)
    h.run(0.6)
    assert h.take("EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF
    assert h.run(15.0, until=lambda: h.ap().mode is Mode.HOLD)
    assert h.est()[2] - h.ap().home_local[2] == pytest.approx(-2.5, abs=0.12)
    h.run(3.0)
    # MIS_TAKEOFF_ALT above home, in the estimate; in truth off by how far the height
    # estimate has drifted since home was set at arming.
    assert h.est()[2] - h.ap().home_local[2] == pytest.approx(-2.5, abs=0.02)
    drifted = h.fleet.height_bias()[0] - h.ap().home_local[2]
    assert h.local()[2] == pytest.approx(-2.5 - drifted, abs=0.02)
    assert h.take("EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    # Climb no faster than MPC_TKO_SPEED.
    assert h.fleet.state.vel[0, 2] > -1.5 - 1e-6


def test_takeoff_altitude_param7_is_amsl():
    h = Harness()
    h.arm()
    home_amsl = h.ap().home_geo.alt
    res = h.command(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan,
                    home_amsl + 4.0)
    assert res == mavlink.MAV_RESULT_ACCEPTED
    assert h.run(20.0, until=lambda: h.ap().mode is Mode.HOLD)
    h.run(3.0)
    assert h.local()[2] == pytest.approx(-4.0, abs=0.05)
    # In the air above the target: PX4 keeps the altitude (and says so), it never refuses.
    h.take("STATUSTEXT")
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6,
                     home_amsl - 1.0) == mavlink.MAV_RESULT_ACCEPTED
    texts = [m.text for m in h.take("STATUSTEXT")]
    assert "Already higher than takeoff altitude" in texts
    h.run(3.0)
    assert h.local()[2] == pytest.approx(-4.0, abs=0.05)


def test_takeoff_below_the_minimum_climbs_to_mis_takeoff_alt():
    """MAVProxy's ``takeoff 3`` sends NAV_TAKEOFF with param7 = 3 (ArduPilot reads it above
    home; PX4 reads AMSL): PX4 accepts it, says it uses the minimum takeoff altitude, and
    climbs MIS_TAKEOFF_ALT above home."""
    h = Harness()
    h.arm()
    h.take("STATUSTEXT")
    assert h.ap().home_geo.alt > 3.0 + 2.5  # 3 m AMSL is below home + MIS_TAKEOFF_ALT
    res = h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 3.0)
    assert res == mavlink.MAV_RESULT_ACCEPTED
    st = h.take("STATUSTEXT")
    assert [(m.severity, m.text) for m in st if "takeoff altitude" in m.text] == [
        (mavlink.MAV_SEVERITY_CRITICAL, "Using minimum takeoff altitude: 2.50 m")]
    assert h.ap().mode is Mode.TAKEOFF
    assert h.run(20.0, until=lambda: h.ap().mode is Mode.HOLD)
    h.run(3.0)
    assert h.est()[2] - h.ap().home_local[2] == pytest.approx(-2.5, abs=0.05)
    # Within 10 cm of the minimum PX4 raises the target without a word.
    h2 = Harness()
    h2.arm()
    h2.take("STATUSTEXT")
    res = h2.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6,
                     h2.ap().home_geo.alt + 2.45)
    assert res == mavlink.MAV_RESULT_ACCEPTED
    assert not [m for m in h2.take("STATUSTEXT") if "takeoff altitude" in m.text]


FTP_OPEN_FILE_RO = 4


def _ftp_request(h: Harness, seq: int, opcode: int, data: bytes = b"", target: int = 1):
    header = struct.pack("<HBBBBBBI", seq, 0, opcode, len(data), 0, 0, 0, 0)
    payload = (header + data).ljust(251, b"\0")
    h.send(h.mav.file_transfer_protocol_encode(0, target, 1, list(payload)))
    return h.take("FILE_TRANSFER_PROTOCOL")


def test_ftp_request_gets_a_nak_at_once(h):
    """No FTP server: the request (MAVProxy's parameter download opens @PARAM/param.pck)
    is answered NAK UnknownCommand at once, so the client falls back without a timeout."""
    (reply,) = _ftp_request(h, 41, FTP_OPEN_FILE_RO, b"@PARAM/param.pck\0")
    assert (reply.target_system, reply.target_component) == (255, 190)
    seq, session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(reply.payload))
    assert (seq, session, opcode, size, req_opcode) == (
        42, 0, mavlink.MAV_FTP_OPCODE_NAK, 1, FTP_OPEN_FILE_RO)
    assert reply.payload[12] == mavlink.MAV_FTP_ERR_UNKNOWNCOMMAND
    # The sequence number wraps; requests for another vehicle and stray replies go unanswered.
    (reply,) = _ftp_request(h, 0xFFFF, 3)
    assert struct.unpack_from("<H", bytes(reply.payload))[0] == 0
    assert _ftp_request(h, 7, FTP_OPEN_FILE_RO, target=2) == []
    assert _ftp_request(h, 7, mavlink.MAV_FTP_OPCODE_ACK) == []


def test_sys_status_component_bits_as_px4(h):
    """PX4 (SYS_STATUS stream, fillOutComponent) marks a component it reports healthy when
    no check fails for it, present or not, and never reports the geofence at all: MAVProxy
    then says "fence breach" at start, on PX4 as here."""
    h.run(2.0)
    m = h.sys_status[0]
    present, enabled, health = (m.onboard_control_sensors_present,
                                m.onboard_control_sensors_enabled,
                                m.onboard_control_sensors_health)
    fence = mavlink.MAV_SYS_STATUS_GEOFENCE
    assert not (present | enabled | health) & fence
    for bit in (mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER,
                mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE):
        assert health & bit and not present & bit and not enabled & bit
    # Present components keep their own health: GPS unhealthy (and enabled) until ready.
    gps = mavlink.MAV_SYS_STATUS_SENSOR_GPS
    assert present & gps and enabled & gps and not health & gps
    h.wait_ready()
    assert h.sys_status[0].onboard_control_sensors_health & gps


def test_takeoff_altitude_follows_parameter_and_command_int():
    h = Harness()
    h.send(h.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 1.5, mavlink.MAV_PARAM_TYPE_REAL32))
    h.arm()
    h.take("COMMAND_ACK")
    h.send(h.mav.command_int_encode(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_TAKEOFF,
                                    0, 0, math.nan, 0, 0, math.nan, 0, 0, math.nan))
    assert h.take("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert h.run(15.0, until=lambda: h.ap().mode is Mode.HOLD)
    h.run(3.0)
    assert h.local()[2] == pytest.approx(-1.5, abs=0.05)


def test_disarm_in_air_is_denied_but_kill_drops_the_vehicle(h):
    h.takeoff()
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_DENIED
    assert h.ap().armed
    res = h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM_MAGIC)
    assert res == mavlink.MAV_RESULT_ACCEPTED and not h.ap().armed
    h.run(0.2)
    # Arming while falling is refused.
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_DENIED
    assert h.run(5.0, until=lambda: h.ap().landed)
    assert h.local()[2] == 0.0


def test_offboard_refused_without_setpoints(h):
    h.arm()
    assert h.set_mode(Mode.OFFBOARD) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    h.velocity((0, 0, 0))
    h.run(0.6)  # the setpoint is now older than 0.5 s
    assert h.set_mode(Mode.OFFBOARD) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    h.velocity((0, 0, 0))
    assert h.set_mode(Mode.OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    assert h.ap().mode is Mode.OFFBOARD


def test_offboard_velocity_then_loss_failsafe_hold_then_land_then_disarm(h):
    h.takeoff()
    h.stream(0.3, (1.0, 0.0, 0.0))
    assert h.set_mode(Mode.OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    x0 = h.local()[0]
    h.stream(3.0, (1.0, 0.0, 0.0))
    assert h.local()[0] - x0 == pytest.approx(3.0, abs=0.4)
    np.testing.assert_allclose(h.fleet.state.vel[0], [1.0, 0, 0], atol=0.02)
    last_sp = h.t() - 0.04
    # Stop streaming: PX4 holds after COM_OF_LOSS_T (1 s) ...
    assert h.run(2.0, until=lambda: h.ap().mode is not Mode.OFFBOARD)
    assert h.ap().mode is Mode.HOLD and h.ap().failsafe
    assert h.t() - last_sp == pytest.approx(1.0, abs=0.1)
    t_hold = h.t()
    h.run(1.0)
    assert h.take("HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_CRITICAL
    # ... then, COM_FAIL_ACT_T (5 s) later, lands (no RC: position-mode action lands) ...
    assert h.run(6.0, until=lambda: h.ap().mode is Mode.LAND)
    assert h.t() - t_hold == pytest.approx(5.0, abs=0.1)
    # Descent from 2.5 m, then PX4's slow land detector (up to LNDMC_TRIG_TIME + 20 s).
    assert h.run(30.0, until=lambda: h.ap().landed)
    t_land = h.t()
    # ... and disarms COM_DISARM_LAND (2 s) after the landing is detected.
    assert h.run(4.0, until=lambda: not h.ap().armed)
    assert h.t() - t_land == pytest.approx(2.0, abs=0.1)


def test_offboard_loss_action_hold_keeps_holding():
    h = Harness(params={"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": 0.5, "COM_FAIL_ACT_T": 1.0})
    h.takeoff()
    h.stream(0.3, (0, 0, 0))
    assert h.set_mode(Mode.OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    h.stream(1.0, (0.5, 0, 0))
    assert h.run(1.0, until=lambda: h.ap().mode is Mode.HOLD)
    h.run(5.0)
    assert h.ap().mode is Mode.HOLD and h.ap().armed and not h.ap().landed


def test_offboard_position_and_body_frame(h):
    h.takeoff()
    h.stream(0.2, (0, 0, 0))
    assert h.set_mode(Mode.OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    # Position + yaw setpoint: face east at (2, 1, -3).
    for _ in range(40):
        h.send(h.mav.set_position_target_local_ned_encode(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b100111111000, 2.0, 1.0, -3.0,
            0, 0, 0, 0, 0, 0, math.pi / 2, 0))
        h.run(0.25)
    # The setpoint is met in the vehicle's estimate; in truth it is off by the height bias.
    np.testing.assert_allclose(h.est(), [2.0, 1.0, -3.0], atol=0.05)
    np.testing.assert_allclose(h.local()[2], -3.0 - h.fleet.height_bias()[0], atol=0.05)
    assert h.fleet.state.yaw[0] == pytest.approx(math.pi / 2, abs=0.02)
    # Body-frame "forward" now means east.
    h.stream(2.0, (1.0, 0.0, 0.0), frame=mavlink.MAV_FRAME_BODY_NED)
    v = h.fleet.state.vel[0]
    assert v[1] == pytest.approx(1.0, abs=0.05) and abs(v[0]) < 0.05


def test_preflight_auto_disarm(h):
    h.arm()
    t_arm = h.t()
    assert h.run(12.0, until=lambda: not h.ap().armed)
    assert h.t() - t_arm == pytest.approx(10.0, abs=0.1)


def test_land_and_rtl():
    h = Harness(params={"RTL_RETURN_ALT": 4.0})
    h.takeoff()
    h.stream(0.2, (0, 0, 0))
    h.set_mode(Mode.OFFBOARD)
    h.stream(4.0, (1.5, -1.0, 0.0))
    assert np.hypot(*h.local()[:2]) > 4.0
    assert h.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mavlink.MAV_RESULT_ACCEPTED
    assert h.ap().mode is Mode.RTL
    peak = [0.0]

    def home_and_landed():
        peak[0] = min(peak[0], h.local()[2])
        return h.ap().landed

    assert h.run(80.0, until=home_and_landed)
    assert peak[0] == pytest.approx(-4.0, abs=0.2)  # climbed to RTL_RETURN_ALT first
    np.testing.assert_allclose(h.local()[:2], 0.0, atol=0.35)
    assert h.run(3.0, until=lambda: not h.ap().armed)
    # LAND from the air descends at MPC_LAND_SPEED.
    h.takeoff()
    assert h.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
    h.run(1.5)
    assert h.fleet.state.vel[0, 2] == pytest.approx(0.7, abs=0.05)
    assert h.take("EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_LANDING
    assert h.run(30.0, until=lambda: h.ap().landed)


def test_land_and_rtl_need_arming(h):
    assert h.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_DENIED
    assert h.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mavlink.MAV_RESULT_DENIED


def test_param_protocol(h):
    h.send(h.mav.param_request_list_encode(1, 1))
    values = h.take("PARAM_VALUE")
    assert len(values) == len(PARAMS) and {v.param_count for v in values} == {len(PARAMS)}
    by_name = {v.param_id: v for v in values}
    assert by_name["MAV_SYS_ID"].param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert param_from_wire(by_name["MAV_SYS_ID"].param_value, mavlink.MAV_PARAM_TYPE_INT32) == 1
    assert by_name["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    # Float set and read back.
    h.send(h.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32))
    assert h.take("PARAM_VALUE")[-1].param_value == pytest.approx(0.5)
    # Int32 set bytewise, as PX4 clients do.
    h.send(h.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT",
                                  param_to_wire(5, mavlink.MAV_PARAM_TYPE_INT32),
                                  mavlink.MAV_PARAM_TYPE_INT32))
    assert h.ap().params["COM_OBL_RC_ACT"] == 5
    h.send(h.mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    v = h.take("PARAM_VALUE")[-1]
    assert param_from_wire(v.param_value, v.param_type) == 5
    # By index.
    h.send(h.mav.param_request_read_encode(1, 1, b"", 0))
    assert h.take("PARAM_VALUE")[-1].param_id == next(iter(PARAMS))
    # Out-of-range values are refused (the reply carries the unchanged value).
    h.send(h.mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", -3.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert h.take("PARAM_VALUE")[-1].param_value == pytest.approx(12.0)
    # Unknown parameters get no answer, as on PX4.
    h.send(h.mav.param_set_encode(1, 1, b"NOT_A_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert h.take("PARAM_VALUE") == []


def test_speed_limit_parameter_is_honoured(h):
    h.send(h.mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 0.5, mavlink.MAV_PARAM_TYPE_REAL32))
    h.takeoff()
    h.stream(0.2, (0, 0, 0))
    h.set_mode(Mode.OFFBOARD)
    h.stream(3.0, (3.0, 0.0, 0.0))
    assert h.fleet.state.vel[0, 0] == pytest.approx(0.5, abs=0.01)


def test_request_message_and_home(h):
    assert h.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                     mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mavlink.MAV_RESULT_ACCEPTED
    av = h.take("AUTOPILOT_VERSION")
    assert len(av) == 1
    assert av[0].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av[0].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert h.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                     mavlink.MAVLINK_MSG_ID_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
    home = h.take("HOME_POSITION")[-1]
    assert home.latitude == round(47.397742 * 1e7) and home.altitude == 488000
    assert h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999) == mavlink.MAV_RESULT_UNSUPPORTED


def test_set_message_interval_changes_rates(h):
    lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    h.run(2.0)
    assert len(h.take("LOCAL_POSITION_NED")) == pytest.approx(100, abs=1)
    assert h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 100_000) == \
        mavlink.MAV_RESULT_ACCEPTED
    h.run(2.0)
    assert len(h.take("LOCAL_POSITION_NED")) == pytest.approx(20, abs=1)
    assert h.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, lpn) == mavlink.MAV_RESULT_ACCEPTED
    assert h.take("MESSAGE_INTERVAL")[-1].interval_us == 100_000
    assert h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1) == mavlink.MAV_RESULT_ACCEPTED
    h.run(1.0)
    assert h.take("LOCAL_POSITION_NED") == []
    assert h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0) == mavlink.MAV_RESULT_ACCEPTED
    h.run(1.0)
    assert len(h.take("LOCAL_POSITION_NED")) == pytest.approx(50, abs=1)


def test_timesync_and_ping(h):
    h.run(1.0)
    h.send(h.mav.timesync_encode(0, 123456789))
    ts = h.take("TIMESYNC")[-1]
    assert ts.ts1 == 123456789 and ts.tc1 == pytest.approx(1.0e9, rel=0.05)
    h.send(h.mav.ping_encode(42, 7, 0, 0))
    p = h.take("PING")[-1]
    assert (p.time_usec, p.seq, p.target_system, p.target_component) == (42, 7, 255, 190)


def test_time_boot_ms_is_simulated_time(h):
    h.run(3.0)
    assert h.take("LOCAL_POSITION_NED")[-1].time_boot_ms == pytest.approx(3000, abs=20)


def test_battery_drains_with_flight_time():
    h = Harness()
    h.run(1.0)
    full = h.take("SYS_STATUS")[-1]
    assert full.battery_remaining == 100
    h.ap().config.battery_flight_time = 20.0  # a short battery makes the drain visible
    h.takeoff()
    h.run(5.0)
    later = h.take("SYS_STATUS")[-1]
    assert later.battery_remaining < 70
    assert later.voltage_battery < full.voltage_battery
    # BATTERY_STATUS streams at 0.5 Hz, so it may be one SYS_STATUS period older.
    assert later.battery_remaining <= h.take("BATTERY_STATUS")[-1].battery_remaining < 70


def test_each_vehicle_has_its_own_local_origin():
    h = Harness(n=2, spacing=3.0)
    h.run(0.5)
    lp1 = h.take("LOCAL_POSITION_NED", 1)[-1]
    assert (lp1.x, lp1.y) == pytest.approx((0.0, 0.0), abs=1e-6)
    g0, g1 = h.take("GLOBAL_POSITION_INT", 0)[-1], h.take("GLOBAL_POSITION_INT", 1)[-1]
    east = (g1.lon - g0.lon) * 1e-7 * math.pi / 180 * 6378137.0 * math.cos(
        math.radians(47.397742))
    assert east == pytest.approx(3.0, abs=0.02) and g1.lat == g0.lat
    o0, o1 = h.take("GPS_GLOBAL_ORIGIN", 0)[-1], h.take("GPS_GLOBAL_ORIGIN", 1)[-1]
    assert o1.longitude > o0.longitude
    shared = Harness(n=2, spacing=3.0, shared_origin=True)
    shared.run(0.5)
    lp1 = shared.take("LOCAL_POSITION_NED", 1)[-1]
    assert (lp1.x, lp1.y) == pytest.approx((0.0, 3.0), abs=1e-6)
    home1 = shared.ap(1).home_local
    np.testing.assert_allclose(home1, [0.0, 3.0, 0.0])


def test_injected_failure_makes_the_vehicle_fall():
    faults = parse_faults([{"vehicles": [0], "fail_at": 16.0}], 1)
    h = Harness(faults=faults)
    h.takeoff()  # ready at 4 s, then spool-up, ramp and climb
    assert h.run(10.0, until=lambda: h.ap().failed)
    assert h.t() == pytest.approx(16.0, abs=0.03)
    assert h.run(3.0, until=lambda: h.ap().landed)
    h.run(1.0)
    assert h.take("HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_EMERGENCY
    assert h.set_mode(Mode.HOLD) == mavlink.MAV_RESULT_DENIED


def test_malformed_input_is_counted_and_dropped(h):
    rng = np.random.default_rng(0)
    for _ in range(50):
        h.fleet.receive(0, rng.bytes(int(rng.integers(1, 300))))
    good = h.gcs.encode(h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                  1, 0, 0, 0, 0, 0, 0))
    h.fleet.receive(0, good[:-3])  # truncated
    corrupt = bytearray(good)
    corrupt[12] ^= 0xFF
    h.fleet.receive(0, bytes(corrupt))  # bad CRC
    st = h.ap().codec.stats
    assert st.rx_truncated >= 1 and st.rx_bad >= 2
    assert not h.ap().armed
    h.arm()  # still answers
    h.run(1.0)
    assert h.take("HEARTBEAT")


def test_mode_change_shows_in_next_heartbeat(h):
    h.takeoff()
    h.take("HEARTBEAT")
    assert h.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
    h.run(1.0)
    assert decode_custom_mode(h.take("HEARTBEAT")[-1].custom_mode) == (4, 6)
    st = h.take("STATUSTEXT")
    assert any("LAND" in str(m.text) for m in st)


def test_config_rejects_unknown_parameter():
    with pytest.raises(ValueError, match="unknown parameter"):
        Harness(params={"NOPE": 1})


def test_positions_layout_and_validation():
    h = Harness(n=2, positions=[[0, 0, 0], [5, 5, 0]])
    np.testing.assert_allclose(h.fleet.state.pos[1], [5, 5, 0])
    with pytest.raises(ValueError, match="positions"):
        Harness(n=3, positions=[[0, 0, 0]])
    assert replace(FleetConfig(count=4), spacing=1.0).start_positions()[3].tolist() == [1, 1, 0]
