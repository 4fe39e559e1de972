"""swarm placement for a fleet on several MAVLink networks: instance i is (network, sysid)
of the split ``sitl`` and ``swarm run`` make, and the text says how to boot each one."""

from __future__ import annotations

import json
import re

import pytest

from commander.link import urls
from commander.link.ids import split_vehicle_id
from commander.mission import load_mission, parse_mission
from commander.placement import RCS_LINE, connect_urls, placements, render
from sitl.fleet import FleetConfig


def grid_mission(n: int, rows: int):
    cols = -(-n // rows)
    return parse_mission({
        "name": f"placement_{n}",
        "vehicles": {"count": n, "radius": 0.15,
                     "layout": {"type": "grid", "rows": rows, "columns": cols, "spacing": 2.0}},
        "formations": [{"shape": "grid", "rows": rows, "columns": cols, "spacing": 2.0}],
        "leader": {"waypoints": [[0.0, 0.0], [1.0, 0.0]], "speed": 0.5, "altitude": 1.5},
        "solver": {"name": "apf"},
    }, source="test")


@pytest.mark.parametrize(("n", "networks"), [(300, None), (301, 7), (1000, None), (6, 2)])
def test_instances_are_numbered_as_the_emulator_and_the_commander_number_them(n, networks):
    m = grid_mission(n, {301: 7, 1000: 10}.get(n, 2 if n < 300 else 10))
    rows = placements(m, networks)
    assert [r["instance"] for r in rows] == list(range(n))
    expect = FleetConfig(count=n, networks=networks).layout()
    assert [(r["network"], r["sysid"]) for r in rows] == expect
    assert [split_vehicle_id(r["vehicle"]) for r in rows] == expect
    assert all(1 <= r["sysid"] <= 254 for r in rows)
    # Sizes differ by at most one, in order; each network numbers its vehicles from 1.
    sizes = [sum(1 for r in rows if r["network"] == k) for k in range(rows[-1]["network"] + 1)]
    assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)
    assert [r["sysid"] for r in rows if r["network"] == 1][:2] == [1, 2]


def test_one_network_is_numbered_as_before():
    m = load_mission("missions/demo_5.yaml")
    rows = placements(m)
    assert [(r["network"], r["sysid"], r["name"]) for r in rows] == [
        (0, i + 1, str(i + 1)) for i in range(m.n)]
    text = render(m, "sih")
    assert "PX4_MAV_SYS_ID" not in text and "--connect" not in text


def test_the_text_boots_each_instance_with_its_system_id_and_connects_per_network():
    m = grid_mission(300, 10)
    text = render(m, "sih")
    assert RCS_LINE in text and "on 2 MAVLink networks" in text
    groups = re.findall(r"--connect (\S+)", text)
    assert groups == ["udpin://0.0.0.0:14540+150", "udpin://0.0.0.0:14690+150"]
    assert [len(urls.parse(g)) for g in groups] == [150, 150]
    # Instance 150 is the first of network 1: system id 1, port 14540 + 150.
    assert "# instance 150 (network 1, sysid 1, vehicle 1:1)" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("PX4_MAV_SYS_ID=")]
    assert len(lines) == 300
    assert [int(ln.split()[0].split("=")[1]) for ln in lines] == \
        [r["sysid"] for r in placements(m)]
    gz = render(m, "gazebo")
    assert "PX4_MAV_SYS_ID=150 PX4_HOME_LAT=" in gz
    assert "(network 1, sysid 150, vehicle 1:150)" in gz
    rows = json.loads(render(m, "json"))
    assert rows[150]["network"] == 1 and rows[150]["sysid"] == 1 and rows[150]["name"] == "1:1"
    assert render(m, "sitl", networks=3).startswith(
        "# placement_300: start positions [north, east, down] m for swarm sitl -n 300 "
        "--networks 3")
    assert connect_urls(300, 3) == ["udpin://0.0.0.0:14540+100", "udpin://0.0.0.0:14640+100",
                                    "udpin://0.0.0.0:14740+100"]


@pytest.mark.parametrize(("networks", "words"), [
    (1, ["networks:", "at most 254", "at least 2 networks"]),
    (0, ["networks:", "cannot make 0 networks"]),
    (301, ["networks:", "cannot make 301 networks"]),
    ("2", ["networks:", "'2'"]),
    (True, ["networks:", "True"]),
])
def test_a_split_that_cannot_be_flown_is_refused_naming_networks(networks, words):
    m = grid_mission(300, 10)
    with pytest.raises(ValueError) as e:
        placements(m, networks)
    assert all(w in str(e.value) for w in words), str(e.value)


