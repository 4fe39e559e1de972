"""The operator's live view: the fleet table drawn from a snapshot, its fallbacks and its rate."""

from __future__ import annotations

import io
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from rich.console import Console

from commander.arrival import ArrivalJudge, ArrivalRule
from commander.dialect.codec import mavlink
from commander.dialect.px4 import MODE_IDS, encode_custom_mode
from commander.failsafe import SafetySettings, Status
from commander.link.protocol import FleetView, VehicleLink
from commander.swarm.display import (
    COST_MARGIN,
    TABLE_RATE,
    Display,
    FleetSnapshot,
    pick_rows,
    render_table,
)

OFFBOARD = encode_custom_mode(*MODE_IDS["OFFBOARD"])
POSCTL = encode_custom_mode(*MODE_IDS["POSCTL"])


def snapshot(n: int = 6, **over) -> FleetSnapshot:
    """Vehicle 3 released by a pilot, vehicle 5 lost, vehicle 6 low on battery and off its
    slot; the rest in the formation."""
    status = np.full(n, Status.FORMATION)
    status[2], status[4] = Status.RELEASED, Status.LOST
    why = [""] * n
    why[2], why[4] = "left OFFBOARD for POSCTL", "no telemetry for 1 s"
    err = np.linspace(0.02, 0.35, n)
    mode = np.full(n, OFFBOARD)
    mode[2] = POSCTL
    fields = dict(
        phase="mission", t=12.34, arrival_time=20.0, hold=1.0, sysid=np.arange(1, n + 1),
        custom_mode=mode, armed=np.ones(n, dtype=bool), status=status, why=tuple(why),
        slot_error=np.where(status == Status.FORMATION, err, np.nan),
        on_slot=(status == Status.FORMATION) & (err <= 0.2),
        link_age=np.where(status == Status.LOST, 1.7, 0.03),
        link_loss=np.where(status == Status.LOST, 0.25, 0.0),
        battery=np.r_[np.full(n - 1, 0.9), 0.15], min_separation=0.93, solver_ms=3.2,
        overruns=2, stale_timeout=1.0, low_battery=0.2)
    fields.update(over)
    return FleetSnapshot(**fields)


def text_of(renderable, width: int = 100) -> str:
    c = Console(record=True, width=width, file=io.StringIO())
    c.print(renderable)
    return c.export_text()


def test_table_has_a_row_per_vehicle_with_why_it_is_out_of_the_formation():
    text = text_of(render_table(snapshot(), 100))
    lines = text.splitlines()
    rows = {int(ln.split()[0]): ln for ln in lines if ln.strip()[:1].isdigit()}
    assert sorted(rows) == [1, 2, 3, 4, 5, 6]
    assert "released: left OFFBOARD for POSCTL" in rows[3] and "POSCTL" in rows[3].split()[1]
    assert "lost: no telemetry for 1 s" in rows[5]
    assert "1.70" in rows[5] and "25.0%" in rows[5]
    assert "in formation" in rows[1] and "0.020" in rows[1] and "90%" in rows[1]
    assert "15%" in rows[6] and "0.350" in rows[6]
    assert rows[3].split()[-4] == "-"  # no slot error out of the formation


def test_header_shows_phase_time_progress_and_the_fleet_figures():
    snap = snapshot(mirror={"forwarded": 1234, "dropped": 7, "passed": 0}, refused=3)
    head = "\n".join(text_of(render_table(snap, 100)).splitlines()[:3])
    assert head.startswith("mission")
    assert "12.3 s" in head and "arrival 20.0 s" in head
    assert f"{12.34 / 21.0:4.0%}" in head  # the leader's share of arrival time + hold
    assert "on slot 2/4" in head  # vehicles 1 and 2 within 0.2 m, of the 4 in formation
    assert "in formation 4/6" in head
    mean = np.mean(snap.slot_error[snap.in_formation])
    assert f"formation error {mean:.3f} m" in head
    assert "min separation 0.93 m" in head and "solver 3.2 ms" in head
    assert "overruns 2" in head
    assert "refused frames 3" in head
    assert "1234 datagrams out" in head and "7 dropped" in head


def test_rows_beyond_the_screen_keep_the_vehicles_that_need_attention():
    snap = snapshot(n=30)
    shown = pick_rows(snap, 4)
    # Out of the formation first (3, 5), then the ones off their slots, worst first.
    assert shown.tolist() == [2, 4, 28, 29]  # in system id order
    text = text_of(render_table(snap, 100, max_rows=5))
    assert "26 more vehicle(s) not shown" in text
    assert len([ln for ln in text.splitlines() if ln.strip()[:1].isdigit()]) == 4


def test_plain_lines_when_stdout_is_not_a_terminal():
    out = io.StringIO()  # isatty() is False
    d = Display("live", out)
    assert not d.table
    d.event(1.5, "start", "mission quick_3: 3 vehicles")
    assert not d.due(10.0)
    d.progress(10.0, "takeoff", 1, 3)
    d.close()
    assert out.getvalue() == "[   1.50] mission quick_3: 3 vehicles\n"


def test_json_status_keeps_its_fields_and_quiet_prints_nothing():
    out = io.StringIO()
    d = Display("json", out)
    assert d.due(0.0)
    d.status(0.0, snapshot())
    line = json.loads(out.getvalue())
    assert set(line["status"]) == {"phase", "t", "healthy", "n", "err", "ms", "overruns"}
    assert line["status"]["healthy"] == 4 and line["status"]["n"] == 6
    assert not d.due(0.3) and d.due(0.5)
    q = io.StringIO()
    dq = Display("quiet", q)
    assert not dq.due(100.0)
    dq.event(1.0, "start", "x")
    dq.progress(100.0, "takeoff", 1, 3)
    assert q.getvalue() == ""


