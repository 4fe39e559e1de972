"""In-process lockstep simulation of a mission: the commander's control tick on sitl physics.

The middle of the ground station's loop (DESIGN 3) runs here unchanged against
:func:`sitl.physics.step`, with no sockets and no clock. The control tick is
:class:`commander.tick.FormationControl`, the very object ``commander.swarm`` flies with:

    measured state (delayed, noisy) -> leader pose and slots P_i(t + dt)
      -> FormationGame -> solve(...) -> v_formation;  movf -> v_obs
      -> Controller.step -> setpoints (delayed, possibly lost) -> physics

What the link does to the data is modelled exactly rather than on a grid of ticks:

* **Latency.** A setpoint sent at tick time ``t`` takes effect at ``t + delay``; the
  measurement used at ``t`` is the true state at ``t - delay`` plus the positioning noise
  of :func:`sitl.physics.measure`. The physics is integrated piecewise between these
  instants, so a 20 ms delay stays 20 ms at a 20 Hz control rate (where rounding to whole
  ticks would make it vanish).
* **Loss.** Each vehicle's setpoint is lost with probability ``packet_loss``; the vehicle
  keeps flying its previous setpoint, as PX4 does in offboard mode.
* **A busy ground station** (``simulation.station_lag``). A tick's setpoints leave
  ``station_lag`` after its samples were read (a fixed time or drawn in [min, max] each
  tick; never before the previous tick's), then cross the link. The tick is told the
  link delay plus its own lag as estimated from the ticks before
  (:class:`commander.tick.StationLag`), as ``swarm run`` measures it on its clock.
* **Link cuts** (``simulation.link_cuts``). Over [start, end) nothing crosses one vehicle's
  link: a setpoint sent then, or a sample taken then, is lost. The vehicle flies its last
  setpoint for PX4's offboard-loss timeout ``COM_OF_LOSS_T`` (1 s), then holds where it is
  and lands in place after ``COM_FAIL_ACT_T`` (5 s); it does not rejoin when the link
  returns. The ground station keeps the vehicle's last sample, growing older; once it is
  older than ``safety.stale_timeout`` the vehicle leaves the formation and is avoided as a
  dropped vehicle (``commander.failsafe.dropped_obstacles`` with the age of its data).
* **False landings** (``simulation.false_landings``). The land detector reports landed in
  the air: the vehicle flies on until PX4 disarms it ``COM_DISARM_LAND`` (2 s) later, then
  falls with its motors off. The ground station sees the report with the sample taken at
  that instant, takes the vehicle out of the formation and avoids it until it is down.
* **Estimate error** (``simulation.estimate_error``, ``estimate_error_tau``). Each
  vehicle's position estimate is off the truth horizontally by a slowly varying bias, the
  emulator's (:func:`sitl.estimator.advance_position_error`, stepped with the physics): a
  sample is the truth plus the bias at the instant it was taken plus the white noise, and
  the vehicle reports its accuracy ``sqrt(2 pos_noise^2 + sigma^2)`` as PX4's
  ESTIMATOR_STATUS does (the tick is given it; ``controller.estimator_accuracy`` decides
  whether the margins use it). PX4 flies its position setpoints (hold, land) in its
  estimate, so in truth they sit ``-bias`` from where they were set. Contacts, separations
  and the formation error are judged on the truth.

The ground station stops sending setpoints to a vehicle out of the formation; a vehicle
dropped by ``simulation.dropouts`` is told to land in place at once.

Take-off is the ground station's job (``commander.swarm``); the simulation starts with the
vehicles hovering at the first waypoint's altitude above their initial layout.

Randomness comes from one ``numpy.random.SeedSequence(seed)`` spawned into independent
streams (physics, measurement, link, solver, station lag, estimate error), so a seed fixes
the trajectory bit for bit; a run without an estimate error draws nothing from its stream
and repeats the runs of the code before it.
The tick reads ``time.perf_counter`` only to report the solver's time; it never feeds back
into the run. The Nash gap of each tick's solution is measured here, outside that timing
(``recording.nash_gap_every``), without drawing random numbers, so measuring it or not
leaves the trajectory unchanged.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from commander.mission import (
    Mission,
    MissionError,
    available_solvers,
    load_mission,
    parse_mission,
)
from sitl import estimator, physics

__all__ = ["SimRun", "load_mission", "simulate", "simulate_batch"]

_EPS_T = 1e-9
_STEADY = True
"""Take the steady ticks' shortcuts in :func:`simulate` (False: every tick runs the general
bookkeeping; the runs are the same bit for bit, which the tests check). A tick is steady
when every sample got through, no vehicle has left the formation or been dropped and the
mission has no false landings; its physics takes one ``physics.step_pieces`` call when no
vehicle's autopilot can change mode during it (:meth:`_Autopilots.quiet`)."""


