"""The per-tick formation game (DESIGN §5.2): costs J_i, the potential Phi, the Nash gap.

Every control tick the active vehicles play a one-shot game. Player i chooses its next
velocity ``v_i`` in the ball ``|v_i| <= v_max``; over the tick it moves to
``q_i = p_i + dt v_i`` and pays

    J_i = (eta1/N) w_i |v_i - v_prev_i|^2          action change (smoothness)
        + (eta2/N) w_i |P_i - q_i|^2               distance to its own slot
        + eta3 sum_{j != i} phi(|q_i - q_j|)       separation, phi(d) = max(0, d_sep - d)^2
        + eta4 sum_o phi_o(dist(q_i, o))           clearance, phi_o(d) = max(0, d_obs - d)^2

The separation term is symmetric, so the game is an exact potential game with
``Phi = sum_i own_i + eta3 sum_{i<j} phi``: a minimiser of Phi is a pure Nash equilibrium,
and Phi is what the solvers minimise (``fitness``). ``nash_gap`` measures how far a
profile is from equilibrium (Nikaido-Isoda), independently of how it was found.

Why the evaluation is shaped the way it is (2000 evaluations per tick on a 2-core machine):

* The two "own" terms are one isotropic quadratic in v_i, expanded once per game:
  ``own_i(v) = a_i |v - c_i|^2 + k_i`` with ``c_i`` the closed-form best response of
  DESIGN §5.2 (before projection). A whole population costs three numpy calls.
* Two vehicles can only interact within the tick if ``|p_i - p_j| <= d_sep + 2 v_max dt``
  (each moves at most ``v_max dt``), so the pair list is pruned once per game with a k-d
  tree and the pair term is evaluated only over it, vectorised over pairs and population.
  The pruning is exact for strategies inside the ball.
* Signed distance is 1-Lipschitz, so only (vehicle, obstacle) pairs with
  ``dist(p_i) <= d_obs + v_max dt`` can pay a clearance cost; they are found once per game
  and evaluated with each shape's closed-form signed distance (``obstacles.ShapeTable``,
  checked against ``ObstacleSet``).
* With numba installed (``ACCEL``), evaluation, best responses and the Nash gap run as
  compiled scalar loops (``commander.kernels``) over a flattened copy of the game
  (``kernels.GameTables``, built once per game by ``tables``): a numpy call
  costs microseconds whatever its size, and a tick of small swarms is made of thousands
  of them. The numpy code stays as the reference path (and the fallback); the tests hold
  the two to rounding. The Nash gap of a 20-vehicle tick costs ~0.2 ms compiled
  (1.8 ms in numpy), so it can be computed every tick.
* The set-up is compiled too (``kernels.game_setup`` and ``subgame_setup``, one call
  each, on ``own_terms``, ``game_csr`` and ``project_rows``), with the numpy set-up's
  operations in its order and the same bytes (tests/test_game_setup_kernels.py,
  tests/test_game_one_call_setup.py): a per-vehicle tick builds two games (the swarm's and
  that of its coupled vehicles) and solves one, and at N = 20 the set-up, not the search,
  was most of it. What only evaluation needs (pair differences, the near obstacles' shape
  table, the own constants) is built on first use.

Default weights (``GameParams()``), at dt = 0.05 s: the closed-form best response is
``y* = (eta1 v_prev + eta2 dt (P - p)) / (eta1 + eta2 dt^2)``, i.e. a weight
``eta1/(eta1 + eta2 dt^2) = 0.926`` on the previous command plus a position gain
``eta2 dt/(eta1 + eta2 dt^2) = 1.48 /s`` on the slot error (eta1 = 1, eta2 = 32). Fed back
tick after tick (v_prev = last command, ignoring vehicle lag) this is a second-order loop
with natural frequency ``sqrt(gain/dt) = 5.4 rad/s`` and damping ``sqrt(gain dt)/2 = 0.14``:
the smoothness term acts like momentum, so the controller's blend and smoothing (§5.5), not
the game alone, must supply the damping.
"""

from __future__ import annotations

import os
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from commander import kernels
from commander.kernels import GameTables
from commander.obstacles import (
    KINDS,
    PACKED_WIDTH,
    Obstacle,
    ObstacleSet,
    ShapeTable,
    as_obstacle_set,
)
from commander.params import check, param

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; numpy remains a full path
    numba = None

ACCEL = numba is not None and not os.environ.get("IVYSWARM_NO_NUMBA")
"""True: evaluations, best responses and the IVYA-C per-vehicle search run as compiled
loops (numba). False (numba missing, or IVYSWARM_NO_NUMBA set): the numpy path, which
computes the same values to rounding and is what the tests compare the compiled one with.
Read at call time, so it can be switched per test."""


