"""MAV_CMD_RUN_PREARM_CHECKS: PX4 reports why it would refuse to arm, without arming.

The commander sends it when a vehicle stays unready through preflight, so that the
failure it reports quotes PX4 (see test_swarm's preflight test)."""

from __future__ import annotations

from test_autopilot import Harness
from test_px4_behaviour import SLOW, texts

from commander.dialect import mavlink
from sitl.autopilot import NOT_READY, RESOLVE_FIRST

RUN_PREARM = mavlink.MAV_CMD_RUN_PREARM_CHECKS


def test_run_prearm_checks_reports_the_failing_checks_and_does_not_arm():
    h = Harness(rates=SLOW)
    h.run(1.0)
    h.take("STATUSTEXT")
    assert h.command(RUN_PREARM) == mavlink.MAV_RESULT_ACCEPTED
    assert texts(h) == [NOT_READY, RESOLVE_FIRST]
    assert not h.ap().armed
    h.wait_ready()
    h.take("STATUSTEXT")
    assert h.command(RUN_PREARM) == mavlink.MAV_RESULT_ACCEPTED
    assert texts(h) == []  # nothing fails any more
