"""Obstacle shapes: every registered kind answers the same questions the same way.

Each shape defines its distance three times over (with nearest point for the avoider, in
closed form for the game, as a scalar for the compiled kernels); these tests hold the three
together for every kind in the registry, so a new shape is checked by adding it to
``SHAPES_UNDER_TEST``.
"""

import typing

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib import patches

from commander import avoid_kernels, kernels, mission, plot
from commander.obstacles import (
    KINDS,
    PACKED_WIDTH,
    SHAPES,
    Box,
    Cylinder,
    MissionField,
    ObstacleSet,
    ShapeTable,
    Sphere,
    norm,
)

SHAPES_UNDER_TEST = {
    Sphere: Sphere((0.2, -0.1, -1.0), 0.4),
    Cylinder: Cylinder((1.0, 1.0), 0.3, -3.0, 0.0),
    Box: Box((-1.2, -1.0, -1.5), (-0.6, 0.2, -0.5)),
}


def points(shape, rng, k=20000):
    """Points around a shape, a good share of them inside it."""
    lo, hi = np.array([-2.0, -2.0, -3.2]), np.array([2.0, 2.0, 0.2])
    q = rng.uniform(lo, hi, (k, 3))
    d, _ = ObstacleSet([shape]).distance(q)
    assert (d < 0).sum() > 50 and (d > 0).sum() > 50
    return q


def test_every_kind_is_registered_and_under_test():
    assert set(SHAPES_UNDER_TEST) == set(KINDS)
    for code, cls in enumerate(KINDS):
        assert cls.code == code and SHAPES[cls.kind] is cls and cls.names[0] == cls.kind
        assert all(SHAPES[name] is cls for name in cls.names)
    assert set(SHAPES.values()) == set(KINDS)
    assert SHAPES["pillar"] is Cylinder and SHAPES["shelf"] is Box
    # Every kind can be written in a mission, with the keys the shape declares, each of a
    # form the mission knows how to read.
    forms = set(typing.get_args(typing.get_type_hints(MissionField)["form"]))
    assert forms == set(mission._OBSTACLE_FORMS)
    for cls in KINDS:
        model = mission.obstacle_model(cls)
        assert list(model.model_fields) == ["type", *cls.mission, "name"]
        assert {f.form for f in cls.mission.values()} <= forms


