"""The ground station's model of how a vehicle follows a velocity setpoint.

Two models, one per :class:`ResponseModel` ``kind``, each axis independent:

* ``"lag"``: a first-order lag of time constant ``tau``, ``v' = (u - v) / tau`` (the
  station's model until now; ``tau`` = 0 is an instant response).
* ``"px4"``: PX4's multicopter velocity controller (mc_pos_control,
  ``PositionControl::_velocityControl``, v1.15), a PID on velocity whose output, the
  acceleration setpoint, the airframe follows less its linear drag ``d`` [1/s], which PX4
  does not compensate. Per axis, with e = u - v::

      a_sp = P e + I - D a,    a = a_sp - d v,    I' = Ki e

  so, with a the vehicle's acceleration (PX4's vel_dot)::

      v' = (P (u - v) + I - d v) / (1 + D),    I' = Ki (u - v),    p' = v

  with the gains of the horizontal axes (x, y: ``MPC_XY_VEL_*_ACC``) or of the vertical
  one (z: ``MPC_Z_VEL_*_ACC``), see :class:`AxisLoop`. Held at a constant u the loop
  settles at v = u, I = d u (the integrator ends up carrying the drag). After a step of
  u the vehicle first reaches ~P / (P + d) of it and creeps up over seconds as I grows;
  after a stop from a cruise at v the integrator still holds ~d v and the vehicle keeps
  creeping on: the slow closed-loop pole (:meth:`AxisLoop.poles`) is ~0.2 /s with the
  default gains.

For a vehicle at (p, v, I) held at a constant u for a look-ahead s the position is affine
in the state and the command, per axis::

    p(s) = p + alpha(s) v + gamma(s) I + beta(s) u

(:meth:`ResponseModel.coefficients`; the lag has gamma = 0 and alpha, beta those of
:func:`lag_coefficients`, bit for bit). :meth:`ResponseModel.step` flies the exact
solution over a piece of constant setpoint. Pure functions of arrays, vectorised over
vehicles and instants; no I/O.

The exact solution of the PID model: y = (v, I) obeys y' = M y + c u with
M = [[-(P + d) / (1 + D), 1 / (1 + D)], [-Ki, 0]], whose equilibrium at u is
y* = (u, d u). The deviation e = y - y* decays as exp(M h) e0 (closed form of a 2 x 2
exponential: exp(m h) (C(h) Id + S(h) (M - m Id)), m = tr M / 2, q^2 = m^2 - det M,
C = cosh(q h), S = sinh(q h) / q, their trigonometric forms when q^2 < 0), and the
position gains u h + [M^-1 (exp(M h) - Id) e0]_v. Ki must be > 0 (M invertible).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from commander.dialect.px4 import VELOCITY_PID

Kind = Literal["lag", "px4"]


def lag_coefficients(s: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """a(s) = tau (1 - exp(-s/tau)) and b(s) = s - a(s) of the first-order lag, s (S,) [s]
    -> (a (S,), b (S,)) [s]; tau <= 0 is an instant response (a = 0, b = s)."""
    s = np.asarray(s, dtype=float)
    if tau <= 0.0:
        return np.zeros_like(s), s.copy()
    a = tau * -np.expm1(-s / tau)
    return a, s - a


def lag_step(p: np.ndarray, v: np.ndarray, u: np.ndarray, h: np.ndarray, tau: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Exact first-order-lag flight for ``h`` (N,) [s] under constant setpoints ``u`` (N, 3).

    p, v (N, 3) at the start; returns (p, v) at the end. ``h`` = 0 leaves a vehicle as it is.
    """
    decay = np.exp(-h / tau)[:, None]  # (N, 1)
    dv = v - u
    return p + u * h[:, None] + dv * (tau * (1.0 - decay)), u + dv * decay


