"""The emulator fleet: N autopilots, one physics, one UDP endpoint per vehicle, in asyncio.

Like PX4 multi-vehicle SITL, vehicle ``i`` (system id ``1 + i``) sends its MAVLink stream
to ``host:base_port + i`` (default ``127.0.0.1:14540 + i``) from its own UDP port
(``bind_base_port + i``) and answers whoever talks to it, so a client listening with
``udpin://0.0.0.0:14540`` (MAVSDK) or ``udpin:0.0.0.0:14540`` (pymavlink) sees it. With
``shared_port`` all vehicles use one socket and one remote port, and clients tell them
apart by system id.

MAVLink system ids are 8 bits (255 is the ground station's), so one network holds at most
``MAX_VEHICLES`` = 254 vehicles. A larger fleet is served as several networks, as a real
one flies on several radios: ``networks`` (default ``ceil(count / 254)``) splits the
vehicles in order into that many networks of sizes differing by at most one
(``network_sizes``: 1,000 vehicles are 4 networks of 250), and each network numbers its
vehicles from system id 1. Vehicle ``i`` still sends to ``base_port + i``, so network k is
the port range of its vehicles (``connect_urls``: one ``udpin://HOST:PORT+COUNT`` per
network, what ``swarm run --connect`` takes once per network); with ``shared_port`` network
k is one socket sending to ``base_port + k``. With 254 vehicles or fewer there is one
network and nothing changes.

Ports never overlap: by default the vehicles listen from ``max(14580, base_port + N)``
on, i.e. PX4's 14580 + i for up to 40 vehicles on the default base, and right above the
ground station's ports 14540 .. 14540 + N - 1 for more (PX4's own layout would put vehicle
40's listening port on the ground station's 14580). An explicit ``bind_base_port`` whose
range meets the send range is an error (``FleetConfig.port_conflict``).

This module is the thin I/O shell: the flight logic is ``sitl.autopilot`` and the
dynamics ``sitl.physics``; here are sockets, the clock, fault injection and logging, and
the boundary between what is and what each vehicle believes: physics truth becomes the
estimate (``sitl.estimator``'s height bias, and the horizontal bias of an
``estimate_error`` fault) on its way into ``Sense``, and position setpoints in the estimate
become truth on their way to the physics. ``Sense`` also carries the accuracy the vehicle
reports for its estimate (ESTIMATOR_STATUS): ``sqrt(2 pos_noise^2 + sigma^2)``
horizontally (RMS over both axes of the white noise and the bias), ``pos_noise``
vertically (PX4's vertical figure leaves its baro drift out, too).
Simulated time runs ``speed`` times faster than the clock (``PX4_SIM_SPEED_FACTOR``).

With ``signing_key`` every vehicle starts with that MAVLink 2 signing key (PX4 with the key
on its SD card); without it they start with none and take one by SETUP_SIGNING (the
autopilot holds PX4's rules). Signing timestamps follow the Unix clock, as PX4's follow its
real-time clock, so they agree with the ground station's.

With ``uplink_rate`` the vehicles' side takes in the ground station's datagrams at most at
that rate (per second of simulated time, the whole fleet together), through one FIFO of
``uplink_queue`` datagrams (``_Uplink``): a saturated emulator, companion router, shared
telemetry radio or busy autopilot's socket buffer, where commands wait and the overflow is
lost (``dropped["queue"]``). Default: no such limit.
"""

from __future__ import annotations

import asyncio
import copy
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field

import numpy as np

from commander.dialect.codec import POSITION_FRAME, encode_positions
from commander.dialect.geodesy import GeoPoint
from commander.dialect.px4 import DEFAULT_HOME, param_field
from commander.dialect.signing import PX4_UNSIGNED_ALLOWED, Signing

from . import estimator, physics
from .autopilot import (
    DEFAULT_RATES,
    LAND_DETECT_EXTRA,
    LOOP_GAIN_PARAMS,
    READY_AFTER,
    Autopilot,
    AutopilotConfig,
    Mode,
    Sense,
)
from .faults import VehicleFaults

log = logging.getLogger("sitl")

PX4_BIND_BASE = 14580
"""PX4 SITL's local port of the offboard link of instance 0 (instance i: 14580 + i)."""
MAX_VEHICLES = 254
"""Vehicles on one MAVLink network: system ids are 8 bits, and 255 is the ground station.
A larger fleet is several networks (``network_sizes``)."""


