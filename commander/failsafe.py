"""Failsafe rules of the mission loop: pure functions of time, fleet view and vehicle state.

One call per control tick decides which vehicles leave the formation and what, if
anything, is sent to them; the loop only applies the actions. Rules, in order, each
applied only to vehicles still in the formation unless said otherwise:

``stale``        no position for ``stale_timeout`` since the loop could last listen ->
                 LOST; nothing is sent (nothing would arrive).
``returned``     a LOST vehicle is heard again -> OUT with the ``link_loss`` action, but
                 a vehicle that is back on the ground (landed or disarmed, and reported
                 at ground height) is only marked DOWN: NAV_LAND is never sent to a
                 vehicle on the ground.
``disarmed``     the heartbeat says disarmed (PX4's land detector fired in the air, a
                 pilot's kill switch, its own failsafe) -> RELEASED; never commanded again.
``landed``       PX4 reports ON_GROUND (a true or a false landing detection) -> RELEASED.
``mode``         the vehicle left OFFBOARD (a pilot took over, PX4 switched to a
                 failsafe mode) -> RELEASED, or OUT with LAND if ``mode_change: land``.
``geofence``     the reported position is outside the fence -> OUT with HOLD.
``battery``      charge at or below the threshold -> OUT with the low-battery action.
``min_vehicles`` fewer vehicles in the formation than required -> abort the mission.

Each rule reads only telemetry that arrives with the heartbeat or faster (HEARTBEAT at
1 Hz, EXTENDED_SYS_STATE, LOCAL_POSITION_NED), so a vehicle leaves the formation within
one heartbeat of the event. A vehicle that left is still physically there until it is
known to be on the ground (``still_flying``): the control law keeps it as an obstacle.
"Known to be on the ground" needs both PX4's word (landed, or disarmed) and a reported
height within ``GROUND_HEIGHT`` of the ground: after a false landing detection PX4 says
"landed" while the vehicle still flies, until it disarms and falls.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .dialect.constants import LANDED_ON_GROUND
from .dialect.px4 import PX4_MAIN_OFFBOARD, decode_custom_mode, mode_name
from .params import check, param

GROUND_HEIGHT = 0.3
"""[m] above its takeoff point, a vehicle reported this low counts as on the ground."""


class Status(enum.IntEnum):
    """Where a vehicle stands with respect to the formation."""

    FORMATION = 0
    """In the game, commanded every tick."""
    LOST = 1
    """No telemetry: not commanded; its last known position is extrapolated."""
    OUT = 2
    """Sent out of the formation by the ground (hold, land or RTL)."""
    RELEASED = 3
    """Left the formation by itself (disarmed, landed, another mode): never commanded."""
    DOWN = 4
    """Known to be on the ground after leaving."""


@dataclass(frozen=True)
class FleetState:
    """What the ground station knows at one instant, row i = vehicle i (system id i+1)."""

    t_position: np.ndarray
    """Receive time of the last position [s], (N,)."""
    position: np.ndarray
    """Last reported position [m, mission frame NED], (N, 3)."""
    armed: np.ndarray
    """Heartbeat armed flag, (N,) bool."""
    custom_mode: np.ndarray
    """PX4 custom_mode of the last heartbeat, (N,) int."""
    landed_state: np.ndarray
    """MAV_LANDED_STATE of the last EXTENDED_SYS_STATE, (N,) int."""
    battery: np.ndarray
    """Remaining charge [0..1], NaN if unknown, (N,)."""


@dataclass(frozen=True)
class SafetySettings:
    """The rules' settings; the mission's ``safety`` section is built from these fields."""

    stale_timeout: float = param(1.0, unit="s", gt=0, doc=(
        "Telemetry older than this marks a vehicle stale (LOST)."))
    link_loss: Literal["hold", "land"] = param("hold", doc=(
        "Action for a vehicle whose link returns: hold or land."))
    mode_change: Literal["release", "land"] = param("release", doc=(
        "A vehicle that leaves OFFBOARD mid-mission (a pilot took over, PX4's own "
        "failsafe): release leaves it to whoever has it now, land sends it LAND."))
    geofence: tuple[tuple[float, float, float], tuple[float, float, float]] | None = param(
        None, unit="m, NED", doc="Box (lo, hi) a vehicle must stay in; None = no fence.")
    low_battery_threshold: float = param(0.2, ge=0, le=1, doc=(
        "Remaining charge fraction that triggers the low-battery action."))
    low_battery_action: Literal["land", "rtl", "hold"] = param("land", doc=(
        "What a vehicle at or below the threshold is sent."))
    min_vehicles: int = param(1, ge=1, doc=(
        "Abort the mission (land all) below this many vehicles in the formation."))

    def __post_init__(self) -> None:
        check(self)


@dataclass(frozen=True)
class Action:
    """One vehicle leaves the formation: its new status, why, and what to send it."""

    index: int
    status: Status
    reason: str
    command: str | None = None
    """``hold``, ``land``, ``rtl`` or None (send nothing)."""

    @property
    def sysid(self) -> int:
        """The vehicle's number in a fleet numbered 1..N (the in-process simulator); a run
        over MAVLink names it by its system id, ``SwarmRun.sysids[index]``."""
        return self.index + 1


@dataclass(frozen=True)
class Decision:
    actions: list[Action]
    abort: str | None = None
    """Reason to abort the mission, if the fleet can no longer fly it."""


def failsafe_actions(now: float, fleet: FleetState, status: np.ndarray,
                     safety: SafetySettings, listening_since: float = -np.inf) -> Decision:
    """The actions of this tick. ``status`` (N,) holds each vehicle's :class:`Status`.

    ``listening_since``: commander time the loop last resumed after a stall of its own;
    silence counts only from then (datagrams wait unread while the loop is stalled, and
    that is not the vehicles' fault).
    """
    status = np.asarray(status)
    n = status.shape[0]
    done = np.zeros(n, dtype=bool)  # one action per vehicle and tick
    actions: list[Action] = []

    def take(mask: np.ndarray, make) -> None:
        for i in np.flatnonzero(mask & ~done):
            actions.append(make(int(i)))
            done[i] = True

    inform = status == Status.FORMATION
    stale = now - np.maximum(fleet.t_position, listening_since) > safety.stale_timeout
    # On the ground: PX4 says landed (or the vehicle is disarmed) *and* its reported height
    # is that of the ground. The land detector alone is not enough: a false detection in
    # the air says "landed" seconds before the vehicle comes down.
    with np.errstate(invalid="ignore"):
        low = -np.asarray(fleet.position, dtype=float)[:, 2] < GROUND_HEIGHT
    on_ground = ((fleet.landed_state == LANDED_ON_GROUND) | ~fleet.armed) & low
    take(inform & stale, lambda i: Action(
        i, Status.LOST, f"no telemetry for {safety.stale_timeout:g} s"))
    back = (status == Status.LOST) & ~stale
    take(back & on_ground, lambda i: Action(i, Status.DOWN, "link returned, on the ground"))
    take(back, lambda i: Action(i, Status.OUT, "link returned", safety.link_loss))
    take(inform & ~fleet.armed, lambda i: Action(i, Status.RELEASED, "disarmed in the air"))
    take(inform & (fleet.landed_state == LANDED_ON_GROUND),
         lambda i: Action(i, Status.RELEASED, "landing detected"))
    main_mode, _ = decode_custom_mode(np.asarray(fleet.custom_mode, dtype=np.int64))
    left = inform & (main_mode != PX4_MAIN_OFFBOARD)
    if safety.mode_change == "land":
        take(left, lambda i: Action(i, Status.OUT, f"left OFFBOARD for "
                                    f"{mode_name(int(fleet.custom_mode[i]))}", "land"))
    else:
        take(left, lambda i: Action(i, Status.RELEASED, f"left OFFBOARD for "
                                    f"{mode_name(int(fleet.custom_mode[i]))}"))
    if safety.geofence is not None:
        lo, hi = (np.asarray(c, dtype=float) for c in safety.geofence)
        with np.errstate(invalid="ignore"):
            outside = np.any((fleet.position < lo) | (fleet.position > hi), axis=1)
        take(inform & outside, lambda i: Action(i, Status.OUT, "geofence breach", "hold"))
    with np.errstate(invalid="ignore"):
        low = fleet.battery <= safety.low_battery_threshold
    take(inform & low, lambda i: Action(i, Status.OUT, f"battery {fleet.battery[i]:.0%}",
                                        safety.low_battery_action))
    # Vehicles that left earlier and are now known to be on the ground.
    gone = np.isin(status, (Status.OUT, Status.RELEASED)) & on_ground & ~stale
    take(gone, lambda i: Action(i, Status.DOWN, "on the ground"))

    after = status.copy()
    for a in actions:
        after[a.index] = a.status
    healthy = int((after == Status.FORMATION).sum())
    abort = None
    if healthy < safety.min_vehicles:
        abort = (f"only {healthy} vehicle(s) left in the formation, the mission needs at "
                 f"least {safety.min_vehicles}")
    return Decision(actions, abort)


def still_flying(status: np.ndarray) -> np.ndarray:
    """Vehicles out of the formation but not known to be on the ground, (N,) bool: they
    stay in the avoidance and the separation filter as obstacles."""
    status = np.asarray(status)
    return np.isin(status, (Status.LOST, Status.OUT, Status.RELEASED))


@dataclass(frozen=True)
class DroppedObstacleParams:
    """How a vehicle outside the formation is kept as an obstacle."""

    extrapolate: float = param(1.3, unit="s", ge=0, doc=(
        "Longest time its last velocity is extrapolated: PX4 keeps flying the last setpoint "
        "until COM_OF_LOSS_T (1 s) has passed without a new one, then brakes into a hold "
        "(about 0.3 s at these speeds)."))
    growth: float = param(0.25, unit="m/s", ge=0, doc=(
        "Uncertainty growth with the age of its data (drift in hold, wind)."))
    base: float = param(0.05, unit="m", ge=0, doc=(
        "Uncertainty of fresh data (positioning noise)."))
    max_radius: float = param(0.3, unit="m", ge=0, doc=(
        "Bound of the uncertainty: a hovering vehicle does not wander off without end (PX4 "
        "holds a hover within a few decimetres)."))

    def __post_init__(self) -> None:
        check(self)


def dropped_obstacles(position: np.ndarray, velocity: np.ndarray, age: np.ndarray,
                      params: DroppedObstacleParams = DroppedObstacleParams()
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Predicted centres (M, 3) and uncertainty radii (M,) of vehicles outside the formation.

    position, velocity (M, 3) last known [m, m/s]; age (M,) of that data [s]. The centre is
    extrapolated with the last velocity for at most ``extrapolate`` seconds; the radius
    grows linearly with the age, from ``base`` up to ``max_radius``.
    """
    age = np.maximum(np.asarray(age, dtype=float), 0.0)
    vel = np.nan_to_num(np.asarray(velocity, dtype=float))
    centre = np.asarray(position, dtype=float) + vel * np.minimum(age, params.extrapolate)[:, None]
    radius = np.minimum(params.base + params.growth * age, params.max_radius)
    return centre, radius
