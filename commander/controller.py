"""The total controller (DESIGN §5.5): from the solver's and the avoider's velocities to the
setpoints actually sent.

One tick, vectorised over vehicles:

1. blend  ``u = sat(alpha v_form + (1 - alpha) v_obs, v_max)`` (seed eq. 19);
2. smooth ``v_cmd = a_s u + (1 - a_s) v_cmd_prev`` (seed eq. 4), so the setpoint stream has
   bounded jumps whatever the solver returns from one tick to the next;
3. geofence: no vehicle is commanded through the fence within the prediction horizon;
4. safety filter, the last guard against solver or avoider mistakes, so every
   intervention is counted and reported. ``safety_filter="cbf"`` (the default,
   ``commander.cbf``): the smallest change of the commands that meets a control-barrier
   constraint for every close pair, obstacle, dropped vehicle and fence face at the
   look-ahead instants (dt, horizon), through the station's model of the velocity loop
   (``vehicle_model``: a first-order lag, or PX4's PID with drag and each vehicle's
   estimated integrator; ``commander.response``), under velocity limits; one OSQP
   programme, solved only on ticks where some constraint fails at the nominal command.
   ``"projection"`` (the older filter, :func:`separation_filter`): any pair predicted
   closer than ``min_separation`` after the horizon and still closing has its closing
   speed along the line of centres cut, half by each vehicle, to what brings it exactly
   to ``min_separation``.

Inactive vehicles (out of the game) get a zero command and are forgotten by the smoothing.
Those still in the air (lost, held, released) are passed in as ``fixed`` points with an
uncertainty radius: the filter keeps every active vehicle ``min_separation`` plus that
radius away from them, taking the whole cut itself (the other one does not take part).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from commander import avoid_kernels, cbf
from commander.avoidance import sat
from commander.cbf import CbfReport, cbf_filter
from commander.dialect.px4 import VELOCITY_PID
from commander.obstacles import ObstacleSet, as_obstacle_set
from commander.params import check, param
from commander.response import ResponseModel, lag, px4

_TINY = 1e-12

Geofence = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class ControllerParams:
    """Blend, smoothing and safety limits of the total controller; the mission's
    ``controller`` section is built from these fields (``min_separation`` and ``geofence``
    from its ``safety`` section)."""

    alpha: float = param(0.7, ge=0, le=1, doc=(
        "Weight of the formation (game) velocity against the avoidance velocity: "
        "u = alpha v_formation + (1 - alpha) v_obs."))
    smoothing: float = param(0.5, gt=0, le=1, doc=(
        "a_s of seed eq. 4, v_cmd = a_s u + (1 - a_s) v_cmd_prev: 1 = no smoothing, "
        "small = heavy low-pass."))
    v_max: float = param(1.0, unit="m/s", gt=0, doc=(
        "Speed limit of the blended command (and of the game's strategies)."))
    dt: float = param(0.05, unit="s", gt=0, doc="Control period.")
    min_separation: float = param(0.5, unit="m", ge=0, doc=(
        "Centre-to-centre distance the safety filter keeps between vehicles (contact of two "
        "0.15 m vehicles is at 0.3 m); 0 switches the filter off."))
    geofence: Geofence | None = param(None, unit="m, NED", doc=(  # noqa: RUF009 (a field)
        "Box (lo, hi) the vehicles must stay in; None = no fence."))
    horizon: float | None = param(0.3, unit="s", gt=0, doc=(
        "Prediction horizon of the geofence and the separation filter; None = dt. The "
        "vehicles follow a command with a lag (PX4's velocity loop, ~0.25 s), so the default "
        "is one tick + that lag: with dt alone two vehicles flown head-on at 0.5 m/s touch."))
    filter_iterations: int = param(5, ge=1, doc=(
        "Passes of the projection filter (it stops early once no pair needs a fix); fixing "
        "one pair can make another one close."))
    safety_filter: Literal["cbf", "projection"] = param("cbf", doc=(
        "Last safety guard: 'cbf' = the control-barrier-function programme of commander.cbf "
        "(pairs, obstacles, dropped vehicles and the fence, through the velocity lag, under "
        "velocity limits); 'projection' = the older filter that cuts the closing speed of "
        "each close pair along its line of centres (pairs and dropped vehicles only)."))
    response_time: float = param(0.25, unit="s", ge=0, doc=(
        "Time constant tau of the vehicles' velocity loop when it is modelled as a "
        "first-order lag (vehicle_model 'lag'), by the prediction and the cbf filter (PX4 "
        "multicopters ~0.25 s); 0 = instant response."))
    vehicle_model: Literal["lag", "px4"] = param("lag", doc=(
        "How the station models the vehicles' velocity loop (commander.response), in the "
        "prediction and the cbf filter: 'lag' = a first-order lag of response_time; 'px4' "
        "= PX4's velocity PID (mc_pos_control: a_sp = P e + I - D a, I' = Ki e) with the "
        "airframe's drag it does not compensate (a = a_sp - vehicle_drag v), gains "
        "xy_vel_* / z_vel_*, and each vehicle's integrator estimated from its telemetry. "
        "PX4 follows the PID model 2.3 times closer than the lag (SITL, rms 0.05 vs "
        "0.12 m/s)."))
    xy_vel_p_acc: float = param(VELOCITY_PID["MPC_XY_VEL_P_ACC"], unit="1/s", ge=0, doc=(
        "The station's belief of PX4's MPC_XY_VEL_P_ACC (vehicle_model 'px4')."))
    xy_vel_i_acc: float = param(VELOCITY_PID["MPC_XY_VEL_I_ACC"], unit="1/s^2", gt=0, doc=(
        "The station's belief of PX4's MPC_XY_VEL_I_ACC (vehicle_model 'px4'; 0, no "
        "integrator, is not modelled)."))
    xy_vel_d_acc: float = param(VELOCITY_PID["MPC_XY_VEL_D_ACC"], ge=0, doc=(
        "The station's belief of PX4's MPC_XY_VEL_D_ACC (vehicle_model 'px4')."))
    z_vel_p_acc: float = param(VELOCITY_PID["MPC_Z_VEL_P_ACC"], unit="1/s", ge=0, doc=(
        "The station's belief of PX4's MPC_Z_VEL_P_ACC (vehicle_model 'px4')."))
    z_vel_i_acc: float = param(VELOCITY_PID["MPC_Z_VEL_I_ACC"], unit="1/s^2", gt=0, doc=(
        "The station's belief of PX4's MPC_Z_VEL_I_ACC (vehicle_model 'px4'; 0 is not "
        "modelled)."))
    z_vel_d_acc: float = param(VELOCITY_PID["MPC_Z_VEL_D_ACC"], ge=0, doc=(
        "The station's belief of PX4's MPC_Z_VEL_D_ACC (vehicle_model 'px4')."))
    vehicle_drag: float = param(0.35, unit="1/s", ge=0, doc=(
        "The station's belief of the vehicles' linear drag d (acceleration per unit of "
        "velocity), which PX4's velocity loop leaves to its integrator (vehicle_model "
        "'px4'): a small quad ~0.3-0.5 1/s, PX4's SIH simulator SIH_KDV / SIH_MASS = 1."))
    barrier_rate: float = param(5.0, unit="1/s", gt=0, doc=(
        "Decay rate gamma of the cbf filter: a clearance h may shrink to no less than "
        "exp(-gamma s) h over a look-ahead s, so the allowed closing speed is about gamma h. "
        "Along that bound the closing speed must fall at gamma times itself. With the lag "
        "the velocity loop sheds closing speed c at up to (c + 2 v_max) / tau, which keeps "
        "up whenever gamma <= 1/tau + 2 v_max / (c tau), i.e. for any c <= 2 v_max when "
        "gamma <= 2/tau (8 1/s at tau = 0.25 s). With the PX4 model the first response to "
        "a command is P / (1 + D) per second (the integrator, holding ~d c from the "
        "approach, cancels the drag's help), so the same argument gives gamma <= "
        "2 P / (1 + D): 3 1/s horizontally and 8 1/s vertically with PX4's defaults, "
        "whatever the drag; the closed loop's slowest pole, the creep of the integrator, "
        "is 0.21 1/s (xy) and 0.52 1/s (z) at vehicle_drag 0.35, 0.15 and 0.44 1/s at 1.0. "
        "5 keeps a margin below the lag's bound and only starts slowing a head-on pair at "
        "2 m/s about 0.4 m before min_separation; with the PX4 model above 3 the filter "
        "relies on its later look-ahead instants and may need slack."))
    latency_compensation: bool = param(True, doc=(
        "Plan from each vehicle's filtered state predicted to the instant the new setpoint "
        "takes effect (its data age plus its uplink delay, through the velocity lag; "
        "commander.prediction), and widen the safety filter's distances by the prediction's "
        "uncertainty. False: plan from the newest sample as if it were the present."))
    estimator_accuracy: bool = param(True, doc=(
        "Widen each vehicle's safety distances by the position error its autopilot reports "
        "beyond the mission's simulation.pos_noise (ESTIMATOR_STATUS pos_horiz_accuracy; "
        "PX4's EKF2 error is a slowly varying offset that no filtering removes): "
        "SIGMA_K x its standard deviation per axis, as the prediction's uncertainty. Needs "
        "latency_compensation. False: the margins assume pos_noise whatever the vehicle "
        "says."))
    obstacle_margin: float = param(0.05, unit="m", ge=0, doc=(
        "Extra clearance the cbf filter keeps from obstacles, on top of the vehicle's radius "
        "(taken as min_separation / 2, the share of a pair's separation each vehicle "
        "keeps) and its position uncertainty."))
    qp_max_iter: int = param(4000, ge=1, doc=(
        "OSQP iterations one programme of the cbf filter may take. Feasible programmes take "
        "~30-60; a dense crowd that needs slack can take thousands. A programme stopped "
        "by the cap is still verified: the constraints its answer breaks are counted as "
        "infeasible."))
    qp_time_budget: float | None = param(None, unit="s", gt=0, doc=(
        "Wall time the cbf filter's programmes may take in one tick (OSQP's run time "
        "limit); once spent, the last programme's answer is used, verified and counted "
        "(commander.cbf, Time budget), and the tick is counted in qp_budget_ticks. None = "
        "no budget. A budget that is hit makes the run depend on the machine's speed; "
        "e.g. a fifth of the control period leaves the tick its solver."))

    def __post_init__(self) -> None:
        fence = ""
        if self.geofence is not None:
            lo, hi = np.asarray(self.geofence[0], float), np.asarray(self.geofence[1], float)
            if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
                fence = f"geofence must be (lo, hi) with lo < hi (got {self.geofence})"
        check(self, fence)

    def response_model(self) -> ResponseModel:
        """The vehicle model of ``vehicle_model`` with these gains (commander.response)."""
        if self.vehicle_model == "lag":
            return lag(self.response_time)
        return px4(self.xy_vel_p_acc, self.xy_vel_i_acc, self.xy_vel_d_acc,
                   self.z_vel_p_acc, self.z_vel_i_acc, self.z_vel_d_acc, self.vehicle_drag)

    @property
    def lookahead(self) -> float:
        """The prediction horizon in effect [s]."""
        return self.dt if self.horizon is None else self.horizon


def geofence_clamp(
    positions: np.ndarray, v: np.ndarray, lo: np.ndarray, hi: np.ndarray, horizon: float
) -> tuple[np.ndarray, np.ndarray]:
    """Limit each velocity component so the vehicle reaches at most the fence in ``horizon``.

    positions, v (N, 3); lo, hi (3,). A vehicle at or beyond a face loses its whole outward
    component on that axis; one that would cross it within the horizon is slowed to arrive
    exactly on it. Inward components are never touched. Returns (v (N, 3), clamped (N,) bool).
    """
    up = np.maximum(0.0, (hi - positions) / horizon)  # (N, 3) largest allowed outward speed
    down = np.minimum(0.0, (lo - positions) / horizon)
    out = np.clip(v, down, up)
    return out, np.any(out != v, axis=-1)


def separation_filter(
    positions: np.ndarray,
    v: np.ndarray,
    min_separation: float,
    horizon: float,
    active: np.ndarray | None = None,
    iterations: int = 5,
    fixed: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cut the closing speed of every pair that would be closer than ``min_separation``.

    positions, v (N, 3); active (N,) bool. A pair (i, j) is corrected when its predicted
    distance |p_ij + horizon v_ij| < min_separation and it is closing along the line of
    centres n = (p_j - p_i)/|p_j - p_i|. The closing speed c = (v_i - v_j).n is cut to
    c_ok = max(0, (|p_ij| - min_separation)/horizon), each vehicle taking half. Pairs are
    found with a k-d tree over the active vehicles within min_separation plus the distance
    the pair can close in the horizon, so the cost follows the number of close pairs.
    ``fixed`` (centres (M, 3), radii (M,)): vehicles that do not take part (outside the
    formation); an active vehicle keeps ``min_separation + radius`` from each and takes
    the whole cut. Returns (v (N, 3), affected (N,) bool).
    """
    v = np.array(v, dtype=float)
    n = v.shape[0]
    affected = np.zeros(n, dtype=bool)
    idx = np.arange(n) if active is None else np.flatnonzero(active)
    if min_separation <= 0.0:
        return v, affected
    if idx.size >= 2:
        _pair_filter(positions, v, idx, min_separation, horizon, iterations, affected)
    if fixed is not None and len(fixed[0]) and idx.size:
        # Last, so that nothing undoes it: the fixed side cannot give way.
        _fixed_filter(positions, v, idx, fixed, min_separation, horizon, affected)
    return v, affected


