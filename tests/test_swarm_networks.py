"""Fleets on several MAVLink networks: system ids repeat from one network to the next, and
the commander tells the vehicles apart by (network, system id) end to end over UDP."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import sys

import pytest
from conftest import free_udp_ports, grid_mission

from commander.dialect.codec import Codec
from commander.link import urls
from commander.link.errors import CommandTimeout
from commander.link.events import RouteChanged
from commander.link.ids import vehicle_ranges
from commander.link.protocol import Station, vehicle_id, vehicle_list, vehicle_name
from commander.link.transport import Transport, mav_factory
from commander.mission import parse_mission
from commander.swarm import RunOptions, SwarmRun
from commander.swarm.emulator import emulator_config
from sitl.fleet import Fleet


def grid(n: int, rows: int, seconds: float = 4.0, rate: float = 10.0) -> dict:
    return grid_mission(n, rows, f"networks_{n}", seconds, rate)


def test_network_groups_keep_a_flat_list_one_network():
    assert urls.network_groups(["udpin://:1+2", "udpin://:5"]) == [["udpin://:1+2",
                                                                   "udpin://:5"]]
    assert urls.network_groups([["udpin://:1+2"], ["udpin://:5", "udpin://:6"]]) == [
        ["udpin://:1+2"], ["udpin://:5", "udpin://:6"]]
    assert vehicle_id(0, 7) == 7 and vehicle_id(2, 7) == 2 * 256 + 7
    assert vehicle_name(7) == "7" and vehicle_name(vehicle_id(3, 250)) == "3:250"


def test_messages_name_a_vehicle_by_network_and_system_id():
    # On network 0 the texts read as they always did; on another one the system id alone
    # would be ambiguous (every network has a vehicle 1), and the vehicle id (257) is not
    # what an operator sees on the radio.
    assert vehicle_list([1, 2, 3]) == str([1, 2, 3]) and vehicle_list([]) == "[]"
    assert vehicle_list([vehicle_id(0, 4), vehicle_id(1, 1)]) == "[4, 1:1]"
    assert RouteChanged(vehicle_id(1, 1), "a", "b", 0.0).text.startswith("vehicle 1:1: ")
    assert RouteChanged(5, "a", "b", 0.0).text.startswith("vehicle 5: ")
    assert str(CommandTimeout(vehicle_id(2, 9), 400, "no answer")).startswith("vehicle 2:9: ")


def test_vehicle_ranges_join_runs_of_system_ids_on_one_network():
    assert vehicle_ranges([]) == "[]" and vehicle_ranges([5]) == "[5]"
    assert vehicle_ranges([2, 1]) == "[1, 2]"
    ids = [*range(1, 251), *(vehicle_id(1, s) for s in (*range(1, 250), 252))]
    assert vehicle_ranges(ids) == "[1..250, 1:1..1:249, 1:252]"


async def test_preflight_names_a_large_fleets_problems_once_per_kind():
    """A thousand vehicles without a position make one reason, their ids as ranges (the
    message listed every vehicle with its reason: some 30,000 characters)."""
    from types import SimpleNamespace

    from commander.swarm import phases

    station = Station(mav_factory())
    sysids = [vehicle_id(k // 250, 1 + k % 250) for k in range(1000)]
    station.expect(sysids)
    links = [station.link(s) for s in sysids]
    for lk in links[:600]:
        lk.telemetry.t_position = 99.0
        lk.telemetry.landed_state = 1  # on the ground
    for lk in links[600:]:
        lk.telemetry.landed_state = 1
    links[3].telemetry.landed_state = 2  # in the air
    links[4].telemetry.battery_remaining = 0.1
    mission = parse_mission(grid(6, 2), source="t")
    run = SimpleNamespace(phase="", now=lambda: 100.0, links=lambda: links, n=1000,
                          mission=mission)
    with pytest.raises(phases.PhaseFailed) as e:
        await phases.preflight(run)
    text = str(e.value)
    assert "no recent position from 400 of 1000 vehicle(s) [2:101..2:250, 3:1..3:250]" in text
    assert "not on the ground (landed state 2): vehicle(s) [4]" in text
    assert "vehicle 5: battery 10% at or below" in text
    assert len(text) < 400


def test_the_station_keys_vehicles_by_network_and_system_id():
    station = Station(mav_factory())
    view = station.expect([vehicle_id(0, 1), vehicle_id(1, 1)])
    tx, rx = Codec(1, 1), Codec(255, 190)

    def wire(msg):
        (out,) = rx.decode(tx.encode(msg))
        return out

    msg = wire(tx.mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
    a = station.receive(msg, 1.0, source=("a", 1), network=0)
    msg2 = wire(tx.mav.local_position_ned_encode(1000, 5.0, 6.0, -7.0, 0.0, 0.0, 0.0))
    b = station.receive(msg2, 1.0, source=("b", 2), network=1)
    assert a is not b and (a.sysid, b.sysid) == (1, 257)
    assert view.position[:, 0].tolist() == [1.0, 5.0]
    # What is sent goes to the system id of that network.
    b.set_velocity((0.1, 0.0, 0.0), 1.0)
    (sp,) = [m for m, vid in station.messages_to_send(1.0) if vid == 257]
    assert sp.target_system == 1
    # A third network nobody expects is counted, not believed.
    assert station.receive(msg, 1.0, source=("c", 3), network=2) is None
    assert station.unknown_systems == {vehicle_id(2, 1): 1}



def test_the_mission_loop_starts_without_a_full_collection():
    """Entering the mission loop freezes the heap without collecting it first: a full pass
    of the collector is a stop of the event loop as long as the heap is large (half a
    second with three million objects), just as the vehicles wait for setpoints."""
    import gc

    from commander.swarm.run import steady_heap

    passes: list[int] = []

    def seen(phase, info):
        if phase == "start":
            passes.append(info["generation"])

    gc.callbacks.append(seen)
    try:
        with steady_heap():
            frozen = gc.get_freeze_count()
    finally:
        gc.callbacks.remove(seen)
    assert 2 not in passes
    assert frozen > 0 and gc.get_freeze_count() == 0

async def test_the_transport_routes_by_network():
    station = Station(mav_factory())
    station.expect([vehicle_id(0, 1), vehicle_id(1, 1)])
    base = free_udp_ports(2)
    t = [0.0]
    tr = Transport(urls.parse(f"udpin://127.0.0.1:{base}+2"), station, clock=lambda: t[0],
                   networks=[0, 1])
    await tr.open()
    try:
        import socket

        socks = []
        for k in range(2):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            socks.append(s)
            tx = Codec(1, 1)
            s.sendto(tx.encode(tx.mav.heartbeat_encode(2, 12, 0, 0, 3)),
                     ("127.0.0.1", base + k))
        for _ in range(100):
            await asyncio.sleep(0.01)
            if len(tr.routes) == 2:
                break
        assert set(tr.routes) == {1, 257}
        assert tr.routes[1][1] == socks[0].getsockname()
        assert tr.routes[257][1] == socks[1].getsockname()
        station.link(257).set_velocity((0.2, 0.0, 0.0), 0.0)
        tr.flush()
        await asyncio.sleep(0.05)
        got = []
        for s in socks:
            try:
                while True:
                    got.append((s, s.recv(1000)))
            except BlockingIOError:
                pass
        rx = Codec(1, 1)
        sps = [(s, m) for s, data in got for m in rx.decode(data)
               if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        assert [s for s, _ in sps] == [socks[1]] and sps[0][1].target_system == 1
        for s in socks:
            s.close()
    finally:
        tr.close()


async def fly_on_networks(tmp_path, n: int, rows: int, networks: int | None, rate: float = 10.0):
    mission = parse_mission(grid(n, rows, rate=rate), source="test")
    base = free_udp_ports(n)
    cfg = emulator_config(mission, base, mission_home(), speed=1.0, position_rate=10.0,
                          takeoff_alt=1.5, faults=None, seed=3)
    cfg.networks = networks
    cfg.px4_quirks = False
    fleet = Fleet(cfg)
    await fleet.start()
    try:
        groups = [[u] for u in cfg.connect_urls()]
        run = SwarmRun(mission, RunOptions(connect=groups, display="quiet", out_dir=tmp_path,
                                           plots=False))
        result = await run.run()
    finally:
        await fleet.stop()
    return run, result, fleet


def mission_home():
    from commander.dialect import DEFAULT_HOME

    return DEFAULT_HOME


async def test_six_vehicles_on_two_networks_with_the_same_system_ids(tmp_path, monkeypatch):
    import gc

    from commander.swarm.run import SwarmRun

    frozen: list[int] = []
    fly = SwarmRun.fly_mission

    async def counted(self):
        frozen.append(gc.get_freeze_count())
        return await fly(self)

    monkeypatch.setattr(SwarmRun, "fly_mission", counted)
    from commander.tick import FormationControl

    ticks: list[tuple[str, int]] = []
    step = FormationControl.step

    def seen(self, t, positions, *a, **kw):
        ticks.append((runs[-1].phase if runs else "", len(positions)))
        return step(self, t, positions, *a, **kw)

    runs: list[SwarmRun] = []
    init = SwarmRun.__init__

    def kept(self, *a, **kw):
        init(self, *a, **kw)
        runs.append(self)

    monkeypatch.setattr(FormationControl, "step", seen)
    monkeypatch.setattr(SwarmRun, "__init__", kept)
    _, res, fleet = await fly_on_networks(tmp_path, 6, 2, networks=2)
    assert res.outcome == "completed", res.reason
    # The mission loop ran with the heap of connect and preflight frozen, given back after.
    assert frozen[0] > 1000 and gc.get_freeze_count() == 0
    # Before connecting, two ticks of the whole fleet loaded the kernels the mission's
    # first tick meets.
    assert ticks[:2] == [("setup", 6), ("setup", 6)]
    assert {p for p, _ in ticks[2:]} == {"mission"}
    assert [ap.sysid for ap in fleet.autopilots] == [1, 2, 3, 1, 2, 3]
    summary = json.loads((res.run_dir / "summary.json").read_text())
    names = [v["name"] for v in summary["vehicles"]]
    # Named as the run's messages name them (and swarm placement): network 0 by system id.
    assert names == ["1", "2", "3", "1:1", "1:2", "1:3"]
    assert [(v["network"], v["sysid"]) for v in summary["vehicles"]] == [
        (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3)]
    assert [v["vehicle"] for v in summary["vehicles"]] == [1, 2, 3, 257, 258, 259]
    assert [g["vehicles"] for g in summary["networks"]] == [3, 3]
    assert all(v["landed"] and not v["armed"] for v in summary["vehicles"])
    # Each vehicle flew its own setpoints: every emulated vehicle received a stream.
    assert all(v["setpoints"] > 20 for v in fleet.stats()["vehicles"])
    assert summary["link"]["unknown_systems"] == {}
    csv = (res.run_dir / "telemetry.csv").read_text().splitlines()
    ids = {int(line.split(",")[2]) for line in csv[1:]}
    assert ids == {1, 2, 3, 257, 258, 259}



async def test_a_vehicle_leaving_on_the_second_network_is_named_by_its_own_id(tmp_path,
                                                                              monkeypatch):
    """A pilot takes vehicle 1:2 (vehicle id 258, the fifth of six) mid-mission: every
    message and the summary name it 1:2, not by its place in the fleet (5, or 1:5 as its
    index + 1 would be read as a vehicle id)."""
    from commander.swarm.run import SwarmRun
    from sitl.autopilot import Mode

    fleets = []
    fly = SwarmRun.fly_mission

    async def taken_over(self):
        fleet = fleets[0]
        loop = asyncio.get_running_loop()
        loop.call_later(0.5, lambda: fleet.autopilots[4].pilot_takeover(fleet.now(),
                                                                       Mode.POSCTL))
        return await fly(self)

    monkeypatch.setattr(SwarmRun, "fly_mission", taken_over)
    start = Fleet.start

    async def keep(self):
        fleets.append(self)
        return await start(self)

    monkeypatch.setattr(Fleet, "start", keep)
    _, res, fleet = await fly_on_networks(tmp_path, 6, 2, networks=2)
    assert fleet.autopilots[4].sysid == 2  # network 1 (3 + 3 vehicles)
    events = [json.loads(line) for line in
              (res.run_dir / "events.jsonl").read_text().splitlines()]
    gone = [e for e in events if e["event"] == "failsafe"]
    assert len(gone) == 1, gone
    assert gone[0]["sysid"] == 258
    assert gone[0]["text"].startswith("vehicle 1:2: left OFFBOARD for POSCTL")
    assert "vehicle 1:2 leaves the formation" in [e["text"] for e in events
                                                   if e["event"] == "formation"]
    summary = json.loads((res.run_dir / "summary.json").read_text())
    left = {v["name"]: v["left_formation"] for v in summary["vehicles"]}
    assert left["1:2"] is not None and all(left[k] is None for k in left if k != "1:2"), left

async def test_a_large_fleet_asks_only_for_the_streams_the_commander_reads(tmp_path,
                                                                          monkeypatch):
    # LEAN_FROM is 255 vehicles; lowered here so that six vehicles take the same path.
    import commander.swarm.run as run_module
    from commander.dialect.codec import mavlink
    from commander.link.protocol import VehicleLink

    monkeypatch.setattr(run_module, "LEAN_FROM", 1)
    asked: list[tuple[int, int]] = []
    ask = VehicleLink.set_message_interval

    def counted(self, msg_id, hz, now):
        asked.append((self.sysid, msg_id))
        return ask(self, msg_id, hz, now)

    monkeypatch.setattr(VehicleLink, "set_message_interval", counted)
    run, res, fleet = await fly_on_networks(tmp_path, 6, 2, networks=2)
    assert run.lean and res.outcome == "completed", res.reason
    off = (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
           mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
           mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink.MAVLINK_MSG_ID_TIMESYNC)
    slow = (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_SYS_STATUS)
    for ap in fleet.autopilots:
        assert ap._intervals[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(0.1)
        for msg_id in off:
            assert msg_id not in ap._intervals
        for msg_id in slow:  # 1 Hz
            assert ap._intervals[msg_id] == pytest.approx(1.0)
    # Each stream asked once per vehicle (when first heard): the link lost nothing, so
    # connect asks none of them again, accepted or still in flight. The frame was still
    # built, from the home positions and origins requested (the flight completed).
    lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    est = mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS
    assert sorted(asked) == sorted((s, m) for s in run.sysids
                                   for m in (lpn, *off, *slow, est))
    # Setpoints at the control rate, repeated only when a tick runs half a period late.
    rate = res.summary["timing"]["setpoint_rate_hz"]
    assert 9.0 < rate["median"] < 13.0, rate


async def test_too_few_networks_for_the_fleet_fail_the_setup_naming_why(tmp_path):
    mission = parse_mission(grid(300, 10), source="test")
    run = SwarmRun(mission, RunOptions(connect=["udpin://127.0.0.1:1+300"], display="quiet",
                                       out_dir=tmp_path, plots=False))
    res = await run.run()
    assert res.outcome == "failed" and "at most 254" in res.reason
    assert "at least 2 networks" in res.reason


async def test_three_hundred_emulated_vehicles_are_heard_and_steered_on_two_networks(tmp_path):
    """``python -m sitl -n 300`` serves two networks of 150 (system ids 1..150 on each) and
    says where to connect; a station given both networks hears 300 distinct vehicles and
    its setpoints reach each one on its own network. (Flying all 300 needs this machine's
    two cores to themselves: ``benchmarks/commander_scale.py --sizes 300 --emulators 2``.)"""
    n = 300
    base = free_udp_ports(n)
    stats = tmp_path / "sitl.json"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base), "--bind-port",
        "0", "--ideal", "--quiet", "--stats", str(stats), "--sim-rate", "10",
        *(x for m in ("LOCAL_POSITION_NED=2", "GLOBAL_POSITION_INT=0", "ATTITUDE=0",
                      "BATTERY_STATUS=0") for x in ("--rate", m)),
        stderr=asyncio.subprocess.PIPE)
    try:
        line = (await asyncio.wait_for(proc.stderr.readline(), 60)).decode()
        assert "2 MAVLink networks" in line, line
        groups = re.findall(r"--connect (\S+)", line)
        assert groups == [f"udpin://127.0.0.1:{base}+150", f"udpin://127.0.0.1:{base + 150}+150"]
        ids = [vehicle_id(k, 1 + j) for k in range(2) for j in range(150)]
        station = Station(mav_factory())
        station.expect(ids)
        endpoints = [e for g in groups for e in urls.parse(g)]
        loop = asyncio.get_running_loop()
        tr = Transport(endpoints, station, clock=loop.time,
                       networks=[k for k, g in enumerate(groups) for _ in urls.parse(g)])
        await tr.open()
        try:
            deadline = loop.time() + 60.0
            while len(tr.routes) < n and loop.time() < deadline:
                await asyncio.sleep(0.1)
            assert sorted(tr.routes) == ids
            for _ in range(5):
                for vid in ids:
                    station.link(vid).set_velocity((0.0, 0.0, 0.0), loop.time())
                tr.flush()
                await asyncio.sleep(0.2)
        finally:
            tr.close()
    finally:
        proc.send_signal(signal.SIGINT)
        await proc.wait()
    emu = json.loads(stats.read_text())["vehicles"]
    assert [(v["network"], v["sysid"]) for v in emu] == [divmod(v, 256) for v in ids]
    assert min(v["setpoints"] for v in emu) >= 1
