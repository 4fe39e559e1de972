"""The control tick, shared by the in-process simulator and the MAVLink commander.

One call turns the positions the ground station sees into one velocity setpoint per
vehicle (DESIGN 3):

    leader pose and formation stage -> slots P_i(t + dt) -> FormationGame -> solve
      -> v_formation;  movf -> v_obs;  Controller.step -> v_cmd

``commander.sim`` feeds it the emulator physics in lockstep and ``commander.swarm`` the
telemetry of real (or emulated) vehicles, so both fly exactly the same law.
"""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .avoidance import movf
from .controller import Controller
from .formation import VirtualStructure
from .game import FormationGame
from .mission import Mission
from .obstacles import Cylinder, ObstacleSet
from .prediction import Predictor, accuracy_margin, nan_to_num
from .solvers import REGISTRY, solve

OVERHEAD = 0.5
"""[m] a vehicle outside the formation is kept clear of from this far above it."""


class StationLag:
    """How long the ground station itself takes from reading a tick's samples to sending
    its setpoints [s]: the median of the last ``window`` ticks (sans-IO: the caller
    measures). On a loaded machine this is tens of milliseconds, and it adds to the link's
    uplink delay: a setpoint computed from a sample acts that much later again, so the
    tick predicts that much further ahead."""

    def __init__(self, window: int = 20):
        self._recent: deque[float] = deque(maxlen=window)
        self._median: float | None = 0.0

    def add(self, seconds: float) -> None:
        self._recent.append(max(0.0, float(seconds)))
        self._median = None

    def estimate(self) -> float:
        """The median of the recent lags; 0 before the first."""
        if self._median is None:
            self._median = float(statistics.median(self._recent))
        return self._median


@dataclass
class TickOutput:
    """What one tick decided; arrays are (N, 3) over all vehicles, NaN where inactive."""

    v_cmd: np.ndarray
    v_formation: np.ndarray
    v_obs: np.ndarray
    slots_next: np.ndarray
    """Slots the game aimed at: P_i(t + dt), shifted by each vehicle's uplink delay."""
    predicted: np.ndarray | None = None
    """Positions the tick planned from (N, 3): each vehicle's filtered state predicted to
    the instant this tick's setpoint takes effect (:mod:`commander.prediction`)."""
    margin: np.ndarray | None = None
    """Per-vehicle prediction uncertainty [m] (N,) the safety filter allowed for."""
    fun: float = math.nan
    nit: float = math.nan
    nfev: float = math.nan
    nash_gap: float = math.nan
    solver_ms: float = math.nan
    interventions: int = 0
    events: list[str] = field(default_factory=list)


def solve_decoupled(game: FormationGame, method: str, rng: np.random.Generator,
                    warm: np.ndarray | None = None, **options) -> tuple[np.ndarray, int, int]:
    """The per-vehicle solution of ``game`` as the tick flies it: the closed form for the
    vehicles nothing couples to this tick (their exact best response, whatever the others
    do), the search (``solve(..., **options)``) on the game of the coupled ones, whose
    costs involve only each other. ``warm`` (n, 3) seeds the search with the coupled rows.
    -> (profile (n, 3), generations, evaluations)."""
    x = game.free_response()
    coupled = np.flatnonzero(game.coupled)
    if coupled.size == 0:
        return x, 0, 0
    res = solve(game.subgame(coupled), method, rng,
                warm_start=None if warm is None else warm[coupled], **options)
    x[coupled] = res.x
    return x, res.nit, res.nfev + 1  # + the potential of the whole profile


def uses_accuracy(mission: Mission) -> bool:
    """Whether the mission's ticks widen the margins by the reported estimator accuracy
    (``controller.estimator_accuracy``; the margins exist only with
    ``latency_compensation``)."""
    cp = mission.controller_params()
    return cp.estimator_accuracy and cp.latency_compensation


def reported_accuracy_margin(mission: Mission, accuracy: np.ndarray) -> np.ndarray:
    """What the mission's ticks add to each vehicle's safety distances [m], (N,), for the
    reported horizontal ``accuracy`` (N,) [m] (zeros where the margins ignore it)."""
    accuracy = np.asarray(accuracy, dtype=float)
    if not uses_accuracy(mission):
        return np.zeros(accuracy.shape)
    return accuracy_margin(accuracy, mission.simulation.pos_noise)


