"""The ground side of MAVLink, sans I/O: one ``VehicleLink`` per system id, in a ``Station``.

The station takes decoded messages and ``now`` and hands back messages to send (each with
the system id it is meant for, or ``None`` for every connection) and its next timer. It
owns the ground station heartbeat (1 Hz, system 255, component 190, MAV_TYPE_GCS); each
vehicle link owns that vehicle's telemetry (with receive times), the command protocol
(COMMAND_LONG with retries and an incrementing ``confirmation``, ACKs matched by command
and sender, timeouts, typed errors) and the offboard setpoint stream.

Nothing here touches a socket or reads a clock; ``commander.link.transport`` does that.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from sitl.codec import mavlink

from .frames import Geo

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190

PX4_MODES: dict[tuple[int, int], str] = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "READY",
    (4, 2): "TAKEOFF", (4, 3): "HOLD", (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND",
    (4, 7): "RTGS", (4, 8): "FOLLOW", (4, 9): "PRECLAND", (5, 0): "ACRO",
    (6, 0): "OFFBOARD", (7, 0): "STABILIZED",
}
MODE_IDS: dict[str, tuple[int, int]] = {v: k for k, v in PX4_MODES.items()}



def mode_name(custom_mode: int) -> str:
    """PX4 ``custom_mode`` -> mode name (``HOLD``, ``OFFBOARD``, ...)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return PX4_MODES.get((main, sub if main == 4 else 0), f"UNKNOWN({main},{sub})")


VELOCITY_MASK = 0b110111000111
"""SET_POSITION_TARGET_LOCAL_NED type_mask: velocity only (ignore position, accel, yaw,
yaw rate): the vehicle keeps its heading."""
VELOCITY_YAW_MASK = 0b100111000111
"""Velocity plus an absolute yaw."""


# --- errors -----------------------------------------------------------------------------

class CommandError(Exception):
    """A command the vehicle did not carry out."""

    def __init__(self, sysid: int, command: int, text: str):
        self.sysid = sysid
        self.command = command
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] \
            else str(command)
        super().__init__(f"vehicle {sysid}: {name.removeprefix('MAV_CMD_')} {text}")


class CommandDenied(CommandError):
    pass


class CommandTemporarilyRejected(CommandError):
    pass


class CommandUnsupported(CommandError):
    pass


class CommandFailed(CommandError):
    pass


class CommandTimeout(CommandError):
    pass


_RESULT_ERRORS: dict[int, type[CommandError]] = {
    mavlink.MAV_RESULT_DENIED: CommandDenied,
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: CommandTemporarilyRejected,
    mavlink.MAV_RESULT_UNSUPPORTED: CommandUnsupported,
    mavlink.MAV_RESULT_FAILED: CommandFailed,
}


# --- state ------------------------------------------------------------------------------

