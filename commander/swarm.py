"""Fleet orchestration: one mission from connect to disarm, over MAVLink, with failsafes.

Phases, each with a timeout and a report naming the vehicle that failed and why:

    connect -> preflight -> arm -> takeoff -> offboard -> mission -> land

The mission loop runs the shared control tick (``commander.tick``) at the mission's
control rate: telemetry snapshot in the mission frame -> slots -> solver -> avoidance ->
controller -> one velocity setpoint per vehicle. Failsafes (mission ``safety``):

- telemetry older than ``stale_timeout`` marks a vehicle lost: it leaves the game and the
  formation is re-solved for the others; if its link comes back it is sent to hold or
  land (``link_loss``);
- fewer healthy vehicles than ``min_vehicles`` aborts the mission;
- a geofence breach sends that vehicle to hold; low battery lands it (``low_battery``);
- SIGINT/SIGTERM: every vehicle gets the abort action (land, or hold) at once, the logs
  are flushed, and the run ends with a non-zero exit. A second signal stops waiting for
  the landing; it never kills motors. Forced disarm happens only with ``kill_on_abort``.

With no connection given, the bundled emulator (``sitl.fleet``) is started in this
process from the mission's ``simulation`` block; its true state is recorded next to what
the vehicles report, and the metrics use the true state (with real vehicles they use the
reported positions, and say so).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from sitl.autopilot import GeoPoint
from sitl.faults import VehicleFaults
from sitl.fleet import DEFAULT_HOME, Fleet, FleetConfig

from . import plot
from .game import FormationGame
from .link import urls
from .link.frames import Geo, ned_to_geo, origin_offset
from .link.protocol import CommandError, FleetView, Station, VehicleLink
from .link.transport import Transport, mav_factory
from .metrics import RunRecord, compute_metrics
from .mission import Mission
from .record import Recorder, TickRecord, run_dir_name
from .solvers import solve
from .tick import FormationControl

LPN_ID = 32  # LOCAL_POSITION_NED
ARRIVAL_FILTER_TAU = 0.5  # [s] time constant of the error filter of the arrival test
HOME_ID = 242
ORIGIN_ID = 49


class MissionAborted(Exception):
    """The operator (or a failsafe) ended the mission."""


class PhaseFailed(Exception):
    def __init__(self, phase: str, reason: str):
        self.phase = phase
        self.reason = reason
        super().__init__(f"{phase}: {reason}")


@dataclass
class RunOptions:
    """How ``swarm run`` flies a mission."""

    connect: list[str] | None = None
    """Connection strings; None starts the bundled emulator."""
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


@dataclass
class RunResult:
    outcome: str
    """``completed``, ``aborted`` or ``failed``."""
    reason: str
    run_dir: Path
    summary: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return 0 if self.outcome == "completed" else 1


class Display:
    """Status output: a live terminal line, JSON lines, or nothing."""

    def __init__(self, mode: str, stream: TextIO | None = None):
        self.mode = mode
        self.out = stream or sys.stdout
        self._live = mode == "live" and self.out.isatty()
        self._last = -math.inf

    def event(self, t: float, kind: str, text: str, **fields: Any) -> None:
        if self.mode == "json":
            print(json.dumps({"t": round(t, 3), "event": kind, "text": text, **fields},
                             default=str), file=self.out, flush=True)
        elif self.mode == "live":
            if self._live:
                self.out.write("\r\x1b[2K")
            print(f"[{t:7.2f}] {text}", file=self.out, flush=True)

    def status(self, now_wall: float, **s: Any) -> None:
        if now_wall - self._last < 0.5:
            return
        self._last = now_wall
        if self.mode == "json":
            print(json.dumps({"status": s}, default=str), file=self.out, flush=True)
        elif self._live:
            line = (f"{s['phase']:<8} t={s['t']:6.1f}s  healthy {s['healthy']}/{s['n']}  "
                    f"form.err {s['err']:.3f} m  solver {s['ms']:.1f} ms  overruns "
                    f"{s['overruns']}")
            self.out.write("\r\x1b[2K" + line)
            self.out.flush()

    def progress(self, now_wall: float, phase: str, done: int, total: int) -> None:
        if now_wall - self._last < 0.5:
            return
        self._last = now_wall
        if self.mode == "json":
            print(json.dumps({"status": {"phase": phase, "done": done, "total": total}}),
                  file=self.out, flush=True)
        elif self._live:
            bar = "#" * int(20 * done / max(total, 1))
            self.out.write(f"\r\x1b[2K{phase:<9} [{bar:<20}] {done}/{total}")
            self.out.flush()

    def close(self) -> None:
        if self._live:
            self.out.write("\n")
            self.out.flush()


def low_pass(t: np.ndarray, x: np.ndarray, tau: float) -> np.ndarray:
    """First-order low-pass of samples x (T, ...) taken at times t (T,), along time.

    Reported positions carry the positioning noise (5 cm per axis indoors); unfiltered,
    the noise alone adds metres of path length per minute and keeps a 0.15 m recovery
    test from ever holding for 20 vehicles. NaN samples (a lost vehicle) hold the last
    value.
    """
    out = np.array(x, dtype=float, copy=True)
    if len(t) < 2:
        return out
    alpha = 1.0 - np.exp(-np.diff(t) / tau)  # (T-1,) per-step gain at the actual spacing
    for k in range(1, len(t)):  # over time; each step is one array operation over vehicles
        prev, cur = out[k - 1], out[k]
        upd = prev + alpha[k - 1] * (cur - prev)
        out[k] = np.where(np.isfinite(cur), np.where(np.isfinite(prev), upd, cur), prev)
    return out


def free_port_base(n: int, low: int = 20000, high: int = 32000) -> int:
    """A base of ``n`` consecutive free UDP ports on localhost, for the bundled emulator."""
    rng = np.random.default_rng()
    for _ in range(200):
        base = int(rng.integers(low, high - n))
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError("no free UDP port range for the emulator")


class SwarmRun:
    """One mission flown over MAVLink."""

    def __init__(self, mission: Mission, options: RunOptions, *,
                 display: Display | None = None):
        self.mission = mission
        self.opt = options
        self.n = mission.n
        self.sysids = [1 + i for i in range(self.n)]
        self.method = options.solver or mission.solver.name
        self.display = display or Display(options.display)
        self.fleet: Fleet | None = None
        self.transport: Transport | None = None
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
        self.ref: Geo | None = None
        self.lost = np.zeros(self.n, dtype=bool)
        self.held = np.zeros(self.n, dtype=bool)
        """Vehicles sent out of the formation (geofence, battery, link return)."""
        self.out_reason: dict[int, str] = {}
        self.overruns = 0
        self._listening_since = -math.inf
        """Commander time the loop last resumed after stalling (see _failsafes)."""
        self.jitter_ms: list[float] = []
        self.end_time: float | None = None
        """Mission time the formation arrived (the metrics' end of mission)."""
        self._interventions = 0
        self._sp0: np.ndarray | None = None  # setpoints sent per vehicle when the loop began
        self._t_last_tick: float | None = None
        self.mission_t0 = 0.0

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

    async def _wait(self, pred: Callable[[], bool], timeout: float, phase: str,
                    progress: Callable[[], tuple[int, int]] | None = None) -> bool:
        """Wait for ``pred`` (commander seconds), showing progress, aborting on a signal."""
        assert self.transport is not None
        deadline = self.now() + timeout
        while True:
            if self._abort.is_set():
                raise MissionAborted(self._abort_reason)
            if pred():
                return True
            if self.now() >= deadline:
                return False
            if progress is not None:
                done, total = progress()
                self.display.progress(time.monotonic(), phase, done, total)
            wait = min(0.25, deadline - self.now())
            await self.transport.wait_for(lambda: pred() or self._abort.is_set(), wait)

    # --- set-up ---------------------------------------------------------------------------

    def _reference(self) -> Geo:
        o = self.mission.origin
        if o is not None:
            return Geo(o.lat, o.lon, o.alt)
        return Geo(DEFAULT_HOME.lat, DEFAULT_HOME.lon, DEFAULT_HOME.alt)

    async def _start_emulator(self) -> list[str]:
        m = self.mission
        base = free_port_base(self.n)
        ref = self._reference()
        rate = self._position_rate()
        rates = {"LOCAL_POSITION_NED": rate}
        from sitl.autopilot import DEFAULT_RATES

        cfg = FleetConfig(
            count=self.n, base_port=base, bind_base_port=0, host="127.0.0.1",
            positions=m.initial_positions().tolist(), home=GeoPoint(ref.lat, ref.lon, ref.alt),
            speed=self.opt.speed, rates={**DEFAULT_RATES, **rates},
            params={"MIS_TAKEOFF_ALT": float(self._altitude())},
            physics=m.physics_params(), faults=self.opt.faults,
            seed=m.simulation.seed if self.opt.seed is None else self.opt.seed,
        )
        self.fleet = Fleet(cfg)
        await self.fleet.start()
        self.event("emulator", f"bundled emulator: {self.n} vehicles on UDP "
                   f"127.0.0.1:{base}..{base + self.n - 1}", base_port=base)
        return [f"udpin://127.0.0.1:{base}+{self.n}"]

    def _warm_up(self) -> None:
        """Solve one small game before any vehicle is connected: the first solve of a
        process loads the compiled solver (a fraction of a second), which must not happen
        inside the first control tick."""
        m = self.mission
        k = min(self.n, 2)
        pos = m.initial_positions()[:k]
        control = FormationControl(m, self.method, np.random.default_rng(0))
        game = FormationGame(pos, np.zeros((k, 3)), pos, m.obstacle_set(),
                             dt=control.dt, params=control.game_params)
        solve(game, self.method, np.random.default_rng(0), **control.options)
        game.nash_gap(np.zeros((k, 3)))

    def _position_rate(self) -> float:
        """LOCAL_POSITION_NED rate asked of every vehicle: one sample per control tick (a
        faster stream costs the ground station decoding time and buys nothing)."""
        return max(self.mission.controller.rate, 20.0)

    def _altitude(self) -> float:
        """Formation altitude above the takeoff points [m]."""
        wp = self.mission.leader.waypoints_ned()
        return float(-wp[0, 2])

    async def setup(self) -> None:
        loop = asyncio.get_running_loop()
        self._t0_wall = loop.time()
        out = Path(self.opt.out_dir) / run_dir_name(self.mission.name)
        self.recorder = Recorder(out, self.sysids, self.mission.to_yaml(),
                                 telemetry_rate=self.mission.recording.telemetry_rate)
        self.event("start", f"mission {self.mission.name}: {self.n} vehicles, solver "
                   f"{self.method}, run directory {out}", run_dir=str(out))
        self._warm_up()
        conns = self.opt.connect or await self._start_emulator()
        endpoints = urls.parse_all(conns)
        self.station = Station(mav_factory())
        self.view = self.station.expect(self.sysids)
        self.transport = Transport(endpoints, self.station, clock=self.now, speed=self.opt.speed,
                                   tap=self.recorder.tlog_tap if self.mission.recording.tlog
                                   else None)
        await self.transport.open()

    # --- phases -----------------------------------------------------------------------

    async def connect(self) -> None:
        self.phase = "connect"
        st = self.station
        assert st is not None and self.transport is not None

        def heard() -> int:
            return sum(1 for s in self.sysids
                       if s in st.links and st.links[s].telemetry.t_heartbeat > -math.inf)

        ok = await self._wait(lambda: heard() == self.n, self.opt.connect_timeout, "connect",
                              lambda: (heard(), self.n))
        if not ok:
            missing = [s for s in self.sysids if s not in st.links
                       or st.links[s].telemetry.t_heartbeat == -math.inf]
            raise PhaseFailed("connect", f"no heartbeat from system id(s) {missing} within "
                              f"{self.opt.connect_timeout:g} s on "
                              f"{', '.join(str(e) for e in self.transport.endpoints)}")
        self.event("connect", f"all {self.n} vehicles heard")
        # Frame origins: ask for HOME_POSITION / GPS_GLOBAL_ORIGIN rather than wait for streams.
        now = self.now()
        for lk in self.links():
            if lk.telemetry.home_local is None:
                lk.request_message(HOME_ID, now)
            lk.set_message_interval(LPN_ID, self._position_rate(), now)
        self.transport.flush()
        ok = await self._wait(lambda: all(lk.telemetry.frame_origin() is not None
                                          and math.isfinite(lk.telemetry.t_position)
                                          for lk in self.links()), 5.0, "connect")
        if not ok:
            bad = [lk.sysid for lk in self.links() if lk.telemetry.frame_origin() is None
                   or not math.isfinite(lk.telemetry.t_position)]
            raise PhaseFailed("connect", f"vehicle(s) {bad} sent no home position or local "
                              "position within 5 s")
        self._build_frame()

    def _build_frame(self) -> None:
        """Mission-frame offsets of every vehicle's local frame."""
        ref = self._reference() if self.mission.origin is not None or self.fleet else None
        origins = [lk.telemetry.frame_origin() for lk in self.links()]
        if ref is None:
            # No anchor given: the frame sits where vehicle 0's home is at its layout spot.
            home0 = self.links()[0].telemetry.home_geo
            layout0 = self.mission.initial_positions()[0]
            lat, lon, _ = ned_to_geo(np.array([-layout0[0], -layout0[1], 0.0]), home0)
            ref = Geo(float(lat), float(lon), home0.alt)
        self.ref = ref
        self.offsets = np.array([origin_offset(o, z, ref) for o, z in origins])
        pos = self.positions()
        layout = self.mission.initial_positions()
        dev = np.linalg.norm(pos[:, :2] - layout[:, :2], axis=1)
        far = np.flatnonzero(dev > 1.0)
        if far.size:
            self.event("warning", "vehicles far from their layout positions: " + ", ".join(
                f"{self.sysids[i]} ({dev[i]:.1f} m)" for i in far))

    def positions(self) -> np.ndarray:
        """Reported positions in the mission frame, (N, 3)."""
        return self.view.position + self.offsets

    def velocities(self) -> np.ndarray:
        return self.view.velocity.copy()

    async def preflight(self) -> None:
        self.phase = "preflight"
        now = self.now()
        problems = []
        thr = self.mission.safety.low_battery.threshold
        for lk in self.links():
            t = lk.telemetry
            if now - t.t_position > self.mission.safety.stale_timeout:
                problems.append(f"vehicle {lk.sysid}: no recent position")
            if not t.landed:
                problems.append(f"vehicle {lk.sysid}: not on the ground (landed state "
                                f"{t.landed_state})")
            if math.isfinite(t.battery_remaining) and t.battery_remaining <= thr:
                problems.append(f"vehicle {lk.sysid}: battery {t.battery_remaining:.0%} at or "
                                f"below the {thr:.0%} threshold")
        if problems:
            raise PhaseFailed("preflight", "; ".join(problems))
        self.event("preflight", "all vehicles ready")

    async def arm_and_takeoff(self) -> None:
        assert self.transport is not None
        self.phase = "arm"
        now = self.now()
        res = await self.transport.run_all([lk.arm(now) for lk in self.links()])
        bad = {s: e for s, e in res.items() if e is not None}
        if bad:
            raise PhaseFailed("arm", "; ".join(str(e) for e in bad.values()))
        # PX4 shows the armed flag with the next heartbeat (up to ~1 s later).
        if not await self._wait(lambda: all(lk.telemetry.armed for lk in self.links()), 3.0,
                                "arm"):
            bad_ids = [lk.sysid for lk in self.links() if not lk.telemetry.armed]
            raise PhaseFailed("arm", f"vehicle(s) {bad_ids} acknowledged but never reported "
                              "armed")
        self.event("arm", "all vehicles armed")
        self.phase = "takeoff"
        alt = self._altitude()
        now = self.now()
        pcs = [lk.takeoff(now, lk.telemetry.home_geo.alt + alt) for lk in self.links()]
        res = await self.transport.run_all(pcs)
        bad = {s: e for s, e in res.items() if e is not None}
        if bad:
            raise PhaseFailed("takeoff", "; ".join(str(e) for e in bad.values()))

        def up() -> list[bool]:
            h = -self.positions()[:, 2]
            return [bool(abs(h[i] - alt) < 0.25) for i in range(self.n)]

        timeout = alt / 0.5 + 15.0
        if not await self._wait(lambda: all(up()), timeout, "takeoff",
                                lambda: (sum(up()), self.n)):
            low = [self.sysids[i] for i, ok in enumerate(up()) if not ok]
            raise PhaseFailed("takeoff", f"vehicle(s) {low} did not reach {alt:g} m within "
                              f"{timeout:g} s")
        self.event("takeoff", f"all vehicles at {alt:g} m")

    async def start_offboard(self) -> None:
        assert self.transport is not None
        self.phase = "offboard"
        now = self.now()
        for lk in self.links():
            lk.set_velocity((0.0, 0.0, 0.0), now)
        self.transport.flush()
        # PX4 refuses OFFBOARD unless setpoints are already streaming.
        t_start = self.now()
        await self._wait(lambda: self.now() - t_start >= 0.5, 1.0, "offboard")
        now = self.now()
        res = await self.transport.run_all([lk.set_mode("OFFBOARD", now) for lk in self.links()])
        bad = {s: e for s, e in res.items() if e is not None}
        if bad:
            raise PhaseFailed("offboard", "; ".join(str(e) for e in bad.values()))
        if not await self._wait(lambda: all(lk.telemetry.mode == "OFFBOARD"
                                            for lk in self.links()), 3.0, "offboard"):
            bad_ids = [lk.sysid for lk in self.links() if lk.telemetry.mode != "OFFBOARD"]
            raise PhaseFailed("offboard", f"vehicle(s) {bad_ids} not in OFFBOARD")
        self.event("offboard", "all vehicles in OFFBOARD")

    # --- mission loop ---------------------------------------------------------------------

    def _out_of_formation(self, i: int, why: str, action: str, now: float) -> None:
        lk = self.links()[i]
        self.held[i] = True
        self.out_reason[self.sysids[i]] = why
        lk.stop_stream()
        if action == "land":
            lk.land(now)
        elif action == "rtl":
            lk.rtl(now)
        else:
            lk.set_mode("HOLD", now)
        self.event("failsafe", f"vehicle {self.sysids[i]}: {why} -> {action}",
                   sysid=self.sysids[i], action=action)

    def _failsafes(self, now: float, pos: np.ndarray) -> None:
        s = self.mission.safety
        links = self.links()
        # Silence counts only from when this process was last able to listen: after the
        # loop itself stalled (a slow tick, a busy machine), datagrams wait unread in the
        # sockets, and declaring the vehicles lost then would be our fault, not theirs.
        heard = self.view.t_position
        stale = now - np.maximum(heard, self._listening_since) > s.stale_timeout
        for i in np.flatnonzero(stale & ~self.lost & ~self.held):
            self.lost[i] = True
            links[i].stop_stream()
            self.out_reason[self.sysids[i]] = "telemetry lost"
            self.event("lost", f"vehicle {self.sysids[i]}: no telemetry for "
                       f"{s.stale_timeout:g} s, dropped from the formation",
                       sysid=self.sysids[i])
        for i in np.flatnonzero(self.lost & ~stale & ~self.held):
            self._out_of_formation(i, "link returned", s.link_loss, now)
        box = self.mission.geofence_box()
        if box is not None:
            lo, hi = np.array(box[0]), np.array(box[1])
            out = np.any((pos < lo) | (pos > hi), axis=1) & ~self.lost & ~self.held
            for i in np.flatnonzero(out):
                self._out_of_formation(i, "geofence breach", "hold", now)
        batt = self.view.battery
        low = (batt <= s.low_battery.threshold) & ~self.lost & ~self.held
        for i in np.flatnonzero(low):
            self._out_of_formation(i, f"battery {batt[i]:.0%}", s.low_battery.action, now)
        healthy = int((~self.lost & ~self.held).sum())
        if healthy < s.min_vehicles:
            raise PhaseFailed("mission", f"only {healthy} healthy vehicle(s), the mission "
                              f"needs at least {s.min_vehicles}")

    async def fly_mission(self) -> bool:
        """The control loop; True if the formation arrived, False at the time limit."""
        assert self.transport is not None and self.recorder is not None
        m = self.mission
        self.phase = "mission"
        rng = np.random.default_rng(np.random.SeedSequence(
            m.simulation.seed if self.opt.seed is None else self.opt.seed).spawn(4)[3])
        control = FormationControl(m, self.method, rng)
        dt = control.dt
        loop = asyncio.get_running_loop()
        self.mission_t0 = self.now()
        self._sp0 = np.array([lk.counters.setpoints for lk in self.links()])
        arrived_since: float | None = None
        err_f: np.ndarray | None = None  # (N,) low-passed slot error [m]
        links = self.links()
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
                self._listening_since = self.now()
                k = int(((loop.time() - self._t0_wall) * self.opt.speed - self.mission_t0)
                        / dt) + 1
                await asyncio.sleep(0)
                continue
            now = self.now()
            t = k * dt
            pos = self.positions()
            self._failsafes(now, pos)
            active = ~self.lost & ~self.held
            out = control.step(t, np.where(active[:, None], pos, 0.0), active)
            for text in out.events:
                self.event("formation", text)
            for i in np.flatnonzero(active):
                links[i].set_velocity(out.v_cmd[i], now)
            self.transport.flush()
            true = self.fleet.state.pos.copy() if self.fleet is not None else None
            slots_now = control.slots(t)  # (N, 3) P_i(t)
            self.recorder.tick(TickRecord(
                t=t, phase="mission", active=active.copy(), pos=pos, vel=self.velocities(),
                cmd=out.v_cmd, slots=np.where(active[:, None], slots_now, np.nan),
                true_pos=true, solver_ms=out.solver_ms, nash_gap=out.nash_gap, fitness=out.fun,
                interventions=out.interventions, custom_mode=self.view.custom_mode.copy(),
                armed=self.view.armed.copy()))
            self._interventions = control.controller.interventions
            self._t_last_tick = self.now()
            err = np.linalg.norm(pos - slots_now, axis=1)
            # Arrival is judged on a low-passed error: the reported positions carry the
            # positioning noise, and with many vehicles one of them is always momentarily
            # off by a noise spike (4 sigma x 100 vehicles x 50 Hz = several per second).
            err_f = err.copy() if err_f is None else err_f + (dt / ARRIVAL_FILTER_TAU) * (
                np.nan_to_num(err) - err_f)
            self.display.status(time.monotonic(), phase="mission", t=t,
                                healthy=int(active.sum()), n=self.n,
                                err=float(np.mean(err[active])) if active.any() else math.nan,
                                ms=out.solver_ms, overruns=self.overruns)
            self.recorder.flush()
            if t >= m.arrival_time and active.any():
                if np.all(err_f[active] <= m.simulation.arrival_tolerance):
                    arrived_since = t if arrived_since is None else arrived_since
                    if t - arrived_since >= m.simulation.arrival_hold:
                        self.event("arrived", "all vehicles on their final slots")
                        self.end_time = arrived_since
                        return True
                else:
                    arrived_since = None
            if t >= m.time_limit:
                return False
            k += 1

    async def land_all(self, action: str = "land") -> None:
        assert self.transport is not None
        self.phase = "land"
        now = self.now()
        # Every vehicle we still hear, including one whose link came back.
        stale = self.mission.safety.stale_timeout
        links = [lk for lk in self.links() if now - lk.telemetry.t_position <= stale]
        if action == "hold":
            pcs = [lk.set_mode("HOLD", now) for lk in links]
        else:
            pcs = [lk.land(now) for lk in links]
        self.transport.flush()
        res = await self.transport.run_all(pcs)
        for s, e in res.items():
            if e is not None:
                self.event("error", f"{action}: {e}", sysid=s)
        for lk in links:
            lk.stop_stream()
        if action == "hold":
            return

        def down() -> list[bool]:
            return [lk.telemetry.landed and not lk.telemetry.armed for lk in links]

        if not await self._wait(lambda: all(down()), self._altitude() / 0.5 + 20.0, "landing",
                                lambda: (sum(down()), len(links))):
            still = [lk.sysid for lk, d in zip(links, down(), strict=True) if not d]
            self.event("warning", f"vehicle(s) {still} not landed and disarmed in time")
        else:
            self.event("landed", f"{len(links)} vehicle(s) landed and disarmed")

    async def _abort_vehicles(self) -> None:
        """Abort action for every vehicle, sent at once; waits for the landing unless a
        second signal arrives."""
        assert self.transport is not None
        now = self.now()
        for lk in self.links():
            lk.stop_stream()
            if self.opt.kill_on_abort:
                lk.disarm(now, force=True)
            elif self.opt.abort_action == "hold":
                lk.set_mode("HOLD", now)
            else:
                lk.land(now)
        self.transport.flush()
        what = "force disarm" if self.opt.kill_on_abort else self.opt.abort_action
        self.event("abort", f"abort: {what} sent to all {self.n} vehicles")
        if self.opt.kill_on_abort or self.opt.abort_action == "hold":
            await asyncio.sleep(0.3 / self.opt.speed)  # let the retries go out
            return
        self._abort.clear()
        self._abort_reason = "second signal"
        with contextlib.suppress(MissionAborted):
            await self.land_all("land")

    # --- the whole run ----------------------------------------------------------------

    def request_abort(self, why: str) -> None:
        self._signals += 1
        if self._signals == 1:
            self._abort_reason = why
        else:
            self.display.event(self.now(), "abort", "second signal: not waiting for the "
                               "landing (vehicles keep landing on their own)")
        self._abort.set()

    async def run(self) -> RunResult:
        outcome, reason = "failed", ""
        try:
            await self.setup()
            await self.connect()
            await self.preflight()
            await self.arm_and_takeoff()
            await self.start_offboard()
            arrived = await self.fly_mission()
            if arrived:
                await self.land_all()
                outcome, reason = "completed", "all vehicles reached the final formation"
            else:
                reason = f"time limit {self.mission.time_limit:g} s reached before arrival"
                self.event("failed", reason)
                await self.land_all()
        except MissionAborted as e:
            outcome, reason = "aborted", str(e) or "operator abort"
            if self.transport is not None and self.station is not None:
                await self._abort_vehicles()
        except PhaseFailed as e:
            reason = str(e)
            self.event("failed", reason)
            if self.transport is not None and self.phase not in ("connect", "preflight"):
                with contextlib.suppress(MissionAborted):
                    self._abort.clear()
                    await self._abort_vehicles()
        except (OSError, urls.ConnectionStringError) as e:
            reason = f"{self.phase}: {e}"
            self.event("failed", reason)
        except CommandError as e:
            reason = f"{self.phase}: {e}"
            self.event("failed", reason)
        finally:
            summary = self._finish(outcome, reason)
            if self.transport is not None:
                self.transport.close()
            if self.fleet is not None:
                await self.fleet.stop()
            self.display.close()
        assert self.recorder is not None
        return RunResult(outcome, reason, self.recorder.dir, summary)

    def _finish(self, outcome: str, reason: str) -> dict:
        rec = self.recorder
        if rec is None:
            return {}
        self.event("end", f"{outcome}: {reason}", outcome=outcome)
        arrays = rec.arrays("mission")
        m = self.mission
        use_true = self.fleet is not None
        if use_true:
            pos = arrays["true_pos"]
        else:
            # Filter the deviation from the slot, not the position: a low-pass of a moving
            # vehicle's position would trail it by speed x tau.
            slots = arrays["slots"]
            pos = slots + low_pass(arrays["t"], arrays["pos"] - slots, ARRIVAL_FILTER_TAU)
        metrics: dict[str, Any] = {}
        if len(arrays["t"]):
            record = RunRecord(
                t=arrays["t"], pos=pos, slots=arrays["slots"], active=arrays["active"],
                obstacles=m.obstacle_set(), radius=m.vehicles.radius, spacing=m.spacing,
                influence_distance=m.controller.d_safe, nash_gap=arrays["nash_gap"],
                solver_ms=arrays["solver_ms"],
                safety_interventions=self._interventions,
                completed=outcome == "completed", end_time=self.end_time,
                eps_rec=m.metrics.eps_rec, rec_hold=m.metrics.rec_hold)
            metrics = compute_metrics(record)
        link = self.transport.stats() if self.transport is not None else {}
        jit = np.array(self.jitter_ms) if self.jitter_ms else np.zeros(1)
        sp_rate = None
        if self._sp0 is not None and self._t_last_tick is not None:
            span = max(self._t_last_tick - self.mission_t0, 1e-9)
            sent = np.array([lk.counters.setpoints for lk in self.links()]) - self._sp0
            sp_rate = {"min": float(sent.min() / span), "median": float(np.median(sent) / span)}
        vehicles = []
        for i, s in enumerate(self.sysids):
            lk = self.station.links.get(s) if self.station is not None else None
            t = lk.telemetry if lk is not None else None
            vehicles.append({
                "sysid": s,
                "lost": bool(self.lost[i]),
                "out_of_formation": self.out_reason.get(s),
                "mode": t.mode if t else None,
                "armed": t.armed if t else None,
                "landed": t.landed if t else None,
                "position": (np.round(self.positions()[i], 3).tolist()
                             if t is not None and np.all(np.isfinite(t.position)) else None),
                "battery": t.battery_remaining if t else None,
                "messages": lk.counters.rx_messages if lk else 0,
            })
        summary = {
            "mission": m.name,
            "solver": self.method,
            "outcome": {"status": outcome, "reason": reason},
            "metrics": metrics,
            "metrics_source": "emulator true state" if use_true else
            f"reported positions (slot error low-passed, {ARRIVAL_FILTER_TAU:g} s)",
            "vehicles": vehicles,
            "link": link,
            "timing": {"control_rate_hz": m.controller.rate, "speed_factor": self.opt.speed,
                       "overruns": self.overruns,
                       "tick_jitter_ms_p50": float(np.percentile(jit, 50)),
                       "tick_jitter_ms_p99": float(np.percentile(jit, 99)),
                       "mission_ticks": len(self.jitter_ms),
                       "setpoint_rate_hz": sp_rate},
            "emulator": self.fleet.stats() if self.fleet is not None else None,
        }
        rec.write_summary(summary)
        rec.close()
        if self.opt.plots and m.recording.plots and len(arrays["t"]) > 1:
            try:
                plot.run_figures(rec.dir, arrays["t"], pos, arrays["slots"], arrays["active"],
                                 m.obstacle_set(), arrays["solver_ms"], m.vehicles.radius,
                                 title=f"{m.name} ({self.method})")
            except Exception as e:  # figures are a convenience; the data is already safe
                print(f"swarm: figures not written: {e}", file=sys.stderr)
        return summary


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


def speed_from_env(flag: float | None) -> float:
    if flag is not None:
        return flag
    return float(os.environ.get("PX4_SIM_SPEED_FACTOR", "1"))
