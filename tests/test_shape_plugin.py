"""A shape defined in one place is a mission obstacle, a drawing and a game cost.

The ``Ring`` below (a horizontal torus: a gate to fly around) is registered here, in the
test, and nothing else in the tree names it. The mission accepts it in YAML with its own
keys and errors, the plots draw it, the obstacle set and the game measure it. The one
thing a shape registered at runtime does not reach is the compiled game: its per-kind
branch is generated when ``commander.kernels`` is imported (see the layout note of
``commander.obstacles``), so registering warns, the game is measured here on its numpy
path, and the compiled branch is shown to take the shape once generated again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest
import yaml
from matplotlib import patches

from commander import game, kernels, obstacles, plot
from commander.mission import MissionError, parse_mission
from commander.obstacles import MissionField, ObstacleSet, Shape, ShapeTable

MISSION = """
name: ring
vehicles:
  count: 2
  radius: 0.15
  layout: {type: grid, rows: 1, columns: 2, spacing: 1.0}
formations:
  - {shape: line, spacing: 1.0}
leader: {waypoints: [[0.0, 0.0], [6.0, 0.0]], speed: 0.5}
obstacles:
  - {type: pillar, center: [3.0, 3.0], radius: 0.3, height: 3.0}
  - {type: gate, center: {north: 3.0, east: -2.0, alt: 1.5}, radius: 0.8, tube: 0.1,
     name: gate 1}
