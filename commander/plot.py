"""Figures of a run (matplotlib, written as PNG): the same for a flight and a simulation.

Every function takes plain arrays: ``t`` (T,), ``pos``/``slots`` (T, N, 3) in the mission
frame (NED), ``active`` (T, N), and the mission's obstacles, so ``swarm plot RUN_DIR``
(from telemetry.csv) and the benchmark (from ``simulate``) draw identical figures.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patches
from scipy.spatial import cKDTree

from .obstacles import ObstacleSet

_TOP_STYLE = {"facecolor": "0.75", "edgecolor": "0.3", "alpha": 0.8, "zorder": 1}
_STYLE_3D = {"plot_surface": {"color": "0.6", "alpha": 0.4}, "plot": {"color": "0.4"}}
"""How obstacles are drawn; what is drawn is each shape's own (``top_view``, ``view_3d``)."""


def draw_obstacles_top(ax, obstacles: ObstacleSet) -> None:
    """The obstacles as seen from above (east right, north up) on a top-view axes; the bench's
    trajectory panels draw them the same way as a run's own figure."""
    for o in obstacles.obstacles:
        patch, kwargs = o.top_view()
        ax.add_patch(getattr(patches, patch)(**kwargs, **_TOP_STYLE))


def draw_obstacles_3d(ax, obstacles: ObstacleSet) -> None:
    """The obstacles on a 3-D axes (east, north, height)."""
    for o in obstacles.obstacles:
        for method, args in o.view_3d():
            getattr(ax, method)(*args, **_STYLE_3D.get(method, {}))


def _save(fig, ax, path: Path, title: str) -> Path:
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def separation_over_time(pos: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Minimum distance between active vehicles at each sample, (T,) (inf if < 2)."""
    out = np.full(pos.shape[0], np.inf)
    for k in range(pos.shape[0]):  # one KD-tree query per sample, vectorised over pairs
        p = pos[k][active[k] & np.all(np.isfinite(pos[k]), axis=1)]
        if len(p) >= 2:
            d, _ = cKDTree(p).query(p, k=2)
            out[k] = float(d[:, 1].min())
    return out


def trajectories(path: Path, t, pos, slots, active, obstacles: ObstacleSet,
                 title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 7))
    draw_obstacles_top(ax, obstacles)
    n = pos.shape[1]
    cmap = plt.get_cmap("viridis", max(n, 2))
    for i in range(n):
        m = active[:, i] & np.isfinite(pos[:, i, 0])
        ax.plot(pos[m, i, 1], pos[m, i, 0], lw=0.9, color=cmap(i), zorder=2)
    for frac, marker in ((0.0, "s"), (0.5, "o"), (1.0, "^")):
        k = min(int(frac * (len(t) - 1)), len(t) - 1) if len(t) else 0
        if len(t):
            ax.scatter(slots[k, :, 1], slots[k, :, 0], marker=marker, s=18, facecolor="none",
                       edgecolor="crimson", zorder=3, label=f"slots t={t[k]:.1f} s")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, ax, path, title or "Trajectories (top view)")


def trajectories_3d(path: Path, t, pos, active, obstacles: ObstacleSet, title: str = "") -> Path:
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    n = pos.shape[1]
    cmap = plt.get_cmap("viridis", max(n, 2))
    for i in range(n):
        m = active[:, i] & np.isfinite(pos[:, i, 0])
        ax.plot(pos[m, i, 1], pos[m, i, 0], -pos[m, i, 2], lw=0.8, color=cmap(i))
    draw_obstacles_3d(ax, obstacles)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("height [m]")
    return _save(fig, ax, path, title or "Trajectories (3-D)")


def formation_error(path: Path, series: dict[str, tuple[np.ndarray, np.ndarray]],
                    title: str = "") -> Path:
    """``series``: label -> (t (T,), mean error (T,)); several methods on one axes."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for label, (t, err) in series.items():
        ax.plot(t, err, lw=1.1, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean |p - P| [m]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    if len(series) > 1:
        ax.legend(fontsize=8)
    return _save(fig, ax, path, title or "Formation error")


def separation(path: Path, t, sep, radius: float, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, sep, lw=1.1, label="minimum separation")
    ax.axhline(2 * radius, color="crimson", ls="--", lw=1,
               label=f"collision (2r = {2 * radius:g} m)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, ax, path, title or "Minimum separation between vehicles")


def solver_time(path: Path, t, ms, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, ms, lw=0.8)
    if np.isfinite(ms).any():
        ax.axhline(float(np.nanmedian(ms)), color="crimson", ls="--", lw=1,
                   label=f"median {np.nanmedian(ms):.2f} ms")
        ax.legend(fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("solver time per tick [ms]")
    ax.grid(alpha=0.3)
    return _save(fig, ax, path, title or "Solver time per control tick")


def run_figures(out_dir: Path, t, pos, slots, active, obstacles: ObstacleSet, solver_ms,
                radius: float, title: str = "", raw_pos=None) -> list[Path]:
    """All figures of one run into ``out_dir``; returns their paths.

    ``pos``: the positions the metrics used; ``raw_pos``: the reported positions, if the
    metrics smoothed them: the trajectories show those, unfiltered. Trajectories and the
    separation include vehicles outside the formation (they are still flying).
    """
    out_dir = Path(out_dir)
    err = np.linalg.norm(pos - slots, axis=2)
    err = np.where(active, err, np.nan)
    mean_err = np.nanmean(np.where(np.isfinite(err), err, np.nan), axis=1) if err.size else err
    present = np.all(np.isfinite(pos), axis=-1)
    sep = separation_over_time(pos, present)
    track = pos if raw_pos is None else raw_pos
    seen = np.all(np.isfinite(track), axis=-1)
    return [
        trajectories(out_dir / "trajectories.png", t, track, slots, seen, obstacles, title),
        trajectories_3d(out_dir / "trajectories_3d.png", t, track, seen, obstacles, title),
        formation_error(out_dir / "formation_error.png", {"mean": (t, mean_err)}, title),
        separation(out_dir / "separation.png", t, sep, radius, title),
        solver_time(out_dir / "solver_time.png", t, solver_ms, title),
    ]
