"""MAVLink 2 signing: key files, the receive rules, the emulator as PX4, the commander.

The UDP tests start the emulator with ``start_fleet`` (conftest) and speak to it with the
pymavlink client there, sending hand-made frames through ``Codec`` (signed or not) so a
test can forge, capture and replay exact bytes.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import stat
import time
from pathlib import Path

import pytest
from conftest import CLIENT_COMPID, CLIENT_SYSID, armed, free_udp_ports
from pymavlink import mavutil

from commander import cli
from commander.dialect.codec import Codec, mavlink
from commander.dialect.signing import (
    GCS_UNSIGNED_ALLOWED,
    KEY_BYTES,
    KeyFileError,
    Signing,
    load_key,
    new_key_file,
    save_key,
    timestamp_at,
)
from commander.link import urls
from commander.link.protocol import Station
from commander.link.transport import Transport, mav_factory
from commander.mission import load_mission
from commander.swarm import RunOptions, main
from sitl import cli as sitl_cli

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
MISSION = Path(__file__).parent / "missions" / "quick_3.yaml"
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
VEL_ONLY = 0b110111000111


def gcs_codec(key: bytes | None) -> Codec:
    """A ground station's encoder (system 255/190), signing with ``key`` if given."""
    return Codec(CLIENT_SYSID, CLIENT_COMPID,
                 signing=Signing(key, time.time) if key is not None else None)


def command(codec: Codec, sysid: int, cmd: int, *p: float) -> bytes:
    p = (*p, *[0.0] * (7 - len(p)))
    return codec.encode(codec.mav.command_long_encode(sysid, 1, cmd, 0, *p))


def is_signed(msg) -> bool:
    return bool(msg.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)


def acks(c, since: int, cmd: int) -> list:
    return [m for m in c.messages("COMMAND_ACK", since=since) if m.command == cmd]


# --- key files ---------------------------------------------------------------------------


def test_key_file_is_32_bytes_mode_0600_and_never_overwritten(tmp_path):
    path = new_key_file(tmp_path / "fleet.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_key(path)
    assert len(key) == KEY_BYTES and any(key)
    with pytest.raises(KeyFileError, match="never overwritten"):
        new_key_file(path)
    assert load_key(path) == key  # untouched
    assert new_key_file(tmp_path / "other.key").read_bytes() != key  # random


def test_key_files_with_wrong_size_or_loose_mode_are_refused(tmp_path):
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 16)
    short.chmod(0o600)
    with pytest.raises(KeyFileError, match="16 bytes"):
        load_key(short)
    loose = save_key(tmp_path / "loose.key", KEY)
    loose.chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_key(loose)
    zero = save_key(tmp_path / "zero.key", bytes(32))
    with pytest.raises(KeyFileError, match="all-zero"):
        load_key(zero)
    with pytest.raises(KeyFileError, match="swarm keys new"):
        load_key(tmp_path / "missing.key")


def test_swarm_keys_new_cli(tmp_path, capsys):
    path = tmp_path / "k.bin"
    assert cli.run(["keys", "new", str(path)]) == 0
    assert len(load_key(path)) == KEY_BYTES
    assert cli.run(["keys", "new", str(path)]) == 2
    assert "never overwritten" in capsys.readouterr().err
    assert cli.run(["run", str(MISSION), "--key", str(tmp_path / "none.key")]) == 2


def test_swarm_sitl_key_option_loads_the_key_and_refuses_a_loose_file(tmp_path):
    p = argparse.ArgumentParser()
    sitl_cli.add_arguments(p)
    path = save_key(tmp_path / "fleet.key", KEY)
    assert sitl_cli.config_from_args(p.parse_args(["--key", str(path)])).signing_key == KEY
    assert sitl_cli.config_from_args(p.parse_args([])).signing_key is None
    path.chmod(0o640)
    with pytest.raises(sitl_cli.UsageError, match=r"--key: .*chmod 600"):
        sitl_cli.config_from_args(p.parse_args(["--key", str(path)]))


# --- the receive rules (no sockets) ------------------------------------------------------


