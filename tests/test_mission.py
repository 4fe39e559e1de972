"""Mission loading and validation: typed sections, converters, and errors with field paths."""

from __future__ import annotations

import copy
import dataclasses
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import BaseModel

from commander.arrival import ArrivalRule
from commander.avoidance import AvoidanceParams
from commander.controller import ControllerParams
from commander.failsafe import DroppedObstacleParams, SafetySettings
from commander.game import GameParams
from commander.metrics import RunRecord
from commander.mission import (
    DERIVED,
    Controller,
    Mission,
    MissionDeprecationWarning,
    MissionError,
    Simulation,
    load_mission,
    parse_mission,
)
from commander.obstacles import Box, Cylinder, ObstacleSet, Sphere
from commander.params import fields_of, info, owned_fields
from sitl.faults import parse_faults
from sitl.physics import PhysicsParams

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
    data["game"] = {"eta3": 3.0}
    data["avoidance"] = {"v_m": 0.7, "feedforward": False}
    data["controller"] = {"alpha": 0.6, "rate": 10.0, "v_max": 0.8}
    data["safety"] = {"geofence": {"north": [-5, 10], "east": [-5, 10], "alt": [0, 4]},
                      "min_separation": 0.4, "stale_timeout": 2.0, "min_vehicles": 3,
                      "low_battery": {"threshold": 0.3, "action": "rtl"},
                      "dropped_uncertainty_max": 0.5}
    data["simulation"] = {"pos_noise": 0.02, "downwash": {"radius": 0.3},
                          "wind": {"mean": [1.0, 0.0, 0.0], "gust_sigma": 0.2},
                          "arrival_tolerance": 0.25, "physics_rate": 100.0}
    data["solver"] = {"name": "ivya", "population": 10, "iterations": 30, "p_chaos": 0.1,
                      "mode": "joint"}
    m = parse_mission(data)
    gp, ap = m.game_params(), m.avoidance_params()
    cp, pp = m.controller_params(), m.physics_params()
    assert (gp.eta3, gp.v_max) == (3.0, 0.8)
    assert ap.v_m == 0.7 and ap.d_safe == m.avoidance.d_safe and ap.feedforward is False
    assert cp.alpha == 0.6 and cp.dt == pytest.approx(0.1) and cp.min_separation == 0.4
    assert cp.geofence == ((-5, -5, -4), (10, 10, 0))
    assert pp.pos_noise == 0.02 and pp.downwash_radius == 0.3 and pp.wind_mean == (1.0, 0.0, 0.0)
    assert pp.gust_sigma == 0.2 and pp.max_substep == pytest.approx(0.01)
    ss = m.safety_settings()
    assert (ss.stale_timeout, ss.min_vehicles, ss.geofence) == (2.0, 3, cp.geofence)
    assert (ss.low_battery_threshold, ss.low_battery_action) == (0.3, "rtl")
    assert m.dropped_obstacle_params().max_radius == 0.5
    assert m.arrival_rule().tolerance == 0.25
    assert m.solver_name == "ivya"
    assert m.solver_options() == {"population": 10, "iterations": 30, "mode": "joint",
                                  "p_chaos": 0.1}
    # Another method keeps the budget but not the mission solver's own options.
    assert m.solver_options("ga") == {"population": 10, "iterations": 30}
    oset = m.obstacle_set()
    assert isinstance(oset, ObstacleSet) and isinstance(oset.obstacles[0], Cylinder)
    # The avoidance field saturates at the controller's speed unless told otherwise.
    data["avoidance"] = {}
    assert parse_mission(data).avoidance_params().v_m == 0.8


def test_defaults_are_the_modules_defaults():
    """A mission that sets no gains flies the documented defaults of the numerics."""
    m = parse_mission(small())
    assert m.game_params() == GameParams()
    assert m.avoidance_params() == AvoidanceParams()
    cp = m.controller_params()
    assert cp == ControllerParams(min_separation=cp.min_separation, geofence=None)
    assert cp.min_separation == m.safety.min_separation
    assert m.arrival_rule() == ArrivalRule()
    assert m.safety_settings() == SafetySettings()
    assert m.dropped_obstacle_params() == DroppedObstacleParams()
    pp = m.physics_params()
    assert pp == replace(PhysicsParams(), max_substep=pp.max_substep)
    assert pp.max_substep == pytest.approx(PhysicsParams().max_substep, rel=1e-8)


def _sections(model: type, path: str = ""):
    """(path, section model) of every parameter section of the mission, nested ones too."""
    for name, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            yield f"{path}{name}", ann
            yield from _sections(ann, f"{path}{name}.")


