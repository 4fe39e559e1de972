"""What the station tells its driver: small frozen records, taken with ``next_event()``.

As aioquic's ``QuicConnection`` does, the sans-IO station never calls back into the
program that drives it: whatever happened while it took a message or a timer (a command
answered, a mode or the armed flag changed, a vehicle fell silent or came back) is queued
as one of these, in the order it happened, and the driver takes them when it is ready.
Each carries ``t``, the commander time [s] of the message or timer that caused it.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import CommandError
from .ids import vehicle_name


@dataclass(frozen=True)
class VehicleHeard:
    """The first message of a system id (its link exists from now on)."""

    sysid: int
    t: float


@dataclass(frozen=True)
class CommandFinished:
    """A command is over: acknowledged, refused, superseded or never acknowledged."""

    sysid: int
    command: int
    """MAV_CMD."""
    result: int | None
    """MAV_RESULT of the final COMMAND_ACK; None when no ACK ended it."""
    error: CommandError | None
    """None when accepted."""
    t: float


@dataclass(frozen=True)
class ModeChanged:
    """The heartbeat shows another PX4 mode (the first heartbeat changes it from UNKNOWN)."""

    sysid: int
    old: str
    new: str
    t: float


@dataclass(frozen=True)
class ArmedChanged:
    """The heartbeat's armed flag changed, or was reported for the first time."""

    sysid: int
    armed: bool
    t: float


@dataclass(frozen=True)
class LandedStateChanged:
    """EXTENDED_SYS_STATE reports another MAV_LANDED_STATE."""

    sysid: int
    old: int
    new: int
    t: float


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT, chunks reassembled (MAV_SEVERITY: 0 emergency ... 7 debug)."""

    sysid: int
    severity: int
    text: str
    t: float


@dataclass(frozen=True)
class VehicleStale:
    """Nothing heard from the vehicle for the station's ``stale_timeout``."""

    sysid: int
    last_heard: float
    """Receive time of its last message [s]."""
    t: float


@dataclass(frozen=True)
class VehicleReturned:
    """A stale vehicle is heard again."""

    sysid: int
    silent_for: float
    """[s] since its last message before this one."""
    t: float


@dataclass(frozen=True)
class SecondSource:
    """Frames claiming this system id came from another route than the one it was
    discovered on; they are dropped (and counted), and this is said once per source."""

    sysid: int
    source: str
    """The other route, as ``host:port``."""
    t: float

    @property
    def text(self) -> str:
        return (f"vehicle {vehicle_name(self.sysid)}: frames from a second source "
                f"{self.source} ignored")


@dataclass(frozen=True)
class RouteChanged:
    """The vehicle's pinned route went silent and it is heard again, steadily, on another
    one: from now on only the new route is believed (see ``VehicleLink.admit``)."""

    sysid: int
    old: str
    new: str
    t: float

    @property
    def text(self) -> str:
        return f"vehicle {vehicle_name(self.sysid)}: route changed from {self.old} to {self.new}"


@dataclass(frozen=True)
class VehicleRebooted:
    """time_boot_ms went back by a lot and stayed there, with a heartbeat in between:
    the vehicle restarted, and its samples are ordered on the new clock."""

    sysid: int
    old_boot_ms: int
    """The newest time_boot_ms accepted before the restart."""
    new_boot_ms: int
    t: float

    @property
    def text(self) -> str:
        return (f"vehicle {vehicle_name(self.sysid)}: rebooted (time_boot_ms {self.old_boot_ms} -> "
                f"{self.new_boot_ms})")


@dataclass(frozen=True)
class TimesyncUnanswered:
    """The vehicle answered none of the station's first TIMESYNC requests: its data age is
    taken from receive times from now on (said once per vehicle; if answers come later,
    they are used)."""

    sysid: int
    requests: int
    """Requests sent so far."""
    t: float

    @property
    def text(self) -> str:
        return (f"vehicle {vehicle_name(self.sysid)}: no answer to {self.requests} TIMESYNC "
                "requests; its data age is taken from receive times and its uplink delay as 0")


LinkEvent = (VehicleHeard | CommandFinished | ModeChanged | ArmedChanged | LandedStateChanged
             | StatusText | VehicleStale | VehicleReturned | SecondSource | RouteChanged
             | VehicleRebooted | TimesyncUnanswered)

LINK_NOTICES = (SecondSource, RouteChanged, VehicleRebooted, TimesyncUnanswered)
"""Events the run writes to its events log as they are (each has ``sysid`` and ``text``)."""
