"""Multirotor physics for the emulator: one pure, vectorised step for all vehicles.

The model is what a ground station sees of a PX4 multicopter, not its rotors: the
vehicle's velocity follows the velocity setpoint of PX4's cascaded controller as a
first-order lag with clipped acceleration, and in the position-controlled modes (HOLD,
TAKEOFF, LAND, RTL) a proportional position loop produces that setpoint, as
``MPC_XY_P`` / ``MPC_Z_P`` do. On top sit a wind/gust process, downwash below other
vehicles, ground contact, motor failure (free fall) and the measurement noise of an
indoor position system.

All arrays are over vehicles: ``(N, 3)`` vectors are in one common NED world frame
(x north, y east, z down) [m, m/s, m/s^2]; ``(N,)`` arrays are per vehicle. Nothing
here reads a clock or does I/O; randomness comes from the ``numpy.random.Generator``
that the caller passes in, so a seed fixes a whole run.

With numba installed, :func:`step` runs as compiled kernels (:mod:`sitl.physics_kernel`,
one pass over the vehicles per substep, the downwash by a neighbour grid); the numpy code
here is their reference, which they match bit for bit (:data:`ACCEL`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from commander.dialect.px4 import THR_HOVER, THR_MIN, TILTMAX_AIR_DEG, VELOCITY_PID
from commander.params import check, param
from sitl import physics_kernel as _kernel

GRAVITY = 9.80665  # [m/s^2]

ACCEL = _kernel.AVAILABLE and not os.environ.get("IVYSWARM_NO_NUMBA")
"""Use the compiled kernels of :mod:`sitl.physics_kernel` in :func:`step` and
:func:`downwash_accel`. They give bit-identical results; the numpy code here is the
reference (``IVYSWARM_NO_NUMBA=1`` or ``ACCEL = False`` runs it)."""


@dataclass(frozen=True)
class PhysicsParams:
    """Vehicle and environment parameters (PX4 names in brackets where one exists); the
    mission's ``simulation`` section sets the environment and the noise."""

    velocity_loop: Literal["lag", "px4"] = param("lag", doc=(
        "How a vehicle follows its velocity setpoint: 'lag' = a first-order lag of vel_tau "
        "that cancels its own drag (an idealised PX4); 'px4' = PX4's velocity PID "
        "(mc_pos_control) with the *_vel_*_acc gains below, which does not cancel drag: "
        "after a step it reaches about P / (P + drag) of the setpoint at once and the "
        "integrator closes the rest over seconds, and after a stop it keeps creeping while "
        "the integrator unwinds (PX4 v1.15 SIH SITL flew like this, rms 0.05 m/s against "
        "0.12 m/s for the lag)."))
    vel_tau: float = param(0.25, unit="s", gt=0, doc=(
        "Time constant of velocity tracking (the closed velocity loop of PX4); "
        "velocity_loop 'lag' only."))
    xy_vel_p_acc: float = param(VELOCITY_PID["MPC_XY_VEL_P_ACC"], unit="1/s", gt=0, doc=(
        "Horizontal velocity P gain (MPC_XY_VEL_P_ACC); velocity_loop 'px4'."))
    xy_vel_i_acc: float = param(VELOCITY_PID["MPC_XY_VEL_I_ACC"], unit="1/s^2", ge=0, doc=(
        "Horizontal velocity I gain (MPC_XY_VEL_I_ACC); velocity_loop 'px4'."))
    xy_vel_d_acc: float = param(VELOCITY_PID["MPC_XY_VEL_D_ACC"], unit="s/s", ge=0, doc=(
        "Horizontal velocity D gain on the vehicle's acceleration (MPC_XY_VEL_D_ACC); "
        "velocity_loop 'px4'."))
    z_vel_p_acc: float = param(VELOCITY_PID["MPC_Z_VEL_P_ACC"], unit="1/s", gt=0, doc=(
        "Vertical velocity P gain (MPC_Z_VEL_P_ACC); velocity_loop 'px4'."))
    z_vel_i_acc: float = param(VELOCITY_PID["MPC_Z_VEL_I_ACC"], unit="1/s^2", ge=0, doc=(
        "Vertical velocity I gain (MPC_Z_VEL_I_ACC); velocity_loop 'px4'."))
    z_vel_d_acc: float = param(VELOCITY_PID["MPC_Z_VEL_D_ACC"], unit="s/s", ge=0, doc=(
        "Vertical velocity D gain (MPC_Z_VEL_D_ACC); velocity_loop 'px4'."))
    tilt_max: float = param(np.deg2rad(TILTMAX_AIR_DEG), unit="rad", gt=0, lt=np.pi / 2, doc=(
        "Largest tilt (MPC_TILTMAX_AIR, 45 deg): the horizontal acceleration of "
        "velocity_loop 'px4' is at most g tan(tilt_max)."))
    thr_hover: float = param(THR_HOVER, gt=0, lt=1, doc=(
        "Hover thrust (MPC_THR_HOVER): with the thrust range [thr_min, 1] it bounds the "
        "vertical acceleration of velocity_loop 'px4' to g (1 / thr_hover - 1) up and "
        "g (1 - thr_min / thr_hover) down."))
    thr_min: float = param(THR_MIN, ge=0, lt=1, doc=(
        "Least collective thrust in flight (MPC_THR_MIN); velocity_loop 'px4'."))
    xy_vel_max: float = param(12.0, unit="m/s", gt=0, doc=(
        "Horizontal speed limit (MPC_XY_VEL_MAX)."))
    z_vel_max_up: float = param(3.0, unit="m/s", gt=0, doc="Climb speed limit (MPC_Z_VEL_MAX_UP).")
    z_vel_max_dn: float = param(1.5, unit="m/s", gt=0, doc=(
        "Descent speed limit (MPC_Z_VEL_MAX_DN)."))
    acc_hor_max: float = param(5.0, unit="m/s^2", gt=0, doc=(
        "Horizontal acceleration limit (MPC_ACC_HOR_MAX)."))
    acc_up_max: float = param(4.0, unit="m/s^2", gt=0, doc=(
        "Upward acceleration limit (MPC_ACC_UP_MAX)."))
    acc_down_max: float = param(3.0, unit="m/s^2", gt=0, doc=(
        "Downward acceleration limit (MPC_ACC_DOWN_MAX)."))
    xy_p: float = param(0.95, unit="1/s", gt=0, doc="Horizontal position gain (MPC_XY_P).")
    z_p: float = param(1.0, unit="1/s", gt=0, doc="Vertical position gain (MPC_Z_P).")
    yaw_p: float = param(2.8, unit="1/s", gt=0, doc="Yaw gain (MC_YAW_P).")
    yaw_rate_max: float = param(np.deg2rad(200.0), unit="rad/s", gt=0, doc=(
        "Yaw rate limit (MC_YAWRATE_MAX, 200 deg/s)."))
    drag: float = param(0.35, unit="1/s", ge=0, doc=(
        "Linear air drag: wind enters as drag * (wind - velocity)."))
    wind_mean: tuple[float, float, float] = param((0.0, 0.0, 0.0), unit="m/s, NED", doc=(
        "Steady wind."))
    gust_sigma: float = param(0.0, unit="m/s", ge=0, doc=(
        "Standard deviation of each gust component."))
    gust_tau: float = param(2.0, unit="s", gt=0, doc=(
        "Correlation time of gusts (Ornstein-Uhlenbeck process)."))
    downwash_radius: float = param(0.0, unit="m", ge=0, doc=(
        "Radius of the downwash cylinder below every flying vehicle; 0 disables it."))
    downwash_depth: float = param(1.5, unit="m", gt=0, doc="Depth of the downwash cylinder.")
    downwash_accel: float = param(3.0, unit="m/s^2", ge=0, doc=(
        "Downward push at the top of the cylinder; fades linearly with depth."))
    pos_noise: float = param(0.05, unit="m", ge=0, doc=(
        "Standard deviation of reported position (indoor positioning, paper App. A.2)."))
    vel_noise: float = param(0.05, unit="m/s", ge=0, doc=(
        "Standard deviation of reported velocity."))
    max_substep: float = param(0.02, unit="s", gt=0, doc=(
        "Longest internal integration step; longer steps are subdivided."))

    def __post_init__(self) -> None:
        check(self, "" if self.velocity_loop in ("lag", "px4") else
              f"velocity_loop must be 'lag' or 'px4' (got {self.velocity_loop!r})",
              "" if self.thr_min < self.thr_hover else
              f"thr_min must be < thr_hover ({self.thr_hover}) (got {self.thr_min})")

    def px4_gains(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """P, I and D of the 'px4' velocity loop per NED axis, each (3,)."""
        return (np.array([self.xy_vel_p_acc, self.xy_vel_p_acc, self.z_vel_p_acc]),
                np.array([self.xy_vel_i_acc, self.xy_vel_i_acc, self.z_vel_i_acc]),
                np.array([self.xy_vel_d_acc, self.xy_vel_d_acc, self.z_vel_d_acc]))

    def px4_acc_limits(self) -> tuple[float, float, float]:
        """Horizontal, upward and downward acceleration limits of the 'px4' loop [m/s^2]:
        the tilt limit and the thrust range around hover."""
        return (GRAVITY * float(np.tan(self.tilt_max)),
                GRAVITY * (1.0 / self.thr_hover - 1.0),
                GRAVITY * (1.0 - self.thr_min / self.thr_hover))


@dataclass(frozen=True)
class State:
    """True state of N vehicles."""

    pos: np.ndarray
    """Position [m, world NED], (N, 3)."""
    vel: np.ndarray
    """Velocity [m/s, world NED], (N, 3)."""
    yaw: np.ndarray
    """Heading [rad], (N,), 0 = north, positive clockwise seen from above."""
    acc: np.ndarray
    """Last acceleration [m/s^2, NED], (N, 3), without gravity (tilt of the thrust)."""
    ground_z: np.ndarray
    """Ground height under each vehicle [m, world NED down], (N,)."""
    gust: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """Gust state [m/s, NED], (N, 3)."""
    vel_int: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """Integrator of the 'px4' velocity loop [m/s^2, NED], (N, 3) (PX4's _vel_int); empty
    until that loop runs, and 0 for a vehicle that rests or has its motors off."""

    @property
    def n(self) -> int:
        return int(self.pos.shape[0])

    @property
    def on_ground(self) -> np.ndarray:
        """True where a vehicle rests on the ground, (N,)."""
        return (self.pos[:, 2] >= self.ground_z - 1e-3) & (np.abs(self.vel[:, 2]) < 0.05)

    @property
    def height(self) -> np.ndarray:
        """Height above the ground under each vehicle [m], (N,)."""
        return self.ground_z - self.pos[:, 2]


@dataclass(frozen=True)
class Command:
    """What each vehicle's controller is asked to do for the next step.

    A finite ``pos_sp`` component is tracked by the position loop with ``vel_sp`` as
    feed-forward; a NaN component leaves that axis to ``vel_sp`` alone (PX4's
    ``type_mask`` semantics). A finite ``yaw_sp`` overrides ``yaw_rate_sp``.
    """

    vel_sp: np.ndarray
    """Velocity setpoint / feed-forward [m/s, NED], (N, 3); NaN counts as 0."""
    pos_sp: np.ndarray
    """Position setpoint [m, world NED], (N, 3); NaN per axis = not controlled."""
    yaw_sp: np.ndarray
    """Heading setpoint [rad], (N,); NaN = use the yaw rate."""
    yaw_rate_sp: np.ndarray
    """Yaw rate setpoint [rad/s], (N,)."""
    motors_on: np.ndarray
    """Motors spinning (armed and not failed), (N,) bool; off means free fall."""
    vel_limits: np.ndarray | None = None
    """Per-vehicle speed limits [m/s], (N, 3): horizontal, climb, descent; None = params."""
    loop_gains: np.ndarray | None = None
    """Per-vehicle gains of the 'px4' velocity loop, (N, 6): horizontal P, I, D, then
    vertical P, I, D (each vehicle's MPC_*_VEL_*_ACC); None = params."""


def initial_state(positions: np.ndarray, yaw: np.ndarray | None = None) -> State:
    """Vehicles at rest on the ground at ``positions`` (N, 3); the ground is their z."""
    pos = np.array(positions, dtype=float).reshape(-1, 3)
    n = pos.shape[0]
    return State(
        pos=pos,
        vel=np.zeros((n, 3)),
        yaw=np.zeros(n) if yaw is None else np.asarray(yaw, dtype=float).copy(),
        acc=np.zeros((n, 3)),
        ground_z=pos[:, 2].copy(),
        gust=np.zeros((n, 3)),
    )


def idle_command(n: int) -> Command:
    """Motors off, nothing commanded."""
    nan3 = np.full((n, 3), np.nan)
    return Command(
        vel_sp=np.zeros((n, 3)),
        pos_sp=nan3,
        yaw_sp=np.full(n, np.nan),
        yaw_rate_sp=np.zeros(n),
        motors_on=np.zeros(n, dtype=bool),
    )


def velocity_target(state: State, cmd: Command, params: PhysicsParams) -> np.ndarray:
    """Velocity the controller aims for, after the position loop and speed limits, (N, 3)."""
    gains = np.array([params.xy_p, params.xy_p, params.z_p])
    err = cmd.pos_sp - state.pos  # NaN where the axis is not position-controlled
    target = np.nan_to_num(cmd.vel_sp) + np.where(np.isfinite(err), gains * np.nan_to_num(err), 0.0)
    if cmd.vel_limits is None:
        xy_max, up, dn = params.xy_vel_max, params.z_vel_max_up, params.z_vel_max_dn
    else:
        xy_max, up, dn = cmd.vel_limits[:, 0], cmd.vel_limits[:, 1], cmd.vel_limits[:, 2]
    horiz = np.linalg.norm(target[:, :2], axis=1)
    scale = np.minimum(1.0, xy_max / np.maximum(horiz, 1e-12))
    target[:, :2] *= scale[:, None]
    target[:, 2] = np.clip(target[:, 2], -up, dn)
    return target


def _clip_acc(acc: np.ndarray, params: PhysicsParams) -> np.ndarray:
    horiz = np.linalg.norm(acc[:, :2], axis=1)
    scale = np.minimum(1.0, params.acc_hor_max / np.maximum(horiz, 1e-12))
    out = acc.copy()
    out[:, :2] *= scale[:, None]
    out[:, 2] = np.clip(acc[:, 2], -params.acc_up_max, params.acc_down_max)
    return out


def downwash_accel(pos: np.ndarray, active: np.ndarray, params: PhysicsParams) -> np.ndarray:
    """Downward acceleration on each vehicle from flying vehicles above it, (N,) [m/s^2].

    Vehicle j is pushed when it lies in the cylinder of radius ``downwash_radius`` and
    depth ``downwash_depth`` under an active vehicle i; the push fades linearly with the
    depth below i. Contributions of several vehicles above add up.
    """
    n = pos.shape[0]
    if ACCEL and params.downwash_radius > 0.0 and _is_f64(pos, (n, 3)) \
            and type(active) is np.ndarray and active.dtype == np.bool_ and active.shape == (n,):
        return _kernel.downwash(np.ascontiguousarray(pos), np.ascontiguousarray(active),
                                float(params.downwash_radius), float(params.downwash_depth),
                                float(params.downwash_accel))
    return _downwash_reference(pos, active, params)


def _downwash_reference(
    pos: np.ndarray, active: np.ndarray, params: PhysicsParams
) -> np.ndarray:
    """:func:`downwash_accel` in numpy: all (N, N) pairs at once."""
    n = pos.shape[0]
    if params.downwash_radius <= 0.0 or n < 2:
        return np.zeros(n)
    d = pos[None, :, :] - pos[:, None, :]  # (i, j, 3): from i to j
    dz = d[:, :, 2]  # > 0 when j is below i
    horiz = np.hypot(d[:, :, 0], d[:, :, 1])
    inside = (
        (horiz < params.downwash_radius)
        & (dz > 0.0)
        & (dz < params.downwash_depth)
        & active[:, None]
    )
    push = np.where(inside, params.downwash_accel * (1.0 - dz / params.downwash_depth), 0.0)
    return push.sum(axis=0)


def _substep(
    state: State, cmd: Command, dt: float, params: PhysicsParams, rng: np.random.Generator
) -> State:
    n = state.n
    on = np.asarray(cmd.motors_on, dtype=bool)

    # Gusts: exact discretisation of an Ornstein-Uhlenbeck process per component.
    gust = state.gust if state.gust.shape == (n, 3) else np.zeros((n, 3))
    if params.gust_sigma > 0.0:
        decay = np.exp(-dt / params.gust_tau)
        gust = gust * decay + params.gust_sigma * np.sqrt(1.0 - decay**2) * rng.standard_normal(
            (n, 3)
        )
    air = np.asarray(params.wind_mean, dtype=float) + gust - state.vel
    drag = params.drag * air  # (N, 3)

    target = velocity_target(state, cmd, params)
    vel_int = state.vel_int
    if params.velocity_loop == "px4":
        control, vel_int = _px4_velocity_loop(state, cmd, target, dt, params)
    else:
        control = _clip_acc((target - state.vel) / params.vel_tau, params)
        # The controller cancels the drag it expects at the current speed (feed-forward of
        # the hover thrust tilt); wind and gusts remain as disturbance.
        control = _clip_acc(control + params.drag * state.vel, params)
    acc = np.where(on[:, None], control, 0.0) + drag
    acc[:, 2] += _downwash_reference(state.pos, on & ~state.on_ground, params)
    # Unpowered vehicles fall.
    acc[:, 2] += np.where(on, 0.0, GRAVITY)

    vel = state.vel + acc * dt
    pos = state.pos + vel * dt

    # Yaw.
    yaw_err = np.angle(np.exp(1j * (np.nan_to_num(cmd.yaw_sp) - state.yaw)))
    rate = np.where(np.isfinite(cmd.yaw_sp), params.yaw_p * yaw_err, cmd.yaw_rate_sp)
    rate = np.clip(rate, -params.yaw_rate_max, params.yaw_rate_max)
    yaw = np.angle(np.exp(1j * (state.yaw + np.where(on, rate, 0.0) * dt)))

    # Ground contact: nothing goes below the ground; resting vehicles do not slide.
    below = pos[:, 2] >= state.ground_z
    pos[:, 2] = np.minimum(pos[:, 2], state.ground_z)
    vel[:, 2] = np.where(below, np.minimum(vel[:, 2], 0.0), vel[:, 2])
    resting = below & (~on | (target[:, 2] >= 0.0))
    vel[resting] = 0.0
    acc[resting] = 0.0
    if params.velocity_loop == "px4":  # PX4 starts the integrator afresh when landed
        vel_int[resting | ~on] = 0.0

    return replace(state, pos=pos, vel=vel, yaw=yaw, acc=acc, gust=gust, vel_int=vel_int)


def _px4_velocity_loop(state: State, cmd: Command, target: np.ndarray, dt: float,
                       params: PhysicsParams) -> tuple[np.ndarray, np.ndarray]:
    """PX4's velocity PID (PositionControl::_velocityControl, v1.15) over one substep:
    the acceleration it asks for (N, 3), after the tilt and thrust limits, and its
    integrator at the end of the substep (N, 3).

    ``a_sp = P e + I - D a`` with e = target - velocity and a the vehicle's acceleration
    of the substep before (PX4's vel_dot); the vertical integrator is held in [-g, g] and
    stops while the thrust is saturated the way e pushes; the horizontal one unwinds by
    the tracking anti-windup 2 / P (a_sp - a_limited), as PX4 does. No drag feed-forward.
    """
    n = state.n
    if cmd.loop_gains is None:
        gain_p, gain_i, gain_d = params.px4_gains()
        arw = 2.0 / params.xy_vel_p_acc
    else:
        g = cmd.loop_gains
        gain_p, gain_i, gain_d = (g[:, [k, k, k + 3]] for k in range(3))
        arw = (2.0 / g[:, 0])[:, None]
    a_hor, a_up, a_dn = params.px4_acc_limits()
    vel_int = state.vel_int.copy() if state.vel_int.shape == (n, 3) else np.zeros((n, 3))
    vel_int[:, 2] = np.clip(vel_int[:, 2], -GRAVITY, GRAVITY)
    err = target - state.vel
    acc_sp = gain_p * err + vel_int - gain_d * state.acc
    horiz = np.linalg.norm(acc_sp[:, :2], axis=1)
    scale = np.minimum(1.0, a_hor / np.maximum(horiz, 1e-12))
    out = acc_sp.copy()
    out[:, :2] *= scale[:, None]
    out[:, 2] = np.clip(acc_sp[:, 2], -a_up, a_dn)
    stop_z = ((acc_sp[:, 2] >= a_dn) & (err[:, 2] >= 0.0)) | (
        (acc_sp[:, 2] <= -a_up) & (err[:, 2] <= 0.0))
    err[:, 2] = np.where(stop_z, 0.0, err[:, 2])
    err[:, :2] = err[:, :2] - arw * (acc_sp[:, :2] - out[:, :2])
    return out, vel_int + (gain_i * err) * dt


def step(
    state: State,
    cmd: Command,
    dt: float,
    params: PhysicsParams,
    rng: np.random.Generator,
    accel: bool | None = None,
    *,
    yaw: bool = True,
) -> State:
    """Advance all vehicles by ``dt`` seconds under ``cmd``; returns the new true state.

    ``accel`` picks the compiled kernels (True) or the numpy reference (False); None
    follows :data:`ACCEL`. Both give the same bits and draw the same random numbers.
    ``yaw`` False leaves ``state.yaw`` as it is, for a caller that never reads it (nothing
    else depends on the heading; the rest of the state is the same)."""
    if dt <= 0.0:
        return state
    k = max(1, math.ceil(dt / params.max_substep))  # np.ceil's, for a finite dt > 0
    h = dt / k
    if (ACCEL if accel is None else accel) and _kernel.AVAILABLE:
        fast = _step_compiled(state, cmd, k, h, params, rng, yaw)
        if fast is not None:
            return fast
    start = state
    for _ in range(k):
        state = _substep(state, cmd, h, params, rng)
    return state if yaw else replace(state, yaw=start.yaw)


def step_pieces(
    state: State,
    cmd: Command,
    vel_sps: list[np.ndarray],
    durations: list[float],
    params: PhysicsParams,
    rng: np.random.Generator,
    snap: int = -1,
    accel: bool | None = None,
) -> tuple[State, State | None]:
    """Several :func:`step` calls with ``yaw=False`` one after the other, in one pass:
    piece ``p`` flies ``replace(cmd, vel_sp=vel_sps[p])`` for ``durations[p]`` (> 0)
    seconds. Returns the state after the last piece and the state before piece ``snap``
    (after the last for ``snap`` = len(durations); None for ``snap`` < 0).

    The same states, bit for bit, and the same draws from ``rng`` in the same order as
    those calls (:func:`step_pieces_reference`); ``accel`` as in :func:`step`. The
    compiled path takes the speed limits and loop gains of ``params`` (``cmd.vel_limits``
    and ``cmd.loop_gains`` None), float64 ndarrays of the documented shapes and pieces
    whose setpoint changes at most three times; anything else goes piece by piece
    through :func:`step`."""
    if (ACCEL if accel is None else accel) and _kernel.AVAILABLE:
        fast = _pieces_compiled(state, cmd, vel_sps, durations, params, rng, snap)
        if fast is not None:
            return fast
    return step_pieces_reference(state, cmd, vel_sps, durations, params, rng, snap, accel)


def step_pieces_reference(
    state: State,
    cmd: Command,
    vel_sps: list[np.ndarray],
    durations: list[float],
    params: PhysicsParams,
    rng: np.random.Generator,
    snap: int = -1,
    accel: bool | None = False,
) -> tuple[State, State | None]:
    """:func:`step_pieces` as the :func:`step` calls it stands for (``accel`` False: the
    numpy reference)."""
    before = None
    for p, (v, d) in enumerate(zip(vel_sps, durations, strict=True)):
        if p == snap:
            before = state
        state = step(state, replace(cmd, vel_sp=v), d, params, rng, accel, yaw=False)
    if snap == len(durations):
        before = state
    return state, before


def _pieces_compiled(
    state: State, cmd: Command, vel_sps: list[np.ndarray], durations: list[float],
    params: PhysicsParams, rng: np.random.Generator, snap: int,
) -> tuple[State, State | None] | None:
    """:func:`step_pieces` by ``physics_kernel.advance_pieces``, or None (nothing drawn)
    when an argument is not what it takes (or the pieces fly more than four setpoints).
    Each piece's substeps, their length and the gusts' coefficients are :func:`step`'s
    and :func:`_step_compiled`'s, for the same floats; the gusts' draws of every piece are
    made at once (the same stream)."""
    n = state.pos.shape[0]
    v3 = (n, 3)
    px4 = params.velocity_loop == "px4"
    # As in _step_compiled: what was checked of the last command and state holds still.
    if not (cmd is _CHECKED_PIECES[0][0] and _CHECKED_PIECES[0][1] == (n, px4)):
        if not (cmd.vel_limits is None and (not px4 or cmd.loop_gains is None)
                and _is_f64(cmd.pos_sp, v3) and type(cmd.motors_on) is np.ndarray
                and cmd.motors_on.dtype == np.bool_ and cmd.motors_on.shape == (n,)):
            return None
        _CHECKED_PIECES[0] = (cmd, (n, px4))
    gust, vel_int = state.gust, state.vel_int
    fresh_gust, fresh_int = gust.shape != v3, px4 and vel_int.shape != v3
    if type(state) is not State:
        return None
    if not (state is _CHECKED[0][0] and _CHECKED[0][1] == px4) and not (
        _all_f64((state.pos, state.vel), v3)
        and _all_f64((state.yaw, state.ground_z), (n,))
        and (fresh_gust or _is_f64(gust, v3))
        and (not px4 or ((fresh_int or _is_f64(vel_int, v3)) and _is_f64(state.acc, v3)))
    ):
        return None
    if not durations:
        return state, (state if snap == 0 else None)
    # The setpoints, each once in a row of pieces flying it (sp0 to sp3 of the kernel).
    sps: list[np.ndarray] = []
    which: list[int] = []
    for v in vel_sps:
        if not sps or v is not sps[-1]:
            if len(sps) == 4 or not _is_f64(v, v3):
                return None
            sps.append(v)
        which.append(len(sps) - 1)
    key = (*durations, *which)
    hit = _PIECES.get(key)
    if hit is None or hit[0] is not params:
        gusts = params.gust_sigma > 0.0
        rows = []
        total = 0
        for dt, j in zip(durations, which, strict=True):
            k = max(1, math.ceil(dt / params.max_substep))  # as in step
            h = dt / k
            if gusts:  # as in _step_compiled, for the same scalars
                decay = np.exp(-h / params.gust_tau)
                rows.append((k, h, decay, params.gust_sigma * np.sqrt(1.0 - decay**2), j))
            else:
                rows.append((k, h, 0.0, 0.0, j))
            total += k
        if len(_PIECES) > 256:
            _PIECES.clear()
        hit = _PIECES[key] = (params, np.array(rows, dtype=float), total if gusts else 0)
    pieces, total = hit[1], hit[2]
    noise = rng.standard_normal((total, n, 3)) if total else _kernel.NO_NOISE
    sps.extend(sps[-1:] * (4 - len(sps)))
    c = np.ascontiguousarray
    zeros = _zeros(n)
    if fresh_gust:
        gust = np.zeros(v3)
    if fresh_int:
        vel_int = np.zeros(v3)
    out = _kernel.advance_pieces(
        c(state.pos), c(state.vel), c(gust), c(state.acc) if px4 else zeros,
        c(vel_int) if px4 else zeros, c(state.ground_z), c(sps[0]), c(sps[1]), c(sps[2]),
        c(sps[3]), c(cmd.pos_sp), c(cmd.motors_on), pieces, noise, int(snap),
        _packed(params))
    # Without gusts the gust state is unchanged, the same array, as in _step_compiled
    # (zeros made above for a state without one); with the lag so is the integrator.
    after = _new_state(out[0], out[1], state.yaw, out[2], state.ground_z,
                       out[3] if total else gust, out[4] if px4 else vel_int)
    before = None
    if snap == 0:
        before = state
    elif snap > 0:
        before = _new_state(out[5], out[6], state.yaw, out[7], state.ground_z,
                            out[8] if total else gust, out[9] if px4 else vel_int)
    _CHECKED[0] = (after, px4)
    return after, before


_PIECES: dict[tuple, tuple[PhysicsParams, np.ndarray, int]] = {}
"""``_pieces_compiled``'s pieces array (and its number of gust draws) per durations and
setpoints of the pieces, for one params object: ticks of one length repeat them."""


def _zeros(n: int) -> np.ndarray:
    """(N, 3) zeros, kept per N: the acceleration and integrator ``advance_pieces`` is
    given with the lag (which reads neither; the kernel never writes its inputs)."""
    hit = _ZEROS.get(n)
    if hit is None:
        hit = _ZEROS[n] = np.zeros((n, 3))
    return hit


_ZEROS: dict[int, np.ndarray] = {}
_F64 = np.dtype(np.float64)
_NO_LIMITS = np.empty((0, 3))
_NO_GAINS = np.empty((0, 6))
_PACKED: dict[int, tuple[PhysicsParams, np.ndarray]] = {}


def _is_f64(a: object, shape: tuple[int, ...]) -> bool:
    """``a`` is a plain float64 ndarray of ``shape``, as the kernels take."""
    return type(a) is np.ndarray and a.dtype == _F64 and a.shape == shape


def _all_f64(arrays: tuple[object, ...], shape: tuple[int, ...]) -> bool:
    """Every one of ``arrays`` is a plain float64 ndarray of ``shape``."""
    for a in arrays:
        if type(a) is not np.ndarray or a.dtype != _F64 or a.shape != shape:
            return False
    return True


def _packed(params: PhysicsParams) -> np.ndarray:
    """``params`` as the kernels' coefficient vector (``physics_kernel.advance``), built
    once per params object."""
    hit = _PACKED.get(id(params))
    if hit is not None and hit[0] is params:
        return hit[1]
    p = params
    vec = np.array([
        *np.asarray(p.wind_mean, dtype=float), p.xy_p, p.xy_p, p.z_p,
        p.xy_vel_max, p.z_vel_max_up, p.z_vel_max_dn,
        p.acc_hor_max, p.acc_up_max, p.acc_down_max, p.vel_tau, p.drag,
        p.downwash_radius, p.downwash_depth, p.downwash_accel, p.yaw_p, p.yaw_rate_max,
        1.0 if p.velocity_loop == "px4" else 0.0, *np.concatenate(p.px4_gains()),
        2.0 / p.xy_vel_p_acc, *p.px4_acc_limits(),
    ], dtype=float)
    if len(_PACKED) > 64:
        _PACKED.clear()
    _PACKED[id(params)] = (params, vec)
    return vec


def _step_compiled(
    state: State, cmd: Command, k: int, h: float, params: PhysicsParams,
    rng: np.random.Generator, with_yaw: bool = True,
) -> State | None:
    """``k`` substeps of :func:`_substep` by the compiled kernels, or None (nothing drawn
    from ``rng``) when an argument is not what they take: float64 ndarrays of the
    documented shapes. The gusts' normal draws are made here, all ``k`` at once, which is
    the same stream as ``k`` draws of (N, 3)."""
    n = state.pos.shape[0]
    on = np.ascontiguousarray(cmd.motors_on, dtype=bool)
    v3, v1 = (n, 3), (n,)
    limits = _NO_LIMITS if cmd.vel_limits is None else cmd.vel_limits
    gust = state.gust
    fresh_gust = gust.shape != v3
    px4 = params.velocity_loop == "px4"
    vel_int = state.vel_int
    fresh_int = px4 and vel_int.shape != v3
    # The checks below hold for a state this function returned and for a command it took
    # before with the same n and loop (dtype and shape of an array do not change in
    # place; its values may): those are not checked again.
    last_state, last_cmd = _CHECKED
    if not (cmd is last_cmd[0] and last_cmd[1] == (n, px4)):
        if not (
            _all_f64((cmd.vel_sp, cmd.pos_sp), v3)
            and _all_f64((cmd.yaw_sp, cmd.yaw_rate_sp), v1)
            and on.shape == v1
            and (limits is _NO_LIMITS or _is_f64(limits, v3))
            and (not px4 or cmd.loop_gains is None or _is_f64(cmd.loop_gains, (n, 6)))
        ):
            return None
        _CHECKED[1] = (cmd, (n, px4))
    if not (state is last_state[0] and last_state[1] == px4) and not (
        _all_f64((state.pos, state.vel), v3)
        and _all_f64((state.yaw, state.ground_z), v1)
        and (fresh_gust or _is_f64(gust, v3))
        and (not px4 or ((fresh_int or _is_f64(vel_int, v3)) and _is_f64(state.acc, v3)))
    ):
        return None
    if fresh_gust:
        gust = np.zeros(v3)
    if fresh_int:
        vel_int = np.zeros(v3)
    if params.gust_sigma > 0.0:  # as in _substep, for the same scalars
        decay = np.exp(-h / params.gust_tau)
        gust_c = params.gust_sigma * np.sqrt(1.0 - decay**2)
        noise = rng.standard_normal((k, n, 3))
    else:
        decay = gust_c = 0.0
        noise = _kernel.NO_NOISE
    coef = _packed(params)
    c = np.ascontiguousarray
    acc0 = c(state.acc) if px4 else _NO_LIMITS
    gains = _NO_GAINS if not px4 or cmd.loop_gains is None else c(cmd.loop_gains)
    pos, vel, acc, new_gust, new_int, any_yaw_sp = _kernel.advance(
        c(state.pos), c(state.vel), c(gust), acc0, c(vel_int), c(state.ground_z),
        c(cmd.vel_sp), c(cmd.pos_sp), on, c(limits), gains, c(cmd.yaw_sp), noise, k,
        float(h), float(decay), float(gust_c), coef)
    if px4:
        vel_int = new_int
    if noise.shape[0] > 0:
        gust = new_gust  # else unchanged (the same array), as in _substep
    # Yaw, whose two angle wraps end in numpy's arctan2 (see sitl.physics_kernel).
    yaw, yaw_sp, yaw_rate_sp = c(state.yaw), c(cmd.yaw_sp), c(cmd.yaw_rate_sp)
    err = np.zeros(n)
    for _ in range(k if with_yaw else 0):
        if any_yaw_sp:
            sc = _kernel.yaw_error_arg(yaw_sp, yaw)
            err = np.arctan2(sc[0], sc[1])
        sc = _kernel.yaw_next_arg(err, yaw_sp, yaw_rate_sp, on, yaw, float(h), coef)
        yaw = np.arctan2(sc[0], sc[1])
    if type(state) is State:
        out = _new_state(pos, vel, yaw, acc, state.ground_z, gust, vel_int)
    else:
        out = replace(state, pos=pos, vel=vel, yaw=yaw, acc=acc, gust=gust, vel_int=vel_int)
    _CHECKED[0] = (out, px4)
    return out


_CHECKED: list = [(None, None), (None, None)]
"""What ``_step_compiled`` has checked: the last state it returned with its 'px4' loop
flag, and the last command it took with its (n, 'px4' loop flag). ``_pieces_compiled``
shares the first (its states pass the same checks)."""
_CHECKED_PIECES: list = [(None, None)]
"""The last command ``_pieces_compiled`` took, with its (n, 'px4' loop flag)."""


def _new_state(pos, vel, yaw, acc, ground_z, gust, vel_int) -> State:
    """``State(pos=pos, ...)`` with every field given, without the frozen dataclass's
    generated ``__init__`` (one guarded ``object.__setattr__`` per field): the same
    object, a few microseconds sooner (``_step_compiled`` makes one per physics step)."""
    out = object.__new__(State)
    out.__dict__.update(pos=pos, vel=vel, yaw=yaw, acc=acc, ground_z=ground_z, gust=gust,
                        vel_int=vel_int)
    return out


def measure(
    state: State, params: PhysicsParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity as the positioning system reports them, each (N, 3).

    The position's N x 3 normal draws come first, then the velocity's: both are drawn in
    one call, which is the same stream as one call each."""
    z = rng.standard_normal((2, state.pos.shape[0], 3))
    return state.pos + params.pos_noise * z[0], state.vel + params.vel_noise * z[1]


def attitude(state: State) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch [rad], (N,) each, of the thrust vector producing ``state.acc``."""
    c, s = np.cos(state.yaw), np.sin(state.yaw)
    ax, ay = state.acc[:, 0], state.acc[:, 1]
    fwd = c * ax + s * ay
    right = -s * ax + c * ay
    thrust_z = GRAVITY - state.acc[:, 2]
    pitch = -np.arctan2(fwd, thrust_z)
    roll = np.arctan2(right, thrust_z)
    return roll, pitch
