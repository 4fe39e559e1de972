"""The ground side of MAVLink, sans I/O: one ``VehicleLink`` per system id, in a ``Station``.

The station takes decoded messages and ``now`` and hands back messages to send (each with
the system id it is meant for, or ``None`` for every connection), what happened
(``next_event()``: the typed records of ``commander.link.events``) and when it next wants
``handle_timer`` (``get_timer()``). It owns the ground station heartbeat (1 Hz, system
255, component 190, MAV_TYPE_GCS) and notices vehicles that fall silent; each vehicle
link owns that vehicle's telemetry (with receive times), the command protocol
(COMMAND_LONG with retries and an incrementing ``confirmation``, ACKs matched by command
and sender, timeouts, typed errors), the offboard setpoint stream, and TIMESYNC: with a
``timesync_interval`` each heard vehicle is asked for its clock that often
(``commander.link.timesync``: round trip, clock offset), and the vehicle's own TIMESYNC
requests are answered as a ground station must (``tc1`` = commander time [ns], ``ts1``
echoed). ``FleetView.latency`` turns that into each vehicle's data age and uplink delay.
Parameters are read by name (PARAM_REQUEST_READ); the PARAM_VALUE answers, decoded by
``commander.link.params``, are kept per vehicle in ``Telemetry.params``.

Nothing here touches a socket, reads a clock or calls back into its driver;
``commander.link.transport`` does the I/O and takes the events.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field
from operator import attrgetter
from typing import NamedTuple

import numpy as np

from ..dialect.codec import mavlink
from ..dialect.constants import (
    ACCEPTED,
    AUTOPILOT_COMPONENT_ID,
    FORCE_DISARM_MAGIC,
    GCS_SYSTEM_ID,
    IN_PROGRESS,
    PREARM,
    TM_ACCEL,
    TM_POS,
    TM_YAW,
    TM_YAW_RATE,
)
from ..dialect.geodesy import GeoPoint
from ..dialect.px4 import MODE_IDS, mode_name
from .errors import (
    RESULT_ERRORS,
    CommandDenied,
    CommandError,
    CommandFailed,
    CommandTemporarilyRejected,
    CommandTimeout,
    CommandUnsupported,
)
from .events import (
    ArmedChanged,
    CommandFinished,
    LandedStateChanged,
    LinkEvent,
    ModeChanged,
    RouteChanged,
    SecondSource,
    StatusText,
    TimesyncUnanswered,
    VehicleHeard,
    VehicleRebooted,
    VehicleReturned,
    VehicleStale,
)
from .ids import NETWORK_STRIDE, split_vehicle_id, vehicle_id, vehicle_list, vehicle_name
from .pacing import INITIAL_WINDOW, RTO_MAX, Pacer
from .params import decode_param_value, encode_param_id
from .timesync import TimeSync, ns

__all__ = [
    "NETWORK_STRIDE", "VELOCITY_MASK", "VELOCITY_YAW_MASK", "CommandDenied", "CommandError",
    "CommandFailed", "CommandTemporarilyRejected", "CommandTimeout", "CommandUnsupported",
    "FleetView", "LinkCounters", "PendingCommand", "Setpoint", "Station", "Telemetry",
    "TimeSync", "VehicleClock", "VehicleLink", "describe_source", "split_vehicle_id",
    "vehicle_id", "vehicle_list", "vehicle_name",
]
"""The link's own names, and the command errors it raises (defined in ``.errors``)."""

VELOCITY_MASK = TM_POS | TM_ACCEL | TM_YAW | TM_YAW_RATE
"""SET_POSITION_TARGET_LOCAL_NED type_mask: velocity only (ignore position, accel, yaw,
yaw rate): the vehicle keeps its heading."""
VELOCITY_YAW_MASK = TM_POS | TM_ACCEL | TM_YAW_RATE
"""Velocity plus an absolute yaw."""

ROUTE_TIMEOUT = 3.0
"""[s] silence of a vehicle's pinned route after which another route may take it over,
when the station has no finite ``stale_timeout`` to go by."""
REPIN_HEARTBEATS = 3
"""Heartbeats in a row, none more than ``REPIN_GAP`` apart, that a new route must show."""
REPIN_GAP = 2.0
"""[s] PX4 sends its heartbeat at 1 Hz; a longer gap restarts the new route's count."""
MAX_SOURCES = 8
"""Other routes remembered (counted and reported) per vehicle; more are only counted."""
MAX_LEAD = 1.0
"""[s] how far a time_boot_ms may run ahead of the vehicle clock as the commander's
receive clock predicts it; samples further ahead are dropped."""
CLOCK_WARMUP = 1.0
"""[s] of receive time after a vehicle's first timed sample during which its clock offset
is still being learnt and ``MAX_LEAD`` is not applied."""
QUEUED_COMMANDS = frozenset({mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                             mavlink.MAV_CMD_REQUEST_MESSAGE})
"""Commands asked about several messages in a row (their first parameter). A COMMAND_ACK
names only the command, so one of a kind is in flight per vehicle: a request about another
message waits its turn (and gets its retries) instead of superseding the one in flight; a
second request about the same message still supersedes the first."""
URGENT_COMMANDS = frozenset({mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                             mavlink.MAV_CMD_DO_SET_MODE})
"""Commands that never wait for the station's window (``commander.link.pacing``): they
bring a vehicle down or hold it; so does a disarm (COMPONENT_ARM_DISARM with param1 0)."""


def is_urgent(req: object) -> bool:
    if not isinstance(req, PendingCommand):
        return False
    return req.command in URGENT_COMMANDS or (
        req.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and req.params[0] == 0.0)


REBOOT_BACK = 2.0
"""[s] a time_boot_ms this much older than the newest accepted is a restart candidate,
not a reordered datagram."""


_FINITE_FIELDS = {
    "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vy", "vz"),
    "ATTITUDE": ("roll", "pitch", "yaw"),
    "HOME_POSITION": ("x", "y", "z"),
}
"""Float fields that must be finite for a message to be believed (PX4 never sends NaN in
them; a NaN position would poison the fleet's arrays and every tick after)."""


_FINITE_GETTERS = {name: attrgetter(*fields) for name, fields in _FINITE_FIELDS.items()}


def describe_source(source: Hashable) -> str:
    """A route as people write it: ``host:port`` for a UDP address, else its text."""
    if isinstance(source, tuple) and len(source) >= 2 and isinstance(source[1], int):
        return f"{source[0]}:{source[1]}"
    return str(source)


# --- state ------------------------------------------------------------------------------


