"""The end of a run: outcome, metrics, summary.json and the figures.

Outcomes and exit codes of ``swarm run``:

=========== ==== ===============================================================
completed   0    every vehicle that started ended in the final formation
degraded    3    the formation arrived, but vehicles dropped out (each named with
                 why and when in ``outcome.dropped``)
failed      1    a phase failed, or the time limit came before arrival
aborted     1    the operator (a signal) ended the run
=========== ==== ===============================================================

Metrics come from the emulator's true state when the bundled emulator flies, and from
the reported positions otherwise, smoothed by a zero-phase low-pass
(:func:`commander.metrics.smooth_positions`): the noise would otherwise inflate path
length and hide recovery. Contacts count every vehicle physically present, in the
formation or not (with real vehicles, at its last known position). The trajectory figures
show the raw positions.

Latency (``vehicles[i].latency``, and ``latency`` for the fleet), all in commander
milliseconds (scaled time under a speed factor, as every time of the run):

- ``timesync``: the vehicle answered TIMESYNC; if not, its age is the time since its
  position was received and its uplink 0 (the events log says so once);
- ``samples``: TIMESYNC answers (``requests`` sent, ``lost`` unanswered);
- ``rtt_ms``: ``min``, ``p50``, ``p95`` of every round trip of the run;
- ``uplink_ms``: median delay until a setpoint acts that the control ticks it flew were
  given: the link's one-way delay plus the station's own lag from reading the samples to
  sending the setpoints (``timing.station_lag_ms_*``); the link's alone if it flew no
  tick;
- ``link_uplink_ms``: the link's one-way delay at the end of the run (half the lower
  quartile of the last TIMESYNC answers' round trips);
- ``age_ms``: ``p50``, ``p95`` of its data age at the ticks it flew (tick time minus the
  instant its newest position was measured); ``ticks`` it flew;
- ``clock_offset_s``: commander time minus vehicle boot time, by TIMESYNC;
- ``clock_rate``: the vehicle clock's speed against the commander's (1 for real vehicles;
  PX4 SITL short of CPU runs slower, and so does its physics).

The fleet's ``latency`` pools the ticks and round trips of every vehicle and names the
vehicles without TIMESYNC.

Estimate (``vehicles[i].estimate``): what the vehicle's autopilot said of its own position
estimate (ESTIMATOR_STATUS), in metres: ``horizontal_accuracy_m`` (``p50`` and ``max`` of
what the ticks it flew were given; ``last``: the last report) and ``vertical_accuracy_m``
(last report); ``reported``: whether it ever sent one. ``margin_m``: what the accuracy
added to each of its safety distances (``p50``, ``max``; 0 when the report is within the
mission's ``simulation.pos_noise`` or ``controller.estimator_accuracy`` is off).

Velocity PID (``vehicles[i].velocity_pid``): the vehicle's PX4 velocity-PID parameters as
it answered the preflight's PARAM_REQUEST_READ (or told later), name -> value:
``MPC_XY_VEL_P_ACC``, ``MPC_XY_VEL_I_ACC``, ``MPC_XY_VEL_D_ACC``, ``MPC_Z_VEL_P_ACC``,
``MPC_Z_VEL_I_ACC``, ``MPC_Z_VEL_D_ACC`` (None for one it did not send); null when it sent
none of them.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import plot
from ..failsafe import Status
from ..link.ids import split_vehicle_id, vehicle_name
from ..mcap_export import write_run_mcap
from ..metrics import POSITION_FILTER_TAU, RunRecord, compute_metrics, smooth_positions
from ..tick import reported_accuracy_margin
from .phases import velocity_pid

if TYPE_CHECKING:
    from .run import SwarmRun

EXIT_CODES = {"completed": 0, "degraded": 3, "failed": 1, "aborted": 1}


def metrics_positions(run: SwarmRun, arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, str]:
    if run.fleet is not None:
        return arrays["true_pos"], "emulator true state"
    return (smooth_positions(arrays["t"], arrays["pos"], POSITION_FILTER_TAU),
            f"reported positions (zero-phase low-pass, {POSITION_FILTER_TAU:g} s)")


def write_summary(run: SwarmRun, outcome: str, reason: str) -> dict:
    rec = run.recorder
    if rec is None:
        return {}
    dropped = [{**vehicle_fields(run, s), "t": round(d.t, 3), "why": d.why,
                "status": d.status.name.lower(), "action": d.command}
               for s, d in sorted(run.departures.items())]
    run.event("end", f"{outcome}: {reason}", outcome=outcome,
              dropped=[s for s in sorted(run.departures)])
    arrays = rec.arrays("mission")
    m = run.mission
    pos, source = metrics_positions(run, arrays)
    metrics: dict[str, Any] = {}
    if len(arrays["t"]):
        record = RunRecord(
            t=arrays["t"], pos=pos, slots=arrays["slots"], active=arrays["active"],
            obstacles=m.obstacle_set(), radius=m.vehicles.radius, spacing=m.spacing,
            influence_distance=m.avoidance.d_safe, nash_gap=arrays["nash_gap"],
            solver_ms=arrays["solver_ms"],
            safety_interventions=run.interventions,
            completed=outcome in ("completed", "degraded"), end_time=run.end_time,
            eps_rec=m.metrics.eps_rec, rec_hold=m.metrics.rec_hold)
        metrics = compute_metrics(record)
    link = run.transport.stats() if run.transport is not None else {}
    jit = np.array(run.jitter_ms) if run.jitter_ms else np.zeros(1)
    lag = np.array(run.station_lag_ms) if run.station_lag_ms else np.zeros(1)
    sp_rate = None
    if run.sp0 is not None and run.t_last_tick is not None:
        span = max(run.t_last_tick - run.mission_t0, 1e-9)
        sent = np.array([lk.counters.setpoints for lk in run.links()]) - run.sp0
        sp_rate = {"min": float(sent.min() / span), "median": float(np.median(sent) / span)}
    summary = {
        "mission": m.name,
        "solver": run.method,
        "outcome": {"status": outcome, "reason": reason, "exit_code": EXIT_CODES[outcome],
                    "dropped": dropped},
        "metrics": metrics,
        "metrics_source": source,
        "vehicles": _vehicles(run, arrays),
        "latency": _fleet_latency(run, arrays),
        "safety_filter": run.safety_filter,
        "link": link,
        "mirror": run.mirror.summary() if run.mirror is not None else None,
        "timing": {"control_rate_hz": m.controller.rate, "speed_factor": run.opt.speed,
                   "overruns": run.overruns,
                   "tick_jitter_ms_p50": float(np.percentile(jit, 50)),
                   "tick_jitter_ms_p99": float(np.percentile(jit, 99)),
                   "mission_ticks": len(run.jitter_ms),
                   "station_lag_ms_p50": float(np.percentile(lag, 50)),
                   "station_lag_ms_p95": float(np.percentile(lag, 95)),
                   "setpoint_rate_hz": sp_rate},
        "emulator": run.fleet.stats() if run.fleet is not None else None,
    }
    if run.network_count > 1:
        sizes = np.bincount([split_vehicle_id(s)[0] for s in run.sysids],
                            minlength=run.network_count)
        summary["networks"] = [
            {"network": k, "vehicles": int(sizes[k]),
             "connections": list(run.groups[k]) if run.groups else None}
            for k in range(run.network_count)]
    rec.write_summary(summary)
    rec.close()
    if len(arrays["t"]):
        try:
            write_run_mcap(rec.dir)
        except Exception as e:  # a second view of the data, which is already safe
            print(f"swarm: flight.mcap not written: {e}", file=sys.stderr)
    if run.opt.plots and m.recording.plots and len(arrays["t"]) > 1:
        try:
            plot.run_figures(rec.dir, arrays["t"], pos, arrays["slots"], arrays["active"],
                             m.obstacle_set(), arrays["solver_ms"], m.vehicles.radius,
                             title=f"{m.name} ({run.method})",
                             raw_pos=None if run.fleet is not None else arrays["pos"])
        except Exception as e:  # figures are a convenience; the data is already safe
            print(f"swarm: figures not written: {e}", file=sys.stderr)
    return summary


def _ms(x: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(x, q)) * 1e3, 3) if x.size else None


def _flown(arrays: dict[str, np.ndarray], key: str, i: int | None = None) -> np.ndarray:
    """The values of ``key`` at the mission ticks the vehicle (all vehicles: ``i`` None)
    flew in the formation, finite only, [s]."""
    a, act = arrays[key], arrays["active"]
    if i is not None:
        a, act = a[:, i], act[:, i]
    x = a[act]
    return x[np.isfinite(x)]


def vehicle_latency(run: SwarmRun, arrays: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    """``vehicles[i].latency`` of summary.json (see the module notes)."""
    lk = run.station.links.get(run.sysids[i]) if run.station is not None else None
    ts = lk.timesync.stats() if lk is not None else {}
    age, up = _flown(arrays, "age", i), _flown(arrays, "uplink", i)
    rtt_window = ts.get("rtt_ms_window")
    link_uplink = None if rtt_window is None else round(rtt_window / 2, 3)
    uplink = _ms(up, 50) if up.size else link_uplink
    rtt = {k: (None if ts.get(f"rtt_ms_{k}") is None else round(ts[f"rtt_ms_{k}"], 3))
           for k in ("min", "p50", "p95")}
    return {"timesync": bool(ts.get("timesync", False)), "samples": ts.get("samples", 0),
            "requests": ts.get("requests", 0), "lost": ts.get("lost", 0),
            "rtt_ms": rtt, "uplink_ms": uplink, "link_uplink_ms": link_uplink,
            "age_ms": {"p50": _ms(age, 50), "p95": _ms(age, 95)}, "ticks": int(age.size),
            "clock_offset_s": ts.get("offset_s"), "clock_rate": ts.get("clock_rate")}


def vehicle_estimate(run: SwarmRun, arrays: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    """``vehicles[i].estimate`` of summary.json (see the module notes)."""
    lk = run.station.links.get(run.sysids[i]) if run.station is not None else None
    t = lk.telemetry if lk is not None else None
    acc = _flown(arrays, "accuracy", i)
    extra = reported_accuracy_margin(run.mission, acc)

    def stat(x: np.ndarray) -> dict[str, float | None]:
        return {"p50": round(float(np.median(x)), 4) if x.size else None,
                "max": round(float(x.max()), 4) if x.size else None}

    def last(x: float | None) -> float | None:
        return round(x, 4) if x is not None and np.isfinite(x) else None

    return {"reported": bool(t is not None and np.isfinite(t.horizontal_accuracy)),
            "horizontal_accuracy_m": {**stat(acc),
                                      "last": last(t.horizontal_accuracy if t else None)},
            "vertical_accuracy_m": last(t.vertical_accuracy if t else None),
            "margin_m": stat(extra)}


def _fleet_latency(run: SwarmRun, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    links = [run.station.links.get(s) for s in run.sysids] if run.station is not None else []
    rtts = np.concatenate([np.asarray(lk.timesync.rtts, dtype=float) for lk in links
                           if lk is not None] or [np.zeros(0)])
    age, up = _flown(arrays, "age"), _flown(arrays, "uplink")
    without = [s for s, lk in zip(run.sysids, links, strict=False)
               if lk is None or not lk.timesync.answered]
    return {"timesync": len(run.sysids) - len(without), "vehicles": len(run.sysids),
            "without_timesync": without,
            "rtt_ms": {"min": _ms(rtts, 0), "p50": _ms(rtts, 50), "p95": _ms(rtts, 95)},
            "uplink_ms": {"p50": _ms(up, 50), "max": _ms(up, 100)},
            "age_ms": {"p50": _ms(age, 50), "p95": _ms(age, 95)}, "ticks": int(age.size)}


def vehicle_fields(run: SwarmRun, vid: int) -> dict[str, Any]:
    """How summary.json names a vehicle: ``sysid`` on one network; on several, its
    ``vehicle`` id (unique), ``name`` (as the run's messages and ``swarm placement`` name
    it: the system id on network 0, NETWORK:SYSID on the others), ``network`` and
    ``sysid`` there."""
    if run.network_count == 1:
        return {"sysid": vid}
    net, sysid = split_vehicle_id(vid)
    return {"vehicle": vid, "name": vehicle_name(vid), "network": net, "sysid": sysid}


def _vehicles(run: SwarmRun, arrays: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    out = []
    pos = run.positions() if run.view is not None else np.full((run.n, 3), np.nan)
    for i, s in enumerate(run.sysids):
        lk = run.station.links.get(s) if run.station is not None else None
        t = lk.telemetry if lk is not None else None
        d = run.departures.get(s)
        out.append({
            **vehicle_fields(run, s),
            "status": Status(run.status[i]).name.lower(),
            "left_formation": None if d is None else {"t": round(d.t, 3), "why": d.why,
                                                      "action": d.command},
            "mode": t.mode if t else None,
            "armed": t.armed if t else None,
            "landed": t.landed if t else None,
            "position": (np.round(pos[i], 3).tolist()
                         if t is not None and np.all(np.isfinite(pos[i])) else None),
            "battery": t.battery_remaining if t else None,
            "messages": lk.counters.rx_messages if lk else 0,
            "rejected": (run.transport.rejected_by(s) if run.signing is not None
                         and run.transport is not None else None),
            "latency": vehicle_latency(run, arrays, i),
            "estimate": vehicle_estimate(run, arrays, i),
            "velocity_pid": velocity_pid(lk),
        })
    return out