def test_an_unknown_format_is_refused_naming_it():
    with pytest.raises(ValueError, match="format: 'qgc' is not one of sih, gazebo, json, sitl"):
        render(load_mission("missions/demo_5.yaml"), "qgc")


# The port lines of PX4 v1.15.4's etc/init.d-posix/px4-rc.mavlink (SIH: the display link).
STOCK_RC_MAVLINK = """\
udp_offboard_port_local=$((14580+px4_instance))
udp_offboard_port_remote=$((14540+px4_instance))
[ "$px4_instance" -gt 9 ] && udp_offboard_port_remote=14549 # (comment cut here)
udp_onboard_payload_port_local=$((14280+px4_instance))
udp_onboard_payload_port_remote=$((14030+px4_instance))
udp_onboard_gimbal_port_local=$((13030+px4_instance))
udp_onboard_gimbal_port_remote=$((13280+px4_instance))
udp_gcs_port_local=$((18570+px4_instance))
mavlink start -x -u $udp_gcs_port_local -r 4000000 -f
mavlink start -x -u $udp_offboard_port_local -r 4000000 -f -m onboard \
-o $udp_offboard_port_remote
mavlink start -x -u $udp_onboard_payload_port_local -r 4000 -f -m onboard \
-o $udp_onboard_payload_port_remote
mavlink start -x -u $udp_onboard_gimbal_port_local -r 400000 -m gimbal \
-o $udp_onboard_gimbal_port_remote
"""


def apply_edits(text: str, edits: list[str]) -> str:
    """Carry out placement's printed edits ("delete the line 'X'", "replace 'X' with 'Y'",
    "delete the camera link's 'mavlink start -x -u $V ...' line") on ``text``."""
    lines = text.splitlines()
    for e in edits:
        if m := re.match(r"replace '([^']*)' with '([^']*)'", e):
            assert sum(ln == m[1] for ln in lines) == 1, e
            lines = [m[2] if ln == m[1] else ln for ln in lines]
        elif m := re.match(r"delete the (?:camera link's )?(?:line )?'([^']*?)(?: \.\.\.)?'", e):
            hit = [ln for ln in lines if ln.startswith(m[1])]
            assert len(hit) == 1, e
            lines.remove(hit[0])
        else:
            raise AssertionError(f"edit not understood: {e}")
    return "\n".join(lines)


def bound_ports(text: str, instance: int) -> tuple[set[int], int]:
    """The UDP ports instance ``instance`` binds, and where it sends its offboard link,
    by evaluating the file's assignments and `mavlink start` lines."""
    env: dict[str, int] = {}
    binds: set[int] = set()
    for ln in text.splitlines():
        if m := re.fullmatch(r"(\w+)=\$\(\((\d+)\+px4_instance\)\)", ln):
            env[m[1]] = int(m[2]) + instance
        elif m := re.match(r'\[ "\$px4_instance" -gt (\d+) \] && (\w+)=(\d+)', ln):
            if instance > int(m[1]):
                env[m[2]] = int(m[3])
        elif m := re.match(r"mavlink start -x -u \$(\w+)", ln):
            binds.add(env[m[1]])
    return binds, env["udp_offboard_port_remote"]


@pytest.mark.parametrize(("n", "rows"), [(255, 5), (300, 10), (600, 10)])
def test_the_printed_mavlink_edits_give_every_instance_its_own_port_outside_the_stations(n, rows):
    from commander.placement import PX4_OFFBOARD_PORT, mavlink_edits

    station = set(range(PX4_OFFBOARD_PORT, PX4_OFFBOARD_PORT + n))
    # Stock PX4 merges instances from 10 on at 14549 and binds inside the station's range.
    stock = [bound_ports(STOCK_RC_MAVLINK, i) for i in range(n)]
    assert {r for _, r in stock[10:]} == {14549}
    assert any(b & station for b, _ in stock)
    edited = apply_edits(STOCK_RC_MAVLINK, mavlink_edits(n))
    ports = [bound_ports(edited, i) for i in range(n)]
    assert [r for _, r in ports] == [PX4_OFFBOARD_PORT + i for i in range(n)]
    every = [p for b, _ in ports for p in b]
    assert not set(every) & station
    assert len(every) == len(set(every))  # no two instances (or links) share a port
    text = render(grid_mission(n, rows), "sih")
    for e in mavlink_edits(n):
        assert f"#   {e}" in text