def test_no_default_is_written_twice():
    """Every section field that is a module's parameter has that parameter's default, type
    bounds and description; a field the mission declares itself is not a module's parameter
    under the same name (that would be a second copy), unless DERIVED states the rule."""
    owners = set()
    checked = 0
    for path, model in _sections(Mission):
        owned = owned_fields(model)
        for name, (owner, pname) in owned.items():
            owners.add(owner)
            field = model.model_fields[name]
            pdefault = next(f.default for f in dataclasses.fields(owner) if f.name == pname)
            key = f"{owner.__name__}.{pname}"
            if key in DERIVED:
                assert field.default is None, f"{path}.{name}: a derived default is null"
            else:
                expected = list(pdefault) if isinstance(pdefault, tuple) else pdefault
                assert field.default == expected, f"{path}.{name} differs from {key}"
            assert field.description == info(owner, pname).description
            checked += 1
    assert checked >= 40
    assert {GameParams, AvoidanceParams, ControllerParams, ArrivalRule, SafetySettings,
            DroppedObstacleParams, PhysicsParams, RunRecord} <= owners
    param_names = {f"{o.__name__}.{f.name}": f.name for o in owners for f in dataclasses.fields(o)
                   if f.name in fields_of(o)}  # declared with param(): a parameter
    for path, model in _sections(Mission):
        own = set(model.model_fields) - set(owned_fields(model))
        for key, pname in param_names.items():
            if pname in own:
                assert key in DERIVED, f"{path}.{pname} is a second copy of {key}"
    # The derived defaults are computed from the parameter, not written again.
    assert Controller().rate == 1.0 / ControllerParams().dt
    assert Simulation().physics_rate == 1.0 / PhysicsParams().max_substep
    # Bounds come along: the game's distance and a controller range, as the modules check them.
    assert "game.d_sep: must be > 0 (got 0.0)" in problems_of({**small(), "game": {"d_sep": 0.0}})
    with pytest.raises(ValueError, match="d_sep"):
        GameParams(d_sep=0.0)


def test_each_section_checks_its_modules_rules():
    data = small()
    data["game"] = {"eta1": 0.0, "eta2": 0.0}
    data["avoidance"] = {"mu": 0.2, "d2": 0.1, "pull_ramp": -1.0}
    data["controller"] = {"horizon": -1.0, "smoothing": 0.0}
    data["safety"] = {"link_loss": "panic", "min_separation": 0.0}
    probs = problems_of(data)
    assert "avoidance.pull_ramp: must be >= 0 (got -1.0)" in probs
    assert "controller.horizon: must be > 0 (got -1.0)" in probs
    assert "controller.smoothing: must be > 0 (got 0.0)" in probs
    assert "safety.link_loss: must be one of 'hold' or 'land' (got 'panic')" in probs
    # A mission keeps the separation filter on, though the controller accepts 0 (off).
    assert "safety.min_separation: must be > 0 (got 0.0)" in probs
    data["avoidance"].pop("pull_ramp")
    probs = problems_of(data)
    assert any(p.startswith("game: eta1 + eta2 must be > 0") for p in probs)
    assert any(p.startswith("avoidance: d2 must be above mu (got d2=0.1, mu=0.2)") for p in probs)


def test_old_controller_keys_are_read_with_a_warning():
    data = small()
    data["controller"] = {"rate": 10.0, "eta2": 30.0, "k_a": 0.8, "feedforward": False}
    with pytest.warns(MissionDeprecationWarning) as caught:
        m = parse_mission(data, source="old.yaml")
    (w,) = caught
    text = str(w.message)
    assert text.startswith("old.yaml: ")
    for moved in ("controller.eta2 -> game.eta2", "controller.k_a -> avoidance.k_a",
                  "controller.feedforward -> avoidance.feedforward"):
        assert moved in text
    assert (m.game.eta2, m.avoidance.k_a, m.avoidance.feedforward) == (30.0, 0.8, False)
    assert m.controller.rate == 10.0 and "eta2" not in m.to_dict()["controller"]
    assert m.dt == m.controller_params().dt == 0.1  # the control period, from the rate
    assert m == parse_mission(m.to_dict())  # written back in the new sections
    # A bad old key is reported at its new place.
    data["controller"]["eta2"] = -1.0
    with pytest.warns(MissionDeprecationWarning):
        assert "game.eta2: must be >= 0 (got -1.0)" in problems_of(data)
    # The new spelling alone says nothing.
    data = small()
    data["game"] = {"eta2": 30.0}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse_mission(data).game.eta2 == 30.0


