"""Control-barrier-function safety filter: the smallest change of the commanded velocities
that keeps every vehicle clear of the others, of the obstacles and of the fence, solved as
one quadratic programme (OSQP).

After the multi-robot safety barrier certificates of Wang, Ames and Egerstedt: minimise
``sum_i |u_i - u_nom_i|^2`` subject to one linear barrier constraint per close pair (and
per close obstacle, dropped vehicle or fence face) and to velocity limits. Pure function,
no I/O, and no clock unless a time budget is given (``time_budget``).

Vehicle model
-------------
How a vehicle follows its velocity setpoint is the ``model`` given
(:class:`commander.response.ResponseModel`), one of two:

* the first-order lag of time constant ``tau`` (the default, and what ``tau=`` alone
  gives): a vehicle at position p with velocity v, commanded a constant u from now on, is
  at look-ahead s

      p(s) = p + a(s) v + b(s) u,    a(s) = tau (1 - exp(-s / tau)),    b(s) = s - a(s);

* PX4's velocity PID with the airframe's drag it does not compensate (``"px4"``: per
  axis v' = (P (u - v) + I - d v) / (1 + D), I' = Ki (u - v), with the horizontal gains on
  x, y and the vertical ones on z), whose state adds the integrator I:

      p(s) = p + alpha(s) v + gamma(s) I + beta(s) u    (per axis: alpha, gamma, beta (3,)),

  the exact solution of that linear system (``commander.response``).

Both are affine in u. ``p``, ``v`` (and ``integrator``, I) are the *predicted* state at
the instant the new command takes effect (the caller accounts for the link and tick
delay). For the lag everything below is computed exactly as it always was (the same
floats). For the PX4 model a row's free drift is sum_k n_k (alpha_k(s) (v_i - v_j)_k +
gamma_k(s) (I_i - I_j)_k) and its command term sum_k beta_k(s) n_k (u_i - u_j)_k: the
rows are divided by b(s) = min_k beta_k(s), so the command's coefficients are n_k
beta_k(s) / b(s) (>= |n_k|), and wherever the text below says a(s) n.(v_i - v_j) or
b(s) n.(u_i - u_j) read these sums.

Constraints, each at every look-ahead instant s of ``lookahead``
---------------------------------------------------------------
With h0 the clearance now and h(s) its (lower-bounded) value at s, every constraint is the
exponential barrier condition ``h(s) >= exp(-rate s) h0``:

* pair (i, j), n = (p_i - p_j)/|p_i - p_j| (north when they coincide), d0 = |p_i - p_j|,
  D_ij = min_separation + margin_i + margin_j:
  ``n.(p_i(s) - p_j(s)) - D_ij >= exp(-rate s) (d0 - D_ij)``. As n.x <= |x| this bounds
  the true predicted distance from below;
* obstacle: q the nearest surface point, m the outward unit normal at it, d0 the signed
  distance, R_i = radius + margin_i + obstacle_margin:
  ``m.(p_i(s) - q) - R_i >= exp(-rate s) (d0 - R_i)``. A convex obstacle lies entirely
  behind its tangent plane at q, so this bounds the true distance from below;
* fixed vehicle k (outside the formation, not controlled): a point obstacle at its centre
  with R = min_separation + radius_k + margin_i; the active vehicle takes the whole cut;
* fence: each face is a plane the vehicle keeps margin_i inside of, in the same form.

Velocity limits are hard: ``|u_xy . d| <= v_max`` for d at 0, 45, 90 and 135 degrees (an
octagon around the v_max disk) and ``|u_z| <= v_max``. Every barrier constraint has its
own non-negative slack, penalised far above the command change (linearly, 100 times the
unit weight of the change, plus quadratically at 1e4: an exact penalty, so the slack is
zero whenever the constraints can be met and no multiplier exceeds that weight), so the
programme is always feasible.

What is guaranteed, and under which assumptions
-----------------------------------------------
If, at a tick, no constraint needs slack (``CbfReport.infeasible == 0``), then at every
sampled look-ahead instant s, for every candidate pair

    |true p_i(s) - true p_j(s)|  >=  min_separation + exp(-rate s) (d0 - D_ij),

for every candidate obstacle ``true distance >= radius + obstacle_margin + exp(-rate s)
(d0 - R_i)``, likewise for fixed vehicles, and every vehicle stays inside the fence; so a
clearance that is not negative now is not negative at s, and one that is negative (a pair
already too close) is required to shrink in magnitude. This holds provided:

1. the vehicle follows the velocity setpoint as the model given, the first-order lag of
   ``tau`` or PX4's PID with the gains and drag given (no acceleration or tilt limit
   reached, no wind, no downwash), from the predicted state p, v and, for the PID, the
   estimated integrator I (an error of the estimate moves p(s) by gamma(s) times it,
   ~s^2 / (2 (1 + D)), and is not covered unless the margins allow for it);
2. the true position of vehicle i at each instant is within ``margin_i`` of the one the
   model predicts from p, v and u (the margins are added to every clearance); nothing
   else about the prediction error is covered;
3. the command is held constant over the look-ahead. The filter runs every tick, so only
   the first instant (one tick ahead) is actually flown with this command; the later ones
   make the filter act while the lag still leaves time to;
4. obstacles are convex (for a non-convex one the tangent plane at the nearest point does
   not bound the distance) and static; fixed vehicles stay inside their radius;
5. the speeds stay within the bounds used to prune: a pair, obstacle or face is left out
   only when no command within the limits (and no u_nom given) can break its constraint
   (for the PID, with the largest |alpha_k|, |gamma_k| and beta_k over the axes times the
   relative speed, integrator and command, an upper bound of each term).

Applied every tick with the first instant equal to the control period, and with no tick
needing slack, 1-5 give by induction a clearance that is never negative at the tick
instants. Only the sampled instants are checked: between two of them, s1 < s2, the
linearised clearance can fall below the straight line between its sampled values by at
most ``(s2 - s1)^2 / 8`` times the largest relative acceleration along n the model
gives over [s1, s2]. For the lag, c0 + a(s) alpha + b(s) beta (alpha = n.(v_i - v_j),
beta = n.(u_i - u_j)) has second derivative (beta - alpha) exp(-s / tau) / tau, so the
bound is ``(s2 - s1)^2 |beta - alpha| / (8 tau)`` (2.5 mm between 0 and one 0.05 s tick,
tau = 0.25 s, |beta - alpha| = 2 m/s). For the PID model the acceleration of an axis is
r_v(s) (v - u) + r_I(s) (I - d u) with (r_v, r_I) the first row of M exp(M s)
(``commander.response``); for PX4's default gains and drag 0.35 or 1 /s both |r_v| and
|r_I| are largest at s = 0 over the whole default look-ahead (checked on 0..0.3 s), so
the bound is ``(s2 - s1)^2 ((P + d) |n.((u - v)_i - (u - v)_j)| + |n.((I - d u)_i - (I -
d u)_j)|) / (8 (1 + D))`` with the largest P, d, 1 / (1 + D) of the axes: 1.3 mm (xy) and
2.9 mm (z) over one 0.05 s tick at drag 0.35 for a relative |u - v| of 2 m/s and an
integrator 2 d m/s^2 off its equilibrium; for other gains (an underdamped loop) it is not
checked. Nothing is claimed beyond the last instant.

A constraint violated by more than 1e-4 m at the returned command voids the guarantee for
that tick and is counted (``CbfReport.infeasible``); the counts are computed from the
returned command, not from the solver's slack. This happens when a pair is already closer
than D_ij, or closing faster than the velocity loop lets it stop (at one tick ahead, b(dt)
is only ~dt^2 / (2 tau) for the lag, ~P dt^2 / (2 (1 + D)) for the PID, so the command
has almost no effect there), or when the velocity limits
cannot meet every constraint at once. The command then still pushes apart as hard as the
limits allow, and nothing is promised. Constraints no command within the limits could
meet are taken out of the programme and become a push along their direction (their exact
penalty at a lower weight), so that they do not make the ones that can be met give way.

Solving: candidates are found with a k-d tree over the active vehicles, so the work follows
the number of close pairs. When every candidate constraint already holds at u_nom (most
ticks) u_nom is returned unchanged and nothing is solved. For the lag model without fixed
vehicles and up to ``_KERNEL_VEHICLES`` active vehicles, that check is first made by a
compiled kernel (``commander.avoid_kernels.cbf_fast_kernel``) that visits every pair and
computes each candidate row's value as the code below does, without building the rows;
only when some row fails (or the kernel meets a case it leaves to this code) are the rows
built here. Otherwise OSQP solves the
programme over the constraints violated at u_nom (and those a small correction could
break), first without slack (smaller, and exact when feasible) and, only if that fails,
with it; the solution is checked against every candidate, and any it violates are added
for another round; when it meets them all it is the optimum of the whole programme. OSQP's
iterations are capped to bound the tick (``_OSQP_SETTINGS``, ``max_iter``); a programme
stopped early is still verified and counted as above.

Time budget
-----------
A dense crowd can need thousands of iterations per programme (N = 1000 vehicles closing
at 0.55 m spacing: seconds). ``time_budget`` [s] bounds the wall time of the programmes of
one call: each OSQP call is given what is left of it as its run time limit (its set-up
included), no programme is started once it is spent, and the first is always started.
When the budget stops the filter (``CbfReport.budget_exhausted``) the command is the last
programme's answer as OSQP left it (ADMM's iterate, put within the velocity limits; u_nom
where it is not finite), verified against every candidate row like any other: the rows it
breaks are counted in ``CbfReport.infeasible`` and void the guarantee for that tick. The
budget does not bound the work before the programme (finding the rows, a few ms at
N = 1000). A budget that is hit makes the command depend on the machine's speed, so runs
are no longer reproducible bit for bit; ``max_iter`` is the deterministic bound.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.spatial import cKDTree

from commander import avoid_kernels
from commander.obstacles import ObstacleSet, Shape, as_obstacle_set, norm
from commander.response import ResponseModel, lag_coefficients

__all__ = ["CbfReport", "cbf_filter", "lag_coefficients"]

_TINY = 1e-12
_HOLD_TOL = 1e-10
"""A constraint holds at u when its value is at least -this [m] (floating-point noise)."""
_CHANGE_TOL = 1e-6
"""A command is changed when any component moved by more than this [m/s]."""
_SLACK_TOL = 1e-4
"""A constraint needs slack (the guarantee is void) beyond this violation [m]."""
_ACTIVE_TOL = 1e-6
"""A constraint is active (binding) within this distance of its bound [m]."""
_SLACK_LINEAR = 1e2
"""Linear (exact) penalty of the slack of a normalised row, relative to the unit weight of
the command change (both in m/s): no slack while the rows can be met."""
_SLACK_QUADRATIC = 1e4
"""Quadratic penalty of the slack, relative to the command change: keeps the programme
strictly convex and, with the hopeless rows taken out, converges in fewest iterations."""
_PUSH = 10.0
"""Linear weight of a row no admissible command can meet (below the slack's, so that rows
that can be met are not given up for it)."""
_OCTAGON = np.array([[1.0, 0.0], [np.sqrt(0.5), np.sqrt(0.5)], [0.0, 1.0],
                     [-np.sqrt(0.5), np.sqrt(0.5)]])
"""Directions d of the horizontal speed limits |u_xy . d| <= v_max, (4, 2)."""
_VERTICES = np.stack([np.cos(np.pi / 8 + np.arange(8) * np.pi / 4),
                      np.sin(np.pi / 8 + np.arange(8) * np.pi / 4)], -1) / np.cos(np.pi / 8)
"""Vertices of the octagon of the horizontal limits, per unit of v_max, (8, 2)."""
_SPEED_BOUND = float(np.sqrt(1.0 / np.cos(np.pi / 8.0) ** 2 + 1.0))
"""Largest |u| / v_max inside the octagon-by-box velocity limits."""
_NORTH = np.array([1.0, 0.0, 0.0])
_ROUNDS = 20
"""Most working-set rounds (programmes) per call; each adds the rows the last one broke."""
_HARD_FIRST = True
"""Try the programme without slack first (smaller, and exact when it is feasible, as on
most ticks); only if OSQP does not solve it, solve the one with slack."""
_PREFETCH = 1.0
"""The first round also takes the rows that a change of the relative command by less than
this could break [m/s] (fewer rounds; the answer is the same)."""
_OSQP_SETTINGS = {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": True,
                  "max_iter": 4000, "rho": 0.4, "check_termination": 10}
"""Tight tolerances and polishing (the active set solved exactly once ADMM has found it);
rho and the termination check interval as measured fastest on dense swarms (half the
iterations of OSQP's defaults). Feasible programmes take ~30-60 iterations; ones where
many coupled rows need slack can take thousands, so the count is capped to bound the tick:
the result is then verified and counted like any other (``CbfReport.status`` says OSQP
stopped early)."""

_TIME_LIMIT_STATUS = "run time limit reached"
"""OSQP's status when its run time limit (``time_limit``) stopped it."""
_MIN_TIME_LIMIT = 1e-4
"""[s] The run time limit given to a programme started with (almost) no budget left (0
would mean none to OSQP)."""

Fixed = tuple[np.ndarray, np.ndarray]
Fence = tuple[Sequence[float], Sequence[float]]


@dataclass
class CbfReport:
    """What the filter did in one call."""

    interventions: int = 0
    """Vehicles whose command changed by more than 1e-6 m/s."""
    constraints: int = 0
    """Candidate barrier constraints (one per pair, obstacle, fixed vehicle or fence face
    and look-ahead instant)."""
    active_constraints: int = 0
    """Candidate constraints binding (within 1e-6 m) or violated at the returned command."""
    qp_solved: bool = False
    """True when a programme was solved (the fast path did not apply)."""
    infeasible: int = 0
    """Constraints violated by more than 1e-4 m at the returned command: the guarantee is
    void for them this tick."""
    min_predicted_gap: float = float("inf")
    """Smallest certified clearance over the candidate constraints at the returned command
    [m] (the linearised lower bound h(s) of the module docstring; inf without candidates)."""
    qp_vehicles: int = 0
    """Vehicles in the last programme solved (0 on the fast path)."""
    qp_rounds: int = 0
    """Programmes solved: one per working-set round (each adds the rows the previous one
    broke), two in a round where the programme without slack could not be solved."""
    status: str = "fast path"
    """OSQP's status, or 'fast path' / 'no candidates'."""
    budget_exhausted: bool = False
    """The time budget stopped the filter: OSQP reached its run time limit, or a programme
    was not started for want of time (module doc, Time budget)."""
    changed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    """(N,) bool: the vehicles counted in ``interventions``."""


@functools.lru_cache(maxsize=32)
def _instants(lookahead: tuple[float, ...], tau: float, rate: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a(s), b(s) and exp(-rate s) at the distinct look-ahead instants s, ascending, each
    (S,) (read-only: the same few are asked for every tick)."""
    s = np.unique(np.asarray(lookahead, dtype=float))
    if s.size == 0 or s[0] <= 0.0 or rate <= 0.0:
        raise ValueError(f"lookahead must be > 0 and rate > 0 (got {lookahead}, {rate})")
    a, b = lag_coefficients(s, tau)
    out = (a, b, np.exp(-rate * s))
    for x in out:
        x.flags.writeable = False
    return out


@dataclass(frozen=True)
class _Model:
    """The look-ahead coefficients of a vehicle model at the distinct instants s (S,),
    ascending: ``a`` (S,), ``b`` (S,), ``decay`` (S,) = exp(-rate s). For the lag
    (``axes`` False) a and b are the lag's own. Otherwise ``alpha``, ``gamma``, ``beta``
    (S, 3) per axis; b = the smallest beta over the axes (the rows are divided by it) and
    ``ratio`` (S, 3) = beta / b >= 1, the coefficient of each axis of the command in a
    divided row; for the pruning reach a = max |alpha|, ``g`` = max |gamma| and ``bmax``
    = max beta over the axes (S,)."""

    a: np.ndarray
    b: np.ndarray
    decay: np.ndarray
    alpha: np.ndarray | None = None
    gamma: np.ndarray | None = None
    ratio: np.ndarray | None = None
    g: np.ndarray | None = None
    bmax: np.ndarray | None = None

    @property
    def axes(self) -> bool:
        """The coefficients differ per axis (the PX4 model)."""
        return self.alpha is not None


@functools.lru_cache(maxsize=32)
def _model_instants(lookahead: tuple[float, ...], model: ResponseModel | float, rate: float
                    ) -> _Model:
    """The ``_Model`` of ``model`` at the look-ahead instants (cached; read-only arrays);
    a float is the lag of that time constant (a cheaper cache key than the model)."""
    if isinstance(model, float):
        return _Model(*_instants(lookahead, model, rate))
    if model.is_lag:
        return _Model(*_instants(lookahead, model.tau, rate))
    _, _, decay = _instants(lookahead, 0.0, rate)  # the checks, and exp(-rate s)
    s = np.unique(np.asarray(lookahead, dtype=float))
    alpha, gamma, beta = model.coefficients(s)
    b = beta.min(axis=1)
    if not np.all(b > 0.0):
        raise ValueError(f"the vehicle model's command coefficient is not > 0 at {lookahead}")
    out = _Model(np.abs(alpha).max(axis=1), b, decay, alpha, gamma, beta / b[:, None],
                 np.abs(gamma).max(axis=1), beta.max(axis=1))
    for x in (out.a, out.b, out.ratio, out.g, out.bmax):
        x.flags.writeable = False
    return out


@dataclass
class _Rows:
    """Base barrier constraints ``n.(p_i(s) - p_j(s)) - h0 - n.(p_i - p_j) >= (exp(-rate s)
    - 1) h0`` with p_j absent (a fixed point) where j = -1: vehicle i (K,), j (K,), unit
    direction n (K, 3), clearance now h0 (K,) [m], and the velocity along n, n.(v_i - v_j)
    (K,) [m/s]."""

    i: np.ndarray
    j: np.ndarray
    n: np.ndarray
    h0: np.ndarray
    vn: np.ndarray

    @staticmethod
    def concat(parts: list[_Rows]) -> _Rows:
        parts = [r for r in parts if r.i.size]
        if not parts:
            return _Rows(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)), np.zeros(0),
                         np.zeros(0))
        if len(parts) == 1:
            return parts[0]
        return _Rows(*(np.concatenate([getattr(r, k) for r in parts])
                       for k in ("i", "j", "n", "h0", "vn")))


_PRUNE_SLACK = 1e-6
"""[m] Obstacle rows are first pruned on the signed distance, which equals the row's
clearance m.(p - q) up to rounding (~1e-12 m); this slack keeps every row the exact test
keeps, so the candidates are the same as without the first pruning."""


def _unit(x: np.ndarray, d: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rows of x (K, 3) as unit vectors (north for a zero row) and their norms (K,) (d:
    the norms, if already computed)."""
    d = norm(x) if d is None else d
    if not np.count_nonzero(~(d > _TINY)):  # the usual case: no zero row
        return x / d[:, None], d
    ok = d > _TINY
    u = np.where(ok[:, None], x / np.where(ok, d, 1.0)[:, None], _NORTH)
    return u, d


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row-wise dot product of x, y (K, 3), (K,)."""
    return np.add.reduce(x * y, axis=-1)


class _Reach:
    """Largest clearance h0 [m] at which a constraint can still be violated by some
    admissible command: max over s of (a(s) speed + g(s) integrator + free b(s) v_reach)
    / (1 - exp(-rate s)).

    Built from a(s), b(s), exp(-rate s) (S,), v_reach [m/s] and, for a model with an
    integrator, g(s) (S,) (None: none); called with speed (K,) the present (relative)
    speed [m/s], free, the vehicles with a command in the row (1, 2), and integ (K,) the
    (relative) integrator's magnitude [m/s^2] (ignored without g). With per-axis
    coefficients a, g, b are their largest magnitudes over the axes, so that each term
    bounds its part of the row (|sum_k c_k n_k x_k| <= max_k |c_k| |x|).
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, decay: np.ndarray, v_reach: float,
                 g: np.ndarray | None = None):
        self._a = a[:, None]
        self._g = None if g is None else g[:, None]
        self._push = {free: free * b[:, None] * v_reach for free in (1, 2)}
        self._den = (1.0 - decay)[:, None]
        # The same numbers as Python floats, for one speed at a time (the same IEEE
        # operations, so the same result as the array form).
        self._terms = {free: tuple(zip(a.tolist(), self._push[free][:, 0].tolist(),
                                       self._den[:, 0].tolist(), strict=True))
                       for free in (1, 2)}
        self._gs = None if g is None else g.tolist()
        self.lag = g is None
        """No integrator term (the lag model)."""
        self.flat = (np.ascontiguousarray(a), self._push[2][:, 0].copy(),
                     self._den[:, 0].copy())
        """a(s), the push of two free vehicles and the denominator, (S,) each (the
        compiled pair rows')."""

    def __call__(self, speed: np.ndarray, free: int, integ: np.ndarray | None = None
                 ) -> np.ndarray:
        if self._g is None or integ is None:
            each = (self._a * speed + self._push[free]) / self._den  # (S, K)
        else:
            each = (self._a * speed + self._g * integ + self._push[free]) / self._den
        out = each[0]
        for row in each[1:]:  # the few instants: cheaper than a reduction
            out = np.maximum(out, row)
        return out

    def one(self, speed: float, free: int, integ: float = 0.0) -> float:
        """The reach at a single speed [m/s] (``float(self(np.array([speed]), free)[0])``)."""
        if self._gs is None or not integ:
            return max((a * speed + push) / den for a, push, den in self._terms[free])
        return max((a * speed + g * integ + push) / den
                   for (a, push, den), g in zip(self._terms[free], self._gs, strict=True))


@functools.lru_cache(maxsize=32)
def _reach_of(lookahead: tuple[float, ...], model: ResponseModel | float, rate: float,
              v_reach: float) -> _Reach:
    """The ``_Reach`` of the look-ahead instants (the same few every tick)."""
    m = _model_instants(lookahead, model, rate)
    if not m.axes:
        return _Reach(m.a, m.b, m.decay, v_reach)
    return _Reach(m.a, m.bmax, m.decay, v_reach, m.g)


def _pair_rows(p: np.ndarray, v: np.ndarray, idx: np.ndarray, margin: np.ndarray,
               min_separation: float, reach: _Reach, prune: bool,
               speed: np.ndarray | None = None, integ: np.ndarray | None = None) -> _Rows:
    """Candidate pair constraints among the active vehicles ``idx`` (ascending); speed
    (A,) their speeds [m/s] (None: computed); integ (N, 3) the integrators [m/s^2] the
    reach allows for (None: none)."""
    if idx.size < 2:
        return _Rows.concat([])
    every = idx.size == p.shape[0]  # then idx is 0..N-1
    if prune:
        top = float((norm(v[idx]) if speed is None else speed).max())
        itop = 0.0 if integ is None else float(norm(integ[idx]).max())
        r = (min_separation + 2.0 * float((margin if every else margin[idx]).max())
             + reach.one(2.0 * top, 2, 2.0 * itop))
        pairs = cKDTree(p if every else p[idx]).query_pairs(r, output_type="ndarray")
        if pairs.size == 0:
            return _Rows.concat([])
        ij = pairs.T if every else idx[pairs.T]  # (2, E)
    else:  # every pair
        ij = idx[np.array(np.triu_indices(idx.size, 1))]
    i, j = ij
    if prune and integ is None and reach.lag and avoid_kernels.ACCEL:
        e = i.size  # the same rows, in the tree's order, compiled
        nrm, h0, vn, keep = np.empty((e, 3)), np.empty(e), np.empty(e), np.empty(e, np.int64)
        m = avoid_kernels.pair_rows_kernel(p, v, i, j, margin, float(min_separation),
                                           *reach.flat, nrm, h0, vn, keep)
        if m == 0:
            return _Rows.concat([])
        if m < e:
            keep = keep[:m]
            return _Rows(i[keep], j[keep], nrm[:m], h0[:m], vn[:m])
        return _Rows(i, j, nrm, h0, vn)
    pv = np.concatenate([p, v], axis=1)  # (N, 6): one gather for both differences
    xv = pv[i] - pv[j]  # (E, 6) p_i - p_j, v_i - v_j
    dist = norm(xv.reshape(-1, 2, 3))  # (E, 2) |p_i - p_j|, |v_i - v_j|
    d0 = dist[:, 0]
    h0 = d0 - (min_separation + margin[i] + margin[j])
    if prune:
        di = None if integ is None else norm(integ[i] - integ[j])
        keep = (h0 <= reach(dist[:, 1], 2, di)).nonzero()[0]
        if keep.size == 0:
            return _Rows.concat([])
        if keep.size < i.size:
            ij, xv, d0, h0 = ij[:, keep], xv[keep], d0[keep], h0[keep]
            i, j = ij
    n, _ = _unit(xv[:, :3], d0)
    return _Rows(i, j, n, h0, _dot(n, xv[:, 3:]))


def _point_rows(p: np.ndarray, v: np.ndarray, i: np.ndarray, q: np.ndarray, m: np.ndarray,
                clearance: np.ndarray, limit: np.ndarray | None) -> _Rows:
    """Half-space constraints m.(p_i(s) - q) >= clearance + ..., i (K,), q, m (K, 3);
    ``limit`` (K,) the reach of each row's vehicle [m] (rows beyond it are left out), or
    None to keep every row."""
    h0 = _dot(p[i] - q, m) - clearance
    if limit is not None and i.size:
        keep = np.flatnonzero(h0 <= limit)
        if keep.size < i.size:
            i, m, h0 = i[keep], m[keep], h0[keep]
    return _Rows(i, np.full(i.size, -1), m, h0, _dot(m, v[i]))


def _vehicle_reach(v: np.ndarray, idx: np.ndarray, reach: _Reach,
                   integ: np.ndarray | None = None) -> np.ndarray:
    """Reach of one half-space row of each active vehicle ``idx``, (A,) [m]; integ (N, 3)
    the integrators (None: none)."""
    return reach(norm(v[idx]), 1, None if integ is None else norm(integ[idx]))


def _obstacle_rows(p: np.ndarray, v: np.ndarray, idx: np.ndarray, margin: np.ndarray,
                   obstacles: ObstacleSet, clearance: float, reach: _Reach,
                   prune: bool, limit: np.ndarray | None = None,
                   integ: np.ndarray | None = None) -> _Rows:
    """Tangent-plane constraints of the active vehicles ``idx`` against every obstacle;
    limit (A,) ``_vehicle_reach`` (None: computed)."""
    dist, near = obstacles.distance(p[idx])  # (A, K), (A, K, 3)
    clr = clearance + margin[idx]  # (A,)
    if prune:  # (vehicle, obstacle) pairs that can be in reach, vehicle-major
        limit = _vehicle_reach(v, idx, reach, integ) if limit is None else limit  # (A,)
        va, k = np.nonzero(dist - clr[:, None] <= (limit + _PRUNE_SLACK)[:, None])
        if va.size == 0:
            return _Rows.concat([])
    else:
        va, k = np.divmod(np.arange(dist.size), dist.shape[1])
    i, d0, q = idx[va], dist[va, k], near[va, k]
    m, length = _unit(p[i] - q)
    m = m * np.where(d0 < 0.0, -1.0, 1.0)[:, None]  # outward: towards p outside, away inside
    flat = length <= 1e-9
    if np.any(flat):  # on the surface: the normal from the signed distance's gradient
        m[flat] = _gradient(obstacles, p[i[flat]], k[flat])
    return _point_rows(p, v, i, q, m, clr[va], limit[va] if prune else None)


def _gradient(obstacles: ObstacleSet, pts: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Unit gradient of the signed distance to obstacle k (F,) at points pts (F, 3)."""
    h = 1e-6
    steps = np.concatenate([np.eye(3), -np.eye(3)]) * h  # (6, 3)
    d, _ = obstacles.distance(pts[:, None, :] + steps[None, :, :])  # (F, 6, K)
    dk = np.take_along_axis(d, k[:, None, None], axis=-1)[..., 0]  # (F, 6)
    g, _ = _unit(dk[:, :3] - dk[:, 3:])
    return g


def _fixed_rows(p: np.ndarray, v: np.ndarray, idx: np.ndarray, margin: np.ndarray,
                fixed: Fixed, min_separation: float, reach: _Reach, prune: bool,
                limit: np.ndarray | None = None, integ: np.ndarray | None = None) -> _Rows:
    """Constraints of the active vehicles ``idx`` against the fixed points; limit (A,)
    ``_vehicle_reach`` (None: computed)."""
    centres = np.asarray(fixed[0], dtype=float).reshape(-1, 3)  # (M, 3)
    radii = np.asarray(fixed[1], dtype=float).reshape(-1)  # (M,)
    if prune:
        speed = float(norm(v[idx]).max())
        itop = 0.0 if integ is None else float(norm(integ[idx]).max())
        r = (min_separation + radii + float(margin[idx].max())
             + reach.one(speed, 1, itop))
        near = cKDTree(p[idx]).query_ball_point(centres, r)
        counts = np.array([len(x) for x in near], dtype=int)
        if not counts.any():
            return _Rows.concat([])
        k = np.repeat(np.arange(centres.shape[0]), counts)
        local = np.concatenate([np.asarray(x, dtype=int) for x in near])
        limit = (_vehicle_reach(v, idx, reach, integ) if limit is None else limit)[local]
        i = idx[local]
    else:
        k = np.tile(np.arange(centres.shape[0]), idx.size)
        i = np.repeat(idx, centres.shape[0])
        limit = None
    m, _ = _unit(p[i] - centres[k])
    return _point_rows(p, v, i, centres[k], m, min_separation + radii[k] + margin[i], limit)


_FENCE_NORMALS = np.concatenate([np.eye(3), -np.eye(3)])
"""Normals of the six fence faces, pointing into the box, (6, 3): lo faces, then hi."""


def _fence_rows(p: np.ndarray, v: np.ndarray, idx: np.ndarray, margin: np.ndarray,
                fence: Fence, reach: _Reach, prune: bool,
                limit: np.ndarray | None = None, integ: np.ndarray | None = None) -> _Rows:
    """Constraints keeping the active vehicles ``idx`` margin_i inside each fence face;
    limit (A,) ``_vehicle_reach`` (None: computed)."""
    if prune and avoid_kernels.ACCEL:  # the same rows in the same order, compiled
        limit = _vehicle_reach(v, idx, reach, integ) if limit is None else limit
        a = idx.size
        i, f = np.empty(6 * a, dtype=np.int64), np.empty(6 * a, dtype=np.int64)
        h0, vn = np.empty(6 * a), np.empty(6 * a)
        m = avoid_kernels.fence_rows_kernel(p, v, idx, margin, _fence_array(fence),
                                            _FENCE_NORMALS, limit, i, f, h0, vn)
        if m == 0:
            return _Rows.concat([])
        return _Rows(i[:m], np.full(m, -1), _FENCE_NORMALS[f[:m]], h0[:m], vn[:m])
    lo, hi = np.asarray(fence[0], dtype=float), np.asarray(fence[1], dtype=float)
    points = np.repeat(np.stack([lo, hi]), 3, axis=0)  # (6, 3) a point on each face
    h0 = (np.add.reduce((p[idx][:, None, :] - points) * _FENCE_NORMALS, axis=-1)
          - margin[idx][:, None])  # (A, 6)
    if prune:  # vehicle-major, face-minor, as every row
        limit = _vehicle_reach(v, idx, reach, integ) if limit is None else limit
        va, f = np.nonzero(h0 <= limit[:, None])
        if va.size == 0:
            return _Rows.concat([])
    else:
        va, f = np.divmod(np.arange(h0.size), 6)
    i, n = idx[va], _FENCE_NORMALS[f]
    return _Rows(i, np.full(i.size, -1), n, h0[va, f], _dot(n, v[i]))


def cbf_filter(
    p: np.ndarray,
    v: np.ndarray,
    u_nom: np.ndarray,
    *,
    active: np.ndarray | None = None,
    tau: float = 0.25,
    lookahead: Sequence[float] = (0.05, 0.3),
    rate: float = 5.0,
    min_separation: float = 0.5,
    margin: np.ndarray | None = None,
    v_max: float = 1.0,
    obstacles: ObstacleSet | Sequence[Shape] | None = None,
    radius: float = 0.25,
    obstacle_margin: float = 0.05,
    fixed: Fixed | None = None,
    geofence: Fence | None = None,
    prune: bool = True,
    max_iter: int | None = None,
    time_budget: float | None = None,
    model: ResponseModel | None = None,
    integrator: np.ndarray | None = None,
) -> tuple[np.ndarray, CbfReport]:
    """The command closest to ``u_nom`` that meets every barrier constraint (module doc).

    p (N, 3) [m, NED] and v (N, 3) [m/s]: predicted position and velocity when the command
    takes effect; u_nom (N, 3) [m/s] the nominal command, expected inside the velocity
    limits (the controller's blend saturates it to |u| <= v_max); active (N,) bool (None:
    all); tau the velocity-loop time constant [s]; lookahead the instants s > 0 at which
    the constraints are imposed [s]; rate the barrier's decay rate gamma [1/s], > 0;
    min_separation the centre distance kept between two vehicles [m]; margin (N,) bound of
    each vehicle's predicted-position error [m] (None: zeros); v_max [m/s]; obstacles
    convex shapes kept ``radius + margin_i + obstacle_margin`` [m] from a vehicle's centre;
    fixed (centres (M, 3) [m], radii (M,) [m]) vehicles that are not controlled; geofence
    (lo (3,), hi (3,)) [m, NED]. ``prune`` False checks every pair (for tests). max_iter:
    OSQP's iteration cap per programme (None: ``_OSQP_SETTINGS``'s); time_budget [s] the
    wall time the programmes of this call may take (None: no budget; module doc).
    model: how the vehicles follow a command (``commander.response``; None: the
    first-order lag of time constant ``tau``, which is then the only use of ``tau``);
    integrator (N, 3) [m/s^2]: each vehicle's estimated velocity-loop integrator at the
    instant the command takes effect, used by the PX4 model (None: zeros).

    Inactive vehicles get u = 0 and are not in any constraint. Returns (u (N, 3) [m/s],
    CbfReport); u is u_nom itself (values, not the object) when nothing needs a change.
    """
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    n_veh = p.shape[0]
    v = np.asarray(v, dtype=float).reshape(n_veh, 3)
    u = np.array(u_nom, dtype=float).reshape(n_veh, 3)
    mg = np.zeros(n_veh) if margin is None else np.asarray(margin, float).reshape(n_veh)
    if active is None:
        off = None
        idx = np.arange(n_veh)
    else:
        on = np.asarray(active, bool).reshape(n_veh)
        off = ~on
        if np.count_nonzero(off):
            u[off] = 0.0
        idx = on.nonzero()[0]
    key = float(tau) if model is None else float(model.tau) if model.is_lag else model
    instants = (_lookahead_key(lookahead), key, float(rate))
    coef = _model_instants(*instants)
    a, b, decay = coef.a, coef.b, coef.decay
    integ = None  # (N, 3) the integrators, for a model that has them
    if coef.axes and integrator is not None:
        integ = np.asarray(integrator, dtype=float).reshape(n_veh, 3)
        if not np.count_nonzero(integ):
            integ = None
        elif off is not None:
            integ = np.where(off[:, None], 0.0, integ)
    report = CbfReport(changed=np.zeros(n_veh, dtype=bool), status="no candidates")
    if idx.size == 0:
        return u, report

    has_obstacles = obstacles is not None and len(obstacles) > 0
    has_fixed = fixed is not None and len(fixed[0]) > 0
    if (prune and not coef.axes and not has_fixed and idx.size <= _KERNEL_VEHICLES
            and avoid_kernels.ACCEL
            and _fast_check(p, v, u, idx, mg, v_max, min_separation, coef,
                            as_obstacle_set(obstacles) if has_obstacles else None,
                            radius + obstacle_margin, geofence, report)):
        return u, report

    speeds = norm(np.concatenate([u, v]) if off is None
                  else np.concatenate([u[idx], v[idx]]))  # (2A,) |u|, then |v|
    v_reach = max(_SPEED_BOUND * v_max, float(speeds[:idx.size].max()))
    reach = _reach_of(*instants, v_reach)
    speed = speeds[idx.size:]  # (A,)
    parts = [_pair_rows(p, v, idx, mg, min_separation, reach, prune, speed, integ)]
    limit = None  # (A,) = _vehicle_reach, for the half-space rows
    if prune and (has_obstacles or has_fixed or geofence is not None):
        limit = reach(speed, 1, None if integ is None else norm(integ[idx]))
    if has_obstacles:
        parts.append(_obstacle_rows(p, v, idx, mg, as_obstacle_set(obstacles),
                                    radius + obstacle_margin, reach, prune, limit, integ))
    if has_fixed:
        parts.append(_fixed_rows(p, v, idx, mg, fixed, min_separation, reach, prune, limit,
                                 integ))
    if geofence is not None:
        parts.append(_fence_rows(p, v, idx, mg, geofence, reach, prune, limit, integ))
    rows = _Rows.concat(parts)
    if rows.i.size == 0:
        return u, report

    # Every base row at every instant: b(s) n.(u_i - u_j) >= rhs, (S, K); with per-axis
    # coefficients b(s) sum_k ratio_k(s) n_k (u_i - u_j)_k >= rhs.
    zero = np.zeros((1, 3))
    if coef.axes:  # free drift sum_k n_k (alpha_k (v_i - v_j)_k + gamma_k (I_i - I_j)_k)
        ve = np.concatenate([v, zero])
        av = (rows.n * (ve[rows.i] - ve[rows.j])) @ coef.alpha.T  # (K, S)
        if integ is not None:
            ie = np.concatenate([integ, zero])
            av += (rows.n * (ie[rows.i] - ie[rows.j])) @ coef.gamma.T
        av = np.ascontiguousarray(av.T)  # (S, K)
        n_s = rows.n[None, :, :] * coef.ratio[:, None, :]  # (S, K, 3)
    else:
        av = a[:, None] * rows.vn  # (S, K) a(s) n.(v_i - v_j)
        n_s = None
    rhs = (decay - 1.0)[:, None] * rows.h0 - av
    report.constraints = rhs.size
    b_col = b[:, None]

    def along(uu: np.ndarray) -> np.ndarray:
        """n.(u_i - u_j) of every base row at the command uu (N, 3), (K,) [m/s]; with
        per-axis coefficients the ratio-weighted n_s(s).(u_i - u_j), (S, K)."""
        if n_s is None and avoid_kernels.ACCEL:  # the same products and sums, compiled
            out = np.empty(rows.i.size)
            avoid_kernels.along_kernel(rows.n, rows.i, rows.j, uu, out)
            return out
        ext = np.concatenate([uu, zero])  # u_j = 0 for the j = -1 of a fixed point
        if n_s is None:
            return _dot(rows.n, ext[rows.i] - ext[rows.j])
        return _dot(n_s, (ext[rows.i] - ext[rows.j])[None])

    def value(uu: np.ndarray) -> np.ndarray:
        """b(s) n.(u_i - u_j) - rhs of every row at the command uu (N, 3), (S, K) [m]."""
        return b_col * along(uu) - rhs

    nom = along(u)
    val = b_col * nom - rhs
    if not np.count_nonzero(~(val >= -_HOLD_TOL)):
        report.status = "fast path"
        _finish(report, val, rows, av, rhs)
        return u, report

    # Working set: the rows violated so far, and those a correction of _PREFETCH could
    # break. Solve over them, add the ones the solution violates, repeat (a few rounds at
    # most); a solution that meets every candidate row is the optimum of the whole
    # programme (dropping rows can only lower the optimum), so this is exact.
    work = val < b_col * _PREFETCH
    settings = _OSQP_SETTINGS if max_iter is None else {**_OSQP_SETTINGS,
                                                         "max_iter": int(max_iter)}
    deadline = None if time_budget is None else time.perf_counter() + time_budget
    out = u
    for k in range(_ROUNDS):
        new = (val < -_HOLD_TOL) & ~work if k else work
        if not np.count_nonzero(new) or (k and report.status != "solved"):
            break  # done, or OSQP ran out of iterations: more rows will not help
        if k and deadline is not None and time.perf_counter() >= deadline:
            report.budget_exhausted = True
            break
        work |= new
        out = _solve(u, rows, rhs, b, work, v_max, report, settings, deadline, nom,
                     coef.ratio)
        if off is not None:
            out[off] = 0.0
        val = value(out)
    delta = np.abs(out - u).max(axis=-1)
    changed = delta > _CHANGE_TOL
    report.interventions = int(np.count_nonzero(changed))
    if np.count_nonzero(delta > 0.0) > report.interventions:  # changes below the
        out = np.where(changed[:, None], out, u)  # tolerance are undone
        val = value(out)
    report.changed = changed
    _finish(report, val, rows, av, rhs)
    return out, report


_LOOKAHEAD: dict[tuple, tuple[float, ...]] = {}
"""The look-ahead tuples given, as tuples of floats (the cache key of their instants)."""


def _lookahead_key(lookahead: Sequence[float]) -> tuple[float, ...]:
    """``lookahead`` as a tuple of floats (remembered for the tuples a controller gives
    every tick)."""
    hashable = type(lookahead) is tuple
    if hashable:
        try:
            look = _LOOKAHEAD.get(lookahead)
        except TypeError:  # holds an array
            look, hashable = None, False
        if look is not None:
            return look
    look = tuple(np.asarray(lookahead, dtype=float).reshape(-1).tolist())
    if hashable and len(_LOOKAHEAD) < 64:
        _LOOKAHEAD[lookahead] = look
    return look

_KERNEL_VEHICLES = 128
"""Up to this many active vehicles the fast path is first checked by
``avoid_kernels.cbf_fast_kernel`` (it visits every pair: cheaper than the k-d tree for a
few dozen vehicles, dearer for hundreds)."""


def _fast_check(p: np.ndarray, v: np.ndarray, u: np.ndarray, idx: np.ndarray,
                mg: np.ndarray, v_max: float, min_separation: float, coef: _Model,
                obstacles: ObstacleSet | None, clearance: float, geofence: Fence | None,
                report: CbfReport) -> bool:
    """The fast path of ``cbf_filter`` (lag model, pruned rows, no fixed points) by the
    compiled kernel, which finds the reach and the candidate rows and checks them at u
    without building them. True: no row needs a change (or there are none) and
    ``report`` is filled as the numpy path fills it; False: a programme is needed, or the
    kernel left the call to the numpy path (a pair at the k-d tree's radius, a vehicle on
    a surface, a speed that is not finite, a zero minimum gap, whose sign would depend on
    the order of the rows)."""
    every = idx.size == p.shape[0]
    if obstacles is not None:
        dist, near = obstacles.distance(p if every else p[idx])
    else:
        dist, near = np.zeros((idx.size, 0)), np.zeros((idx.size, 0, 3))
    acc = np.empty(5)
    if not avoid_kernels.cbf_fast_kernel(
            p, v, u, idx, mg, _SPEED_BOUND * v_max, float(min_separation), float(clearance),
            np.ascontiguousarray(dist), np.ascontiguousarray(near), _fence_array(geofence),
            coef.a, coef.b, coef.decay, acc):
        return False
    violated, active, infeasible, gap, rows = acc.tolist()
    if violated or gap == 0.0:
        return False
    fast_report(report, rows, active, infeasible, gap, coef)
    return True


def fast_report(report: CbfReport, rows: float, active: float, infeasible: float,
                gap: float, coef: _Model) -> None:
    """Fill ``report`` as the numpy path does when the fast check passed: its candidate
    rows (none: ``report`` stays as it is), the active and infeasible ones and the least
    predicted gap, as the check's kernel counted them."""
    if rows:
        report.status = "fast path"
        report.constraints = int(rows) * coef.a.size
        report.active_constraints = int(active)
        report.infeasible = int(infeasible)
        report.min_predicted_gap = gap


def _fence_array(geofence: Fence | None) -> np.ndarray:
    """The fence as the kernel reads it: (2, 3) lo, hi, or (0, 3) without one."""
    if geofence is None:
        return _NO_FENCE
    try:
        return _fence_cached(geofence)
    except TypeError:  # not hashable (arrays)
        return np.array([np.asarray(geofence[0], dtype=float),
                         np.asarray(geofence[1], dtype=float)])


@functools.lru_cache(maxsize=16)
def _fence_cached(geofence: Fence) -> np.ndarray:
    out = np.array([np.asarray(geofence[0], dtype=float), np.asarray(geofence[1], dtype=float)])
    _frozen(out)
    return out


_NO_FENCE = np.zeros((0, 3))


@dataclass
class _Csc:
    """A compressed-sparse-column matrix as OSQP's extension reads it (scipy's attribute
    names; building a scipy matrix costs more than solving a small programme)."""

    shape: tuple[int, int]
    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray

    @property
    def nnz(self) -> int:
        return int(self.data.size)

    def scipy(self) -> sp.csc_matrix:
        return sp.csc_matrix((self.data, self.indices, self.indptr), shape=self.shape)


def _frozen(*arrays: np.ndarray) -> None:
    """Make cached arrays read-only (they are shared by every call)."""
    for x in arrays:
        x.flags.writeable = False


@functools.lru_cache(maxsize=64)
def _cost_matrix(q_n: int, ns: int) -> tuple[_Csc, object]:
    """P of the programme over du (Q, 3) and ns slacks: 2 on du's diagonal, 2e4 on the
    slacks'; and its OSQP form (None without the compiled extension). Cached: it depends
    on the sizes only, and OSQP copies its matrices at set-up."""
    nv = 3 * q_n + ns
    diag = np.concatenate([np.full(3 * q_n, 2.0), np.full(ns, 2.0 * _SLACK_QUADRATIC)])
    P = _Csc((nv, nv), diag, np.arange(nv, dtype=np.int32), np.arange(nv + 1, dtype=np.int32))
    _frozen(P.data, P.indices, P.indptr)
    ext = getattr(osqp, "ext_builtin", None)
    try:
        native = ext.CSC(P)
    except (AttributeError, TypeError, ValueError):
        native = None
    return P, native


_LIMIT_COLUMN = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2])
"""Column (x, y, z of du_q) of each of a vehicle's 9 velocity-limit entries."""
_LIMIT_BACK = np.array([4, 3, 2, 1, 4, 3, 2, 1, 1])
"""Place of each limit entry counted back from the end of its column (the limit rows come
after every barrier row, so they close each column)."""
_LIMIT_COUNT = np.array([4, 4, 1])
"""Limit entries in the x, y, z column of a vehicle: the octagon's 4 rows twice, the box."""