@dataclass
class Telemetry:
    """What the ground knows of one vehicle; every group carries its receive time [s]."""

    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    """Local NED position [m] (the vehicle's own frame)."""
    velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    t_position: float = -math.inf
    attitude: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    """roll, pitch, yaw [rad]."""
    t_attitude: float = -math.inf
    armed: bool = False
    mode: str = "UNKNOWN"
    custom_mode: int = 0
    system_status: int = 0
    autopilot: int = 0
    t_heartbeat: float = -math.inf
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    t_landed: float = -math.inf
    battery_remaining: float = math.nan
    """[0..1]"""
    voltage: float = math.nan
    t_battery: float = -math.inf
    global_position: tuple[float, float, float, float] = (math.nan,) * 4
    """lat [deg], lon [deg], alt AMSL [m], height above home [m]."""
    t_global: float = -math.inf
    home_geo: Geo | None = None
    home_local: np.ndarray | None = None
    t_home: float = -math.inf
    origin: Geo | None = None
    t_origin: float = -math.inf
    statustext: deque = field(default_factory=lambda: deque(maxlen=50))
    """(time, severity, text) of the vehicle's STATUSTEXT messages."""
    sensors: tuple[int, int, int] | None = None
    """SYS_STATUS (present, enabled, health) bit sets, once heard."""

    @property
    def prearm_ok(self) -> bool | None:
        """Pre-arm checks as SYS_STATUS reports them; None if unknown.

        PX4 (v1.15 ``SYS_STATUS.hpp``) sets the PREARM_CHECK bit in ``health`` only, when
        arming is possible in the current mode, and leaves it out of ``present``; other
        autopilots mark it present. So: a PX4 heartbeat makes the health bit authoritative.
        """
        if self.sensors is None:
            return None
        present, _enabled, health = self.sensors
        bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        if not present & bit and self.autopilot != mavlink.MAV_AUTOPILOT_PX4:
            return None
        return bool(health & bit)

    def messages_since(self, t0: float, max_severity: int = 7) -> list[str]:
        """Texts of the STATUSTEXT messages received since ``t0`` at or above a severity
        (MAV_SEVERITY: 0 emergency ... 4 warning ... 7 debug), oldest first."""
        return [text for t, sev, text in self.statustext if t >= t0 and sev <= max_severity]

    @property
    def in_air(self) -> bool:
        return self.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR,
                                     mavlink.MAV_LANDED_STATE_TAKEOFF,
                                     mavlink.MAV_LANDED_STATE_LANDING)

    @property
    def landed(self) -> bool:
        return self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND

    def frame_origin(self) -> tuple[Geo, float] | None:
        """(geographic origin of the local frame, home height in the local frame), if known.

        GPS_GLOBAL_ORIGIN is preferred; HOME_POSITION gives the same thing through its
        geographic and local coordinates together.
        """
        if self.home_local is None or self.home_geo is None:
            return None
        if self.origin is not None:
            return self.origin, float(self.home_local[2])
        h, g = self.home_local, self.home_geo
        lat = g.lat - math.degrees(h[0] / 6378137.0)
        lon = g.lon - math.degrees(h[1] / (6378137.0 * math.cos(math.radians(g.lat))))
        return Geo(lat, lon, g.alt + float(h[2])), float(h[2])


@dataclass
class PendingCommand:
    """One command in flight; ``done`` once ACKed, refused or timed out."""

    sysid: int
    command: int
    params: tuple[float, ...]
    timeout: float
    retries: int
    attempts: int = 0
    deadline: float = 0.0
    done: bool = False
    result: int | None = None
    error: CommandError | None = None
    on_done: list[Callable[[PendingCommand], None]] = field(default_factory=list)

    def _finish(self, result: int | None, error: CommandError | None) -> None:
        self.done, self.result, self.error = True, result, error
        for cb in self.on_done:
            cb(self)


@dataclass
class LinkCounters:
    rx_messages: int = 0
    tx_messages: int = 0
    commands: int = 0
    command_retries: int = 0
    command_timeouts: int = 0
    setpoints: int = 0


class FleetView:
    """The fleet's telemetry as arrays, row i = the i-th expected system id.

    The links write their vehicle's row as messages arrive, so a control tick reads the
    whole fleet with array operations instead of visiting every vehicle.
    """

    def __init__(self, sysids: list[int]):
        n = len(sysids)
        self.sysids = list(sysids)
        self.index = {s: i for i, s in enumerate(sysids)}
        self.position = np.full((n, 3), np.nan)
        """Local NED position [m] in each vehicle's own frame, (N, 3)."""
        self.velocity = np.full((n, 3), np.nan)
        self.t_position = np.full(n, -np.inf)
        """Receive time of the last LOCAL_POSITION_NED [s], (N,)."""
        self.armed = np.zeros(n, dtype=bool)
        self.custom_mode = np.zeros(n, dtype=np.int64)
        self.battery = np.full(n, np.nan)
        """Remaining charge [0..1], (N,)."""
        self.landed_state = np.zeros(n, dtype=np.int64)
        """MAV_LANDED_STATE of the last EXTENDED_SYS_STATE (0: undefined), (N,)."""