RETRY_BACKOFF = 2.0
"""A command's wait for its ACK grows by this factor with each retry (``_send_command``)."""
RETRY_WAIT_MAX = 2.0
"""[s] The longest wait between two tries of a command (or its own timeout, if longer).
With the defaults (0.5 s, 4 retries) a command is given up after 0.5 + 1 + 2 + 2 + 2 =
7.5 s. A fixed 0.5 s gave 2.5 s: at 1,000 vehicles a commander that fell seconds behind
its sockets while connecting retried every command every half second, each retry
answered by another ACK to read, and all 1,000 arm commands ran out of tries although
every vehicle had armed."""
@dataclass
class Telemetry:
    """What the ground knows of one vehicle; every group carries its receive time [s]."""

    position_ned: tuple[float, float, float] = (math.nan,) * 3
    """Local NED position [m] (the vehicle's own frame) of the last LOCAL_POSITION_NED
    (``position`` as an array)."""
    velocity_ned: tuple[float, float, float] = (math.nan,) * 3
    """[m/s] NED (``velocity`` as an array)."""
    t_position: float = -math.inf
    boot_position: float = math.nan
    """time_boot_ms of that LOCAL_POSITION_NED [s, vehicle clock]: when it was measured."""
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
    home_geo: GeoPoint | None = None
    home_local: np.ndarray | None = None
    t_home: float = -math.inf
    origin: GeoPoint | None = None
    t_origin: float = -math.inf
    statustext: deque = field(default_factory=lambda: deque(maxlen=50))
    """(time, severity, text) of the vehicle's STATUSTEXT messages."""
    sensors: tuple[int, int, int] | None = None
    """SYS_STATUS (present, enabled, health) bit sets, once heard."""
    horizontal_accuracy: float = math.nan
    """ESTIMATOR_STATUS ``pos_horiz_accuracy`` [m]: the autopilot's own 1-STD horizontal
    accuracy of the position it reports (PX4's EKF2: the root of the north and east
    position variances); NaN until heard."""
    vertical_accuracy: float = math.nan
    """ESTIMATOR_STATUS ``pos_vert_accuracy`` [m], NaN until heard."""
    estimator_flags: int = 0
    """ESTIMATOR_STATUS ``flags`` (ESTIMATOR_STATUS_FLAGS) of the last report."""
    t_estimator: float = -math.inf
    params: dict[str, float] = field(default_factory=dict)
    """The vehicle's parameters as its PARAM_VALUE messages gave them, name -> value
    (integers decoded from PX4's bytewise wire form): the last value of each name heard,
    asked for or not (PX4 also sends one when a parameter changes)."""
    t_params: dict[str, float] = field(default_factory=dict)
    """Receive time [s] of each of ``params``."""

    @property
    def position(self) -> np.ndarray:
        """Local NED position [m], (3,) (a new array: the last sample's values)."""
        return np.array(self.position_ned)

    @property
    def velocity(self) -> np.ndarray:
        """NED velocity [m/s], (3,)."""
        return np.array(self.velocity_ned)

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
        if not present & PREARM and self.autopilot != mavlink.MAV_AUTOPILOT_PX4:
            return None
        return bool(health & PREARM)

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

    def frame_origin(self) -> tuple[GeoPoint, float] | None:
        """(geographic origin of the local frame, home height in the local frame), if known.

        GPS_GLOBAL_ORIGIN is preferred; HOME_POSITION gives the same thing through its
        geographic and local coordinates together.
        """
        if self.home_local is None or self.home_geo is None:
            return None
        if self.origin is not None:
            return self.origin, float(self.home_local[2])
        h = self.home_local
        return self.home_geo.offset(-h[0], -h[1], -float(h[2])), float(h[2])


@dataclass
class PendingCommand:
    """One command in flight; ``done`` once ACKed, refused or timed out (the station then
    queues a :class:`~commander.link.events.CommandFinished`)."""

    sysid: int
    command: int
    params: tuple[float, ...]
    timeout: float
    retries: int
    attempts: int = 0
    deadline: float = math.inf
    """[s] when the answer is given up on and the command retried (inf until sent)."""
    done: bool = False
    result: int | None = None
    error: CommandError | None = None
    slot: bool = False
    """Holds a place in the station's window (``commander.link.pacing``)."""
    t_last: float = math.nan
    """[s] when it was last sent."""
    base: float = math.nan
    """[s] the wait for the first try's answer, which the retries' waits grow from."""


@dataclass
class ParamRead:
    """One PARAM_REQUEST_READ waiting for its PARAM_VALUE (or its deadline)."""

    sysid: int
    name: str
    attempts: int = 0
    deadline: float = math.inf
    done: bool = False
    slot: bool = False
    t_last: float = math.nan


@dataclass
class LinkCounters:
    rx_messages: int = 0
    tx_messages: int = 0
    commands: int = 0
    command_retries: int = 0
    command_timeouts: int = 0
    setpoints: int = 0
    rx_second_source: int = 0
    """Frames claiming this system id from another route than its pinned one (dropped)."""
    rx_out_of_order: int = 0
    """Timed samples older than the newest of their kind (dropped)."""
    rx_ahead: int = 0
    """Timed samples too far ahead of the receive clock (dropped)."""
    rx_non_finite: int = 0
    """Samples with a NaN or infinite position, velocity or attitude (dropped)."""
    clock_resyncs: int = 0
    """Times the vehicle clock's offset was re-learnt from a steady stream ahead of it."""
    rx_lost: int = 0
    """Messages missing from the vehicle's sequence numbers (MAVProxy's link loss)."""
    param_requests: int = 0
    """PARAM_REQUEST_READ sent."""
    param_values: int = 0
    """PARAM_VALUE taken into ``Telemetry.params``."""
    rx_bad_params: int = 0
    """PARAM_VALUE without a usable name or value (ignored)."""