@dataclass
class SimRun:
    """The result of one simulated mission."""

    mission: Mission
    """The mission as flown (after overrides)."""
    method: str
    seed: int
    record: Any
    """commander.metrics.RunRecord of the run (true states)."""
    metrics: dict
    """compute_metrics(record)."""
    t: np.ndarray
    """Tick times [s], (T,)."""
    v_cmd: np.ndarray
    """Velocity setpoints sent [m/s, NED], (T, N, 3)."""
    v_formation: np.ndarray
    """Solver output (game methods) or APF velocity [m/s], (T, N, 3); NaN if inactive."""
    v_obs: np.ndarray
    """Avoidance velocity [m/s], (T, N, 3); NaN if inactive."""
    meas_pos: np.ndarray
    """Positions the controller saw (delayed, noisy, biased) [m, NED], (T, N, 3)."""
    solver: dict[str, np.ndarray]
    """Per tick (T,): fun, nit, nfev, nash_gap, solver_ms, warm_started (1 if the solve was
    seeded with the previous tick's solution), interventions (vehicles the safety filter
    changed), qp_solved (1 if the cbf filter solved its programme), infeasible (constraints
    the cbf filter could not meet: its guarantee was void that tick), lost (setpoints lost
    on the link)."""
    events: list[tuple[float, str]] = field(default_factory=list)
    """(time [s], description) of formation changes, dropouts and the end of the mission."""
    estimate_bias: np.ndarray | None = None
    """Horizontal estimate bias of the samples the controller saw [m, north/east],
    (T, N, 2): ``meas_pos`` = truth at the sample's instant + this + white noise; None
    without ``simulation.estimate_error``."""

    @property
    def completed(self) -> bool:
        return bool(self.record.completed)

    @property
    def mission_time(self) -> float:
        """Simulated mission time [s]."""
        return float(self.t[-1]) if len(self.t) else 0.0


def _resolve_method(mission: Mission, solver: str | None) -> str:
    method = mission.solver.name if solver is None else solver
    names = available_solvers()
    if method not in names:
        raise MissionError(
            [f"solver: unknown solver (choose from {', '.join(names)}) (got {method!r})"],
            mission.name,
        )
    return method


