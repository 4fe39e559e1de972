"""Tests of the run metrics (commander/metrics.py) on hand-built records."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from commander.metrics import (
    RunRecord,
    compute_metrics,
    formation_error,
    path_lengths,
    recovery,
    separation_stats,
)
from commander.obstacles import ObstacleSet, Sphere

DT = 0.1


def make_record(pos, slots=None, active=None, obstacles=(), **kw) -> RunRecord:
    pos = np.asarray(pos, dtype=float)
    t_n, n = pos.shape[:2]
    fields = dict(
        t=np.arange(t_n) * DT,
        pos=pos,
        slots=pos.copy() if slots is None else np.asarray(slots, dtype=float),
        active=np.ones((t_n, n), bool) if active is None else np.asarray(active, bool),
        obstacles=ObstacleSet(obstacles),
        radius=0.15,
        spacing=1.0,
        influence_distance=1.0,
        nash_gap=np.full(t_n, np.nan),
        solver_ms=np.zeros(t_n),
        safety_interventions=0,
        completed=True,
        end_time=(t_n - 1) * DT,
    )
    fields.update(kw)
    return RunRecord(**fields)


def lines(t_n, starts, velocities):
    """Straight constant-velocity paths, (T, N, 3)."""
    t = np.arange(t_n)[:, None, None] * DT
    return np.asarray(starts, float)[None] + t * np.asarray(velocities, float)[None]


# --- path length ------------------------------------------------------------------------


def test_path_length_of_straight_lines():
    pos = lines(101, [[0, 0, -1], [5, 5, -1]], [[1.0, 0, 0], [0, 0.3, -0.4]])  # 10 s
    rec = make_record(pos)
    np.testing.assert_allclose(path_lengths(rec), [10.0, 5.0])
    assert compute_metrics(rec)["avg_path_length_m"] == pytest.approx(7.5)


def test_path_length_counts_distance_not_displacement():
    # Out 3 m and back along x: 6 m flown, 0 m displaced.
    x = np.concatenate([np.linspace(0, 3, 31), np.linspace(3, 0, 31)[1:]])
    pos = np.stack([x, np.zeros_like(x), -np.ones_like(x)], axis=-1)[:, None, :]
    assert path_lengths(make_record(pos))[0] == pytest.approx(6.0)


def test_path_length_skips_inactive_segments():
    pos = lines(11, [[0, 0, 0], [0, 3, 0]], [[1.0, 0, 0], [1.0, 0, 0]])  # 1 m each
    active = np.ones((11, 2), bool)
    active[5:, 1] = False  # vehicle 1 last active at sample 4: 0.4 m flown while active
    rec = make_record(pos, active=active)
    np.testing.assert_allclose(path_lengths(rec), [1.0, 0.4])
    assert compute_metrics(rec)["avg_path_length_m"] == pytest.approx(0.7)


# --- terminal accuracy ------------------------------------------------------------------


def _terminal(errors, slots_final):
    """A 3-sample record whose last sample has the given per-vehicle errors along +y."""
    slots_final = np.asarray(slots_final, float)
    n = len(errors)
    slots = np.repeat(slots_final[None], 3, axis=0)
    pos = slots.copy()
    pos[-1, :, 1] += np.asarray(errors, float)
    pos[:-1] += 5.0  # earlier samples do not matter
    assert pos.shape == (3, n, 3)
    return make_record(pos, slots)


def test_formation_accuracy_seed_and_invariant_forms():
    rec = _terminal([0.5, 1.0], [[10.0, 0, 0], [0, 0, 10.0]])
    m = compute_metrics(rec)
    assert m["formation_accuracy_pct"] == pytest.approx((1 - (0.05 + 0.1) / 2) * 100)
    assert m["formation_accuracy_invariant_pct"] == pytest.approx((1 - 0.75 / 1.0) * 100)
    rec2 = replace(rec, spacing=0.5)  # mean error 0.75 > L: clipped to 0
    assert compute_metrics(rec2)["formation_accuracy_invariant_pct"] == 0.0


def test_seed_accuracy_depends_on_the_origin_and_the_invariant_one_does_not():
    rec = _terminal([0.1, 0.2, 0.3], [[2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]])
    shift = np.array([100.0, 0.0, 0.0])
    moved = replace(rec, pos=rec.pos + shift, slots=rec.slots + shift)
    a, b = compute_metrics(rec), compute_metrics(moved)
    assert a["formation_accuracy_pct"] != pytest.approx(b["formation_accuracy_pct"])
    assert a["formation_accuracy_invariant_pct"] == pytest.approx(
        b["formation_accuracy_invariant_pct"])
    assert a["formation_accuracy_invariant_pct"] == pytest.approx(80.0)


def test_threshold_accuracy_and_terminal_error():
    errors = [0.05, 0.1, 0.12, 0.2, 0.5]
    rec = _terminal(errors, [[3.0 + i, 1.0, -1.0] for i in range(5)])
    m = compute_metrics(rec)
    assert m["accuracy_within_pct"] == pytest.approx({"0.1": 40.0, "0.15": 60.0, "0.3": 80.0})
    assert m["terminal_error_mean_m"] == pytest.approx(np.mean(errors))
    assert m["terminal_error_median_m"] == pytest.approx(0.12)


def test_terminal_metrics_ignore_vehicles_inactive_at_the_end():
    rec = _terminal([0.05, 2.0], [[3.0, 0, 0], [4.0, 0, 0]])
    active = np.ones((3, 2), bool)
    active[-1, 1] = False
    m = compute_metrics(replace(rec, active=active))
    assert m["accuracy_within_pct"]["0.1"] == 100.0
    assert m["terminal_error_mean_m"] == pytest.approx(0.05)


def test_formation_error_over_time():
    t_n = 20
    slots = lines(t_n, [[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 0, 0]])
    pos = slots.copy()
    pos[:, 0, 0] += np.linspace(1.0, 0.0, t_n)
    pos[:, 1, 2] += 0.2
    active = np.ones((t_n, 2), bool)
    active[10:, 1] = False
    fe = formation_error(make_record(pos, slots, active))
    expected = np.where(np.arange(t_n) < 10, (np.linspace(1, 0, t_n) + 0.2) / 2,
                        np.linspace(1, 0, t_n))
    np.testing.assert_allclose(fe, expected)


# --- recovery -----------------------------------------------------------------------------


SPHERE_AT_5 = (Sphere((5.0, 0.0, -1.0), 0.55),)


def _passing(error_of_t, t_end=20.0, obstacles=SPHERE_AT_5):
    """One vehicle flying north at 1 m/s past a sphere at x = 5 (influence for x in
    [3.45, 6.55], so the last sample inside is t = 6.5 and the clock starts at 6.6), with
    the given slot error along y."""
    t_n = round(t_end / DT) + 1
    pos = lines(t_n, [[0.0, 0.0, -1.0]], [[1.0, 0.0, 0.0]])
    slots = pos.copy()
    slots[:, 0, 1] += error_of_t(np.arange(t_n), np.arange(t_n) * DT)
    return make_record(pos, slots, obstacles=obstacles)


def test_recovery_time_of_a_run_that_recovers():
    rec = _passing(lambda k, t: np.where(k >= 100, 0.05, 0.5))  # good from t = 10
    r = recovery(rec)
    assert r["obstacle_encountered"] is True
    assert r["recovery_start_s"] == pytest.approx(6.6)
    assert r["recovery_time_s"] == pytest.approx(10.0 - 6.6)
    assert compute_metrics(rec)["recovery_time_s"] == pytest.approx(3.4)


def test_recovery_needs_the_full_hold():
    # Good from 8 to 8.9 s (shorter than the 1 s hold), bad again, good for good from 12 s.
    def err(k, t):
        return np.where(((k >= 80) & (k < 90)) | (k >= 120), 0.0, 0.4)

    r = recovery(_passing(err))
    assert r["recovery_time_s"] == pytest.approx(12.0 - 6.6)
    # A hold of exactly 0.9 s is long enough for the first window.
    r = recovery(replace(_passing(err), rec_hold=0.85))
    assert r["recovery_time_s"] == pytest.approx(8.0 - 6.6)


def test_already_in_formation_when_leaving_the_obstacle_is_zero():
    rec = _passing(lambda k, t: np.where(k >= 50, 0.02, 0.3))  # good from t = 5, inside
    assert recovery(rec)["recovery_time_s"] == pytest.approx(0.0)


def test_run_that_never_recovers_is_none():
    rec = _passing(lambda k, t: np.full(k.shape, 0.5))
    m = compute_metrics(rec)
    assert m["recovery_time_s"] is None
    assert m["obstacle_encountered"] is True
    # Good only for the last 0.5 s: the 1 s hold is never observed in full.
    rec = _passing(lambda k, t: np.where(k >= 195, 0.0, 0.5))
    assert recovery(rec)["recovery_time_s"] is None


def test_run_ending_inside_the_influence_is_not_recovered():
    rec = _passing(lambda k, t: np.zeros(k.shape), t_end=5.0)
    r = recovery(rec)
    assert r["obstacle_encountered"] is True
    assert r["recovery_time_s"] is None


def test_run_without_obstacle_encounter():
    far = (Sphere((5.0, 50.0, -1.0), 0.5),)
    rec = _passing(lambda k, t: np.where(k >= 30, 0.0, 1.0), obstacles=far)
    m = compute_metrics(rec)
    assert m["obstacle_encountered"] is False
    assert m["recovery_time_s"] == 0.0
    assert m["settle_time_s"] == pytest.approx(3.0)


def test_recovery_ignores_inactive_vehicles():
    t_n = 201
    pos = lines(t_n, [[0.0, 0.0, -1.0], [0.0, 3.0, -1.0]], [[1.0, 0, 0], [1.0, 0, 0]])
    slots = pos.copy()
    slots[:, 1, 1] += 0.5  # vehicle 1 never in formation ...
    active = np.ones((t_n, 2), bool)
    active[100:, 1] = False  # ... but leaves the game at t = 10
    rec = make_record(pos, slots, active, obstacles=SPHERE_AT_5)
    assert recovery(rec)["recovery_time_s"] == pytest.approx(10.0 - 6.6)


# --- separation, clearance, collisions --------------------------------------------------------


def _approach(min_gap, t_n=41):
    """Two vehicles flying at each other along x at 0.5 m/s each, then apart again; closest
    centre distance ``min_gap`` at t = 2 s (sample 20)."""
    t = np.arange(t_n) * DT
    half = min_gap / 2 + 0.5 * np.abs(t - 2.0)
    pos = np.zeros((t_n, 2, 3))
    pos[:, 0, 0] = -half
    pos[:, 1, 0] = half
    pos[:, :, 2] = -1.0
    return pos


@pytest.mark.parametrize("dense", [True, False])
def test_min_separation_and_one_collision_event(dense):
    pos = _approach(0.05)  # below 2 * 0.15 for |t - 2| < 0.25 s: samples 18 .. 22
    rec = make_record(pos)
    d = np.linalg.norm(pos[:, 0] - pos[:, 1], axis=-1)
    assert (d < 0.3).sum() == 5  # the contact lasts several samples ...
    min_sep, collisions = separation_stats(rec, dense=dense)
    assert min_sep == pytest.approx(0.05)
    assert collisions == 1  # ... and counts once


@pytest.mark.parametrize("dense", [True, False])
def test_separate_contacts_count_separately(dense):
    a = _approach(0.05)
    pos = np.concatenate([a, a], axis=0)  # same pair touches twice
    b = _approach(0.15) + np.array([0.0, 10.0, 0.0])  # another pair touches at the same times
    pos = np.concatenate([pos, np.concatenate([b, b], axis=0)], axis=1)
    rec = make_record(pos)
    min_sep, collisions = separation_stats(rec, dense=dense)
    assert collisions == 4
    assert min_sep == pytest.approx(0.05)


@pytest.mark.parametrize("dense", [True, False])
def test_vehicles_outside_the_formation_still_collide(dense):
    """A vehicle out of the game is still in the air: contacts with it count."""
    pos = _approach(0.05)
    active = np.ones(pos.shape[:2], bool)
    active[15:25, 1] = False
    rec = make_record(pos, active=active)
    min_sep, collisions = separation_stats(rec, dense=dense)
    assert collisions == 1
    assert min_sep == pytest.approx(0.05)
    assert compute_metrics(rec)["min_separation_m"] == pytest.approx(0.05)


@pytest.mark.parametrize("dense", [True, False])
def test_vehicles_not_present_do_not_collide(dense):
    """Only a vehicle that is not there (no position, or marked absent) is left out."""
    pos = _approach(0.05)
    gone = pos.copy()
    gone[15:25, 1] = np.nan
    rec = make_record(gone)
    min_sep, collisions = separation_stats(rec, dense=dense)
    assert collisions == 0
    assert min_sep == pytest.approx(0.05 + 0.5)  # closest while both there: t = 2.5 s
    present = np.ones(pos.shape[:2], bool)
    present[15:25, 1] = False
    assert separation_stats(make_record(pos, present=present), dense=dense)[1] == 0


def test_smoothing_filters_positions_not_the_slot_error():
    """A slot that jumps must not drag the smoothed path (the old low-pass of the error
    against the slot moved the smoothed position by the jump)."""
    from commander.metrics import smooth_positions

    rng = np.random.default_rng(3)
    t = np.arange(600) * 0.02
    true = np.zeros((600, 1, 3))
    true[:, 0, 0] = np.clip(t - 2.0, 0.0, 6.0) * 0.3  # hover, fly 1.8 m, hover
    noisy = true + rng.normal(0.0, 0.05, true.shape)
    smooth = smooth_positions(t, noisy, 0.5)
    err = np.abs(smooth - true)[25:-25]
    assert err.max() < 0.1 and err.mean() < 0.02  # corners of the path are rounded a little
    lengths = [float(np.linalg.norm(np.diff(p[:, 0], axis=0), axis=-1).sum())
               for p in (true, noisy, smooth)]
    assert lengths[1] > 5 * lengths[0]  # noise alone adds metres ...
    assert lengths[2] == pytest.approx(lengths[0], rel=0.1)  # ... the smoothing removes them
    # Through the metrics, with a slot that jumps 1.5 m sideways at t = 6 s (a formation
    # change): path length and clearance are those of the true path.
    slots = true.copy()
    slots[300:, 0, 1] += 1.5
    pillar = (Sphere((1.0, 0.6, 0.0), 0.3),)
    m_true = compute_metrics(make_record(true, slots=slots, obstacles=pillar))
    m_smooth = compute_metrics(make_record(smooth, slots=slots, obstacles=pillar))
    assert m_smooth["avg_path_length_m"] == pytest.approx(m_true["avg_path_length_m"], rel=0.1)
    assert m_smooth["min_obstacle_clearance_m"] == pytest.approx(
        m_true["min_obstacle_clearance_m"], abs=0.03)
    assert m_smooth["obstacle_collisions"] == m_true["obstacle_collisions"] == 0
    gap = noisy.copy()
    gap[100:150] = np.nan
    out = smooth_positions(t, gap, 0.5)
    assert np.isnan(out[100:150]).all() and np.isfinite(out[150:]).all()


def test_dense_and_tree_paths_agree_on_a_random_swarm():
    rng = np.random.default_rng(4)
    pos = np.cumsum(rng.normal(scale=0.1, size=(200, 15, 3)), axis=0)
    pos += rng.uniform(0, 2.0, size=(1, 15, 3))
    rec = make_record(pos)
    dense = separation_stats(rec, dense=True)
    tree = separation_stats(rec, dense=False)
    assert dense[0] == pytest.approx(tree[0])
    assert dense[1] == tree[1] > 0


def test_min_obstacle_clearance_is_surface_distance_minus_radius():
    pos = lines(41, [[0.0, 1.3, -1.0]], [[0.5, 0.0, 0.0]])  # passes x = 1 at y = 1.3
    rec = make_record(pos, obstacles=(Sphere((1.0, 0.0, -1.0), 0.5),))
    m = compute_metrics(rec)
    assert m["min_obstacle_clearance_m"] == pytest.approx(1.3 - 0.5 - 0.15)
    assert m["obstacle_collisions"] == 0
    assert compute_metrics(make_record(pos))["min_obstacle_clearance_m"] is None


def test_obstacle_contact_counts_events():
    pos = lines(41, [[0.0, 0.6, -1.0]], [[0.5, 0.0, 0.0]])  # 0.1 m from the surface
    rec = make_record(pos, obstacles=(Sphere((1.0, 0.0, -1.0), 0.5),))
    m = compute_metrics(rec)
    assert m["min_obstacle_clearance_m"] == pytest.approx(0.1 - 0.15)
    assert m["obstacle_collisions"] == 1


# --- bookkeeping ----------------------------------------------------------------------------


def test_times_gaps_and_solver_statistics():
    t_n = 101
    pos = lines(t_n, [[0, 0, 0]], [[0.1, 0, 0]])
    gaps = np.full(t_n, np.nan)
    gaps[::10] = np.arange(11) * 0.1  # mean 0.5
    rec = make_record(pos, nash_gap=gaps, solver_ms=np.arange(t_n, dtype=float) + 1.0,
                      safety_interventions=7, end_time=9.5)
    m = compute_metrics(rec)
    assert m["nash_gap_mean"] == pytest.approx(0.5)
    assert m["solver_ms_p50"] == pytest.approx(51.0)
    assert m["solver_ms_p90"] == pytest.approx(91.0)
    assert m["total_time_s"] == pytest.approx(9.5)
    assert m["completed"] is True
    assert m["safety_filter_interventions"] == 7
    assert m["min_separation_m"] is None  # a single vehicle
    assert m["collisions"] == 0
    m = compute_metrics(replace(rec, completed=False, end_time=None,
                                nash_gap=np.full(t_n, np.nan)))
    assert m["total_time_s"] is None
    assert m["completed"] is False
    assert m["nash_gap_mean"] is None


def test_agreed_keys_are_present():
    m = compute_metrics(make_record(lines(5, [[0, 0, 0], [2, 0, 0]], [[1, 0, 0], [1, 0, 0]])))
    agreed = {
        "avg_path_length_m", "formation_accuracy_pct", "formation_accuracy_invariant_pct",
        "accuracy_within_pct", "terminal_error_mean_m", "terminal_error_median_m",
        "recovery_time_s", "total_time_s", "min_separation_m", "min_obstacle_clearance_m",
        "collisions", "safety_filter_interventions", "nash_gap_mean", "solver_ms_p50",
        "solver_ms_p90", "completed",
    }
    assert agreed <= set(m)
    assert set(m["accuracy_within_pct"]) == {"0.1", "0.15", "0.3"}


@pytest.mark.parametrize(("t_n", "n"), [(10_000, 20), (300, 200)])
def test_large_runs(t_n, n):
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.arange(n), [0.0], [-1.0]), -1).reshape(-1, 3)[:n]
    pos = grid[None] + np.linspace(0, 30, t_n)[:, None, None] * [1.0, 0.0, 0.0]
    pos = pos + rng.normal(scale=0.01, size=pos.shape)
    rec = make_record(pos, slots=pos + 0.02, obstacles=(Sphere((15.0, -3.0, -1.0), 1.0),))
    m = compute_metrics(rec)
    assert m["collisions"] == 0
    assert 0.9 < m["min_separation_m"] < 1.0
    assert m["avg_path_length_m"] > 30.0
    assert m["accuracy_within_pct"]["0.1"] == 100.0
