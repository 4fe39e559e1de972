"""Static obstacles in the mission frame (NED) and their signed distance fields.

Every shape answers one question, vectorised over any batch of points: how far is each
point from the surface (negative inside) and which surface point is nearest. The game
(clearance term), the avoider (repulsion from the nearest surface point) and the
metrics (minimum clearance) all use :class:`ObstacleSet`, so they agree on geometry.

Shapes are registered by name in :data:`SHAPES`; missions select them by that name.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sphere:
    """Ball of ``radius`` [m] around ``center`` [m, NED]."""

    center: tuple[float, float, float]
    radius: float

    kind = "sphere"


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder (pillar): axis through ``center_xy`` [m], spanning NED ``z_min..z_max``.

    NED z grows downwards, so ``z_min`` is the top (e.g. -5.0 for 5 m up) and ``z_max``
    the bottom (0.0 for the floor).
    """

    center_xy: tuple[float, float]
    radius: float
    z_min: float
    z_max: float

    kind = "cylinder"


@dataclass(frozen=True)
class Box:
    """Axis-aligned box (shelf, wall) between corners ``lo`` and ``hi`` [m, NED]."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    kind = "box"


Obstacle = Sphere | Cylinder | Box

SHAPES: dict[str, type] = {
    "sphere": Sphere,
    "cylinder": Cylinder,
    "pillar": Cylinder,
    "box": Box,
    "shelf": Box,
}
"""Obstacle shapes by the name a mission uses."""


def _inside_pick(candidates: np.ndarray, nearest_candidates: np.ndarray):
    """For inside points: choose the face with the smallest depth.

    candidates (..., F) depths to each face, nearest_candidates (..., F, 3).
    Returns (depth (...), point (..., 3)).
    """
    idx = np.argmin(candidates, axis=-1)
    depth = np.take_along_axis(candidates, idx[..., None], axis=-1)[..., 0]
    point = np.take_along_axis(nearest_candidates, idx[..., None, None], axis=-2)[..., 0, :]
    return depth, point


class ObstacleSet:
    """A fixed collection of obstacles, evaluated together.

    Results are ordered: spheres, then cylinders, then boxes, each in the order given
    (``self.order`` maps result column -> index in the input sequence).
    """

    def __init__(self, obstacles: Iterable[Obstacle] = ()):
        obs = list(obstacles)
        self.obstacles: tuple[Obstacle, ...] = tuple(obs)
        sph = [(i, o) for i, o in enumerate(obs) if isinstance(o, Sphere)]
        cyl = [(i, o) for i, o in enumerate(obs) if isinstance(o, Cylinder)]
        box = [(i, o) for i, o in enumerate(obs) if isinstance(o, Box)]
        self.order = np.array([i for i, _ in sph + cyl + box], dtype=int)
        self._sc = np.array([o.center for _, o in sph], dtype=float).reshape(-1, 3)
        self._sr = np.array([o.radius for _, o in sph], dtype=float)
        self._cc = np.array([o.center_xy for _, o in cyl], dtype=float).reshape(-1, 2)
        self._cr = np.array([o.radius for _, o in cyl], dtype=float)
        self._cz = np.array([(o.z_min, o.z_max) for _, o in cyl], dtype=float).reshape(-1, 2)
        self._blo = np.array([o.lo for _, o in box], dtype=float).reshape(-1, 3)
        self._bhi = np.array([o.hi for _, o in box], dtype=float).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.obstacles)

    def __bool__(self) -> bool:
        return bool(self.obstacles)

    def distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance to each surface and the nearest surface point.

        points (..., 3) -> (dist (..., K), nearest (..., K, 3)), K = len(self);
        dist < 0 inside an obstacle.
        """
        p = np.asarray(points, dtype=float)
        parts_d: list[np.ndarray] = []
        parts_q: list[np.ndarray] = []
        if len(self._sr):
            v = p[..., None, :] - self._sc  # (..., S, 3)
            r = np.linalg.norm(v, axis=-1)
            safe = np.where(r > 1e-12, r, 1.0)
            u = np.where((r > 1e-12)[..., None], v / safe[..., None], np.array([0.0, 0.0, -1.0]))
            parts_d.append(r - self._sr)
            parts_q.append(self._sc + self._sr[:, None] * u)
        if len(self._cr):
            parts = self._cylinder(p)
            parts_d.append(parts[0])
            parts_q.append(parts[1])
        if len(self._blo):
            parts = self._box(p)
            parts_d.append(parts[0])
            parts_q.append(parts[1])
        if not parts_d:
            return np.zeros((*p.shape[:-1], 0)), np.zeros((*p.shape[:-1], 0, 3))
        return np.concatenate(parts_d, axis=-1), np.concatenate(parts_q, axis=-2)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point to the nearest obstacle surface, (...); +inf if none."""
        d, _ = self.distance(points)
        if d.shape[-1] == 0:
            return np.full(np.asarray(points).shape[:-1], np.inf)
        return d.min(axis=-1)

    def _cylinder(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = p[..., None, :2] - self._cc  # (..., C, 2)
        rho = np.linalg.norm(h, axis=-1)
        safe = np.where(rho > 1e-12, rho, 1.0)
        dirn = np.where((rho > 1e-12)[..., None], h / safe[..., None], np.array([1.0, 0.0]))
        z = np.broadcast_to(p[..., None, 2], rho.shape)
        zmin, zmax = self._cz[:, 0], self._cz[:, 1]
        # Outside: the closest point of the solid.
        q_xy = self._cc + dirn * np.minimum(rho, self._cr)[..., None]
        q_z = np.clip(z, zmin, zmax)
        q = np.concatenate([q_xy, q_z[..., None]], axis=-1)
        d_out = np.linalg.norm(p[..., None, :] - q, axis=-1)
        inside = (rho < self._cr) & (z > zmin) & (z < zmax)
        # Inside: nearest of side wall, top cap, bottom cap.
        side = np.concatenate([self._cc + dirn * self._cr[:, None], z[..., None]], axis=-1)
        top = np.concatenate([np.broadcast_to(p[..., None, :2], h.shape),
                              np.broadcast_to(zmin, rho.shape)[..., None]], axis=-1)
        bottom = top.copy()
        bottom[..., 2] = np.broadcast_to(zmax, rho.shape)
        depths = np.stack([self._cr - rho, z - zmin, zmax - z], axis=-1)
        cands = np.stack([side, top, bottom], axis=-2)
        depth, q_in = _inside_pick(depths, cands)
        d = np.where(inside, -depth, d_out)
        q = np.where(inside[..., None], q_in, q)
        return d, q

    def _box(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pe = p[..., None, :]  # (..., 1, 3)
        q = np.clip(pe, self._blo, self._bhi)  # (..., B, 3)
        d_out = np.linalg.norm(pe - q, axis=-1)
        inside = np.all((pe > self._blo) & (pe < self._bhi), axis=-1)
        to_lo = pe - self._blo
        to_hi = self._bhi - pe
        depths = np.concatenate([to_lo, to_hi], axis=-1)  # (..., B, 6)
        base = np.broadcast_to(pe, q.shape)
        cands = np.repeat(base[..., None, :], 6, axis=-2).copy()  # (..., B, 6, 3)
        for a in range(3):
            cands[..., a, a] = self._blo[:, a]
            cands[..., 3 + a, a] = self._bhi[:, a]
        depth, q_in = _inside_pick(depths, cands)
        d = np.where(inside, -depth, d_out)
        q = np.where(inside[..., None], q_in, q)
        return d, q


def as_obstacle_set(obstacles: ObstacleSet | Sequence[Obstacle] | None) -> ObstacleSet:
    """Accept an ObstacleSet, a sequence of shapes, or None."""
    if isinstance(obstacles, ObstacleSet):
        return obstacles
    return ObstacleSet(obstacles or ())