def simulate(
    mission: Mission | str,
    seed: int | None = None,
    solver: str | None = None,
    *,
    solver_options: dict[str, Any] | None = None,
    **overrides: Any,
) -> SimRun:
    """Fly ``mission`` in lockstep on the emulator physics and return the run.

    ``seed`` defaults to ``mission.simulation.seed``; ``solver`` names a registry method
    in place of the mission's; ``solver_options`` are extra keyword arguments of
    ``solve`` for this run (e.g. ``{"rounds": 2}``); ``overrides`` replace mission fields
    first (see :meth:`Mission.with_overrides`, e.g. ``iterations=10, time_limit=5.0``).
    The run stops at arrival, judged by the same rule as ``swarm run``
    (:mod:`commander.arrival`, on the positions the controller sees), or at the time limit
    (not completed). Vehicles that dropped out descend in place and stay in the control
    law as obstacles until they are on the ground; so do vehicles whose link was cut or
    whose land detector fired in the air (see the module docstring).
    """
    from commander.arrival import ArrivalJudge
    from commander.failsafe import dropped_obstacles
    from commander.metrics import RunRecord, compute_metrics
    from commander.obstacles import norm
    from commander.tick import FormationControl, StationLag

    if isinstance(mission, str):
        mission = load_mission(mission)
    if overrides:
        mission = mission.with_overrides(**overrides)
    method = _resolve_method(mission, solver)
    seed = mission.simulation.seed if seed is None else int(seed)
    sim = mission.simulation
    n = mission.n

    # A child's stream does not depend on how many were spawned: each one added at the end
    # leaves the others' draws as they were.
    streams = np.random.SeedSequence(seed).spawn(6)
    rng_phys, rng_meas, rng_link, rng_solver = (np.random.default_rng(s) for s in streams[:4])
    rng_lag = np.random.default_rng(streams[4])
    rng_estimate = np.random.default_rng(streams[5])

    pp = mission.physics_params()
    obstacles = mission.obstacle_set()
    leader = mission.leader_path()
    control = FormationControl(mission, method, rng_solver)
    schedule = control.structure.schedule
    control.options.update(solver_options or {})

    dt = mission.dt
    delay = sim.delay
    radius = mission.vehicles.radius
    time_limit = mission.time_limit
    n_ticks = int(math.floor(time_limit / dt + _EPS_T)) + 1

    # Hover at the first waypoint's altitude over the initial layout (take-off done).
    ground = mission.initial_positions()  # (N, 3)
    hover = ground.copy()
    hover[:, 2] = leader.waypoints[0, 2]
    state = replace(physics.initial_state(hover), ground_z=ground[:, 2].copy())
    pose0 = leader.pose(0.0)
    state = replace(state, yaw=np.full(n, float(pose0.heading)))

    # The horizontal estimate bias (None: off, nothing drawn), stepped with the physics.
    error_sigma = np.full(n, float(sim.estimate_error))  # (N,) [m]
    error_tau = np.full(n, float(sim.estimate_error_tau))  # (N,) [s]
    bias: np.ndarray | None = None  # (N, 2) [m, north/east]
    accuracy: np.ndarray | None = None  # (N,) [m], what each vehicle reports
    if sim.estimate_error > 0.0:
        bias = estimator.initial_position_error(error_sigma, rng_estimate)
        accuracy = estimator.reported_accuracy(sim.pos_noise, error_sigma)[0]
    first_bias = bias
    bias_snapshots: dict[int, np.ndarray] = {}
    rec_bias: list[np.ndarray] = []

    lag_lo, lag_hi = sim.station_lag_range
    lag_seen = StationLag()
    last_send = -math.inf
    # Link state: the setpoint each vehicle flies, commands in flight, delayed snapshots.
    setpoint = np.zeros((n, 3))  # (N, 3)
    in_flight: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (arrival, v, received)
    snapshots: dict[int, physics.State] = {}
    first_state = state
    meas_frac = (-delay) % dt  # offset inside a tick where a future measurement is sampled
    if meas_frac > dt - _EPS_T:
        meas_frac = 0.0

    drop_time = np.full(n, np.inf)
    for d in sim.dropouts:
        drop_time[d.vehicle] = min(drop_time[d.vehicle], d.time)
    false_landing = np.full(n, np.inf)
    for f in sim.false_landings:
        false_landing[f.vehicle] = min(false_landing[f.vehicle], f.time)
    cuts_of = _LinkCuts(sim.link_cuts, n)
    any_false_landing = bool(np.isfinite(false_landing).any())
    vehicles = _Autopilots(n, ground[:, 2], false_landing)
    everyone = np.ones(n, dtype=bool)  # read-only below: every vehicle's sample got through
    everyone.flags.writeable = False
    fresh_age = np.full(n, delay)  # (N,) [s] the age of every sample that got through
    fresh_age.flags.writeable = False
    stale_timeout = mission.safety.stale_timeout
    # What the ground station holds of each vehicle: its last sample, taken at sample_t.
    held_p, held_v = np.zeros((n, 3)), np.zeros((n, 3))
    held_bias = np.zeros((n, 2))  # the bias in held_p
    held_down = np.zeros(n, dtype=bool)  # that sample shows it on the ground
    sample_t = np.full(n, -np.inf)
    left = np.zeros(n, dtype=bool)  # out of the formation for good (stale data, landed)
    was_active = np.ones(n, dtype=bool)

    rec_t, rec_pos, rec_slots, rec_active = [], [], [], []
    rec_cmd, rec_vf, rec_vo, rec_meas = [], [], [], []
    stats: dict[str, list[float]] = {
        k: []
        for k in ("fun", "nit", "nfev", "nash_gap", "solver_ms", "warm_started", "interventions",
                  "qp_solved", "infeasible", "lost")
    }
    (st_fun, st_nit, st_nfev, st_gap, st_ms, st_warm, st_interventions, st_qp, st_infeasible,
     st_lost) = stats.values()

    # A steady tick (module doc of _STEADY): every sample got through, no vehicle has left
    # or been dropped, and no false landing is due. Then nothing is stale (every sample is
    # ``delay`` old), every vehicle is active, none is newly out, none is an obstacle.
    steady_ok = (_STEADY and not any_false_landing
                 and not bool((fresh_age > stale_timeout + _EPS_T).any()))
    first_drop = float(drop_time.min()) if n else math.inf
    all_in = True  # no vehicle has left and the last tick's were all active
    no_cuts = cuts_of.vehicle.size == 0
    # With no station lag every setpoint leaves at its tick time, each lag seen is 0 and
    # so is their median: the uplink is the link delay on every tick.
    no_lag = lag_hi <= lag_lo and lag_lo == 0.0
    held_seen: physics.State | None = None  # the sample held_down is (lazily) made from
    offboard = vehicles.offboard_command()  # the command of a tick without failsafes
    snap_at = meas_frac if delay > _EPS_T else math.nan  # the sample instant in a tick
    events: list[tuple[float, str]] = []
    judge = ArrivalJudge(n, dt, mission.arrival_rule(), leader.arrival_time)
    dropped_params = mission.dropped_obstacle_params()
    completed = False
    end_time: float | None = None
    stage: int | None = None
    solved_before = False

    for k in range(n_ticks):
        t = k * dt
        # -- what the ground station sees --------------------------------------------------
        if delay <= _EPS_T:
            seen, seen_bias = state, bias
        else:
            early = t - delay < _EPS_T
            seen = snapshots.pop(k, first_state if early else state)
            seen_bias = bias_snapshots.pop(k, first_bias if early else bias)
        meas_p, meas_v = physics.measure(seen, pp, rng_meas)  # (N, 3) each
        if seen_bias is not None:
            meas_p[:, :2] += seen_bias
        # A sample taken while a vehicle's link is down never arrives: keep the last one.
        fresh = everyone if no_cuts else cuts_of.up(t - delay, everyone)  # (N,)
        if fresh is everyone:  # every sample got through (the same values, fewer passes)
            held_p = meas_p
            if seen_bias is not None:
                held_bias = seen_bias.copy()
                rec_bias.append(held_bias)
            held_v = meas_v
            held_down, held_seen = None, seen  # seen.on_ground, made when needed
            sample_t = np.full(n, t - delay)
            age = fresh_age  # (N,) [s] of the data at t
        else:
            held_p = np.where(fresh[:, None], meas_p, held_p)
            if seen_bias is not None:
                held_bias = np.where(fresh[:, None], seen_bias, held_bias)
                rec_bias.append(held_bias)
            held_v = np.where(fresh[:, None], meas_v, held_v)
            if held_down is None:
                held_down = held_seen.on_ground
            held_down = np.where(fresh, seen.on_ground, held_down)
            sample_t = np.where(fresh, t - delay, sample_t)
            age = np.where(fresh, delay, t - sample_t)  # (N,) [s] of the data at t
        meas_p, meas_v = held_p, held_v

        if steady_ok and all_in and fresh is everyone and t < first_drop:
            # Nothing is stale, has landed or leaves: every vehicle is active.
            active = np.ones(n, dtype=bool)
            newly_any = False
        else:
            stale = ~left & (age > stale_timeout + _EPS_T)
            if any_false_landing:
                landed = ~left & (sample_t >= false_landing - _EPS_T)
                stale_or_landed = stale | landed
            else:
                landed = stale_or_landed = stale
            if stale_or_landed.any():
                events.extend((t, f"vehicle {i + 1}: no data for {age[i]:.2f} s, out of the "
                                  "formation") for i in np.flatnonzero(stale))
                if any_false_landing:
                    events.extend((t, f"vehicle {i + 1} reports landed in the air, out of the "
                                      "formation") for i in np.flatnonzero(landed & ~stale))
                left |= stale_or_landed
            active = (t < drop_time) & ~left  # (N,)
            newly = was_active & ~active
            told = newly & (t >= drop_time)  # dropped by the ground station: land in place
            if np.any(told):
                vehicles.land(told, meas_p)
            was_active = active

            newly_any = bool(np.any(newly))
            all_in = not left.any() and bool(active.all())
        # -- the control tick, the same law the ground station flies -------------------------
        # The tick seeds the solver with the last solution unless the formation or the set
        # of vehicles changed (then the old profile belongs to another game).
        warm_started = int(
            mission.solver.warm_start and solved_before and not newly_any
            and int(schedule.index_at(t)) == stage
        )
        # Vehicles that left are still in the air until they touch down: obstacles.
        others = None
        if not all_in:  # else every vehicle is active: none is an obstacle
            if held_down is None:
                held_down = held_seen.on_ground
            flying = ~active & ~held_down
            if flying.any():
                others = dropped_obstacles(meas_p[flying], meas_v[flying], age[flying],
                                           dropped_params)
        # The sample is ``age`` old and the setpoint acts ``delay`` after it is sent.
        out = control.step(t, meas_p, active, others, velocities=meas_v,
                           age=age, uplink=np.full(n, delay + (0.0 if no_lag else
                                                               lag_seen.estimate())),
                           accuracy=accuracy)
        if out.events:
            events.extend((t, e) for e in out.events)
        stage = control.structure.stage
        v_cmd, vf, vo = out.v_cmd, out.v_formation, out.v_obs
        any_active = bool(active.any())
        gap = out.nash_gap
        fun, nit, nfev, ms = out.fun, out.nit, out.nfev, out.solver_ms
        warm_started = warm_started if any_active else 0
        solved_before = any_active

        # (N,) bool; nothing else draws from rng_link, and no draw is below a loss of 0.
        received = rng_link.random(n) >= sim.packet_loss if sim.packet_loss > 0.0 else everyone
        lag = lag_lo if lag_hi <= lag_lo else float(rng_lag.uniform(lag_lo, lag_hi))
        send = max(t + lag, last_send)  # one tick's setpoints leave after the previous ones
        last_send = send
        if not no_lag:
            lag_seen.add(send - t)
        # Sent only to the formation; nothing crosses a link that is down.
        if all_in and no_cuts:  # every vehicle active, every link up: received's values
            delivered = received
        else:
            delivered = received & active & cuts_of.up(send, everyone)
        in_flight.append((send + delay, v_cmd.copy(), delivered))

        # -- record the tick (true state at t) ----------------------------------------------
        slots_now = control.slots(t)  # (N, 3) P_i(t)
        rec_t.append(t)
        rec_pos.append(state.pos.copy())
        rec_slots.append(slots_now if all_in or active.all()
                         else np.where(active[:, None], slots_now, np.nan))
        rec_active.append(active if all_in else active.copy())  # a steady tick's is new
        rec_cmd.append(v_cmd)
        rec_vf.append(vf)
        rec_vo.append(vo)
        rec_meas.append(meas_p)
        report = control.controller.last_report  # the cbf filter's (None: projection)
        st_fun.append(fun)
        st_nit.append(nit)
        st_nfev.append(nfev)
        st_gap.append(gap)
        st_ms.append(ms)
        st_warm.append(warm_started)
        st_interventions.append(out.interventions)
        st_qp.append(int(report is not None and report.qp_solved))
        st_infeasible.append(0 if report is None else int(report.infeasible))
        st_lost.append(0 if received is everyone else int((~received).sum()))

        # -- end of mission ----------------------------------------------------------------
        err_seen = norm(meas_p - slots_now)  # np.linalg.norm(..., axis=-1)'s bits
        if judge.update(t, err_seen, active):
            completed, end_time = True, judge.end_time
            events.append((end_time, "all vehicles on their final slots"))
            break
        if k == n_ticks - 1:
            break

        # -- physics over [t, t + dt], piecewise at setpoint arrivals and sample instants --
        if _STEADY and vehicles.quiet(t + dt + _EPS_T):
            # Every vehicle flies its setpoint through the tick and no failsafe is due:
            # the loop below without the autopilots' no-ops, its pieces in one call.
            cuts = {t + dt}
            lo, hi = t - _EPS_T, t + dt - _EPS_T
            for a, _, _ in in_flight:
                if lo <= a < hi:
                    cuts.add(a)
            sample = t + snap_at  # NaN without a delay
            if sample == sample:
                cuts.add(sample)
            now = t
            sps: list[np.ndarray] = []
            durations: list[float] = []
            snap, snap_k = -1, 0
            for cut in sorted(cuts):
                while in_flight and in_flight[0][0] <= now + _EPS_T:
                    at, v_new, got = in_flight.popleft()
                    setpoint = (v_new if got is everyone or got.all()
                                else np.where(got[:, None], v_new, setpoint))
                    vehicles.received(got, at)
                if abs(now - sample) < _EPS_T:  # (a later one replaces it, as below)
                    snap, snap_k = len(durations), int(round((now + delay) / dt))
                    bias_snapshots[snap_k] = bias
                if cut - now > _EPS_T:
                    sps.append(setpoint)
                    durations.append(cut - now)
                    if bias is not None:
                        bias = estimator.advance_position_error(bias, cut - now, error_sigma,
                                                                error_tau, rng_estimate)
                now = cut
            state, before = physics.step_pieces(state, offboard, sps, durations, pp, rng_phys,
                                                snap)
            if before is not None:
                snapshots[snap_k] = before
            continue
        heading = leader.heading_at(t)
        cuts = sorted(
            {t + dt}
            | {a for a, _, _ in in_flight if t - _EPS_T <= a < t + dt - _EPS_T}
            | ({t + meas_frac} if delay > _EPS_T else set())
            | vehicles.switch_times(t, t + dt)
        )
        now = t
        for cut in cuts:
            while in_flight and in_flight[0][0] <= now + _EPS_T:
                at, v_new, got = in_flight.popleft()
                # Delivered to all: v_new's values (a copy owned here), as np.where gives.
                setpoint = v_new if got.all() else np.where(got[:, None], v_new, setpoint)
                vehicles.received(got, at)
            events.extend(vehicles.advance(now, state.pos, bias))
            if delay > _EPS_T and abs(now - (t + meas_frac)) < _EPS_T:
                snapshots[int(round((now + delay) / dt))] = state
                bias_snapshots[int(round((now + delay) / dt))] = bias
            if cut - now > _EPS_T:
                cmd = vehicles.command(setpoint, heading, bias)
                # Nothing here reads the heading: the physics leaves the yaw alone.
                state = physics.step(state, cmd, cut - now, pp, rng_phys, yaw=False)
                if bias is not None:
                    bias = estimator.advance_position_error(bias, cut - now, error_sigma,
                                                            error_tau, rng_estimate)
            now = cut

    record = RunRecord(
        t=np.array(rec_t),
        pos=np.stack(rec_pos),
        slots=np.stack(rec_slots),
        active=np.stack(rec_active),
        obstacles=obstacles,
        radius=radius,
        spacing=mission.spacing,
        influence_distance=mission.avoidance.d_safe,
        nash_gap=np.array(stats["nash_gap"], dtype=float),
        solver_ms=np.array(stats["solver_ms"], dtype=float),
        safety_interventions=int(control.controller.interventions),
        completed=completed,
        end_time=end_time,
        eps_rec=mission.metrics.eps_rec,
        rec_hold=mission.metrics.rec_hold,
    )
    if not completed:
        events.append((rec_t[-1], "time limit reached"))
    return SimRun(
        mission=mission,
        method=method,
        seed=seed,
        record=record,
        metrics=compute_metrics(record),
        t=record.t,
        v_cmd=np.stack(rec_cmd),
        v_formation=np.stack(rec_vf),
        v_obs=np.stack(rec_vo),
        meas_pos=np.stack(rec_meas),
        solver={k: np.array(v, dtype=float) for k, v in stats.items()},
        events=events,
        estimate_bias=np.stack(rec_bias) if rec_bias else None,
    )


