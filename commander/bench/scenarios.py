"""Mission instances of the bench's scenarios.

A scenario is a mission (a name in ``missions/`` or a YAML path), ``paper_20_stacked``
(:func:`stacked_mission`) or the ``random_obstacles`` family
(:func:`random_obstacle_mission`); :func:`scenario_instances` turns it into one
:class:`Instance` per seed under the common conditions (:func:`apply_common`), and
:func:`method_mission` is the mission one method flies from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .conditions import BUDGET, COMMON, DOWNWASH, MISSIONS

if TYPE_CHECKING:
    from commander.mission import Mission


def mission_path(name: str) -> Path:
    p = Path(name)
    return p if p.suffix in (".yaml", ".yml") else MISSIONS / f"{name}.yaml"


def random_obstacle_mission(layout_seed: int, base: Mission | None = None, *,
                            count: tuple[int, int] = (3, 5),
                            radius: tuple[float, float] = (0.2, 0.35),
                            north: tuple[float, float] = (5.0, 12.0),
                            east: tuple[float, float] = (-2.5, 2.5),
                            gap: float = 1.0, start_clearance: float = 2.0) -> Mission:
    """Instance ``layout_seed`` of the randomized-obstacle family.

    The paper mission (``paper_20``) with its three pillars replaced by 3-5 pillars of
    radius 0.2-0.35 m, centres uniform in north 5-12 m and east -2.5..2.5 m (the grid is
    4 m wide, so every pillar stands in the swarm's path). Pillars are drawn one by one and
    redrawn until they keep ``gap`` (1 m) of free space to every other pillar (a vehicle
    of 0.3 m fits between any two) and ``start_clearance`` (2 m) from every vehicle of
    the start layout; the final slots (north 16.2-19.8 m) are far behind the last one.
    The layout depends on ``layout_seed`` only, through its own generator.
    """
    from commander.mission import load_mission, parse_mission

    base = load_mission(MISSIONS / "paper_20.yaml") if base is None else base
    rng = np.random.default_rng([0x0B57AC1E, int(layout_seed)])
    start = base.initial_positions()[:, :2]  # (N, 2) north, east
    k = int(rng.integers(count[0], count[1] + 1))
    pillars: list[tuple[float, float, float]] = []
    for _ in range(10_000):  # rejection sampling; a layout needs a few dozen draws at most
        if len(pillars) == k:
            break
        r = float(rng.uniform(*radius))
        c = np.array([rng.uniform(*north), rng.uniform(*east)])
        far_from_start = np.min(np.linalg.norm(start - c, axis=1)) - r >= start_clearance
        apart = all(np.hypot(c[0] - n0, c[1] - e0) - r - r0 >= gap for n0, e0, r0 in pillars)
        if far_from_start and apart:
            pillars.append((float(c[0]), float(c[1]), r))
    else:  # pragma: no cover - the region holds 5 pillars easily
        raise RuntimeError(f"no obstacle layout for seed {layout_seed}")
    data = base.to_dict()
    data["name"] = f"random_obstacles_{layout_seed}"
    data["description"] = (f"paper_20 with {k} random pillars (layout seed {layout_seed})")
    data["obstacles"] = [
        {"type": "pillar", "center": [round(n0, 3), round(e0, 3)], "radius": round(r0, 3),
         "height": 3.0, "name": f"pillar {j}"}
        for j, (n0, e0, r0) in enumerate(sorted(pillars))
    ]
    return parse_mission(data, source=data["name"])


def stacked_mission(base: Mission | None = None, *, layer_gap: float = 0.8) -> Mission:
    """``paper_20_stacked``: the paper mission flown as two layers of 2 x 5 vehicles, the
    upper layer ``layer_gap`` (0.8 m) straight above the lower one.

    The seed blames APF's real-flight failures on aerodynamic interference "especially
    among vertically stacked drones" and flies a dual-layer formation (its Fig. 12c); in
    the single-layer reconstruction no vehicle is ever under another, so the downwash
    model has nothing to act on. Here every lower vehicle sits in the downwash of the one
    above it (radius 0.3 m, depth 1.5 m, 2 m/s^2 at the rotor fading to 0 at 1.5 m: ~0.9
    m/s^2 at 0.8 m). The vehicles take off from the same 4 x 5 ground grid and assemble
    into the layers during a 6 s hover before the leader moves.
    """
    from commander.mission import load_mission, parse_mission

    base = load_mission(MISSIONS / "paper_20.yaml") if base is None else base
    data = base.to_dict()
    offsets = [[fwd, right, down] for down in (0.0, -layer_gap) for fwd in (0.6, -0.6)
               for right in (-2.0, -1.0, 0.0, 1.0, 2.0)]
    data["name"] = "paper_20_stacked"
    data["description"] = "paper_20 as two stacked layers of 2 x 5 (downwash acts)"
    data["formations"] = [{"shape": "custom", "offsets": offsets, "spacing": 1.0,
                           "at": "start"}]
    data["leader"] = {**data["leader"], "start_delay": 6.0}
    data["simulation"] = {**data["simulation"],
                          "downwash": dict(DOWNWASH)}
    return parse_mission(data, source=data["name"])


def apply_common(mission: Mission, **overrides: Any) -> Mission:
    """The mission under the bench's common conditions (COMMON, BUDGET) plus overrides."""
    merged: dict[str, Any] = {k: dict(v) for k, v in COMMON.items()}
    merged["solver"] = {**mission.to_dict().get("solver", {}), **BUDGET, "warm_start": False}
    for key, value in overrides.items():
        if key in ("population", "iterations", "mode"):
            merged["solver"][key] = value
        elif key in ("time_limit", "pos_noise", "vel_noise", "delay"):
            merged["simulation"][key] = value
        elif isinstance(value, dict) and key in merged:
            merged[key].update(value)
        else:
            merged[key] = value
    return mission.with_overrides(**merged)


@dataclass(frozen=True)
class Instance:
    """One mission instance of a scenario flown with one seed by every method."""

    scenario: str
    index: int
    seed: int
    mission: dict
    """Mission.to_dict() (picklable, parsed again in the worker)."""


def scenario_instances(scenario: str, seeds: Sequence[int], **overrides: Any) -> list[Instance]:
    """The instances of ``scenario`` for ``seeds``.

    Fixed missions (a name in ``missions/``, a YAML path or ``paper_20_stacked``, see
    :func:`stacked_mission`) are the same mission with each seed; ``random_obstacles``
    instance k is layout ``seeds[k]`` flown with seed ``seeds[k]``.
    """
    from commander.mission import load_mission

    out = []
    if scenario == "random_obstacles":
        base = load_mission(MISSIONS / "paper_20.yaml")
        for k, s in enumerate(seeds):
            m = apply_common(random_obstacle_mission(s, base), **overrides)
            out.append(Instance(scenario, k, int(s), m.to_dict()))
        return out
    base = stacked_mission() if scenario == "paper_20_stacked" else \
        load_mission(mission_path(scenario))
    data = apply_common(base, **overrides).to_dict()
    return [Instance(scenario, k, int(s), data) for k, s in enumerate(seeds)]


def scenario_name(spec: str) -> str:
    """Short name of a scenario given by name or YAML path."""
    return Path(spec).stem if spec.endswith((".yaml", ".yml")) else spec


def method_mission(mission: dict, method: str) -> tuple[Mission, str]:
    """The mission a method flies, and its registry name.

    ``name@mode`` (e.g. ``ivya-nash@joint``, ``ipso@per-vehicle``) flies registry method
    ``name`` in search mode ``mode`` instead of its default (an ablation, same budget): the
    mission's solver section is replaced by that method with the same population and
    iterations (IVYA-C keeps the mission's p_chaos).
    """
    from commander.mission import parse_mission

    if "@" not in method:
        return parse_mission(mission, source=mission.get("name", "bench")), method
    name, mode = method.split("@", 1)
    data = dict(mission)
    old = dict(mission.get("solver", {}))
    new = {"name": name, "mode": mode, "population": old.get("population", 20),
           "iterations": old.get("iterations", 100), "warm_start": False}
    if name == old.get("name") and "p_chaos" in old:
        new["p_chaos"] = old["p_chaos"]
    data["solver"] = new
    return parse_mission(data, source=f"{mission.get('name', 'bench')} ({method})"), name