def test_forged_frame_with_a_future_timestamp_does_not_poison_the_stream():
    """pymavlink moves a stream's timestamp before it checks the signature; here a frame
    with a wrong signature and a far-future timestamp is refused and changes nothing, so
    the genuine stream goes on."""
    now = [time.time()]
    vehicle = Codec(1, 1, signing=Signing(KEY, lambda: now[0]))
    forger = Codec(1, 1, signing=Signing(OTHER_KEY, lambda: now[0] + 3600))
    gcs = Codec(255, 190, signing=Signing(KEY, lambda: now[0]))
    hb = vehicle.mav.heartbeat_encode(2, 12, 0, 0, 0)
    assert len(gcs.decode(vehicle.encode(hb))) == 1
    lpn = forger.mav.local_position_ned_encode(10, 9, 9, 9, 0, 0, 0)
    assert gcs.decode(forger.encode(lpn)) == []
    assert len(gcs.decode(vehicle.encode(hb))) == 1
    assert gcs.signing.rejected_by(1) == {"bad_signature": 1}
    assert gcs.signing.accepted[1] == 2


def test_replay_stale_stream_unsigned_and_allowed_messages_are_told_apart():
    t = [time.time()]
    gcs = Codec(255, 190, signing=Signing(KEY, lambda: t[0]))
    v = Codec(1, 1, signing=Signing(KEY, lambda: t[0]))
    frame = v.encode(v.mav.heartbeat_encode(2, 12, 0, 0, 0))
    assert len(gcs.decode(frame)) == 1
    assert gcs.decode(frame) == []  # the same bytes again
    old = Codec(2, 1, signing=Signing(KEY, lambda: t[0] - 120))  # a new stream, 2 min old
    assert old.signing.timestamp < gcs.signing.timestamp - 60 * 100_000
    assert gcs.decode(old.encode(old.mav.heartbeat_encode(2, 12, 0, 0, 0))) == []
    plain = Codec(3, 1)
    assert gcs.decode(plain.encode(plain.mav.heartbeat_encode(2, 12, 0, 0, 0))) == []
    radio = plain.mav.radio_status_encode(200, 200, 100, 0, 0, 0, 0)
    assert mavlink.MAVLINK_MSG_ID_RADIO_STATUS in GCS_UNSIGNED_ALLOWED
    assert len(gcs.decode(plain.encode(radio))) == 1
    assert gcs.signing.rejected_total() == {"unsigned": 1, "bad_signature": 0, "replay": 1,
                                            "stale_stream": 1}
    assert gcs.stats.rx_rejected == 3
    # The timestamp of what we send never runs behind the clock and always increases.
    a, b = gcs.signing.next_timestamp(), gcs.signing.next_timestamp()
    assert b == a + 1 and a >= timestamp_at(t[0])


# --- the emulator with a key -------------------------------------------------------------


async def test_forged_commands_and_setpoints_are_refused_and_counted(start_fleet):
    rig = await start_fleet(1, signing_key=KEY, ready_after=0.0)
    (c,) = rig.clients
    ap = rig.fleet.autopilots[0]
    hb = await c.heartbeat(1, timeout=rig.wall(2.0))
    assert is_signed(hb)
    since = c.mark()
    forged, wrong = gcs_codec(None), gcs_codec(OTHER_KEY)
    for codec in (forged, wrong):
        c.conn.write(command(codec, 1, ARM, 1))
        c.conn.write(command(codec, 1, mavlink.MAV_CMD_DO_SET_MODE, 1, 6))
        c.conn.write(codec.encode(codec.mav.set_position_target_local_ned_encode(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)))
    await c.until(lambda: sum(ap.signing.rejected_by(CLIENT_SYSID).values()) >= 6,
                  timeout=rig.wall(1.0), what="forged frames counted")
    await asyncio.sleep(0.3)
    assert ap.signing.rejected_by(CLIENT_SYSID) == {"unsigned": 3, "bad_signature": 3}
    assert ap.counters["commands"] == 0 and ap.counters["setpoints"] == 0
    assert not ap.armed and ap.mode.name == "HOLD" and acks(c, since, ARM) == []
    stats = rig.fleet.stats()["vehicles"][0]
    assert stats["signing"] and stats["rx_rejected"]["unsigned"] == 3
    # The same command signed with the vehicle's key is obeyed.
    c.conn.write(command(gcs_codec(KEY), 1, ARM, 1))
    ack = await c.wait_for("COMMAND_ACK", lambda m: m.command == ARM, since=since,
                           timeout=rig.wall(1.0))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ap.armed


