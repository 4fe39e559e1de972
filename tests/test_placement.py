"""swarm placement: where each PX4 SITL instance must stand for a mission."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from commander.dialect import GeoPoint, geo_to_ned
from commander.mission import load_mission
from commander.placement import placements, render

MISSION = "missions/demo_5.yaml"


def test_each_instance_stands_on_its_layout_position():
    m = load_mission(MISSION)
    rows = placements(m)
    assert [r["instance"] for r in rows] == list(range(m.n))
    assert [r["sysid"] for r in rows] == [i + 1 for i in range(m.n)]
    ref = rows[0]
    got = np.array([geo_to_ned(r["lat"], r["lon"], r["alt"], GeoPoint(ref["lat"], ref["lon"],
                                                                      ref["alt"]))
                    for r in rows])
    layout = m.initial_positions()
    np.testing.assert_allclose(got[:, :2], layout[:, :2] - layout[0, :2], atol=1e-3)


def test_sih_lines_are_integers_in_degrees_times_1e7():
    m = load_mission(MISSION)
    text = render(m, "sih")
    rows = placements(m)
    for r in rows:
        lat = round(r["lat"] * 1e7)
        assert f"PX4_HOME_LAT={lat} " in text and f"param set SIH_LOC_LAT0 {lat};" in text
    assert "PX4_HOME_LAT=47." not in text  # degrees would be truncated by PX4 v1.15's SIH
    gz = render(m, "gazebo")
    assert f"PX4_HOME_LAT={rows[0]['lat']:.7f}" in gz


def test_cli_prints_json_and_rejects_a_bad_mission(tmp_path):
    out = subprocess.run([sys.executable, "-m", "commander.cli", "placement", MISSION,
                          "--format", "json"], capture_output=True, text=True, check=True)
    assert len(json.loads(out.stdout)) == 5
    bad = tmp_path / "bad.yaml"
    bad.write_text("vehicles:\n  count: -1\n")
    res = subprocess.run([sys.executable, "-m", "commander.cli", "placement", str(bad)],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "vehicles.count" in res.stderr


def test_sitl_format_is_a_positions_file_swarm_sitl_reads():
    import yaml

    m = load_mission(MISSION)
    pos = yaml.safe_load(render(m, "sitl"))
    np.testing.assert_allclose(np.array(pos), m.initial_positions())
