"""A PX4-like autopilot as a sans-IO state machine, one per emulated vehicle.

The autopilot speaks MAVLink 2 the way PX4 does towards a ground station or an offboard
computer: heartbeats with PX4's ``custom_mode`` encoding, the command protocol with
COMMAND_ACK to the sender, the parameter protocol, offboard control with PX4's setpoint
timeouts and failsafe, and telemetry streams whose rates can be changed with
SET_MESSAGE_INTERVAL.

It does no I/O and reads no clock. The owner (``sitl.fleet``, or a test) feeds it:

- ``receive_datagram(data, addr, now)``: bytes from a peer; ``addr`` is an opaque token
  that comes back with the replies meant only for that peer;
- ``update(now, sense)``: the vehicle's sensed state, once per physics step;

and collects ``datagrams_to_send()``: ``(bytes, addr)`` pairs where ``addr is None``
means every peer (telemetry), and the setpoint for the physics (``setpoint()``).
``next_deadline()`` says when the autopilot next wants ``update`` for its streams.
Randomness (the land detector's delay) comes from the ``numpy.random.Generator`` the
owner passes in, so a seed repeats a run.

Positions handled here are in the vehicle's own local NED frame: its origin is where the
vehicle booted (as PX4's estimator), unless the fleet gives it another origin. They are
the vehicle's *estimate*: the fleet adds the estimator's height bias before ``update``
and removes it from the position setpoints (``sitl.estimator``), so everything reported
and everything controlled here is in the estimate, as on PX4.

What PX4 (v1.15, SIH SITL) does that a ground station must cope with, and the emulator
does by default (each can be switched off; ``FleetConfig(px4_quirks=False)`` turns all
of them off for debugging):

- **Not ready right after boot.** For ``ready_after`` seconds (EKF2 and GPS settling)
  arming is answered TEMPORARILY_REJECTED with ``Preflight Fail: ekf2 missing data`` and
  ``Arming denied: Resolve system health failures first`` (51 characters: PX4 sends it as
  two chunked STATUSTEXTs). SYS_STATUS shows GPS unhealthy, the local position estimate
  (XY_POSITION_CONTROL) enabled but absent, and PREARM_CHECK not healthy. As PX4's
  ``SYS_STATUS`` stream, PREARM_CHECK is only ever set in the *health* bits (healthy when
  the vehicle could arm in its current mode); PX4, unlike ArduPilot, never marks it present
  or enabled. MAVSDK's ``health_all_ok`` turns true with the GPS bit; its ``is_armable``
  with PREARM_CHECK.
- **Home moves at arming** (``COM_HOME_EN``): home becomes the current estimated position
  and a HOME_POSITION goes out at once; GPS_GLOBAL_ORIGIN stays.
- **Spool-up and takeoff ramp**: PX4's takeoff state machine (disarmed, spool-up,
  ready for takeoff, ramp-up, flight). For ``COM_SPOOLUP_TIME`` after arming nothing
  lifts the vehicle, whatever the setpoint; a setpoint that asks for height (0.2 m above
  the vehicle, or 0.3 m/s up) then starts the ramp, during which the climb speed limit
  grows from 0 to the mode's climb speed over ``MPC_TKO_RAMP_T``. (PX4 starts the ramp
  below zero so that thrust starts from nothing: its lift-off comes later still.)
- **The armed flag lags the ACK**: the COMMAND_ACK of an arm command goes out at once, the
  armed flag only with the next regular 1 Hz HEARTBEAT (no extra heartbeat is sent).
- **Land detector**: ground contact, maybe landed, landed, each after
  ``LNDMC_TRIG_TIME / 3`` of rest, plus an extra delay per landing (drawn uniformly from
  ``land_detect_extra``) while the motors still push under position control: PX4's
  thrust has to wind down before its low-thrust criterion holds. The default extra
  (7..20 s) is fitted to PX4 SIH, where LAND from 1.5 m disarmed 12..26 s after the
  command with ``COM_DISARM_LAND`` = 2 s. A disarmed vehicle counts as on the ground (PX4:
  "when not armed, consider landed"), so a killed vehicle reports landed after
  ``LNDMC_TRIG_TIME`` even if still falling. DISARM is accepted from "maybe landed" on.
- **Refusals say why** in a STATUSTEXT (``Disarming denied! Not landed`` and the arming
  texts above).
- **The estimator reports its accuracy**: ESTIMATOR_STATUS at 1 Hz (PX4's onboard-mode
  rate), ``time_usec`` on the vehicle clock, ``flags`` as EKF2's solution status (without
  horizontal aiding, CONST_POS_MODE, until ``ready_after``; then GPS-aided, see
  ``ESTIMATOR_AIDING``), every test ratio ``ESTIMATOR_TEST_RATIO`` (not modelled), and
  ``pos_horiz_accuracy`` / ``pos_vert_accuracy`` from ``Sense``, which the fleet fills
  with the 1-sigma error of what it reports. Vertically that leaves the baro drift out,
  as PX4 does (EKF2 reports the height state's variance, "TODO - allow for baro drift";
  0.03 m was seen while the height was metres off). Not modelled: the AGL flag, and the
  CONST_POS_MODE that newer EKF2 versions also set while the vehicle is at rest.

Injected faults the fleet can trigger (``sitl.faults``): a false landing detection in the
air (``false_landing``: landed, then auto-disarm after ``COM_DISARM_LAND``, then a fall),
a pilot taking over by RC (``pilot_takeover``: mode change, no more offboard), and a link
lost for good with a pilot's RC present (``rc_present``: the offboard-loss failsafe flies
position mode, i.e. hovers, instead of landing). An ``estimate_error`` fault lives in the
fleet's estimate (``sitl.estimator``): the autopilot only sees its biased ``Sense`` and
passes on the accuracy that comes with it.

**MAVLink 2 signing** as PX4 v1.17+ does it (``commander.dialect.signing``): with a key
every frame sent is signed, and unsigned or wrongly signed frames (commands, setpoints,
everything) are refused and counted, except HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE and
COLLISION; without a key nothing is signed and everything is accepted. SETUP_SIGNING sets,
changes or clears the key by PX4's rules (``_on_setup_signing``). PX4 keeps the key on its
SD card; the emulator keeps it for the life of the process.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from commander.dialect.codec import Codec, encode_fields, mavlink, setpoint_frame, timesync_frame
from commander.dialect.constants import (
    ACCEPTED,
    AUTOPILOT_COMPONENT_ID,
    DENIED,
    FORCE_DISARM_MAGIC,
    GPS,
    POSITION_ESTIMATE,
    PREARM,
    RC_RECEIVER,
    TEMP_REJECTED,
    TM_POS,
    TM_VEL,
    TM_YAW,
    TM_YAW_RATE,
    UNSUPPORTED,
)
from commander.dialect.geodesy import GeoPoint
from commander.dialect.px4 import (
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    VELOCITY_PID,
    decode_custom_mode,
    encode_custom_mode,
)
from commander.dialect.signing import (
    MAVLINK_EPOCH,
    PX4_UNSIGNED_ALLOWED,
    Signing,
    setup_signing_verdict,
)

_LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_TIMESYNC_ID = mavlink.MAVLINK_MSG_ID_TIMESYNC
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False
"""Shared setpoint vectors (no velocity, no position target), read-only: a setpoint's
vectors are replaced, never written into, once made (``Autopilot._mode_setpoint``)."""


class OffboardTarget(NamedTuple):
    """The fields of the last SET_POSITION_TARGET_LOCAL_NED the offboard setpoint is made of
    (the message's, by the same names), however it arrived (``Autopilot.take_lean``)."""

    type_mask: int
    coordinate_frame: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    yaw: float
    yaw_rate: float

    @classmethod
    def of(cls, msg) -> OffboardTarget:
        return cls(msg.type_mask, msg.coordinate_frame, msg.x, msg.y, msg.z, msg.vx, msg.vy,
                   msg.vz, msg.yaw, msg.yaw_rate)


_OFFBOARD_FRAMES = (
    mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED,
)
"""Frames of SET_POSITION_TARGET_LOCAL_NED PX4 follows."""
_BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
_OFFSET_FRAMES = (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)


class Mode(enum.Enum):
    """Flight modes the emulator flies, with their PX4 (main, sub) mode."""

    POSCTL = (PX4_MAIN_POSCTL, 0)
    HOLD = (PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    TAKEOFF = (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)
    LAND = (PX4_MAIN_AUTO, PX4_AUTO_LAND)
    RTL = (PX4_MAIN_AUTO, PX4_AUTO_RTL)
    OFFBOARD = (PX4_MAIN_OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(*self.value)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        for m in cls:
            if m.value[0] == main and (m.value[1] == sub or (main != PX4_MAIN_AUTO and sub == 0)):
                return m
        return None


# --- parameters ----------------------------------------------------------------------

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class ParamSpec:
    """One PX4 parameter the emulator honours."""

    default: float
    type: int = REAL32
    minimum: float = -math.inf
    maximum: float = math.inf
    doc: str = ""


PARAMS: dict[str, ParamSpec] = {
    "MAV_SYS_ID": ParamSpec(1, INT32, 1, 250, "System id (takes effect on restart)"),
    "MIS_TAKEOFF_ALT": ParamSpec(2.5, REAL32, 0.1, 500.0, "Default takeoff height [m]"),
    "COM_OF_LOSS_T": ParamSpec(1.0, REAL32, 0.05, 60.0, "Offboard setpoint timeout [s]"),
    "COM_OBL_RC_ACT": ParamSpec(
        0, INT32, 0, 7,
        "Offboard-loss action: 0 Position, 1 Altitude, 2 Manual (no RC: Land), 3 RTL, "
        "4 Land, 5 Hold, 6 Terminate, 7 Disarm",
    ),
    "COM_FAIL_ACT_T": ParamSpec(5.0, REAL32, 0.0, 60.0, "Hold before a failsafe action [s]"),
    "COM_DISARM_LAND": ParamSpec(2.0, REAL32, -1.0, 20.0, "Auto-disarm after landing [s]"),
    "COM_DISARM_PRFLT": ParamSpec(10.0, REAL32, -1.0, 60.0, "Auto-disarm without takeoff [s]"),
    "MPC_XY_VEL_MAX": ParamSpec(12.0, REAL32, 0.0, 20.0, "Horizontal speed limit [m/s]"),
    "MPC_Z_VEL_MAX_UP": ParamSpec(3.0, REAL32, 0.5, 8.0, "Climb speed limit [m/s]"),
    "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, REAL32, 0.5, 4.0, "Descent speed limit [m/s]"),
    "MPC_XY_CRUISE": ParamSpec(5.0, REAL32, 0.5, 20.0, "Horizontal speed in auto modes [m/s]"),
    "MPC_TKO_SPEED": ParamSpec(1.5, REAL32, 0.2, 5.0, "Takeoff climb speed [m/s]"),
    "MPC_LAND_SPEED": ParamSpec(0.7, REAL32, 0.2, 3.0, "Landing descent speed [m/s]"),
    "RTL_RETURN_ALT": ParamSpec(10.0, REAL32, 0.0, 150.0, "RTL return height [m] (PX4: 60)"),
    "BAT_CRIT_THR": ParamSpec(0.07, REAL32, 0.0, 0.5, "Critical battery level [0..1]"),
    "COM_SPOOLUP_TIME": ParamSpec(
        1.0, REAL32, 0.0, 30.0, "Delay from arming until the motors may lift the vehicle [s]"),
    "MPC_TKO_RAMP_T": ParamSpec(
        3.0, REAL32, 0.0, 5.0, "Takeoff ramp: climb speed limit from 0 to full over this [s]"),
    "LNDMC_TRIG_TIME": ParamSpec(
        1.0, REAL32, 0.1, 10.0, "Land detector: rest time, over its three stages [s]"),
    "COM_HOME_EN": ParamSpec(1, INT32, 0, 1, "Set home to the current position on arming"),
    **{name: ParamSpec(value, REAL32, 0.0 if "_D_" in name else 0.01, 50.0,
                       f"Velocity PID {'horizontal' if '_XY_' in name else 'vertical'} "
                       f"{name.split('_')[-2]} gain (the physics' velocity_loop 'px4' only)")
       for name, value in VELOCITY_PID.items()},
}


def param_to_wire(value: float, ptype: int) -> float:
    """PX4 sends integer parameters bytewise: the int32's bytes read as a float."""
    if ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(value: float, ptype: int) -> float:
    if ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


# --- configuration and inputs ----------------------------------------------------------

DEFAULT_RATES: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "LOCAL_POSITION_NED": 50.0,
    "GLOBAL_POSITION_INT": 10.0,
    "ATTITUDE": 10.0,
    "EXTENDED_SYS_STATE": 2.0,
    "SYS_STATUS": 1.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
    "GPS_GLOBAL_ORIGIN": 0.2,
    "ESTIMATOR_STATUS": 1.0,
    "TIMESYNC": 10.0,
}
"""Telemetry stream rates [Hz] by message name. TIMESYNC is the vehicle's own requests
(``tc1 = 0``, ``ts1`` its time since boot [ns]), which PX4 v1.15's onboard link streams at
10 Hz for the ground station to answer (``Autopilot._timesync_request``)."""
TIMESYNC_PENDING = 32
"""Requests of the vehicle's own TIMESYNC stream an answer is still taken for (the
newest): 3.2 s at PX4's 10 Hz."""


ESTIMATOR_AIDING = (
    mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_HORIZ
    | mavlink.ESTIMATOR_VELOCITY_VERT | mavlink.ESTIMATOR_POS_HORIZ_REL
    | mavlink.ESTIMATOR_POS_HORIZ_ABS | mavlink.ESTIMATOR_POS_VERT_ABS
    | mavlink.ESTIMATOR_PRED_POS_HORIZ_REL | mavlink.ESTIMATOR_PRED_POS_HORIZ_ABS
)
"""ESTIMATOR_STATUS ``flags`` of EKF2 fusing GPS and baro (once ready)."""
ESTIMATOR_NOT_AIDING = (
    mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_VERT
    | mavlink.ESTIMATOR_POS_VERT_ABS | mavlink.ESTIMATOR_CONST_POS_MODE
)
"""... and before (the first ``ready_after`` seconds): baro height only, no horizontal
aiding, so EKF2 holds a constant position."""
ESTIMATOR_TEST_RATIO = 0.1
"""Every innovation test ratio of ESTIMATOR_STATUS (not modelled: a healthy filter's)."""


READY_AFTER = 4.0
"""Seconds after boot until PX4 SIH's estimator and GPS checks pass (arming possible)."""
LAND_DETECT_EXTRA = (7.0, 20.0)
"""Range [s] of the extra land-detection delay per powered landing, fitted to PX4 SIH."""


@dataclass
class AutopilotConfig:
    """How one emulated vehicle is set up."""

    system_id: int
    """MAVLink system id (1 + vehicle index)."""
    origin: GeoPoint
    """Geographic point of the local frame's origin (GPS_GLOBAL_ORIGIN)."""
    home_local: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Home position in the local frame [m, NED] (where the vehicle starts)."""
    rates: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_RATES))
    """Stream rates [Hz]; 0 disables a stream."""
    params: dict[str, float] = field(default_factory=dict)
    """Parameter overrides by PX4 name."""
    battery_cells: int = 4
    battery_flight_time: float = 1200.0
    """Flight time from full to empty with motors spinning [s]."""
    offboard_arm_window: float = 0.5
    """Setpoints must have arrived this recently to enter OFFBOARD [s] (PX4)."""
    component_id: int = AUTOPILOT_COMPONENT_ID
    ready_after: float = READY_AFTER
    """Arming is refused (estimator settling) for this long after boot [s]; 0 = ready at once."""
    land_detect_extra: tuple[float, float] = LAND_DETECT_EXTRA
    """Extra land-detection delay [s], uniform in this range, drawn per landing with the
    motors under position control (PX4's thrust winding down); (0, 0) = none."""
    heartbeat_on_change: bool = False
    """Send a HEARTBEAT at once when the armed state or the mode changes. PX4 does not: its
    flags show only in the next 1 Hz heartbeat (so only the idealised vehicle does this)."""
    instant_land_detector: bool = False
    """Landed means resting on the ground, at once: no detection stages, no extra delay, and
    a disarmed vehicle in the air is not landed. Not PX4 (the idealised vehicle only)."""
    rc_present: bool = False
    """A pilot's RC link is present: PX4's offboard-loss action (``COM_OBL_RC_ACT`` 0..2)
    then flies position mode (hover, sticks centred) instead of landing."""


@dataclass
class Sense:
    """What the vehicle's estimator knows of itself, in its local frame."""

    pos: np.ndarray
    """Position [m, local NED], (3,)."""
    vel: np.ndarray
    """Velocity [m/s, NED], (3,)."""
    yaw: float
    """Heading [rad]."""
    roll: float = 0.0
    pitch: float = 0.0
    yaw_rate: float = 0.0
    on_ground: bool = True
    """At rest on the ground (physical contact): the land detector's input, not its output."""
    pos_horiz_accuracy: float = 0.0
    """1-sigma horizontal error of ``pos`` the estimator claims [m] (RMS over both axes)."""
    pos_vert_accuracy: float = 0.0
    """1-sigma vertical error of ``pos`` the estimator claims [m]."""


@dataclass
class Setpoint:
    """The autopilot's demand on the physics for the next step (local frame)."""

    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pos: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw: float = math.nan
    yaw_rate: float = 0.0
    motors_on: bool = False
    """Motors producing thrust. Off also while spooling up / waiting on the ground for a
    takeoff: idling propellers lift nothing, and PX4 outputs no thrust before its ramp."""
    vel_limits: np.ndarray = field(default_factory=lambda: np.array([12.0, 3.0, 1.5]))


LOOP_GAIN_PARAMS = tuple(VELOCITY_PID)
"""The parameters of the velocity PID, in the order of ``physics.Command.loop_gains``."""


SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)
"""SYS_STATUS components present on a ready vehicle, as PX4 maps its health report
(``local_position_estimate`` is XY_POSITION_CONTROL, ``attitude_estimate`` AHRS and
ATTITUDE_STABILIZATION). PREARM_CHECK is not among them: PX4 sets it in health only."""

HEALTHY_ABSENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
)
"""Components PX4's SYS_STATUS stream reports (``fillOutComponent``) that an emulated
vehicle may lack: PX4 sets a component's health bit whenever no check fails for it,
present or not, and none fails here (the emulator arms without RC, so RC is not required).
MAV_SYS_STATUS_GEOFENCE is not among the components PX4 reports: never present, enabled
or healthy, on PX4 as here. MAVProxy's fence module starts out assuming a healthy fence
and says "fence breach" when the first SYS_STATUS lacks the health bit: it does so against
PX4 too, and it is no breach."""

FTP_HEADER = "<HBBBBBBI"
"""MAVLink FTP payload header: seq_number, session, opcode, size, req_opcode,
burst_complete, padding, offset; the data follow."""
FTP_PAYLOAD = 251
"""Bytes of FILE_TRANSFER_PROTOCOL's payload."""

RESOLVE_FIRST = "Arming denied: Resolve system health failures first"
"""PX4's (v1.14+) answer to an arming request its health checks fail."""
NOT_READY = "Preflight Fail: ekf2 missing data"
"""PX4's health-check text while EKF2 initialises (shown with every refused arming)."""

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)


