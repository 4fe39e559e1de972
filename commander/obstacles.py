"""Static obstacles in the mission frame (NED): one class per shape, everything about it there.

Layout (which module owns what, imports go left to right only):

    commander.obstacles  <-  commander.kernels  <-  commander.game  <-  commander.solvers
    (shapes, ObstacleSet)    (compiled loops)       (the tick's game)   (searches of it)

A shape class defines in one place every fact the rest of the program needs about it:

* ``surface(points, rows)``: signed distance (negative inside) and nearest surface point,
  vectorised over points and over every shape of the kind (:class:`ObstacleSet`, used by
  the avoider for the repulsion and by the metrics for clearance);
* ``sdf(q, packed)``: the closed-form signed distance the game evaluates thousands of times
  a tick, each point to its own shape (:class:`ShapeTable`);
* ``packed()`` and ``sdf1``: the shape as a kind code and a fixed-width row of floats, and
  its distance as a scalar function of that row, which ``commander.kernels`` compiles
  into its per-kind branch (the kernels are generated from :data:`KINDS`, so they need no
  edit when a shape is added);
* ``top_view()`` / ``view_3d()``: what ``commander.plot`` draws, as plain artist data;
* ``mission`` and ``from_mission``: the keys of its entry in a mission's ``obstacles``
  list (each a :class:`MissionField` of a few forms: point, xy, length, ...) and the shape
  those keys describe; ``commander.mission`` generates the entry's YAML model from them.

Shapes are registered with :func:`shape` under the names a mission uses (:data:`SHAPES`)
and under their kind code (:data:`KINDS`). Adding a shape means one class here plus its
tests. A shape must be defined in this file, not registered later from elsewhere: the
compiled per-kind branch (``commander.kernels.sdf_one``) is generated from :data:`KINDS`
once, when ``commander.kernels`` is imported, and numba's disk cache of the game kernels
is keyed on this file's source. A shape registered afterwards is understood by the
mission, the drawing, :class:`ObstacleSet`, :class:`ShapeTable` and the game's numpy path
(``IVYSWARM_NO_NUMBA=1``), but not by the compiled game; :func:`shape` warns when that
happens.
"""

from __future__ import annotations

import math
import sys
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import astuple, dataclass
from typing import Any, ClassVar, Literal

import numpy as np

PACKED_WIDTH = 6
"""Floats per shape in the compiled kernels' parameter rows (``Shape.packed``)."""

REQUIRED: Any = object()
"""The default of a mission key that must be given."""


@dataclass(frozen=True)
class MissionField:
    """One key of a shape's entry in a mission's ``obstacles`` list.

    The form names what YAML may hold there, validated by ``commander.mission``:
    ``point`` a point [n, e, d] NED or {north, east, alt} [m]; ``xy`` [north, east] [m];
    ``length`` a number > 0 [m]; ``lengths`` three numbers > 0 [m]; ``altitude`` any
    number [m]. A default of None makes the key optional and its value None when left out.
    """

    form: Literal["point", "xy", "length", "lengths", "altitude"]
    doc: str
    default: Any = REQUIRED