@dataclass(frozen=True)
class AxisLoop:
    """PX4's velocity PID of one axis group and the drag it does not compensate."""

    p_acc: float
    """P [1/s] (MPC_XY_VEL_P_ACC / MPC_Z_VEL_P_ACC)."""
    i_acc: float
    """Ki [1/s^2] (MPC_XY_VEL_I_ACC / MPC_Z_VEL_I_ACC), > 0."""
    d_acc: float
    """D [-] (MPC_XY_VEL_D_ACC / MPC_Z_VEL_D_ACC), >= 0."""
    drag: float
    """Linear drag d [1/s] of the airframe (PX4 SIH: SIH_KDV / SIH_MASS = 1)."""

    def __post_init__(self) -> None:
        if not (self.i_acc > 0.0 and self.d_acc >= 0.0 and self.p_acc >= 0.0
                and self.drag >= 0.0):
            raise ValueError(f"velocity loop needs P >= 0, Ki > 0, D >= 0, drag >= 0: {self}")

    @functools.cached_property
    def matrix(self) -> np.ndarray:
        """M (2, 2) of y' = M y + c u, y = (v, I) (read-only)."""
        k = 1.0 + self.d_acc
        out = np.array([[-(self.p_acc + self.drag) / k, 1.0 / k], [-self.i_acc, 0.0]])
        out.flags.writeable = False
        return out

    @functools.cached_property
    def inverse(self) -> np.ndarray:
        """M^-1 (2, 2) (read-only)."""
        out = np.linalg.inv(self.matrix)
        out.flags.writeable = False
        return out

    def poles(self) -> tuple[complex, complex]:
        """The closed-loop poles [1/s] (eigenvalues of M), slowest first."""
        lam = np.linalg.eigvals(self.matrix)
        lam = sorted(lam, key=lambda x: -x.real)
        return complex(lam[0]), complex(lam[1])

    def exp(self, h: np.ndarray) -> np.ndarray:
        """exp(M h) for every h (...) [s] -> (..., 2, 2)."""
        h = np.asarray(h, dtype=float)
        M = self.matrix
        m = 0.5 * (M[0, 0] + M[1, 1])
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        q2 = m * m - det
        if q2 > 1e-12:
            q = math.sqrt(q2)
            c, s = np.cosh(q * h), np.sinh(q * h) / q
        elif q2 < -1e-12:
            w = math.sqrt(-q2)
            c, s = np.cos(w * h), np.sin(w * h) / w
        else:  # critically damped: the limits of both forms (error O(q2 h^3))
            c, s = np.ones_like(h), h.copy()
        g = np.exp(m * h)
        shifted = M - m * np.eye(2)
        return g[..., None, None] * (c[..., None, None] * np.eye(2)
                                     + s[..., None, None] * shifted)

    def propagate(self, p: np.ndarray, v: np.ndarray, i: np.ndarray, u: np.ndarray,
                  h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact flight of this loop for h (...) [s] at constant u; p, v, i, u (...) ->
        (p, v, i) (...) at the end."""
        E = self.exp(h)  # (..., 2, 2)
        Minv = self.inverse
        ev, ei = v - u, i - self.drag * u
        nv = E[..., 0, 0] * ev + E[..., 0, 1] * ei
        ni = E[..., 1, 0] * ev + E[..., 1, 1] * ei
        # p gains u h + [M^-1 (E - Id) e0]_v.
        dv, di = nv - ev, ni - ei
        return (p + u * h + Minv[0, 0] * dv + Minv[0, 1] * di, u + nv,
                self.drag * u + ni)

    def coefficients(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """alpha, gamma, beta (S,) of p(s) = p + alpha v + gamma I + beta u."""
        s = np.asarray(s, dtype=float)
        E = self.exp(s)
        G = self.inverse @ (E - np.eye(2))  # (S, 2, 2) M^-1 (E - Id)
        alpha, gamma = G[:, 0, 0], G[:, 0, 1]
        return alpha, gamma, s - alpha - self.drag * gamma

    def implied_integrator(self, a: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The integrator that explains acceleration ``a`` at velocity ``v`` under setpoint
        ``u``: I = (1 + D) a - P (u - v) + d v."""
        return (1.0 + self.d_acc) * a - self.p_acc * (u - v) + self.drag * v


PX4_XY = AxisLoop(VELOCITY_PID["MPC_XY_VEL_P_ACC"], VELOCITY_PID["MPC_XY_VEL_I_ACC"],
                  VELOCITY_PID["MPC_XY_VEL_D_ACC"], 0.35)
"""PX4's horizontal defaults (MPC_XY_VEL_P/I/D_ACC) with a small quad's drag."""
PX4_Z = AxisLoop(VELOCITY_PID["MPC_Z_VEL_P_ACC"], VELOCITY_PID["MPC_Z_VEL_I_ACC"],
                 VELOCITY_PID["MPC_Z_VEL_D_ACC"], 0.35)
"""PX4's vertical defaults (MPC_Z_VEL_P/I/D_ACC) with a small quad's drag."""


@dataclass(frozen=True)
class ResponseModel:
    """How the vehicles follow a velocity setpoint (module doc). Hashable: the
    coefficients are cached per (model, instants)."""

    kind: Kind = "lag"
    tau: float = 0.25
    """The lag's time constant [s] (``kind="lag"``)."""
    xy: AxisLoop = field(default=PX4_XY)
    """The horizontal PID (``kind="px4"``)."""
    z: AxisLoop = field(default=PX4_Z)
    """The vertical PID (``kind="px4"``)."""

    def __post_init__(self) -> None:
        if self.kind not in ("lag", "px4"):
            raise ValueError(f"unknown vehicle model {self.kind!r}")

    @property
    def is_lag(self) -> bool:
        """The first-order lag: no integrator, the same coefficients on every axis."""
        return self.kind == "lag"

    def loops(self) -> tuple[AxisLoop, AxisLoop, AxisLoop]:
        """The loop of each axis x, y, z (``kind="px4"``)."""
        return self.xy, self.xy, self.z

    def coefficients(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """alpha, gamma, beta, each (S, 3) per instant s (S,) and axis [s, s^2, s]
        (read-only, cached)."""
        return _coefficients(self, tuple(np.asarray(s, dtype=float).reshape(-1).tolist()))

    def step(self, p: np.ndarray, v: np.ndarray, i: np.ndarray, u: np.ndarray,
             h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact flight for h (N,) [s] under constant setpoints u (N, 3) from p, v and the
        integrator i (N, 3) -> (p, v, i) at the end; h = 0 leaves a vehicle as it is. The
        lag has no integrator (i is returned as given) and is :func:`lag_step` itself."""
        h = np.asarray(h, dtype=float)
        if self.is_lag:
            p, v = lag_step(p, v, u, h, self.tau)
            return p, v, i
        out = [np.empty_like(p), np.empty_like(p), np.empty_like(p)]
        for axes, loop in (((0, 1), self.xy), ((2,), self.z)):
            ax = list(axes)
            hh = h[:, None]
            res = loop.propagate(p[:, ax], v[:, ax], i[:, ax], u[:, ax],
                                 np.broadcast_to(hh, (h.size, len(ax))))
            for k in range(3):
                out[k][:, ax] = res[k]
        return out[0], out[1], out[2]

    def integrator_rate(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """I' = Ki (u - v) per axis, u, v (N, 3) -> (N, 3) (zeros for the lag)."""
        if self.is_lag:
            return np.zeros(np.broadcast(u, v).shape)
        ki = np.array([self.xy.i_acc, self.xy.i_acc, self.z.i_acc])
        return ki * (u - v)

    def implied_integrator(self, a: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The integrator (N, 3) explaining acceleration a at velocity v under setpoint u
        (:meth:`AxisLoop.implied_integrator` per axis; zeros for the lag)."""
        if self.is_lag:
            return np.zeros(np.broadcast(a, u, v).shape)
        out = np.empty(np.broadcast(a, u, v).shape)
        for axes, loop in (([0, 1], self.xy), ([2], self.z)):
            out[..., axes] = loop.implied_integrator(a[..., axes], u[..., axes], v[..., axes])
        return out


@functools.lru_cache(maxsize=64)
def _coefficients(model: ResponseModel, s: tuple[float, ...]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(s, dtype=float)
    if model.is_lag:
        a, b = lag_coefficients(t, model.tau)
        out = (np.repeat(a[:, None], 3, axis=1), np.zeros((t.size, 3)),
               np.repeat(b[:, None], 3, axis=1))
    else:
        per = [loop.coefficients(t) for loop in model.loops()]
        out = tuple(np.stack([c[k] for c in per], axis=1) for k in range(3))
    for x in out:
        x.flags.writeable = False
    return out


def lag(tau: float) -> ResponseModel:
    """The first-order lag of time constant ``tau`` [s]."""
    return ResponseModel("lag", tau=float(tau))


def px4(xy_vel_p_acc: float = PX4_XY.p_acc, xy_vel_i_acc: float = PX4_XY.i_acc,
        xy_vel_d_acc: float = PX4_XY.d_acc, z_vel_p_acc: float = PX4_Z.p_acc,
        z_vel_i_acc: float = PX4_Z.i_acc, z_vel_d_acc: float = PX4_Z.d_acc,
        drag: float = PX4_XY.drag) -> ResponseModel:
    """PX4's velocity PID with these gains and the airframe's drag [1/s] (module doc)."""
    return ResponseModel("px4", xy=AxisLoop(xy_vel_p_acc, xy_vel_i_acc, xy_vel_d_acc, drag),
                         z=AxisLoop(z_vel_p_acc, z_vel_i_acc, z_vel_d_acc, drag))
