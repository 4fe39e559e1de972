"""Formation shapes, the virtual structure and the virtual leader.

A formation is a set of slot offsets ``r_i`` in the leader frame (forward, right, down)
[m]. The swarm flies a virtual structure: slot ``i`` sits at
``P_i(t) = P_a(t) + R_z(psi_a(t)) r_i`` (DESIGN 5.1), where ``P_a`` and ``psi_a`` are the
virtual leader's position and heading along the mission path. Which vehicle takes which
slot is decided by a minimum-cost assignment, once at the start, whenever the shape
changes and whenever the set of flying vehicles changes, so vehicles never swap across
the swarm to reach a new shape.

Everything here is a pure function of arrays; nothing reads a clock.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment


class FormationShapeError(ValueError):
    """A formation cannot be laid out for the requested number of vehicles."""


@dataclass(frozen=True)
class FormationSpec:
    """Parameters of one formation shape (leader frame: forward, right, down) [m].

    ``spacing`` is the distance between neighbours across the shape (in a row, along an
    arm, around a circle); ``row_spacing`` the distance between rows along the direction
    of travel (defaults: ``spacing`` for grids and columns, the equilateral height
    ``spacing * sqrt(3)/2`` for triangles).
    """

    shape: str
    spacing: float = 1.0
    row_spacing: float | None = None
    rows: int | None = None
    columns: int | None = None
    angle: float = 45.0
    """Half-angle of a V between the direction of travel and each arm [deg]."""
    radius: float | None = None
    """Circle radius [m]; None derives it from ``spacing`` (chord between neighbours)."""
    offsets: tuple[tuple[float, float, float], ...] | None = None
    """Explicit slots of a ``custom`` shape, (forward, right, down) [m], used as given."""
    centre: bool = True
    """Shift the slots so that their centroid is the leader (parametric shapes)."""

    def slots(self, n: int) -> np.ndarray:
        """Slot offsets for ``n`` vehicles, (n, 3)."""
        return formation_offsets(self, n)

    def capacity(self) -> int | None:
        """Number of slots the shape has by definition, None if it adapts to any count."""
        if self.shape in ("custom",):
            return len(self.offsets or ())
        if self.shape in ("grid", "square") and self.rows is not None and self.columns is not None:
            return self.rows * self.columns
        return None


def _centred(r: np.ndarray, spec: FormationSpec) -> np.ndarray:
    return r - r.mean(axis=0) if spec.centre and len(r) else r


def _rows_layout(counts: Sequence[int], spacing: float, row_spacing: float) -> np.ndarray:
    """Rows from front to back, each centred laterally; counts[k] vehicles in row k."""
    fwd = np.concatenate([np.full(c, -k * row_spacing) for k, c in enumerate(counts)])
    right = np.concatenate([(np.arange(c) - (c - 1) / 2.0) * spacing for c in counts])
    return np.stack([fwd, right, np.zeros_like(fwd)], axis=1)


def _grid(n: int, spec: FormationSpec) -> np.ndarray:
    rows, cols = spec.rows, spec.columns
    if cols is None and rows is None:
        cols = math.ceil(math.sqrt(n))
    if cols is None:
        cols = math.ceil(n / rows)
    # When vehicles are missing the row width is kept and the last row is partial.
    nrows = math.ceil(n / cols)
    if rows is not None and nrows > rows and spec.columns is not None:
        raise FormationShapeError(f"grid {rows}x{cols} has fewer than {n} slots")
    counts = [cols] * (n // cols) + ([n % cols] if n % cols else [])
    row_spacing = spec.spacing if spec.row_spacing is None else spec.row_spacing
    return _rows_layout(counts, spec.spacing, row_spacing)


def _triangle(n: int, spec: FormationSpec) -> np.ndarray:
    counts: list[int] = []
    k = 1
    while sum(counts) < n:
        counts.append(min(k, n - sum(counts)))
        k += 1
    row_spacing = spec.spacing * math.sqrt(3) / 2 if spec.row_spacing is None else spec.row_spacing
    return _rows_layout(counts, spec.spacing, row_spacing)


def _v(n: int, spec: FormationSpec) -> np.ndarray:
    # Apex first, then alternately right and left arm, one spacing further along each.
    k = np.arange(n)
    along = (k + 1) // 2 * spec.spacing  # distance from the apex along the arm
    side = np.where(k % 2 == 1, 1.0, -1.0)
    side[0] = 0.0
    a = math.radians(spec.angle)
    return np.stack([-along * math.cos(a), side * along * math.sin(a), np.zeros(n)], axis=1)


def _line(n: int, spec: FormationSpec) -> np.ndarray:
    return _rows_layout([n], spec.spacing, 0.0)


def _column(n: int, spec: FormationSpec) -> np.ndarray:
    gap = spec.spacing if spec.row_spacing is None else spec.row_spacing
    return _rows_layout([1] * n, 0.0, gap)


def _circle(n: int, spec: FormationSpec) -> np.ndarray:
    if n == 1:
        return np.zeros((1, 3))
    radius = spec.radius if spec.radius is not None else spec.spacing / (2 * math.sin(math.pi / n))
    ang = 2 * math.pi * np.arange(n) / n
    return np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)], axis=1)


def _custom(n: int, spec: FormationSpec) -> np.ndarray:
    r = np.asarray(spec.offsets or (), dtype=float).reshape(-1, 3)
    if n > len(r):
        raise FormationShapeError(f"custom formation has {len(r)} slots for {n} vehicles")
    # Fewer vehicles than slots: all slots are offered; the assignment picks n of them.
    return r.copy()


FORMATIONS: dict[str, Callable[[int, FormationSpec], np.ndarray]] = {
    "grid": _grid,
    "square": _grid,
    "triangle": _triangle,
    "wedge": _triangle,
    "v": _v,
    "line": _line,
    "abreast": _line,
    "column": _column,
    "file": _column,
    "circle": _circle,
    "custom": _custom,
}
"""Slot generators by the shape name a mission uses: (n, spec) -> offsets (n, 3)."""


def formation_offsets(spec: FormationSpec, n: int) -> np.ndarray:
    """Slot offsets of ``spec`` for ``n`` vehicles in the leader frame, (n, 3) [m].

    Parametric shapes are laid out for exactly ``n`` vehicles (so a vehicle that drops
    out gets a shape recomputed for the remaining count); a ``custom`` shape keeps all its
    slots, (m >= n, 3), and the assignment leaves the surplus empty.
    """
    if n < 1:
        raise FormationShapeError(f"a formation needs at least one vehicle (got {n})")
    try:
        make = FORMATIONS[spec.shape]
    except KeyError:
        raise FormationShapeError(
            f"unknown formation shape {spec.shape!r} (choose from {sorted(FORMATIONS)})"
        ) from None
    r = make(n, spec)
    return r if spec.shape == "custom" else _centred(r, spec)


def rotation_z(heading: np.ndarray | float) -> np.ndarray:
    """R_z(psi) taking leader-frame (forward, right, down) to NED, (..., 3, 3).

    psi = 0 looks north, positive clockwise seen from above (NED yaw).
    """
    psi = np.asarray(heading, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    z, o = np.zeros_like(psi), np.ones_like(psi)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def slot_positions(
    leader_pos: np.ndarray, heading: np.ndarray | float, offsets: np.ndarray
) -> np.ndarray:
    """Virtual-structure slots ``P_i = P_a + R_z(psi) r_i``.

    leader_pos (..., 3), heading (...), offsets (N, 3) -> (..., N, 3).
    """
    return np.asarray(leader_pos, dtype=float)[..., None, :] + rotated_offsets(heading, offsets)


def rotated_offsets(heading: np.ndarray | float, offsets: np.ndarray) -> np.ndarray:
    """``R_z(psi) r_i``, the slots relative to the leader: heading (...), offsets (N, 3)
    -> (..., N, 3). :func:`slot_positions` adds the leader's position to it."""
    psi = np.asarray(heading, dtype=float)
    if psi.ndim == 0:  # one pose (every control tick): the same numbers, fewer arrays
        c, s = float(np.cos(psi)), float(np.sin(psi))  # numpy's, as rotation_z
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    else:
        rot = rotation_z(psi)  # (..., 3, 3)
    return np.einsum("...ab,nb->...na", rot, np.asarray(offsets, dtype=float))