"""


def _ring_class():
    """A fresh Ring class (registering decorates the class, so each test makes its own)."""

    @dataclass(frozen=True)
    class Ring(Shape):
        """Horizontal torus: a ring of ``radius`` [m] about ``center`` [m, NED], a tube of
        radius ``tube`` [m]."""

        center: tuple[float, float, float]
        radius: float
        tube: float

        mission: ClassVar[dict[str, MissionField]] = {
            "center": MissionField("point", "Centre of the ring [m]."),
            "radius": MissionField("length", "Radius of the ring [m]."),
            "tube": MissionField("length", "Radius of the tube [m]."),
        }

        @classmethod
        def from_mission(cls, center, radius, tube) -> Ring:
            if tube >= radius:
                raise ValueError(f"tube must be thinner than the ring (got {tube} >= {radius})")
            return cls(tuple(center), radius, tube)

        def packed(self):
            return (*self.center, self.radius, self.tube, 0.0)

        @staticmethod
        def surface(p, rows):
            c, big, small = rows[:, :3], rows[:, 3], rows[:, 4]
            v = p[..., None, :] - c  # (..., K, 3)
            rho = np.linalg.norm(v[..., :2], axis=-1)
            flat = v[..., :2] / np.maximum(rho, 1e-12)[..., None]
            dirn = np.where((rho > 1e-12)[..., None], flat, np.array([1.0, 0.0]))
            core = c + np.concatenate([big[:, None] * dirn, np.zeros_like(rho)[..., None]], -1)
            w = p[..., None, :] - core
            r = np.linalg.norm(w, axis=-1)
            u = np.where((r > 1e-12)[..., None], w / np.maximum(r, 1e-12)[..., None],
                         np.array([0.0, 0.0, -1.0]))
            return r - small, core + small[:, None] * u

        @staticmethod
        def sdf(q, prm):
            h = np.sqrt(((q[..., :2] - prm[:, :2]) ** 2).sum(-1)) - prm[:, 3]
            return np.hypot(h, q[..., 2] - prm[:, 2]) - prm[:, 4]

        @staticmethod
        def sdf1(p0, p1, p2, p3, p4, p5, q0, q1, q2):
            h0, h1 = q0 - p0, q1 - p1
            return math.hypot(math.sqrt(h0 * h0 + h1 * h1) - p3, q2 - p2) - p4

        def top_view(self):
            return "Annulus", {"xy": (self.center[1], self.center[0]),
                               "r": self.radius + self.tube, "width": 2 * self.tube}

        def view_3d(self):
            th = np.linspace(0, 2 * np.pi, 40)
            (n, e, d), r = self.center, self.radius
            return [("plot", (e + r * np.sin(th), n + r * np.cos(th), np.full(th.shape, -d)))]

    return Ring


@pytest.fixture
def ring():
    """Ring registered as ``gate`` for one test, and taken out of the registry after."""
    cls = _ring_class()
    with pytest.warns(RuntimeWarning, match="compiled game cannot measure it"):
        obstacles.shape("gate", "ring")(cls)
    try:
        yield cls
    finally:
        obstacles.KINDS.remove(cls)
        for name in cls.names:
            del obstacles.SHAPES[name]


def test_a_registered_shape_is_a_mission_obstacle(ring):
    m = parse_mission(yaml.safe_load(MISSION))
    pillar, gate = m.obstacle_set().obstacles
    assert gate == ring(center=(3.0, -2.0, -1.5), radius=0.8, tube=0.1)
    assert type(gate).code == len(obstacles.KINDS) - 1 and type(pillar).kind == "cylinder"
    assert m.obstacles[1].name == "gate 1"
    assert parse_mission(m.to_dict()) == m
    assert m.to_dict()["obstacles"][1] == {"type": "gate", "center": [3.0, -2.0, -1.5],
                                           "radius": 0.8, "tube": 0.1, "name": "gate 1"}
    # Its own keys, ranges and cross-key rule, with the mission's messages.
    data = yaml.safe_load(MISSION)
    data["obstacles"][1].update(tube=-0.1, width=2.0)
    data["obstacles"].append({"type": "ring", "center": [0.0, 5.0, -1.0], "radius": 0.3,
                              "tube": 0.5})
    with pytest.raises(MissionError) as info:
        parse_mission(data)
    assert set(info.value.problems) == {
        "obstacles[1].tube: must be > 0 (got -0.1)",
        "obstacles[1].width: unknown field (got 2.0)",
        "obstacles[2]: tube must be thinner than the ring (got 0.5 >= 0.3) (got {'type': "
        "'ring', 'center': [0.0, 5.0, -1.0], 'radius': 0.3, 'tube': 0.5})",
    }
    data["obstacles"][1]["type"] = "cone"
    with pytest.raises(MissionError, match=r"obstacles\[1\]\.type: unknown obstacle type "
                                           r"\(choose from .*gate, ring\)"):
        parse_mission(data)


def test_a_registered_shape_is_drawn(ring):
    oset = ObstacleSet([ring((3.0, -2.0, -1.5), 0.8, 0.1)])
    fig, ax = plt.subplots()
    plot.draw_obstacles_top(ax, oset)
    (patch,) = ax.patches
    assert isinstance(patch, patches.Annulus)
    assert patch.get_radii() == pytest.approx((0.9, 0.9))
    assert patch.get_width() == pytest.approx(0.2)
    assert patch.get_center() == pytest.approx((-2.0, 3.0))  # (east, north)
    fig3 = plt.figure()
    ax3 = fig3.add_subplot(projection="3d")
    plot.draw_obstacles_3d(ax3, oset)
    (line,) = ax3.lines
    x, y, z = line.get_data_3d()
    np.testing.assert_allclose(np.hypot(x + 2.0, y - 3.0), 0.8)
    np.testing.assert_allclose(z, 1.5)
    plt.close(fig)
    plt.close(fig3)


def test_a_registered_shape_is_measured(ring, monkeypatch):
    shape = ring((0.5, 0.0, -1.5), 0.8, 0.1)
    rng = np.random.default_rng(3)
    q = rng.uniform([-0.6, -1.2, -2.0], [1.6, 1.2, -1.0], (4000, 3))
    ball = obstacles.SHAPES["sphere"]((0.0, 5.0, -1.0), 0.2)
    oset = ObstacleSet([shape, ball])
    assert oset.order.tolist() == [1, 0]  # columns by kind code: the ring's is the last
    dist, near = oset.distance(q)
    d = dist[:, 1]
    assert (d < 0).sum() > 20 and (d > 0).sum() > 20
    np.testing.assert_allclose(np.linalg.norm(q - near[:, 1], axis=-1), np.abs(d), atol=1e-12)
    expected = np.hypot(np.hypot(q[:, 0] - 0.5, q[:, 1]) - 0.8, q[:, 2] + 1.5) - 0.1
    np.testing.assert_allclose(d, expected, atol=1e-12)
    table = ShapeTable([shape])
    assert table.code.tolist() == [shape.code]
    np.testing.assert_allclose(table.sdf(q[:, None])[:, 0], d, atol=1e-12)

    # The game's obstacle term measures it (numpy path: the compiled game was generated
    # before this shape existed).
    monkeypatch.setattr(game, "ACCEL", False)
    p = np.array([[0.5 + 0.8 + 0.1 + 0.25, 0.0, -1.5], [-3.0, 0.0, -1.5]])  # 0.25 m off the tube
    args = dict(velocities=np.zeros((2, 3)), slots=p + np.array([1.0, 0.0, 0.0]), dt=0.05)
    with_ring = game.FormationGame(p, obstacles=[shape], **args)
    without = game.FormationGame(p, obstacles=[], **args)
    assert with_ring.near_obstacle.tolist() == [True, False]
    v = rng.uniform(-1.0, 1.0, (50, 2, 3)) * 0.5
    extra = with_ring.potential_batch(v) - without.potential_batch(v)
    qd = ObstacleSet([shape]).distance(p[0] + 0.05 * v[:, 0])[0][:, 0]
    prm = with_ring.params
    np.testing.assert_allclose(extra, prm.eta4 * np.maximum(prm.d_obs - qd, 0.0) ** 2,
                               rtol=1e-12, atol=1e-12)
    assert extra.min() > 0.0

    # The compiled per-kind branch takes it once generated from the registry again.
    if kernels.numba is not None:
        sdf_one = kernels._sdf_dispatch(obstacles.KINDS)
        compiled = np.array([sdf_one(shape.code, *table.packed[0], *x) for x in q[:200]])
        np.testing.assert_allclose(compiled, d[:200], rtol=1e-13, atol=1e-14)