def simulate_batch(
    mission: Mission | str,
    seeds: Any,
    solver: str | None = None,
    *,
    workers: int = 1,
    solver_options: dict[str, Any] | None = None,
    **overrides: Any,
) -> list[SimRun]:
    """Fly ``mission`` once per seed of ``seeds`` and return the runs in that order.

    The mission is loaded, overridden and checked once (``solver``, ``solver_options``
    and ``overrides`` as in :func:`simulate`), then each seed is flown as
    ``simulate(mission, seed, ...)`` would fly it: run ``k`` is bit for bit that of
    :func:`simulate` with ``seeds[k]``, whatever ``workers`` is. ``workers`` > 1 flies
    the seeds in that many processes (each parses the mission once and flies the seeds
    handed to it; a process's first run also loads the compiled kernels).
    """
    if isinstance(mission, str):
        mission = load_mission(mission)
    if overrides:
        mission = mission.with_overrides(**overrides)
    _resolve_method(mission, solver)  # a bad name fails before anything flies
    seeds = [int(s) for s in seeds]
    workers = max(1, min(int(workers), len(seeds)))
    if workers == 1:
        return [simulate(mission, seed, solver, solver_options=solver_options)
                for seed in seeds]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # The mission crosses to the workers as plain data (its classes are built at run
    # time and do not pickle) and each run comes back without it.
    with ProcessPoolExecutor(max_workers=workers,
                             mp_context=multiprocessing.get_context("spawn"),
                             initializer=_batch_init,
                             initargs=(mission.to_dict(), mission.name)) as pool:
        runs = list(pool.map(_batch_run, [(seed, solver, solver_options) for seed in seeds]))
    return [replace(run, mission=mission) for run in runs]