async def test_a_replayed_signed_command_is_refused(start_fleet):
    rig = await start_fleet(1, signing_key=KEY, ready_after=0.0)
    (c,) = rig.clients
    ap = rig.fleet.autopilots[0]
    await c.heartbeat(1, timeout=rig.wall(2.0))
    gcs = gcs_codec(KEY)
    arm = command(gcs, 1, ARM, 1)
    since = c.mark()
    c.conn.write(arm)
    await c.wait_for("COMMAND_ACK", lambda m: m.command == ARM, since=since,
                     timeout=rig.wall(1.0))
    since = c.mark()
    c.conn.write(command(gcs, 1, ARM, 0))
    await c.wait_for("COMMAND_ACK", lambda m: m.command == ARM, since=since,
                     timeout=rig.wall(1.0))
    assert not ap.armed
    since = c.mark()
    c.conn.write(arm)  # the captured frame, byte for byte
    await c.until(lambda: ap.signing.rejected_by(CLIENT_SYSID).get("replay", 0) == 1,
                  timeout=rig.wall(1.0), what="replay counted")
    await asyncio.sleep(0.3)
    assert not ap.armed and acks(c, since, ARM) == []
    assert ap.counters["commands"] == 2


async def test_setup_signing_sets_changes_and_clears_the_key_by_px4s_rules(start_fleet,
                                                                            caplog):
    caplog.set_level(logging.INFO, logger="sitl")
    rig = await start_fleet(1, ready_after=0.0)
    (c,) = rig.clients
    ap = rig.fleet.autopilots[0]
    assert not is_signed(await c.heartbeat(1, timeout=rig.wall(2.0)))

    def setup(codec: Codec, key: bytes, ts: int | None = None) -> bytes:
        ts = timestamp_at(time.time()) if ts is None else ts
        return codec.encode(codec.mav.setup_signing_encode(1, 1, list(key), ts))

    # No key yet: the first SETUP_SIGNING is taken unsigned; the vehicle signs from then on.
    c.conn.write(setup(gcs_codec(None), KEY))
    await c.until(lambda: ap.signing.key == KEY, timeout=rig.wall(1.0), what="key set")
    assert is_signed(await c.heartbeat(1, timeout=rig.wall(2.0)))
    # A key is set: an unsigned or wrongly signed change is refused.
    c.conn.write(setup(gcs_codec(None), OTHER_KEY))
    c.conn.write(setup(gcs_codec(OTHER_KEY), OTHER_KEY))
    await c.until(lambda: sum(ap.signing.rejected_by(CLIENT_SYSID).values()) == 2,
                  timeout=rig.wall(1.0), what="refused changes")
    assert ap.signing.key == KEY
    # Signed with the current key it changes; the old key's frames are then refused.
    old, new = gcs_codec(KEY), gcs_codec(OTHER_KEY)
    c.conn.write(setup(old, OTHER_KEY))
    await c.until(lambda: ap.signing.key == OTHER_KEY, timeout=rig.wall(1.0), what="changed")
    c.conn.write(command(new, 1, ARM, 1))
    await c.heartbeat(1, armed, timeout=rig.wall(2.0), what="armed")
    # Never while armed, even signed with the current key.
    c.conn.write(setup(new, KEY))
    await c.until(lambda: ap.counters["refused_signing"] == 1, timeout=rig.wall(1.0),
                  what="refused while armed")
    assert ap.signing.key == OTHER_KEY
    # Disarmed, a signed all-zero key and timestamp clears it: frames go out unsigned.
    c.conn.write(command(new, 1, ARM, 0))
    await c.until(lambda: not ap.armed, timeout=rig.wall(1.0), what="disarmed")
    c.conn.write(setup(new, bytes(32), 0))
    await c.until(lambda: not ap.signing.active, timeout=rig.wall(1.0), what="cleared")
    assert not is_signed(await c.heartbeat(1, timeout=rig.wall(2.0)))
    logged = [r.getMessage().split(": ", 1)[1] for r in caplog.records if r.name == "sitl"]
    assert [t for t in logged if "SIGNING" in t.upper()] == [
        "signing key set: signing active", "signing key changed",
        "SETUP_SIGNING refused: armed", "signing key cleared: signing off"]


# --- the commander -----------------------------------------------------------------------


async def _station(base: int, key: bytes, provision: set[int]) -> Transport:
    loop = asyncio.get_running_loop()
    station = Station(mav_factory())
    station.expect([1])
    t = Transport(urls.parse_all([f"udpin://127.0.0.1:{base}"]), station, clock=loop.time,
                  signing=Signing(key, time.time), provision=provision)
    await t.open()
    return t