def assign_slots(
    positions: np.ndarray,
    slots: np.ndarray,
    cost: Literal["distance", "squared"] = "distance",
) -> np.ndarray:
    """Optimal vehicle -> slot assignment: minimum total (squared) distance.

    positions (n, 3), slots (m, 3) with m >= n -> slot index per vehicle (n,), all
    distinct. With m > n the surplus slots stay empty (a custom shape after a dropout).
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    s = np.asarray(slots, dtype=float).reshape(-1, 3)
    if len(s) < len(p):
        raise FormationShapeError(f"{len(s)} slots for {len(p)} vehicles")
    d2 = ((p[:, None, :] - s[None, :, :]) ** 2).sum(axis=-1)  # (n, m)
    c = d2 if cost == "squared" else np.sqrt(d2)
    rows, cols = linear_sum_assignment(c)
    out = np.empty(len(p), dtype=int)
    out[rows] = cols
    return out


# ---------------------------------------------------------------------------------------
# Virtual leader


@dataclass(frozen=True)
class LeaderPose:
    """Virtual leader state at one or many times (leading axes of ``t``)."""

    pos: np.ndarray
    """Position [m, NED], (..., 3)."""
    heading: np.ndarray
    """Heading [rad], (...); 0 north, clockwise positive."""
    vel: np.ndarray
    """Velocity [m/s, NED], (..., 3)."""


@dataclass(frozen=True)
class LeaderPath:
    """The virtual leader: straight segments through ``waypoints`` at constant ``speed``.

    The leader waits ``start_delay`` seconds at the first waypoint (the swarm assembles
    into its first formation there), then moves, and stops at the last waypoint at
    :attr:`arrival_time`. ``heading`` is None to face along the current segment, or a
    fixed heading [rad].
    """

    waypoints: np.ndarray
    """(K, 3) [m, NED]."""
    speed: float
    heading: float | None = None
    start_delay: float = 0.0
    _cum: np.ndarray = field(init=False, repr=False, compare=False)
    _dirs: np.ndarray = field(init=False, repr=False, compare=False)
    _psi: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        wp = np.asarray(self.waypoints, dtype=float).reshape(-1, 3)
        if len(wp) == 0:
            raise ValueError("a leader path needs at least one waypoint")
        if self.speed <= 0:
            raise ValueError(f"leader speed must be > 0 (got {self.speed})")
        object.__setattr__(self, "waypoints", wp)
        seg = np.diff(wp, axis=0)  # (K-1, 3)
        length = np.linalg.norm(seg, axis=1)
        dirs = np.where(length[:, None] > 0, seg / np.maximum(length, 1e-12)[:, None], 0.0)
        horiz = np.hypot(seg[:, 0], seg[:, 1])
        psi = np.arctan2(seg[:, 1], seg[:, 0])
        # Vertical or empty segments keep the heading of the segment before them (or the
        # first one that has one), so the formation does not spin on a climb.
        psi_filled = np.zeros(len(seg))
        last = None
        for k in range(len(seg)):
            if horiz[k] > 1e-9:
                last = psi[k]
            psi_filled[k] = np.nan if last is None else last
        first = next((psi[k] for k in range(len(seg)) if horiz[k] > 1e-9), 0.0)
        psi_filled = np.where(np.isnan(psi_filled), first, psi_filled)
        if len(seg) == 0:
            psi_filled = np.zeros(1)
            dirs = np.zeros((1, 3))
            length = np.zeros(1)
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(length)]))
        object.__setattr__(self, "_dirs", dirs)
        object.__setattr__(self, "_psi", psi_filled)
        # The same as Python floats, for one time at a time (pose, heading_at).
        object.__setattr__(self, "_cum_list", [float(c) for c in self._cum])
        object.__setattr__(self, "_psi_list", [float(p) for p in psi_filled])

    @property
    def length(self) -> float:
        """Path length [m]."""
        return float(self._cum[-1])

    @property
    def arrival_time(self) -> float:
        """Mission time at which the leader reaches the last waypoint [s]."""
        return self.start_delay + self.length / self.speed

    def waypoint_times(self) -> np.ndarray:
        """Time the leader passes each waypoint [s], (K,)."""
        n = len(self.waypoints)
        return self.start_delay + self._cum[:n] / self.speed

    def _segment(self, t: float) -> tuple[float, int]:
        """Arc length and segment index at one time ``t``: :meth:`pose`'s, in floats."""
        s = min(max((t - self.start_delay) * self.speed, 0.0), self._cum_list[-1])
        idx = bisect.bisect_right(self._cum_list, s) - 1
        return s, min(max(idx, 0), len(self._dirs) - 1)

    def _position(self, s: float, idx: int) -> np.ndarray:
        """The position (3,) at arc length ``s`` on segment ``idx``."""
        return self.waypoints[idx] + self._dirs[idx] * (s - self._cum_list[idx])

    def position_heading(self, t: float) -> tuple[np.ndarray, float]:
        """``pose(t)``'s position (3,) and heading for one time ``t``, the same values,
        without the velocity or a :class:`LeaderPose`."""
        s, idx = self._segment(float(t))
        psi = self._psi_list[idx] if self.heading is None else float(self.heading)
        return self._position(s, idx), psi

    def heading_at(self, t: float) -> float:
        """``float(self.pose(t).heading)`` for one time ``t``."""
        if self.heading is not None:
            return float(self.heading)
        return self._psi_list[self._segment(float(t))[1]]

    def pose(self, t: np.ndarray | float) -> LeaderPose:
        """Leader position, heading and velocity at mission time(s) ``t`` (...)."""
        if isinstance(t, float | int):  # one time: the same values in fewer passes
            t = float(t)
            s, idx = self._segment(t)
            pos = self._position(s, idx)
            moving = self.start_delay <= t < self.arrival_time
            vel = self._dirs[idx] * self.speed if moving else np.zeros(3)
            psi = (self._psi[idx] if self.heading is None
                   else np.full((), float(self.heading)))
            return LeaderPose(pos=pos, heading=psi, vel=vel)
        t = np.asarray(t, dtype=float)
        s = np.clip((t - self.start_delay) * self.speed, 0.0, self.length)  # arc length (...)
        nseg = len(self._dirs)
        idx = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, nseg - 1)
        pos = self.waypoints[idx] + self._dirs[idx] * (s - self._cum[idx])[..., None]
        moving = (t >= self.start_delay) & (t < self.arrival_time)
        vel = np.where(moving[..., None], self._dirs[idx] * self.speed, 0.0)
        psi = self._psi[idx] if self.heading is None else np.full(t.shape, float(self.heading))
        return LeaderPose(pos=pos, heading=psi, vel=vel)