@pytest.mark.parametrize("cls", KINDS, ids=lambda c: c.kind)
def test_three_distances_agree(cls):
    shape = SHAPES_UNDER_TEST[cls]
    q = points(shape, np.random.default_rng(cls.code))
    dist, _ = ObstacleSet([shape]).distance(q)  # (P, 1)
    table = ShapeTable([shape])
    assert table.packed.shape == (1, PACKED_WIDTH) and table.code.tolist() == [cls.code]
    closed = table.sdf(q[:, None])
    np.testing.assert_allclose(closed, dist, atol=1e-12)
    compiled = np.array([kernels.sdf_one(cls.code, *table.packed[0], *p) for p in q[:300]])
    np.testing.assert_allclose(compiled, closed[:300, 0], rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("cls", KINDS, ids=lambda c: c.kind)
def test_nearest_point_is_on_the_surface_at_the_distance(cls):
    shape = SHAPES_UNDER_TEST[cls]
    q = points(shape, np.random.default_rng(10 + cls.code))
    dist, near = ObstacleSet([shape]).distance(q)
    np.testing.assert_allclose(np.linalg.norm(q - near[:, 0], axis=-1), np.abs(dist[:, 0]),
                               atol=1e-12)
    on, _ = ObstacleSet([shape]).distance(near[:, 0])
    np.testing.assert_allclose(on, 0.0, atol=1e-12)


def test_set_groups_by_kind_and_maps_columns_back():
    shapes = [SHAPES_UNDER_TEST[Box], SHAPES_UNDER_TEST[Sphere], SHAPES_UNDER_TEST[Cylinder],
              Sphere((1.0, -1.0, -2.0), 0.2)]
    oset = ObstacleSet(shapes)
    assert oset.order.tolist() == [1, 3, 2, 0]  # spheres, cylinders, boxes
    q = np.random.default_rng(3).uniform(-2.0, 2.0, (50, 3))
    d, _ = oset.distance(q)
    for col, i in enumerate(oset.order):
        np.testing.assert_array_equal(d[:, col], ObstacleSet([shapes[i]]).distance(q)[0][:, 0])
    np.testing.assert_array_equal(oset.clearance(q), d.min(axis=1))
    table = ShapeTable(shapes)
    assert table.order.tolist() == [1, 3, 2, 0] and table.code.tolist() == [0, 0, 1, 2]
    np.testing.assert_allclose(table.sdf(np.repeat(q[:, None], 4, axis=1)), d, atol=1e-12)
    with pytest.raises(TypeError, match="not an obstacle shape"):
        ObstacleSet([(0.0, 0.0, 0.0)])


def test_empty_set():
    oset = ObstacleSet()
    d, near = oset.distance(np.zeros((5, 3)))
    assert d.shape == (5, 0) and near.shape == (5, 0, 3) and not oset
    assert np.all(np.isinf(oset.clearance(np.zeros((5, 3)))))


def test_generated_branch_follows_the_kind_codes():
    # The compiled per-kind branch is generated from the class list: reorder it and the
    # codes follow the list, so no branch is written by hand.
    order = list(reversed(KINDS))
    dispatch = kernels._sdf_dispatch(order)
    q = (0.3, -0.2, -1.1)
    for code, cls in enumerate(order):
        prm = SHAPES_UNDER_TEST[cls].packed()
        assert dispatch(code, *prm, *q) == cls.sdf1(*prm, *q)


def test_kernel_cache_is_keyed_on_the_shapes_too():
    # The kernels inline the shapes' distances, so their disk cache must go stale with
    # commander/obstacles.py as well as with their own file.
    import hashlib
    from pathlib import Path

    from commander import obstacles

    digest = hashlib.sha256(Path(obstacles.__file__).read_bytes()).digest()
    for fn in (kernels.potential_kernel, kernels.ivya_c_range, kernels.best_response_kernel):
        assert fn._cache._cache_file._source_stamp[1] == digest


def test_shapes_draw_themselves():
    oset = ObstacleSet(list(SHAPES_UNDER_TEST.values()))
    for o in oset.obstacles:
        name, kwargs = o.top_view()
        assert isinstance(getattr(patches, name)(**kwargs), patches.Patch)
    fig, ax = plt.subplots()
    plot.draw_obstacles_top(ax, oset)
    assert len(ax.patches) == len(oset)
    circle = next(p for p in ax.patches if isinstance(p, patches.Circle))
    assert circle.center == (-0.1, 0.2) and circle.radius == 0.4  # (east, north)
    plt.close(fig)
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    plot.draw_obstacles_3d(ax, oset)
    assert len(ax.collections) == 2 and len(ax.lines) == 2  # two surfaces, a box's outline
    plt.close(fig)


# --- the fast numpy paths hold the same bits as the plain formulations ---------------


def _dense_cylinder(p, rows):
    """Cylinder.surface written out plainly (every face of every point, then picked)."""
    cc, cr, zmin, zmax = rows[:, :2], rows[:, 2], rows[:, 3], rows[:, 4]
    h = p[..., None, :2] - cc
    rho = np.linalg.norm(h, axis=-1)
    safe = np.where(rho > 1e-12, rho, 1.0)
    dirn = np.where((rho > 1e-12)[..., None], h / safe[..., None], np.array([1.0, 0.0]))
    z = np.broadcast_to(p[..., None, 2], rho.shape)
    q = np.concatenate([cc + dirn * np.minimum(rho, cr)[..., None],
                        np.clip(z, zmin, zmax)[..., None]], axis=-1)
    d_out = np.linalg.norm(p[..., None, :] - q, axis=-1)
    inside = (rho < cr) & (z > zmin) & (z < zmax)
    side = np.concatenate([cc + dirn * cr[:, None], z[..., None]], axis=-1)
    top = np.concatenate([np.broadcast_to(p[..., None, :2], h.shape),
                          np.broadcast_to(zmin, rho.shape)[..., None]], axis=-1)
    bottom = top.copy()
    bottom[..., 2] = np.broadcast_to(zmax, rho.shape)
    return _dense_pick(inside, d_out, q, np.stack([cr - rho, z - zmin, zmax - z], axis=-1),
                       np.stack([side, top, bottom], axis=-2))


def _dense_box(p, rows):
    """Box.surface written out plainly."""
    blo, bhi = rows[:, :3], rows[:, 3:]
    pe = p[..., None, :]
    q = np.clip(pe, blo, bhi)
    d_out = np.linalg.norm(pe - q, axis=-1)
    inside = np.all((pe > blo) & (pe < bhi), axis=-1)
    cands = np.repeat(np.broadcast_to(pe, q.shape)[..., None, :], 6, axis=-2).copy()
    for a in range(3):
        cands[..., a, a] = blo[:, a]
        cands[..., 3 + a, a] = bhi[:, a]
    return _dense_pick(inside, d_out, q, np.concatenate([pe - blo, bhi - pe], axis=-1), cands)


def _dense_sphere(p, rows):
    """Sphere.surface written out plainly."""
    c, rad = rows[:, :3], rows[:, 3]
    v = p[..., None, :] - c
    r = np.linalg.norm(v, axis=-1)
    safe = np.where(r > 1e-12, r, 1.0)
    u = np.where((r > 1e-12)[..., None], v / safe[..., None], np.array([0.0, 0.0, -1.0]))
    return r - rad, c + rad[:, None] * u


def _dense_pick(inside, d_out, q_out, depths, faces):
    idx = np.argmin(depths, axis=-1)
    depth = np.take_along_axis(depths, idx[..., None], axis=-1)[..., 0]
    point = np.take_along_axis(faces, idx[..., None, None], axis=-2)[..., 0, :]
    return np.where(inside, -depth, d_out), np.where(inside[..., None], point, q_out)


DENSE = {Sphere: _dense_sphere, Cylinder: _dense_cylinder, Box: _dense_box}


@pytest.mark.parametrize("cls", KINDS, ids=lambda c: c.kind)
def test_surface_has_the_bits_of_the_plain_formulation(cls):
    # Outside, inside, on an axis or centre, on a face and corner, at -0.0 and NaN, for
    # several shapes at once and points of several leading shapes.
    shapes = {Sphere: [Sphere((0.2, -0.1, -1.0), 0.4), Sphere((0.0, 0.0, 0.0), 0.3)],
              Cylinder: [Cylinder((1.0, 1.0), 0.3, -3.0, 0.0), Cylinder((0.0, 0.0), 0.5, -2.0,
                                                                         -0.0)],
              Box: [Box((-1.2, -1.0, -1.5), (-0.6, 0.2, -0.5)), Box((0.0, 0.0, -1.0),
                                                                     (1.0, 1.0, 0.0))]}[cls]
    rows = cls.table(shapes)
    rng = np.random.default_rng(7)
    q = rng.uniform([-2.0, -2.0, -3.2], [2.0, 2.0, 0.3], (3000, 3))
    special = [[0.2, -0.1, -1.0], [0.0, 0.0, 0.0], [-0.0, 0.0, -0.0], [1.0, 1.0, -1.0],
               [0.0, 0.0, -1.0], [-1.2, -1.0, -1.5], [-0.9, -0.4, -1.0], [0.5, 0.5, -0.5],
               [0.5, 0.5, -0.25], [1.0, 1.3, -1.0], [0.5, 0.0, -1.0], [np.nan, 0.0, 0.0]]
    q = np.concatenate([q, special])
    for pts in (q, q.reshape(-1, 1, 3), q[:3009].reshape(-1, 3, 3)):
        with np.errstate(invalid="ignore"):
            got, want = cls.surface(pts, rows), DENSE[cls](pts, rows)
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape and g.tobytes() == w.tobytes()
    d, _ = cls.surface(q[:3000], rows)
    assert (d < 0).sum() > 10  # the inside branch was taken


@pytest.mark.skipif(not avoid_kernels.ACCEL, reason="needs numba")
def test_compiled_cylinder_surface_has_the_numpy_paths_bits():
    # Points outside every cylinder (the usual case) go through the compiled kernel; it
    # gives the numpy reference's bits, for points of several leading shapes, above,
    # below and beside the pillars, at -0.0 and on the clamp of the caps.
    from commander.obstacles import _cylinder_surface_compiled

    shapes = [Cylinder((1.0, 1.0), 0.3, -3.0, 0.0), Cylinder((0.0, 0.0), 0.5, -2.0, -0.0),
              Cylinder((-1.0, 0.5), 0.25, -1.0, -0.5)]
    rows = Cylinder.table(shapes)
    rng = np.random.default_rng(11)
    q = rng.uniform([-2.0, -2.0, -3.2], [2.0, 2.0, 0.3], (6000, 3))
    d_ref, _ = Cylinder._surface_numpy(q, rows)
    q = q[(d_ref > 0).all(axis=1)]
    special = np.array([[0.0, 0.8, -0.0], [-0.0, -0.9, 0.0], [1.0, 1.5, -3.0],
                        [-1.0, 0.9, -0.5], [-1.0, 0.1, -1.0], [0.6, 0.0, -2.5]])
    q = np.concatenate([q, special])
    assert len(q) > 3000
    for pts in (q, q.reshape(-1, 1, 3), q[: 3 * (len(q) // 3)].reshape(-1, 3, 3)):
        got = _cylinder_surface_compiled(pts, rows)
        assert got is not None
        want = Cylinder._surface_numpy(pts, rows)
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape and g.tobytes() == w.tobytes()
        for g, w in zip(Cylinder.surface(pts, rows), want, strict=True):
            assert g.tobytes() == w.tobytes()
    # Inside a pillar, on its axis or not finite there: the numpy path's call.
    for bad in ([1.0, 1.1, -1.0], [0.0, 0.0, -5.0], [np.nan, 0.0, 0.0]):
        assert _cylinder_surface_compiled(np.array([[3.0, 3.0, -1.0], bad]), rows) is None
    assert _cylinder_surface_compiled(q.astype(np.float32), rows) is None


def test_norm_has_the_bits_of_numpys():
    rng = np.random.default_rng(8)
    for width in (1, 2, 3, 4):
        u = rng.normal(size=(50, 7, width)) * rng.uniform(0.0, 1e3, (50, 7, 1))
        for x in (u, np.asfortranarray(u), u[::2, 1:], np.broadcast_to(u[:1], u.shape)):
            assert norm(x).tobytes() == np.linalg.norm(x, axis=-1).tobytes()


def test_distance_repeats_its_last_answer_read_only():
    oset = ObstacleSet(list(SHAPES_UNDER_TEST.values()))
    q = np.random.default_rng(9).uniform(-2.0, 2.0, (40, 3))
    d, near = oset.distance(q)
    assert not d.flags.writeable and not near.flags.writeable
    again = oset.distance(q.copy())  # the same points: the same arrays
    assert again[0] is d and again[1] is near
    moved, _ = oset.distance(q + 0.1)  # other points: computed afresh
    np.testing.assert_array_equal(moved, ObstacleSet(oset.obstacles).distance(q + 0.1)[0])
    np.testing.assert_array_equal(oset.distance(q)[0], d)
    shaped, _ = oset.distance(q.reshape(4, 10, 3))  # same values, another shape
    assert shaped.shape == (4, 10, 3) and np.array_equal(shaped.reshape(40, 3), d)


def test_distance_keeps_its_last_few_answers():
    """A tick asks about all vehicles, the game's per-vehicle search about groups of them,
    then the avoider and the filter about all again: the first answer is still kept."""
    from commander.obstacles import _RECENT

    oset = ObstacleSet(list(SHAPES_UNDER_TEST.values()))
    q = np.random.default_rng(10).uniform(-2.0, 2.0, (20, 3))
    d, near = oset.distance(q)
    for k in range(_RECENT - 1):
        oset.distance(q[k:k + 5])  # groups
    again = oset.distance(q.copy())
    assert again[0] is d and again[1] is near
    for k in range(_RECENT):
        oset.distance(q[k:k + 3] + 1.0)
    fresh, _ = oset.distance(q)  # pushed out: computed afresh, the same values
    assert fresh is not d and fresh.tobytes() == d.tobytes()
