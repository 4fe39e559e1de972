"""Run metrics (DESIGN §5.7), computed from the TRUE states of a recorded run.

Conventions used throughout, so that numbers from different runs compare:

* Only **active** vehicles count at a sample (vehicles in the game) in the error, path,
  clearance and recovery figures. **Contacts and separation count every vehicle that is
  physically present** (``present``; by default every vehicle with a finite position):
  a vehicle that left the formation still flies until it lands, and a pass 0.14 m from
  it is a collision whatever the game thinks of it.
* **Terminal** quantities (formation accuracy, threshold accuracy, terminal error) use the
  last recorded sample: the record ends when the mission does, and the last sample is what
  the vehicles hold at the end. A window would average over the final approach instead.
* **Clearance** to obstacles is measured from the vehicle's centre to the surface. The
  influence test of the recovery time uses it as is (as the avoider does, against
  ``influence_distance``); the reported minimum obstacle clearance subtracts the vehicle
  radius, so 0 means touching.
* Quantities that do not exist for a run are ``None``, never a made-up number: no obstacles
  -> no clearance, fewer than two vehicles -> no separation, not recovered -> no recovery time.
  The one defined value: a run that never came near an obstacle has nothing to recover from,
  so its recovery time is 0.0, flagged by ``obstacle_encountered`` False.

Everything is vectorised over time and vehicles; pairwise separations are done in chunks
of samples (all pairs at once) for small swarms and with a k-d tree per sample for large
ones (10,000 samples: ~0.2 s for 20 vehicles, ~3 s for 200 with three obstacles, most of
it in the obstacle distance field and the k-d trees).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from commander.obstacles import ObstacleSet, as_obstacle_set
from commander.params import param

THRESHOLDS_M = (0.1, 0.15, 0.3)
"""Error thresholds of the threshold accuracy (seed Table 3) [m]."""
_DENSE_MAX_VEHICLES = 64
"""Up to this many vehicles separations are computed for all pairs at once (faster); above
it with a k-d tree per sample (measured crossover near N = 80)."""
_CHUNK_ELEMENTS = 1_000_000
"""Pairs x samples (or vehicles x obstacles x samples) evaluated per chunk, bounding memory."""
_EPS_T = 1e-9


@dataclass
class RunRecord:
    """One recorded run: what the metrics need, sampled at the control ticks."""

    t: np.ndarray
    """Time of each sample from mission start [s], (T,), increasing."""
    pos: np.ndarray
    """True positions [m, NED mission frame], (T, N, 3)."""
    slots: np.ndarray
    """Slot targets P_i(t) [m, NED], (T, N, 3)."""
    active: np.ndarray
    """Vehicle in the game at the sample, (T, N) bool."""
    obstacles: ObstacleSet
    """The mission's static obstacles."""
    radius: float
    """Vehicle radius [m]; two vehicles touch below 2 * radius."""
    spacing: float
    """Nominal neighbour spacing L of the formation [m] (frame-invariant accuracy)."""
    influence_distance: float
    """Obstacle influence distance d_safe [m] (recovery time)."""
    nash_gap: np.ndarray
    """Nikaido-Isoda gap per sample, (T,), NaN where not computed."""
    solver_ms: np.ndarray
    """Solver wall time per sample [ms], (T,) (NaN where no solve happened)."""
    safety_interventions: int
    """Separation-filter interventions over the run (Controller.interventions)."""
    completed: bool
    """The mission reached its end."""
    end_time: float | None
    """Time the mission ended (arrival) [s], None if it never did."""
    eps_rec: float = param(0.1, unit="m", gt=0, doc=(
        "Recovery tolerance: every vehicle within this of its slot ..."))
    rec_hold: float = param(1.0, unit="s", gt=0, doc="... for this long.")
    present: np.ndarray | None = None
    """Vehicle physically there at the sample (T, N) bool, for separation and contacts;
    None: every vehicle whose position is finite."""

    def present_mask(self) -> np.ndarray:
        if self.present is not None:
            return np.asarray(self.present, bool) & np.all(np.isfinite(self.pos), axis=-1)
        return np.all(np.isfinite(np.asarray(self.pos, float)), axis=-1)


