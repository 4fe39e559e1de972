"""One mission flown over MAVLink: set-up, the phases, the control loop and the outcome."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sitl.faults import VehicleFaults
from sitl.fleet import MAX_VEHICLES, Fleet, network_sizes

from ..arrival import ArrivalJudge
from ..dialect import DEFAULT_HOME, GeoPoint, mavlink
from ..dialect.signing import Signing
from ..failsafe import FleetState, Status, dropped_obstacles, failsafe_actions, still_flying
from ..link import urls
from ..link.events import LINK_NOTICES, ArmedChanged, LandedStateChanged, VehicleHeard
from ..link.mirror import Mirror
from ..link.pacing import INITIAL_WINDOW
from ..link.protocol import (
    CommandError,
    FleetView,
    PendingCommand,
    Station,
    VehicleLink,
    vehicle_id,
    vehicle_list,
    vehicle_name,
)
from ..link.timesync import TIMESYNC_INTERVAL
from ..link.transport import Transport, mav_factory
from ..mission import Mission
from ..record import Recorder, TickRecord, run_dir_name
from ..tick import FormationControl, StationLag
from . import phases
from .display import Display, FleetSnapshot
from .emulator import emulator_config, free_port_base
from .phases import PhaseFailed
from .summary import EXIT_CODES, write_summary

LEAN_FROM = MAX_VEHICLES + 1
"""From this many vehicles (more than one MAVLink network holds) the ground station asks
only for what it reads: LOCAL_POSITION_NED at the control rate and no GLOBAL_POSITION_INT,
ATTITUDE, BATTERY_STATUS, HOME_POSITION or GPS_GLOBAL_ORIGIN streams (the last two it
requests when it builds the frame), EXTENDED_SYS_STATE and SYS_STATUS at 1 Hz
(``phases.LEAN_STREAMS``), asked once
a vehicle is heard and again at connect only where refused or unanswered, and it
repeats a setpoint only when a control tick is half a period late
(``lean_setpoint_rate``). At 1,000 vehicles the receive path was most of the commander's
time."""
STALL_EXCUSE = 0.25
"""A stall of the loop longer than this share of ``stale_timeout`` restarts the vehicles'
silence clocks; shorter overruns do not (else a loop that is always a little late would
never declare any vehicle lost)."""
AGE_WINDOW = 20
"""Control ticks over which the live table's data age is the median (1 s at 20 Hz)."""


class MissionAborted(Exception):
    """The operator (or a failsafe) ended the mission."""


CLOCK_RATE_TOLERANCE = 0.02
"""A vehicle clock faster or slower than the station's by more than this is named."""


@dataclass
class RunOptions:
    """How ``swarm run`` flies a mission."""

    connect: list[str] | list[list[str]] | None = None
    """Connection strings; None starts the bundled emulator. A list of strings is one
    MAVLink network (every link shares the system ids 1..254); a list of lists is one
    network per inner list, for fleets larger than 254: the mission's vehicles split over
    them in order as ``sitl.fleet.network_sizes`` does, system ids from 1 on each."""
    speed: float = 1.0
    """Time scale of emulator and commander (PX4_SIM_SPEED_FACTOR)."""
    solver: str | None = None
    out_dir: Path = Path("runs")
    display: str = "live"
    """``live`` (terminal status line), ``quiet`` or ``json`` (JSON lines on stdout)."""
    abort_action: str = "land"
    """``land`` or ``hold``."""
    kill_on_abort: bool = False
    """Force-disarm (motors stop!) instead of the abort action. Explicit only."""
    connect_timeout: float = 10.0
    """[s] of commander time to hear every vehicle."""
    faults: list[VehicleFaults] | None = None
    """Fault injection for the bundled emulator."""
    seed: int | None = None
    plots: bool = True
    mirror: str | None = None
    """Connection string of a ground station (QGroundControl, MAVProxy) to show every
    vehicle's MAVLink to, e.g. ``udpout://127.0.0.1:14550``; None: no mirror."""
    mirror_rw: bool = False
    """Pass the mirror's messages to the vehicles they address (else dropped and counted)."""
    emulator: dict[str, Any] = field(default_factory=dict)
    """Extra FleetConfig fields for the bundled emulator (tests, experiments); ``params``
    (PX4 parameters) is added to the ones the run sets, the others replace the field."""
    key: bytes | None = None
    """MAVLink 2 signing key (``--key FILE``): every frame sent is signed, only correctly
    signed frames are believed. None: unauthenticated links (warned once per run)."""
    provision: bool = False
    """Send the key by SETUP_SIGNING to vehicles heard unsigned (PX4 without a key takes
    the first key on any link, unsigned, while disarmed). The bundled emulator then starts
    without a key."""
    command_window: int | None = INITIAL_WINDOW
    """Requests (commands, parameter reads) in flight at first across the fleet, then
    paced to how fast the vehicles answer (``commander.link.pacing``); None: every
    request goes out at once (as before the window; for comparisons)."""


