"""Mission loading and validation: typed sections, converters, and errors with field paths."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from commander.mission import Mission, MissionError, load_mission, parse_mission
from commander.obstacles import Box, Cylinder, ObstacleSet, Sphere

MISSIONS = sorted((Path(__file__).resolve().parent.parent / "missions").glob("*.yaml"))


def small() -> dict:
    """A valid mission as plain data; tests break one thing at a time."""
    return {
        "name": "t",
        "vehicles": {
            "count": 4,
            "radius": 0.15,
            "layout": {"type": "grid", "rows": 2, "columns": 2, "spacing": 1.0},
        },
        "formations": [
            {"shape": "grid", "rows": 2, "columns": 2, "spacing": 1.0},
            {"shape": "line", "spacing": 1.0, "at": {"waypoint": 1}},
        ],
        "leader": {"waypoints": [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]], "speed": 0.5},
        "obstacles": [{"type": "pillar", "center": [3.0, 3.0], "radius": 0.3, "height": 3.0}],
    }


def problems_of(data: dict) -> list[str]:
    with pytest.raises(MissionError) as info:
        parse_mission(data)
    assert info.value.problems, "a MissionError must list its problems"
    for p in info.value.problems:
        assert p in str(info.value)
    return info.value.problems


def test_shipped_missions_exist():
    names = {p.stem for p in MISSIONS}
    assert {"paper_20", "demo_5"} <= names and len(names) >= 3


@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.stem)
def test_round_trip_of_shipped_missions(path):
    m = load_mission(path)
    assert isinstance(m, Mission)
    plain = m.to_dict()
    again = parse_mission(plain)
    assert again == m
    # Through YAML text, as a run directory stores it.
    assert parse_mission(yaml.safe_load(m.to_yaml())) == m
    assert again.to_dict() == plain


def test_paper_mission_matches_design_section_6():
    m = load_mission(next(p for p in MISSIONS if p.stem == "paper_20"))
    assert m.n == 20 and m.vehicles.radius == pytest.approx(0.15)
    assert m.leader.speed == pytest.approx(0.3)
    r = m.formation_schedule().stages[0].spec.slots(20)
    fwd = np.unique(np.round(r[:, 0], 9))
    right = np.unique(np.round(r[:, 1], 9))
    np.testing.assert_allclose(np.diff(fwd), 1.2)
    np.testing.assert_allclose(np.diff(right), 1.0)
    assert (len(fwd), len(right)) == (4, 5)
    pp = m.physics_params()
    assert (pp.pos_noise, pp.vel_noise) == (0.05, 0.05)
    assert m.simulation.delay == pytest.approx(0.02)
    # Obstacles in the middle of the path, crossing the swarm's lateral extent.
    wp = m.leader.waypoints_ned()
    for o in m.obstacle_set().obstacles:
        assert wp[0, 0] < o.center_xy[0] < wp[-1, 0]
        assert abs(o.center_xy[1]) < right.max()


def test_sections_and_converters():
    data = small()
    data["controller"] = {"alpha": 0.6, "eta3": 3.0, "rate": 10.0, "v_max": 0.8, "v_m": 0.7}
    data["safety"] = {"geofence": {"north": [-5, 10], "east": [-5, 10], "alt": [0, 4]},
                      "min_separation": 0.4}
    data["simulation"] = {"pos_noise": 0.02, "downwash": {"radius": 0.3},
                          "wind": {"mean": [1.0, 0.0, 0.0], "gust_sigma": 0.2}}
    data["solver"] = {"name": "ivya", "population": 10, "iterations": 30, "p_chaos": 0.1,
                      "mode": "joint"}
    m = parse_mission(data)
    gp, ap = m.game_params(), m.avoidance_params()
    cp, pp = m.controller_params(), m.physics_params()
    assert (gp.eta3, gp.v_max) == (3.0, 0.8)
    assert ap.v_m == 0.7 and ap.d_safe == m.controller.d_safe
    assert cp.alpha == 0.6 and cp.dt == pytest.approx(0.1) and cp.min_separation == 0.4
    assert cp.geofence == ((-5, -5, -4), (10, 10, 0))
    assert pp.pos_noise == 0.02 and pp.downwash_radius == 0.3 and pp.wind_mean == (1.0, 0.0, 0.0)
    assert pp.gust_sigma == 0.2
    assert m.solver_name == "ivya"
    assert m.solver_options() == {"population": 10, "iterations": 30, "mode": "joint",
                                  "p_chaos": 0.1}
    # Another method keeps the budget but not the mission solver's own options.
    assert m.solver_options("ga") == {"population": 10, "iterations": 30}
    oset = m.obstacle_set()
    assert isinstance(oset, ObstacleSet) and isinstance(oset.obstacles[0], Cylinder)


def test_defaults_are_the_modules_defaults():
    """A mission that sets no gains flies the documented defaults of the numerics."""
    from commander.avoidance import AvoidanceParams
    from commander.controller import ControllerParams
    from commander.game import GameParams

    m = parse_mission(small())
    assert m.game_params() == GameParams()
    assert m.avoidance_params() == AvoidanceParams()
    cp = m.controller_params()
    assert cp == ControllerParams(min_separation=cp.min_separation, geofence=None)
    assert cp.min_separation == m.safety.min_separation


def test_point_forms_and_obstacle_shapes():
    data = small()
    data["leader"]["waypoints"] = [
        {"north": 0.0, "east": 0.0},  # flown at leader.altitude
        {"north": 5.0, "east": 0.0, "alt": 2.0},
        [5.0, 5.0, -2.5],  # NED
    ]
    data["leader"]["altitude"] = 1.2
    data["obstacles"] = [
        {"type": "sphere", "center": {"north": 3.0, "east": 3.0, "alt": 1.0}, "radius": 0.4},
        {"type": "pillar", "center": [2.0, 4.0], "radius": 0.2, "height": 2.5, "base": 0.5},
        {"type": "shelf", "center": [8.0, 0.0], "size": [2.0, 1.0, 1.5]},
        {"type": "box", "lo": [7.0, 3.0, -2.0], "hi": [8.0, 4.0, 0.0]},
    ]
    m = parse_mission(data)
    np.testing.assert_allclose(m.leader.waypoints_ned(), [[0, 0, -1.2], [5, 0, -2], [5, 5, -2.5]])
    sph, cyl, shelf, box = m.obstacle_set().obstacles
    assert sph == Sphere(center=(3.0, 3.0, -1.0), radius=0.4)
    assert cyl == Cylinder(center_xy=(2.0, 4.0), radius=0.2, z_min=-2.5, z_max=-0.5)
    assert shelf == Box(lo=(7.0, -0.5, -1.5), hi=(9.0, 0.5, 0.0))
    assert box == Box(lo=(7.0, 3.0, -2.0), hi=(8.0, 4.0, 0.0))
    assert parse_mission(m.to_dict()) == m


def test_formation_schedule_from_triggers():
    data = small()
    data["leader"]["start_delay"] = 2.0
    data["formations"].append({"shape": "v", "spacing": 1.0, "at": {"time": 30.0}})
    m = parse_mission(data)
    stages = m.formation_schedule().stages
    assert [s.start_time for s in stages] == pytest.approx([0.0, 12.0, 30.0])
    assert [s.spec.shape for s in stages] == ["grid", "line", "v"]
    assert m.arrival_time == pytest.approx(22.0)


def test_initial_layouts():
    m = parse_mission(small())
    p = m.initial_positions()
    assert p.shape == (4, 3)
    np.testing.assert_allclose(p[:, 2], 0.0)  # on the ground
    np.testing.assert_allclose(np.sort(np.unique(np.round(p[:, 1], 9))), [-0.5, 0.5])
    data = small()
    data["vehicles"]["layout"] = {"type": "explicit",
                                  "positions": [[0, 0], [0, 1], [1, 0], [1, 1, -0.2]]}
    np.testing.assert_allclose(parse_mission(data).initial_positions()[3], [1, 1, -0.2])


# -- bad input: every class names its field path and the value --------------------------


def test_unknown_key():
    data = small()
    data["vehicles"]["radus"] = 0.2
    data["leader"]["sped"] = 1.0
    data["extra"] = 1
    probs = problems_of(data)
    assert "vehicles.radus: unknown field (got 0.2)" in probs
    assert "leader.sped: unknown field (got 1.0)" in probs
    assert "extra: unknown field (got 1)" in probs


def test_wrong_types():
    data = small()
    data["leader"]["speed"] = "fast"
    data["vehicles"]["count"] = 2.5
    data["solver"] = {"warm_start": "yes"}
    probs = problems_of(data)
    assert "leader.speed: must be a number (got 'fast')" in probs
    assert "vehicles.count: must be an integer (got 2.5)" in probs
    assert "solver.warm_start: must be true or false (got 'yes')" in probs


def test_negative_spacing():
    data = small()
    data["formations"][1]["spacing"] = -1.0
    assert problems_of(data) == ["formations[1].spacing: must be > 0 (got -1.0)"]


def test_obstacle_overlapping_the_start():
    data = small()
    # Vehicle 0 stands at (0.5, -0.5): a pillar there, and a sphere on the first slots.
    data["obstacles"].append({"type": "pillar", "center": [0.5, -0.5], "radius": 0.2,
                              "height": 3.0})
    probs = problems_of(data)
    assert any(p.startswith("obstacles[1]: overlaps the hover position of vehicle 1 at")
               and "got clearance -0.2 m" in p for p in probs)


def test_formation_with_more_slots_than_vehicles():
    data = small()
    data["formations"][0] = {"shape": "grid", "rows": 3, "columns": 2, "spacing": 1.0}
    data["formations"].append({"shape": "custom", "at": {"time": 20.0},
                               "offsets": [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]]})
    probs = problems_of(data)
    assert "formations[0]: the grid has more slots than vehicles (got 6 slots for 4 vehicles)" \
        in probs
    assert "formations[2]: the custom has more slots than vehicles (got 5 slots for 4 vehicles)" \
        in probs


def test_unknown_solver_and_shapes():
    data = small()
    data["solver"] = {"name": "simplex"}
    data["formations"][1]["shape"] = "blob"
    data["obstacles"][0]["type"] = "cone"
    probs = problems_of(data)
    assert any(p.startswith("solver.name: unknown solver") and p.endswith("(got 'simplex')")
               for p in probs)
    assert any(p.startswith("formations[1].shape: unknown formation shape")
               and p.endswith("(got 'blob')") for p in probs)
    assert any(p.startswith("obstacles[0].type: unknown obstacle type")
               and p.endswith("(got 'cone')") for p in probs)
    from commander.solvers import available

    assert "simplex" not in available()


def test_several_problems_reported_together():
    data = small()
    data["vehicles"]["radus"] = 0.1
    data["formations"][1]["spacing"] = 0.0
    data["formations"].append({"shape": "grid", "rows": 3, "columns": 3, "at": {"time": 50.0}})
    data["leader"]["speed"] = "fast"
    data["solver"] = {"name": "nope", "iterations": 0}
    data["simulation"] = {"packet_loss": 1.5}
    probs = problems_of(data)
    expected = [
        "vehicles.radus: unknown field (got 0.1)",
        "formations[1].spacing: must be > 0 (got 0.0)",
        "leader.speed: must be a number (got 'fast')",
        "solver.iterations: must be >= 1 (got 0)",
        "simulation.packet_loss: must be < 1 (got 1.5)",
    ]
    for e in expected:
        assert e in probs
    # The cross-field check of the formations still ran although other sections failed.
    data["vehicles"].pop("radus")
    probs = problems_of(data)
    assert any(p.startswith("formations[2]: the grid has more slots") for p in probs)
    assert any(p.startswith("solver.name:") for p in probs)


def test_cross_field_checks():
    data = small()
    data["formations"][1]["at"] = {"waypoint": 7}
    data["formations"].append({"shape": "line", "at": {"time": 1.0}})
    data["safety"] = {"min_vehicles": 9, "min_separation": 0.2,
                      "geofence": {"north": [-1, 3], "east": [-3, 8], "alt": [0, 3]}}
    data["simulation"] = {"dropouts": [{"vehicle": 4, "time": 3.0}]}
    probs = problems_of(data)
    assert "formations[1].at.waypoint: index beyond the 3 waypoints (got 7)" in probs
    assert any(p.startswith("formations[2].at: starts before formations[1]") for p in probs)
    assert "safety.min_vehicles: more than the 4 vehicles (got 9)" in probs
    assert any(p.startswith("safety.min_separation: must be >= 2 * vehicles.radius") for p in probs)
    assert any(p.startswith("leader.waypoints[1]: outside the geofence") for p in probs)
    assert "simulation.dropouts[0].vehicle: no such vehicle among 4 (got 4)" in probs


def test_first_formation_applies_from_start_and_slots_not_overlapping():
    data = small()
    data["formations"][0]["at"] = {"time": 3.0}
    data["formations"][1]["spacing"] = 0.2  # two radii are 0.3 m
    probs = problems_of(data)
    assert any(p.startswith("formations[0].at: the first formation applies from the start")
               for p in probs)
    assert any(p.startswith("formations[1]: slots closer than 2 * radius") for p in probs)


def test_yaml_syntax_error_names_the_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nvehicles:\n  count: 3\n  layout: [1, 2\nleader: {}\n")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    (problem,) = info.value.problems
    assert "YAML syntax error" in problem and "line 5" in problem


def test_not_a_mapping_and_missing_sections(tmp_path):
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(MissionError, match="must be a mapping"):
        load_mission(path)
    probs = problems_of({"name": "x"})
    assert set(probs) >= {"vehicles: required field missing", "leader: required field missing",
                          "formations: required field missing"}


def test_with_overrides_validates_again():
    m = parse_mission(small())
    m2 = m.with_overrides(iterations=7, time_limit=5.0, solver="ga",
                          controller={"alpha": 0.5})
    assert (m2.solver.iterations, m2.simulation.time_limit, m2.solver.name) == (7, 5.0, "ga")
    assert m2.controller.alpha == 0.5 and m.controller.alpha != 0.5
    with pytest.raises(MissionError, match=r"solver\.iterations: must be >= 1"):
        m.with_overrides(iterations=0)
    with pytest.raises(TypeError, match="no section"):
        m.with_overrides(no_such_field=1)
    before = copy.deepcopy(m.to_dict())
    m.with_overrides(delay=0.0)
    assert m.to_dict() == before  # the original is untouched