def network_sizes(count: int, networks: int | None = None) -> list[int]:
    """How ``count`` vehicles split into ``networks`` MAVLink networks (default: as few as
    hold them, ``ceil(count / MAX_VEHICLES)``): in order, sizes differing by at most one,
    the first networks the larger. The commander splits a mission's vehicles over the
    networks it is given by the same rule (``swarm run``). Raises ValueError when a
    network would hold more than ``MAX_VEHICLES``."""
    if count < 1:
        raise ValueError(f"count must be >= 1 (got {count})")
    k = -(-count // MAX_VEHICLES) if networks is None else networks
    if not 1 <= k <= count:
        raise ValueError(f"{count} vehicles cannot make {k} networks")
    q, r = divmod(count, k)
    sizes = [q + (1 if j < r else 0) for j in range(k)]
    if sizes[0] > MAX_VEHICLES:
        raise ValueError(
            f"{count} vehicles on {k} network(s): a MAVLink network holds at most "
            f"{MAX_VEHICLES} vehicles (system ids are 8 bits, 255 is the ground station's); "
            f"use at least {-(-count // MAX_VEHICLES)} networks")
    return sizes


def network_layout(count: int, networks: int | None = None) -> list[tuple[int, int]]:
    """(network, system id) of each vehicle index, by ``network_sizes``."""
    return [(k, 1 + j) for k, size in enumerate(network_sizes(count, networks))
            for j in range(size)]


def emulator_shares(count: int, processes: int, networks: int | None = None
                    ) -> list[tuple[int, int, int]]:
    """(first vehicle, vehicles, networks) of each of ``processes`` emulator processes
    serving one fleet: its networks (``network_sizes``) dealt out in order, whole networks
    per process (at most one process per network)."""
    sizes = network_sizes(count, networks)
    processes = max(1, min(processes, len(sizes)))
    out, start = [], 0
    for j in range(processes):
        mine = sizes[j * len(sizes) // processes:(j + 1) * len(sizes) // processes]
        out.append((start, sum(mine), len(mine)))
        start += sum(mine)
    return out


IDEAL_PARAMS: dict[str, float] = {"COM_SPOOLUP_TIME": 0.0, "MPC_TKO_RAMP_T": 0.0,
                                  "COM_HOME_EN": 0}
"""Parameters of the idealised vehicle (``px4_quirks=False``): no spool-up, no takeoff
ramp, home fixed at boot (its land detector is instant, too)."""
_DRIFT = estimator.DriftParams()
LEAN_RX = True
"""Whether a vehicle takes a datagram of one unsigned SET_POSITION_TARGET_LOCAL_NED or
TIMESYNC by its lean lane (``Autopilot.take_lean``: the same state and answers as
``receive_datagram``, without a message object; tests/test_sitl_lean_rx.py); False: every
datagram is decoded."""


@dataclass
class FleetConfig:
    """How the emulated fleet is laid out, connected and run."""

    count: int = 1
    host: str = "127.0.0.1"
    """Where the vehicles send their streams."""
    base_port: int = 14540
    """Vehicle i sends to ``host:base_port + i`` (with ``shared_port``: all to base_port)."""
    bind_host: str = "0.0.0.0"
    bind_base_port: int | None = None
    """Vehicle i listens on ``bind_base_port + i``; 0 picks free ports; None (default):
    ``max(14580, base_port + N)``, PX4's ports where they do not meet the send range."""
    shared_port: bool = False
    """All vehicles on one socket (``bind_base_port``) sending to ``base_port``; with
    several networks, one socket per network (network k: ``bind_base_port + k`` sending to
    ``base_port + k``)."""
    networks: int | None = None
    """MAVLink networks the vehicles are split into (``network_sizes``); None: as few as
    hold them (one up to 254 vehicles)."""
    spacing: float = 2.0
    """Grid spacing of the initial layout [m]."""
    columns: int | None = None
    """Grid columns (east); default: ceil(sqrt(count))."""
    positions: Sequence[Sequence[float]] | None = None
    """Explicit start positions [m, NED from home] instead of the grid, one per vehicle."""
    home: GeoPoint = DEFAULT_HOME
    """Geographic point the layout is placed around (vehicle 0 of the grid starts here)."""
    shared_origin: bool = False
    """One local origin (home) for all vehicles, as a motion-capture room gives."""
    speed: float = 1.0
    """Simulated seconds per wall-clock second."""
    rate: float = 50.0
    """Physics and autopilot update rate [Hz, simulated time]."""
    rates: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_RATES))
    params: dict[str, float] = field(default_factory=dict)
    """PX4 parameter overrides for every vehicle."""
    physics: physics.PhysicsParams = field(default_factory=physics.PhysicsParams)
    faults: Sequence[VehicleFaults] | None = None
    seed: int = 0
    px4_quirks: bool = True
    """PX4's behaviours that make a vehicle hard to fly (the fields below, spool-up, home at
    arming, the land detector's timing, the armed flag's lag). False: an idealised vehicle
    for debugging only; ``params`` given here still win."""
    ready_after: float = READY_AFTER
    """Arming refused (EKF/GPS settling) for this long after boot [s]; 0 = off."""
    land_detect_extra: tuple[float, float] = LAND_DETECT_EXTRA
    """Extra land-detection delay per powered landing, uniform in this range [s]."""
    baro_drift_max: float = _DRIFT.max
    """Largest settled height-estimate bias [m]; 0 = off (see ``sitl.estimator``)."""
    baro_drift_tau: float = _DRIFT.tau
    """Settling time constant of the bias from boot [s]."""
    baro_walk: float = _DRIFT.walk
    """In-flight random walk of the bias [m/sqrt(s)]; 0 = off."""
    signing_key: bytes | None = None
    """MAVLink 2 signing key (32 bytes) every vehicle starts with; None: no signing until a
    SETUP_SIGNING provides one."""
    uplink_rate: float | None = None
    """Datagrams per second of simulated time the whole fleet takes in from the ground side
    (all vehicles and sockets together: one shared bottleneck, as one busy process or one
    radio; ``_Uplink``); None: unlimited."""
    uplink_queue: int = 256
    """Datagrams that may wait for the ``uplink_rate`` service; beyond it they are dropped
    (drop-tail, as a full socket buffer), counted in ``Fleet.dropped["queue"]``."""

    def drift_params(self) -> estimator.DriftParams:
        if not self.px4_quirks:
            return estimator.DriftParams(max=0.0, tau=self.baro_drift_tau, walk=0.0)
        return estimator.DriftParams(max=self.baro_drift_max, tau=self.baro_drift_tau,
                                     walk=self.baro_walk)

    def ports(self) -> tuple[range, range | None]:
        """(ports the vehicles send to, ports they listen on; None = any free ports)."""
        span = len(network_sizes(self.count, self.networks)) if self.shared_port \
            else self.count
        send = range(self.base_port, self.base_port + span)
        bind = self.bind_base_port
        if bind is None:
            bind = max(PX4_BIND_BASE, self.base_port + span)
        if bind == 0:
            return send, None
        return send, range(bind, bind + span)

    def port_conflict(self) -> str | None:
        """Why the port layout cannot work (listening ports among the send ports), or None."""
        send, listen = self.ports()
        if listen is None or not (listen.start < send.stop and send.start < listen.stop):
            return None
        return (f"listening ports {listen.start}..{listen.stop - 1} overlap the ports the "
                f"vehicles send to, {send.start}..{send.stop - 1}, where the ground station "
                f"listens; leave the bind port out (default: max(14580, base port + "
                f"{len(send)})) or choose one outside that range")

    def layout(self) -> list[tuple[int, int]]:
        """(network, system id) of each vehicle (``network_layout``)."""
        return network_layout(self.count, self.networks)

    def connect_urls(self) -> list[str]:
        """Where a ground station listens for each network (one connection string per
        network, ``swarm run --connect`` once per network)."""
        sizes = network_sizes(self.count, self.networks)
        if self.shared_port:
            return [f"udpin://{self.host}:{self.base_port + k}" for k in range(len(sizes))]
        out, start = [], 0
        for size in sizes:
            out.append(f"udpin://{self.host}:{self.base_port + start}+{size}")
            start += size
        return out

    def start_positions(self) -> np.ndarray:
        """Initial positions [m, NED relative to home], (N, 3)."""
        if self.positions is not None:
            pos = np.asarray(self.positions, dtype=float)
            if pos.shape != (self.count, 3):
                raise ValueError(f"positions: need {self.count} rows of [north, east, down] "
                                 f"(got shape {pos.shape})")
            return pos
        cols = self.columns or math.ceil(math.sqrt(self.count))
        idx = np.arange(self.count)
        return np.stack([(idx // cols) * self.spacing, (idx % cols) * self.spacing,
                         np.zeros(self.count)], axis=1)


class _Endpoint(asyncio.DatagramProtocol):
    """One UDP socket serving one vehicle (or all of them with ``shared_port``)."""

    def __init__(self, fleet: Fleet, indices: list[int], remote: tuple[str, int]):
        self.fleet = fleet
        self.indices = indices
        self.peers: list[tuple[str, int]] = [remote]
        self.transport: asyncio.DatagramTransport | None = None
        self.errors = 0
        self.uplink = fleet._uplink
        """The fleet's rate-limited intake (``uplink_rate``), or None: straight through."""

    @property
    def local_port(self) -> int:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[1]

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        if self.uplink is not None:  # the one check of the unlimited (default) path
            self.uplink.arrive(self, data, addr)
            return
        for i in self.indices:
            self.fleet._inbound(i, self, data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when nobody listens yet: normal for a vehicle before its GCS.
        self.errors += 1

    def learn(self, addr) -> None:
        if addr not in self.peers:
            self.peers.append(addr)
            log.info("endpoint %d: new peer %s:%d", self.local_port, addr[0], addr[1])

    def sendto(self, data: bytes, addr) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, addr)


_UPLINK_EPS = 1e-9
"""Slack [s, simulated] when judging a queued datagram due: the loop may wake a timer
a clock resolution early."""


class _Uplink:
    """The vehicles' side taking in the ground station's datagrams at a limited rate.

    Models a receiving side slower than the sender: a saturated emulator or companion
    router, a shared telemetry radio, the socket buffer of a busy autopilot. Flying 1,000
    emulated vehicles on a busy 2-core machine, the emulator processes took in the ground
    station's datagrams much more slowly than they came, so commands were answered seconds
    late, every retry added to the backlog, and every arm command ran out of tries; this
    reproduces that on purpose, at a rate of its own.

    One server for the whole fleet (every socket), first come first served: a datagram
    arriving at an empty queue and a free server is handed on at once; otherwise it waits
    in a FIFO of ``capacity`` datagrams (beyond that it is dropped, counted in
    ``Fleet.dropped["queue"]``), and the server hands one on every ``1 / rate`` simulated
    seconds, ``rate * speed`` per wall second. The wait is the datagram's added latency.
    Service times are due-time arithmetic on the fleet's clock (``Fleet.now``): a timer
    of the event loop wakes the server, which hands on every datagram due by then, each at
    its nominal time, so a late wake-up neither slows the service down nor lets it run
    ahead of the rate (no credit is saved while idle). Handing on is ``Fleet._inbound``:
    the per-vehicle link faults and delivery come after this bottleneck."""

    def __init__(self, fleet: Fleet, rate: float, capacity: int):
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"uplink_rate: must be > 0 datagrams/s (got {rate})")
        if capacity < 1:
            raise ValueError(f"uplink_queue: must be >= 1 datagram (got {capacity})")
        self.fleet = fleet
        self.rate = float(rate)
        self.capacity = int(capacity)
        self.interval = 1.0 / self.rate
        """Service time of one datagram [s, simulated]."""
        self.queue: deque[tuple[float, _Endpoint, bytes, Hashable]] = deque()
        """Waiting datagrams: (arrival time [s, simulated], endpoint, bytes, sender)."""
        self.free_at = -math.inf
        """When the server can hand on the next datagram [s, simulated]."""
        self.served_at = 0.0
        """Nominal time the datagram being handed on (or the last one) was served at."""
        self.delivered = 0
        self.dropped = 0
        self.max_queued = 0
        self.max_wait = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timer: asyncio.TimerHandle | None = None

    def open(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def close(self) -> None:
        """Discard what waits and cancel the timer: nothing is handed on after this."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.queue.clear()
        self._loop = None

    def arrive(self, ep: _Endpoint, data: bytes, addr: Hashable) -> None:
        if self._loop is None:  # closed
            return
        now = self.fleet.now()
        queue = self.queue
        if queue:
            if self.free_at <= now + _UPLINK_EPS:
                self._serve_due(now)  # a late timer: serve what is due before judging room
        if not queue and self.free_at <= now + _UPLINK_EPS:
            self._serve(max(now, self.free_at), now, ep, data, addr)
            return
        if len(queue) >= self.capacity:
            self.dropped += 1
            self.fleet.dropped["queue"] += 1
            if self.dropped == 1:
                log.warning("uplink: queue of %d datagrams full at t=%.2f (%g datagrams/s); "
                            "dropping what arrives until it drains", self.capacity, now,
                            self.rate)
            return
        queue.append((now, ep, data, addr))
        if len(queue) > self.max_queued:
            self.max_queued = len(queue)
        if self._timer is None:
            self._arm(now)

    def _serve(self, at: float, arrived: float, ep: _Endpoint, data: bytes,
               addr: Hashable) -> None:
        self.served_at = at
        self.free_at = at + self.interval
        self.delivered += 1
        if at - arrived > self.max_wait:
            self.max_wait = at - arrived
        fleet = self.fleet
        for i in ep.indices:
            fleet._inbound(i, ep, data, addr)

    def _serve_due(self, now: float) -> None:
        queue = self.queue
        while queue and self.free_at <= now + _UPLINK_EPS and self._loop is not None:
            arrived, ep, data, addr = queue.popleft()
            self._serve(max(self.free_at, arrived), arrived, ep, data, addr)

    def _arm(self, now: float) -> None:
        assert self._loop is not None
        delay = max(0.0, (self.free_at - now) / self.fleet.config.speed)
        self._timer = self._loop.call_later(delay, self._wake)

    def _wake(self) -> None:
        self._timer = None
        if self._loop is None:
            return
        now = self.fleet.now()
        self._serve_due(now)
        if self.queue and self._timer is None and self._loop is not None:
            self._arm(now)

    def stats(self) -> dict:
        return {"rate": self.rate, "queue": self.capacity, "delivered": self.delivered,
                "dropped": self.dropped, "queued": len(self.queue),
                "max_queued": self.max_queued, "max_wait_s": self.max_wait}


class Fleet:
    """N emulated PX4 vehicles over UDP."""

    def __init__(self, config: FleetConfig, *, clock: Callable[[], float] | None = None):
        self.config = config
        n = config.count
        self.layout = config.layout()  # ValueError for a network of more than 254
        """(network, system id) of each vehicle."""
        self.network_count = self.layout[-1][0] + 1
        conflict = config.port_conflict()
        if conflict is not None:
            raise ValueError(f"bind_base_port: {conflict}")
        self._clock = clock
        # One stream per concern; a child added at the end leaves the others' draws as
        # they were (a fleet without an estimate error repeats its earlier runs exactly).
        seeds = np.random.SeedSequence(config.seed).spawn(5)
        self._rng = np.random.default_rng(seeds[0])
        self._fault_rng = np.random.default_rng(seeds[1])
        self._drift_rng = np.random.default_rng(seeds[2])
        self._estimate_rng = np.random.default_rng(seeds[4])
        self.drift_params = config.drift_params()
        self.drift = estimator.initial_drift(n, self.drift_params, self._drift_rng)
        """Each vehicle's height-estimate bias (``sitl.estimator``)."""
        self.start_positions = config.start_positions()
        self.state = physics.initial_state(self.start_positions)
        self.origins = (np.zeros((n, 3)) if config.shared_origin else self.start_positions.copy())
        """Each vehicle's local-frame origin [m, NED from home], (N, 3)."""
        self.faults = list(config.faults) if config.faults else [VehicleFaults() for _ in range(n)]
        if len(self.faults) != n:
            raise ValueError(f"faults: need one entry per vehicle ({n})")
        self._error_sigma = np.array([f.estimate_error for f in self.faults], dtype=float)
        self._error_tau = np.array([f.estimate_error_tau for f in self.faults], dtype=float)
        if not (np.isfinite(self._error_sigma).all() and (self._error_sigma >= 0).all()
                and (self._error_tau > 0).all()):
            raise ValueError("faults: estimate_error must be >= 0 [m] and its tau > 0 [s] "
                             f"(got {self._error_sigma.tolist()}, {self._error_tau.tolist()})")
        self._position_error = estimator.initial_position_error(self._error_sigma,
                                                                self._estimate_rng)
        noise = config.physics.pos_noise
        self.pos_accuracy = estimator.reported_accuracy(noise, self._error_sigma)
        """What each vehicle reports of its estimate's 1-sigma error [m], (N,) each:
        (horizontal RMS, vertical), as ESTIMATOR_STATUS ``pos_horiz_accuracy`` and
        ``pos_vert_accuracy``."""
        quirks = config.px4_quirks
        # The vehicles' velocity PID parameters start as the physics' gains.
        gains = {k: getattr(config.physics, param_field(k)) for k in LOOP_GAIN_PARAMS}
        params = {**gains, **config.params} if quirks else {**gains, **IDEAL_PARAMS,
                                                            **config.params}
        ap_rngs = [np.random.default_rng(s) for s in seeds[3].spawn(n)]
        self.autopilots = [
            Autopilot(AutopilotConfig(
                system_id=self.layout[i][1],
                origin=config.home.offset(*self.origins[i]),
                home_local=tuple(self.start_positions[i] - self.origins[i]),
                rates=dict(config.rates),
                params=dict(params),
                ready_after=config.ready_after if quirks else 0.0,
                land_detect_extra=tuple(config.land_detect_extra) if quirks else (0.0, 0.0),
                heartbeat_on_change=not quirks,
                instant_land_detector=not quirks,
                rc_present=self.faults[i].rc_present,
            ), now=0.0, rng=ap_rngs[i],
                signing=Signing(config.signing_key, time.time,
                                allow_unsigned=PX4_UNSIGNED_ALLOWED))
            for i in range(n)
        ]
        for ap in self.autopilots:
            ap.defer_position = True  # the fleet encodes the position stream (tick)
        self._sysids = np.array([ap.sysid for ap in self.autopilots])
        self._compids = np.array([ap.compid for ap in self.autopilots])
        self._pilot_done = [False] * n
        self._false_landing_done = [False] * n
        self.endpoints: list[_Endpoint] = []
        self._endpoint_of: list[_Endpoint] = []
        self.sim_time = 0.0
        self.ticks = 0
        self.overruns = 0
        self.outbox: list[tuple[int, bytes, Hashable | None]] = []
        """Datagrams (vehicle index, bytes, addr) sent while no sockets are open."""
        self.dropped = {"loss": 0, "cut": 0, "queue": 0}
        """Datagrams lost: to ``loss`` and ``cut`` link faults, and to a full uplink queue
        (``queue``, with ``uplink_rate``)."""
        self._uplink = (None if config.uplink_rate is None else
                        _Uplink(self, config.uplink_rate, config.uplink_queue))
        """The rate-limited intake of datagrams from the sockets (``uplink_rate``); None:
        unlimited, datagrams go straight to ``_inbound``."""
        self.lean_rx = LEAN_RX
        """Whether a datagram of one unsigned setpoint or TIMESYNC takes
        ``Autopilot.take_lean``."""
        self._task: asyncio.Task | None = None
        self._loop_time: Callable[[], float] | None = None
        """The running loop's ``time`` while started (``_clock_now``)."""
        self._t0 = 0.0
        self._cpu0 = 0.0
        self._wall0 = 0.0

    # --- lifecycle --------------------------------------------------------------------

    def now(self) -> float:
        """Current simulated time [s]."""
        if self._task is None:
            return self.sim_time
        return max(self.sim_time, (self._clock_now() - self._t0) * self.config.speed)

    def vehicle_now(self) -> float:
        """The time a datagram reaches the vehicles [s, simulated]: ``now``, but never
        past the next physics step. A fleet that runs late (its loop busy, the machine
        loaded) has its clock ahead of the simulation by up to ``_run``'s re-anchoring
        slack and more while a burst of datagrams holds the loop; the autopilots must not
        live in that future: a SET_MESSAGE_INTERVAL taken there scheduled its stream
        that far ahead of the next update (at 1,000 vehicles during connect, positions
        paused for up to a second), and a setpoint's stamp would lie ahead of the
        updates that follow it."""
        return min(self.now(), self.sim_time + 1.0 / self.config.rate)

    def _clock_now(self) -> float:
        if self._clock is not None:
            return self._clock()
        # The running loop's clock, looked up once per start: read for every datagram.
        loop_time = self._loop_time
        return loop_time() if loop_time is not None else asyncio.get_running_loop().time()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop_time = loop.time
        cfg = self.config
        n = cfg.count
        _, listen = cfg.ports()
        if cfg.shared_port:
            groups = [([i for i in range(n) if self.layout[i][0] == k],
                       listen[k] if listen else 0, cfg.base_port + k)
                      for k in range(self.network_count)]
        else:
            groups = [([i], listen[i] if listen else 0, cfg.base_port + i) for i in range(n)]
        try:
            for indices, bind_port, remote_port in groups:
                _, proto = await loop.create_datagram_endpoint(
                    lambda ix=indices, rp=remote_port: _Endpoint(self, ix, (cfg.host, rp)),
                    local_addr=(cfg.bind_host, bind_port),
                )
                self.endpoints.append(proto)
        except OSError:
            await self.stop()
            raise
        self._endpoint_of = [None] * n  # type: ignore[list-item]
        for ep in self.endpoints:
            for i in ep.indices:
                self._endpoint_of[i] = ep
        self.warm_up()
        if self._uplink is not None:
            self._uplink.open(loop)
        self._t0 = self._clock_now() - self.sim_time / cfg.speed
        self._cpu0 = time.process_time()
        self._wall0 = time.perf_counter()
        self._task = asyncio.create_task(self._run(), name="sitl-fleet")
        for i in range(n):
            log.info("%s", self.status_line(i))

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        if self._uplink is not None:
            self._uplink.close()  # what waits is discarded, no service after stop
        for ep in self.endpoints:
            if ep.transport is not None:
                ep.transport.close()
        self.endpoints = []
        self._loop_time = None

    async def __aenter__(self) -> Fleet:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    def status_line(self, i: int) -> str:
        ap = self.autopilots[i]
        ep = self._endpoint_of[i] if self._endpoint_of else None
        port = ep.local_port if ep is not None else 0
        remote = ep.peers[0] if ep is not None else (self.config.host, 0)
        o = ap.config.origin
        return (f"vehicle {self.name(i)} (instance {i}): udp :{port} -> {remote[0]}:{remote[1]}  "
                f"home {ap.home_geo.lat:.7f},{ap.home_geo.lon:.7f},{ap.home_geo.alt:.1f}  "
                f"local origin {o.lat:.7f},{o.lon:.7f}  mode {ap.mode.name} "
                f"{'armed' if ap.armed else 'disarmed'}")

    def name(self, i: int) -> str:
        """Vehicle i as logs name it: its system id, ``NET:SYSID`` on networks after the
        first (as the commander names it)."""
        net, sysid = self.layout[i]
        return str(sysid) if net == 0 else f"{net}:{sysid}"

    def local_port(self, i: int) -> int:
        """UDP port vehicle i listens on."""
        return self._endpoint_of[i].local_port

    def cpu_share(self) -> float:
        """Process CPU time per wall second since start (all threads of the process)."""
        wall = time.perf_counter() - self._wall0
        return (time.process_time() - self._cpu0) / wall if wall > 0 else 0.0

    # --- the loop ---------------------------------------------------------------------

    async def _run(self) -> None:
        cfg = self.config
        dt = 1.0 / cfg.rate
        while True:
            target_wall = self._t0 + (self.sim_time + dt) / cfg.speed
            delay = target_wall - self._clock_now()
            # Always yield, also when catching up: datagrams must keep flowing both ways.
            await asyncio.sleep(max(0.0, delay))
            if delay < -0.25:
                # Far behind (machine busy): re-anchor rather than burst to catch up.
                self.overruns += 1
                self._t0 -= delay
            try:
                self.tick(dt)
            except Exception:
                log.exception("emulator tick failed at t=%.3f; the fleet stops", self.sim_time)
                raise

    def height_bias(self, t: float | None = None) -> np.ndarray:
        """Each vehicle's height-estimate bias [m, down], (N,): estimate = truth + bias."""
        t = self.sim_time if t is None else t
        return estimator.bias(self.drift, t, self.drift_params)

    def estimate_bias(self) -> np.ndarray:
        """Each vehicle's horizontal estimate bias now [m, north/east], (N, 2): estimate =
        truth + bias (+ white noise); zero without an ``estimate_error`` fault. (A state,
        not a function of time like ``height_bias``: only the current value is known.)"""
        return self._position_error.copy()

    def tick(self, dt: float) -> None:
        """One physics/autopilot step of ``dt`` simulated seconds (public for lockstep use)."""
        now = self.sim_time + dt
        aps = self.autopilots
        self._inject(now)
        cmd = self._command()
        self.state = physics.step(self.state, cmd, dt, self.config.physics, self._rng)
        self.sim_time = now
        self.ticks += 1
        flying = cmd.motors_on & ~self.state.on_ground
        self.drift = estimator.advance(self.drift, dt, flying, self.drift_params,
                                       self._drift_rng)
        self._position_error = estimator.advance_position_error(
            self._position_error, dt, self._error_sigma, self._error_tau, self._estimate_rng)
        pos, vel = physics.measure(self.state, self.config.physics, self._rng)
        pos -= self.origins
        pos[:, :2] += self._position_error
        pos[:, 2] += self.height_bias(now)
        vel[:, 2] += estimator.bias_rate(self.drift, now, self.drift_params)
        roll, pitch = physics.attitude(self.state)
        # Python floats and bools of every row at once (the values float() and bool() give).
        yaw = self.state.yaw.tolist()
        ground = self.state.on_ground.tolist()
        roll, pitch = roll.tolist(), pitch.tolist()
        acc_h, acc_v = (a.tolist() for a in self.pos_accuracy)
        for i, ap in enumerate(aps):
            ap.update(now, Sense(pos=pos[i], vel=vel[i], yaw=yaw[i], roll=roll[i],
                                 pitch=pitch[i], on_ground=ground[i],
                                 pos_horiz_accuracy=acc_h[i], pos_vert_accuracy=acc_v[i]))
            if ap.events:
                self._log_events(i)
        self._put_positions(pos, vel)
        for i in range(len(aps)):
            self._flush(i, now)

    def _put_positions(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """Encode the LOCAL_POSITION_NED frames the autopilots left to the fleet this tick
        (``Autopilot.defer_position``) in one vectorised pass (``encode_positions``): the
        same bytes each would have made of its ``Sense``, which holds these rows."""
        aps = self.autopilots
        due = [i for i, ap in enumerate(aps) if ap.deferred_position is not None]
        if not due:
            return
        slots = [aps[i].deferred_position for i in due]
        rows = np.array(due)
        frames, ok = encode_positions(
            np.array([s[1] for s in slots]), self._sysids[rows], self._compids[rows],
            np.array([s[2] for s in slots], dtype=np.int64), pos[rows], vel[rows])
        buf = frames.tobytes()
        size = POSITION_FRAME.itemsize
        good = ok.tolist()
        for k, i in enumerate(due):
            aps[i].put_position(buf[k * size:(k + 1) * size] if good[k] else None)

    def _command(self) -> physics.Command:
        """The autopilots' setpoints as the physics' command."""
        sps = [ap.setpoint() for ap in self.autopilots]
        # Setpoints are in each vehicle's estimate: the physics needs them in truth.
        est_to_truth = self.origins.copy()
        est_to_truth[:, :2] -= self._position_error
        est_to_truth[:, 2] -= self.height_bias()
        return physics.Command(
            vel_sp=np.array([sp.vel for sp in sps]),
            pos_sp=np.array([sp.pos for sp in sps]) + est_to_truth,
            yaw_sp=np.array([sp.yaw for sp in sps]),
            yaw_rate_sp=np.array([sp.yaw_rate for sp in sps]),
            motors_on=np.array([sp.motors_on for sp in sps]),
            vel_limits=np.array([sp.vel_limits for sp in sps]),
            loop_gains=np.array([[ap.params[k] for k in LOOP_GAIN_PARAMS]
                                 for ap in self.autopilots])
            if self.config.physics.velocity_loop == "px4" else None,
        )

    def warm_up(self) -> None:
        """Run the physics once on a copy of the state, with a random generator of its own:
        its first step in a process loads the compiled kernels (seconds on a busy machine),
        which must not happen inside the first tick, with the fleet's clock running. The
        fleet's state and random streams are left as they were."""
        rng = np.random.default_rng(0)
        state = physics.step(copy.deepcopy(self.state), self._command(), 1.0 / self.config.rate,
                             self.config.physics, rng)
        physics.measure(state, self.config.physics, rng)
        physics.attitude(state)

    def _inject(self, now: float) -> None:
        """Vehicle faults due at ``now`` (link faults act on the datagrams instead)."""
        for i, f in enumerate(self.faults):
            ap = self.autopilots[i]
            if f.fail_at is not None and now >= f.fail_at and not ap.failed:
                ap.fail(now)
            if (f.false_landing_at is not None and now >= f.false_landing_at
                    and not self._false_landing_done[i]):
                self._false_landing_done[i] = ap.false_landing(now)
            if f.pilot_at is not None and now >= f.pilot_at and not self._pilot_done[i]:
                self._pilot_done[i] = True
                ap.pilot_takeover(now, Mode[f.pilot_mode])
            self._log_events(i)

    def _log_events(self, i: int) -> None:
        ap = self.autopilots[i]
        for t, text in ap.events:
            log.info("vehicle %s [t=%.2f]: %s", self.name(i), t, text)
        ap.events.clear()

    # --- datagrams --------------------------------------------------------------------

    def _flush(self, i: int, t: float | None = None) -> None:
        """Send what vehicle i queued; ``t``: the simulated time it was produced at (its
        stamps' time), which a link cut is judged at (default: now)."""
        ep = self._endpoint_of[i] if self._endpoint_of else None
        out = self.autopilots[i].datagrams_to_send()
        if ep is None:
            # No sockets (lockstep use): keep the datagrams for the caller. Cuts (and a lost
            # link) hold here too; loss, delay and duplication need the UDP path.
            if out and self.faults[i].link_cut(self.sim_time):
                self.dropped["cut"] += len(out)
                return
            self.outbox.extend((i, data, addr) for data, addr in out)
            return
        if not self.faults[i].any_link_fault:  # what _through_link does then, directly
            send = ep.sendto
            for data, addr in out:
                for dest in (ep.peers if addr is None else (addr,)):
                    send(data, dest)
            return
        for data, addr in out:
            for dest in (ep.peers if addr is None else (addr,)):
                self._outbound(i, ep, data, dest, t)

    def _link_passes(self, f: VehicleFaults, now: float) -> bool:
        if f.link_cut(now):
            self.dropped["cut"] += 1
            return False
        if f.loss and self._fault_rng.random() < f.loss:
            self.dropped["loss"] += 1
            return False
        return True

    def _delays(self, f: VehicleFaults) -> list[float]:
        copies = 2 if f.duplicate and self._fault_rng.random() < f.duplicate else 1
        out = []
        for _ in range(copies):
            d = f.latency + (f.jitter * self._fault_rng.standard_normal() if f.jitter else 0.0)
            out.append(max(0.0, d) / self.config.speed)
        return out

    def _through_link(self, i: int, t: float | None, action, *args) -> None:
        """Do ``action(*args)`` as vehicle ``i``'s link would: now, later, twice or never.

        ``t``: the simulated time the link is judged at (a cut): for a frame the vehicle
        sent, the time it was produced, since its stamps tell that time (the clock may have
        run on past the tick that made it while the fleet was busy); None: now."""
        f = self.faults[i]
        if not f.any_link_fault:
            action(*args)
            return
        if not self._link_passes(f, self.now() if t is None else t):
            return
        loop = asyncio.get_running_loop()
        for d in self._delays(f):
            if d > 0:
                loop.call_later(d, action, *args)
            else:
                action(*args)

    def _outbound(self, i: int, ep: _Endpoint, data: bytes, dest,
                  t: float | None = None) -> None:
        self._through_link(i, t, ep.sendto, data, dest)

    def _inbound(self, i: int, ep: _Endpoint, data: bytes, addr: Hashable) -> None:
        if not self.faults[i].any_link_fault:  # what _through_link does then, directly
            self._deliver(i, ep, data, addr)
            return
        self._through_link(i, None, self._deliver, i, ep, data, addr)

    def receive(self, i: int, data: bytes, addr: Hashable = "memory") -> None:
        """Hand vehicle i a datagram without sockets (lockstep use); replies go to outbox.

        A cut link (``cut``, ``lose_link``) drops it, as over UDP. Not rate-limited: the
        ``uplink_rate`` bottleneck sits at the sockets, so this path ignores it."""
        if self.faults[i].link_cut(self.sim_time):
            self.dropped["cut"] += 1
            return
        self._deliver(i, None, data, addr)

    def _deliver(self, i: int, ep: _Endpoint | None, data: bytes, addr) -> None:
        ap = self.autopilots[i]
        now = self.vehicle_now()
        if self.lean_rx and ap.take_lean(data, addr, now):
            # The commonest datagrams, one setpoint or TIMESYNC: a good message, no event.
            if ep is not None:
                ep.learn(addr)
        else:
            good_before = ap.codec.stats.rx_messages
            ap.receive_datagram(data, addr, now)
            if ep is not None and ap.codec.stats.rx_messages > good_before:
                ep.learn(addr)
        if ap.events:
            self._log_events(i)
        if ap._out:  # has_output, without a property call per datagram
            self._flush(i, now)

    # --- reporting --------------------------------------------------------------------

    def stats(self) -> dict:
        """Counters per vehicle and for the fleet."""
        vehicles = []
        for i, ap in enumerate(self.autopilots):
            st = ap.codec.stats
            vehicles.append({
                "sysid": ap.sysid, "network": self.layout[i][0],
                "mode": ap.mode.name, "armed": ap.armed,
                "rx_messages": st.rx_messages, "rx_bad": st.rx_bad,
                "rx_truncated": st.rx_truncated, "rx_unknown": st.rx_unknown,
                "tx_messages": st.tx_messages, **ap.counters,
                "signing": ap.signing.active, "rx_rejected": ap.signing.rejected_total(),
                "position": [round(float(c), 3) for c in self.state.pos[i]],
                "height_bias": round(float(self.height_bias()[i]), 3),
                "estimate_bias": [round(float(c), 3) for c in self._position_error[i]],
            })
        return {"sim_time": self.sim_time, "ticks": self.ticks, "overruns": self.overruns,
                "dropped": dict(self.dropped), "uplink": self.uplink_stats(),
                "vehicles": vehicles}

    def uplink_stats(self) -> dict:
        """The ``uplink_rate`` bottleneck's counters, present whether it is on or not:
        ``rate`` (datagrams per simulated second; None = off, unlimited), ``queue`` (its
        capacity), ``delivered`` and ``dropped`` (datagrams handed on to the vehicles and
        dropped at a full queue, since the fleet was made), ``queued`` (waiting now),
        ``max_queued`` and ``max_wait_s`` (the longest wait, in simulated seconds: the
        largest latency it added). Off, every counter is 0: datagrams bypass it."""
        if self._uplink is None:
            return {"rate": None, "queue": self.config.uplink_queue, "delivered": 0,
                    "dropped": 0, "queued": 0, "max_queued": 0, "max_wait_s": 0.0}
        return self._uplink.stats()
