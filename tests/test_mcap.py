"""The run directory as MCAP: channels, schemas, counts and values read back with mcap."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from commander import cli
from commander.mcap_export import SCHEMAS, arrow_orientations, write_mcap, write_run_mcap
from commander.replay import load_record

FLIGHT = Path(__file__).parent / "data" / "replay_flight"


@pytest.fixture
def flight(tmp_path: Path) -> Path:
    return Path(shutil.copytree(FLIGHT, tmp_path / "flight"))


def _read(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, sch.name, json.loads(msg.data), msg.log_time)
                    for sch, ch, msg in reader.iter_messages(log_time_order=True)]
    return summary, messages


def test_run_directory_as_mcap(flight: Path):
    path = write_run_mcap(flight)
    assert path == flight / "flight.mcap"
    record = load_record(flight)
    t_n = len(record.t)
    summary, messages = _read(path)

    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == set(SCHEMAS)
    assert all(s.encoding == "jsonschema" for s in schemas.values())
    assert json.loads(schemas["foxglove.SceneUpdate"].data)["title"] == "foxglove.SceneUpdate"
    channels = {c.topic: c for c in summary.channels.values()}
    expected = {"/tf": "foxglove.FrameTransform", "/obstacles": "foxglove.SceneUpdate",
                "/vehicles": "foxglove.SceneUpdate", "/slots": "foxglove.SceneUpdate",
                "/setpoints": "foxglove.SceneUpdate", "/poses": "foxglove.PosesInFrame",
                "/fleet": "ivyswarm.FleetTick"}
    assert {t: summary.schemas[c.schema_id].name for t, c in channels.items()} == expected
    assert all(c.message_encoding == "json" for c in channels.values())
    counts = {c.topic: summary.statistics.channel_message_counts[c.id]
              for c in channels.values()}
    assert counts["/tf"] == counts["/obstacles"] == 1
    for topic in ("/vehicles", "/slots", "/setpoints", "/poses", "/fleet"):
        assert counts[topic] == t_n, topic

    # A decoded value is the recorded one: vehicle 2's position and setpoint at tick 10.
    fleet = [m for topic, _, m, _ in messages if topic == "/fleet"]
    assert fleet[10]["t"] == record.t[10]
    v2 = fleet[10]["vehicles"][1]
    assert v2["sysid"] == 2 and v2["active"] is True
    p = v2["position"]
    assert [p["x"], p["y"], p["z"]] == record.pos[10, 1].tolist()
    sp = v2["setpoint"]
    assert [sp["x"], sp["y"], sp["z"]] == record.cmd[10, 1].tolist()
    assert v2["slot_error"] == pytest.approx(
        np.linalg.norm(record.pos[10, 1] - record.slots[10, 1]))
    poses = [m for topic, _, m, _ in messages if topic == "/poses"][10]
    assert poses["frame_id"] == "ned" and poses["poses"][1]["position"] == p

    # The scene: one sphere per vehicle in the NED frame, and the NED frame turned upright.
    scene = [m for topic, _, m, _ in messages if topic == "/vehicles"][10]
    assert [e["id"] for e in scene["entities"]] == ["vehicle/1", "vehicle/2", "vehicle/3"]
    assert scene["entities"][1]["frame_id"] == "ned"
    assert scene["entities"][1]["spheres"][0]["pose"]["position"] == p
    assert scene["entities"][1]["spheres"][0]["size"]["x"] == 2 * record.mission.vehicles.radius
    arrow = [m for topic, _, m, _ in messages if topic == "/setpoints"][10]["entities"][1]
    assert arrow["arrows"][0]["shaft_length"] == pytest.approx(np.linalg.norm(record.cmd[10, 1]))
    tf = next(m for topic, _, m, _ in messages if topic == "/tf")
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "ned")
    pillar = next(m for topic, _, m, _ in messages if topic == "/obstacles")
    assert len(pillar["entities"][0]["cylinders"]) == 1
    # Log times are the run's wall clock, one tick period apart.
    times = [lt for topic, _, _, lt in messages if topic == "/fleet"]
    assert times[0] > 1.7e18
    assert (times[1] - times[0]) / 1e9 == pytest.approx(record.t[1] - record.t[0], abs=1e-6)


def test_vehicle_out_of_formation_and_unknown_values(flight: Path, tmp_path: Path):
    """A vehicle out of the formation is drawn grey with no slot or arrow; a position not
    known is null in the JSON, never NaN, and the vehicle is not drawn."""
    record = load_record(flight)
    record.active[:, 2] = False
    record.pos[5, 0] = np.nan
    _, messages = _read(write_mcap(record, tmp_path / "x.mcap"))
    scene = [m for topic, _, m, _ in messages if topic == "/vehicles"]
    assert [e["id"] for e in scene[5]["entities"]] == ["vehicle/2", "vehicle/3"]
    assert scene[6]["entities"][2]["spheres"][0]["color"]["r"] == pytest.approx(0.6)
    slots = [m for topic, _, m, _ in messages if topic == "/slots"][6]
    assert [e["id"] for e in slots["entities"]] == ["slot/1", "slot/2"]
    fleet = [m for topic, _, m, _ in messages if topic == "/fleet"]
    assert fleet[5]["vehicles"][0]["position"] == {"x": None, "y": None, "z": None}
    assert fleet[6]["vehicles"][2]["active"] is False


def test_arrow_orientation_turns_x_onto_the_setpoint():
    d = np.array([[1.0, 0, 0], [0, 2.0, 0], [-1.0, 0, 0], [0, 0, -0.5], [0, 0, 0]])
    q = arrow_orientations(d)
    x, y, z, w = q.T
    # First column of the rotation matrix = where +x goes.
    col = np.stack([1 - 2 * (y**2 + z**2), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=1)
    unit = np.array([[1.0, 0, 0], [0, 1, 0], [-1, 0, 0], [0, 0, -1], [1, 0, 0]])
    assert np.allclose(col, unit)


def test_cli_mcap(flight: Path, capsys, tmp_path: Path):
    out = tmp_path / "x.mcap"
    assert cli.run(["mcap", str(flight), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.stat().st_size > 1000
    assert cli.run(["mcap", str(tmp_path / "nothing")]) == 2
