"""Obstacle avoidance: the improved orthogonal vector field (MOVF, DESIGN §5.4).

Each vehicle is pulled towards its own slot and pushed away from every obstacle surface it
is within ``d_safe`` of (Khatib's repulsion from the nearest surface point). Where the
push opposes the pull, a plain potential field stalls in a local minimum in front of the
obstacle; the orthogonal field instead removes the opposing part of the push, so what is
left steers the vehicle around the obstacle. The removal is blended in smoothly with a
cubic step of the angle between pull and push, so the command has no jumps.

Three additions make the field usable on real vehicles:

* **Tangent tie-break.** Exactly head-on the push has no sideways part left after the
  projection, and near head-on very little. The removed part is then partly turned into a
  sideways push, in the direction the push already leans to or, when it leans nowhere, to
  the right of the direction of travel in the horizontal plane (``z_down x pull``: heading
  north means deflecting east). Every vehicle follows the same rule, so a formation splits
  predictably and two vehicles meeting head-on pass each other on opposite sides.
* **Hard radius.** Closer than ``hard_radius`` to a surface nothing is projected away: the
  full push applies and the part of the pull into the nearest surface is dropped, so the
  field never points into the nearest obstacle there. The switch is ramped over
  ``hard_ramp`` metres outside the hard radius to keep the command continuous.
* **Pull ramp.** The projection is phased in with the size of the pull, so a vehicle
  sitting on its slot near an obstacle (pull direction set by position noise) does not see
  the push switch on and off.

Everything is vectorised over vehicles x obstacles; with ``neighbours=True`` the other
vehicles count as spherical obstacles (the improved-APF baseline), with vehicle pairs found
by a k-d tree so the cost grows with the number of close pairs, not N^2. Without
neighbours the same operations run as one compiled loop over the vehicles
(``commander.avoid_kernels.movf_kernel``, the same bits; ``avoid_kernels.ACCEL``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from commander import avoid_kernels
from commander.obstacles import Obstacle, ObstacleSet, as_obstacle_set, norm
from commander.params import check, param

_TINY = 1e-12
_D_FLOOR = 1e-3
"""Distances below this [m] (touching or inside) use it in the 1/d terms; the result is
saturated anyway, the floor only keeps the numbers finite."""
_TIE_LEAN = 0.05
"""Weight of the deterministic tangent when choosing the sideways direction (relative to
the push); above this sideways fraction the push's own lean decides the side."""


@dataclass(frozen=True)
class AvoidanceParams:
    """Gains of the vector field, chosen for small indoor quadrotors; the mission's
    ``avoidance`` section is built from these fields.

    The defaults assume vehicles of radius ~0.15 m flying at 0.3-1 m/s with obstacles
    (pillars, shelves) of a few decimetres: the field reaches 1 m from a surface, pushes
    at full speed about 0.45 m from it, and never lets a vehicle command itself into a
    surface closer than 0.3 m (twice the vehicle radius from its centre).
    """

    k_a: float = param(1.0, unit="1/s", gt=0, doc=(
        "Attraction gain: pull = k_a * (slot - position), 1 m/s per metre of error."))
    k_r: float = param(0.25, unit="m^3/s", ge=0, doc=(
        "Repulsion gain: push = k_r (1/d - 1/d_safe) / d^2; reaches 1 m/s at d ~ 0.45 m with "
        "d_safe = 1 m."))
    k_v: float = param(1.0, gt=0, doc="Output gain: v_obs = k_v * field.")
    d_safe: float = param(1.0, unit="m", gt=0, doc=(
        "Influence distance of every surface (measured from the vehicle's centre)."))
    mu: float = param(-0.3, gt=-1, lt=1, doc=(
        "Start of the projection blend, cos of the pull/push angle (below d2); at or below it "
        "(angle >= ~107 deg) the opposing part of the push is removed completely."))
    d2: float = param(0.0, gt=-1, le=1, doc=(
        "End of the projection blend (cos of the angle): at or above it nothing is removed."))
    v_m: float = param(1.0, unit="m/s", gt=0, doc="Saturation of the push and of the field.")
    hard_radius: float = param(0.3, unit="m", ge=0, doc=(
        "Closer than this to a surface nothing is projected away (full push)."))
    hard_ramp: float = param(0.1, unit="m", ge=0, doc=(
        "Width of the blend from the hard zone to the normal field, outside hard_radius."))
    tie_break: float = param(0.3, ge=0, doc=(
        "Minimum sideways push head-on, as a fraction of the removed opposing push; "
        "0 disables it."))
    pull_ramp: float = param(0.05, unit="m/s", ge=0, doc=(
        "The projection is phased in as the pull grows from pull_ramp to 2 pull_ramp. At its "
        "slot a vehicle's pull has no meaningful direction (position noise flips it), and a "
        "projection against it would make the command jump by the whole push; 0 disables it."))
    feedforward: bool = param(True, doc=(
        "Feed each slot's velocity forward into the attraction (the formation law passes "
        "it as slot_velocity), so a vehicle on a moving slot is not pulled behind it."))

    def __post_init__(self) -> None:
        check(self, "" if self.d2 > self.mu else
              f"d2 must be above mu (got d2={self.d2}, mu={self.mu})")