class Shape:
    """What every obstacle shape defines. Subclasses are frozen dataclasses of their
    geometry [m, NED], registered with :func:`shape`."""

    kind: ClassVar[str]
    """The shape's own name (the first name it was registered under)."""
    code: ClassVar[int]
    """Kind code of the compiled kernels: the index of the class in :data:`KINDS`."""
    names: ClassVar[tuple[str, ...]]
    """Every name a mission may give it (``kind`` first)."""
    mission: ClassVar[dict[str, MissionField]]
    """The keys of its mission entry besides ``type`` and ``name``, in YAML order."""

    @classmethod
    def from_mission(cls, **keys: Any) -> Shape:  # pragma: no cover - every shape overrides
        """The shape a mission entry describes, from its validated ``mission`` keys.

        Raises ValueError for keys that are each valid but describe no shape together;
        the mission shows the message at the entry's path.
        """
        raise NotImplementedError

    def row(self) -> tuple[float, ...]:
        """The shape's fields as one row of its kind's table for ``surface``."""
        flat: list[float] = []
        for value in astuple(self):
            flat.extend(value if isinstance(value, tuple | list) else (value,))
        return tuple(float(x) for x in flat)

    @classmethod
    def table(cls, shapes: Sequence[Shape]) -> np.ndarray:
        """Rows of several shapes of this kind, (K, W)."""
        rows = [s.row() for s in shapes]
        width = len(rows[0]) if rows else 0
        return np.array(rows, dtype=float).reshape(len(rows), width)

    def packed(self) -> tuple[float, ...]:  # pragma: no cover - every shape overrides
        """The ``PACKED_WIDTH`` parameters of ``sdf`` and ``sdf1`` (unused ones 0)."""
        raise NotImplementedError

    @staticmethod
    def surface(p: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance and nearest surface point of points p (..., 3) to every shape
        of ``rows`` (K, W): -> (dist (..., K), nearest (..., K, 3))."""
        raise NotImplementedError  # pragma: no cover

    @staticmethod
    def sdf(q: np.ndarray, prm: np.ndarray) -> np.ndarray:
        """Signed distance of each q (..., K, 3) to its own shape, prm (K, 6) packed rows,
        -> (..., K); the same operations as ``sdf1``."""
        raise NotImplementedError  # pragma: no cover

    @staticmethod
    def sdf1(p0, p1, p2, p3, p4, p5, q0, q1, q2):
        """Scalar signed distance of point q to the shape packed as p0..p5 (compiled by
        ``commander.kernels``; plain ``math`` only)."""
        raise NotImplementedError  # pragma: no cover

    def top_view(self) -> tuple[str, dict]:  # pragma: no cover - every shape overrides
        """Footprint seen from above: a ``matplotlib.patches`` class name and its keyword
        arguments, in plot axes (x east, y north) [m]."""
        raise NotImplementedError

    def view_3d(self) -> list[tuple[str, tuple]]:  # pragma: no cover
        """3-D artists: (Axes3D method name, positional arguments), in (east, north, up)."""
        raise NotImplementedError

    def scene_primitive(self) -> tuple[str, np.ndarray, np.ndarray]:  # pragma: no cover
        """The shape as a 3-D scene primitive (Foxglove's scene, ``commander.mcap_export``):
        ``("sphere" | "cylinder" | "cube", centre (3,) [m, NED], size (3,) [m] along n, e,
        d)``, the cylinder's axis along d."""
        raise NotImplementedError


KINDS: list[type[Shape]] = []
"""Shape classes by kind code (``KINDS[cls.code] is cls``)."""

SHAPES: dict[str, type[Shape]] = {}
"""Obstacle shapes by the name a mission uses."""


def shape(*names: str):
    """Class decorator: register a shape under its kind code and the mission ``names``
    (the first is its own name, ``kind``)."""

    def deco(cls: type[Shape]) -> type[Shape]:
        if getattr(sys.modules.get("commander.kernels"), "sdf_one", None) is not None:
            warnings.warn(
                f"obstacle shape {names[0]!r} registered after commander.kernels generated its "
                "per-kind branch: the compiled game cannot measure it (define shapes in "
                "commander/obstacles.py, or run with IVYSWARM_NO_NUMBA=1)",
                RuntimeWarning, stacklevel=2)
        cls.kind = names[0]
        cls.names = names
        cls.code = len(KINDS)
        KINDS.append(cls)
        for name in names:
            SHAPES[name] = cls
        return cls

    return deco


def norm(u: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of u (..., D), (...).

    For D <= 3 the squares are summed left to right, as ``np.linalg.norm(u, axis=-1)``
    does, so the result has the same bits (``tests/test_obstacles.py`` holds the two
    together) at a fraction of the cost: numpy reduces a short axis element by element.
    """
    if u.shape[-1] > 3:
        return np.linalg.norm(u, axis=-1)
    s = u[..., 0] * u[..., 0]
    for k in range(1, u.shape[-1]):
        s += u[..., k] * u[..., k]
    return np.sqrt(s)


def _hypot(x: np.ndarray, y: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
    """``norm`` of the vectors with components x, y[, z] (each (...)), (...)."""
    s = x * x + y * y
    if z is not None:
        s += z * z
    return np.sqrt(s)


def _cylinder_surface_compiled(p: np.ndarray, rows: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray] | None:
    """``Cylinder.surface`` by ``commander.avoid_kernels.cylinder_surface_kernel`` (the
    same bits), or None where it leaves the call to the numpy path: no compiled kernels
    (``avoid_kernels.ACCEL``, imported here on first use so that this module loads no
    numba), arguments other than float64 arrays, a point on an axis or inside."""
    global _AVOID_KERNELS
    if _AVOID_KERNELS is None:
        from commander import avoid_kernels

        _AVOID_KERNELS = avoid_kernels if avoid_kernels.ACCEL else False
    if (_AVOID_KERNELS is False or type(p) is not np.ndarray or p.dtype != np.float64
            or p.ndim < 1 or p.shape[-1] != 3 or type(rows) is not np.ndarray
            or rows.dtype != np.float64 or rows.ndim != 2 or rows.shape[1] < 5):
        return None
    lead = p.shape[:-1]
    c = rows.shape[0]
    dist = np.empty((*lead, c))
    near = np.empty((*lead, c, 3))
    if not _AVOID_KERNELS.cylinder_surface_kernel(
            np.ascontiguousarray(p).reshape(-1, 3), np.ascontiguousarray(rows),
            dist.reshape(-1, c), near.reshape(-1, c, 3)):
        return None
    return dist, near


_AVOID_KERNELS: Any = None
"""``commander.avoid_kernels`` once imported, False without its compiled kernels."""


def _face_pick(depths: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For points inside a solid: the face of smallest depth (the first on a tie), its
    depth negated and its nearest point. depths (M, F), faces (M, F, 3) -> ((M,), (M, 3))."""
    idx = np.argmin(depths, axis=-1)
    rows = np.arange(depths.shape[0])
    return -depths[rows, idx], faces[rows, idx]


def _norm_last(u: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...k,...k->...", u, u))


_UP = np.array([0.0, 0.0, -1.0])
_NORTH2 = np.array([1.0, 0.0])


@shape("sphere")
@dataclass(frozen=True)
class Sphere(Shape):
    """Ball of ``radius`` [m] around ``center`` [m, NED]."""

    center: tuple[float, float, float]
    radius: float

    mission: ClassVar[dict[str, MissionField]] = {
        "center": MissionField("point", "[n, e, d] NED or {north, east, alt} [m]."),
        "radius": MissionField("length", "[m]."),
    }

    @classmethod
    def from_mission(cls, center, radius) -> Sphere:
        return cls(center=tuple(center), radius=radius)

    def packed(self) -> tuple[float, ...]:
        return (*self.center, self.radius, 0.0, 0.0)

    @staticmethod
    def surface(p, rows):
        c, rad = rows[:, :3], rows[:, 3]
        v = p[..., None, :] - c  # (..., S, 3)
        r = norm(v)  # (..., S)
        if r.min(initial=np.inf) > 1e-12:  # the usual case: no point at a centre
            u = v / r[..., None]
        else:  # straight up from a centre
            ok = r > 1e-12
            u = np.where(ok[..., None], v / np.where(ok, r, 1.0)[..., None], _UP)
        return r - rad, c + rad[:, None] * u

    @staticmethod
    def sdf(q, prm):
        return _norm_last(q - prm[:, :3]) - prm[:, 3]

    @staticmethod
    def sdf1(p0, p1, p2, p3, p4, p5, q0, q1, q2):
        u0, u1, u2 = q0 - p0, q1 - p1, q2 - p2
        return math.sqrt(u0 * u0 + u1 * u1 + u2 * u2) - p3

    def top_view(self):
        return "Circle", {"xy": (self.center[1], self.center[0]), "radius": self.radius}

    def view_3d(self):
        u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 20), np.linspace(0, np.pi, 12))
        c, r = self.center, self.radius
        return [("plot_surface", (c[1] + r * np.cos(u) * np.sin(v),
                                  c[0] + r * np.sin(u) * np.sin(v), -c[2] + r * np.cos(v)))]

    def scene_primitive(self):
        return "sphere", np.asarray(self.center, float), np.full(3, 2.0 * self.radius)


@shape("cylinder", "pillar")
@dataclass(frozen=True)
class Cylinder(Shape):
    """Vertical cylinder (pillar): axis through ``center_xy`` [m], spanning NED ``z_min..z_max``.

    NED z grows downwards, so ``z_min`` is the top (e.g. -5.0 for 5 m up) and ``z_max``
    the bottom (0.0 for the floor). Vehicles outside the formation are kept clear of as
    pillars too (``commander.tick``).
    """

    center_xy: tuple[float, float]
    radius: float
    z_min: float
    z_max: float

    mission: ClassVar[dict[str, MissionField]] = {
        "center": MissionField("xy", "[north, east] of the axis [m]."),
        "radius": MissionField("length", "[m]."),
        "height": MissionField("length", "Altitude of the top [m]."),
        "base": MissionField("altitude", "Altitude of the bottom [m].", 0.0),
    }

    @classmethod
    def from_mission(cls, center, radius, height, base) -> Cylinder:
        if height <= base:
            raise ValueError(f"height must be above base (got {height} <= {base})")
        return cls(center_xy=tuple(center), radius=radius, z_min=-height, z_max=-base)

    def packed(self) -> tuple[float, ...]:
        return (*self.center_xy, self.radius, self.z_min, self.z_max, 0.0)

    @staticmethod
    def surface(p, rows):
        fast = _cylinder_surface_compiled(p, rows)
        if fast is not None:
            return fast
        return Cylinder._surface_numpy(p, rows)

    @staticmethod
    def _surface_numpy(p, rows):
        """The reference of ``surface`` (``avoid_kernels.cylinder_surface_kernel``)."""
        cx, cy, cr, zmin, zmax = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4]
        px, py, pz = p[..., 0, None], p[..., 1, None], p[..., 2, None]  # (..., 1)
        hx, hy = px - cx, py - cy  # (..., C) from the axis
        rho = _hypot(hx, hy)
        if rho.min(initial=np.inf) > 1e-12:  # the usual case: no point on an axis
            ux, uy = hx / rho, hy / rho
        else:  # north from the axis
            ok = rho > 1e-12
            safe = np.where(ok, rho, 1.0)
            ux, uy = np.where(ok, hx / safe, 1.0), np.where(ok, hy / safe, 0.0)
        # Outside: the closest point of the solid.
        m = np.minimum(rho, cr)
        q = np.empty((*rho.shape, 3))
        q[..., 0], q[..., 1] = cx + ux * m, cy + uy * m
        q[..., 2] = np.clip(pz, zmin, zmax)
        dist = _hypot(px - q[..., 0], py - q[..., 1], pz - q[..., 2])
        inside = rho < cr
        if inside.any():
            inside &= (pz > zmin) & (pz < zmax)
        if inside.any():  # nearest of side wall, top cap, bottom cap
            k = np.nonzero(inside)[-1]  # (M,) cylinder of each point inside
            r_in, z_in = rho[inside], np.broadcast_to(pz, rho.shape)[inside]
            faces = np.empty((k.size, 3, 3))
            faces[:, 0, 0] = cx[k] + ux[inside] * cr[k]
            faces[:, 0, 1] = cy[k] + uy[inside] * cr[k]
            faces[:, 0, 2] = z_in
            faces[:, 1:, 0] = np.broadcast_to(px, rho.shape)[inside][:, None]
            faces[:, 1:, 1] = np.broadcast_to(py, rho.shape)[inside][:, None]
            faces[:, 1, 2], faces[:, 2, 2] = zmin[k], zmax[k]
            depths = np.stack([cr[k] - r_in, z_in - zmin[k], zmax[k] - z_in], axis=-1)
            dist[inside], q[inside] = _face_pick(depths, faces)
        return dist, q

    @staticmethod
    def sdf(q, prm):
        dx = _norm_last(q[..., :2] - prm[:, :2]) - prm[:, 2]
        z = q[..., 2]
        dz = np.maximum(prm[:, 3] - z, z - prm[:, 4])
        out = np.hypot(np.maximum(dx, 0.0), np.maximum(dz, 0.0))
        return out + np.minimum(np.maximum(dx, dz), 0.0)

    @staticmethod
    def sdf1(p0, p1, p2, p3, p4, p5, q0, q1, q2):
        h0, h1 = q0 - p0, q1 - p1
        dx = math.sqrt(h0 * h0 + h1 * h1) - p2
        dz = max(p3 - q2, q2 - p4)
        return math.hypot(max(dx, 0.0), max(dz, 0.0)) + min(max(dx, dz), 0.0)

    def top_view(self):
        return "Circle", {"xy": (self.center_xy[1], self.center_xy[0]), "radius": self.radius}

    def view_3d(self):
        th_g, z_g = np.meshgrid(np.linspace(0, 2 * np.pi, 30), np.array([-self.z_max,
                                                                          -self.z_min]))
        (n, e), r = self.center_xy, self.radius
        return [("plot_surface", (e + r * np.sin(th_g), n + r * np.cos(th_g), z_g))]

    def scene_primitive(self):
        centre = np.array([*self.center_xy, 0.5 * (self.z_min + self.z_max)])
        return "cylinder", centre, np.array([2 * self.radius, 2 * self.radius,
                                             self.z_max - self.z_min])


@shape("box", "shelf")
@dataclass(frozen=True)
class Box(Shape):
    """Axis-aligned box (shelf, wall) between corners ``lo`` and ``hi`` [m, NED].

    Packed for the kernels as centre and half sizes, the form of its closed-form distance.
    A mission gives either the corners or a footprint ``center`` and ``size`` on a ``base``.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    mission: ClassVar[dict[str, MissionField]] = {
        "lo": MissionField("point", "Corner of the smallest n, e, d [m].", None),
        "hi": MissionField("point", "Corner of the largest n, e, d [m].", None),
        "center": MissionField("xy", "[north, east] of the footprint centre [m].", None),
        "size": MissionField("lengths", "[length north, width east, height] [m].", None),
        "base": MissionField(
            "altitude", "Altitude of the bottom for the center/size form [m].", 0.0),
    }

    @classmethod
    def from_mission(cls, lo, hi, center, size, base) -> Box:
        corners = lo is not None and hi is not None
        footprint = center is not None and size is not None
        partial = (lo is None) != (hi is None) or (center is None) != (size is None)
        if corners == footprint or partial:
            raise ValueError("give either lo and hi, or center and size")
        if corners:
            if not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"lo must be below hi on every axis (got {lo}, {hi})")
            return cls(lo=tuple(lo), hi=tuple(hi))
        (cn, ce), (ln, we, h) = center, size
        return cls(lo=(cn - ln / 2, ce - we / 2, -(base + h)), hi=(cn + ln / 2, ce + we / 2, -base))

    def packed(self) -> tuple[float, ...]:
        lo, hi = np.asarray(self.lo, dtype=float), np.asarray(self.hi, dtype=float)
        return (*(0.5 * (lo + hi)).tolist(), *(0.5 * (hi - lo)).tolist())

    @staticmethod
    def surface(p, rows):
        blo, bhi = rows[:, :3], rows[:, 3:]
        pe = p[..., None, :]  # (..., 1, 3)
        q = np.clip(pe, blo, bhi)  # (..., B, 3)
        dist = norm(pe - q)  # (..., B)
        if not dist.min(initial=np.inf) > 0.0:  # some point in a closed box: inside?
            inside = ((pe > blo) & (pe < bhi)).all(axis=-1)
            if inside.any():  # nearest of the six faces
                k = np.nonzero(inside)[-1]  # (M,) box of each point inside
                p_in = np.broadcast_to(pe, q.shape)[inside]  # (M, 3)
                depths = np.concatenate([p_in - blo[k], bhi[k] - p_in], axis=-1)  # (M, 6)
                faces = np.repeat(p_in[:, None, :], 6, axis=1)  # (M, 6, 3)
                axes = np.arange(3)
                faces[:, axes, axes] = blo[k]
                faces[:, 3 + axes, axes] = bhi[k]
                dist[inside], q[inside] = _face_pick(depths, faces)
        return dist, q

    @staticmethod
    def sdf(q, prm):
        u = np.abs(q - prm[:, :3]) - prm[:, 3:]
        out = _norm_last(np.maximum(u, 0.0))
        return out + np.minimum(u.max(axis=-1), 0.0)

    @staticmethod
    def sdf1(p0, p1, p2, p3, p4, p5, q0, q1, q2):
        u0 = abs(q0 - p0) - p3
        u1 = abs(q1 - p1) - p4
        u2 = abs(q2 - p2) - p5
        e0, e1, e2 = max(u0, 0.0), max(u1, 0.0), max(u2, 0.0)
        return math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) + min(max(u0, max(u1, u2)), 0.0)

    def top_view(self):
        (n0, e0, _), (n1, e1, _) = self.lo, self.hi
        return "Rectangle", {"xy": (e0, n0), "width": e1 - e0, "height": n1 - n0}

    def view_3d(self):
        (x0, y0, z0), (x1, y1, z1) = self.lo, self.hi
        return [("plot", ([y0, y1, y1, y0, y0], [x0, x0, x1, x1, x0], [zz] * 5))
                for zz in (-z0, -z1)]

    def scene_primitive(self):
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        return "cube", 0.5 * (lo + hi), hi - lo


Obstacle = Shape
"""Any registered obstacle shape (the name the game and the avoider annotate with)."""


def _kind_groups(obstacles: Sequence[Shape]) -> list[tuple[type[Shape], list[int]]]:
    """Indices of the obstacles of each kind, kinds in code order, [] kinds left out."""
    for o in obstacles:
        if not isinstance(o, Shape):
            raise TypeError(f"not an obstacle shape: {o!r}")
    groups = [(cls, [i for i, o in enumerate(obstacles) if o.code == cls.code])
              for cls in KINDS]
    return [(cls, idx) for cls, idx in groups if idx]


_RECENT = 4
"""Answers of ``ObstacleSet.distance`` kept for the same points asked again."""


class ObstacleSet:
    """A fixed collection of obstacles, evaluated together.

    Results are grouped by kind (in :data:`KINDS` order: spheres, cylinders, boxes), each
    in the order given (``self.order`` maps result column -> index in the input sequence).
    """

    def __init__(self, obstacles: Iterable[Shape] = ()):
        obs = list(obstacles)
        self.obstacles: tuple[Shape, ...] = tuple(obs)
        groups = _kind_groups(obs)
        self.order = np.array([i for _, idx in groups for i in idx], dtype=int)
        self._groups = [(cls, cls.table([obs[i] for i in idx])) for cls, idx in groups]
        self._recent: list[tuple[tuple, np.ndarray, np.ndarray]] = []
        """The last ``_RECENT`` calls of ``distance``, newest first: ((shape, bytes) of
        its points, dist, nearest)."""

    def __len__(self) -> int:
        return len(self.obstacles)

    def __bool__(self) -> bool:
        return bool(self.obstacles)

    def distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance to each surface and the nearest surface point.

        points (..., 3) -> (dist (..., K), nearest (..., K, 3)), K = len(self);
        dist < 0 inside an obstacle. The arrays are read-only: the last few answers are
        kept and given again for the same points (a tick asks three times, for the game,
        the avoider and the safety filter, about the same positions, and the game's
        per-vehicle search asks about groups of them in between).
        """
        p = np.asarray(points, dtype=float)
        key = (p.shape, p.tobytes())
        for hit in self._recent:
            if hit[0] == key:
                return hit[1], hit[2]
        if not self._groups:
            dist, near = np.zeros((*p.shape[:-1], 0)), np.zeros((*p.shape[:-1], 0, 3))
        elif len(self._groups) == 1:
            cls, rows = self._groups[0]
            dist, near = cls.surface(p, rows)
        else:
            parts = [cls.surface(p, rows) for cls, rows in self._groups]
            dist = np.concatenate([d for d, _ in parts], axis=-1)
            near = np.concatenate([q for _, q in parts], axis=-2)
        dist.flags.writeable = False
        near.flags.writeable = False
        self._recent = [(key, dist, near), *self._recent[:_RECENT - 1]]
        return dist, near

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point to the nearest obstacle surface, (...); +inf if none."""
        d, _ = self.distance(points)
        if d.shape[-1] == 0:
            return np.full(np.asarray(points).shape[:-1], np.inf)
        return d.min(axis=-1)


class ShapeTable:
    """A list of shapes (one per (vehicle, obstacle) pair of the game) grouped by kind and
    packed: the closed-form signed distance of each point to its own shape, and the arrays
    the compiled kernels read.

    ``order`` maps grouped slot -> index in the given list; ``code`` (K,) and ``packed``
    (K, 6) are in grouped order; ``sdf(q)`` maps q (..., K, 3) -> (..., K).
    """

    def __init__(self, shapes: Sequence[Shape]):
        groups = _kind_groups(shapes)
        self.order = np.array([i for _, idx in groups for i in idx], dtype=int)
        self.n = len(shapes)
        self.code = np.array([shapes[i].code for i in self.order], dtype=np.int64)
        self.packed = np.array([shapes[i].packed() for i in self.order],
                               dtype=float).reshape(self.n, PACKED_WIDTH)
        self._slices: list[tuple[type[Shape], int, int, np.ndarray]] = []
        a = 0
        for cls, idx in groups:
            b = a + len(idx)
            self._slices.append((cls, a, b, self.packed[a:b]))
            a = b

    def sdf(self, q: np.ndarray) -> np.ndarray:
        """Signed distance of each q (..., K, 3) to its own shape, (..., K)."""
        parts = [cls.sdf(q[..., a:b, :], prm) for cls, a, b, prm in self._slices]
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts, axis=-1)


def as_obstacle_set(obstacles: ObstacleSet | Sequence[Shape] | None) -> ObstacleSet:
    """Accept an ObstacleSet, a sequence of shapes, or None."""
    if isinstance(obstacles, ObstacleSet):
        return obstacles
    return ObstacleSet(obstacles or ())
