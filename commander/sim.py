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

Take-off is the ground station's job (``commander.swarm``); the simulation starts with the
vehicles hovering at the first waypoint's altitude above their initial layout.

Randomness comes from one ``numpy.random.SeedSequence(seed)`` spawned into independent
streams (physics, measurement, link, solver), so a seed fixes the trajectory bit for bit.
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

from commander.mission import Mission, MissionError, available_solvers, load_mission
from sitl import physics

__all__ = ["SimRun", "load_mission", "simulate"]

_EPS_T = 1e-9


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
    """Positions the controller saw (delayed, noisy) [m, NED], (T, N, 3)."""
    solver: dict[str, np.ndarray]
    """Per tick (T,): fun, nit, nfev, nash_gap, solver_ms, warm_started (1 if the solve was
    seeded with the previous tick's solution), interventions (separation filter), lost
    (setpoints lost on the link)."""
    events: list[tuple[float, str]] = field(default_factory=list)
    """(time [s], description) of formation changes, dropouts and the end of the mission."""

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
    law as obstacles until they are on the ground.
    """
    from commander.arrival import ArrivalJudge
    from commander.failsafe import dropped_obstacles
    from commander.metrics import RunRecord, compute_metrics
    from commander.tick import FormationControl

    if isinstance(mission, str):
        mission = load_mission(mission)
    if overrides:
        mission = mission.with_overrides(**overrides)
    method = _resolve_method(mission, solver)
    seed = mission.simulation.seed if seed is None else int(seed)
    sim = mission.simulation
    n = mission.n

    streams = np.random.SeedSequence(seed).spawn(4)
    rng_phys, rng_meas, rng_link, rng_solver = (np.random.default_rng(s) for s in streams)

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
    landing = np.zeros((n, 3))  # pos_sp of dropped vehicles (land where they are)
    was_active = np.ones(n, dtype=bool)

    rec_t, rec_pos, rec_slots, rec_active = [], [], [], []
    rec_cmd, rec_vf, rec_vo, rec_meas = [], [], [], []
    stats: dict[str, list[float]] = {
        k: []
        for k in ("fun", "nit", "nfev", "nash_gap", "solver_ms", "warm_started", "interventions",
                  "lost")
    }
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
            seen = state
        else:
            seen = snapshots.pop(k, first_state if t - delay < _EPS_T else state)
        meas_p, meas_v = physics.measure(seen, pp, rng_meas)  # (N, 3) each

        active = t < drop_time  # (N,)
        newly = was_active & ~active
        if np.any(newly):
            landing[newly] = meas_p[newly]
            landing[newly, 2] = ground[newly, 2]
        was_active = active

        # -- the control tick, the same law the ground station flies -------------------------
        # The tick seeds the solver with the last solution unless the formation or the set
        # of vehicles changed (then the old profile belongs to another game).
        warm_started = int(
            mission.solver.warm_start and solved_before and not np.any(newly)
            and int(schedule.index_at(t)) == stage
        )
        # Vehicles that left are still in the air until they touch down: obstacles.
        flying = ~active & ~seen.on_ground
        others = None
        if flying.any():
            others = dropped_obstacles(meas_p[flying], meas_v[flying],
                                       np.full(int(flying.sum()), delay), dropped_params)
        # The sample is ``delay`` old and the setpoint acts ``delay`` after it is sent.
        out = control.step(t, meas_p, active, others, velocities=meas_v,
                           age=np.full(n, delay), uplink=np.full(n, delay))
        events.extend((t, e) for e in out.events)
        stage = control.structure.stage
        v_cmd, vf, vo = out.v_cmd, out.v_formation, out.v_obs
        idx = np.flatnonzero(active)
        gap = out.nash_gap
        fun, nit, nfev, ms = out.fun, out.nit, out.nfev, out.solver_ms
        warm_started = warm_started if idx.size else 0
        solved_before = bool(idx.size)

        received = rng_link.random(n) >= sim.packet_loss  # (N,) bool
        in_flight.append((t + delay, v_cmd.copy(), received))

        # -- record the tick (true state at t) ----------------------------------------------
        slots_now = control.slots(t)  # (N, 3) P_i(t)
        rec_t.append(t)
        rec_pos.append(state.pos.copy())
        rec_slots.append(np.where(active[:, None], slots_now, np.nan))
        rec_active.append(active.copy())
        rec_cmd.append(v_cmd)
        rec_vf.append(vf)
        rec_vo.append(vo)
        rec_meas.append(meas_p)
        for key, val in (
            ("fun", fun),
            ("nit", nit),
            ("nfev", nfev),
            ("nash_gap", gap),
            ("solver_ms", ms),
            ("warm_started", warm_started),
            ("interventions", out.interventions),
            ("lost", int((~received).sum())),
        ):
            stats[key].append(val)

        # -- end of mission ----------------------------------------------------------------
        err_seen = np.linalg.norm(meas_p - slots_now, axis=-1)
        if judge.update(t, err_seen, active):
            completed, end_time = True, judge.end_time
            events.append((end_time, "all vehicles on their final slots"))
            break
        if k == n_ticks - 1:
            break

        # -- physics over [t, t + dt], piecewise at setpoint arrivals and sample instants --
        heading = float(leader.pose(t).heading)
        cuts = sorted(
            {t + dt}
            | {a for a, _, _ in in_flight if t - _EPS_T <= a < t + dt - _EPS_T}
            | ({t + meas_frac} if delay > _EPS_T else set())
        )
        now = t
        for cut in cuts:
            while in_flight and in_flight[0][0] <= now + _EPS_T:
                _, v_new, got = in_flight.popleft()
                setpoint = np.where(got[:, None], v_new, setpoint)
            if delay > _EPS_T and abs(now - (t + meas_frac)) < _EPS_T:
                snapshots[int(round((now + delay) / dt))] = state
            if cut - now > _EPS_T:
                cmd = _command(setpoint, active, landing, heading)
                state = physics.step(state, cmd, cut - now, pp, rng_phys)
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
    )


def _command(
    setpoint: np.ndarray, active: np.ndarray, landing: np.ndarray, heading: float
) -> physics.Command:
    """The vehicles' command: the setpoint in flight; dropped-out vehicles land in place."""
    n = setpoint.shape[0]
    pos_sp = np.where(active[:, None], np.nan, landing)  # (N, 3)
    vel_sp = np.where(active[:, None], setpoint, 0.0)
    return physics.Command(
        vel_sp=vel_sp,
        pos_sp=pos_sp,
        yaw_sp=np.full(n, heading),
        yaw_rate_sp=np.zeros(n),
        motors_on=np.ones(n, dtype=bool),
    )