class VehicleClock:
    """One vehicle's time_boot_ms against the commander's receive clock: orders its samples.

    A sample older than the newest of its kind is a reordered datagram and is dropped. The
    newest cannot be pushed into the future by one bad sample: once the clock offset is
    learnt (``offset``, the least ``now - time_boot`` seen, i.e. the least-delayed sample)
    a sample more than ``MAX_LEAD`` ahead of ``now - offset`` is dropped and moves nothing,
    so the genuine stream goes on. A restart is told from reordering by its size: samples
    more than ``REBOOT_BACK`` older than the newest, consistent with one another, with a
    heartbeat in between, start the clock afresh (``REBOOTED``). The same rule recovers a
    clock that a sender on the vehicle's own route pushed ahead in small steps: the genuine
    samples then look like a restart, and after a heartbeat they are believed again. Its
    mirror image re-learns an offset learnt wrong: samples all further ahead than
    ``MAX_LEAD`` by the same amount, with a heartbeat in between (the vehicle's clock was
    lagging while the offset was learnt, as an emulator does under load) are a steady
    stream, not a stray sample, and the clock follows them (``RESYNCED``).
    """

    ACCEPTED, LATE, AHEAD, REWOUND, REBOOTED, RESYNCED = (
        "accepted", "late", "ahead", "rewound", "rebooted", "resynced")

    def __init__(self) -> None:
        self.newest: dict[str, int] = {}
        """Newest accepted time_boot_ms [ms] by message type."""
        self.offset = math.inf
        """[s] least (receive time - time_boot) of the accepted samples."""
        self.t_first = math.inf
        """Receive time [s] of the first accepted sample on this clock."""
        self._rewind: tuple[float, bool] | None = None
        """(offset [s] of the much older samples, a heartbeat came since), while a restart
        is suspected."""

    def heartbeat(self) -> None:
        if self._rewind is not None:
            self._rewind = (self._rewind[0], True)

    def admit(self, name: str, boot_ms: int, now: float) -> str:
        """What to do with a sample of type ``name`` stamped ``boot_ms``, received ``now``."""
        off = now - boot_ms / 1000.0
        newest = self.newest.get(name)
        if newest is not None and boot_ms < newest:
            if newest - boot_ms <= REBOOT_BACK * 1000.0:
                return self.LATE
            return self._relearn(name, boot_ms, now, off, self.REBOOTED, self.REWOUND)
        if now - self.t_first > CLOCK_WARMUP and off < self.offset - MAX_LEAD:
            return self._relearn(name, boot_ms, now, off, self.RESYNCED, self.AHEAD)
        self.newest[name] = boot_ms
        self.offset = min(self.offset, off)
        self.t_first = min(self.t_first, now)
        self._rewind = None
        return self.ACCEPTED

    def _relearn(self, name: str, boot_ms: int, now: float, off: float, adopted: str,
                 held: str) -> str:
        """A sample off the learnt clock: adopt its offset if a heartbeat has confirmed the
        same offset since it was first seen (``adopted``), else remember it (``held``)."""
        rw = self._rewind
        if rw is not None and rw[1] and abs(off - rw[0]) <= MAX_LEAD:
            self.newest, self.offset, self.t_first = {name: boot_ms}, off, now
            self._rewind = None
            return adopted
        if rw is None or abs(off - rw[0]) > MAX_LEAD:
            self._rewind = (off, False)
        return held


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
        self.boot_position = np.full(n, np.nan)
        """Its time_boot_ms [s, each vehicle's clock], (N,): when it was measured."""
        self.clock_offset = np.full(n, np.nan)
        """[s] commander time minus vehicle time by TIMESYNC, (N,); NaN while unknown."""
        self.rtt = np.full(n, np.nan)
        self.clock_drift = np.zeros(n)
        """[s/s] rate of change of ``clock_offset`` (TIMESYNC), (N,)."""
        self.clock_ref = np.zeros(n)
        """[s] commander time at which ``clock_offset`` holds, (N,)."""
        """[s] round trip by TIMESYNC (lower quartile of the recent answers, see
        ``commander.link.timesync``), (N,); NaN while unknown."""
        self.armed = np.zeros(n, dtype=bool)
        self.custom_mode = np.zeros(n, dtype=np.int64)
        self.battery = np.full(n, np.nan)
        """Remaining charge [0..1], (N,)."""
        self.landed_state = np.zeros(n, dtype=np.int64)
        """MAV_LANDED_STATE of the last EXTENDED_SYS_STATE (0: undefined), (N,)."""
        self.horizontal_accuracy = np.full(n, np.nan)
        """[m] each autopilot's own 1-STD horizontal accuracy of its position (the last
        ESTIMATOR_STATUS ``pos_horiz_accuracy``), (N,); NaN while none was heard."""
        # Flat views of the position arrays: a link writes its row element by element, in
        # a fraction of what a numpy row assignment costs per message.
        self._flat = (memoryview(self.position).cast("B").cast("d"),
                      memoryview(self.velocity).cast("B").cast("d"),
                      memoryview(self.t_position), memoryview(self.boot_position))

    def put_position(self, i: int, x: float, y: float, z: float, vx: float, vy: float,
                     vz: float, t: float, boot: float) -> None:
        """Row ``i``'s LOCAL_POSITION_NED: position, velocity, receive time, time_boot [s]."""
        p, v, tp, bp = self._flat
        j = 3 * i
        p[j] = x
        p[j + 1] = y
        p[j + 2] = z
        v[j] = vx
        v[j + 1] = vy
        v[j + 2] = vz
        tp[i] = t
        bp[i] = boot

    def latency(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """(age, uplink) [s], (N,) each, at commander time ``now``.

        ``age``: how old each vehicle's newest position is, ``now`` minus the instant the
        vehicle measured it (its time_boot_ms on the commander's clock through the TIMESYNC
        offset), never less than the time since it was received (a sample is measured
        before it arrives; the bound holds against an offset off by the links' asymmetry).
        Without a TIMESYNC offset, the time since it was received; inf if none was.
        ``uplink``: the one-way delay of a setpoint sent now, half the round trip; 0
        without TIMESYNC (unknown).
        """
        received = now - self.t_position
        d = self.clock_drift  # offset(t) = offset + d (t - ref): solve t = boot + offset(t)
        measured = (self.boot_position + self.clock_offset - d * self.clock_ref) / (1.0 - d)
        with np.errstate(invalid="ignore"):
            age = np.where(np.isfinite(measured), now - measured, received)
            age = np.maximum(age, received)
        uplink = np.where(np.isfinite(self.rtt), 0.5 * self.rtt, 0.0)
        return age, uplink


class Setpoint(NamedTuple):
    """A velocity setpoint as SET_POSITION_TARGET_LOCAL_NED carries it (MAV_FRAME_LOCAL_NED,
    no position, acceleration or yaw rate)."""

    time_ms: int
    target: int
    compid: int
    mask: int
    vx: float
    vy: float
    vz: float
    yaw: float


class VehicleLink:
    """Ground-side state machine of one vehicle."""

    view: tuple[FleetView, int] | None = None
    """(fleet view, row) this link also writes its telemetry into, if any."""
    pacer: Pacer | None = None
    """The station's window of requests in flight (``commander.link.pacing``), shared by
    its links; None (a link on its own): every request goes out at once."""

    def __init__(self, sysid: int, mav: mavlink.MAVLink, *,
                 compid: int = AUTOPILOT_COMPONENT_ID, command_timeout: float = 0.5,
                 command_retries: int = 4, setpoint_rate: float = 20.0,
                 timesync_interval: float | None = None,
                 events: deque[LinkEvent] | None = None):
        """``events``: where this link queues what happened (the station's queue);
        ``timesync_interval`` [s]: ask the vehicle for its clock by TIMESYNC this often
        once it is heard (None: never; its own requests are answered either way)."""
        self.sysid = sysid
        """The vehicle id (``vehicle_id``): its system id on network 0, plus
        ``NETWORK_STRIDE`` times the network index on the others."""
        self.target = sysid % NETWORK_STRIDE
        """The system id on the wire (target_system of what is sent to it)."""
        self.network = sysid // NETWORK_STRIDE
        self.compid = compid
        self._mav = mav
        self.events: deque[LinkEvent] = deque() if events is None else events
        self.telemetry = Telemetry()
        self.t_heard = -math.inf
        """Receive time of the last message of any kind [s]."""
        self.stale = False
        """Silent for the station's ``stale_timeout`` (until heard again)."""
        self.source: Hashable | None = None
        """The route (sender address) this vehicle was discovered on: the only one believed."""
        self.other_sources: dict[Hashable, int] = {}
        """Frames dropped per other route (the first ``MAX_SOURCES`` routes)."""
        self._candidates: dict[Hashable, tuple[int, float]] = {}
        """Other routes' (heartbeats in a row, time of the last), for a route change."""
        self.clock = VehicleClock()
        self.counters = LinkCounters()
        self._rx_seq = -1
        self.command_timeout = command_timeout
        self.command_retries = command_retries
        self._pending: dict[int, PendingCommand] = {}
        self._queued: dict[int, deque[PendingCommand]] = {}
        """Per command of ``QUEUED_COMMANDS``: the requests waiting for the one in flight."""
        self._out: list[mavlink.MAVLink_message | Setpoint] = []
        """What waits to go out: messages, and the setpoint as its fields (``Setpoint``)."""
        self._sp: Setpoint | None = None
        self._sp_msg: tuple[Setpoint, mavlink.MAVLink_message] | None = None
        """The message of a setpoint, once one was wanted (``messages_to_send``)."""
        self._sp_interval = 1.0 / setpoint_rate
        self._sp_next = math.inf
        self.streaming = False
        self.timesync = TimeSync()
        self.timesync_interval = timesync_interval
        self._ts_next = math.inf
        self._ts_reported = False
        self._text_chunks: dict[int, dict[int, str]] = {}
        self.params_asked: dict[str, float] = {}
        """When each parameter was last asked for [s]."""
        self._param_reads: dict[str, ParamRead] = {}
        """Parameter reads waiting for their value, sent or waiting for the window."""
        self.backoff = 1.0
        """Factor on the first wait for an answer (``_first_wait``) while this vehicle
        leaves requests unanswered: doubled by each, back to 1 by an answer to a first
        try (``commander.link.pacing``)."""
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
            "TIMESYNC": self._on_timesync,
            "ESTIMATOR_STATUS": self._on_estimator_status,
            "PARAM_VALUE": self._on_param_value,
        }

    # --- input ------------------------------------------------------------------------

    def admit(self, msg: mavlink.MAVLink_message, source: Hashable, now: float,
              route_timeout: float) -> bool:
        """Whether a frame claiming this system id from ``source`` is believed.

        The vehicle is pinned to the route its first frame came on; frames from any other
        route are dropped, counted, and reported once per route (:class:`SecondSource`).
        A vehicle that really moved (it restarted on a new port, a radio was swapped)
        gets its new route when both hold: the pinned route has been silent for more than
        ``route_timeout``, and the new one has sent ``REPIN_HEARTBEATS`` autopilot
        heartbeats in a row, none more than ``REPIN_GAP`` apart (:class:`RouteChanged`).
        While the old route still talks nothing moves, so a forger on another address
        cannot take a live vehicle; one that speaks before the vehicle does, or that can
        spoof the vehicle's own address, is beyond what an unsigned link can tell apart.
        """
        if self.source is None or source == self.source:
            self.source = source
            return True
        self.counters.rx_second_source += 1
        seen = self.other_sources.get(source)
        if seen is not None:
            self.other_sources[source] = seen + 1
        elif len(self.other_sources) < MAX_SOURCES:
            self.other_sources[source] = 1
            self.events.append(SecondSource(self.sysid, describe_source(source), now))
        if msg.get_type() != "HEARTBEAT" or msg.type == mavlink.MAV_TYPE_GCS:
            return False
        count, last = self._candidates.pop(source, (0, -math.inf))
        count = count + 1 if now - last <= REPIN_GAP else 1
        if count >= REPIN_HEARTBEATS and now - self.t_heard > route_timeout:
            self.events.append(RouteChanged(self.sysid, describe_source(self.source),
                                            describe_source(source), now))
            self.source = source
            self._candidates.clear()
            self.other_sources.pop(source, None)
            return True
        if len(self._candidates) >= MAX_SOURCES:
            self._candidates.pop(next(iter(self._candidates)))
        self._candidates[source] = (count, now)
        return False

    def receive(self, msg: mavlink.MAVLink_message, now: float) -> None:
        self.counters.rx_messages += 1
        seq = msg.get_seq()
        if self._rx_seq >= 0:
            self.counters.rx_lost += (seq - self._rx_seq - 1) & 0xFF
        self._rx_seq = seq
        if self.t_heard == -math.inf:
            self.events.append(VehicleHeard(self.sysid, now))
            if self.timesync_interval is not None:
                self._ts_next = now  # the first request goes out at once
        elif self.stale:
            self.events.append(VehicleReturned(self.sysid, now - self.t_heard, now))
        self.stale = False
        self.t_heard = now
        name = msg.get_type()
        if not self._believable(name, msg, now):
            return
        handler = self._handlers.get(name)
        if handler is not None:
            handler(msg, now)

    def take_position(self, seq: int, fields: tuple, now: float) -> None:
        """One LOCAL_POSITION_NED as ``receive`` takes it, from its fields in wire order
        (time_boot_ms, x, y, z, vx, vy, vz) instead of a message object: the lean lane of
        the commonest message (``Station.take_position``), for a vehicle heard before and
        not stale, so that no event is due."""
        c = self.counters
        c.rx_messages += 1
        if self._rx_seq >= 0:
            c.rx_lost += (seq - self._rx_seq - 1) & 0xFF
        self._rx_seq = seq
        self.t_heard = now
        boot, x, y, z, vx, vy, vz = fields
        isfinite = math.isfinite
        if not (isfinite(x) and isfinite(y) and isfinite(z) and isfinite(vx)
                and isfinite(vy) and isfinite(vz)):
            c.rx_non_finite += 1
            return
        if self._in_time("LOCAL_POSITION_NED", boot, now):
            self._store_position(boot, x, y, z, vx, vy, vz, now)

    def _store_position(self, boot: int, x: float, y: float, z: float, vx: float, vy: float,
                        vz: float, now: float) -> None:
        t = self.telemetry
        t.position_ned = (x, y, z)
        t.velocity_ned = (vx, vy, vz)
        t.t_position = now
        t.boot_position = boot / 1000.0
        if self.view is not None:
            v, i = self.view
            v.put_position(i, x, y, z, vx, vy, vz, now, t.boot_position)

    def _believable(self, name: str, msg: mavlink.MAVLink_message, now: float) -> bool:
        """Finite values, and in time order on the vehicle's clock (``VehicleClock``)."""
        fields = _FINITE_GETTERS.get(name)
        if fields is not None and not all(map(math.isfinite, fields(msg))):
            self.counters.rx_non_finite += 1
            return False
        if name == "HEARTBEAT":
            self.clock.heartbeat()
            return True
        boot = getattr(msg, "time_boot_ms", None)
        if boot is None:
            return True
        return self._in_time(name, boot, now)

    def _in_time(self, name: str, boot: int, now: float) -> bool:
        """Whether a sample of type ``name`` stamped ``boot`` [ms] is in time order on the
        vehicle's clock (``VehicleClock.admit``), with what its verdict implies."""
        before = self.clock.newest  # a restart replaces this dict, it does not change it
        verdict = self.clock.admit(name, boot, now)
        if verdict == VehicleClock.ACCEPTED:
            return True
        if verdict == VehicleClock.REBOOTED:
            newest = max(before.values(), default=0)
            self.events.append(VehicleRebooted(self.sysid, newest, boot, now))
            self.timesync.reset()  # its clock began again: the offset is void
            self._publish_timesync()
        elif verdict == VehicleClock.RESYNCED:
            self.counters.clock_resyncs += 1
        elif verdict == VehicleClock.AHEAD:
            self.counters.rx_ahead += 1
            return False
        else:
            self.counters.rx_out_of_order += 1
            return False
        return True

    def _on_heartbeat(self, msg, now: float) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            return
        t = self.telemetry
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = mode_name(msg.custom_mode)
        if armed != t.armed or t.t_heartbeat == -math.inf:
            self.events.append(ArmedChanged(self.sysid, armed, now))
        if mode != t.mode:
            self.events.append(ModeChanged(self.sysid, t.mode, mode, now))
        t.armed = armed
        t.custom_mode = msg.custom_mode
        t.mode = mode
        t.system_status = msg.system_status
        t.autopilot = msg.autopilot
        t.t_heartbeat = now
        if self.view is not None:
            v, i = self.view
            v.armed[i] = t.armed
            v.custom_mode[i] = msg.custom_mode

    def _on_local_position(self, msg, now: float) -> None:
        self._store_position(msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz,
                             now)

    def _on_attitude(self, msg, now: float) -> None:
        self.telemetry.attitude = (msg.roll, msg.pitch, msg.yaw)
        self.telemetry.t_attitude = now

    def _on_extended_sys_state(self, msg, now: float) -> None:
        if msg.landed_state != self.telemetry.landed_state:
            self.events.append(LandedStateChanged(self.sysid, self.telemetry.landed_state,
                                                  msg.landed_state, now))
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

    def _on_estimator_status(self, msg, now: float) -> None:
        t = self.telemetry
        h, v = float(msg.pos_horiz_accuracy), float(msg.pos_vert_accuracy)
        # A negative, infinite or NaN accuracy says nothing: the last one stands.
        if math.isfinite(h) and h >= 0.0:
            t.horizontal_accuracy = h
            if self.view is not None:
                self.view[0].horizontal_accuracy[self.view[1]] = h
        if math.isfinite(v) and v >= 0.0:
            t.vertical_accuracy = v
        t.estimator_flags = int(msg.flags)
        t.t_estimator = now

    def _on_param_value(self, msg, now: float) -> None:
        got = decode_param_value(msg)
        if got is None:
            self.counters.rx_bad_params += 1
            return
        name, value = got
        self.telemetry.params[name] = value
        self.telemetry.t_params[name] = now
        self.counters.param_values += 1
        if self._param_reads:
            self._end_param_read(name, now, answered=True)

    def _on_global_position(self, msg, now: float) -> None:
        self.telemetry.global_position = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                                          msg.relative_alt * 1e-3)
        self.telemetry.t_global = now

    def _on_home_position(self, msg, now: float) -> None:
        t = self.telemetry
        t.home_geo = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        t.home_local = np.array([msg.x, msg.y, msg.z])
        t.t_home = now

    def _on_gps_global_origin(self, msg, now: float) -> None:
        self.telemetry.origin = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7,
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
        self.events.append(StatusText(self.sysid, msg.severity, text, now))

    def _on_command_ack(self, msg, now: float) -> None:
        if getattr(msg, "target_system", 0) not in (0, GCS_SYSTEM_ID):
            return  # an ACK for another ground station
        pc = self._pending.get(msg.command)
        if pc is None or pc.attempts == 0:
            return  # none in flight (one waiting for the window was not sent yet)
        if pc.attempts == 1:
            self.backoff = 1.0
        if msg.result == IN_PROGRESS:
            pc.deadline = now + max(self.command_timeout, 3.0)
            if self.pacer is not None:
                self.pacer.finish(pc, now, answered=True)  # answered; the rest takes long
            return
        del self._pending[msg.command]
        if msg.result == ACCEPTED:
            self._finish(pc, msg.result, None, now)
        else:
            err = RESULT_ERRORS.get(msg.result, CommandFailed)
            name = mavlink.enums["MAV_RESULT"][msg.result].name if \
                msg.result in mavlink.enums["MAV_RESULT"] else str(msg.result)
            self._finish(pc, msg.result, err(self.sysid, pc.command,
                                             f"refused: {name.removeprefix('MAV_RESULT_')}"),
                         now)
        self._next_queued(msg.command, now)

    def _on_timesync(self, msg, now: float) -> None:
        """A request of the vehicle's (``tc1 == 0``) is answered with the commander's clock
        and its stamp echoed, to the requester (MAVLink: target = the request's sender, where
        the dialect has the fields); an answer to one of ours moves the clock estimate."""
        target = getattr(msg, "target_system", 0)
        if msg.tc1 == 0:
            if target not in (0, GCS_SYSTEM_ID):
                return  # asked of another system
            reply = self._mav.timesync_encode(ns(now), msg.ts1)
            if hasattr(reply, "target_system"):
                reply.target_system, reply.target_component = self.target, self.compid
            self._out.append(reply)
            return
        if target not in (0, GCS_SYSTEM_ID):
            return  # an answer to another ground station
        if self.timesync.answer(msg.tc1, msg.ts1, now) is not None:
            self._publish_timesync()

    def _publish_timesync(self) -> None:
        if self.view is not None:
            v, i = self.view
            v.clock_offset[i] = self.timesync.offset
            v.clock_drift[i] = self.timesync.drift
            v.clock_ref[i] = self.timesync.t_ref
            v.rtt[i] = self.timesync.rtt

    def _send_timesync(self, now: float) -> None:
        ts1 = self.timesync.request(now)
        req = self._mav.timesync_encode(0, ts1)
        if hasattr(req, "target_system"):
            req.target_system, req.target_component = self.target, self.compid
        self._out.append(req)
        if self.timesync.silent and not self._ts_reported:
            self._ts_reported = True
            self.events.append(TimesyncUnanswered(self.sysid, self.timesync.requests, now))

    def _finish(self, pc: PendingCommand, result: int | None, error: CommandError | None,
                now: float) -> None:
        pc.done, pc.result, pc.error = True, result, error
        if self.pacer is not None:
            self.pacer.finish(pc, now, answered=result is not None)
        self.events.append(CommandFinished(self.sysid, pc.command, result, error, now))

    # --- commands ---------------------------------------------------------------------

    def command(self, command: int, *params: float, now: float,
                timeout: float | None = None) -> PendingCommand:
        """Send COMMAND_LONG; retried with ``confirmation`` + 1 until ACKed or out of tries."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        pc = PendingCommand(self.sysid, command, p, timeout or self.command_timeout,
                            self.command_retries)
        self.counters.commands += 1
        superseded = CommandFailed(self.sysid, command, "superseded by a new request")
        old = self._pending.get(command)
        if old is not None and command in QUEUED_COMMANDS and old.params[0] != p[0]:
            queue = self._queued.setdefault(command, deque())
            for k, waiting in enumerate(queue):
                if waiting.params[0] == p[0]:
                    del queue[k]
                    self._finish(waiting, None, superseded, now)
                    break
            queue.append(pc)
            return pc
        if old is not None:
            del self._pending[command]
            self._finish(old, None, superseded, now)
        self._pending[command] = pc
        self._submit(pc, now)
        return pc

    def _next_queued(self, command: int, now: float) -> None:
        """The command's next waiting request goes out once the one in flight is over."""
        queue = self._queued.get(command)
        if queue:
            pc = queue.popleft()
            self._pending[command] = pc
            self._submit(pc, now)

    def _submit(self, req: PendingCommand | ParamRead, now: float) -> None:
        """Send a new request now, or when the station's window has room for it (what
        lands, holds or disarms a vehicle: now, ``URGENT_COMMANDS``)."""
        if self.pacer is None or self.pacer.take(self, req, urgent=is_urgent(req),
                                                 low=isinstance(req, ParamRead)):
            self._start(req, now)

    def _start(self, req: PendingCommand | ParamRead, now: float) -> None:
        """A request's first send (``Pacer`` calls it for one that waited)."""
        if isinstance(req, ParamRead):
            self._send_param_read(req, now)
        else:
            self._send_command(req, now)

    def _first_wait(self, timeout: float) -> float:
        """[s] the wait for an answer to a first try: ``timeout``, or the station's
        measured round trip with its spread if that is longer (``Pacer.rto``), times this
        vehicle's ``backoff``, at most ``RTO_MAX`` (or ``timeout``). Without a station's
        pacer: ``timeout``."""
        if self.pacer is None:
            return timeout
        return max(timeout, min(RTO_MAX, self.pacer.rto(timeout) * self.backoff))

    def _unanswered(self, req: PendingCommand | ParamRead, now: float) -> None:
        """``req``'s wait ran out: this vehicle's next first waits are longer, and if it
        was heard since ``req`` went out (alive, the answer not come), the station's
        window is cut."""
        if self.pacer is None:
            return
        self.backoff = min(self.backoff * 2.0, 64.0)
        if self.t_heard > req.t_last:
            self.pacer.lost(req, now)

    def _send_command(self, pc: PendingCommand, now: float) -> None:
        self._out.append(self._mav.command_long_encode(
            self.target, self.compid, pc.command, min(pc.attempts, 255), *pc.params))
        pc.attempts += 1
        pc.t_last = now
        # Each retry waits twice as long as the one before (RETRY_BACKOFF), up to
        # RETRY_WAIT_MAX: a lost datagram is retried as soon as before, but a station or
        # link that has fallen behind is not flooded with retries and their answers. The
        # first wait follows the round trips measured (``_first_wait``).
        if pc.attempts == 1:
            pc.base = self._first_wait(pc.timeout)
        base = pc.base
        wait = base * RETRY_BACKOFF ** (pc.attempts - 1)
        pc.deadline = now + min(wait, max(base, RETRY_WAIT_MAX))

    def arm(self, now: float) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=now)

    def disarm(self, now: float, force: bool = False) -> PendingCommand:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                            FORCE_DISARM_MAGIC if force else 0, now=now)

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

    # --- parameters -------------------------------------------------------------------

    def request_params(self, names: Iterable[str], now: float) -> None:
        """Ask the vehicle for each named parameter (PARAM_REQUEST_READ by name,
        ``param_index`` -1); the answers land in ``telemetry.params``. A read waits its
        turn in the station's window and holds its place until the value comes or its
        wait (``_first_wait`` of the command timeout) runs out; a name already being read
        is not asked again. Unanswered requests are not retried here: the caller asks
        again for what ``missing_params`` names (``params_reading``: still being read)."""
        for name in names:
            if name in self._param_reads:
                continue
            req = self._param_reads[name] = ParamRead(self.sysid, name)
            self.params_asked[name] = now
            self._submit(req, now)

    def _send_param_read(self, req: ParamRead, now: float) -> None:
        self._out.append(self._mav.param_request_read_encode(
            self.target, self.compid, encode_param_id(req.name), -1))
        self.counters.param_requests += 1
        req.attempts += 1
        req.t_last = now
        req.deadline = now + self._first_wait(self.command_timeout)

    def params_reading(self, names: Iterable[str] | None = None) -> bool:
        """Some of ``names`` (None: any) is being read (sent, or waiting to be)."""
        if names is None:
            return bool(self._param_reads)
        return any(n in self._param_reads for n in names)

    def _end_param_read(self, name: str, now: float, answered: bool,
                        lost: bool = False) -> None:
        req = self._param_reads.pop(name, None)
        if req is None:
            return
        req.done = True
        if answered and req.attempts == 1:
            self.backoff = 1.0
        if lost:
            self._unanswered(req, now)
        if self.pacer is not None:
            self.pacer.finish(req, now, answered)

    def missing_params(self, names: Iterable[str], since: float = -math.inf) -> list[str]:
        """Those of ``names`` with no value received at or after ``since`` [s]."""
        t = self.telemetry.t_params
        return [n for n in names if n not in t or t[n] < since]

    # --- setpoints --------------------------------------------------------------------

    def set_velocity(self, v_ned: Iterable[float], now: float, yaw: float = math.nan) -> None:
        """Queue a velocity setpoint now and keep repeating it until replaced or stopped."""
        vx, vy, vz = (float(c) for c in v_ned)
        nan = math.isnan(yaw)
        self._sp = Setpoint(int(now * 1000) & 0xFFFFFFFF, self.target, self.compid,
                            VELOCITY_MASK if nan else VELOCITY_YAW_MASK, vx, vy, vz,
                            0.0 if nan else float(yaw))
        self.streaming = True
        self._emit_setpoint(now)

    def _set_velocity(self, time_ms: int, vx: float, vy: float, vz: float, now: float) -> None:
        """``set_velocity`` without a yaw, from Python floats (``Station.set_velocities``)."""
        self._sp = Setpoint(time_ms, self.target, self.compid, VELOCITY_MASK, vx, vy, vz, 0.0)
        self.streaming = True
        self._emit_setpoint(now)

    def stop_stream(self) -> None:
        self.streaming = False
        self._sp_next = math.inf

    def _emit_setpoint(self, now: float) -> None:
        if self._sp is not None:
            self._out.append(self._sp)
            self.counters.setpoints += 1
            self._sp_next = now + self._sp_interval

    # --- timers and output ------------------------------------------------------------

    @property
    def has_output(self) -> bool:
        """Messages wait to go out (an answer queued while taking a message)."""
        return bool(self._out)

    def next_timer(self) -> float:
        """When this link next needs ``handle_timer`` [s]; -inf (due at once) while
        messages wait to go out."""
        if self._out:
            return -math.inf
        t = min((pc.deadline for pc in self._pending.values()), default=math.inf)
        if self._param_reads:
            t = min(t, *(r.deadline for r in self._param_reads.values()))
        t = min(t, self._ts_next)
        return min(t, self._sp_next) if self.streaming else t

    def handle_timer(self, now: float) -> None:
        for cmd, pc in list(self._pending.items()):
            if now >= pc.deadline:
                self._unanswered(pc, now)
                if pc.attempts > pc.retries:
                    del self._pending[cmd]
                    self.counters.command_timeouts += 1
                    self._finish(pc, None, CommandTimeout(
                        self.sysid, cmd, f"not acknowledged after {pc.attempts} tries"), now)
                    self._next_queued(cmd, now)
                else:
                    self.counters.command_retries += 1
                    self._send_command(pc, now)
        if self._param_reads:
            for name in [n for n, r in self._param_reads.items() if now >= r.deadline]:
                self._end_param_read(name, now, answered=False, lost=True)
        if now >= self._ts_next:
            assert self.timesync_interval is not None
            due = self._ts_next
            self._send_timesync(now)
            # About once an interval: keep the cadence unless the timer ran a period late.
            self._ts_next = (due + self.timesync_interval
                             if now - due < self.timesync_interval
                             else now + self.timesync_interval)
        if self.streaming and now >= self._sp_next:
            due = self._sp_next
            self._emit_setpoint(now)
            # Keep the cadence when the timer runs late by less than a period.
            if now - due < self._sp_interval:
                self._sp_next = due + self._sp_interval

    def messages_to_send(self) -> list[mavlink.MAVLink_message]:
        out = self.output()
        for k, m in enumerate(out):
            if isinstance(m, Setpoint):
                out[k] = self._setpoint_message(m)
        return out

    def output(self) -> list[mavlink.MAVLink_message | Setpoint]:
        """``messages_to_send``, with the setpoints as their fields (``Setpoint``) for a
        caller that encodes a fleet's setpoints at once (``Codec.encode_setpoints``)."""
        out, self._out = self._out, []
        self.counters.tx_messages += len(out)
        return out

    def _setpoint_message(self, sp: Setpoint) -> mavlink.MAVLink_message:
        """The SET_POSITION_TARGET_LOCAL_NED of ``sp`` (built once per setpoint)."""
        if self._sp_msg is None or self._sp_msg[0] is not sp:
            self._sp_msg = (sp, self._mav.set_position_target_local_ned_encode(
                sp.time_ms, sp.target, sp.compid, mavlink.MAV_FRAME_LOCAL_NED, sp.mask, 0, 0,
                0, sp.vx, sp.vy, sp.vz, 0, 0, 0, sp.yaw, 0))
        return self._sp_msg[1]

    def fail_pending(self, why: str, now: float) -> None:
        for cmd, pc in list(self._pending.items()):
            del self._pending[cmd]
            self._finish(pc, None, CommandFailed(self.sysid, cmd, why), now)
        for cmd, queue in self._queued.items():
            while queue:
                self._finish(queue.popleft(), None, CommandFailed(self.sysid, cmd, why), now)
        for name in list(self._param_reads):
            self._end_param_read(name, now, answered=False)