def _pair_filter(positions: np.ndarray, v: np.ndarray, idx: np.ndarray, min_separation: float,
                 horizon: float, iterations: int, affected: np.ndarray) -> None:
    """Cut, in place, the closing speed of close pairs among the active vehicles ``idx``."""
    p = positions[idx]  # (M, 3)
    tree = cKDTree(p)
    for _ in range(iterations):
        speed = np.linalg.norm(v[idx], axis=-1).max()
        pairs = tree.query_pairs(min_separation + 2.0 * speed * horizon, output_type="ndarray")
        if pairs.size == 0:
            break
        i, j = idx[pairs[:, 0]], idx[pairs[:, 1]]  # (K,)
        rel = positions[j] - positions[i]  # (K, 3)
        dist = np.linalg.norm(rel, axis=-1)
        pred = np.linalg.norm(rel + horizon * (v[j] - v[i]), axis=-1)
        # Coincident vehicles: the line of centres is undefined; use north for determinism.
        unit = np.where(
            (dist > _TINY)[:, None], rel / np.maximum(dist, _TINY)[:, None], [1.0, 0.0, 0.0]
        )
        closing = ((v[i] - v[j]) * unit).sum(-1)  # > 0: i moves towards j faster than j away
        allowed = np.maximum(0.0, dist - min_separation) / horizon
        cut = np.where((pred < min_separation) & (closing > allowed), closing - allowed, 0.0)
        hit = cut > 0.0
        if not np.any(hit):
            break
        half = 0.5 * cut[hit, None] * unit[hit]  # (H, 3)
        np.add.at(v, i[hit], -half)
        np.add.at(v, j[hit], half)
        affected[i[hit]] = True
        affected[j[hit]] = True