class TakeoffState(enum.IntEnum):
    """PX4's multicopter takeoff state machine (``mc_pos_control`` TakeoffHandling)."""

    DISARMED = 0
    SPOOLUP = 1
    """Armed, propellers spooling up for COM_SPOOLUP_TIME: no thrust."""
    READY = 2
    """On the ground, waiting for a setpoint that asks for height: no thrust."""
    RAMPUP = 3
    """Climb speed limit ramping up over MPC_TKO_RAMP_T."""
    FLIGHT = 4


TAKEOFF_TRIGGER_HEIGHT = 0.2
"""A position setpoint this far [m] above the vehicle asks for a takeoff (PX4 FlightTask)."""
TAKEOFF_TRIGGER_SPEED = 0.3
"""An upward velocity setpoint [m/s] above this asks for a takeoff (PX4 FlightTask)."""


@dataclass
class LandDetector:
    """PX4's multicopter land detector as timing: ground contact, maybe landed, landed.

    Each stage needs ``trig_time / 3`` of uninterrupted rest after the previous one
    (``LNDMC_TRIG_TIME``); with the motors still pushing under position control, an extra
    delay drawn per landing comes first (PX4's thrust has to wind down to its low-thrust
    threshold). Any loss of contact resets it at once (PX4 leaves a state without delay).
    Starts landed: a vehicle that boots stands on the ground.
    """

    ground_contact: bool = True
    maybe_landed: bool = True
    landed: bool = True
    forced: bool = False
    """Landed reported regardless of contact (an injected false detection), until reset."""
    _since: float = -math.inf
    _extra: float = 0.0

    def update(self, now: float, contact: bool, powered: bool, trig_time: float,
               extra: tuple[float, float], rng: np.random.Generator) -> None:
        """Advance to ``now``: ``contact`` is rest on the ground (or being disarmed),
        ``powered`` says whether the motors push under position control."""
        if self.forced:
            self.ground_contact = self.maybe_landed = self.landed = True
            return
        if not contact:
            self._since = math.nan
            self.ground_contact = self.maybe_landed = self.landed = False
            return
        if math.isnan(self._since):
            self._since = now
            lo, hi = extra
            self._extra = float(rng.uniform(lo, hi)) if powered and hi > 0 else 0.0
        rest = now - self._since - self._extra
        stage = trig_time / 3.0
        self.ground_contact = rest >= stage - 1e-9
        self.maybe_landed = rest >= 2 * stage - 1e-9
        self.landed = rest >= 3 * stage - 1e-9