POSITION_FILTER_TAU = 0.5
"""[s] time constant of the smoothing of reported positions for the metrics (a flight
without true states: real vehicles, or a replayed record)."""


def smooth_positions(t: np.ndarray, pos: np.ndarray, tau: float) -> np.ndarray:
    """Zero-phase low-pass of reported positions (T, N, 3) sampled at times t (T,).

    Reported positions carry the positioning noise (5 cm per axis indoors, more outdoors);
    unfiltered, the noise alone adds metres of path length per minute and keeps a 0.15 m
    recovery test from ever holding for 20 vehicles. The filter runs forward and then
    backward in time (a first-order low-pass of time constant ``tau`` each way), so a moving
    vehicle is not trailed by speed x tau, and it filters the positions themselves, never
    the error against a slot: a slot that jumps (a formation change, a re-assignment) does
    not drag the smoothed path with it. Samples that are NaN (no data) stay NaN and are
    bridged by holding the last value inside the filter.
    """
    x = np.asarray(pos, dtype=float)
    t = np.asarray(t, dtype=float)
    if len(t) < 2:
        return x.copy()
    finite = np.isfinite(x)
    alpha = 1.0 - np.exp(-np.diff(t) / tau)  # (T-1,) per-step gain at the actual spacing
    alpha = alpha.reshape((-1,) + (1,) * (x.ndim - 1))

    def one_way(y: np.ndarray, gains: np.ndarray) -> np.ndarray:
        out = y.copy()
        for k in range(1, len(out)):  # over time; each step is one array operation
            prev, cur = out[k - 1], out[k]
            upd = prev + gains[k - 1] * (cur - prev)
            out[k] = np.where(np.isfinite(cur), np.where(np.isfinite(prev), upd, cur), prev)
        return out

    fwd = one_way(x, alpha)
    back = one_way(fwd[::-1], alpha[::-1])[::-1]
    return np.where(finite, back, np.nan)


def slot_errors(rec: RunRecord) -> np.ndarray:
    """|p_i - P_i| per sample and vehicle [m], (T, N); NaN where inactive."""
    err = np.linalg.norm(np.asarray(rec.pos, float) - np.asarray(rec.slots, float), axis=-1)
    return np.where(np.asarray(rec.active, bool), err, np.nan)