@functools.lru_cache(maxsize=64)
def _limit_entries(q_n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The velocity-limit entries of A for Q vehicles, 9 per vehicle: the index into
    indptr of the end of each entry's column (9Q,), its place counted back from there
    (9Q,), its row counted from the first limit row (9Q,) and its value (9Q,). Vehicle q
    has octagon rows 4q..4q+3 (on du_qx, du_qy) and box row 4Q + q (on du_qz)."""
    qv = np.arange(q_n)[:, None]
    end = (3 * qv + _LIMIT_COLUMN + 1).reshape(-1)
    back = np.tile(_LIMIT_BACK, q_n)
    row = np.concatenate([4 * qv + np.arange(4), 4 * qv + np.arange(4), 4 * q_n + qv],
                         axis=1).reshape(-1)
    value = np.tile(np.concatenate([_OCTAGON[:, 0], _OCTAGON[:, 1], [1.0]]), q_n)
    out = (end, back, row, value)
    _frozen(*out)
    return out


class _Programme:
    """The programme over one working set, laid out once for both of its forms (without
    and with slack): variables du (Q, 3) of the vehicles in the rows, vehicle-major, then
    (with slack) one slack per row (C,); rows: the C barrier rows ``n.(du_i - du_j) [+
    slack] >= lower_bar`` [m/s], (with slack) the C rows ``slack >= 0``, then the velocity
    limits on u_nom + du, 4 octagon rows per vehicle and Q box rows.

    A is built in CSC order directly: a vehicle's three columns hold the same barrier rows
    (ascending) followed by its limit entries; the slack columns come last, two entries
    each. Its entries (explicit zeros included) and their order are those of the (row,
    column, value) triplets sorted column-major, so OSQP is given the same matrix
    (``tests/test_cbf_programme.py`` holds the two together)."""

    def __init__(self, slot: np.ndarray, ri: np.ndarray, rj: np.ndarray, nrm: np.ndarray,
                 pair: np.ndarray, lower_bar: np.ndarray, push: np.ndarray, un: np.ndarray,
                 v_max: float):
        q_n, C = un.shape[0], lower_bar.size
        self.q_n, self.C = q_n, C
        # Barrier entries: +n on du_i of every row, -n on du_j of the pair rows, sorted by
        # (vehicle, row) - the order of the rows within each of the vehicle's columns.
        if avoid_kernels.ACCEL:  # the same entries in the same places, compiled
            nnz = np.empty(3 * q_n + 1, dtype=np.int64)
            size = 9 * q_n + 3 * (C + int(np.count_nonzero(pair)))
            self.data = np.empty(size)
            self.indices = np.empty(size, dtype=np.int32)
            avoid_kernels.programme_kernel(slot, ri, rj, np.ascontiguousarray(nrm), q_n, nnz,
                                           self.data, self.indices)
            self.indptr = nnz.astype(np.int32)
        else:
            rp = pair.nonzero()[0]
            key = np.concatenate([slot[ri] * C + np.arange(C), slot[rj[rp]] * C + rp])
            order = key.argsort(kind="stable")
            key = key[order]
            veh = key // max(C, 1)
            deg = np.bincount(veh, minlength=q_n)  # (Q,) barrier rows of each vehicle
            nnz = np.zeros(3 * q_n + 1, dtype=np.int64)  # column pointers of du's columns
            nnz[1:] = np.add.accumulate((deg[:, None] + _LIMIT_COUNT).reshape(-1))
            # Place of a vehicle's e-th sorted entry in column c: nnz[3q + c] + e - first_q.
            start = nnz[:-1].reshape(q_n, 3) - (np.add.accumulate(deg) - deg)[:, None]
            pos = start[veh] + np.arange(key.size)[:, None]  # (E, 3)
            self.indptr = nnz.astype(np.int32)
            self.data = np.empty(int(nnz[-1]))
            self.indices = np.empty(int(nnz[-1]), dtype=np.int32)
            self.data[pos] = np.concatenate([nrm, -nrm[rp]])[order]
            self.indices[pos] = (key - veh * C)[:, None]
        end, back, self._limit_row, limit_value = _limit_entries(q_n)
        self._limit_at = nnz[end] - back  # (9Q,) places of the limit entries
        self.data[self._limit_at] = limit_value
        # d.u_nom of each octagon direction d (Q, 4), then u_nom,z: the limits' offsets.
        oct_nom = un[:, :1] * _OCTAGON[:, 0] + un[:, 1:2] * _OCTAGON[:, 1]
        lim = np.concatenate([oct_nom.reshape(-1), un[:, 2]])  # (5Q,)
        self._limit_lo = -v_max - lim
        self._limit_hi = v_max - lim
        self.lower_bar = lower_bar
        self.push = push.reshape(-1)

    def matrices(self, slack: bool) -> tuple[_Csc, object, np.ndarray, _Csc, np.ndarray,
                                             np.ndarray]:
        """OSQP's (P, P's OSQP form or None, q, A, lo, hi), with or without slack. The form
        without slack shares the programme's arrays, which the next call rewrites: hand it
        to OSQP (which copies it) before asking for the other."""
        q_n, C = self.q_n, self.C
        ns = C if slack else 0
        base = C + ns  # first limit row
        self.indices[self._limit_at] = base + self._limit_row
        nv = 3 * q_n + ns
        if slack:  # the slack in its row and its own bound row
            nnz_v = self.data.size
            r = np.arange(C)
            indptr = np.concatenate([self.indptr, nnz_v + 2 * r + 2]).astype(np.int32)
            data = np.concatenate([self.data, np.ones(2 * C)])
            indices = np.concatenate([self.indices,
                                      np.stack([r, C + r], axis=1).reshape(-1)]).astype(np.int32)
            q = np.concatenate([self.push, np.full(ns, _SLACK_LINEAR)])
        else:
            indptr, data, indices, q = self.indptr, self.data, self.indices, self.push
        A = _Csc((base + 5 * q_n, nv), data, indices, indptr)
        lo = np.concatenate([self.lower_bar, np.zeros(ns), self._limit_lo])
        hi = np.concatenate([np.full(C + ns, np.inf), self._limit_hi])
        P, native = _cost_matrix(q_n, ns)
        return P, native, q, A, lo, hi


@functools.lru_cache(maxsize=8)
def _native_settings(options: tuple[tuple[str, object], ...]) -> object:
    """OSQP's compiled settings object of ``options`` (cached: OSQP copies it at set-up)."""
    ext = osqp.ext_builtin
    settings = ext.OSQPSettings()
    ext.osqp_set_default_settings(settings)
    for key, value in options:
        setattr(settings, key, value)
    return settings