def test_old_and_new_spelling_of_one_key_is_rejected():
    data = small()
    data["controller"] = {"eta2": 30.0, "d_safe": 1.2}
    data["game"] = {"eta2": 31.0}
    data["avoidance"] = {"d_safe": 1.2}
    with pytest.warns(MissionDeprecationWarning):
        probs = problems_of(data)
    assert ("controller.eta2 and game.eta2: the same parameter given twice, keep game.eta2 "
            "(got 30.0 and 31.0)") in probs
    assert any(p.startswith("controller.d_safe and avoidance.d_safe:") for p in probs)
    assert len(probs) == 2


def test_to_dict_keeps_a_null_that_replaces_a_default():
    data = small()
    data["controller"] = {"horizon": None}
    m = parse_mission(data)
    assert m.controller.horizon is None and m.controller_params().lookahead == pytest.approx(0.05)
    assert m.to_dict()["controller"]["horizon"] is None
    assert parse_mission(m.to_dict()) == m
    assert parse_mission(yaml.safe_load(m.to_yaml())) == m
    assert "time_limit" not in m.to_dict()["simulation"]  # None by default: left out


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
                          controller={"alpha": 0.5}, eta4=40.0, avoidance={"k_r": 0.3})
    assert (m2.solver.iterations, m2.simulation.time_limit, m2.solver.name) == (7, 5.0, "ga")
    assert m2.controller.alpha == 0.5 and m.controller.alpha != 0.5
    assert (m2.game.eta4, m2.avoidance.k_r) == (40.0, 0.3)
    with pytest.raises(MissionError, match=r"solver\.iterations: must be >= 1"):
        m.with_overrides(iterations=0)
    with pytest.raises(TypeError, match="no section"):
        m.with_overrides(no_such_field=1)
    before = copy.deepcopy(m.to_dict())
    m.with_overrides(delay=0.0)
    assert m.to_dict() == before  # the original is untouched


def test_with_overrides_moves_old_controller_keys():
    m = parse_mission(small())
    with pytest.warns(MissionDeprecationWarning, match=r"controller\.eta2 -> game\.eta2"):
        m2 = m.with_overrides(controller={"eta2": 20.0, "rate": 10.0})
    assert (m2.game.eta2, m2.controller.rate) == (20.0, 10.0)


@pytest.mark.parametrize("lag, expected", [
    ([0.3, 0.1], "simulation.station_lag: [min, max] with min <= max (got [0.3, 0.1])"),
    (-0.1, "simulation.station_lag"),
    ([0.1], "simulation.station_lag"),
])
def test_station_lag_is_a_time_or_a_range(lag, expected):
    data = small()
    data["simulation"] = {"station_lag": lag}
    assert any(p.startswith(expected) for p in problems_of(data)), problems_of(data)


def test_station_lag_range():
    data = small()
    for lag, rng in ((0.05, (0.05, 0.05)), ([0.0, 0.2], (0.0, 0.2))):
        data["simulation"] = {"station_lag": lag}
        assert parse_mission(data).simulation.station_lag_range == rng


def test_simulation_faults_reach_the_bundled_emulator_with_the_flags():
    from commander.dialect import DEFAULT_HOME
    from commander.swarm.emulator import emulator_config

    data = small()
    data["simulation"] = {"faults": [{"vehicles": [1], "fail_at": 12.0},
                                     {"vehicles": "all", "loss": 0.05}]}
    m = parse_mission(data)
    own = m.emulator_faults()
    assert own is not None and own[1].fail_at == 12.0 and own[0].fail_at is None
    assert all(f.loss == 0.05 for f in own)
    flags = parse_faults([{"vehicles": [2], "cut": [3.0, 4.0]},
                          {"vehicles": "all", "loss": 0.1}], m.n, path="flags")
    cfg = emulator_config(m, 15000, DEFAULT_HOME, speed=1.0, position_rate=20.0,
                          takeoff_alt=1.5, faults=flags, seed=0)
    assert cfg.faults is not None
    assert cfg.faults[1].fail_at == 12.0 and cfg.faults[2].cuts == [(3.0, 4.0)]
    assert all(f.loss == 0.1 for f in cfg.faults)  # the larger share of the two
    cfg = emulator_config(m, 15000, DEFAULT_HOME, speed=1.0, position_rate=20.0,
                          takeoff_alt=1.5, faults=None, seed=0)
    assert cfg.faults is not None and cfg.faults[1].fail_at == 12.0
    assert parse_mission(small()).emulator_faults() is None


@pytest.mark.parametrize("faults, field", [
    ([{"vehicles": [9], "fail_at": 3.0}], "simulation.faults[0].vehicles"),
    ([{"vehicles": "all", "loss": 1.5}], "simulation.faults[0].loss"),
    ([{"vehicles": "all", "melt": 1.0}], "simulation.faults[0].melt"),
])
def test_bad_simulation_faults_name_the_field(faults, field):
    data = small()
    data["simulation"] = {"faults": faults}
    found = problems_of(data)
    assert any(field in p for p in found), found
