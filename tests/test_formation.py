"""Formation shapes, the virtual structure, slot assignment and the virtual leader."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from commander.formation import (
    FORMATIONS,
    FormationSchedule,
    FormationShapeError,
    FormationSpec,
    FormationStage,
    LeaderPath,
    VirtualStructure,
    assign_slots,
    formation_offsets,
    rotation_z,
    slot_positions,
)


def _pair_distances(r: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(r[:, None, :] - r[None, :, :], axis=-1)
    return d[np.triu_indices(len(r), 1)]


@pytest.mark.parametrize("shape", [s for s in FORMATIONS if s != "custom"])
@pytest.mark.parametrize("n", [1, 2, 5, 7, 20])
def test_every_shape_gives_n_distinct_centred_slots(shape, n):
    r = formation_offsets(FormationSpec(shape=shape, spacing=1.0), n)
    assert r.shape == (n, 3)
    np.testing.assert_allclose(r.mean(axis=0), 0.0, atol=1e-12)
    if n > 1:
        assert _pair_distances(r).min() > 0.5


def test_paper_grid_rows_and_neighbours():
    spec = FormationSpec(shape="grid", rows=4, columns=5, spacing=1.0, row_spacing=1.2)
    r = formation_offsets(spec, 20)
    fwd = np.unique(np.round(r[:, 0], 9))
    right = np.unique(np.round(r[:, 1], 9))
    np.testing.assert_allclose(np.diff(fwd), 1.2)  # 4 rows, 1.2 m apart
    np.testing.assert_allclose(np.diff(right), 1.0)  # 5 columns, 1 m apart
    assert len(fwd) == 4 and len(right) == 5
    np.testing.assert_allclose(r[:, 2], 0.0)
    # Nearest neighbour of every vehicle: 1 m (in its row).
    d = np.linalg.norm(r[:, None] - r[None], axis=-1) + np.eye(20) * 99
    np.testing.assert_allclose(d.min(axis=1), 1.0)


def test_grid_with_a_missing_vehicle_keeps_row_width():
    spec = FormationSpec(shape="grid", rows=4, columns=5, spacing=1.0, row_spacing=1.2)
    r = formation_offsets(spec, 19)
    assert r.shape == (19, 3)
    counts = np.unique(np.round(r[:, 0], 9), return_counts=True)[1]
    assert sorted(counts) == [4, 5, 5, 5]
    with pytest.raises(FormationShapeError):
        formation_offsets(spec, 21)


def test_line_column_circle_v_spacings():
    line = formation_offsets(FormationSpec(shape="line", spacing=1.5), 4)
    np.testing.assert_allclose(np.diff(np.sort(line[:, 1])), 1.5)
    np.testing.assert_allclose(line[:, 0], 0.0)
    col = formation_offsets(FormationSpec(shape="column", spacing=0.8), 4)
    np.testing.assert_allclose(np.diff(np.sort(col[:, 0])), 0.8)
    np.testing.assert_allclose(col[:, 1], 0.0)
    circ = formation_offsets(FormationSpec(shape="circle", spacing=1.0), 6)
    rad = np.linalg.norm(circ[:, :2], axis=1)
    np.testing.assert_allclose(rad, rad[0])
    np.testing.assert_allclose(np.sort(_pair_distances(circ))[:6], 1.0)  # neighbour chords
    v = formation_offsets(FormationSpec(shape="v", spacing=1.0, angle=45.0), 5)
    apex = np.argmax(v[:, 0])
    arm = np.linalg.norm(v - v[apex], axis=1)
    np.testing.assert_allclose(np.sort(arm), [0, 1, 1, 2, 2])
    assert np.all(v[np.arange(5) != apex, 0] < v[apex, 0])  # arms trail behind the apex


def test_triangle_rows_grow_by_one():
    r = formation_offsets(FormationSpec(shape="triangle", spacing=1.0), 6)
    counts = np.unique(np.round(r[:, 0], 9), return_counts=True)[1]
    assert sorted(counts) == [1, 2, 3]
    np.testing.assert_allclose(np.sort(_pair_distances(r))[0], 1.0)


def test_custom_is_used_as_given_and_offers_surplus_slots():
    offsets = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, -0.5))
    spec = FormationSpec(shape="custom", offsets=offsets)
    np.testing.assert_allclose(formation_offsets(spec, 3), offsets)
    assert formation_offsets(spec, 2).shape == (3, 3)
    with pytest.raises(FormationShapeError):
        formation_offsets(spec, 4)


def test_unknown_shape():
    with pytest.raises(FormationShapeError, match="unknown formation shape"):
        formation_offsets(FormationSpec(shape="blob"), 3)


def test_rotation_by_heading():
    r = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # forward, right, down
    east = slot_positions(np.zeros(3), math.pi / 2, r)
    # Facing east: forward is east, right is south, down stays down.
    np.testing.assert_allclose(east, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)
    rot = rotation_z(np.array([0.3, -1.2]))
    assert rot.shape == (2, 3, 3)
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (2, 3, 3)),
                               atol=1e-12)
    # Slots over a time axis: (T, 3) leader, (T,) headings -> (T, N, 3).
    leader = np.array([[1.0, 2.0, -1.0], [0.0, 0.0, 0.0]])
    p = slot_positions(leader, np.array([0.0, math.pi]), r)
    np.testing.assert_allclose(p[0], r + leader[0])
    np.testing.assert_allclose(p[1], [[-1, 0, 0], [0, -1, 0], [0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize("cost", ["distance", "squared"])
def test_assignment_matches_brute_force(cost):
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = rng.normal(size=(5, 3)) * 2
        s = rng.normal(size=(6, 3)) * 2  # one surplus slot
        d = np.linalg.norm(p[:, None] - s[None], axis=-1)
        c = d**2 if cost == "squared" else d
        best = min(
            sum(c[i, perm[i]] for i in range(5)) for perm in itertools.permutations(range(6), 5)
        )
        idx = assign_slots(p, s, cost)
        assert len(set(idx.tolist())) == 5
        assert c[np.arange(5), idx].sum() == pytest.approx(best)


def test_assignment_needs_enough_slots():
    with pytest.raises(FormationShapeError):
        assign_slots(np.zeros((3, 3)), np.zeros((2, 3)))


def test_leader_timing_and_pose():
    lp = LeaderPath(np.array([[0, 0, -1.0], [3, 0, -1.0], [3, 4, -1.0]]), speed=0.5,
                    start_delay=2.0)
    assert lp.length == pytest.approx(7.0)
    assert lp.arrival_time == pytest.approx(2.0 + 14.0)
    np.testing.assert_allclose(lp.waypoint_times(), [2.0, 8.0, 16.0])
    t = np.array([0.0, 2.0, 5.0, 8.0, 12.0, 16.0, 30.0])
    pose = lp.pose(t)
    assert pose.pos.shape == (7, 3) and pose.heading.shape == (7,) and pose.vel.shape == (7, 3)
    np.testing.assert_allclose(pose.pos[:, :2], [[0, 0], [0, 0], [1.5, 0], [3, 0], [3, 2],
                                                 [3, 4], [3, 4]], atol=1e-12)
    np.testing.assert_allclose(pose.heading[2], 0.0)
    np.testing.assert_allclose(pose.heading[4], math.pi / 2)
    np.testing.assert_allclose(pose.vel[2], [0.5, 0, 0])
    np.testing.assert_allclose(pose.vel[4], [0, 0.5, 0])
    np.testing.assert_allclose(pose.vel[[0, 5, 6]], 0.0)  # waiting, arrived
    # Speed along the path from finite differences.
    ts = np.linspace(2.1, 15.9, 200)
    p = lp.pose(ts).pos
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(ts)
    assert np.all(speed <= 0.5 + 1e-9) and np.median(speed) == pytest.approx(0.5)


def test_leader_fixed_heading_and_vertical_segment():
    lp = LeaderPath(np.array([[0, 0, -1.0], [0, 0, -3.0], [2, 2, -3.0]]), speed=1.0,
                    heading=0.25)
    np.testing.assert_allclose(lp.pose(np.array([0.5, 3.0])).heading, 0.25)
    lp2 = LeaderPath(np.array([[0, 0, -1.0], [0, 0, -3.0], [0, 2, -3.0]]), speed=1.0)
    # The climb keeps the heading of the first horizontal segment (east), not north.
    np.testing.assert_allclose(lp2.pose(np.array([1.0, 3.0])).heading, math.pi / 2)


def test_virtual_structure_reassigns_on_shape_change_and_dropout():
    lp = LeaderPath(np.array([[0, 0, -1.0], [10, 0, -1.0]]), speed=1.0)
    sched = FormationSchedule((
        FormationStage(FormationSpec(shape="line", spacing=1.0), 0.0),
        FormationStage(FormationSpec(shape="column", spacing=1.0), 5.0),
    ))
    vs = VirtualStructure(lp, sched, 4)
    start = slot_positions(np.array([0, 0, -1.0]), 0.0, formation_offsets(sched.stages[0].spec, 4))
    assert vs.update(0.0, start)
    np.testing.assert_allclose(vs.slots(0.0), start)  # vehicles already on their slots
    assert not vs.update(1.0, start)
    pos = vs.slots(5.0)
    assert vs.update(5.0, pos)  # line -> column
    col = vs.slots(5.0)
    assert np.allclose(col[:, 1], 0.0)
    # The assignment is the optimal one for the positions it was given.
    cand = slot_positions(lp.pose(5.0).pos, 0.0, formation_offsets(sched.stages[1].spec, 4))
    best = min(np.linalg.norm(pos - cand[list(p)], axis=1).sum()
               for p in itertools.permutations(range(4)))
    assert np.linalg.norm(pos - col, axis=1).sum() == pytest.approx(best)
    # Vehicle 2 drops out: 3 slots recomputed, its slot becomes NaN.
    active = np.array([True, True, False, True])
    assert vs.update(6.0, col, active)
    s = vs.slots(6.0)
    assert np.all(np.isnan(s[2])) and np.all(np.isfinite(s[active]))
    np.testing.assert_allclose(np.sort(np.diff(np.sort(s[active, 0]))), [1.0, 1.0])
    assert vs.reassignments == 3


def test_scalar_slots_are_the_batch_slots_bit_for_bit_and_kept_read_only():
    lp = LeaderPath(np.array([[0, 0, -1.0], [10, 5, -2.0], [3, 12, -2.0]]), speed=1.5)
    sched = FormationSchedule((FormationStage(FormationSpec(shape="v", spacing=1.2), 0.0),))
    vs = VirtualStructure(lp, sched, 7)
    vs.update(0.0, slot_positions(np.zeros(3), 0.0, formation_offsets(sched.stages[0].spec, 7)))
    times = np.linspace(0.0, 20.0, 81)
    batch = vs.slots(times)  # (T, N, 3), the general path
    for k, t in enumerate(times):
        one = vs.slots(float(t))
        assert np.array_equal(one, batch[k])
        assert vs.slots(float(t)) is one  # asked again: the kept array
        with pytest.raises(ValueError):
            one[0, 0] = 0.0  # callers cannot change what later calls return


def _bytes_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal to the bit: signed zeros and NaNs included."""
    return a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("heading", [None, 0.7])