class Station:
    """All vehicle links of one ground station, its own heartbeat, and who fell silent.

    The driver loop, as aioquic's: after ``receive`` or ``handle_timer``, send
    ``messages_to_send(now)``, take every ``next_event()``, and sleep until ``get_timer()``.
    """

    def __init__(self, mav: mavlink.MAVLink, *, heartbeat_rate: float = 1.0,
                 stale_timeout: float = math.inf, route_timeout: float | None = None,
                 command_window: int | None = INITIAL_WINDOW, **link_options):
        """``stale_timeout`` [s]: a vehicle heard from nothing for this long is reported
        :class:`~commander.link.events.VehicleStale` (inf: never). ``route_timeout`` [s]:
        silence of a vehicle's pinned route before another may take over (default: the
        stale timeout if finite, else ``ROUTE_TIMEOUT``; see ``VehicleLink.admit``).
        ``command_window``: the requests in flight at first across all vehicles, then paced
        to how fast they are answered (``commander.link.pacing``); None: every request
        goes out at once. ``link_options`` go to every ``VehicleLink`` (e.g.
        ``timesync_interval``)."""
        if route_timeout is None:
            route_timeout = stale_timeout if math.isfinite(stale_timeout) else ROUTE_TIMEOUT
        self.route_timeout = route_timeout
        self._mav = mav
        self.links: dict[int, VehicleLink] = {}
        self._events: deque[LinkEvent] = deque()
        self._link_options = link_options
        self._hb_interval = 1.0 / heartbeat_rate
        self._hb_next = -math.inf
        self.stale_timeout = stale_timeout
        self._stale_check = math.inf
        """Earliest time some heard vehicle can turn stale, as of the last check: messages
        only move a vehicle's own deadline later, so nothing is missed by not re-planning
        on every message."""
        self.unknown_systems: dict[int, int] = {}
        self.expected: set[int] | None = None
        """If set, only these system ids get links; others are counted in unknown_systems."""
        self.view: FleetView | None = None
        self.pacer: Pacer | None = Pacer(command_window) if command_window else None
        """The window of requests in flight across the links (``commander.link.pacing``)."""

    def link(self, sysid: int) -> VehicleLink:
        lk = self.links.get(sysid)
        if lk is None:
            lk = self.links[sysid] = VehicleLink(sysid, self._mav, events=self._events,
                                                 **self._link_options)
            lk.pacer = self.pacer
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

    def receive(self, msg: mavlink.MAVLink_message, now: float,
                source: Hashable | None = None, network: int = 0) -> VehicleLink | None:
        """Take one message; the vehicle link that took it, or None when it was not for us
        or not believed. ``source``: the route it came on (the sender's address); given,
        each vehicle is pinned to its first route (``VehicleLink.admit``). ``network``:
        the MAVLink network it came from (its system id is that network's; the link is the
        vehicle id's, ``vehicle_id``)."""
        sysid = msg.get_srcSystem()
        if sysid == GCS_SYSTEM_ID or msg.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
            return None  # other ground stations, companions, cameras
        if network:
            sysid += network * NETWORK_STRIDE
        if self.expected is not None and sysid not in self.expected:
            self.unknown_systems[sysid] = self.unknown_systems.get(sysid, 0) + 1
            return None
        lk = self.link(sysid)
        if source is not None and not lk.admit(msg, source, now, self.route_timeout):
            return None
        if lk.stale or lk.t_heard == -math.inf:
            self._stale_check = min(self._stale_check, now + self.stale_timeout)
        lk.receive(msg, now)
        return lk

    def take_position(self, sysid: int, compid: int, seq: int, fields: tuple, now: float,
                      source: Hashable, network: int = 0) -> VehicleLink | None:
        """The lean lane of ``receive`` for one LOCAL_POSITION_NED (``Codec.position_frame``
        gives its header and fields): the link that took it, exactly as ``receive`` would
        have, or None when it needs ``receive`` (a vehicle not heard yet, stale, not
        expected, from another route or component): then decode it and call ``receive``.
        Nothing is changed when None is returned."""
        if compid != AUTOPILOT_COMPONENT_ID or sysid == GCS_SYSTEM_ID:
            return None
        lk = self.links.get(sysid + network * NETWORK_STRIDE if network else sysid)
        if (lk is None or lk.stale or source is None or lk.source != source
                or lk.t_heard == -math.inf
                or (self.expected is not None and lk.sysid not in self.expected)):
            return None
        lk.take_position(seq, fields, now)
        return lk

    def set_velocities(self, vids: Iterable[int], v: np.ndarray, now: float) -> None:
        """``link(vid).set_velocity(v[k], now)`` for the k-th of ``vids``, each vehicle
        keeping its heading: the whole fleet's setpoints of a tick in one call."""
        time_ms = int(now * 1000) & 0xFFFFFFFF
        links = self.links
        for vid, (vx, vy, vz) in zip(vids, np.asarray(v, dtype=float).tolist(), strict=True):
            links[vid]._set_velocity(time_ms, vx, vy, vz, now)

    def next_event(self) -> LinkEvent | None:
        """The oldest event not taken yet, or None."""
        return self._events.popleft() if self._events else None

    def own_deadline(self) -> float:
        """When the station's own heartbeat or staleness check is next due [s] (``get_timer``
        without the vehicle links)."""
        return min(self._hb_next, self._stale_check)

    def get_timer(self) -> float:
        """When ``handle_timer`` is next due [s]: heartbeat, command retries and timeouts,
        setpoint repeats, staleness; inf if never."""
        return min([self._hb_next, self._stale_check,
                    *(lk.next_timer() for lk in self.links.values())])

    def handle_timer(self, now: float) -> None:
        for lk in self.links.values():
            lk.handle_timer(now)
        if now >= self._stale_check:
            self._check_stale(now)

    def _check_stale(self, now: float) -> None:
        nxt = math.inf
        for lk in self.links.values():
            if lk.stale or lk.t_heard == -math.inf:
                continue
            due = lk.t_heard + self.stale_timeout
            if now >= due:
                lk.stale = True
                self._events.append(VehicleStale(lk.sysid, lk.t_heard, now))
            else:
                nxt = min(nxt, due)
        self._stale_check = nxt

    def messages_to_send(self, now: float) -> list[tuple[mavlink.MAVLink_message, int | None]]:
        """Due messages, each with its target vehicle id (None: every connection)."""
        out = self._heartbeat(now)
        if self.pacer is not None:
            self.pacer.released.clear()  # every link's output is taken here
        for sysid, lk in self.links.items():
            out.extend((m, sysid) for m in lk.messages_to_send())
        return out

    def output(self, now: float) -> tuple[list[tuple[mavlink.MAVLink_message, int | None]],
                                          list[tuple[Setpoint, int]]]:
        """``messages_to_send`` with the setpoints apart: (messages with their target
        vehicle ids, (setpoint, vehicle id) pairs), each list in the order due, for a
        caller that encodes the fleet's setpoints at once (``Codec.encode_setpoints``)."""
        out = self._heartbeat(now)
        if self.pacer is not None:
            self.pacer.released.clear()  # every link's output is taken here
        sps: list[tuple[Setpoint, int]] = []
        for sysid, lk in self.links.items():
            if lk._out:
                for m in lk.output():
                    if isinstance(m, Setpoint):
                        sps.append((m, sysid))
                    else:
                        out.append((m, sysid))
        return out, sps

    def _heartbeat(self, now: float) -> list[tuple[mavlink.MAVLink_message, int | None]]:
        if now < self._hb_next:
            return []
        self._hb_next = now + self._hb_interval
        return [(self._mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, mavlink.MAV_STATE_ACTIVE), None)]