_BATCH: dict[str, Mission] = {}


def _batch_init(data: dict, name: str) -> None:
    _BATCH["mission"] = parse_mission(data, source=f"{name} (batch)")


def _batch_run(job: tuple[int, str | None, dict[str, Any] | None]) -> SimRun:
    seed, solver, solver_options = job
    run = simulate(_BATCH["mission"], seed, solver, solver_options=solver_options)
    return replace(run, mission=None)


OFFBOARD, HOLD, LAND, OFF = 0, 1, 2, 3
"""What each vehicle's autopilot does (:class:`_Autopilots`): fly the offboard setpoint,
hold its position, land in place, or nothing (disarmed: motors off)."""


def _px4_default(name: str) -> float:
    from sitl.autopilot import PARAMS

    return float(PARAMS[name].default)


def _estimate(pos: np.ndarray, bias: np.ndarray | None) -> np.ndarray:
    """Where each vehicle believes it is, (N, 3) [m, NED], from its true ``pos`` and
    horizontal estimate ``bias`` (N, 2) (None: the truth itself)."""
    if bias is None:
        return pos
    est = pos.copy()
    est[:, :2] += bias
    return est


class _LinkCuts:
    """``simulation.link_cuts`` as arrays: which vehicles' links are down at a time."""

    def __init__(self, cuts: Any, n: int):
        self.n = n
        self.vehicle = np.array([c.vehicle for c in cuts], dtype=int)  # (C,)
        self.start = np.array([c.start for c in cuts], dtype=float)
        self.end = np.array([c.end for c in cuts], dtype=float)

    def up(self, t: float, everyone: np.ndarray) -> np.ndarray:
        """(N,) bool: the vehicle's link is up at time ``t``; ``everyone`` itself (all
        True, not to be written) when every link is."""
        if self.vehicle.size == 0:
            return everyone
        down = self.down(t)
        return everyone if not down.any() else ~down

    def down(self, t: float) -> np.ndarray:
        """(N,) bool: the vehicle's link is down at time ``t``."""
        out = np.zeros(self.n, dtype=bool)
        if self.vehicle.size:
            hit = (self.start <= t + _EPS_T) & (t + _EPS_T < self.end)
            out[self.vehicle[hit]] = True
        return out