@dataclass
class RunResult:
    outcome: str
    """``completed``, ``degraded``, ``failed`` or ``aborted``."""
    reason: str
    run_dir: Path
    summary: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return EXIT_CODES.get(self.outcome, 1)


@dataclass
class Departure:
    """A vehicle that left the formation: when, why, and what it was sent."""

    t: float
    status: Status
    why: str
    command: str | None



@contextlib.contextmanager
def steady_heap():
    """The mission loop with what is alive at its start left out of the garbage
    collector's passes (``gc.freeze``), given back to it afterwards.

    The links, the telemetry views and the run's records of connect and preflight are
    long-lived, and a full pass of the collector visits every one of them: at 1,000
    vehicles that was a 172 ms stop of the event loop, two control ticks late. Frozen,
    a pass visits only what the loop itself made since. Nothing is collected first: that
    would be the same stop, at the moment the vehicles have just switched to OFFBOARD and
    wait for setpoints (and half a second in a process holding three million objects);
    what garbage there is waits for the end of the mission."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()

class SwarmRun:
    """One mission flown over MAVLink."""

    def __init__(self, mission: Mission, options: RunOptions, *,
                 display: Display | None = None):
        self.mission = mission
        self.opt = options
        self.n = mission.n
        self.groups = urls.network_groups(options.connect) if options.connect else None
        """Connection strings per MAVLink network (None: the bundled emulator's)."""
        self.network_count = (len(self.groups) if self.groups
                              else -(-self.n // MAX_VEHICLES))
        try:
            sizes = network_sizes(self.n, self.network_count)
        except ValueError:
            sizes = [self.n]  # refused by setup, naming the cause
        self.sysids = [vehicle_id(k, 1 + j) for k, size in enumerate(sizes)
                       for j in range(size)]
        """Vehicle ids (``commander.link.protocol.vehicle_id``) in mission order: on one
        network, system id 1 + i; on several, 256 * network + the system id there."""
        self.method = options.solver or mission.solver.name
        self.lean = self.n >= LEAN_FROM
        """Ask only for the telemetry the commander reads (``LEAN_FROM``)."""
        self.display = display or Display(options.display)
        self.fleet: Fleet | None = None
        self.transport: Transport | None = None
        self.signing: Signing | None = None
        self.station: Station | None = None
        self.view: FleetView | None = None
        """The station's telemetry arrays, row i = vehicle i."""
        self.recorder: Recorder | None = None
        self.phase = "setup"
        self._t0_wall = 0.0
        self._abort = asyncio.Event()
        self._abort_reason = ""
        self._signals = 0
        self.offsets = np.zeros((self.n, 3))
        self.ref: GeoPoint | None = None
        self.status = np.full(self.n, Status.FORMATION, dtype=np.int64)
        """Each vehicle's :class:`commander.failsafe.Status`."""
        self.departures: dict[int, Departure] = {}
        """By system id: the first time each vehicle left the formation."""
        self.why: dict[int, str] = {}
        """By system id: the reason of the last failsafe action (the live table's column)."""
        self.mirror: Mirror | None = None
        self.overruns = 0
        self._listening_since = -math.inf
        """Commander time the loop last resumed after stalling (see failsafe_actions)."""
        self.jitter_ms: list[float] = []
        self.station_lag_ms: list[float] = []
        """Per mission tick: from reading the samples to the setpoints sent [ms, commander
        time, as every time of the run]."""
        self._rate_named: set[int] = set()
        """System ids whose clock rate was reported (once each)."""
        self.age_recent = np.full((AGE_WINDOW, self.n), np.nan)
        """[s] the data age each vehicle's last ``AGE_WINDOW`` ticks were given (a ring,
        row k % AGE_WINDOW; NaN out of the formation): the live table's latency column."""
        self.end_time: float | None = None
        """Mission time the formation arrived (the metrics' end of mission)."""
        self.interventions = 0
        self.safety_filter: dict[str, Any] = {}
        """What the safety filter did over the mission: kind, interventions (vehicles whose
        command it changed, summed over ticks), QP solves, infeasible ticks (summary.json)."""
        self.sp0: np.ndarray | None = None  # setpoints sent per vehicle when the loop began
        self.t_last_tick: float | None = None
        self.mission_t0 = 0.0
        self.airborne = False
        """Some vehicle may be in the air: an abort must bring it down."""
        self.safety = mission.safety_settings()
        self.dropped_params = mission.dropped_obstacle_params()
        self.touchdowns: dict[int, list[float]] = {s: [] for s in self.sysids}
        self.armed_at: dict[int, float] = {}
        """By vehicle id: when it was last reported armed (the heartbeat's flag turning on),
        seen however briefly (``phases.arm``: PX4 disarming it before the fleet is armed)."""
        """By system id: the commander times PX4 reported the vehicle ON_GROUND after
        another landed state (the link's LandedStateChanged events)."""
        self._link_handlers: dict[type, Callable[[Any], None]] = {
            LandedStateChanged: self._landed_state_changed,
            ArmedChanged: self._armed_changed,
            **dict.fromkeys(LINK_NOTICES, lambda ev: self.event("link", ev.text, sysid=ev.sysid)),
        }
        """What the run does with the link's events; the rest it leaves: commands complete
        through the transport, and the failsafe rules read the fleet's arrays."""
        self._flush_after_events = False
        self._lean_asks: dict[int, dict[int, PendingCommand]] = {}
        """By vehicle id: the SET_MESSAGE_INTERVAL commands ``_ask_lean`` sent, by msg id."""
        if self.lean:
            self._link_handlers[VehicleHeard] = self._ask_lean

    # --- clock and helpers --------------------------------------------------------------

    def now(self) -> float:
        """Commander time [s]: wall time scaled by the speed factor."""
        return (asyncio.get_running_loop().time() - self._t0_wall) * self.opt.speed

    def links(self) -> list[VehicleLink]:
        assert self.station is not None
        return [self.station.link(s) for s in self.sysids]

    def event(self, kind: str, text: str, **fields: Any) -> None:
        t = self.now()
        if self.recorder is not None:
            self.recorder.event(t, kind, text=text, phase=self.phase, **fields)
        self.display.event(t, kind, text, **fields)

    def take_link_events(self) -> None:
        """Take the events the link queued since the last call, oldest first."""
        if self.transport is None:
            return
        self._flush_after_events = False
        for ev in self.transport.take_events():
            handler = self._link_handlers.get(type(ev))
            if handler is not None:
                handler(ev)
        if self._flush_after_events:  # one flush for what the handlers queued
            self.transport.flush()

    def _ask_lean(self, ev: VehicleHeard) -> None:
        """A large fleet's vehicle, heard for the first time, is asked at once for only the
        streams the commander reads (``LEAN_FROM``): at PX4's default rates a thousand
        vehicles send more than the ground station can decode while it waits to hear the
        last of them. ``phases.connect`` asks again once all are heard."""
        if self.station is None or self.transport is None or ev.sysid not in self.touchdowns:
            return
        lk, now = self.station.link(ev.sysid), self.now()
        streams = {phases.LPN_ID: self.position_rate(), **phases.LEAN_STREAMS}
        self._lean_asks[ev.sysid] = {msg_id: lk.set_message_interval(msg_id, hz, now)
                                     for msg_id, hz in streams.items()}
        self._flush_after_events = True

    def lean_asked(self, sysid: int) -> set[int]:
        """The msg ids whose SET_MESSAGE_INTERVAL of ``_ask_lean`` vehicle ``sysid``
        accepted (ACK ``MAV_RESULT_ACCEPTED``) or that is still in flight (the link
        retries it on its own); not those refused or unanswered after the retries."""
        return {m for m, p in self._lean_asks.get(sysid, {}).items()
                if not p.done or p.result == mavlink.MAV_RESULT_ACCEPTED}

    def _armed_changed(self, ev: ArmedChanged) -> None:
        if ev.armed:
            self.armed_at[ev.sysid] = ev.t

    def _landed_state_changed(self, ev: LandedStateChanged) -> None:
        if ev.new == mavlink.MAV_LANDED_STATE_ON_GROUND and ev.sysid in self.touchdowns:
            self.touchdowns[ev.sysid].append(ev.t)

    async def wait(self, pred: Callable[[], bool], timeout: float, phase: str,
                   progress: Callable[[], tuple[int, int]] | None = None,
                   paced: bool = False, params: bool = False,
                   until: float = math.inf) -> bool:
        """Wait for ``pred`` (commander seconds), showing progress, aborting on a signal.

        ``paced``: what is awaited are answers to requests, and the ``timeout`` runs only
        while none of the station's requests waits for its window
        (``commander.link.pacing``): time the station itself holds requests back is not
        the vehicles' delay. A slow fleet is then waited for, not failed, up to
        ``phases.PACED_WAIT_MAX`` longer (a link that cannot carry even the window fails), and
        never past ``until``. What counts is commands held back; with ``params``, the
        parameter reads too (they go after every command)."""
        assert self.transport is not None
        deadline = self.now() + timeout
        latest = min(until, deadline + phases.PACED_WAIT_MAX)
        pacer = self.station.pacer if paced and self.station is not None else None
        t_seen = self.now()

        def settled() -> bool:
            self.take_link_events()
            return pred() or self._abort.is_set()

        while True:
            if self._abort.is_set():
                raise MissionAborted(self._abort_reason)
            self.take_link_events()
            if pred():
                return True
            if pacer is not None:
                t = self.now()
                if pacer.holding(low=params):
                    deadline = max(deadline, min(latest, deadline + t - t_seen))
                t_seen = t
            if self.now() >= deadline:
                return False
            if progress is not None:
                done, total = progress()
                self.display.progress(time.monotonic(), phase, done, total)
            wait = min(0.25, deadline - self.now())
            await self.transport.wait_for(settled, wait)

    def reference(self) -> GeoPoint:
        o = self.mission.origin
        if o is not None:
            return GeoPoint(o.lat, o.lon, o.alt)
        return DEFAULT_HOME

    def position_rate(self) -> float:
        """LOCAL_POSITION_NED rate asked of every vehicle: one sample per control tick (a
        faster stream costs the ground station decoding time and buys nothing), at least
        20 Hz up to ``LEAN_FROM`` vehicles; from there exactly the control rate."""
        if self.lean:
            return self.mission.controller.rate
        return max(self.mission.controller.rate, 20.0)

    def lean_setpoint_rate(self) -> float:
        """[Hz] of the setpoint repeats of a large fleet: a repeat only when a tick is half
        a period late (the control ticks send every vehicle's setpoint), and never below
        PX4's offboard minimum of 2 Hz with room to spare."""
        return max(self.mission.controller.rate / 1.5, 4.0)

    def altitude(self) -> float:
        """Formation altitude above the takeoff points [m]."""
        wp = self.mission.leader.waypoints_ned()
        return float(-wp[0, 2])

    def positions(self) -> np.ndarray:
        """Reported positions in the mission frame, (N, 3)."""
        assert self.view is not None
        return self.view.position + self.offsets

    def velocities(self) -> np.ndarray:
        assert self.view is not None
        return self.view.velocity.copy()

    def latency(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """(data age, uplink delay) [s] of every vehicle, (N,) each (``FleetView.latency``:
        by TIMESYNC where the vehicle answers, else from receive times)."""
        assert self.view is not None
        return self.view.latency(now)

    def _check_clock_rates(self) -> None:
        """Say once per vehicle when its clock runs at another rate than the station's
        (beyond ``CLOCK_RATE_TOLERANCE``): a simulator that cannot keep real time (PX4
        SITL short of CPU) or a wrong speed factor. Its data ages stay right (TIMESYNC
        follows the drift), but it lives on another time base than the mission's
        schedule."""
        for lk in self.links():
            ts = lk.timesync
            if lk.sysid not in self._rate_named and abs(ts.rate - 1.0) > CLOCK_RATE_TOLERANCE:
                self._rate_named.add(lk.sysid)
                self.event("warning", f"vehicle {vehicle_name(lk.sysid)}: its clock runs at "
                           f"{ts.rate:.2f}x the station's (a simulator that cannot keep real "
                           "time, e.g. PX4 SITL short of CPU, or a wrong --speed): it flies "
                           "slower than the mission's schedule", sysid=lk.sysid, clock_rate=ts.rate)

    def recent_age(self) -> np.ndarray:
        """Median data age [s] of each vehicle over its last ticks in the formation, (N,);
        NaN for a vehicle with none."""
        ages = self.age_recent
        seen = np.isfinite(ages).any(axis=0)
        out = np.full(self.n, np.nan)
        if seen.any():
            out[seen] = np.nanmedian(ages[:, seen], axis=0)
        return out

    def refused_frames(self) -> int | None:
        """Frames refused by the signing check so far (None: signing off)."""
        if self.signing is None:
            return None
        return sum(self.signing.rejected_total().values())

    # --- set-up ---------------------------------------------------------------------------

    async def _start_emulator(self) -> list[list[str]]:
        base = free_port_base(self.n)
        cfg = emulator_config(
            self.mission, base, self.reference(), speed=self.opt.speed,
            position_rate=self.position_rate(), takeoff_alt=self.altitude(),
            faults=self.opt.faults,
            seed=self.mission.simulation.seed if self.opt.seed is None else self.opt.seed)
        if self.opt.key is not None and not self.opt.provision:
            cfg.signing_key = self.opt.key
        for k, v in self.opt.emulator.items():
            # PX4 parameters add to those the mission sets (MIS_TAKEOFF_ALT, ...).
            setattr(cfg, k, {**cfg.params, **v} if k == "params" else v)
        cfg.networks = self.network_count
        self.fleet = Fleet(cfg)
        await self.fleet.start()
        nets = (f" on {self.network_count} MAVLink networks" if self.network_count > 1
                else "")
        self.event("emulator", f"bundled emulator: {self.n} vehicles{nets} on UDP "
                   f"127.0.0.1:{base}..{base + self.n - 1}", base_port=base)
        return [[url] for url in cfg.connect_urls()]

    def _warm_up(self) -> None:
        """Fly two control ticks of the whole fleet, on a throwaway control law, before any
        vehicle is connected: the first tick of a process loads the compiled kernels it
        meets (the solver, the game's pair search, the prediction, the safety filter:
        240 ms at 1,000 vehicles, where a two-vehicle game met only some), which must not
        happen inside the first control tick of the mission."""
        m = self.mission
        n = self.n
        pos = m.initial_positions().copy()
        pos[:, 2] = -self.altitude()
        control = FormationControl(m, self.method, np.random.default_rng(0))
        active = np.ones(n, dtype=bool)
        for k in range(2):
            control.step(k * control.dt, pos, active, None, velocities=np.zeros((n, 3)),
                         age=np.zeros(n), uplink=np.zeros(n))

    async def setup(self) -> None:
        loop = asyncio.get_running_loop()
        self._t0_wall = loop.time()
        out = Path(self.opt.out_dir) / run_dir_name(self.mission.name)
        self.recorder = Recorder(out, self.sysids, self.mission.to_yaml(),
                                 telemetry_rate=self.mission.recording.telemetry_rate)
        if self.network_count == 1:
            ids = f"system ids {self.sysids[0]}..{self.sysids[-1]}"
        else:
            ids = (f"{self.network_count} MAVLink networks, system ids from 1 on each; "
                   f"vehicle ids NETWORK*256+SYSID, named NETWORK:SYSID after network 0: "
                   f"{vehicle_name(self.sysids[0])}..{vehicle_name(self.sysids[-1])}")
        self.event("start", f"mission {self.mission.name}: {self.n} vehicles ({ids}), solver "
                   f"{self.method}, run directory {out}", run_dir=str(out),
                   networks=self.network_count)
        try:
            network_sizes(self.n, self.network_count)
        except ValueError as e:
            # The station tells the vehicles of a network apart by their 8-bit system ids.
            more = (" (one --connect per network)" if self.groups else "")
            raise PhaseFailed("setup", f"{e}{more}") from None
        self._warm_up()
        groups = self.groups or await self._start_emulator()
        endpoints, networks = [], []
        for k, group in enumerate(groups):
            eps = urls.parse_all(group)
            endpoints.extend(eps)
            networks.extend([k] * len(eps))
        extra = {"setpoint_rate": self.lean_setpoint_rate()} if self.lean else {}
        self.station = Station(mav_factory(), timesync_interval=TIMESYNC_INTERVAL,
                               command_window=self.opt.command_window, **extra)
        self.view = self.station.expect(self.sysids)
        if self.opt.key is not None:
            # Signing timestamps count real time (MAVLink: 10 us since 2015), whatever the
            # speed factor: they must agree with the vehicles' clocks.
            self.signing = Signing(self.opt.key, time.time)
            self.event("security", "MAVLink 2 signing on: frames are signed, unsigned or "
                       "wrongly signed frames from the vehicles are refused"
                       + ("; vehicles without a key get it by SETUP_SIGNING"
                          if self.opt.provision else ""))
        else:
            self.event("security", "warning: links are unauthenticated (no --key): anyone "
                       "who can send a datagram to this station or to the vehicles can "
                       "forge telemetry or command them; see `swarm keys new`")
        self.transport = Transport(endpoints, self.station, clock=self.now, speed=self.opt.speed,
                                   tap=self.recorder.tlog_tap if self.mission.recording.tlog
                                   else None, signing=self.signing,
                                   provision=set(self.sysids) if self.opt.provision else None,
                                   networks=networks)
        await self.transport.open()
        if self.opt.mirror:
            await self._open_mirror(self.opt.mirror)

    async def _open_mirror(self, url: str) -> None:
        assert self.transport is not None
        eps = urls.parse(url)
        if len(eps) != 1:
            raise urls.ConnectionStringError(f"mirror {url!r}: one endpoint, not a range")
        rw = self.opt.mirror_rw
        self.mirror = Mirror(eps[0], read_write=rw,
                             log=lambda text, **f: self.event("mirror", text, **f))
        await self.mirror.open(self.transport)
        whose = ("network 0's vehicles'" if getattr(self.mirror.plan, "left_out", None)
                 else "every vehicle's")
        self.event("mirror", f"mirror: {whose} MAVLink goes to {eps[0]} ("
                   + ("read-write: its messages reach the vehicles they address)" if rw else
                      "read-only: its messages are dropped and counted)"),
                   endpoint=str(eps[0]), read_write=rw)

    # --- mission loop ---------------------------------------------------------------------

    def fleet_state(self, pos: np.ndarray) -> FleetState:
        v = self.view
        assert v is not None
        return FleetState(t_position=v.t_position, position=pos, armed=v.armed,
                          custom_mode=v.custom_mode, landed_state=v.landed_state,
                          battery=v.battery)

    def apply_failsafes(self, now: float, pos: np.ndarray) -> None:
        decision = failsafe_actions(now, self.fleet_state(pos), self.status, self.safety,
                                    self._listening_since)
        links = self.links()
        for a in decision.actions:
            sysid = self.sysids[a.index]  # not a.sysid: several networks, or ids not 1..N
            was = Status(self.status[a.index])
            self.status[a.index] = a.status
            self.why[sysid] = a.reason
            lk = links[a.index]
            lk.stop_stream()
            if a.command == "land":
                lk.land(now)
            elif a.command == "rtl":
                lk.rtl(now)
            elif a.command == "hold":
                lk.set_mode("HOLD", now)
            if sysid not in self.departures:
                self.departures[sysid] = Departure(now - self.mission_t0, a.status, a.reason,
                                                   a.command)
            then = f"-> {a.command}" if a.command else (
                "-> left to PX4" if a.status in (Status.RELEASED, Status.LOST) else "")
            kind = "lost" if a.status == Status.LOST else (
                "down" if a.status == Status.DOWN else "failsafe")
            text = f"vehicle {vehicle_name(sysid)}: {a.reason} {then}".rstrip()
            if was == Status.FORMATION:
                text += ", dropped from the formation"
            self.event(kind, text, sysid=sysid, status=a.status.name.lower(),
                       action=a.command)
        if decision.abort:
            raise PhaseFailed("mission", decision.abort)

    def _others(self, now: float, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Vehicles outside the formation that may still fly, as obstacles."""
        assert self.view is not None
        flying = still_flying(self.status)
        if not flying.any():
            return None
        age = now - self.view.t_position[flying]
        return dropped_obstacles(pos[flying], self.view.velocity[flying], age,
                                 self.dropped_params)

    async def fly_mission(self) -> bool:
        """The control loop; True if the formation arrived, False at the time limit."""
        assert self.transport is not None and self.recorder is not None
        m = self.mission
        self.phase = "mission"
        rng = np.random.default_rng(np.random.SeedSequence(
            m.simulation.seed if self.opt.seed is None else self.opt.seed).spawn(4)[3])
        control = FormationControl(m, self.method, rng)
        control.names = [vehicle_name(s) for s in self.sysids]
        self.recorder.begin_control(self.method, rng)
        dt = control.dt
        loop = asyncio.get_running_loop()
        self.mission_t0 = self.now()
        self.sp0 = np.array([lk.counters.setpoints for lk in self.links()])
        judge = ArrivalJudge(self.n, dt, m.arrival_rule(), m.arrival_time)
        # The station's own lag (solving, encoding, a loaded CPU) delays every setpoint
        # after the samples it was computed from, as the link's uplink does: the tick is
        # told both (commander.tick.StationLag, measured on this clock).
        lag = StationLag()
        k = 0
        self.event("mission", f"mission loop at {m.controller.rate:g} Hz, arrival due at "
                   f"t = {m.arrival_time:.1f} s")
        while True:
            if self._abort.is_set():
                raise MissionAborted(self._abort_reason)
            target_wall = self._t0_wall + (self.mission_t0 + k * dt) / self.opt.speed
            # Always yield: telemetry must be read even when the tick runs late.
            await asyncio.sleep(max(0.0, target_wall - loop.time()))
            lateness = loop.time() - target_wall
            self.jitter_ms.append(lateness * 1e3)
            if lateness > dt / self.opt.speed:
                # A whole period late: skip the missed ticks, and let the receive path run.
                self.overruns += 1
                if lateness * self.opt.speed > STALL_EXCUSE * m.safety.stale_timeout:
                    # A real stall: datagrams piled up unread; the vehicles' silence is ours.
                    self._listening_since = self.now()
                k = int(((loop.time() - self._t0_wall) * self.opt.speed - self.mission_t0)
                        / dt) + 1
                await asyncio.sleep(0)
                continue
            now = self.now()
            t = k * dt
            pos = self.positions()
            vel = self.velocities()
            age, uplink = self.latency(now)
            self.take_link_events()
            self.apply_failsafes(now, pos)
            active = self.status == Status.FORMATION
            others = self._others(now, pos)
            # The tick is given zeros for the vehicles outside the formation (as positions).
            vel_in = np.where(active[:, None], vel, 0.0)
            age_in = np.where(active, age, 0.0)
            uplink_in = np.where(active, uplink + lag.estimate(), 0.0)
            acc_in = np.where(active, self.view.horizontal_accuracy, np.nan)
            out = control.step(t, np.where(active[:, None], pos, 0.0), active, others,
                               velocities=vel_in, age=age_in, uplink=uplink_in,
                               accuracy=acc_in)
            self.age_recent[k % AGE_WINDOW] = np.where(active, age, np.nan)
            for text in out.events:
                self.event("formation", text)
            ids = np.flatnonzero(active)
            self.station.set_velocities([self.sysids[i] for i in ids], out.v_cmd[ids], now)
            self.transport.flush()
            sent_after = self.now() - now  # mission seconds, as age and uplink
            lag.add(sent_after)
            self.station_lag_ms.append(sent_after * 1e3)
            if k % 20 == 0:
                self._check_clock_rates()
            true = self.fleet.state.pos.copy() if self.fleet is not None else None
            slots_now = control.slots(t)  # (N, 3) P_i(t)
            self.recorder.tick(TickRecord(
                t=t, phase="mission", active=active.copy(), pos=pos, vel=vel,
                cmd=out.v_cmd, slots=np.where(active[:, None], slots_now, np.nan),
                true_pos=true, solver_ms=out.solver_ms, nash_gap=out.nash_gap, fitness=out.fun,
                interventions=out.interventions, custom_mode=self.view.custom_mode.copy(),
                armed=self.view.armed.copy(), others=others, age=age_in, uplink=uplink_in,
                accuracy=acc_in))
            self.interventions = control.controller.interventions
            self.safety_filter = {
                "kind": control.controller.params.safety_filter,
                "interventions": int(control.controller.interventions),
                "qp_solves": int(control.controller.qp_solves),
                "infeasible_ticks": int(control.controller.infeasible_ticks)}
            self.t_last_tick = self.now()
            err = np.linalg.norm(pos - slots_now, axis=1)
            self.recorder.flush()
            # Drawn after the tick's setpoints went out, in the idle time before the next.
            idle = target_wall + dt / self.opt.speed - loop.time()
            if self.display.due(time.monotonic(), idle):
                self.display.status(time.monotonic(), FleetSnapshot.take(
                    self, t, err, judge, out.solver_ms, refused=self.refused_frames()))
            if judge.update(t, err, active):
                self.end_time = judge.end_time
                self.event("arrived", f"{int(active.sum())} vehicle(s) on their final slots")
                return True
            if t >= m.time_limit:
                return False
            k += 1

    # --- ending -----------------------------------------------------------------------

    def ours(self) -> list[VehicleLink]:
        """Vehicles this run may still command at the end: heard recently, and not taken
        over by someone else (a pilot, PX4's own failsafe)."""
        now = self.now()
        stale = self.mission.safety.stale_timeout
        keep = ~np.isin(self.status, (Status.RELEASED,))
        return [lk for i, lk in enumerate(self.links())
                if keep[i] and now - lk.telemetry.t_position <= stale]

    async def _abort_vehicles(self) -> None:
        """Abort action for every vehicle, sent once and at once; waits for the landing
        unless a second signal arrives."""
        assert self.transport is not None
        now = self.now()
        links = self.ours()
        if self.opt.kill_on_abort:
            for lk in links:
                lk.stop_stream()
                lk.disarm(now, force=True)
            self.transport.flush()
            self.event("abort", f"abort: force disarm sent to vehicle(s) "
                       f"{[lk.sysid for lk in links]}")
            await asyncio.sleep(0.3 / self.opt.speed)  # let the retries go out
            return
        action = self.opt.abort_action
        air = [lk.sysid for lk in links if phases.in_air(lk)]
        self.event("abort", f"abort: {action} for vehicle(s) {air} in the air; vehicles on "
                   "the ground are disarmed" if air else
                   "abort: no vehicle in the air; vehicles on the ground are disarmed")
        self._abort.clear()
        self._abort_reason = "second signal"
        with contextlib.suppress(MissionAborted):
            await phases.land(self, links, action)

    def request_abort(self, why: str) -> None:
        self._signals += 1
        if self._signals == 1:
            self._abort_reason = why
        else:
            self.display.event(self.now(), "abort", "second signal: not waiting for the "
                               "landing (vehicles keep landing on their own)")
        self._abort.set()

    def _authentication_failed(self, failed: PhaseFailed) -> PhaseFailed:
        """The connect phase's failure, naming the vehicles whose every frame failed the
        signing check (nothing of theirs was believed, none of them is armed)."""
        if self.signing is None or self.transport is None:
            return failed
        bad = self.transport.failing(self.sysids)
        if not bad:
            return failed
        for s, why in bad.items():
            self.event("security", f"vehicle {vehicle_name(s)}: fails authentication, every "
                       "frame refused ("
                       + ", ".join(f"{r} {n}" for r, n in why.items()) + ")", sysid=s,
                       rejected=why)
        hint = ("bad_signature: a different key" if any("bad_signature" in w
                                                         for w in bad.values())
                else "unsigned: no key (--provision sends it)")
        return PhaseFailed("connect", f"vehicle(s) {vehicle_list(sorted(bad))} fail authentication "
                           f"({hint}); no vehicle armed; {failed.reason}")

    def _report_provisioning(self) -> None:
        if self.transport is None:
            return
        for s, n in sorted(self.transport.provisioned.items()):
            self.event("security", f"vehicle {vehicle_name(s)}: signing key sent by SETUP_SIGNING "
                       f"({n} time(s)); its frames are signed now", sysid=s)

    def _arrived_outcome(self) -> tuple[str, str]:
        if not self.departures:
            return "completed", "all vehicles reached the final formation"
        dropped = "; ".join(f"vehicle {vehicle_name(s)} {d.why} at t = {d.t:.1f} s"
                            for s, d in sorted(self.departures.items()))
        kept = int((self.status == Status.FORMATION).sum())
        return "degraded", (f"{kept} of {self.n} vehicles reached the final formation; "
                            f"dropped: {dropped}")

    async def run(self) -> RunResult:
        outcome, reason = "failed", ""
        try:
            await self.setup()
            try:
                await phases.connect(self)
            except PhaseFailed as e:
                raise self._authentication_failed(e) from None
            self._report_provisioning()
            await phases.preflight(self)
            t_arm = self.now()
            self.airborne = True
            await phases.arm(self)
            await phases.refresh_home(self, t_arm)
            await phases.takeoff(self)
            await phases.start_offboard(self)
            with steady_heap():
                arrived = await self.fly_mission()
            if arrived:
                outcome, reason = self._arrived_outcome()
            else:
                reason = f"time limit {self.mission.time_limit:g} s reached before arrival"
                self.event("failed", reason)
            self.phase = "land"
            await phases.land(self, self.ours())
        except MissionAborted as e:
            outcome, reason = "aborted", str(e) or "operator abort"
            if self.transport is not None and self.station is not None:
                self.phase = "abort"
                await self._abort_vehicles()
        except PhaseFailed as e:
            reason = str(e)
            self.event("failed", reason)
            if self.transport is not None and self.airborne:
                with contextlib.suppress(MissionAborted):
                    self._abort.clear()
                    self.phase = "abort"
                    await self._abort_vehicles()
        except (OSError, urls.ConnectionStringError) as e:
            reason = f"{self.phase}: {e}"
            self.event("failed", reason)
        except CommandError as e:
            reason = f"{self.phase}: {e}"
            self.event("failed", reason)
        finally:
            summary = write_summary(self, outcome, reason)
            if self.mirror is not None:
                self.mirror.close()
            if self.transport is not None:
                self.transport.close()
            if self.fleet is not None:
                await self.fleet.stop()
            self.display.close()
        assert self.recorder is not None
        return RunResult(outcome, reason, self.recorder.dir, summary)


async def main(mission: Mission, options: RunOptions) -> RunResult:
    """Fly ``mission``; SIGINT/SIGTERM abort it safely."""
    run = SwarmRun(mission, options)
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, run.request_abort, f"signal {signal.Signals(sig).name}")
            installed.append(sig)
    try:
        return await run.run()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