class FakeTimer:
    """perf_counter stand-in: every drawing takes ``cost`` seconds."""

    def __init__(self, cost: float):
        self.t, self.cost, self.calls = 0.0, cost, 0

    def __call__(self) -> float:
        self.calls += 1
        if self.calls % 2 == 0:  # the second reading of a drawing
            self.t += self.cost
        return self.t


def table_display(cost: float = 0.004) -> tuple[Display, Console]:
    console = Console(record=True, width=100, height=40, file=io.StringIO(),
                      force_terminal=True)
    return Display("live", console=console, timer=FakeTimer(cost)), console


def test_table_refresh_is_limited_to_four_per_second_on_a_fake_clock():
    d, console = table_display()
    assert d.table
    snap = snapshot()
    drawn = []
    for k in range(500):  # 10 s of 50 Hz ticks
        now = k * 0.02
        if d.due(now):
            d.status(now, snap)
            drawn.append(now)
    d.close()
    gaps = np.diff(drawn)
    # Never faster than the rate; never more than a tick later than it allows.
    assert gaps.min() >= 1.0 / TABLE_RATE and gaps.max() <= 1.0 / TABLE_RATE + 0.02 + 1e-9
    assert d.draws == len(drawn) >= 10.0 * TABLE_RATE * 0.9
    assert "released: left OFFBOARD for POSCTL" in console.export_text()


def test_table_waits_for_idle_time_enough_for_its_cost():
    d, _ = table_display(cost=0.010)
    d.status(0.0, snapshot())
    assert d.cost == pytest.approx(0.010) and d.expected_cost == pytest.approx(0.010)
    assert not d.due(1.0, idle=COST_MARGIN * 0.010 - 1e-4)  # would run into the next tick
    assert d.due(1.0, idle=COST_MARGIN * 0.010 + 1e-4)
    d.close()


def test_one_slow_drawing_does_not_hold_the_table_back():
    d, _ = table_display(cost=0.002)
    for k in range(5):
        d.status(float(k), snapshot())
    d._timer.cost = 0.050  # another process took the core during this one
    d.status(5.0, snapshot())
    d._timer.cost = 0.002
    assert d.cost == pytest.approx(0.050)
    assert d.due(6.0, idle=0.010)  # expected: the median of the recent drawings
    d.close()


def test_events_print_above_the_table():
    d, console = table_display()
    d.status(0.0, snapshot())
    d.event(2.0, "failsafe", "vehicle 5: no telemetry for 1 s, dropped from the formation")
    d.close()
    assert "[   2.00] vehicle 5: no telemetry for 1 s" in console.export_text()


def test_snapshot_is_taken_from_the_run_and_copies_the_arrays():
    sysids = [1, 2, 3]
    view = FleetView(sysids)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    links = []
    for i, s in enumerate(sysids):
        lk = VehicleLink(s, mav)
        lk.view = (view, i)
        links.append(lk)
    pos = np.array([[0.0, 0.0, -1.5], [0.0, 1.2, -1.5], [0.0, 3.0, -1.5]])
    view.position[:] = pos
    view.t_position[:] = [9.9, 9.5, 8.0]
    view.battery[:] = [0.8, 0.7, np.nan]
    view.custom_mode[:] = OFFBOARD
    links[0].counters.rx_messages, links[0].counters.rx_lost = 90, 10
    status = np.array([Status.FORMATION, Status.FORMATION, Status.OUT])
    judge = ArrivalJudge(3, 0.05, ArrivalRule(), arrival_time=15.0)
    judge.update(0.0, np.array([0.05, 0.3, 0.0]), status == Status.FORMATION)
    run = SimpleNamespace(
        view=view, status=status, now=lambda: 10.0, positions=lambda: pos,
        links=lambda: links, mirror=None, phase="mission", sysids=sysids,
        why={3: "geofence breach"}, overruns=0, safety=SafetySettings(),
        recent_age=lambda: np.array([0.052, 0.148, np.nan]))
    err = np.array([0.05, 0.3, 0.0])
    snap = FleetSnapshot.take(run, 4.0, err, judge, solver_ms=2.5)
    assert snap.min_separation == pytest.approx(1.2)
    np.testing.assert_allclose(snap.link_age, [0.1, 0.5, 2.0])
    assert snap.link_loss[0] == pytest.approx(0.1) and math.isnan(snap.link_loss[1])
    assert list(snap.on_slot) == [True, False, False]
    assert math.isnan(snap.slot_error[2])
    assert snap.why == ("", "", "geofence breach")
    assert snap.hold == pytest.approx(1.0 - 0.05)
    view.battery[0] = 0.1  # the loop goes on writing: the snapshot does not change
    status[0] = Status.LOST
    assert snap.battery[0] == pytest.approx(0.8) and snap.status[0] == Status.FORMATION
    row = text_of(render_table(snap, 100)).splitlines()
    assert any("out: geofence breach" in ln for ln in row)
    assert not any("lat ms" in ln for ln in row)  # no room for the data age at 100 columns
    wide = text_of(render_table(snap, 120), 120).splitlines()
    assert any("lat ms" in ln for ln in wide)
    lat = {int(ln.split()[0]): ln.split()[-3] for ln in wide if ln.strip()[:1].isdigit()}
    assert lat == {1: "52", 2: "148", 3: "-"}  # median data age [ms] in the table