def test_scalar_slots_keep_each_headings_rotation_and_give_the_poses_bits(heading):
    # Two legs whose headings are -0.0 and 0.0 (equal as keys, not as rotations: sin(-0.0)
    # is -0.0), then a turn; a reassignment and a dropout in between.
    lp = LeaderPath(np.array([[0.0, 0.0, -1.0], [3.0, -0.0, -1.0], [6.0, 0.0, -1.0],
                              [6.0, 4.0, -2.0]]), speed=1.0, heading=heading)
    if heading is None:
        assert [math.copysign(1.0, p) for p in lp._psi_list[:2]] == [-1.0, 1.0]
    # Offsets of -0.0 show which zero the rotation had.
    signed = tuple((-0.0, -0.0, -0.0) if i % 2 else (float(i), -0.0, 0.0) for i in range(8))
    sched = FormationSchedule((FormationStage(FormationSpec(shape="grid", spacing=1.0), 0.0),
                               FormationStage(FormationSpec(shape="custom", spacing=1.0,
                                                            offsets=signed), 1.0)))
    vs = VirtualStructure(lp, sched, 6)
    active = np.ones(6, dtype=bool)
    seen = 0
    for t in np.arange(0.0, 14.0, 0.05):
        if abs(t - 9.0) < 1e-9:
            active = active.copy()
            active[2] = False
        vs.update(float(t), vs.slots(float(t)) if vs.stage is not None else
                  np.zeros((6, 3)), active)
        for when in (float(t), float(t) + 0.05):
            pose = lp.pose(when)
            want = slot_positions(pose.pos, pose.heading, vs.offsets)
            assert _bytes_equal(vs.slots(when), want), when
            seen += 1
    assert seen == 2 * 280 and vs.reassignments == 3