def cubic_coefficients(d1: float, d2: float) -> tuple[float, float, float, float]:
    """Coefficients (A, B, C, D) of sigma(x) = A x^3 + B x^2 + C x + D on [d1, d2].

    Derived from sigma(d1) = 1, sigma(d2) = 0, sigma'(d1) = sigma'(d2) = 0:
    sigma'(x) = 6 (x - d1)(x - d2) / (d2 - d1)^3, which integrates to
    A = -2/(d1-d2)^3, B = 3(d1+d2)/(d1-d2)^3, C = -6 d1 d2/(d1-d2)^3,
    D = (3 d1 d2^2 - d2^3)/(d1-d2)^3.
    (The seed's coefficient set, with B's sign restored, is 1 minus this: it rises from
    0 to 1; the field needs the falling step, full projection at x <= d1.)
    """
    if not d1 < d2:
        raise ValueError(f"need d1 < d2 (got d1={d1}, d2={d2})")
    k = (d1 - d2) ** 3
    return -2.0 / k, 3.0 * (d1 + d2) / k, -6.0 * d1 * d2 / k, (3.0 * d1 * d2**2 - d2**3) / k


def sigma(x: np.ndarray | float, d1: float, d2: float) -> np.ndarray:
    """Smooth cubic step: 1 for x <= d1, 0 for x >= d2, C1-continuous in between."""
    a, b, c, d = cubic_coefficients(d1, d2)
    x = np.asarray(x, dtype=float)
    inner = ((a * x + b) * x + c) * x + d
    return np.where(x <= d1, 1.0, np.where(x >= d2, 0.0, inner))


def sat(x: np.ndarray, limit: float) -> np.ndarray:
    """Radial saturation of vectors (..., 3): x if |x| <= limit, else limit * x / |x|."""
    x = np.asarray(x, dtype=float)
    n = norm(x)[..., None]
    return x * np.minimum(1.0, limit / np.maximum(n, _TINY))


def _khatib(d: np.ndarray, params: AvoidanceParams) -> np.ndarray:
    """Magnitude of Khatib's repulsion k_r (1/d - 1/d_safe)/d^2 for d <= d_safe, else 0."""
    dc = np.maximum(d, _D_FLOOR)
    mag = params.k_r * (1.0 / dc - 1.0 / params.d_safe) / dc**2
    return np.where(d <= params.d_safe, mag, 0.0)


