"""A fleet whose side takes in datagrams more slowly than the ground sends them: the
station's window (commander.link.pacing) against the emulator's slow uplink
(``FleetConfig.uplink_rate``), over real UDP, through the phases before flight.

What broke: 1,000 emulated vehicles on a busy machine took in the ground station's
connect requests seconds late; every request was retried into the backlog, and every arm
command ran out of tries ("COMPONENT_ARM_DISARM not acknowledged after 5 tries"). Here 32
vehicles share an uplink of 80 datagrams a second (their heartbeats and TIMESYNC
requests from the ground take 64 of them): unpaced, the station floods it (hundreds of
retries, a backlog of seconds that every later command and setpoint would wait behind);
paced, the fleet is armed, every parameter read, with few retries and no backlog left.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from commander.mission import parse_mission
from commander.swarm import RunOptions, SwarmRun, phases
from sitl.autopilot import DEFAULT_RATES

N = 32
UPLINK = 80.0
"""[datagrams/s] the whole fleet takes in: the ground's heartbeat and TIMESYNC request
to each vehicle (2 a second each, 64) leave 16 a second for everything else."""


def mission():
    return parse_mission({
        "name": "slow_uplink",
        "vehicles": {"count": N, "radius": 0.15,
                     "layout": {"type": "grid", "rows": 8, "columns": 4, "spacing": 2.0}},
        "formations": [{"shape": "grid", "rows": 8, "columns": 4, "spacing": 2.0}],
        "leader": {"waypoints": [[0.0, 0.0], [2.0, 0.0]], "speed": 0.5, "altitude": 1.5},
        "solver": {"name": "apf"},
        "controller": {"rate": 10.0},
    })


async def preflight_and_arm(out: Path, window: int | None, params: dict | None = None) -> dict:
    # The vehicles' own TIMESYNC requests off (as a large fleet asks, LEAN_STREAMS): the
    # ground's answers to them would take the uplink alone.
    rates = {**DEFAULT_RATES, "LOCAL_POSITION_NED": 20.0, "TIMESYNC": 0.0}
    run = SwarmRun(mission(), RunOptions(
        display="quiet", out_dir=out, plots=False, command_window=window,
        emulator={"uplink_rate": UPLINK, "uplink_queue": 100_000, "rates": rates,
                  "params": params or {}}))
    outcome = "armed"
    try:
        await run.setup()
        await phases.connect(run)
        await phases.preflight(run)
        await phases.arm(run)
        armed = [lk.sysid for lk in run.links() if lk.telemetry.armed]
        uplink = run.fleet.uplink_stats()
    except phases.PhaseFailed as e:
        outcome, armed, uplink = str(e), [], run.fleet.uplink_stats()
    finally:
        events = [json.loads(x) for x in (run.recorder.dir / "events.jsonl")
                  .read_text().splitlines()]
        stats = run.transport.stats()
        pid = [lk.sysid for lk in run.links() if not lk.missing_params(phases.PID_PARAMS)]
        await phases.land(run, run.links())  # on the ground: disarmed
        disarmed = all(not lk.telemetry.armed for lk in run.links())
        run.transport.close()
        await run.fleet.stop()
    return {"outcome": outcome, "armed": armed, "pid": pid, "uplink": uplink,
            "retries": stats["command_retries"], "timeouts": stats["command_timeouts"],
            "pacing": stats["pacing"], "disarmed": disarmed, "events": events}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("slow")
    return {w: asyncio.run(preflight_and_arm(out, w)) for w in (None, 32)}


def test_paced_the_fleet_is_armed_and_every_parameter_read(runs):
    r = runs[32]
    assert r["outcome"] == "armed", r
    assert r["armed"] == list(range(1, N + 1))
    assert r["pid"] == list(range(1, N + 1)), r
    assert r["timeouts"] == 0
    # Few requests were sent twice, and the fleet's side was left with no backlog that
    # the takeoff and the setpoints would wait behind: no more than the once-a-second
    # burst of heartbeats and TIMESYNC requests (2 per vehicle).
    sent = r["pacing"]["sent"]
    assert r["retries"] <= 0.15 * sent, r
    assert r["uplink"]["queued"] <= 2 * N, r["uplink"]
    # The window was cut to what the uplink carries and its waits followed the round
    # trips measured (seconds, against the 0.5 s a fast link answers in).
    assert r["pacing"]["cuts"] >= 1 and r["pacing"]["rtt_ms"] > 500.0, r["pacing"]
    assert r["uplink"]["dropped"] == 0
    assert r["disarmed"]


def test_unpaced_the_slow_side_is_flooded_as_it_was_at_a_thousand_vehicles(runs):
    """The same fleet with every request sent at once: the emulator reproduces what broke
    (its answers seconds late, each request retried into the backlog)."""
    fast, paced = runs[None], runs[32]
    assert fast["pacing"] is None
    assert fast["retries"] > 3 * paced["retries"] + N, (fast, paced)
    assert fast["uplink"]["max_wait_s"] > 2.0 * paced["uplink"]["max_wait_s"]
    assert fast["uplink"]["queued"] > max(4 * N, 3 * paced["uplink"]["queued"]), fast["uplink"]
    assert fast["disarmed"]


def test_vehicles_px4_disarms_while_a_slow_fleet_arms_are_armed_again_once(tmp_path):
    """PX4 disarms a vehicle that does not take off within COM_DISARM_PRFLT of arming;
    here 1 s, shorter than arming 32 vehicles through the slow uplink takes. The first
    vehicles armed are disarmed before the last are; they are armed again, said so, and
    one disarmed a second time fails the phase naming the reason, instead of flying on
    with disarmed vehicles or reporting them as never armed."""
    r = asyncio.run(preflight_and_arm(tmp_path, 32, {"COM_DISARM_PRFLT": 1.0}))
    again = [e for e in r["events"] if e["event"] == "arm"
             and "disarmed by PX4 before the whole fleet was armed" in e["text"]]
    assert again, [e["text"] for e in r["events"]][-5:]
    assert "COM_DISARM_PRFLT" in again[0]["text"] and again[0]["sysids"]
    # Armed again they are armed at the end, or one that lapsed twice is named: which of
    # the two depends on how fast the second round went (1 s is short).
    if r["outcome"] == "armed":
        assert r["armed"] == list(range(1, N + 1))
        done = [e for e in r["events"] if e["text"].startswith("all vehicles armed")]
        assert done and "armed again after PX4 disarmed them" in done[0]["text"]
    else:
        assert r["outcome"].startswith("arm: vehicle(s) ") and (
            "disarmed again after being armed twice" in r["outcome"]), r["outcome"]
    assert "never reported armed" not in r["outcome"]
    assert r["disarmed"]