def formation_error(rec: RunRecord, errors: np.ndarray | None = None) -> np.ndarray:
    """Mean slot error over the active vehicles at each sample [m], (T,); NaN if none active.

    ``errors``: :func:`slot_errors` of the record, if already computed.
    """
    err = slot_errors(rec) if errors is None else errors
    count = np.sum(~np.isnan(err), axis=1)
    total = np.nansum(err, axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def path_lengths(rec: RunRecord) -> np.ndarray:
    """Distance flown by each vehicle [m], (N,): sum of |p(k+1) - p(k)| over the segments
    where the vehicle is active at both ends."""
    pos = np.asarray(rec.pos, float)
    act = np.asarray(rec.active, bool)
    if pos.shape[0] < 2:
        return np.zeros(pos.shape[1])
    step = np.linalg.norm(np.diff(pos, axis=0), axis=-1)  # (T-1, N)
    return np.where(act[1:] & act[:-1], step, 0.0).sum(axis=0)


def centre_clearance(rec: RunRecord) -> np.ndarray:
    """Distance from each vehicle's centre to the nearest obstacle surface [m], (T, N).

    +inf where there are no obstacles or the vehicle is inactive.
    """
    pos = np.asarray(rec.pos, float)
    t_n, n = pos.shape[:2]
    out = np.full((t_n, n), np.inf)
    obstacles = as_obstacle_set(rec.obstacles)
    k = len(obstacles)
    if k == 0 or n == 0:
        return out
    chunk = max(1, _CHUNK_ELEMENTS // max(1, n * k * 4))
    for s in range(0, t_n, chunk):  # chunks bound memory; each chunk is vectorised
        out[s : s + chunk] = obstacles.clearance(pos[s : s + chunk])
    return np.where(np.asarray(rec.active, bool), out, np.inf)


def _pair_contacts_dense(
    pos: np.ndarray, act: np.ndarray, contact: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """All pairs at once, chunked over samples. Returns (min separation, contact sample
    index (C,), contact pair key i * N + j with i < j (C,)).

    Squared distances come from the Gram matrix (one batched matmul per chunk); positions
    are centred per sample first, so the cancellation error stays far below a millimetre.
    """
    t_n, n = act.shape
    lower = np.tril(np.ones((n, n), dtype=bool))  # self pairs and duplicates
    chunk = max(1, _CHUNK_ELEMENTS // (n * n))
    best = np.inf
    ks, keys = [], []
    for s in range(0, t_n, chunk):  # chunks bound memory; each chunk is vectorised
        p = pos[s : s + chunk]  # (C, N, 3)
        p = p - p.mean(axis=1, keepdims=True)
        a = act[s : s + chunk]  # (C, N)
        sq = (p * p).sum(-1)  # (C, N)
        d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * (p @ p.transpose(0, 2, 1))  # (C, N, N)
        d2 = np.where(a[:, :, None] & a[:, None, :] & ~lower, np.maximum(d2, 0.0), np.inf)
        if d2.size:
            best = min(best, float(d2.min()))
        kk, ii, jj = np.nonzero(d2 < contact**2)
        ks.append(kk + s)
        keys.append(ii * n + jj)
    return float(np.sqrt(best)), np.concatenate(ks), np.concatenate(keys)


def _pair_contacts_tree(
    pos: np.ndarray, act: np.ndarray, contact: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """Same as the dense version, with a k-d tree per sample (large swarms)."""
    t_n, n = act.shape
    best = np.inf
    ks, keys = [], []
    for k in range(t_n):  # one tree per sample: cost ~ N log N, not N^2
        idx = np.flatnonzero(act[k])
        if idx.size < 2:
            continue
        p = pos[k, idx]
        tree = cKDTree(p)
        dd, _ = tree.query(p, k=2)
        best = min(best, float(dd[:, 1].min()))
        if dd[:, 1].min() < contact:
            pairs = tree.query_pairs(contact, output_type="ndarray")
            d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=-1)
            pairs = pairs[d < contact]  # query_pairs is <=, contact is strict
            i, j = idx[pairs[:, 0]], idx[pairs[:, 1]]
            lo, hi = np.minimum(i, j), np.maximum(i, j)
            ks.append(np.full(lo.size, k))
            keys.append(lo * n + hi)
    if not ks:
        return best, np.zeros(0, int), np.zeros(0, int)
    return best, np.concatenate(ks), np.concatenate(keys)


def _count_events(sample: np.ndarray, key: np.ndarray) -> int:
    """Number of distinct contact events: runs of consecutive samples of the same key."""
    if sample.size == 0:
        return 0
    order = np.lexsort((sample, key))
    s, k = sample[order], key[order]
    new = np.ones(s.size, dtype=bool)
    new[1:] = (k[1:] != k[:-1]) | (s[1:] != s[:-1] + 1)
    return int(new.sum())


def separation_stats(rec: RunRecord, *, dense: bool | None = None) -> tuple[float | None, int]:
    """(minimum centre distance over present pairs and time [m] or None, collision events).

    Every vehicle physically present counts (``RunRecord.present_mask``), in the game or
    not. A collision event is one pair in contact (distance < 2 * radius) over consecutive
    samples: a contact lasting ten samples is one collision. ``dense`` forces the
    all-pairs (True) or k-d tree (False) path; None chooses by swarm size.
    """
    act = rec.present_mask()
    pos = np.where(act[..., None], np.asarray(rec.pos, float), 0.0)
    n = act.shape[1]
    if n < 2 or pos.shape[0] == 0:
        return None, 0
    if dense is None:
        dense = n <= _DENSE_MAX_VEHICLES
    finder = _pair_contacts_dense if dense else _pair_contacts_tree
    best, sample, key = finder(pos, act, 2.0 * rec.radius)
    return (None if not np.isfinite(best) else best), _count_events(sample, key)


def _hold_start(ok: np.ndarray, t: np.ndarray, start: int, hold: float) -> int | None:
    """First index k >= start from which ``ok`` holds over [t_k, t_k + hold], observed in
    full (the record reaches t_k + hold); None if there is none."""
    t_n = ok.size
    # next_bad[k]: first index >= k where ok is False (t_n if none).
    bad_at = np.where(~ok, np.arange(t_n), t_n)
    next_bad = np.minimum.accumulate(bad_at[::-1])[::-1]
    t_ext = np.append(t, np.inf)
    held = np.where(
        next_bad < t_n,
        t_ext[next_bad] > t + hold + _EPS_T,
        t[-1] >= t + hold - _EPS_T,
    )
    good = ok & held
    good[:start] = False
    hits = np.flatnonzero(good)
    return int(hits[0]) if hits.size else None


def recovery(
    rec: RunRecord, clearance: np.ndarray | None = None, errors: np.ndarray | None = None
) -> dict:
    """Recovery after the obstacles (DESIGN §5.7).

    The clock starts at the first sample after the last one at which any active vehicle was
    within ``influence_distance`` of an obstacle (centre clearance <= influence distance),
    and stops at the first sample from which every active vehicle stays within ``eps_rec``
    of its slot for ``rec_hold`` seconds. Returns
    ``recovery_time_s`` (None if it never stops, or the run ends inside the influence),
    ``recovery_start_s`` (None likewise), ``obstacle_encountered`` and ``settle_time_s``.

    A run in which no vehicle ever came under an obstacle's influence has nothing to
    recover from: ``recovery_time_s`` is 0.0 and ``obstacle_encountered`` is False.
    ``settle_time_s`` (from mission start to the first such hold, or None) is reported for
    every run and is the comparable figure for obstacle-free missions. ``clearance`` and
    ``errors`` (:func:`centre_clearance`, :func:`slot_errors`) may be passed in if known.
    """
    t = np.asarray(rec.t, float)
    if t.size == 0:
        return {"recovery_time_s": None, "recovery_start_s": None,
                "obstacle_encountered": False, "settle_time_s": None}
    err = slot_errors(rec) if errors is None else errors
    ok = np.all(np.isnan(err) | (err <= rec.eps_rec), axis=1)  # (T,)
    settle = _hold_start(ok, t, 0, rec.rec_hold)
    out = {"settle_time_s": None if settle is None else float(t[settle] - t[0])}
    clr = centre_clearance(rec) if clearance is None else clearance
    inside = np.any(clr <= rec.influence_distance, axis=1)  # (T,)
    if not np.any(inside):
        out.update(recovery_time_s=0.0, recovery_start_s=None, obstacle_encountered=False)
        return out
    last_inside = int(np.flatnonzero(inside)[-1])
    out["obstacle_encountered"] = True
    if last_inside == t.size - 1:
        out.update(recovery_time_s=None, recovery_start_s=None)
        return out
    start = last_inside + 1
    hit = _hold_start(ok, t, start, rec.rec_hold)
    out["recovery_start_s"] = float(t[start])
    out["recovery_time_s"] = None if hit is None else float(t[hit] - t[start])
    return out


def _nan_stat(x: np.ndarray, fn) -> float | None:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(fn(x)) if x.size else None


def compute_metrics(rec: RunRecord) -> dict:
    """All metrics of DESIGN §5.7 for one run, as a JSON-ready dict (floats, ints, None).

    Keys of the agreed interface:

    - ``avg_path_length_m``: distance flown (segments while active), mean over the vehicles
      ever active.
    - ``formation_accuracy_pct``: seed form ``(1 - mean_i |p_i - P_i| / |P_i|) * 100`` at the
      last sample. It depends on where the mission frame's origin is (|P_i| is the slot's
      distance from it), so it is kept for comparison with the seed only; vehicles whose slot
      is at the origin are left out of it.
    - ``formation_accuracy_invariant_pct``: the same with the nominal spacing L in place of
      |P_i|, clipped to [0, 100]; independent of the frame.
    - ``accuracy_within_pct``: {"0.1", "0.15", "0.3"} -> share [%] of the active vehicles with
      final error <= T.
    - ``terminal_error_mean_m``, ``terminal_error_median_m``: final slot errors.
    - ``recovery_time_s``: see :func:`recovery`; None if not recovered.
    - ``total_time_s``: ``end_time`` for a completed run, else None.
    - ``min_separation_m``: minimum centre distance over present pairs and time (None if N < 2).
    - ``min_obstacle_clearance_m``: minimum over active vehicles and time of centre-to-surface
      distance minus the radius (negative = penetrating; None without obstacles).
    - ``collisions``: distinct pair-contact events (separation < 2 * radius).
    - ``safety_filter_interventions``, ``completed``: copied from the record.
    - ``nash_gap_mean``: mean of the finite gaps (None if none); ``solver_ms_p50/p90``.

    Additional keys: ``obstacle_encountered``, ``recovery_start_s``, ``settle_time_s``,
    ``obstacle_collisions`` (distinct vehicle-obstacle contact events, clearance minus
    radius < 0), ``mean_formation_error_m`` (mean of :func:`formation_error` over the run)
    and ``n_vehicles`` (vehicles ever active).
    """
    t = np.asarray(rec.t, float)
    act = np.asarray(rec.active, bool)
    ever = np.any(act, axis=0)  # (N,)

    lengths = path_lengths(rec)
    avg_path = float(lengths[ever].mean()) if np.any(ever) else None

    out: dict = {"n_vehicles": int(ever.sum()), "avg_path_length_m": avg_path}

    # Terminal formation quality at the last sample.
    if t.size:
        last_act = act[-1]
        pos_f = np.asarray(rec.pos, float)[-1][last_act]  # (M, 3)
        slot_f = np.asarray(rec.slots, float)[-1][last_act]
        e = np.linalg.norm(pos_f - slot_f, axis=-1)  # (M,)
    else:
        slot_f = np.zeros((0, 3))
        e = np.zeros(0)
    if e.size:
        norm_p = np.linalg.norm(slot_f, axis=-1)
        keep = norm_p > 1e-9
        out["formation_accuracy_pct"] = (
            float((1.0 - np.mean(e[keep] / norm_p[keep])) * 100.0) if np.any(keep) else None
        )
        inv = (1.0 - e.mean() / rec.spacing) * 100.0 if rec.spacing > 0 else np.nan
        out["formation_accuracy_invariant_pct"] = (
            float(np.clip(inv, 0.0, 100.0)) if np.isfinite(inv) else None
        )
        out["accuracy_within_pct"] = {
            f"{thr:g}": float(np.mean(e <= thr + 1e-12) * 100.0) for thr in THRESHOLDS_M
        }
        out["terminal_error_mean_m"] = float(e.mean())
        out["terminal_error_median_m"] = float(np.median(e))
    else:
        out["formation_accuracy_pct"] = None
        out["formation_accuracy_invariant_pct"] = None
        out["accuracy_within_pct"] = {f"{thr:g}": None for thr in THRESHOLDS_M}
        out["terminal_error_mean_m"] = None
        out["terminal_error_median_m"] = None
    err = slot_errors(rec)  # (T, N)
    out["mean_formation_error_m"] = _nan_stat(formation_error(rec, err), np.mean)

    clr = centre_clearance(rec)  # (T, N)
    out.update(recovery(rec, clr, err))
    out["total_time_s"] = (
        float(rec.end_time) if rec.completed and rec.end_time is not None else None
    )

    min_sep, collisions = separation_stats(rec)
    out["min_separation_m"] = min_sep
    if np.any(np.isfinite(clr)):
        surf = clr - rec.radius
        out["min_obstacle_clearance_m"] = float(surf[np.isfinite(surf)].min())
        k, i = np.nonzero(surf < 0.0)
        out["obstacle_collisions"] = _count_events(k, i)
    else:
        out["min_obstacle_clearance_m"] = None
        out["obstacle_collisions"] = 0
    out["collisions"] = collisions

    out["safety_filter_interventions"] = int(rec.safety_interventions)
    out["nash_gap_mean"] = _nan_stat(rec.nash_gap, np.mean)
    out["solver_ms_p50"] = _nan_stat(rec.solver_ms, lambda x: np.percentile(x, 50))
    out["solver_ms_p90"] = _nan_stat(rec.solver_ms, lambda x: np.percentile(x, 90))
    out["completed"] = bool(rec.completed)
    return out