def _outward_normals(
    q: np.ndarray, dist: np.ndarray, nearest: np.ndarray, obstacles: ObstacleSet
) -> np.ndarray:
    """Unit normals pointing out of each obstacle at the vehicle, (N, K, 3).

    From the nearest surface point: (q - c)/|q - c| outside, reversed inside. A vehicle
    exactly on a surface has q == c; there the normal is the gradient of the distance
    field, by central differences (rare, so computed only for those points).
    """
    v = q[:, None, :] - nearest  # (N, K, 3)
    n = norm(v)  # (N, K)
    sign = np.where(dist < 0.0, -1.0, 1.0)
    normals = sign[..., None] * v / np.maximum(n, _TINY)[..., None]
    if n.min(initial=np.inf) < 1e-9:
        on_surface = n < 1e-9
        rows, cols = np.nonzero(on_surface)
        h = 1e-6
        grad = np.zeros((rows.size, 3))
        for axis in range(3):  # three axes, not a per-vehicle loop
            e = np.zeros(3)
            e[axis] = h
            hi, _ = obstacles.distance(q[rows] + e)
            lo, _ = obstacles.distance(q[rows] - e)
            grad[:, axis] = (hi[np.arange(rows.size), cols] - lo[np.arange(rows.size), cols]) / (
                2 * h
            )
        gn = norm(grad)[:, None]
        normals[rows, cols] = np.where(gn > _TINY, grad / np.maximum(gn, _TINY), [0.0, 0.0, -1.0])
    return normals