def _fixed_filter(positions: np.ndarray, v: np.ndarray, idx: np.ndarray,
                  fixed: tuple[np.ndarray, np.ndarray], min_separation: float, horizon: float,
                  affected: np.ndarray) -> None:
    """Cut, in place, the closing speed of active vehicles ``idx`` towards fixed points."""
    centres = np.asarray(fixed[0], dtype=float).reshape(-1, 3)  # (M, 3)
    need = min_separation + np.asarray(fixed[1], dtype=float).reshape(-1)  # (M,)
    speed = float(np.linalg.norm(v[idx], axis=-1).max())
    # Few vehicles are ever outside the formation: query around each of them.
    near = cKDTree(positions[idx]).query_ball_point(centres, need + speed * horizon)
    counts = np.array([len(x) for x in near], dtype=int)  # (M,)
    if not counts.any():
        return
    k = np.repeat(np.arange(centres.shape[0]), counts)  # (K,) fixed point of each pair
    i = idx[np.concatenate([np.asarray(x, dtype=int) for x in near])]  # (K,) active vehicle
    rel = centres[k] - positions[i]  # (K, 3)
    dist = np.linalg.norm(rel, axis=-1)
    unit = np.where((dist > _TINY)[:, None], rel / np.maximum(dist, _TINY)[:, None],
                    [1.0, 0.0, 0.0])
    # A vehicle with several close fixed points: handle the pairs one after another.
    for _ in range(3):
        closing = (v[i] * unit).sum(-1)
        pred = np.linalg.norm(rel - horizon * v[i], axis=-1)
        allowed = np.maximum(0.0, dist - need[k]) / horizon
        cut = np.where((pred < need[k]) & (closing > allowed), closing - allowed, 0.0)
        if not np.any(cut > 0.0):
            break
        np.add.at(v, i, -cut[:, None] * unit)
        affected[i[cut > 0.0]] = True