def _osqp(P: _Csc, q: np.ndarray, A: _Csc, lo: np.ndarray, hi: np.ndarray,
          options: dict = _OSQP_SETTINGS, P_native: object = None):
    """Solve min 1/2 x'Px + q'x s.t. lo <= Ax <= hi with OSQP (P upper triangular) and the
    settings ``options``: -> (x or None, status text). Calls OSQP's compiled interface
    directly where it has the layout of osqp 1.x (the Python wrapper's checks and
    conversions cost several times the solve of a small programme), and the public
    interface otherwise. ``P_native``: P already in the compiled interface's form."""
    ext = getattr(osqp, "ext_builtin", None)
    try:
        settings = _native_settings(tuple(options.items()))
        inf = ext.OSQP_INFTY
        solver = ext.OSQPSolver(ext.CSC(P) if P_native is None else P_native, q, ext.CSC(A),
                                np.maximum(lo, -inf), np.minimum(hi, inf), A.shape[0],
                                A.shape[1], settings)
    except (AttributeError, TypeError, ValueError):
        solver = None
    if solver is not None:
        solver.solve()
        x = np.array(solver.solution.x, dtype=float)
        return x, str(solver.info.status)
    model = osqp.OSQP()
    model.setup(P.scipy(), q, A.scipy(), lo, hi, **options)
    res = model.solve(raise_error=False)
    return res.x, str(res.info.status)