@dataclass(frozen=True)
class GameParams:
    """Weights and distances of the per-tick game (DESIGN §5.2); the mission's ``game``
    section is built from these fields."""

    eta1: float = param(1.0, unit="s^2/m^2", ge=0, doc=(
        "Action-change (smoothness) weight, per vehicle and scaled by 1/N."))
    eta2: float = param(32.0, unit="1/m^2", ge=0, doc=(
        "Slot-tracking weight, scaled by 1/N; with eta1 = 1 and dt = 0.05 s the best "
        "response closes the slot error with a gain of 1.48 /s."))
    eta3: float = param(2.0, unit="1/m^2", ge=0, doc=(
        "Inter-vehicle separation weight (not scaled by N: each pair matters alone)."))
    eta4: float = param(50.0, unit="1/m^2", ge=0, doc=(
        "Obstacle clearance weight; well above eta3 because a surface does not move aside, "
        "and strong enough that the slot term (summed over the swarm) cannot press a "
        "vehicle whose slot lies inside an obstacle into it (measured on the paper mission: "
        "eta4 = 5 lets the centre column touch the first pillar)."))
    d_sep: float = param(0.6, unit="m", gt=0, doc=(
        "Separation distance: phi(d) = max(0, d_sep - d)^2. Two vehicle radii (0.15 m) plus "
        "0.3 m margin; neighbours 1 m apart in the paper's formation do not feel each other."))
    d_obs: float = param(0.6, unit="m", gt=0, doc=(
        "Obstacle clearance margin: phi_o(d) = max(0, d_obs - d)^2, d = signed distance from "
        "the vehicle centre to the surface."))
    v_max: float = param(1.0, unit="m/s", gt=0, doc=(
        "Speed bound: strategies live in the ball |v_i| <= v_max."))
    spread: float = param(0.0, ge=0, doc=(
        "lambda of the optional spread term: fitness = Phi + lambda * Var_i(J_i)."))

    def __post_init__(self) -> None:
        check(self, "" if self.eta1 + self.eta2 > 0.0 else
              "eta1 + eta2 must be > 0 (the own cost must be a proper quadratic)")


def project_ball(v: np.ndarray, v_max: float) -> np.ndarray:
    """Radial projection of every 3-vector onto the ball |v| <= v_max, (..., 3) -> (..., 3).

    A C-contiguous float array is projected by the compiled ``kernels.project_rows``
    (``ACCEL``), which sums the norm in the order numpy's einsum sums such rows; the numpy
    code below is the reference (and handles every other array)."""
    if (ACCEL and type(v) is np.ndarray and v.dtype == np.float64 and v.ndim >= 1
            and v.shape[-1] == 3 and v.flags.c_contiguous):
        out = np.empty(v.shape)
        kernels.project_rows(v.reshape(-1, 3), float(v_max), out.reshape(-1, 3))
        return out
    norm = np.sqrt(np.einsum("...k,...k->...", v, v))
    scale = v_max / np.maximum(norm, v_max)
    return v * scale[..., None]


class _Lazy:
    """An attribute computed on first use by ``build(obj)``, which sets it (and the
    attributes built with it) in the instance's dict, where later lookups find it (a
    non-data descriptor, like ``functools.cached_property``)."""

    def __init__(self, build: Callable[[FormationGame], None]):
        self.build = build

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        self.build(obj)
        return obj.__dict__[self.name]


_COLUMNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Per ObstacleSet: the kind code (K,) and packed row (K, 6) of each of its result
columns, for the compiled tables (``FormationGame.tables``)."""


def _columns(obstacles: ObstacleSet) -> tuple[np.ndarray, np.ndarray]:
    """(codes, packed rows) of the columns of ``obstacles`` (its ``order``), kept."""
    hit = _COLUMNS.get(obstacles)
    if hit is None:
        columns = [obstacles.obstacles[i] for i in obstacles.order]
        hit = (np.array([o.code for o in columns], dtype=np.int64),
               np.array([o.packed() for o in columns], dtype=float).reshape(len(columns), 6))
        _COLUMNS[obstacles] = hit
    return hit


_NO_DIST = np.zeros((0, 0))
_NO_DIST.flags.writeable = False
_NO_CODES = np.zeros(0, dtype=np.int64)
_NO_PACKED = np.zeros((0, PACKED_WIDTH))
_NO_ROWS = np.zeros((0, 3))
_NO_PAIRS = np.zeros((0, 2), dtype=np.int64)


def _carve(fb: np.ndarray, ib: np.ndarray, n: int, p: int, ko: int) -> tuple:
    """The arrays of a compiled set-up as views of its buffers (the layout of
    ``kernels.game_setup``): (a, c, k, free, dp, pdp, oprm, oprm_g, pairs, pi, pj, pptr,
    pdst, veh, col, optr, okind, ov, okind_g, coupled)."""
    w = PACKED_WIDTH
    if p == 0 or ko == 0:  # (the empty arrays shared: nothing is ever written into them)
        return _carve_sparse(fb, ib, n, p, ko)
    o1 = n
    o2 = o1 + 3 * n
    o3 = o2 + n
    o4 = o3 + 3 * n
    o5 = o4 + 3 * p
    o6 = o5 + 6 * p
    o7 = o6 + w * ko
    j1 = 2 * p
    j2 = j1 + p
    j3 = j2 + p
    j4 = j3 + n + 1
    j5 = j4 + 2 * p
    j6 = j5 + ko
    j7 = j6 + ko
    j8 = j7 + n + 1
    j9 = j8 + ko
    j10 = j9 + ko
    j11 = j10 + ko
    return (fb[:o1], fb[o1:o2].reshape(n, 3), fb[o2:o3], fb[o3:o4].reshape(n, 3),
            fb[o4:o5].reshape(p, 3), fb[o5:o6].reshape(2 * p, 3), fb[o6:o7].reshape(ko, w),
            fb[o7:o7 + w * ko].reshape(ko, w), ib[:j1].reshape(p, 2), ib[j1:j2], ib[j2:j3],
            ib[j3:j4], ib[j4:j5], ib[j5:j6], ib[j6:j7], ib[j7:j8], ib[j8:j9], ib[j9:j10],
            ib[j10:j11], ib[j11:j11 + n])


def _carve_sparse(fb: np.ndarray, ib: np.ndarray, n: int, p: int, ko: int) -> tuple:
    """``_carve`` without pairs or without near obstacles (most ticks): their arrays are
    the shared empty ones."""
    w = PACKED_WIDTH
    o3, o4 = 5 * n, 8 * n
    a, c, k, free = fb[:n], fb[n:4 * n].reshape(n, 3), fb[4 * n:o3], fb[o3:o4].reshape(n, 3)
    if p:
        o5, o6 = o4 + 3 * p, o4 + 9 * p
        dp, pdp = fb[o4:o5].reshape(p, 3), fb[o5:o6].reshape(2 * p, 3)
        j1, j2, j3 = 2 * p, 3 * p, 4 * p
        pairs, pi, pj = ib[:j1].reshape(p, 2), ib[j1:j2], ib[j2:j3]
    else:
        o6 = o4
        dp = pdp = _NO_ROWS
        pairs, pi, pj = _NO_PAIRS, _NO_CODES, _NO_CODES
        j3 = 0
    j4 = j3 + n + 1
    pptr = ib[j3:j4]
    j5 = j4 + 2 * p
    pdst = ib[j4:j5] if p else _NO_CODES
    if ko:
        o7 = o6 + w * ko
        oprm, oprm_g = fb[o6:o7].reshape(ko, w), fb[o7:o7 + w * ko].reshape(ko, w)
        j6, j7 = j5 + ko, j5 + 2 * ko
        veh, col = ib[j5:j6], ib[j6:j7]
        j8 = j7 + n + 1
        optr = ib[j7:j8]
        j9, j10, j11 = j8 + ko, j8 + 2 * ko, j8 + 3 * ko
        okind, ov, okind_g = ib[j8:j9], ib[j9:j10], ib[j10:j11]
    else:
        oprm = oprm_g = _NO_PACKED
        veh = col = okind = ov = okind_g = _NO_CODES
        j11 = j5 + n + 1
        optr = ib[j5:j11]
    return (a, c, k, free, dp, pdp, oprm, oprm_g, pairs, pi, pj, pptr, pdst, veh, col, optr,
            okind, ov, okind_g, ib[j11:j11 + n])


class _ResponseView:
    """Precomputed indices to evaluate J_i(y_i, v_-i) for a subset of vehicles.

    ``rows`` (K,) are the vehicles whose candidates are evaluated; the candidates come as
    y (B, K, 3). Directed pairs (src in rows, dst anywhere) and near obstacle pairs are
    remapped to positions within ``rows``.
    """

    def __init__(self, game: FormationGame, rows: np.ndarray):
        self.rows = rows
        k = rows.shape[0]
        self.k = k
        self.a = game._own_a[rows]  # (K,)
        self.c = game._own_c[rows]  # (K, 3)
        self.const = game._own_k[rows]  # (K,)
        local = np.full(game.n, -1, dtype=int)
        local[rows] = np.arange(k)
        src, dst, dp = game._dir_src, game._dir_dst, game._dir_dp
        keep = local[src] >= 0
        self.p_src = local[src[keep]]  # (E,) position within rows
        self.p_dst = dst[keep]  # (E,) global index of the other vehicle
        self.p_dp = dp[keep]  # (E, 3) p_src - p_dst
        keep_o = local[game._obs_vehicle] >= 0 if game._obs_geom is not None else None
        if keep_o is not None and keep_o.any():
            sel = np.nonzero(keep_o)[0]
            self.o_src = local[game._obs_vehicle[sel]]  # (Ko,) position within rows
            self.o_p = game.positions[game._obs_vehicle[sel]]  # (Ko, 3)
            self.o_geom = ShapeTable([game._obs_shapes[i] for i in sel])
            # The geometry regroups its pairs by shape; keep the vehicle map in that order.
            self.o_src = self.o_src[self.o_geom.order]
            self.o_p = self.o_p[self.o_geom.order]
        else:
            self.o_src = np.zeros(0, dtype=int)
            self.o_p = np.zeros((0, 3))
            self.o_geom = None
        self._flat: dict[tuple[str, int], np.ndarray] = {}

    def flat_index(self, kind: str, b: int) -> np.ndarray:
        """Bin of every (batch, pair) entry in a (B*K,) accumulator, cached per batch size."""
        key = (kind, b)
        idx = self._flat.get(key)
        if idx is None:
            src = self.p_src if kind == "pair" else self.o_src
            idx = (src[None, :] + self.k * np.arange(b)[:, None]).ravel()
            self._flat[key] = idx
        return idx


class FormationGame:
    """One tick's game, built from the measured state; cheap to build, fast to evaluate.

    positions (N, 3) measured p_i [m, NED]; velocities (N, 3) previous command v_prev_i
    [m/s]; slots (N, 3) slot targets P_i(t + dt) [m]; obstacles: ObstacleSet or shapes;
    weights (N,) w_i (default ones).
    """

    def __init__(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        slots: np.ndarray,
        obstacles: ObstacleSet | Sequence[Obstacle] | None = (),
        dt: float = 0.05,
        params: GameParams = GameParams(),
        weights: np.ndarray | None = None,
    ):
        p = np.asarray(positions, dtype=float).reshape(-1, 3)
        n = p.shape[0]
        vp = np.asarray(velocities, dtype=float).reshape(n, 3)
        slot = np.asarray(slots, dtype=float).reshape(n, 3)
        w = np.ones(n) if weights is None else np.asarray(weights, dtype=float).reshape(n)
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0 (got {dt})")
        self.n = n
        self.dt = float(dt)
        self.params = params
        self.positions = p
        self.velocities = vp
        self.slots = slot
        self.weights = w
        self.obstacles = as_obstacle_set(obstacles)
        self._full_view: _ResponseView | None = None
        if ACCEL and vp.flags.c_contiguous and self._set_up_compiled():
            return
        self._build_own()
        self._build_pairs()
        self._build_obstacles()

    # -- construction ---------------------------------------------------------------------
    # What the per-vehicle tick needs of the game of the whole swarm (the closed-form
    # responses, which vehicles are coupled, the game of those) is built here; the arrays
    # that only evaluating it needs (the pair differences, the near obstacles' shape table,
    # the own constants) are built on first use (``_Lazy``), with the same values.
    def _set_up_compiled(self) -> bool:
        """The whole set-up and the game's tables in one compiled call
        (``kernels.game_setup``), with the values of ``_build_own``, ``_build_pairs``,
        ``_build_obstacles`` and ``tables`` on the compiled path; -> False (nothing set)
        where the pairs need the k-d tree."""
        prm, n = self.params, self.n
        c_ = np.ascontiguousarray  # (one compiled signature: C-contiguous arrays)
        pos = c_(self.positions)
        self.interaction_radius = prm.d_sep + 2.0 * prm.v_max * self.dt
        reach = prm.d_obs + prm.v_max * self.dt + 1e-9
        if prm.eta4 > 0.0 and prm.d_obs > 0.0 and len(self.obstacles) and n:
            dist, _ = self.obstacles.distance(self.positions)  # (N, K) in obstacles.order
            if not dist.flags.c_contiguous or dist.flags.writeable:
                # (one compiled signature: the read-only C-contiguous answers of distance)
                dist = np.array(dist, order="C")
                dist.flags.writeable = False
            codes, packed = _columns(self.obstacles)
        else:
            dist, codes, packed = _NO_DIST, _NO_CODES, _NO_PACKED
        fb, ib, p, ko = kernels.game_setup(
            pos, self.velocities, c_(self.slots), c_(self.weights), float(max(n, 1)),
            prm.eta1, prm.eta2, self.dt, prm.v_max, prm.d_sep, prm.d_obs, prm.eta3, prm.eta4,
            prm.eta3 > 0.0 and prm.d_sep > 0.0 and n > 1, self.interaction_radius,
            kernels.PAIRS_BRUTE_MAX, dist, reach, codes, packed, len(KINDS))
        if p < 0:
            return False
        (self._own_a, self._own_c, self._own_k, self._free, dp, pdp, oprm, oprm_g, self.pairs,
         pi, pj, pptr, pdst, veh, col, optr, okind, ov, okind_g, self._cpl) = _carve(
            fb, ib, n, p, ko)
        self._near = (veh, col)
        at = 8 * n + 9 * p + 2 * PACKED_WIDTH * ko  # [ksum, dt, d_sep, d_obs, eta3, eta4]
        self._own_ksum = float(fb[at])
        self._csr = (pptr, pdst, pdp, pi, pj, dp, optr, okind, oprm, ov, okind_g, oprm_g, pos,
                     fb[at + 1:at + 6])
        return True

    def _build_own(self) -> None:
        """own_i(v) = a_i |v - c_i|^2 + k_i (expanded once: two quadratics in v_i)."""
        prm, dt, n = self.params, self.dt, self.n
        vp = self.velocities
        e1, e2 = prm.eta1, prm.eta2
        if ACCEL and vp.flags.c_contiguous:  # the same operations compiled
            self._own_a, self._own_c = np.empty(n), np.empty((n, 3))
            self._own_k = np.empty(n)
            c_ = np.ascontiguousarray  # (one compiled signature: C-contiguous arrays)
            kernels.own_terms(c_(self.positions), vp, c_(self.slots), c_(self.weights),
                              float(max(n, 1)), e1, e2, dt, self._own_a, self._own_c,
                              self._own_k)
            return
        g = e1 + e2 * dt * dt
        err = self.slots - self.positions  # (N, 3)
        scale = self.weights / max(n, 1)
        self._own_a = scale * g  # (N,)
        self._own_c = (e1 * vp + (e2 * dt) * err) / g  # (N, 3)
        self._own_k = scale * (e1 * np.einsum("nk,nk->n", vp, vp)
                               + e2 * np.einsum("nk,nk->n", err, err)) \
            - self._own_a * np.einsum("nk,nk->n", self._own_c, self._own_c)  # (N,)

    def _own_repeat(self) -> None:
        self._own_a3 = np.repeat(self._own_a, 3)  # (3N,) for a flat matmul

    def _own_sum(self) -> None:
        self._own_ksum = float(self._own_k.sum())

    _own_a3 = _Lazy(_own_repeat)
    _own_ksum = _Lazy(_own_sum)

    def _build_pairs(self) -> None:
        prm = self.params
        self.interaction_radius = prm.d_sep + 2.0 * prm.v_max * self.dt
        if prm.eta3 > 0.0 and prm.d_sep > 0.0 and self.n > 1:
            if ACCEL and kernels.no_pair_within(np.ascontiguousarray(self.positions),
                                                self.interaction_radius):
                # No two vehicles within reach (the usual case in formation): what the
                # tree would find, without building it (kernels.no_pair_within).
                self.pairs = np.zeros((0, 2), dtype=int)
                return
            if ACCEL and self.n <= kernels.PAIRS_BRUTE_MAX:
                # A few vehicles, none near the radius: every pair checked, the tree's
                # pairs in its order (kernels.pairs_within); else the tree itself.
                buf = np.empty((self.n * (self.n - 1) // 2, 2), dtype=np.int64)
                count = kernels.pairs_within(np.ascontiguousarray(self.positions),
                                             self.interaction_radius, buf)
                if count >= 0:
                    self.pairs = buf[:count]
                    return
            pairs = cKDTree(self.positions).query_pairs(self.interaction_radius,
                                                        output_type="ndarray")
            pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs
        else:
            pairs = np.zeros((0, 2), dtype=int)
        self.pairs = pairs.astype(int).reshape(-1, 2)  # (P, 2), i < j, sorted

    def _pair_arrays(self) -> None:
        self._pi = self.pairs[:, 0]
        self._pj = self.pairs[:, 1]
        self._dp = self.positions[self._pi] - self.positions[self._pj]  # (P, 3)
        self._dir_src = np.concatenate([self._pi, self._pj])  # (2P,)
        self._dir_dst = np.concatenate([self._pj, self._pi])
        self._dir_dp = np.concatenate([self._dp, -self._dp])  # p_src - p_dst

    _pi = _Lazy(_pair_arrays)
    _pj = _Lazy(_pair_arrays)
    _dp = _Lazy(_pair_arrays)
    _dir_src = _Lazy(_pair_arrays)
    _dir_dst = _Lazy(_pair_arrays)
    _dir_dp = _Lazy(_pair_arrays)

    def _build_obstacles(self) -> None:
        prm = self.params
        # The near (vehicle, obstacle column) pairs, vehicle-major as ``np.nonzero``
        # lists them.
        self._near = (np.zeros(0, dtype=int), np.zeros(0, dtype=int))
        if not (prm.eta4 > 0.0 and prm.d_obs > 0.0 and len(self.obstacles) and self.n):
            return
        dist, _ = self.obstacles.distance(self.positions)  # (N, K) columns in obstacles.order
        reach = prm.d_obs + prm.v_max * self.dt + 1e-9
        self._near = np.nonzero(dist <= reach)

    def _obstacle_arrays(self) -> None:
        """The near pairs' shapes as a ShapeTable (None if none), which regroups them by
        kind, and the vehicle (Ko,) and position (Ko, 3) of each pair in that order."""
        veh, col = self._near
        self._obs_geom, self._obs_shapes = None, []
        self._obs_vehicle, self._obs_p = np.zeros(0, dtype=int), np.zeros((0, 3))
        if veh.size == 0:
            return
        columns = [self.obstacles.obstacles[i] for i in self.obstacles.order]
        shapes = [columns[c] for c in col]
        geom = ShapeTable(shapes)  # regroups the pairs by kind
        self._obs_geom = geom
        self._obs_shapes = [shapes[i] for i in geom.order]
        self._obs_vehicle = veh[geom.order]  # (Ko,) vehicle of each near pair, grouped
        self._obs_p = self.positions[self._obs_vehicle]  # (Ko, 3)

    _obs_geom = _Lazy(_obstacle_arrays)
    _obs_shapes = _Lazy(_obstacle_arrays)
    _obs_vehicle = _Lazy(_obstacle_arrays)
    _obs_p = _Lazy(_obstacle_arrays)

    @cached_property
    def tables(self) -> GameTables:
        """The game flattened for the compiled kernels (``commander.kernels``), built on
        first use and kept: the one argument bundle of every kernel entry point. The
        pair and obstacle tables come from ``kernels.game_csr`` (``ACCEL``) or from the
        numpy code below, the reference, with the same values."""
        n = self.n
        prm = self.params
        csr = self.__dict__.get("_csr")
        if csr is not None:  # made by the compiled set-up
            return GameTables(self._own_a, self._own_c, self._own_k, self._own_ksum, *csr)
        own = dict(a=self._own_a, c=np.ascontiguousarray(self._own_c), k=self._own_k,
                   ksum=self._own_ksum, pos=np.ascontiguousarray(self.positions),
                   sc=np.array([self.dt, prm.d_sep, prm.d_obs, prm.eta3, prm.eta4]))
        pi = np.ascontiguousarray(self.pairs[:, 0], dtype=np.int64)
        pj = np.ascontiguousarray(self.pairs[:, 1], dtype=np.int64)
        if ACCEL:
            veh, col = self._near
            if veh.size:
                codes, packed = _columns(self.obstacles)
                code, prm_o = codes[col], packed[col]
            else:
                code, prm_o = np.zeros(0, dtype=np.int64), np.zeros((0, PACKED_WIDTH))
            pptr, pdst, pdp, dp, optr, okind, oprm, ov, okind_g, oprm_g = kernels.game_csr(
                n, pi, pj, own["pos"], np.ascontiguousarray(veh, dtype=np.int64), code,
                prm_o, len(KINDS))
            return GameTables(pptr=pptr, pdst=pdst, pdp=pdp, pi=pi, pj=pj, dp=dp, optr=optr,
                              okind=okind, oprm=oprm, ov=ov, okind_g=okind_g, oprm_g=oprm_g,
                              **own)
        return self._numpy_tables(own, pi, pj)

    def _numpy_tables(self, own: dict, pi: np.ndarray, pj: np.ndarray) -> GameTables:
        """The reference of the compiled tables (``kernels.game_csr``)."""
        n = self.n
        order = np.argsort(self._dir_src, kind="stable")  # keeps each vehicle's pair order
        pptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(self._dir_src, minlength=n), out=pptr[1:])
        geom = self._obs_geom
        kind_g = geom.code if geom is not None else np.zeros(0, dtype=np.int64)
        prm_g = geom.packed if geom is not None else np.zeros((0, PACKED_WIDTH))
        ov = np.ascontiguousarray(self._obs_vehicle, dtype=np.int64)
        oorder = np.argsort(ov, kind="stable")
        optr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(ov, minlength=n), out=optr[1:])
        return GameTables(
            pptr=pptr, pdst=np.ascontiguousarray(self._dir_dst[order], dtype=np.int64),
            pdp=np.ascontiguousarray(self._dir_dp[order]).reshape(-1, 3), pi=pi, pj=pj,
            dp=np.ascontiguousarray(self._dp).reshape(-1, 3),
            optr=optr, okind=kind_g[oorder], oprm=np.ascontiguousarray(prm_g[oorder]),
            ov=ov, okind_g=kind_g, oprm_g=prm_g, **own)

    # -- basic API --------------------------------------------------------------------------
    @property
    def v_max(self) -> float:
        return self.params.v_max

    @property
    def near_obstacle(self) -> np.ndarray:
        """Vehicles that can reach an obstacle's clearance margin within the tick, (N,) bool."""
        out = np.zeros(self.n, dtype=bool)
        out[self._near[0]] = True
        return out

    @property
    def coupled(self) -> np.ndarray:
        """Vehicles with a pair or an obstacle within reach this tick, (N,) bool. The cost
        of any other vehicle is its own quadratic alone, whatever the others do, so its
        best response is :meth:`free_response`, exactly."""
        cpl = self.__dict__.get("_cpl")
        if cpl is not None:  # the compiled set-up's
            return cpl != 0
        out = self.near_obstacle
        out[self.pairs.reshape(-1)] = True
        return out

    def subgame(self, idx: np.ndarray) -> FormationGame:
        """The game of vehicles ``idx`` alone (an index array), with the same costs for
        them as here: the own weights are rescaled so that ``w_i / n`` is unchanged.

        Exact for a set closed under coupling (every pair of a vehicle in ``idx`` within
        ``idx``, as for ``coupled``): their costs depend on no vehicle outside it."""
        idx = np.asarray(idx, dtype=int)
        m = idx.size
        wscale = m / max(self.n, 1)
        veh, col = self._near
        if ACCEL:  # the same arrays, and the subgame's tables, from one compiled pass
            prm = self.params
            c_ = np.ascontiguousarray  # (one compiled signature: np.nonzero's are strided)
            if veh.size:
                codes, packed = _columns(self.obstacles)
            else:
                codes, packed = _NO_CODES, _NO_PACKED
            fb, ib, p, ko = kernels.subgame_setup(
                c_(idx), c_(self.positions), c_(self.velocities), c_(self.slots), c_(self.weights),
                wscale, c_(self.pairs), c_(veh), c_(col), codes, packed, prm.eta1, prm.eta2,
                self.dt, prm.v_max, prm.d_sep, prm.d_obs, prm.eta3, prm.eta4, len(KINDS))
            if p < 0:  # not strictly increasing: build anew
                return self._subgame_anew(idx, wscale)
            sub = self._subgame_shell(m)
            (sub._own_a, sub._own_c, sub._own_k, sub._free, dp, pdp, oprm, oprm_g, sub.pairs,
             pi, pj, pptr, pdst, sveh, scol, optr, okind, ov, okind_g, sub._cpl) = _carve(
                fb, ib, m, p, ko)
            at = 8 * m + 9 * p + 2 * PACKED_WIDTH * ko  # [ksum, dt, d_sep, d_obs, eta3, eta4]
            sub._own_ksum = float(fb[at])
            sc = fb[at + 1:at + 6]
            at += 6
            sub.positions = fb[at:at + 3 * m].reshape(m, 3)
            sub.velocities = fb[at + 3 * m:at + 6 * m].reshape(m, 3)
            sub.slots = fb[at + 6 * m:at + 9 * m].reshape(m, 3)
            sub.weights = fb[at + 9 * m:]
            sub._near = (sveh, scol)
            sub.tables = GameTables(
                sub._own_a, sub._own_c, sub._own_k, sub._own_ksum, pptr, pdst, pdp, pi, pj,
                dp, optr, okind, oprm, ov, okind_g, oprm_g, sub.positions, sc)
            return sub
        if m > 1 and not np.all(idx[1:] > idx[:-1]):  # not strictly increasing: build anew
            return self._subgame_anew(idx, wscale)
        sub = self._subgame_shell(m)
        sub.positions, sub.velocities = self.positions[idx], self.velocities[idx]
        sub.slots, sub.weights = self.slots[idx], self.weights[idx] * wscale
        sub._build_own()
        local = np.full(self.n, -1, dtype=int)
        local[idx] = np.arange(m)
        pairs = local[self.pairs]
        sub.pairs = pairs[(pairs >= 0).all(axis=1)].reshape(-1, 2)
        keep = local[veh] >= 0
        sub._near = (local[veh[keep]], col[keep])
        return sub

    def _subgame_anew(self, idx: np.ndarray, wscale: float) -> FormationGame:
        """``subgame`` of an index array that is not strictly increasing: built anew."""
        return FormationGame(self.positions[idx], self.velocities[idx], self.slots[idx],
                             self.obstacles, dt=self.dt, params=self.params,
                             weights=self.weights[idx] * wscale)

    def _subgame_shell(self, m: int) -> FormationGame:
        """A subgame of m vehicles with this game's scalars, its arrays still to set. The
        pairs and near obstacles of its vehicles are this game's among them (the same
        positions, the same tests), renumbered: no k-d tree or distance again."""
        sub = FormationGame.__new__(FormationGame)
        sub.n, sub.dt, sub.params = m, self.dt, self.params
        sub.obstacles = self.obstacles
        sub.interaction_radius = self.interaction_radius
        sub._full_view = None
        return sub

    def project(self, v: np.ndarray) -> np.ndarray:
        """Radial projection onto |v_i| <= v_max, any (..., N, 3)."""
        return project_ball(np.asarray(v, dtype=float), self.params.v_max)

    def free_response(self) -> np.ndarray:
        """Closed-form best response with separation and clearance off, (N, 3) (DESIGN §5.2).

        The own cost is an isotropic quadratic, so projecting its unconstrained minimiser
        onto the ball is exact.
        """
        free = self.__dict__.get("_free")
        if free is not None:  # the compiled set-up's (project_rows of _own_c)
            return free.copy()
        return self.project(self._own_c)

    # -- population evaluation ------------------------------------------------------------
    def _pair_phi(self, pop: np.ndarray) -> np.ndarray:
        """phi of every pruned pair, pop (M, N, 3) -> (M, P)."""
        dq = self._dp + self.dt * (pop[:, self._pi] - pop[:, self._pj])  # (M, P, 3)
        d = np.sqrt(np.einsum("mpk,mpk->mp", dq, dq))
        h = np.maximum(self.params.d_sep - d, 0.0)
        return h * h

    def _obstacle_phi(self, pop: np.ndarray) -> np.ndarray:
        """phi_o of every near (vehicle, obstacle) pair, pop (M, N, 3) -> (M, Ko)."""
        q = self._obs_p + self.dt * pop[:, self._obs_vehicle]  # (M, Ko, 3)
        h = np.maximum(self.params.d_obs - self._obs_geom.sdf(q), 0.0)
        return h * h

    def potential_batch(self, pop: np.ndarray) -> np.ndarray:
        """Phi of every profile, pop (M, N, 3) -> (M,)."""
        pop = np.asarray(pop, dtype=float)
        m = pop.shape[0]
        if ACCEL:
            out = np.empty(m)
            t = self.tables
            kernels.potential_arrays(np.ascontiguousarray(pop).reshape(m, self.n, 3), out,
                                     t.a, t.c, t.ksum, t.pi, t.pj, t.dp, t.ov, t.okind_g,
                                     t.oprm_g, t.pos, t.sc)
            return out
        diff = pop - self._own_c
        out = (diff * diff).reshape(m, -1) @ self._own_a3 + self._own_ksum  # (M,)
        if self._pi.size:
            out += self.params.eta3 * self._pair_phi(pop).sum(axis=1)
        if self._obs_geom is not None:
            out += self.params.eta4 * self._obstacle_phi(pop).sum(axis=1)
        return out

    def costs_batch(self, pop: np.ndarray) -> np.ndarray:
        """J_i of every vehicle in every profile, pop (M, N, 3) -> (M, N)."""
        pop = np.asarray(pop, dtype=float)
        m, n = pop.shape[0], self.n
        diff = pop - self._own_c
        out = np.einsum("mnk,mnk->mn", diff, diff) * self._own_a + self._own_k  # (M, N)
        offs = n * np.arange(m)[:, None]
        if self._pi.size:
            phi = self._pair_phi(pop)  # (M, P) each pair charges both ends
            w = np.concatenate([phi, phi], axis=1).ravel()
            idx = (self._dir_src[None, :] + offs).ravel()
            out += self.params.eta3 * np.bincount(idx, w, m * n).reshape(m, n)
        if self._obs_geom is not None:
            phi = self._obstacle_phi(pop)  # (M, Ko)
            idx = (self._obs_vehicle[None, :] + offs).ravel()
            out += self.params.eta4 * np.bincount(idx, phi.ravel(), m * n).reshape(m, n)
        return out

    def fitness(self, pop: np.ndarray) -> np.ndarray:
        """What the joint solvers minimise: Phi (+ spread * Var_i J_i), (M, N, 3) -> (M,).

        Defined for profiles inside the ball (the pair/obstacle pruning is exact there);
        solvers project before they evaluate.
        """
        if self.params.spread > 0.0:
            pop = np.asarray(pop, dtype=float)
            return self.potential_batch(pop) + self.params.spread * self.costs_batch(pop).var(1)
        return self.potential_batch(pop)

    def costs(self, v: np.ndarray) -> np.ndarray:
        """J_i of every vehicle at profile v, (N, 3) -> (N,)."""
        return self.costs_batch(np.asarray(v, dtype=float)[None])[0]

    def potential(self, v: np.ndarray) -> float:
        """Phi at profile v, (N, 3) -> float."""
        return float(self.potential_batch(np.asarray(v, dtype=float)[None])[0])

    # -- unilateral deviations ------------------------------------------------------------
    def response_view(self, rows: np.ndarray | None = None) -> _ResponseView:
        """Index set to evaluate unilateral deviations of ``rows`` (default: every vehicle)."""
        if rows is None:
            if self._full_view is None:
                self._full_view = _ResponseView(self, np.arange(self.n))
            return self._full_view
        return _ResponseView(self, np.asarray(rows, dtype=int))

    def response_costs(self, y: np.ndarray, v: np.ndarray,
                       view: _ResponseView | None = None, *,
                       pbase: np.ndarray | None = None) -> np.ndarray:
        """J_i(y_i, v_-i): each vehicle's cost of candidate y with the others held at v.

        y (B, K, 3) candidates for the view's K vehicles (all N by default), v (N, 3) the
        profile the others play -> (B, K). Row b of vehicle i is a candidate for vehicle i
        alone, so one call scores B candidates for every vehicle at once. ``pbase``: the
        compiled path's ``tables.pair_base(v)`` if the caller already has it.
        """
        if ACCEL and (view is None or view is self._full_view):
            b = y.shape[0]
            out = np.empty((b, self.n))
            if pbase is None:
                pbase = self.tables.pair_base(np.asarray(v, dtype=float).reshape(self.n, 3))
            kernels.response_costs_kernel(
                np.ascontiguousarray(y, dtype=float).reshape(b, self.n, 3), out, self.tables,
                pbase)
            return out
        vw = self.response_view() if view is None else view
        b = y.shape[0]
        diff = y - vw.c
        out = np.einsum("bnk,bnk->bn", diff, diff) * vw.a + vw.const  # (B, K)
        if vw.p_src.size:
            base = vw.p_dp - self.dt * v[vw.p_dst]  # (E, 3) fixed by the others' strategies
            dq = base + self.dt * y[:, vw.p_src]  # (B, E, 3)
            d = np.sqrt(np.einsum("bek,bek->be", dq, dq))
            h = np.maximum(self.params.d_sep - d, 0.0)
            acc = np.bincount(vw.flat_index("pair", b), (h * h).ravel(), b * vw.k)
            out += self.params.eta3 * acc.reshape(b, vw.k)
        if vw.o_geom is not None:
            q = vw.o_p + self.dt * y[:, vw.o_src]  # (B, Ko, 3)
            h = np.maximum(self.params.d_obs - vw.o_geom.sdf(q), 0.0)
            acc = np.bincount(vw.flat_index("obs", b), (h * h).ravel(), b * vw.k)
            out += self.params.eta4 * acc.reshape(b, vw.k)
        return out

    def best_response(self, v: np.ndarray, *, steps: int = 40) -> np.ndarray:
        """Each vehicle's best response to v_-i over |y| <= v_max, (N, 3) -> (N, 3).

        The closed form of the own quadratic is exact wherever the coupling costs nothing
        there (coupling terms are >= 0). For the remaining vehicles a vectorised multi-start
        projected gradient search (central-difference gradients, adaptive step) refines the
        closed form, the current strategy and six axis-offset starts; all vehicles at once.
        """
        v = self.project(np.asarray(v, dtype=float).reshape(self.n, 3))
        y0 = self.free_response()
        if self.n == 0:
            return y0
        if ACCEL:
            return self._best_response_compiled(v, y0, steps)[0]
        j0 = self.response_costs(y0[None], v)[0]
        own0 = self._own_a * np.einsum("nk,nk->n", y0 - self._own_c, y0 - self._own_c) \
            + self._own_k
        coupled = np.nonzero(j0 - own0 > 0.0)[0]
        if coupled.size == 0:
            return y0
        y = y0.copy()
        y[coupled] = self._refine(coupled, v, y0[coupled], steps)
        return y

    def _best_response_compiled(self, v: np.ndarray, y0: np.ndarray, steps: int
                                ) -> tuple[np.ndarray, float]:
        """Best responses (N, 3) and the Nash gap of v in one compiled pass."""
        out = np.empty((self.n, 3))
        gap = kernels.best_response_kernel(v, np.ascontiguousarray(y0), int(steps),
                                           self.params.v_max, out, self.tables,
                                           self.tables.pair_base(v))
        return out, max(0.0, float(gap))

    def _refine(self, rows: np.ndarray, v: np.ndarray, y0: np.ndarray, steps: int) -> np.ndarray:
        """Multi-start projected gradient descent on J_i(., v_-i) for ``rows``, -> (K, 3)."""
        vw = self.response_view(rows)
        k = rows.shape[0]
        vm = self.params.v_max
        eye = np.eye(3)
        offsets = np.concatenate([eye, -eye]) * (0.5 * vm)  # (6, 3)
        starts = np.concatenate([y0[None], v[rows][None], y0[None] + offsets[:, None, :]])
        y = self.project(starts)  # (S, K, 3)
        s = y.shape[0]
        f = self.response_costs(y, v, vw)  # (S, K)
        # Upper curvature bound of each J_i along any direction (phi'' <= 2 radially, the
        # tangential and obstacle-curvature parts are <= 0): a safe first step 1/L.
        n_pair = np.bincount(vw.p_src, minlength=k)
        n_obs = np.bincount(vw.o_src, minlength=k)
        lip = 2.0 * vw.a + 2.0 * self.dt**2 * (self.params.eta3 * n_pair
                                               + self.params.eta4 * n_obs)
        alpha = np.broadcast_to(1.0 / lip, (s, k)).copy()  # (S, K)
        h = 1e-6 * vm
        probe = np.concatenate([eye, -eye]) * h  # (6, 3)
        quiet = 0
        for _ in range(steps):
            yp = (y[None] + probe[:, None, None, :]).reshape(6 * s, k, 3)
            fp = self.response_costs(yp, v, vw).reshape(2, 3, s, k)
            grad = np.moveaxis((fp[0] - fp[1]) / (2.0 * h), 0, -1)  # (S, K, 3)
            trial = self.project(y - alpha[..., None] * grad)
            ft = self.response_costs(trial, v, vw)
            better = ft < f
            gain = float(np.max(np.where(better, f - ft, 0.0)))
            quiet = quiet + 1 if gain <= 1e-14 * float(np.max(np.abs(f))) else 0
            if quiet >= 3:
                break
            y = np.where(better[..., None], trial, y)
            f = np.where(better, ft, f)
            alpha = np.where(better, alpha * 1.5, alpha * 0.5)
        best = np.argmin(f, axis=0)  # (K,)
        return y[best, np.arange(k)]

    def nash_gap(self, v: np.ndarray, *, steps: int = 40) -> float:
        """Nikaido-Isoda epsilon: max_i [J_i(v) - min_y J_i(y, v_-i)], |y| <= v_max.

        Exact where the coupling is inactive at the closed-form response; elsewhere the
        inner minimum comes from ``best_response``'s local search, so the figure is a lower
        bound up to that search's accuracy (the current strategy is one of its starts, so
        it is never negative).
        """
        if self.n == 0:
            return 0.0
        v = np.asarray(v, dtype=float).reshape(self.n, 3)
        if ACCEL and v.flags.c_contiguous and self._own_c.flags.c_contiguous:
            # projection, closed form, pair base and best responses in one compiled call
            t = self.tables
            gap = kernels.nash_gap_kernel(v, int(steps), self.params.v_max, t.a, t.c, t.k,
                                          t.pptr, t.pdst, t.pdp, t.optr, t.okind, t.oprm,
                                          t.pos, t.sc)
            return max(0.0, float(gap))
        v = self.project(v)
        if ACCEL:
            return self._best_response_compiled(v, self.free_response(), steps)[1]
        y = self.best_response(v, steps=steps)
        j = self.response_costs(np.stack([v, y]), v)  # (2, N)
        return float(max(0.0, np.max(j[0] - j[1])))