async def test_provisioning_gives_a_keyless_vehicle_the_key_but_never_changes_one(
        start_fleet):
    rig = await start_fleet(1, clients=False)
    ap = rig.fleet.autopilots[0]
    t = await _station(rig.base_port, KEY, {1})
    try:
        assert await t.wait_for(lambda: 1 in t.station.links and math.isfinite(
            t.station.links[1].telemetry.t_heartbeat), rig.wall(3.0))
        assert ap.signing.key == KEY and t.provisioned[1] >= 1
        assert t.stats()["signing"]["rejected"]["unsigned"] >= 1  # heard before the key
    finally:
        t.close()
    await asyncio.sleep(0.1)  # the socket closes on the next loop iteration
    # A vehicle holding another key: its frames fail the check, nothing is sent to it,
    # it keeps its key, and the commander never believes it.
    t2 = await _station(rig.base_port, OTHER_KEY, {1})
    try:
        await asyncio.sleep(rig.wall(2.0, margin=0.5))
        assert t2.provisioned == {} and ap.signing.key == KEY
        assert 1 not in t2.station.links or not math.isfinite(
            t2.station.links[1].telemetry.t_heartbeat)
        assert t2.signing.failing([1]) == {1: t2.signing.rejected_by(1)}
        assert t2.signing.rejected_by(1)["bad_signature"] > 0
    finally:
        t2.close()


def test_a_signed_run_completes_and_counts_nothing_refused(tmp_path):
    mission = load_mission(MISSION)
    res = asyncio.run(main(mission, RunOptions(speed=2.0, display="quiet", out_dir=tmp_path,
                                               plots=False, key=KEY)))
    assert res.outcome == "completed", res.reason
    sig = res.summary["link"]["signing"]
    assert sig["active"] and sum(sig["rejected"].values()) == 0
    assert all(v["rejected"] == {} for v in res.summary["vehicles"])
    assert all(v["signing"] and sum(v["rx_rejected"].values()) == 0
               for v in res.summary["emulator"]["vehicles"])
    log = mavutil.mavlink_connection(str(res.run_dir / "flight.tlog"))
    frames = [m for m in iter(log.recv_msg, None) if m.get_type() != "BAD_DATA"]
    assert frames and all(is_signed(m) for m in frames)


def test_without_a_key_the_run_warns_once_that_links_are_unauthenticated(tmp_path):
    mission = load_mission(MISSION)
    port = free_udp_ports(1)  # nobody there: the run fails at connect, after the warning
    res = asyncio.run(main(mission, RunOptions(
        connect=[f"udpin://127.0.0.1:{port}"], display="quiet", out_dir=tmp_path,
        plots=False, connect_timeout=0.5)))
    assert res.outcome == "failed"
    events = [json.loads(x) for x in (res.run_dir / "events.jsonl").read_text().splitlines()]
    warned = [e for e in events if "unauthenticated" in e["text"]]
    assert len(warned) == 1 and warned[0]["event"] == "security"
    assert res.summary["link"]["signing"] == {"active": False}


def test_a_commander_with_the_wrong_key_names_the_vehicles_and_arms_none(tmp_path):
    mission = load_mission(MISSION)
    res = asyncio.run(main(mission, RunOptions(
        speed=2.0, display="quiet", out_dir=tmp_path, plots=False, key=KEY,
        connect_timeout=4.0, emulator={"signing_key": OTHER_KEY})))
    assert res.outcome == "failed"
    assert res.reason.startswith("connect: vehicle(s) [1, 2, 3] fail authentication")
    assert "no vehicle armed" in res.reason
    for v in res.summary["vehicles"]:
        assert v["rejected"]["bad_signature"] > 0
    for v in res.summary["emulator"]["vehicles"]:
        assert not v["armed"] and v["commands"] == 0
    # Nothing but heartbeats went out (PX4 takes those even wrongly signed): no ARM.
    log = mavutil.mavlink_connection(str(res.run_dir / "flight.tlog"))
    sent = {m.get_type() for m in iter(log.recv_msg, None) if m.get_srcSystem() == 255}
    assert sent == {"HEARTBEAT"}
    events = [json.loads(x) for x in (res.run_dir / "events.jsonl").read_text().splitlines()]
    named = [e["sysid"] for e in events if "fails authentication" in e["text"]]
    assert named == [1, 2, 3]