class VehicleLink:
    """Ground-side state machine of one vehicle."""

    view: tuple[FleetView, int] | None = None
    """(fleet view, row) this link also writes its telemetry into, if any."""

    def __init__(self, sysid: int, mav: mavlink.MAVLink, *, compid: int = 1,
                 command_timeout: float = 0.5, command_retries: int = 4,
                 setpoint_rate: float = 20.0):
        self.sysid = sysid
        self.compid = compid
        self._mav = mav
        self.telemetry = Telemetry()
        self.counters = LinkCounters()
        self.command_timeout = command_timeout
        self.command_retries = command_retries
        self._pending: dict[int, PendingCommand] = {}
        self._out: list[mavlink.MAVLink_message] = []
        self._sp_msg: mavlink.MAVLink_message | None = None
        self._sp_interval = 1.0 / setpoint_rate
        self._sp_next = math.inf
        self.streaming = False
        self._text_chunks: dict[int, dict[int, str]] = {}
        self._handlers: dict[str, Callable[[mavlink.MAVLink_message, float], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "LOCAL_POSITION_NED": self._on_local_position,
            "ATTITUDE": self._on_attitude,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "SYS_STATUS": self._on_sys_status,
            "GLOBAL_POSITION_INT": self._on_global_position,
            "HOME_POSITION": self._on_home_position,
            "GPS_GLOBAL_ORIGIN": self._on_gps_global_origin,
            "COMMAND_ACK": self._on_command_ack,
            "STATUSTEXT": self._on_statustext,
        }

    # --- input ------------------------------------------------------------------------

    def receive(self, msg: mavlink.MAVLink_message, now: float) -> None:
        self.counters.rx_messages += 1
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, now)

    def _on_heartbeat(self, msg, now: float) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            return
        t = self.telemetry
        t.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        t.custom_mode = msg.custom_mode
        t.mode = mode_name(msg.custom_mode)
        t.system_status = msg.system_status
        t.autopilot = msg.autopilot
        t.t_heartbeat = now
        if self.view is not None:
            v, i = self.view
            v.armed[i] = t.armed
            v.custom_mode[i] = msg.custom_mode

    def _on_local_position(self, msg, now: float) -> None:
        t = self.telemetry
        t.position = np.array([msg.x, msg.y, msg.z])
        t.velocity = np.array([msg.vx, msg.vy, msg.vz])
        t.t_position = now
        if self.view is not None:
            v, i = self.view
            v.position[i] = t.position
            v.velocity[i] = t.velocity
            v.t_position[i] = now

    def _on_attitude(self, msg, now: float) -> None:
        self.telemetry.attitude = (msg.roll, msg.pitch, msg.yaw)
        self.telemetry.t_attitude = now

    def _on_extended_sys_state(self, msg, now: float) -> None:
        self.telemetry.landed_state = msg.landed_state
        self.telemetry.t_landed = now
        if self.view is not None:
            self.view[0].landed_state[self.view[1]] = msg.landed_state

    def _on_sys_status(self, msg, now: float) -> None:
        t = self.telemetry
        t.sensors = (msg.onboard_control_sensors_present, msg.onboard_control_sensors_enabled,
                     msg.onboard_control_sensors_health)
        t.battery_remaining = msg.battery_remaining / 100.0 if msg.battery_remaining >= 0 \
            else math.nan
        t.voltage = msg.voltage_battery / 1000.0 if msg.voltage_battery != 0xFFFF else math.nan
        t.t_battery = now
        if self.view is not None:
            self.view[0].battery[self.view[1]] = t.battery_remaining

    def _on_global_position(self, msg, now: float) -> None:
        self.telemetry.global_position = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                                          msg.relative_alt * 1e-3)
        self.telemetry.t_global = now

    def _on_home_position(self, msg, now: float) -> None:
        t = self.telemetry
        t.home_geo = Geo(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        t.home_local = np.array([msg.x, msg.y, msg.z])
        t.t_home = now

    def _on_gps_global_origin(self, msg, now: float) -> None:
        self.telemetry.origin = Geo(msg.latitude * 1e-7, msg.longitude * 1e-7,
                                    msg.altitude * 1e-3)
        self.telemetry.t_origin = now

    def _on_statustext(self, msg, now: float) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        text = text.rstrip("\x00")
        sid = getattr(msg, "id", 0)
        if sid:
            # PX4 sends a text longer than 50 bytes as chunks sharing a nonzero id, in
            # chunk_seq order; a chunk shorter than 50 bytes (possibly empty) ends it.
            parts = self._text_chunks.setdefault(sid, {})
            parts[msg.chunk_seq] = text
            if len(text) >= 50:
                if len(self._text_chunks) > 8:  # ends lost on the link: forget the oldest
                    self._text_chunks.pop(next(iter(self._text_chunks)))
                return
            text = "".join(parts[k] for k in sorted(parts))
            del self._text_chunks[sid]
        self.telemetry.statustext.append((now, msg.severity, text))

    def _on_command_ack(self, msg, now: float) -> None:
        if getattr(msg, "target_system", 0) not in (0, GCS_SYSTEM_ID):
            return  # an ACK for another ground station
        pc = self._pending.get(msg.command)
        if pc is None:
            return
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            pc.deadline = now + max(self.command_timeout, 3.0)
            return
        del self._pending[msg.command]
        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
            pc._finish(msg.result, None)
        else:
            err = _RESULT_ERRORS.get(msg.result, CommandFailed)
            name = mavlink.enums["MAV_RESULT"][msg.result].name if \
                msg.result in mavlink.enums["MAV_RESULT"] else str(msg.result)
            pc._finish(msg.result, err(self.sysid, pc.command,
                                       f"refused: {name.removeprefix('MAV_RESULT_')}"))

    # --- commands ---------------------------------------------------------------------

    def command(self, command: int, *params: float, now: float,
                timeout: float | None = None) -> PendingCommand:
        """Send COMMAND_LONG; retried with ``confirmation`` + 1 until ACKed or out of tries."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        old = self._pending.pop(command, None)
        if old is not None:
            old._finish(None, CommandFailed(self.sysid, command, "superseded by a new request"))
        pc = PendingCommand(self.sysid, command, p, timeout or self.command_timeout,
                            self.command_retries)
        self._pending[command] = pc
        self.counters.commands += 1
        self._send_command(pc, now)
        return pc

    def _send_command(self, pc: PendingCommand, now: float) -> None:
        self._out.append(self._mav.command_long_encode(
            self.sysid, self.compid, pc.command, min(pc.attempts, 255), *pc.params))
        pc.attempts += 1
        pc.deadline = now + pc.timeout

    def arm(self, now: float) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=now)

    def disarm(self, now: float, force: bool = False) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0,
                            now=now)

    def takeoff(self, now: float, alt_amsl: float = math.nan) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan,
                            math.nan, alt_amsl, now=now)

    def land(self, now: float) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan,
                            math.nan, now=now)

    def rtl(self, now: float) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, now=now)

    def set_mode(self, mode: str, now: float) -> PendingCommand:
        main, sub = MODE_IDS[mode]
        return self.command(mavlink.MAV_CMD_DO_SET_MODE,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, now=now)

    def request_message(self, msg_id: int, now: float) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, msg_id, now=now)

    def set_message_interval(self, msg_id: int, hz: float, now: float) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id,
                            1e6 / hz if hz > 0 else -1, now=now)

    # --- setpoints --------------------------------------------------------------------

    def set_velocity(self, v_ned: Iterable[float], now: float, yaw: float = math.nan) -> None:
        """Queue a velocity setpoint now and keep repeating it until replaced or stopped."""
        vx, vy, vz = (float(c) for c in v_ned)
        mask = VELOCITY_MASK if math.isnan(yaw) else VELOCITY_YAW_MASK
        self._sp_msg = self._mav.set_position_target_local_ned_encode(
            int(now * 1000) & 0xFFFFFFFF, self.sysid, self.compid, mavlink.MAV_FRAME_LOCAL_NED,
            mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0.0 if math.isnan(yaw) else yaw, 0)
        self.streaming = True
        self._emit_setpoint(now)

    def stop_stream(self) -> None:
        self.streaming = False
        self._sp_next = math.inf

    def _emit_setpoint(self, now: float) -> None:
        if self._sp_msg is not None:
            self._out.append(self._sp_msg)
            self.counters.setpoints += 1
            self._sp_next = now + self._sp_interval

    # --- timers and output ------------------------------------------------------------

    def next_timer(self) -> float:
        t = min((pc.deadline for pc in self._pending.values()), default=math.inf)
        return min(t, self._sp_next) if self.streaming else t

    def handle_timer(self, now: float) -> None:
        for cmd, pc in list(self._pending.items()):
            if now >= pc.deadline:
                if pc.attempts > pc.retries:
                    del self._pending[cmd]
                    self.counters.command_timeouts += 1
                    pc._finish(None, CommandTimeout(
                        self.sysid, cmd, f"not acknowledged after {pc.attempts} tries"))
                else:
                    self.counters.command_retries += 1
                    self._send_command(pc, now)
        if self.streaming and now >= self._sp_next:
            due = self._sp_next
            self._emit_setpoint(now)
            # Keep the cadence when the timer runs late by less than a period.
            if now - due < self._sp_interval:
                self._sp_next = due + self._sp_interval

    def messages_to_send(self) -> list[mavlink.MAVLink_message]:
        out, self._out = self._out, []
        self.counters.tx_messages += len(out)
        return out

    def fail_pending(self, why: str) -> None:
        for cmd, pc in list(self._pending.items()):
            del self._pending[cmd]
            pc._finish(None, CommandFailed(self.sysid, cmd, why))


class Station:
    """All vehicle links of one ground station, and its own heartbeat."""

    def __init__(self, mav: mavlink.MAVLink, *, heartbeat_rate: float = 1.0, **link_options):
        self._mav = mav
        self.links: dict[int, VehicleLink] = {}
        self._link_options = link_options
        self._hb_interval = 1.0 / heartbeat_rate
        self._hb_next = -math.inf
        self.unknown_systems: dict[int, int] = {}
        self.expected: set[int] | None = None
        """If set, only these system ids get links; others are counted in unknown_systems."""
        self.view: FleetView | None = None

    def link(self, sysid: int) -> VehicleLink:
        lk = self.links.get(sysid)
        if lk is None:
            lk = self.links[sysid] = VehicleLink(sysid, self._mav, **self._link_options)
            if self.view is not None and sysid in self.view.index:
                lk.view = (self.view, self.view.index[sysid])
        return lk

    def expect(self, sysids: list[int]) -> FleetView:
        """Serve only these system ids (others are counted), with their telemetry as arrays."""
        self.expected = set(sysids)
        self.view = FleetView(sysids)
        for s in sysids:
            self.link(s).view = (self.view, self.view.index[s])
        return self.view

    def receive(self, msg: mavlink.MAVLink_message, now: float) -> VehicleLink | None:
        sysid = msg.get_srcSystem()
        if sysid == GCS_SYSTEM_ID or msg.get_srcComponent() != 1:
            return None  # other ground stations, companions, cameras
        if self.expected is not None and sysid not in self.expected:
            self.unknown_systems[sysid] = self.unknown_systems.get(sysid, 0) + 1
            return None
        lk = self.link(sysid)
        lk.receive(msg, now)
        return lk

    def next_timer(self) -> float:
        return min([self._hb_next, *(lk.next_timer() for lk in self.links.values())])

    def handle_timer(self, now: float) -> None:
        for lk in self.links.values():
            lk.handle_timer(now)

    def messages_to_send(self, now: float) -> list[tuple[mavlink.MAVLink_message, int | None]]:
        """Due messages, each with its target system id (None: every connection)."""
        out: list[tuple[mavlink.MAVLink_message, int | None]] = []
        if now >= self._hb_next:
            out.append((self._mav.heartbeat_encode(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE), None))
            self._hb_next = now + self._hb_interval
        for sysid, lk in self.links.items():
            out.extend((m, sysid) for m in lk.messages_to_send())
        return out