# ---------------------------------------------------------------------------------------
# Formation sequence


@dataclass(frozen=True)
class FormationStage:
    """One formation of the mission's sequence and the time it takes over [s]."""

    spec: FormationSpec
    start_time: float


@dataclass(frozen=True)
class FormationSchedule:
    """The mission's formation sequence on the mission clock."""

    stages: tuple[FormationStage, ...]

    def index_at(self, t: np.ndarray | float) -> np.ndarray:
        """Index of the formation in force at time(s) ``t``, (...) int."""
        if isinstance(t, float | int):  # one time: the same index without arrays
            return np.intp(max(bisect.bisect_right(self._starts, float(t)) - 1, 0))
        starts = np.array([s.start_time for s in self.stages])
        return np.clip(np.searchsorted(starts, np.asarray(t, float), side="right") - 1, 0, None)

    def spec_at(self, t: float) -> FormationSpec:
        return self.stages[int(self.index_at(t))].spec

    @functools.cached_property
    def _starts(self) -> list[float]:
        return [float(s.start_time) for s in self.stages]


class VirtualStructure:
    """Slots of the active vehicles over time, with reassignment on every change.

    Holds the current vehicle -> slot assignment; :meth:`update` re-solves it when the
    formation in force or the set of active vehicles changes. Slots of inactive vehicles
    are NaN.
    """

    def __init__(
        self,
        leader: LeaderPath,
        schedule: FormationSchedule,
        n: int,
        cost: Literal["distance", "squared"] = "distance",
    ):
        self.leader = leader
        self.schedule = schedule
        self.n = n
        self.cost = cost
        self.stage: int | None = None
        self.active = np.ones(n, dtype=bool)
        self.offsets = np.full((n, 3), np.nan)  # (N, 3) leader-frame slot of each vehicle
        self.reassignments = 0
        # Slots of the last few scalar times, for the current assignment: a control tick
        # asks for t and t + dt, the next tick for t + dt again, the recorder for t.
        self._recent: dict[float, np.ndarray] = {}
        # R_z(psi) r_i of the current assignment by heading: the heading changes only
        # from one leg of the leader's path to the next, the leader's position every tick.
        self._turned: dict[tuple[float, float], np.ndarray] = {}

    def update(self, t: float, positions: np.ndarray, active: np.ndarray | None = None) -> bool:
        """Reassign if the formation or the active set changed at ``t``; True if it did.

        positions (N, 3): current (measured) positions of all vehicles, used as the
        start of the assignment together with the slots at ``t``.
        """
        act = self.active if active is None else np.asarray(active, dtype=bool)
        stage = int(self.schedule.index_at(t))
        if stage == self.stage and bool((act == self.active).all()):
            return False
        self.stage, self.active = stage, act.copy()
        self._recent.clear()
        self._turned.clear()
        self.offsets = np.full((self.n, 3), np.nan)
        n_act = int(act.sum())
        if n_act:
            r = formation_offsets(self.schedule.stages[stage].spec, n_act)  # (m, 3)
            pose = self.leader.pose(t)
            slots = slot_positions(pose.pos, pose.heading, r)  # (m, 3)
            idx = assign_slots(np.asarray(positions)[act], slots, self.cost)
            self.offsets[act] = r[idx]
        self.reassignments += 1
        return True

    def slots(self, t: np.ndarray | float) -> np.ndarray:
        """Slot positions at time(s) ``t`` for the current assignment, (..., N, 3).

        For a scalar ``t`` the array is read-only: it is kept for the next few calls at
        the same time."""
        if not isinstance(t, float | int) and np.ndim(t) != 0:
            pose = self.leader.pose(t)
            return slot_positions(pose.pos, pose.heading, self.offsets)
        key = float(t)
        out = self._recent.get(key)
        if out is None:
            # slot_positions(pose.pos, pose.heading, offsets), its rotation kept by heading
            pos, psi = self.leader.position_heading(key)
            heading = (psi, math.copysign(1.0, psi))  # -0.0 == 0.0, but sin(-0.0) is -0.0
            turned = self._turned.get(heading)
            if turned is None:
                if len(self._turned) >= 8:
                    self._turned.clear()
                turned = self._turned[heading] = rotated_offsets(psi, self.offsets)
            out = pos + turned
            out.flags.writeable = False
            if len(self._recent) >= 4:
                self._recent.pop(next(iter(self._recent)))
            self._recent[key] = out
        return out