def _finish(report: CbfReport, val: np.ndarray, rows: _Rows, av: np.ndarray,
            rhs: np.ndarray) -> None:
    """Fill the counts of ``report`` from the row values val (S, K) [m] at the result; av
    (S, K) a(s) n.(v_i - v_j) [m]."""
    report.active_constraints = int(np.count_nonzero(val <= _ACTIVE_TOL))
    report.infeasible = int(np.count_nonzero(val < -_SLACK_TOL))
    # h(s) = h0 + a(s) n.(v_i - v_j) + b(s) n.(u_i - u_j) = val + rhs + h0 + a(s) vn.
    gap = val + rhs + rows.h0 + av
    report.min_predicted_gap = float(gap.min())


_SUPPORT_FLOOR = 1.0 - 1e-9
"""``_support`` of a unit vector is at least v_max times this (its exact floor, 1, less
far more than its rounding)."""


def _support(n: np.ndarray, v_max: float) -> np.ndarray:
    """Largest n.u over the velocity limits (octagon by box), n (C, 3) -> (C,) [m/s]."""
    return v_max * ((n[:, :2] @ _VERTICES.T).max(axis=-1) + np.abs(n[:, 2]))


def _solve(u_nom: np.ndarray, rows: _Rows, rhs: np.ndarray, b: np.ndarray, work: np.ndarray,
           v_max: float, report: CbfReport, settings: dict = _OSQP_SETTINGS,
           deadline: float | None = None, along: np.ndarray | None = None,
           ratio: np.ndarray | None = None) -> np.ndarray:
    """Solve the programme over the rows ``work`` (S, K) bool; the command (N, 3) [m/s].
    ``settings``: OSQP's; ``deadline``: the ``time.perf_counter()`` by which to stop (None:
    no time limit); ``along`` (K,) n.(u_i - u_j) of every base row at u_nom [m/s] (None:
    computed; (S, K) with ``ratio``); ``ratio`` (S, 3) the per-axis command coefficient
    of a row divided by b(s) (None: 1 on every axis, the lag).

    Variables: the change du (Q, 3) of the Q vehicles in those rows and one slack per row
    (C,). Rows are divided by b(s), so both are in m/s and the constraint coefficients unit.
    A row that no admissible command can meet (even with every other row ignored) has no
    slack: it is a linear cost pushing its vehicles along n as hard as the limits and the
    rows that can be met allow (the exact penalty of its violation, at a lower weight).
    """
    n_veh = u_nom.shape[0]
    if ratio is None and along is not None and along.ndim == 1 and avoid_kernels.ACCEL:
        ok, ri, rj, nrm, lower_bar, veh, slot = avoid_kernels.working_set_kernel(
            work, rows.i, rows.j, rows.n, rhs, b, along, v_max * _SUPPORT_FLOOR, n_veh)
        if ok:  # no row can be hopeless: the programme as below, its rows compiled
            q_n = veh.size
            programme = _Programme(slot, ri, rj, nrm, rj >= 0, lower_bar,
                                   np.zeros((q_n, 3)), u_nom[veh], v_max)
            return _run(programme, u_nom, veh, v_max, report, settings, deadline)
    si, ki = work.nonzero()  # instant and base row of each programme row
    ri, rj = rows.i[ki], rows.j[ki]
    # One extra entry at the end takes the j = -1 of the rows against a fixed point.
    mark = np.zeros(n_veh + 1, dtype=bool)
    mark[ri] = True
    mark[rj] = True
    veh = mark[:n_veh].nonzero()[0]  # (Q,)
    q_n = veh.size
    slot = np.empty(n_veh + 1, dtype=np.int64)  # programme index of each vehicle, or -1
    slot.fill(-1)
    slot[veh] = np.arange(q_n)
    nrm = rows.n[ki] if ratio is None else rows.n[ki] * ratio[si]
    pair = rj >= 0
    bound = rhs[si, ki]
    bs = b[si]
    both = pair + 1.0  # a pair's two ends both move
    # The support of the limits along a unit n is at least v_max (the octagon holds the
    # disk): a row within that reach is not hopeless, and most ticks have no other.
    hopeless = None
    if np.count_nonzero(~(bound <= bs * (v_max * _SUPPORT_FLOOR) * both + _HOLD_TOL)):
        hopeless = bound > bs * _support(nrm, v_max) * both + _HOLD_TOL

    # Linear push of the hopeless rows: -w n on du_i, +w n on du_j.
    push = np.zeros((q_n, 3))
    if hopeless is not None and np.count_nonzero(hopeless):
        h = hopeless
        np.add.at(push, slot[ri[h]], -_PUSH * nrm[h])
        hp = h & pair
        np.add.at(push, slot[rj[hp]], _PUSH * nrm[hp])
        keep = ~hopeless
        ki, si, ri, rj, nrm, pair, bound, bs = (ki[keep], si[keep], ri[keep], rj[keep],
                                                nrm[keep], pair[keep], bound[keep],
                                                bs[keep])
    if along is None:
        u_ext = np.concatenate([u_nom, np.zeros((1, 3))])  # u_j = 0 for a fixed point
        nom = _dot(nrm, u_ext[ri] - u_ext[rj])  # (C,)
    else:
        nom = along[ki] if along.ndim == 1 else along[si, ki]
    lower_bar = bound / bs - nom  # n.(du_i - du_j) + slack >= this [m/s]

    un = u_nom[veh]  # (Q, 3)
    programme = _Programme(slot, ri, rj, nrm, pair, lower_bar, push, un, v_max)
    return _run(programme, u_nom, veh, v_max, report, settings, deadline)