class Autopilot:
    """PX4-like flight logic and MAVLink endpoint of one vehicle."""

    def __init__(self, config: AutopilotConfig, now: float = 0.0, *,
                 rng: np.random.Generator | None = None, signing: Signing | None = None):
        """``signing``: the vehicle's signing state (its key, if it has one, and a Unix
        clock for the signing timestamps); default: no key, and timestamps counted from
        the MAVLink epoch on the emulator's clock until a SETUP_SIGNING's initial
        timestamp (or an accepted signed frame) brings them forward, as on a vehicle
        without a real-time clock."""
        self.config = config
        self.sysid = config.system_id
        self.compid = config.component_id
        self.signing = signing if signing is not None else Signing(
            None, lambda: MAVLINK_EPOCH + self.now, allow_unsigned=PX4_UNSIGNED_ALLOWED)
        self.codec = Codec(self.sysid, self.compid, signing=self.signing)
        self._mav = self.codec.mav
        self.boot_time = now
        self.now = now
        self._last_update = now
        self._update_period = 0.0
        """[s] between the last two ``update`` calls (the physics step): how far TIMESYNC's
        clock may run on past the last update (``_timesync_clock``)."""
        self.params: dict[str, float] = {k: float(v.default) for k, v in PARAMS.items()}
        self.params["MAV_SYS_ID"] = float(self.sysid)
        for name, value in config.params.items():
            if name not in PARAMS:
                raise ValueError(f"unknown parameter {name!r}")
            self.params[name] = float(value)
        self.home_local = np.asarray(config.home_local, dtype=float)
        self.home_geo = config.origin.offset(*self.home_local)

        self.mode = Mode.HOLD
        self.armed = False
        self.failed = False
        self.failsafe: str | None = None
        self._failsafe_since = 0.0
        self._rng = rng if rng is not None else np.random.default_rng(self.sysid)
        self._land = LandDetector()
        self.landed = True
        """The land detector's verdict (what EXTENDED_SYS_STATE and auto-disarm go by)."""
        self._landed_since = now
        self.takeoff_state = TakeoffState.DISARMED
        self._ramp_since = now
        self.rc_present = config.rc_present
        self.pilot = False
        """A pilot has taken over by RC (``pilot_takeover``): offboard is refused."""
        self._statustext_id = 0
        self._armed_since = now
        self._airborne_since_arming = False
        self.battery = 1.0
        self._sense = Sense(pos=self.home_local.copy(), vel=np.zeros(3), yaw=0.0)
        self._sp = Setpoint()
        self._hold_pos = self.home_local.copy()
        self._hold_yaw = 0.0
        self._takeoff_target_z = 0.0
        self._rtl_phase = ""
        self._last_offboard_sp = -math.inf
        self._offboard_sp: OffboardTarget | None = None
        self._sp_due: float | None = None
        """The time [s] of an offboard setpoint taken since ``_sp`` was last made: ``_sp``
        is made of it when next asked for (``setpoint``), as it would have been then, or
        earlier by whatever makes it anew first (``_update_setpoint``). Setpoints come
        faster than the physics steps; only the last before a step counts."""
        self.last_gcs_heartbeat = -math.inf
        self.counters = {"commands": 0, "setpoints": 0, "foreign": 0, "refused_arming": 0,
                         "refused_signing": 0, "timesync_answers": 0}
        self._timesync_sent: dict[int, float] = {}
        """``ts1`` [ns] of the vehicle's pending TIMESYNC requests -> when sent [s]."""
        self.timesync_rtt = math.nan
        """[s] from the vehicle's last answered TIMESYNC request to its answer."""
        self._out: list[tuple[bytes, Hashable | None]] = []
        self.defer_position = False
        """The owner encodes the LOCAL_POSITION_NED stream of all its vehicles at once
        (``sitl.fleet``): ``update`` then takes the frame's place and sequence number
        (``deferred_position``) and the owner fills it in (``put_position``) before it
        takes the datagrams. Signed frames are always encoded here."""
        self.lean_tx = True
        """The TIMESYNC stream's frames are made without a message object
        (``encode_fields``: the same bytes); False: by its builder, as every stream."""
        self.deferred_position: tuple[int, int, int] | None = None
        """(place in the queue, sequence number, time_boot_ms) of the position frame the
        owner is to fill in, or None."""
        self.events: list[tuple[float, str]] = []
        """(time, text) of state changes, also sent as STATUSTEXT."""

        self._intervals: dict[int, float] = {}
        self._next_due: dict[int, float] = {}
        for name, hz in config.rates.items():
            self._set_rate(self._msg_id(name), hz, now)
        self._builders: dict[int, Callable[[], mavlink.MAVLink_message]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self._estimator_status,
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._timesync_request,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self._handlers: dict[str, Callable[[mavlink.MAVLink_message, Hashable], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "FILE_TRANSFER_PROTOCOL": self._on_file_transfer,
            "SETUP_SIGNING": self._on_setup_signing,
        }
        self._enter_hold(now)

    # --- public interface -----------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        return self.mode.custom_mode

    def receive_datagram(self, data: bytes, addr: Hashable, now: float) -> None:
        """Handle one datagram from ``addr``; replies are queued for ``datagrams_to_send``."""
        self.now = now
        for msg in self.codec.decode(data):
            handler = self._handlers.get(msg.get_type())
            if handler is not None:
                handler(msg, addr)

    def take_lean(self, data: bytes, addr: Hashable, now: float) -> bool:
        """The lean lane of ``receive_datagram`` for its commonest datagrams, one unsigned
        SET_POSITION_TARGET_LOCAL_NED or TIMESYNC frame (``setpoint_frame``,
        ``timesync_frame``): the same counters, state and answers, without a message
        object. False (nothing done) for any other datagram, and where a signature would
        be checked: ``receive_datagram``'s turn."""
        codec = self.codec
        sg = codec.signing
        if sg is not None and sg.key is not None:
            return False
        frame = setpoint_frame(data)
        timesync = None
        if frame is None:
            timesync = timesync_frame(data)
            if timesync is None:
                return False
        st = codec.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        st.rx_messages += 1
        if codec.rejected:
            codec.rejected = []
        self.now = now
        if timesync is not None:
            src_system, src_component, _, (tc1, ts1) = timesync
            self._take_timesync(tc1, ts1, 0, src_system, src_component, addr)
            return True
        (_, x, y, z, vx, vy, vz, _, _, _, yaw, yaw_rate, type_mask, target_system,
         target_component, coordinate_frame) = frame[3]
        self._take_offboard(target_system, target_component, coordinate_frame,
                            OffboardTarget(type_mask, coordinate_frame, x, y, z, vx, vy, vz,
                                           yaw, yaw_rate))
        return True

    @property
    def has_output(self) -> bool:
        """Datagrams wait for ``datagrams_to_send``."""
        return bool(self._out)

    def receive_message(self, msg: mavlink.MAVLink_message, addr: Hashable, now: float) -> None:
        """Handle an already decoded message (in-memory pairing)."""
        self.now = now
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, addr)

    def update(self, now: float, sense: Sense) -> None:
        """Advance flight logic to ``now`` with the vehicle's sensed state; queue streams."""
        dt = max(0.0, now - self._last_update)
        self._last_update = now
        if dt > 0:
            self._update_period = dt
        self.now = now
        self._sense = sense
        self._update_landed(now, sense)
        self._update_battery(dt)
        self._update_flight(now, dt)
        self._emit_streams(now)

    def datagrams_to_send(self) -> list[tuple[bytes, Hashable | None]]:
        if self.deferred_position is not None:  # the owner did not fill it in
            self.put_position(None)
        out, self._out = self._out, []
        return out

    def next_deadline(self) -> float:
        return min(self._next_due.values(), default=math.inf)

    def setpoint(self) -> Setpoint:
        if self._sp_due is not None:
            self._make_setpoint(self._sp_due)
        return self._sp

    def fail(self, now: float) -> None:
        """Motors stop (injected failure): the vehicle falls and reports an emergency."""
        if not self.failed:
            self.failed = True
            self._event(now, "motor failure: motors stopped", mavlink.MAV_SEVERITY_EMERGENCY)
            self._update_setpoint()

    def false_landing(self, now: float) -> bool:
        """The land detector falsely reports landed in the air (injected fault).

        What follows is PX4's own logic: ``Landing detected``, ON_GROUND, and the auto-disarm
        ``COM_DISARM_LAND`` later, after which the motors stop and the vehicle falls. Until
        that disarm it keeps flying its mode. Returns False (nothing happens) unless armed
        and in the air, so the fleet can retry until the vehicle flies.
        """
        if not self.armed or self.failed or self.landed:
            return False
        self._land.forced = True
        self._land.update(now, True, True, 0.0, (0.0, 0.0), self._rng)
        self._set_landed(now, True)
        return True

    def pilot_takeover(self, now: float, mode: Mode = Mode.POSCTL) -> None:
        """A pilot takes over by RC (injected fault): the vehicle switches to ``mode``.

        POSCTL with centred sticks holds position (PX4 reports ``Pilot took over using
        sticks``); HOLD and LAND are what a pilot's RC mode switch selects. Offboard
        setpoints are ignored from then on (the vehicle is no longer in OFFBOARD), and
        requests to re-enter OFFBOARD are refused: PX4 itself would switch, but a pilot who
        took over would take it back at once, and the ground must not fight a pilot.
        """
        self.pilot = True
        self.rc_present = True
        self.failsafe = None
        if mode is Mode.POSCTL:
            self._event(now, "Pilot took over using sticks", mavlink.MAV_SEVERITY_WARNING)
        else:
            self._event(now, f"Pilot took over: RC switch to {mode.name}",
                        mavlink.MAV_SEVERITY_WARNING)
        if mode is Mode.LAND and self.armed:
            self._enter_land(now)
        else:
            self._enter_hold(now, Mode.POSCTL if mode is Mode.POSCTL else Mode.HOLD)

    def ready(self, now: float | None = None) -> bool:
        """Estimator and GPS checks pass: arming is possible as far as they are concerned."""
        t = self.now if now is None else now
        return t - self.boot_time >= self.config.ready_after

    def time_boot(self) -> float:
        """[s] since boot: the one clock that stamps the telemetry (``time_boot_ms``) and
        answers TIMESYNC (``tc1``), as PX4's ``hrt_absolute_time`` does both."""
        return self.now - self.boot_time

    def time_boot_ms(self) -> int:
        return int(self.time_boot() * 1000.0) & 0xFFFFFFFF

    # --- outgoing ---------------------------------------------------------------------

    def _send(self, msg: mavlink.MAVLink_message, addr: Hashable | None = None) -> None:
        self._out.append((self.codec.encode(msg), addr))

    def _event(self, now: float, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.events.append((now, text))
        data = text.encode()[:250]
        if len(data) <= 50:
            self._send(self._mav.statustext_encode(severity, data))
            return
        # Longer texts go out as PX4 sends them: 50-byte chunks sharing a nonzero id, in
        # chunk_seq order; a text that fills its last chunk gets an empty one to end it.
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [data[k:k + 50] for k in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._send(self._mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    @staticmethod
    def _msg_id(name: str) -> int:
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
        if msg_id is None:
            raise ValueError(f"unknown MAVLink message {name!r}")
        return int(msg_id)

    def _set_rate(self, msg_id: int, hz: float, now: float) -> None:
        if hz <= 0:
            self._intervals.pop(msg_id, None)
            self._next_due.pop(msg_id, None)
        else:
            self._intervals[msg_id] = 1.0 / hz
            self._next_due[msg_id] = now

    def _emit_streams(self, now: float) -> None:
        for msg_id, due in self._next_due.items():
            if now + 1e-9 >= due:
                interval = self._intervals[msg_id]
                nxt = due + interval
                self._next_due[msg_id] = nxt if nxt > now else now + interval
                if msg_id == _LPN_ID and self.defer_position and not self.signing.active:
                    self._defer_position()
                elif msg_id == _TIMESYNC_ID and self.lean_tx:
                    # One request in every few updates of every vehicle: its frame made
                    # without a message object (the same bytes as ``_send``).
                    ts1 = self._timesync_stamp()
                    frame = encode_fields(self.codec, _TIMESYNC_ID, (0, ts1))
                    self._out.append((frame, None) if frame is not None else
                                     (self.codec.encode(self._mav.timesync_encode(0, ts1)),
                                      None))
                else:
                    self._send(self._builders[msg_id]())

    def _defer_position(self) -> None:
        """Leave this update's LOCAL_POSITION_NED to the owner (``defer_position``): its
        place in the queue and its sequence number are taken now, as ``_send`` would."""
        mav = self._mav
        self.deferred_position = (len(self._out), mav.seq, self.time_boot_ms())
        self._out.append((b"", None))
        mav.seq = (mav.seq + 1) & 0xFF

    def put_position(self, frame: bytes | None) -> None:
        """Fill the place ``_defer_position`` took: ``frame`` is the LOCAL_POSITION_NED the
        owner encoded (with the sequence number taken, of ``_sense``), or None to encode it
        here, one message."""
        slot, seq, _ = self.deferred_position
        self.deferred_position = None
        if frame is None:
            mav = self._mav
            after, mav.seq = mav.seq, seq
            frame = self.codec.encode(self._local_position_ned())
            mav.seq = after
        else:
            st = self.codec.stats
            st.tx_messages += 1
            st.tx_bytes += len(frame)
        self._out[slot] = (frame, None)

    def _heartbeat(self) -> mavlink.MAVLink_message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode is Mode.OFFBOARD or self.mode.value[0] == PX4_MAIN_AUTO:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.failed:
            status = mavlink.MAV_STATE_EMERGENCY
        elif self.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif self.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, self.custom_mode, status
        )

    def _local_position_ned(self) -> mavlink.MAVLink_message:
        p, v = self._sense.pos, self._sense.vel
        return self._mav.local_position_ned_encode(
            self.time_boot_ms(), float(p[0]), float(p[1]), float(p[2]),
            float(v[0]), float(v[1]), float(v[2]),
        )

    def _geo(self) -> GeoPoint:
        return self.config.origin.offset(*(float(c) for c in self._sense.pos))

    def _global_position_int(self) -> mavlink.MAVLink_message:
        g = self._geo()
        v = self._sense.vel
        hdg = int(round(math.degrees(self._sense.yaw) % 360.0 * 100.0)) % 36000
        return self._mav.global_position_int_encode(
            self.time_boot_ms(), int(round(g.lat * 1e7)), int(round(g.lon * 1e7)),
            int(round(g.alt * 1000.0)), int(round((g.alt - self.home_geo.alt) * 1000.0)),
            int(round(v[0] * 100)), int(round(v[1] * 100)), int(round(v[2] * 100)), hdg,
        )

    def _attitude(self) -> mavlink.MAVLink_message:
        s = self._sense
        return self._mav.attitude_encode(
            self.time_boot_ms(), s.roll, s.pitch, s.yaw, 0.0, 0.0, s.yaw_rate
        )

    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode is Mode.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode is Mode.LAND or (self.mode is Mode.RTL and self._rtl_phase == "land"):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _extended_sys_state(self) -> mavlink.MAVLink_message:
        return self._mav.extended_sys_state_encode(
            mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
        )

    def _battery_voltage(self) -> float:
        # Per-cell 4.2 V full to 3.5 V empty, roughly linear in the middle of a LiPo's curve.
        return self.config.battery_cells * (3.5 + 0.7 * self.battery)

    def _battery_current(self) -> float:
        return 12.0 if (self.armed and not self.failed) else 0.3

    def sensor_bits(self) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health), as PX4 fills them from its health report:
        a component is enabled if present or if it is required but unhealthy."""
        present = SENSORS | (RC_RECEIVER if self.rc_present else 0)
        health = present
        if not self.ready():
            # EKF2 still initialising: no local position estimate yet, GPS checks failing.
            present &= ~POSITION_ESTIMATE
            health &= ~(POSITION_ESTIMATE | GPS)
        if self.failed:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if self.battery <= self.params["BAT_CRIT_THR"]:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
        enabled = present | (SENSORS & ~health)
        health |= HEALTHY_ABSENT & ~present
        if self.armed or self._arm_refusal() is None:
            health |= PREARM
        return present, enabled, health

    def _sys_status(self) -> mavlink.MAVLink_message:
        present, enabled, health = self.sensor_bits()
        st = self.codec.stats
        errors = st.rx_bad + st.rx_truncated
        return self._mav.sys_status_encode(
            present, enabled, health, 150,
            int(self._battery_voltage() * 1000), int(self._battery_current() * 100),
            int(round(self.battery * 100)), 0, min(errors, 0xFFFF), 0, 0, 0, 0,
        )

    def _battery_status(self) -> mavlink.MAVLink_message:
        cell_mv = int(self._battery_voltage() / self.config.battery_cells * 1000)
        volts = [cell_mv] * self.config.battery_cells + [0xFFFF] * (10 - self.config.battery_cells)
        return self._mav.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500, volts,
            int(self._battery_current() * 100), -1, -1, int(round(self.battery * 100)),
        )

    def _home_position(self) -> mavlink.MAVLink_message:
        h, g = self.home_local, self.home_geo
        return self._mav.home_position_encode(
            int(round(g.lat * 1e7)), int(round(g.lon * 1e7)), int(round(g.alt * 1000)),
            float(h[0]), float(h[1]), float(h[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int((self.now - self.boot_time) * 1e6),
        )

    def _gps_global_origin(self) -> mavlink.MAVLink_message:
        o = self.config.origin
        return self._mav.gps_global_origin_encode(
            int(round(o.lat * 1e7)), int(round(o.lon * 1e7)), int(round(o.alt * 1000)),
            int((self.now - self.boot_time) * 1e6),
        )

    def _estimator_status(self) -> mavlink.MAVLink_message:
        """As PX4's ESTIMATOR_STATUS stream fills it from EKF2's ``estimator_status``."""
        s = self._sense
        flags = ESTIMATOR_AIDING if self.ready() else ESTIMATOR_NOT_AIDING
        r = ESTIMATOR_TEST_RATIO
        return self._mav.estimator_status_encode(
            int(round(self.time_boot() * 1e6)), flags, r, r, r, r, r, r,
            s.pos_horiz_accuracy, s.pos_vert_accuracy,
        )

    def _autopilot_version(self) -> mavlink.MAVLink_message:
        # Flight software 1.15.0 release (PX4 encodes major.minor.patch.type in bytes).
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255
        return self._mav.autopilot_version_encode(
            CAPABILITIES, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
            0x4000 + self.sysid,
        )

    # --- incoming ---------------------------------------------------------------------

    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, self.compid)

    def _on_heartbeat(self, msg, addr) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            self.last_gcs_heartbeat = self.now

    def _timesync_request(self) -> mavlink.MAVLink_message:
        """The vehicle's own TIMESYNC request, as PX4's TIMESYNC stream sends it: ``tc1``
        0, ``ts1`` the time since boot [ns] (on the clock of ``time_boot_ms``), to every
        system. Its answer is taken by ``_on_timesync``."""
        return self._mav.timesync_encode(0, self._timesync_stamp())

    def _timesync_stamp(self) -> int:
        """``ts1`` [ns] of a request of the vehicle's sent now, kept as pending."""
        ts1 = int(round(self.time_boot() * 1e9))
        sent = self._timesync_sent
        sent[ts1] = self.now
        if len(sent) > TIMESYNC_PENDING:
            del sent[next(iter(sent))]
        return ts1

    def _on_timesync(self, msg, addr) -> None:
        """As PX4's ``MavlinkTimesync``: a request (``tc1 == 0``) is answered to its sender
        with ``ts1`` echoed and ``tc1`` = time since boot [ns], on the clock of
        ``time_boot_ms``, so that a ground station's offset maps the telemetry's stamps onto
        its own clock; targeted at the requester where the dialect has the fields. An
        answer to one of the vehicle's own requests (``tc1 != 0``, its ``ts1`` echoed) is
        counted (``timesync_answers``) with its round trip (``timesync_rtt``); PX4 fits its
        offset to the ground station's clock from these, which the emulator does not
        model (its stamps stay on its own clock)."""
        self._take_timesync(msg.tc1, msg.ts1, getattr(msg, "target_system", 0),
                            msg.get_srcSystem(), msg.get_srcComponent(), addr)

    def _take_timesync(self, tc1: int, ts1: int, target_system: int, src_system: int,
                       src_component: int, addr: Hashable) -> None:
        if target_system not in (0, self.sysid):
            return
        if tc1 != 0:
            sent = self._timesync_sent.pop(ts1, None)
            if sent is not None:
                self.counters["timesync_answers"] += 1
                self.timesync_rtt = self.now - sent
            return
        tc1 = max(int(round(self._timesync_clock() * 1e9)), 1)  # 0 would read as a request
        reply = self._mav.timesync_encode(tc1, ts1)
        if hasattr(reply, "target_system"):
            reply.target_system = src_system
            reply.target_component = src_component
        self._send(reply, addr)

    def _timesync_clock(self) -> float:
        """[s] since boot on the clock of the telemetry's stamps, as a datagram arrives.

        Telemetry is stamped at ``update`` times (the physics steps); datagrams arrive in
        between, at the owner's clock, which runs on from the wall. When the physics runs
        late that clock is ahead of every stamp the telemetry will carry, and an answer on
        it would make the samples look older by the lag. So the answer is the last update's
        time plus the time since, at most one step: exact while the physics keeps time,
        and never more than a step ahead of the stamps when it does not."""
        ahead = min(max(self.now - self._last_update, 0.0), self._update_period)
        return self._last_update + ahead - self.boot_time

    def _on_file_transfer(self, msg, addr) -> None:
        """No MAVLink FTP here: every request is answered at once with a NAK carrying
        UnknownCommand (the FTP error for an operation the server does not support), so a
        client falls back at once (MAVProxy and QGroundControl read the parameters with
        PARAM_REQUEST_LIST) instead of waiting for its FTP timeout. The NAK echoes the
        session and the request's opcode, with the sequence number one past the request's,
        as the FTP protocol asks of every reply."""
        if not self._for_me(msg.target_system, msg.target_component):
            return
        seq, session, opcode = struct.unpack_from("<HBB", bytes(msg.payload))
        if opcode >= mavlink.MAV_FTP_OPCODE_ACK:
            return  # a reply from some other server, not a request
        reply = struct.pack(FTP_HEADER, (seq + 1) & 0xFFFF, session, mavlink.MAV_FTP_OPCODE_NAK,
                            1, opcode, 0, 0, 0) + bytes([mavlink.MAV_FTP_ERR_UNKNOWNCOMMAND])
        hdr = msg.get_header()
        self._send(self._mav.file_transfer_protocol_encode(
            0, hdr.srcSystem, hdr.srcComponent, list(reply.ljust(FTP_PAYLOAD, b"\0"))), addr)

    def _on_ping(self, msg, addr) -> None:
        if msg.target_system == 0:
            hdr = msg.get_header()
            self._send(self._mav.ping_encode(msg.time_usec, msg.seq, hdr.srcSystem,
                                             hdr.srcComponent), addr)

    def _on_setup_signing(self, msg, addr) -> None:
        """PX4's rules (``setup_signing_verdict``): the first key is taken on any link,
        unsigned; changing or clearing a key needs the message signed with it; never while
        armed. SETUP_SIGNING is a message, not a command: nothing is acknowledged, a refusal
        is only counted (``refused_signing``) and logged."""
        verdict = setup_signing_verdict(msg, has_key=self.signing.active, armed=self.armed,
                                        sysid=self.sysid, compid=self.compid)
        if verdict is None:
            return
        what, key = verdict
        if what == "set":
            changed = self.signing.active
            self.signing.set_key(key, msg.initial_timestamp)
            self.events.append((self.now, "signing key changed" if changed else
                                "signing key set: signing active"))
        elif what == "clear":
            self.signing.set_key(None)
            self.events.append((self.now, "signing key cleared: signing off"))
        else:
            self.counters["refused_signing"] += 1
            self.events.append((self.now, f"SETUP_SIGNING {what}"))

    def _ack(self, msg, addr, command: int, result: int) -> None:
        hdr = msg.get_header()
        self._send(
            self._mav.command_ack_encode(command, result, 0, 0, hdr.srcSystem, hdr.srcComponent),
            addr,
        )

    def _on_command_long(self, msg, addr) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, addr, msg.command, p)

    def _on_command_int(self, msg, addr) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(msg, addr, msg.command, p)

    def _command(self, msg, addr, command: int, p: tuple[float, ...]) -> None:
        self.counters["commands"] += 1
        handler = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: self._cmd_loiter,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_autopilot_capabilities,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home,
            mavlink.MAV_CMD_RUN_PREARM_CHECKS: self._cmd_run_prearm_checks,
        }.get(command)
        if handler is None:
            self._ack(msg, addr, command, UNSUPPORTED)
            return
        result, after = handler(p)
        self._ack(msg, addr, command, result)
        if after is not None:
            after(addr)

    # Each command handler returns (result, optional follow-up sending to the requester).

    def _arm_refusal(self) -> tuple[int, list[tuple[int, str]]] | None:
        """Why arming would be refused now: (MAV_RESULT, [(severity, STATUSTEXT), ...]).

        PX4 answers every refused arming TEMPORARILY_REJECTED; the emulator keeps DENIED
        for the refusals that do not pass with time (motor failure, in the air, battery).
        """
        crit = mavlink.MAV_SEVERITY_CRITICAL
        if self.failed:
            return DENIED, [(crit, "Arming denied: motor failure")]
        if not self.landed:
            return DENIED, [(crit, "Arming denied: not landed")]
        if not self.ready():
            return TEMP_REJECTED, [(crit, NOT_READY), (crit, RESOLVE_FIRST)]
        if self.battery <= self.params["BAT_CRIT_THR"]:
            return DENIED, [(mavlink.MAV_SEVERITY_EMERGENCY, "Preflight Fail: low battery"),
                            (crit, RESOLVE_FIRST)]
        return None

    def _cmd_arm_disarm(self, p):
        now = self.now
        if p[0] >= 0.5:
            if self.armed:
                return ACCEPTED, None
            refusal = self._arm_refusal()
            if refusal is not None:
                result, texts = refusal
                self.counters["refused_arming"] += 1
                for severity, text in texts:
                    self._event(now, text, severity)
                return result, None
            self.armed = True
            self._armed_since = now
            self._airborne_since_arming = False
            self.takeoff_state = TakeoffState.SPOOLUP
            if self.mode in (Mode.LAND, Mode.RTL, Mode.TAKEOFF):
                self._enter_hold(now)
            self._event(now, "Armed by external command")
            after = None
            if self.params["COM_HOME_EN"]:
                # PX4 sets home on arming and publishes it on change, right away.
                self._set_home(self._sense.pos)
                after = self._broadcast_home
            self._update_setpoint()
            self._changed()
            return ACCEPTED, after
        if not self.armed:
            return ACCEPTED, None
        forced = _int_param(p[1]) == FORCE_DISARM_MAGIC
        # PX4 disarms from "maybe landed" on, before the landed verdict.
        if not (self.landed or self._land.maybe_landed) and not forced:
            self._event(now, "Disarming denied! Not landed", mavlink.MAV_SEVERITY_CRITICAL)
            return DENIED, None
        self._disarm(now, "Disarmed by external command" + (" (forced)" if forced else ""))
        return ACCEPTED, None

    def _set_home(self, pos: np.ndarray) -> None:
        self.home_local = np.array(pos, dtype=float)
        self.home_geo = self.config.origin.offset(*(float(c) for c in self.home_local))

    def _broadcast_home(self, _requester: Hashable) -> None:
        self._send(self._home_position())

    def _changed(self) -> None:
        """Armed state or mode changed: only the idealised vehicle says so at once."""
        if self.config.heartbeat_on_change:
            self._send(self._heartbeat())

    def _cmd_set_mode(self, p):
        base, main, sub = _int_param(p[0]), _int_param(p[1]), _int_param(p[2])
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED, None
        mode = Mode.from_px4(main, sub)
        if mode is None:
            return DENIED, None
        return self._request_mode(mode), None

    def _request_mode(self, mode: Mode) -> int:
        now = self.now
        if self.failed:
            return DENIED
        if mode is self.mode and not self.failsafe:
            return ACCEPTED
        if mode is Mode.OFFBOARD:
            if self.pilot:
                self._event(now, "Offboard refused: the pilot has control",
                            mavlink.MAV_SEVERITY_WARNING)
                return TEMP_REJECTED
            if now - self._last_offboard_sp > self.config.offboard_arm_window:
                return TEMP_REJECTED
            self._set_mode(Mode.OFFBOARD, now)
        elif mode is Mode.TAKEOFF:
            if not self.armed:
                return DENIED
            self._enter_takeoff(now, self._hold_target_height())
        elif mode is Mode.LAND:
            self._enter_land(now)
        elif mode is Mode.RTL:
            self._enter_rtl(now)
        elif mode is Mode.POSCTL:
            self._enter_hold(now, Mode.POSCTL)
        else:
            self._enter_hold(now)
        self.failsafe = None
        return ACCEPTED

    def _hold_target_height(self) -> float:
        return self.params["MIS_TAKEOFF_ALT"]

    def _cmd_takeoff(self, p):
        """PX4 (Navigator, ``Takeoff::set_takeoff_position``): param7 is the target altitude
        AMSL. A target lower than MIS_TAKEOFF_ALT above home is raised to that, with a
        critical "Using minimum takeoff altitude" when more than 10 cm short, and never
        refused; NaN takes MIS_TAKEOFF_ALT; a vehicle already higher keeps its altitude.
        MAVProxy's ``takeoff 3`` sends param7 = 3 (meant above home, as for ArduPilot): on
        PX4, and here, the vehicle climbs to MIS_TAKEOFF_ALT instead."""
        if not self.armed or self.failed:
            return DENIED, None
        minimum = self.params["MIS_TAKEOFF_ALT"]
        alt_amsl = p[6]
        height = minimum
        if math.isfinite(alt_amsl):
            height = alt_amsl - self.home_geo.alt
            if height < minimum:
                if height < minimum - 0.1:
                    self._event(self.now, f"Using minimum takeoff altitude: {minimum:.2f} m",
                                mavlink.MAV_SEVERITY_CRITICAL)
                height = minimum
        above_home = float(self.home_local[2] - self._sense.pos[2])
        if height < above_home:
            height = above_home
            self._event(self.now, "Already higher than takeoff altitude",
                        mavlink.MAV_SEVERITY_CRITICAL)
        self.failsafe = None
        self._enter_takeoff(self.now, height)
        return ACCEPTED, None

    def _cmd_land(self, p):
        if not self.armed or self.failed:
            return DENIED, None
        self.failsafe = None
        self._enter_land(self.now)
        return ACCEPTED, None

    def _cmd_rtl(self, p):
        if not self.armed or self.failed:
            return DENIED, None
        self.failsafe = None
        self._enter_rtl(self.now)
        return ACCEPTED, None

    def _cmd_loiter(self, p):
        return self._request_mode(Mode.HOLD), None

    def _cmd_request_message(self, p):
        msg_id = _int_param(p[0], -1)
        builder = self._builders.get(msg_id)
        if builder is None:
            return UNSUPPORTED, None
        return ACCEPTED, lambda addr: self._send(builder(), addr)

    def _cmd_autopilot_capabilities(self, p):
        return ACCEPTED, lambda addr: self._send(self._autopilot_version(), addr)

    def _cmd_run_prearm_checks(self, p):
        """PX4 (Commander, VEHICLE_CMD_RUN_PREARM_CHECKS) runs its checks and reports what
        fails: here, the texts an arming attempt would get, without arming."""
        refusal = self._arm_refusal()

        def report(addr) -> None:
            for severity, text in (refusal[1] if refusal is not None else []):
                self._event(self.now, text, severity)

        return ACCEPTED, report

    def _cmd_get_home(self, p):
        return ACCEPTED, lambda addr: self._send(self._home_position(), addr)

    def _cmd_set_message_interval(self, p):
        msg_id, interval_us = _int_param(p[0], -1), p[1]
        if msg_id not in self._builders or msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return UNSUPPORTED, None
        if not math.isfinite(interval_us):
            return DENIED, None
        if interval_us < -0.5:
            self._set_rate(msg_id, 0.0, self.now)
        elif interval_us < 0.5:
            name = mavlink.mavlink_map[msg_id].msgname
            self._set_rate(msg_id, self.config.rates.get(name, 0.0), self.now)
        else:
            self._set_rate(msg_id, 1e6 / interval_us, self.now)
        return ACCEPTED, None

    def _cmd_get_message_interval(self, p):
        msg_id = _int_param(p[0], -1)
        if msg_id not in self._builders:
            return UNSUPPORTED, None
        interval = self._intervals.get(msg_id)
        # MESSAGE_INTERVAL's field is an int32 [us]; an absurdly slow stream reports its limit.
        us = -1 if interval is None else min(int(round(interval * 1e6)), 0x7FFFFFFF)
        return ACCEPTED, lambda addr: self._send(self._mav.message_interval_encode(msg_id, us),
                                                 addr)

    def _on_set_mode(self, msg, addr) -> None:
        if msg.target_system != self.sysid:
            return
        main, sub = decode_custom_mode(msg.custom_mode)
        mode = Mode.from_px4(main, sub)
        if mode is not None:
            self._request_mode(mode)

    def _on_set_position_target(self, msg, addr) -> None:
        self._take_offboard(msg.target_system, msg.target_component, msg.coordinate_frame,
                            msg)

    def _take_offboard(self, target_system: int, target_component: int,
                       coordinate_frame: int, target) -> None:
        """An offboard setpoint arrived (``target``: the message, or its OffboardTarget)."""
        if not self._for_me(target_system, target_component):
            return
        if coordinate_frame not in _OFFBOARD_FRAMES:
            self.counters["foreign"] += 1
            return
        self.counters["setpoints"] += 1
        self._last_offboard_sp = self.now
        self._offboard_sp = target if type(target) is OffboardTarget else \
            OffboardTarget.of(target)
        if self.mode is Mode.OFFBOARD:
            self._sp_due = self.now

    # --- parameters -------------------------------------------------------------------

    def _param_value(self, name: str, addr) -> None:
        names = list(PARAMS)
        spec = PARAMS[name]
        self._send(
            self._mav.param_value_encode(
                name.encode(), param_to_wire(self.params[name], spec.type), spec.type,
                len(names), names.index(name),
            ),
            addr,
        )

    def _on_param_request_list(self, msg, addr) -> None:
        if self._for_me(msg.target_system, msg.target_component):
            for name in PARAMS:
                self._param_value(name, addr)

    def _on_param_request_read(self, msg, addr) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        names = list(PARAMS)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._param_value(names[msg.param_index], addr)
            return
        name = _param_name(msg.param_id)
        if name in PARAMS:
            self._param_value(name, addr)

    def _on_param_set(self, msg, addr) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name = _param_name(msg.param_id)
        spec = PARAMS.get(name)
        if spec is None:
            return  # PX4 stays silent on unknown parameters; the client times out
        value = param_from_wire(msg.param_value, spec.type)
        if spec.minimum <= value <= spec.maximum and math.isfinite(value):
            self.params[name] = float(int(value)) if spec.type == INT32 else value
            self._update_setpoint()
        self._param_value(name, addr)

    # --- flight logic -----------------------------------------------------------------

    def _set_mode(self, mode: Mode, now: float) -> None:
        if mode is not self.mode:
            self.mode = mode
            self._event(now, f"mode {mode.name}")
            self._changed()
        self._update_setpoint()

    def _enter_hold(self, now: float, mode: Mode = Mode.HOLD) -> None:
        s = self._sense
        self._hold_pos = s.pos.copy()
        self._hold_yaw = s.yaw
        self._set_mode(mode, now)

    def _enter_takeoff(self, now: float, height: float) -> None:
        s = self._sense
        self._hold_pos = s.pos.copy()
        self._hold_yaw = s.yaw
        self._takeoff_target_z = self.home_local[2] - height
        self._set_mode(Mode.TAKEOFF, now)

    def _enter_land(self, now: float) -> None:
        self._hold_pos = self._sense.pos.copy()
        self._hold_yaw = self._sense.yaw
        self._set_mode(Mode.LAND, now)

    def _enter_rtl(self, now: float) -> None:
        self._hold_pos = self._sense.pos.copy()
        self._hold_yaw = self._sense.yaw
        self._rtl_phase = "climb"
        self._set_mode(Mode.RTL, now)

    def _disarm(self, now: float, why: str) -> None:
        self.armed = False
        self.takeoff_state = TakeoffState.DISARMED
        self._land.forced = False  # disarmed counts as landed anyway
        self._event(now, why)
        # PX4 (UserModeIntention::onDisarm) leaves the modes that prevent arming (LAND, RTL,
        # TAKEOFF) on disarm: a vehicle that landed reports HOLD again, as MAVSDK sees.
        if self.mode in (Mode.OFFBOARD, Mode.TAKEOFF, Mode.LAND, Mode.RTL):
            self._enter_hold(now)
        self._update_setpoint()
        self._changed()

    def _update_landed(self, now: float, sense: Sense) -> None:
        if self.config.instant_land_detector:
            self._land.update(now, sense.on_ground, False, 0.0, (0.0, 0.0), self._rng)
        else:
            # PX4: when not armed, consider ground contact (and, after the stages, landed).
            contact = sense.on_ground or not self.armed
            powered = (self.armed and not self.failed
                       and self.takeoff_state >= TakeoffState.RAMPUP)
            self._land.update(now, contact, powered, self.params["LNDMC_TRIG_TIME"],
                              self.config.land_detect_extra, self._rng)
        if self._land.landed != self.landed:
            self._set_landed(now, self._land.landed)

    def _set_landed(self, now: float, landed: bool) -> None:
        self.landed = landed
        self._landed_since = now
        if landed:
            self._event(now, "Landing detected")
        else:
            self._airborne_since_arming = True
            self._event(now, "Takeoff detected")

    def _update_battery(self, dt: float) -> None:
        if self.armed and not self.failed:
            self.battery = max(0.0, self.battery - dt / self.config.battery_flight_time)
        else:
            self.battery = max(0.0, self.battery - dt / (50.0 * self.config.battery_flight_time))

    def _update_takeoff_state(self, now: float) -> None:
        """PX4's TakeoffHandling: spool-up, wait for a takeoff request, ramp, flight."""
        p = self.params
        state = self.takeoff_state
        if not self.armed:
            state = TakeoffState.DISARMED
        elif state is TakeoffState.DISARMED:
            state = TakeoffState.SPOOLUP
        if state is TakeoffState.SPOOLUP and now - self._armed_since >= p["COM_SPOOLUP_TIME"]:
            state = TakeoffState.READY
        if state is TakeoffState.READY and self._wants_takeoff():
            state = TakeoffState.RAMPUP
            self._ramp_since = now
        if state is TakeoffState.RAMPUP and self._ramp(now, state) >= 1.0:
            state = TakeoffState.FLIGHT
        if (state is TakeoffState.FLIGHT and self.landed and not self._land.forced
                and self._landed_since > self._ramp_since):
            # Landed again since this takeoff began (not: not yet off the ground).
            state = TakeoffState.READY
        self.takeoff_state = state

    def _ramp(self, now: float, state: TakeoffState | None = None) -> float:
        """Share [0, 1] of the climb speed the takeoff ramp allows now."""
        state = self.takeoff_state if state is None else state
        if state < TakeoffState.RAMPUP:
            return 0.0
        if state is TakeoffState.FLIGHT:
            return 1.0
        t = self.params["MPC_TKO_RAMP_T"]
        return 1.0 if t <= 0 else min(1.0, (now - self._ramp_since) / t)

    def _wants_takeoff(self) -> bool:
        """Does the current mode ask for height (PX4 FlightTask ``_checkTakeoff``)?"""
        z = self._sense.pos[2]
        if self.mode is Mode.TAKEOFF:
            return self._takeoff_target_z < z - TAKEOFF_TRIGGER_HEIGHT
        if self.mode is Mode.RTL and self._rtl_phase == "climb":
            return True
        sp = self._mode_setpoint()
        return bool((math.isfinite(sp.pos[2]) and sp.pos[2] < z - TAKEOFF_TRIGGER_HEIGHT)
                    or sp.vel[2] < -TAKEOFF_TRIGGER_SPEED)

    def _update_flight(self, now: float, dt: float) -> None:
        p = self.params
        if self.armed and self.landed and not self.failed:
            if self._airborne_since_arming:
                limit = p["COM_DISARM_LAND"]
                if limit >= 0 and now - self._landed_since >= limit:
                    self._disarm(now, "Disarmed by landing")
            else:
                limit = p["COM_DISARM_PRFLT"]
                if (limit >= 0 and now - self._armed_since >= limit
                        and self.mode not in (Mode.TAKEOFF, Mode.OFFBOARD)):
                    self._disarm(now, "Disarmed by auto preflight disarming")
        if (self.mode in (Mode.HOLD, Mode.POSCTL) and self.landed
                and self.takeoff_state < TakeoffState.RAMPUP):
            # On the ground PX4 keeps resetting the hold position to where the vehicle is:
            # a drifting height estimate must not read as a request to take off.
            self._hold_pos = self._sense.pos.copy()
            self._hold_yaw = self._sense.yaw
        self._update_takeoff_state(now)

        if self.mode is Mode.OFFBOARD and now - self._last_offboard_sp > p["COM_OF_LOSS_T"]:
            self.failsafe = "offboard lost"
            self._failsafe_since = now
            self._event(now, "Failsafe: no offboard signal, hold", mavlink.MAV_SEVERITY_WARNING)
            self._enter_hold(now)
        if self.failsafe and self.mode is Mode.HOLD:
            if now - self._failsafe_since >= p["COM_FAIL_ACT_T"]:
                self._failsafe_action(now)

        if self.mode is Mode.TAKEOFF:
            z = self._sense.pos[2]
            if abs(z - self._takeoff_target_z) < 0.1 and not self.landed:
                self._hold_pos[2] = self._takeoff_target_z
                self._set_mode(Mode.HOLD, now)
            else:
                # The target climbs no faster than the takeoff ramp lets the vehicle.
                step = p["MPC_TKO_SPEED"] * self._ramp(now) * dt
                target = self._takeoff_target_z
                ramp = self._hold_pos[2]
                self._hold_pos[2] = max(target, ramp - step) if target < ramp else min(
                    target, ramp + step)
        elif self.mode is Mode.RTL:
            self._rtl_step(now, dt)
        self._update_setpoint()

    def _failsafe_action(self, now: float) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        self.failsafe = None
        if action == 3 and self.armed:
            self._event(now, "Failsafe action: RTL", mavlink.MAV_SEVERITY_WARNING)
            self._enter_rtl(now)
        elif action == 5:
            self._event(now, "Failsafe action: hold", mavlink.MAV_SEVERITY_WARNING)
        elif action in (6, 7):
            self._event(now, "Failsafe action: terminate", mavlink.MAV_SEVERITY_CRITICAL)
            self._disarm(now, "Disarmed by failsafe")
        elif self.rc_present:
            # Position/altitude/manual with the pilot's RC: position mode, sticks centred.
            self._event(now, "Failsafe action: position mode", mavlink.MAV_SEVERITY_WARNING)
            self._enter_hold(now, Mode.POSCTL)
        elif self.armed:
            # Position/altitude/manual need RC, which this vehicle does not have: land.
            self._event(now, "Failsafe action: land", mavlink.MAV_SEVERITY_WARNING)
            self._enter_land(now)

    def _rtl_step(self, now: float, dt: float) -> None:
        p = self.params
        s = self._sense
        return_z = self.home_local[2] - p["RTL_RETURN_ALT"]
        if self._rtl_phase == "climb":
            if s.pos[2] <= return_z + 0.2:
                self._rtl_phase = "return"
            else:
                step = p["MPC_TKO_SPEED"] * self._ramp(now) * dt
                self._hold_pos[2] = max(return_z, self._hold_pos[2] - step)
        if self._rtl_phase == "return":
            delta = self.home_local[:2] - self._hold_pos[:2]
            dist = float(np.hypot(*delta))
            stepd = p["MPC_XY_CRUISE"] * dt
            if dist <= stepd:
                self._hold_pos[:2] = self.home_local[:2]
                if float(np.hypot(*(self.home_local[:2] - s.pos[:2]))) < 0.3:
                    self._rtl_phase = "land"
                    self._event(now, "RTL: landing at home")
            else:
                self._hold_pos[:2] += delta / dist * stepd

    def _mode_setpoint(self) -> Setpoint:
        """What the current mode asks for, before arming and the takeoff ramp are applied.

        Its vectors are new arrays where they differ from the shared read-only zero and
        NaN vectors (``_ZERO3``, ``_NAN3``): called on every update, and allocation was a
        good part of a 1,000-vehicle fleet's time."""
        p = self.params
        limits = np.array([p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"]])
        mode = self.mode
        if mode is Mode.OFFBOARD and self._offboard_sp is not None:
            sp = Setpoint(vel=_ZERO3, pos=_NAN3, vel_limits=limits)
            self._offboard_setpoint(sp, self._offboard_sp)
            return sp
        pos = self._hold_pos.copy()
        if mode is Mode.LAND or (mode is Mode.RTL and self._rtl_phase == "land"):
            pos[2] = np.nan
            return Setpoint(vel=np.array([0.0, 0.0, p["MPC_LAND_SPEED"]]), pos=pos,
                            yaw=self._hold_yaw, vel_limits=limits)
        return Setpoint(vel=_ZERO3, pos=pos, yaw=self._hold_yaw, vel_limits=limits)

    def _update_setpoint(self) -> None:
        self._make_setpoint(self.now)

    def _make_setpoint(self, now: float) -> None:
        """``_sp`` from the mode's setpoint, arming and the takeoff ramp at ``now``."""
        self._sp_due = None
        sp = self._mode_setpoint()
        sp.motors_on = (self.armed and not self.failed
                        and self.takeoff_state >= TakeoffState.RAMPUP)
        if self.takeoff_state is TakeoffState.RAMPUP:
            sp.vel_limits[1] *= self._ramp(now)
        if not sp.motors_on:
            sp.pos = _NAN3
            sp.vel = _ZERO3
        self._sp = sp

    def _offboard_setpoint(self, sp: Setpoint, msg: OffboardTarget) -> None:
        tm = msg.type_mask
        frame = msg.coordinate_frame
        body = frame in _BODY_FRAMES
        if body:
            yaw_now = self._sense.yaw
            c, s = math.cos(yaw_now), math.sin(yaw_now)
        vel = _ZERO3
        if not tm & TM_VEL:
            vx, vy = (c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy) if body else \
                (msg.vx, msg.vy)
            vel = np.array([vx, vy, msg.vz], dtype=float)
        pos = _NAN3
        if not tm & TM_POS:
            px, py = (c * msg.x - s * msg.y, s * msg.x + c * msg.y) if body else \
                (msg.x, msg.y)
            pos = np.array([px, py, msg.z], dtype=float)
            if frame in _OFFSET_FRAMES:
                pos += self._sense.pos
        sp.vel, sp.pos = vel, pos
        if not tm & TM_YAW:
            sp.yaw = float(msg.yaw)
        elif not tm & TM_YAW_RATE:
            sp.yaw = math.nan
            sp.yaw_rate = float(msg.yaw_rate)
        else:
            sp.yaw = math.nan


def _int_param(value: float, default: int = 0) -> int:
    """A command's integer parameter; MAVLink clients send NaN for "unused" (MAVSDK does)."""
    return int(round(value)) if math.isfinite(value) else default


def _param_name(param_id: str | bytes) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode(errors="replace")
    return param_id.rstrip("\x00")