def _neighbour_terms(
    q: np.ndarray, params: AvoidanceParams, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Repulsion from the other vehicles as spheres of ``radius``.

    Returns (push (N, 3), distance to the nearest other vehicle's surface (N,), outward
    normal from it (N, 3)). Pairs farther apart than d_safe + 2 radius are pruned by a
    k-d tree before anything else is computed.
    """
    n = q.shape[0]
    push = np.zeros((n, 3))
    dmin = np.full(n, np.inf)
    nmin = np.zeros((n, 3))
    if n < 2:
        return push, dmin, nmin
    pairs = cKDTree(q).query_pairs(params.d_safe + 2.0 * radius, output_type="ndarray")
    if pairs.size == 0:
        return push, dmin, nmin
    i, j = pairs[:, 0], pairs[:, 1]  # (M,), i < j
    diff = q[i] - q[j]  # (M, 3): from j to i
    dist = norm(diff)
    # Coincident vehicles: separate along north (i) / south (j), deterministically.
    unit = np.where(
        (dist > _TINY)[:, None], diff / np.maximum(dist, _TINY)[:, None], [1.0, 0.0, 0.0]
    )
    d = dist - radius  # (M,) centre of one to the surface of the other
    f = _khatib(d, params)[:, None] * unit  # (M, 3) push on i; -f on j
    np.add.at(push, i, f)
    np.add.at(push, j, -f)
    who = np.concatenate([i, j])  # (2M,)
    dd = np.concatenate([d, d])
    nn = np.concatenate([unit, -unit])
    np.minimum.at(dmin, who, dd)
    best = dd <= dmin[who]
    nmin[who[best]] = nn[best]
    return push, dmin, nmin


def _horizontal_tangent(a: np.ndarray) -> np.ndarray:
    """Unit vector z_down x a (rotate a by +90 deg about NED down: to the right), (N, 3).

    For a vertical or zero pull, east.
    """
    t = np.zeros_like(a)
    t[:, 0], t[:, 1] = -a[:, 1], a[:, 0]
    tn = norm(t)[:, None]
    if tn.min(initial=np.inf) > 1e-9:  # the usual case: a horizontal part in every pull
        return t / tn
    return np.where(tn > 1e-9, t / np.maximum(tn, _TINY), [0.0, 1.0, 0.0])


def movf(
    positions: np.ndarray,
    slots: np.ndarray,
    obstacles: ObstacleSet | Sequence[Obstacle] | None,
    params: AvoidanceParams = AvoidanceParams(),
    *,
    neighbours: bool = False,
    vehicle_radius: float = 0.0,
    slot_velocity: np.ndarray | None = None,
) -> np.ndarray:
    """Obstacle-avoiding velocity of every vehicle, v_obs = k_v * Phi_movf, (N, 3).

    positions (N, 3) q_i and slots (N, 3) P_i [m, NED]; obstacles: the static obstacles.
    With ``neighbours`` the other vehicles are spheres of ``vehicle_radius`` as well.
    ``slot_velocity`` (N, 3) [m/s], when given, is fed forward into the attraction
    (Phi_a = -k_a (q - P) + dP/dt / k_v): a purely proportional pull trails a moving slot by
    |dP/dt| / k_a, which the blend with the game turns into a steady formation error
    (about 7 cm at 0.3 m/s with the defaults). This is an addition to DESIGN 5.4.
    """
    q = np.asarray(positions, dtype=float).reshape(-1, 3)  # (N, 3)
    slot = np.asarray(slots, dtype=float).reshape(-1, 3)  # (N, 3)
    obs = as_obstacle_set(obstacles)
    n = q.shape[0]
    if not neighbours and avoid_kernels.ACCEL:
        out = _movf_compiled(q, slot, obs, params, slot_velocity)
        if out is not None:
            return out

    a = -params.k_a * (q - slot)  # (N, 3) attraction
    if slot_velocity is not None:
        a = a + np.asarray(slot_velocity, dtype=float).reshape(-1, 3) / params.k_v
    r = np.zeros((n, 3))  # summed repulsion
    dmin = np.full(n, np.inf)  # distance to the nearest surface of anything
    nmin = np.zeros((n, 3))  # outward normal there
    if obs:
        dist, nearest = obs.distance(q)  # (N, K), (N, K, 3)
        normals = _outward_normals(q, dist, nearest, obs)  # (N, K, 3)
        r += (_khatib(dist, params)[..., None] * normals).sum(axis=1)
        k = np.argmin(dist, axis=1)
        rows = np.arange(n)
        dmin = dist[rows, k]
        nmin = normals[rows, k]
    if neighbours:
        push, dn, nn = _neighbour_terms(q, params, vehicle_radius)
        r += push
        closer = dn < dmin
        dmin = np.where(closer, dn, dmin)
        nmin = np.where(closer[:, None], nn, nmin)

    rs = sat(r, params.v_m)  # (N, 3)
    na = norm(a)  # (N,)
    nr = norm(rs)
    both = (na > _TINY) & (nr > _TINY)
    cos_chi = np.where(both, (a * rs).sum(-1) / np.maximum(na * nr, _TINY), 1.0)
    gamma = sigma(np.clip(cos_chi, -1.0, 1.0), params.mu, params.d2)  # (N,)
    if params.hard_ramp > 0.0:
        hard = sigma(dmin, params.hard_radius, params.hard_radius + params.hard_ramp)
    else:
        hard = (dmin <= params.hard_radius).astype(float)
    gamma = gamma * (1.0 - hard)
    if params.pull_ramp > 0.0:
        gamma = gamma * (1.0 - sigma(na, params.pull_ramp, 2.0 * params.pull_ramp))

    a_hat = a / np.maximum(na, _TINY)[:, None]  # zero where a is zero
    r_along = (rs * a_hat).sum(-1)  # (N,) signed component of the push along the pull
    r_perp = rs - r_along[:, None] * a_hat
    projected = rs - (gamma * r_along)[:, None] * a_hat  # P sat(Phi_r), P = I - g a a^T/|a|^2

    # Tie-break: keep a sideways push of at least tie_break x the removed opposing push.
    perp = norm(r_perp)
    floor = params.tie_break * gamma * np.maximum(0.0, -r_along)
    # Side: the push's own lean, or the deterministic tangent when it leans by less than
    # _TIE_LEAN. Normalising by at least _TIE_LEAN |push| (not to unit length) makes the
    # added push fade out, instead of flipping, at the watershed between the two sides.
    lean = r_perp + _TIE_LEAN * nr[:, None] * _horizontal_tangent(a)
    lean /= np.maximum(norm(lean), np.maximum(_TIE_LEAN * nr, _TINY))[:, None]
    projected += np.maximum(0.0, floor - perp)[:, None] * lean

    # Hard zone: drop the part of the pull that points into the nearest surface.
    into = np.minimum(0.0, (a * nmin).sum(-1))  # (N,) <= 0
    a_eff = a - (hard * into)[:, None] * nmin

    return params.k_v * sat(a_eff + projected, params.v_m)


def _kernel_constants(params: AvoidanceParams) -> tuple[np.ndarray, np.ndarray]:
    """The scalars and the three cubic steps' coefficients ``movf_kernel`` reads, (14,)
    and (3, 4) (cached per parameter set)."""
    got = _CONSTANTS.get(id(params))  # by identity: hashing the fields costs more
    if got is not None and got[0] is params:
        return got[1], got[2]
    got = _CONSTANTS_BY_VALUE.get(params)
    if got is None:
        hard_hi = params.hard_radius + params.hard_ramp
        pull_hi = 2.0 * params.pull_ramp
        prm = np.array([params.k_a, params.k_r, params.k_v, params.d_safe, params.v_m,
                        params.hard_radius, params.hard_ramp, params.tie_break,
                        params.pull_ramp, params.mu, params.d2, hard_hi, pull_hi, _TIE_LEAN])
        cub = np.zeros((3, 4))
        cub[0] = cubic_coefficients(params.mu, params.d2)
        if params.hard_ramp > 0.0:
            cub[1] = cubic_coefficients(params.hard_radius, hard_hi)
        if params.pull_ramp > 0.0:
            cub[2] = cubic_coefficients(params.pull_ramp, pull_hi)
        got = _CONSTANTS_BY_VALUE[params] = (prm, cub)
    if len(_CONSTANTS) < 64:
        _CONSTANTS[id(params)] = (params, *got)  # holds params: its id stays its own
    return got


_CONSTANTS_BY_VALUE: dict[AvoidanceParams, tuple[np.ndarray, np.ndarray]] = {}
_CONSTANTS: dict[int, tuple[AvoidanceParams, np.ndarray, np.ndarray]] = {}
_NO_FEED = np.zeros((0, 3))


def _movf_compiled(q: np.ndarray, slot: np.ndarray, obs: ObstacleSet,
                   params: AvoidanceParams, slot_velocity: np.ndarray | None
                   ) -> np.ndarray | None:
    """``movf`` without neighbours by ``avoid_kernels.movf_kernel`` (the same bits); None
    when the kernel leaves the call to the numpy path (a vehicle on a surface)."""
    n = q.shape[0]
    if obs:
        dist, nearest = obs.distance(q)
    else:
        dist, nearest = np.zeros((n, 0)), np.zeros((n, 0, 3))
    sv = (_NO_FEED if slot_velocity is None
          else np.ascontiguousarray(slot_velocity, dtype=float).reshape(n, 3))
    prm, cub = _kernel_constants(params)
    out = np.empty((n, 3))
    if not avoid_kernels.movf_kernel(np.ascontiguousarray(q), np.ascontiguousarray(slot), sv,
                                     np.ascontiguousarray(dist),
                                     np.ascontiguousarray(nearest), prm, cub, out):
        return None
    return out


def influence(
    positions: np.ndarray,
    obstacles: ObstacleSet | Sequence[Obstacle] | None,
    params: AvoidanceParams = AvoidanceParams(),
) -> np.ndarray:
    """True where a vehicle's centre is within ``d_safe`` of any obstacle surface, (N,)."""
    q = np.asarray(positions, dtype=float).reshape(-1, 3)
    return as_obstacle_set(obstacles).clearance(q) <= params.d_safe