class _Autopilots:
    """PX4's side of the fleet, vectorised: the mode of each vehicle and the failsafes that
    change it (offboard loss -> hold -> land; a false landing -> disarm). Position
    setpoints are held in each vehicle's estimate, as PX4 flies them."""

    def __init__(self, n: int, ground_z: np.ndarray, false_landing: np.ndarray):
        self.n = n
        self.ground_z = ground_z
        self.mode = np.full(n, OFFBOARD)
        self.hold = np.full((n, 3), np.nan)  # pos_sp in HOLD
        self.landing = np.zeros((n, 3))  # pos_sp in LAND (on the ground below)
        self.last_sp = np.zeros(n)  # arrival of the last setpoint [s]
        self.failsafe_since = np.full(n, np.inf)
        self.disarm_at = false_landing + _px4_default("COM_DISARM_LAND")
        self._disarm_min = float(self.disarm_at.min()) if n else math.inf
        self._offboard = True  # every vehicle is in OFFBOARD (mode all 0)
        self.of_loss_t = _px4_default("COM_OF_LOSS_T")
        self.fail_act_t = _px4_default("COM_FAIL_ACT_T")
        # What stays the same until a mode changes or a setpoint arrives: the deadlines
        # and their earliest, and the last command built (with what it was built from).
        self._dl: np.ndarray | None = None
        self._dl_min = -math.inf
        self._cmd: tuple[Any, ...] | None = None
        self._yaw_sp: tuple[float, np.ndarray] = (math.nan, np.zeros(0))
        self._nan3 = np.full((n, 3), np.nan)
        self._zeros = np.zeros(n)
        self._on = np.ones(n, dtype=bool)
        for a in (self._nan3, self._zeros, self._on):
            a.flags.writeable = False

    def _changed(self) -> None:
        self._dl = None
        self._cmd = None

    def received(self, got: np.ndarray, at: float) -> None:
        self.last_sp = np.where(got, at, self.last_sp)
        self._dl = None

    def land(self, which: np.ndarray, where: np.ndarray) -> None:
        """Told to land in place (NAV_LAND at ``where``'s north, east)."""
        which = which & (self.mode != OFF)
        self._changed()
        self.mode[which] = LAND
        self.landing[which] = where[which]
        self.landing[which, 2] = self.ground_z[which]
        self._offboard = not self.mode.any()

    def _deadlines(self) -> np.ndarray:
        """(N,) the next instant each vehicle's mode changes by itself (inf: never)."""
        if self._dl is None:
            timeout = np.where(self.mode == OFFBOARD, self.last_sp + self.of_loss_t, np.inf)
            act = np.where(self.mode == HOLD, self.failsafe_since + self.fail_act_t, np.inf)
            disarm = np.where(self.mode != OFF, self.disarm_at, np.inf)
            self._dl = np.minimum(np.minimum(timeout, act), disarm)
            self._dl_min = float(self._dl.min())  # never NaN
        return self._dl

    def _earliest(self) -> float:
        """The earliest of :meth:`_deadlines`."""
        self._deadlines()
        return self._dl_min

    def quiet(self, t1: float) -> bool:
        """True when every vehicle is in offboard and none changes mode by itself before
        ``t1`` (its earliest deadline is later): until then :meth:`advance` changes
        nothing, :meth:`switch_times` is empty and :meth:`command` is the setpoint as it
        is, whatever setpoints arrive meanwhile (an arrival only moves a timeout on).
        Computed without the deadlines array: in offboard they are the offboard-loss
        timeouts and the disarm times, and the earliest of ``last_sp + of_loss_t`` is the
        earliest ``last_sp`` plus ``of_loss_t`` (a rounded sum is monotonic)."""
        if not self._offboard:
            return False
        if self._dl is not None:
            return self._dl_min > t1
        return min(float(self.last_sp.min()) + self.of_loss_t, self._disarm_min) > t1

    def offboard_command(self) -> physics.Command:
        """:meth:`command` with every vehicle in offboard, ``vel_sp`` left to the caller
        (``physics.step_pieces`` sets it per piece); the heading is not set (the
        simulation's physics leaves the yaw alone)."""
        return physics.Command(vel_sp=self._nan3, pos_sp=self._nan3,
                               yaw_sp=np.full(self.n, np.nan), yaw_rate_sp=self._zeros,
                               motors_on=self._on)

    def switch_times(self, t0: float, t1: float) -> set[float]:
        """The instants in (t0, t1) at which a mode may change (physics is cut there)."""
        if self._earliest() >= t1 - _EPS_T:
            return set()
        d = self._deadlines()
        return {float(x) for x in d[(d > t0 + _EPS_T) & (d < t1 - _EPS_T)]}

    def advance(self, now: float, pos: np.ndarray, bias: np.ndarray | None = None
                ) -> list[tuple[float, str]]:
        """Apply the failsafes due at ``now``; ``pos`` (N, 3) the true positions, ``bias``
        (N, 2) each estimate's horizontal bias (None: none): a hold or landing position is
        set where the vehicle believes it is."""
        events: list[tuple[float, str]] = []
        if self._earliest() > now + _EPS_T:
            return events
        self._changed()
        pos = _estimate(pos, bias)
        off = (self.mode != OFF) & (self.disarm_at <= now + _EPS_T)
        timeout = ~off & (self.mode == OFFBOARD) & (self.last_sp + self.of_loss_t <= now + _EPS_T)
        self.mode[timeout] = HOLD
        self.hold[timeout] = pos[timeout]
        self.failsafe_since[timeout] = now
        act = ~off & (self.mode == HOLD) & (self.failsafe_since + self.fail_act_t
                                            <= now + _EPS_T)
        self.mode[act] = LAND
        self.landing[act] = pos[act]
        self.landing[act, 2] = self.ground_z[act]
        self.mode[off] = OFF
        self._offboard = not self.mode.any()
        for which, what in ((timeout, "no offboard setpoint, hold"),
                            (act, "failsafe action, land"), (off, "disarmed in the air")):
            events.extend((now, f"vehicle {i + 1}: {what}") for i in np.flatnonzero(which))
        return events

    def command(self, setpoint: np.ndarray, heading: float,
                bias: np.ndarray | None = None) -> physics.Command:
        """The vehicles' command: the setpoint in offboard, the hold or landing position in
        those modes, motors off when disarmed. ``bias`` (N, 2): each estimate's horizontal
        bias now (None: none); the physics needs the position setpoints in truth."""
        hit = self._cmd
        if hit is not None and hit[0] is setpoint and hit[1] == heading and hit[2] is bias:
            return hit[3]
        if not np.any(self.mode):  # all in offboard: the same values, fewer passes
            last = self._yaw_sp[0]  # a new heading (NaN never matches), signed zeros apart
            if last != heading or math.copysign(1.0, last) != math.copysign(1.0, heading):
                yaw_sp = np.full(self.n, heading)
                yaw_sp.flags.writeable = False
                self._yaw_sp = (heading, yaw_sp)
            cmd = physics.Command(vel_sp=setpoint, pos_sp=self._nan3, yaw_sp=self._yaw_sp[1],
                                  yaw_rate_sp=self._zeros, motors_on=self._on)
        else:
            cmd = self._command(setpoint, heading, bias)
        self._cmd = (setpoint, heading, bias, cmd)
        return cmd

    def _command(self, setpoint: np.ndarray, heading: float,
                 bias: np.ndarray | None) -> physics.Command:
        mode = self.mode[:, None]
        pos_sp = np.where(mode == HOLD, self.hold, np.where(mode == LAND, self.landing, np.nan))
        if bias is not None:
            pos_sp[:, :2] -= bias
        return physics.Command(
            vel_sp=np.where(mode == OFFBOARD, setpoint, 0.0),
            pos_sp=pos_sp,
            yaw_sp=np.full(self.n, heading),
            yaw_rate_sp=np.zeros(self.n),
            motors_on=self.mode != OFF,
        )