class FormationControl:
    """The formation law of one mission, with the state it carries between ticks."""

    def __init__(self, mission: Mission, method: str, rng: np.random.Generator):
        self.mission = mission
        self.method = method
        self.rng = rng
        self.n = mission.n
        self.names: list[str] | None = None
        """How the tick's events name each vehicle (None: by its number, 1..N)."""
        self.dt = mission.dt
        self.game_params = mission.game_params()
        self.avoidance = mission.avoidance_params()
        cp = mission.controller_params()
        self.controller = Controller(self.n, cp)
        sim = mission.simulation
        self.compensate = cp.latency_compensation
        self.use_accuracy = uses_accuracy(mission)
        self.pos_noise = sim.pos_noise
        self.predictor = Predictor(self.n, self.dt, cp.response_time, sim.pos_noise,
                                   sim.vel_noise, model=cp.response_model())
        self.obstacles = mission.obstacle_set()
        self.leader = mission.leader_path()
        self.structure = VirtualStructure(self.leader, mission.formation_schedule(), self.n)
        spec = REGISTRY[method]  # what the solver needs around it, from its registry entry
        options = mission.solver_options(method)
        if not spec.searches:  # a field evaluated once has no search mode
            options.pop("mode", None)
        self.options = {k: v for k, v in options.items() if v is not None}
        self.uses_game = spec.uses_game
        self.needs_avoidance = spec.needs_avoidance
        self.radius = mission.vehicles.radius
        if self.needs_avoidance:
            # The improved-APF baseline flies the avoidance field itself, treating the other
            # vehicles as spheres of this radius.
            self.options["avoidance"] = self.avoidance
            self.options["vehicle_radius"] = self.radius
        # The Nash gap is measured below, outside the solver's timing, every k-th tick.
        self.options["compute_gap"] = False
        # Per-vehicle mode: vehicles far from every other and every obstacle are solved in
        # closed form, the search runs on the game of the rest (mission solver.uncoupled).
        mode = self.options.get("mode") or spec.default_mode
        self.decouple = (spec.uses_game and spec.searches and mode == "per-vehicle"
                         and mission.solver.uncoupled == "closed_form")
        self.gap_every = mission.recording.nash_gap_every
        self.ticks = 0
        self.v_prev = np.zeros((self.n, 3))  # (N, 3) last command, the game's v_prev
        self._warm: np.ndarray | None = None
        self._was_active = np.ones(self.n, dtype=bool)
        self._stage: int | None = None

    def slots(self, t: float) -> np.ndarray:
        """Slots of every vehicle at mission time ``t``, (N, 3)."""
        return self.structure.slots(t)

    def obstacles_with(self, others: tuple[np.ndarray, np.ndarray] | None) -> ObstacleSet:
        """The mission's obstacles plus vehicles outside the formation as pillars.

        ``others``: (centres (M, 3), uncertainty radii (M,)). Each becomes a vertical
        cylinder of the vehicle radius plus its uncertainty, from ``OVERHEAD`` above it
        down to the ground: that column is where a vehicle in hold may descend (PX4 lands
        it after its failsafe delay) and where its downwash blows, and a pillar makes the
        game and the avoider go round it sideways instead of under it.
        """
        if others is None or len(others[0]) == 0:
            return self.obstacles
        pillars = [Cylinder((float(c[0]), float(c[1])), float(self.radius + r),
                            float(c[2]) - OVERHEAD, max(float(c[2]) + OVERHEAD, 0.0))
                   for c, r in zip(*others, strict=True)]
        return ObstacleSet([*self.obstacles.obstacles, *pillars])

    def step(self, t: float, positions: np.ndarray, active: np.ndarray,
             others: tuple[np.ndarray, np.ndarray] | None = None, *,
             velocities: np.ndarray | None = None, age: np.ndarray | None = None,
             uplink: np.ndarray | None = None,
             accuracy: np.ndarray | None = None) -> TickOutput:
        """One tick at mission time ``t`` from the newest measured ``positions`` (N, 3).

        ``velocities`` (N, 3): the measured velocities of the same samples (None: the
        vehicles are taken to fly the last command). ``age`` (N,) [s]: how old each sample
        is at ``t``; ``uplink`` (N,) [s]: when a setpoint sent now takes effect. None means
        0. The game, the avoider and the safety filter plan from each vehicle's filtered
        state predicted to ``t + uplink`` (:class:`commander.prediction.Predictor`).

        ``accuracy`` (N,) [m]: each autopilot's own 1-STD horizontal accuracy of the
        position it reports (ESTIMATOR_STATUS; NaN: not reported; None: none known): with
        ``controller.estimator_accuracy`` the safety distances grow by the error it implies
        beyond ``simulation.pos_noise`` (:func:`commander.prediction.estimate_offset_sigma`).

        ``others``: vehicles physically present but outside the formation (lost, held,
        released), as (predicted centres (M, 3), uncertainty radii (M,)); they are avoided
        by the game, the avoider and the safety filter.
        """
        n = self.n
        events: list[str] = []
        newly_lost = self._was_active & ~active
        any_lost = bool(np.count_nonzero(newly_lost))
        for i in np.flatnonzero(newly_lost) if any_lost else ():
            name = self.names[i] if self.names is not None else str(i + 1)
            events.append(f"vehicle {name} leaves the formation")
        if self.structure.update(t, positions, active):
            self._warm = None
            if self.structure.stage != self._stage:
                self._stage = self.structure.stage
                spec = self.structure.schedule.stages[self._stage].spec
                events.append(f"formation {self._stage}: {spec.shape}")
        if any_lost:
            self.v_prev = np.where(active[:, None], self.v_prev, 0.0)
            self._warm = None
        self._was_active = active.copy()
        idx = active.nonzero()[0]  # np.flatnonzero's
        everyone = idx.size == n  # then the np.where and the indexing below would copy

        uplink = (np.zeros(n) if uplink is None or not self.compensate
                  else np.asarray(uplink, float))
        if self.compensate:
            age = np.zeros(n) if age is None else np.asarray(age, dtype=float)
            vel = self.v_prev if velocities is None else np.asarray(velocities, dtype=float)
            # The safety filter keeps min_separation, or contact plus both margins if larger.
            min_sep = self.controller.params.min_separation
            extra = (accuracy_margin(accuracy, self.pos_noise)
                     if accuracy is not None and self.use_accuracy else None)
            p_hat, v_hat, i_hat, margin = self.predictor.plan(
                t, positions, vel, age, active, uplink, self.radius, 0.5 * min_sep, extra)
            if self.predictor.model.is_lag or velocities is None:
                i_hat = None  # no integrator, or no measured velocity to estimate it from
            elif not everyone:
                i_hat = np.where(active[:, None], i_hat, 0.0)
            if not everyone:
                p_hat = np.where(active[:, None], p_hat, positions)
        else:  # the newest sample taken as the present, flying the last command
            p_hat, v_hat, margin = np.asarray(positions, dtype=float), None, None
            i_hat = None

        slots_now = self.structure.slots(t)
        slots_next = self.structure.slots(t + self.dt)  # (N, 3)
        slot_velocity = (slots_next - slots_now) / self.dt  # (N, 3)
        slots_next = slots_next + slot_velocity * uplink[:, None]
        obstacles = self.obstacles_with(others)
        fun = nit = nfev = nash_gap = solver_ms = math.nan
        # The blend's inputs: NaN -> 0 (nan_to_num) of v_formation and v_obs, which are
        # the rows of the active vehicles, NaN elsewhere.
        vf_blend = vo_blend = None
        if idx.size:
            game = FormationGame(p_hat[idx], self.v_prev[idx], slots_next[idx],
                                 obstacles, dt=self.dt, params=self.game_params)
            warm = self._warm if (self.mission.solver.warm_start and self._warm is not None
                                  and self._warm.shape[0] == idx.size) else None
            feed = self.avoidance.feedforward
            # (n, 3); movf reads slot_velocity itself when every vehicle is active
            ff = slot_velocity[idx] if feed and (self.needs_avoidance or not everyone) else None
            extra = {"slot_velocity": ff} if self.needs_avoidance else {}
            t0 = time.perf_counter()
            if self.decouple:
                x, nit, nfev = solve_decoupled(game, self.method, self.rng, warm,
                                               **self.options)
                fun = float(game.fitness(x[None])[0])
            else:
                res = solve(game, self.method, self.rng, warm_start=warm, **self.options,
                            **extra)
                x, fun, nit, nfev = res.x, float(res.fun), res.nit, res.nfev
            solver_ms = (time.perf_counter() - t0) * 1e3
            self._warm = warm_now = np.asarray(x, dtype=float)
            if self.gap_every and self.ticks % self.gap_every == 0:
                nash_gap = float(game.nash_gap(warm_now))
            if self.uses_game:  # movf reads its arrays only: no copies for all vehicles
                v_obs = movf(p_hat if everyone else p_hat[idx],
                             slots_next if everyone else slots_next[idx], obstacles,
                             self.avoidance, vehicle_radius=self.radius,
                             slot_velocity=slot_velocity if everyone and feed else ff)
            else:
                v_obs = warm_now
            if everyone and warm_now.shape == (n, 3) and v_obs.shape == (n, 3):
                vf = warm_now.copy()
                vo = v_obs if self.uses_game else warm_now.copy()  # movf's is new
                # Finite (an overflow of the squares only costs the check below).
                if math.isfinite(np.vdot(warm_now, warm_now) + np.vdot(v_obs, v_obs)):
                    vf_blend, vo_blend = warm_now, v_obs  # read only by the controller
            else:
                vf = np.full((n, 3), np.nan)
                vo = np.full((n, 3), np.nan)
                vf[idx] = warm_now
                vo[idx] = v_obs
        else:
            vf = np.full((n, 3), np.nan)
            vo = np.full((n, 3), np.nan)
        if vf_blend is None:
            vf_blend, vo_blend = nan_to_num(vf), nan_to_num(vo)
        v_cmd = self.controller.step(p_hat, vf_blend, vo_blend, active,
                                     fixed=others, velocities=v_hat, margin=margin,
                                     obstacles=obstacles, integrator=i_hat)
        self.v_prev = v_cmd
        self.predictor.sent(t, v_cmd)
        self.ticks += 1
        return TickOutput(v_cmd=v_cmd, v_formation=vf, v_obs=vo, slots_next=slots_next,
                          predicted=p_hat, margin=margin, fun=fun, nit=nit, nfev=nfev,
                          nash_gap=nash_gap, solver_ms=solver_ms,
                          interventions=self.controller.last_interventions, events=events)