class Controller:
    """Stateful total controller for a fixed set of N vehicles (state: the last command)."""

    def __init__(self, n: int, params: ControllerParams = ControllerParams()):
        self.params = params
        self.interventions = 0
        """Vehicles affected by the separation filter, summed over all steps."""
        self.last_interventions = 0
        """Vehicles affected by the separation filter in the last step."""
        self.geofence_clamps = 0
        """Vehicles whose command the geofence limited, summed over all steps."""
        self.last_geofence_clamps = 0
        self.last_report: CbfReport | None = None
        """What the cbf filter did in the last step (None with the projection filter or
        the filter off)."""
        self.infeasible_ticks = 0
        """Steps in which the cbf filter could not meet some constraint (slack needed: its
        guarantee was void for that step), summed over all steps."""
        self.qp_solves = 0
        """Steps in which the cbf filter solved a programme (the fast path did not apply)."""
        self.qp_budget_ticks = 0
        """Steps in which the cbf filter's time budget (``qp_time_budget``) stopped it."""
        self.model = params.response_model()
        """The vehicle model the cbf filter uses (``ControllerParams.vehicle_model``)."""
        self._fence = (np.zeros((0, 3)) if params.geofence is None else
                       np.array([np.asarray(params.geofence[0], dtype=float),
                                 np.asarray(params.geofence[1], dtype=float)]))
        """The fence as (lo, hi) rows, (2, 3), or (0, 3) without one."""
        self._fast = (params.safety_filter == "cbf" and params.min_separation > 0.0
                      and self.model.is_lag)
        """The cbf filter's fast path can be tried with the blend (:meth:`_step_fast`)."""
        self._coef: cbf._Model | None = None  # the filter's look-ahead coefficients
        self.reset(n)

    def reset(self, n: int) -> None:
        """Start over for ``n`` vehicles (the vehicle set changed): no previous command.

        The counters are kept; they describe the whole run.
        """
        self.n = int(n)
        self.v_prev = np.zeros((self.n, 3))

    def step(
        self,
        positions: np.ndarray,
        v_formation: np.ndarray,
        v_obs: np.ndarray,
        active: np.ndarray | None = None,
        fixed: tuple[np.ndarray, np.ndarray] | None = None,
        *,
        velocities: np.ndarray | None = None,
        margin: np.ndarray | None = None,
        obstacles: ObstacleSet | None = None,
        integrator: np.ndarray | None = None,
    ) -> np.ndarray:
        """One control tick: positions, v_formation, v_obs (N, 3); active (N,) bool;
        ``fixed``: vehicles outside the formation (centres (M, 3), uncertainty radii (M,)).

        ``positions`` (N, 3) [m] and ``velocities`` (N, 3) [m/s] are the predicted state at
        the instant the new setpoint takes effect; velocities None = every vehicle already
        flies its previous command. ``margin`` (N,) [m] bounds each vehicle's predicted
        position error (None: zeros); ``obstacles`` the static obstacles (None: none);
        ``integrator`` (N, 3) [m/s^2] each vehicle's estimated velocity-loop integrator at
        that instant (vehicle_model 'px4'; None: zeros). The last four are used by the cbf
        filter only; the projection filter ignores them.

        Returns the velocity setpoints v_cmd (N, 3) [m/s, NED]; zero for inactive vehicles.
        """
        if self._fast and avoid_kernels.ACCEL and (fixed is None or len(fixed[0]) == 0):
            v = self._step_fast(positions, v_formation, v_obs, active, velocities, margin,
                                obstacles)
            if v is not None:
                return v
        prm = self.params
        p = np.asarray(positions, dtype=float).reshape(self.n, 3)
        vf = np.asarray(v_formation, dtype=float).reshape(self.n, 3)
        vo = np.asarray(v_obs, dtype=float).reshape(self.n, 3)
        on = np.ones(self.n, dtype=bool) if active is None else np.asarray(active, dtype=bool)

        if avoid_kernels.ACCEL:  # the same operations, compiled
            v = np.empty((self.n, 3))
            clamped = np.empty(self.n, dtype=bool)
            avoid_kernels.blend_kernel(
                np.ascontiguousarray(p), np.ascontiguousarray(vf), np.ascontiguousarray(vo),
                np.ascontiguousarray(self.v_prev, dtype=float), np.ascontiguousarray(on),
                prm.alpha, 1.0 - prm.alpha, prm.smoothing, 1.0 - prm.smoothing, prm.v_max,
                self._fence, prm.lookahead, v, clamped)
        else:
            u = sat(prm.alpha * vf + (1.0 - prm.alpha) * vo, prm.v_max)  # (N, 3)
            v = prm.smoothing * u + (1.0 - prm.smoothing) * self.v_prev
            v[~on] = 0.0
            clamped = np.zeros(self.n, dtype=bool)
            if prm.geofence is not None:
                lo = np.asarray(prm.geofence[0], dtype=float)
                hi = np.asarray(prm.geofence[1], dtype=float)
                v, clamped = geofence_clamp(p, v, lo, hi, prm.lookahead)
                clamped &= on
        self.last_report = None
        if prm.safety_filter == "projection" or prm.min_separation <= 0.0:
            v, affected = separation_filter(
                p, v, prm.min_separation, prm.lookahead, on, prm.filter_iterations, fixed
            )
            n_affected = int(affected.sum())
        else:
            vel = self.v_prev if velocities is None else velocities
            v, report = cbf_filter(
                p, vel, v, active=on, tau=prm.response_time, model=self.model,
                integrator=integrator,
                lookahead=(prm.dt, prm.lookahead), rate=prm.barrier_rate,
                min_separation=prm.min_separation, margin=margin, v_max=prm.v_max,
                obstacles=obstacles, radius=0.5 * prm.min_separation,
                obstacle_margin=prm.obstacle_margin, fixed=fixed, geofence=prm.geofence,
                max_iter=prm.qp_max_iter, time_budget=prm.qp_time_budget,
            )
            self.last_report = report
            self.infeasible_ticks += int(report.infeasible > 0)
            self.qp_solves += int(report.qp_solved)
            self.qp_budget_ticks += int(report.budget_exhausted)
            n_affected = report.interventions

        self.last_geofence_clamps = int(clamped.sum())
        self.geofence_clamps += self.last_geofence_clamps
        self.last_interventions = n_affected
        self.interventions += self.last_interventions
        self.v_prev = v.copy()
        return v

    def _step_fast(self, positions: np.ndarray, v_formation: np.ndarray, v_obs: np.ndarray,
                   active: np.ndarray | None, velocities: np.ndarray | None,
                   margin: np.ndarray | None, obstacles: ObstacleSet | None
                   ) -> np.ndarray | None:
        """:meth:`step` of a tick whose blended command meets every barrier row (the cbf
        filter's fast path, lag model, no fixed points) in one compiled call,
        ``avoid_kernels.blend_check_kernel``: the same command, counters and report as
        ``cbf_filter`` gives there. None (nothing changed): take the general path."""
        n = self.n
        p = _c64(positions, (n, 3))
        if active is None:
            on = np.ones(n, dtype=bool)
        elif (type(active) is np.ndarray and (active.dtype is _B1 or active.dtype == _B1)
              and active.shape == (n,) and active.flags.c_contiguous):
            on = active
        else:
            on = np.ascontiguousarray(np.asarray(active, dtype=bool).reshape(n))
        idx = on.nonzero()[0]
        if idx.size == 0 or idx.size > cbf._KERNEL_VEHICLES:
            return None
        prm = self.params
        coef = self._coef
        if coef is None:
            coef = self._coef = cbf._model_instants(
                cbf._lookahead_key((prm.dt, prm.lookahead)), float(self.model.tau),
                float(prm.barrier_rate))
        vel = self.v_prev if velocities is None else velocities
        mg = np.zeros(n) if margin is None else _c64(margin, (n,))
        if obstacles is not None and len(obstacles) > 0:
            dist, near = as_obstacle_set(obstacles).distance(p if idx.size == n else p[idx])
            dist, near = np.ascontiguousarray(dist), np.ascontiguousarray(near)
        else:
            dist, near = np.zeros((idx.size, 0)), np.zeros((idx.size, 0, 3))
        v = np.empty((n, 3))
        clamped = np.empty(n, dtype=bool)
        acc = np.empty(6)
        fits = avoid_kernels.blend_check_kernel(
            p, _c64(v_formation, (n, 3)), _c64(v_obs, (n, 3)),
            np.ascontiguousarray(self.v_prev, dtype=float), on, prm.alpha, 1.0 - prm.alpha,
            prm.smoothing, 1.0 - prm.smoothing, prm.v_max, self._fence, prm.lookahead, v,
            clamped, _c64(vel, (n, 3)), idx, mg, cbf._SPEED_BOUND * prm.v_max,
            float(prm.min_separation), float(0.5 * prm.min_separation + prm.obstacle_margin),
            dist, near, coef.a, coef.b, coef.decay, acc)
        violated, active_rows, infeasible, gap, rows, n_clamped = acc.tolist()
        if not fits or violated or gap == 0.0:
            return None
        if idx.size < n:
            v[~on] = 0.0  # as cbf_filter zeroes them (+0, whatever the fence clip gave)
        report = CbfReport(changed=np.zeros(n, dtype=bool), status="no candidates")
        cbf.fast_report(report, rows, active_rows, infeasible, gap, coef)
        self.last_report = report
        self.infeasible_ticks += int(report.infeasible > 0)
        self.last_geofence_clamps = int(n_clamped)
        self.geofence_clamps += self.last_geofence_clamps
        self.last_interventions = 0
        self.v_prev = v.copy()
        return v


_F8 = np.dtype(np.float64)
_B1 = np.dtype(np.bool_)


def _c64(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` as a C-contiguous float64 array of ``shape`` (itself when it is one)."""
    if (type(a) is np.ndarray and (a.dtype is _F8 or a.dtype == _F8) and a.shape == shape
            and a.flags.c_contiguous):
        return a
    return np.ascontiguousarray(np.asarray(a, dtype=float).reshape(shape))