def _run(programme: _Programme, u_nom: np.ndarray, veh: np.ndarray, v_max: float,
         report: CbfReport, settings: dict, deadline: float | None) -> np.ndarray:
    """Solve ``programme`` (over the vehicles ``veh``) without slack and, if OSQP does not
    solve that, with it; the command (N, 3) [m/s] (``_solve``)."""
    q_n = veh.size
    un = u_nom[veh]  # (Q, 3)
    x = None
    for slack in (False, True) if _HARD_FIRST else (True,):
        options = settings
        if deadline is not None:
            left = deadline - time.perf_counter()
            if x is not None and left <= 0.0:  # no time for the programme with slack
                report.budget_exhausted = True
                break
            options = {**settings, "time_limit": max(left, _MIN_TIME_LIMIT)}
        P, P_native, qvec, A, lo, hi = programme.matrices(slack)
        x, report.status = _osqp(P, qvec, A, lo, hi, options, P_native)
        report.budget_exhausted |= report.status == _TIME_LIMIT_STATUS
        report.qp_rounds += 1
        if report.status == "solved":
            break  # without slack: every row met exactly, no need for the elastic programme
    report.qp_solved = True
    report.qp_vehicles = q_n
    out = u_nom.copy()
    if x is not None:
        du = x[:3 * q_n]
        if np.count_nonzero(np.isfinite(du)) == du.size:
            out[veh] = _into_limits(un + du.reshape(q_n, 3), v_max)
    return out


def _into_limits(u: np.ndarray, v_max: float) -> np.ndarray:
    """u (Q, 3) [m/s] scaled down, where it is outside the velocity limits, onto them (the
    solver meets them only to its tolerance, or not at all when it ran out of iterations)."""
    over = np.maximum(np.abs(u[:, :2] @ _OCTAGON.T).max(axis=-1), np.abs(u[:, 2])) / v_max
    if not np.count_nonzero(over > 1.0):
        return u  # dividing by 1 changes nothing
    return u / np.maximum(over, 1.0)[:, None]
