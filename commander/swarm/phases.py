"""The phases before and after the mission loop, each with a timeout and a report that
names the vehicle (by system id) and, where PX4 said why, PX4's own words.

    connect -> preflight -> arm -> takeoff -> offboard -> (mission loop) -> land

What real PX4 does that these phases allow for (and the bundled emulator reproduces):

- arming is refused as *temporarily rejected* while the estimator settles after boot:
  preflight waits for PX4's pre-arm check (SYS_STATUS) and arming is retried;
- the armed flag shows with the next heartbeat, up to a second after the ACK;
- **home moves at arming** (PX4 resets it to where the vehicle stands, and its ground
  altitude estimate drifts by tenths of a metre to metres): the mission frame's heights are
  re-anchored on the home reported after arming, and the takeoff altitude is computed from
  that same home, so the two agree;
- the motors spool up and the takeoff ramps its climb speed before the vehicle lifts;
- the land detector takes seconds to tens of seconds to report the landing after
  touchdown, and PX4 disarms COM_DISARM_LAND after that;
- the velocity loop is a PID tuned by parameters (MPC_XY_VEL_P_ACC ... MPC_Z_VEL_D_ACC)
  that may differ from PX4's defaults and from what the mission models: preflight reads
  them from every vehicle (PARAM_REQUEST_READ) and says so.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from ..dialect import GeoPoint, mavlink, ned_to_geo
from ..dialect.px4 import VELOCITY_PID, param_field
from ..link.frames import origin_offset
from ..link.ids import vehicle_ranges
from ..link.protocol import (
    CommandError,
    CommandTemporarilyRejected,
    PendingCommand,
    VehicleLink,
    vehicle_list,
    vehicle_name,
)
from ..tick import reported_accuracy_margin

if TYPE_CHECKING:
    from .run import SwarmRun

LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
HOME_ID = mavlink.MAVLINK_MSG_ID_HOME_POSITION
ORIGIN_ID = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
ESTIMATOR_ID = mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS
ESTIMATOR_RATE = 1.0
"""[Hz] ESTIMATOR_STATUS asked of every vehicle (PX4's onboard-link default)."""
LEAN_STREAMS = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.0,
                mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.0,
                mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.0,
                HOME_ID: 0.0, ORIGIN_ID: 0.0,
                mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
                mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
                mavlink.MAVLINK_MSG_ID_TIMESYNC: 0.0}
"""Stream rates [Hz] a large fleet is asked for (``SwarmRun.lean``; 0 = stop): nothing of
the commander reads the first three (the battery comes from SYS_STATUS), and at 1,000
vehicles they were 22,000 of the 45,000 messages a second the ground station decoded; the
home position and the frame origin it asks for when it builds the frame (``connect``,
``fresh_origins``), so their streams are messages for nothing (PX4 v1.15's onboard link:
0.5 and 1 Hz); the landed state and the system status at 1 Hz (PX4's onboard link: 5 Hz
each, the emulator 2 and 1 Hz): a landing or a pre-arm change is seen up to a second
later, and 1,000 vehicles send 9,000 messages a second fewer than at PX4's rates; and
the vehicle's own TIMESYNC requests stopped (PX4's onboard link: 10 Hz, each answered: at
1,000 vehicles 10,000 requests and 10,000 answers a second). The commander's clock estimate
comes from its own requests, which the vehicle still answers (PX4 answers every request
whatever its stream's rate). PX4 uses its own estimate to convert the timestamps of
incoming sensor data (vision, odometry), which this commander does not send."""
PID_PARAMS = tuple(VELOCITY_PID)
"""PX4's velocity-PID parameters, read from every vehicle before flight."""
PARAM_TIMEOUT = 2.0
"""[s, commander time] for all of them to answer, re-asks included; the flight does not
wait longer."""
PARAM_TRIES = 3
"""Times the missing parameters are asked for within ``PARAM_TIMEOUT``."""
PARAM_RTOL = 1e-3
"""Relative difference of a vehicle's gain from the mission's belief that is reported."""
RUN_PREARM_CHECKS = mavlink.MAV_CMD_RUN_PREARM_CHECKS
WARNING = mavlink.MAV_SEVERITY_WARNING
"""PX4 reports refusals at this severity or above."""
DISARM_AFTER_LANDED = 5.0
"""[s] a vehicle detected landed but still armed after this long is disarmed by the ground
(PX4 itself disarms COM_DISARM_LAND = 2 s after the detection)."""
DESCENT_SPEED = 0.5
"""[m/s] assumed descent speed when budgeting a landing (PX4: MPC_LAND_SPEED 0.7)."""
PACED_WAIT_MAX = 60.0
"""[s] a phase waits at most this much longer than its timeout for answers held back by
the station's window (``SwarmRun.wait``): 16,000 connect requests of a thousand vehicles
through a link that answers 500 a second take 32 s."""


class PhaseFailed(Exception):
    def __init__(self, phase: str, reason: str):
        self.phase = phase
        self.reason = reason
        super().__init__(f"{phase}: {reason}")


def pacing_said(run: SwarmRun) -> str:
    """The station's window in a few words, for a phase that failed on slow answers."""
    p = run.station.pacer if run.station is not None else None
    if p is None:
        return "requests unpaced"
    rtt = "none measured" if p.srtt is None else f"{p.srtt:.1f} s"
    return (f"round trip {rtt}, window {p.window:.0f} requests, "
            f"{len(p.waiting) + len(p.waiting_low)} waiting")


def px4_says(lk: VehicleLink, t0: float) -> str:
    """PX4's latest warning (or worse) since ``t0``, as `` (PX4: "...")``, or ''."""
    texts = lk.telemetry.messages_since(t0, WARNING)
    return f' (PX4: "{texts[-1]}")' if texts else ""


def refusal(lk: VehicleLink, err: CommandError, t0: float) -> str:
    """The refusal with PX4's reason, e.g. 'vehicle 2: COMPONENT_ARM_DISARM refused:
    TEMPORARILY_REJECTED (PX4: "Arming denied: ...")'."""
    return f"{err}{px4_says(lk, t0)}"


def refusals(pairs: Iterable[tuple[VehicleLink, CommandError]], t0: float,
             suffix: str = "") -> str:
    """The refusals of several vehicles, one line per distinct reason (PX4's text
    included), the vehicles as ranges: 'vehicle(s) [1..250, 1:1..1:250]:
    COMPONENT_ARM_DISARM not acknowledged after 5 tries'; a reason only one vehicle gave
    reads as ``refusal`` does. A thousand vehicles refusing alike make one readable
    reason, not a thousand."""
    groups: dict[str, list[tuple[VehicleLink, CommandError]]] = {}
    for lk, err in pairs:
        groups.setdefault(f"{err.detail}{px4_says(lk, t0)}{suffix}", []).append((lk, err))
    out = []
    for text, members in groups.items():
        if len(members) == 1:
            lk, err = members[0]
            out.append(f"{refusal(lk, err, t0)}{suffix}")
        else:
            out.append(f"vehicle(s) {vehicle_ranges(lk.sysid for lk, _ in members)}: {text}")
    return "; ".join(out)


# --- connect ---------------------------------------------------------------------------

async def connect(run: SwarmRun) -> None:
    run.phase = "connect"
    st = run.station
    assert st is not None and run.transport is not None

    def heard() -> int:
        return sum(1 for s in run.sysids
                   if s in st.links and st.links[s].telemetry.t_heartbeat > -math.inf)

    ok = await run.wait(lambda: heard() == run.n, run.opt.connect_timeout, "connect",
                        lambda: (heard(), run.n))
    if not ok:
        missing = [s for s in run.sysids if s not in st.links
                   or st.links[s].telemetry.t_heartbeat == -math.inf]
        raise PhaseFailed("connect", f"no heartbeat from system id(s) {missing} within "
                          f"{run.opt.connect_timeout:g} s on "
                          f"{', '.join(str(e) for e in run.transport.endpoints)}")
    run.event("connect", f"all {run.n} vehicles heard")
    # Frame origins: ask for HOME_POSITION / GPS_GLOBAL_ORIGIN rather than wait for streams.
    now = run.now()
    for lk in run.links():
        if lk.telemetry.home_local is None:
            lk.request_message(HOME_ID, now)
        if run.lean:
            # One SET_MESSAGE_INTERVAL in flight per vehicle: each waits for the one before
            # (its ACK or its last retry), and each is retried on its own. What was asked
            # when the vehicle was first heard (SwarmRun._ask_lean) is asked again only if
            # refused or unanswered: at 1,000 vehicles each command is a datagram each way.
            asked = run.lean_asked(lk.sysid)
            for msg_id, hz in {LPN_ID: run.position_rate(), **LEAN_STREAMS}.items():
                if msg_id not in asked:
                    lk.set_message_interval(msg_id, hz, now)
        else:
            lk.set_message_interval(LPN_ID, run.position_rate(), now)
        lk.set_message_interval(ESTIMATOR_ID, ESTIMATOR_RATE, now)
    # Asked after every vehicle's commands, so that in the station's window
    # (commander.link.pacing) they do not wait behind a thousand vehicles' parameters.
    for lk in run.links():
        lk.request_params(PID_PARAMS, now)  # answered while preflight waits for PX4
    run.transport.flush()
    ok = await run.wait(lambda: all(lk.telemetry.frame_origin() is not None
                                    and math.isfinite(lk.telemetry.t_position)
                                    for lk in run.links()), 5.0, "connect", paced=True)
    if not ok:
        bad = [lk.sysid for lk in run.links() if lk.telemetry.frame_origin() is None
               or not math.isfinite(lk.telemetry.t_position)]
        raise PhaseFailed("connect", f"vehicle(s) {vehicle_list(bad)} sent no home position or "
                          "local position within 5 s")
    # Provisional: before PX4's estimator has a global position its home is the raw GPS
    # fix with a local position of 0 (PX4 v1.15 SIH), so the frame is built again once
    # the vehicles are ready, and again from the home PX4 sets at arming.
    build_frame(run, warn=False)


async def fresh_origins(run: SwarmRun, since: float, phase: str) -> bool:
    """Ask every vehicle for HOME_POSITION and GPS_GLOBAL_ORIGIN again and wait until each
    has sent a home position newer than ``since``; the old origin is forgotten, so the
    frame uses what the estimator says now. False if some vehicle did not answer."""
    assert run.transport is not None
    now = run.now()
    for lk in run.links():
        lk.telemetry.origin = None
        lk.request_message(HOME_ID, now)
        lk.request_message(ORIGIN_ID, now)
    run.transport.flush()
    return await run.wait(lambda: all(lk.telemetry.t_home > since for lk in run.links()),
                          3.0, phase, paced=True)


def build_frame(run: SwarmRun, warn: bool = True) -> None:
    """Mission-frame offsets of every vehicle's local frame (DESIGN 4)."""
    ref = run.reference() if run.mission.origin is not None or run.fleet else None
    origins = [lk.telemetry.frame_origin() for lk in run.links()]
    if ref is None:
        # No anchor given: the frame sits where vehicle 1's home is at its layout spot.
        home0 = run.links()[0].telemetry.home_geo
        layout0 = run.mission.initial_positions()[0]
        lat, lon, _ = ned_to_geo(np.array([-layout0[0], -layout0[1], 0.0]), home0)
        ref = GeoPoint(float(lat), float(lon), home0.alt)
    run.ref = ref
    run.offsets = np.array([origin_offset(o, z, ref) for o, z in origins])
    pos = run.positions()
    layout = run.mission.initial_positions()
    dev = np.linalg.norm(pos[:, :2] - layout[:, :2], axis=1)
    far = np.flatnonzero(dev > 1.0)
    if far.size and warn:
        run.event("warning", "vehicles far from their layout positions: " + ", ".join(
            f"{run.sysids[i]} ({dev[i]:.1f} m)" for i in far))


def estimate_check(run: SwarmRun) -> None:
    """Say which vehicles report no estimator accuracy, and which report one worse than
    the mission assumed, with what that costs the formation (its closest slots against
    the distance the safety filter will keep)."""
    assert run.view is not None
    m = run.mission
    acc = run.view.horizontal_accuracy
    sigma = m.simulation.pos_noise
    silent = [run.sysids[i] for i in np.flatnonzero(~np.isfinite(acc))]
    if silent:
        run.event("warning", f"vehicle(s) {vehicle_list(silent)} report no estimator accuracy "
                  f"(ESTIMATOR_STATUS): their safety margins assume the mission's "
                  f"simulation.pos_noise ({sigma:g} m per axis)", sysids=silent)
    extra = reported_accuracy_margin(m, acc)
    poor = np.flatnonzero(extra > 0.005)
    if poor.size == 0:
        return
    names = ", ".join(f"{vehicle_name(run.sysids[i])} (+-{acc[i]:.2f} m)" for i in poor)
    worst = np.sort(extra)[-2:].sum() if run.n > 1 else 0.0
    keep = max(m.controller_params().min_separation, 2.0 * m.vehicles.radius + worst)
    closest = m.closest_slots()
    text = (f"vehicle(s) {names}: the autopilot reports its position good to that (1 sigma, "
            f"horizontal), worse than the mission's simulation.pos_noise ({sigma:g} m per "
            f"axis); the safety filter widens their distances by up to {extra.max():.2f} m "
            f"and keeps at least {keep:.2f} m between the two least accurate")
    if keep > closest:
        text += (f", more than the {closest:.2f} m between the formation's closest slots: "
                 "where they meet, separation wins and the formation will not close")
    run.event("warning", text, sysids=[run.sysids[i] for i in poor],
              accuracy_m=[round(float(acc[i]), 3) for i in poor], keep_m=round(keep, 3))


async def read_velocity_pid(run: SwarmRun) -> None:
    """Have every vehicle's velocity-PID parameters (asked for at connect): ask again for
    what is missing, ``PARAM_TRIES`` times, and go on without what still is. Each round
    waits until its reads are answered or given up (a read waits for its answer as long
    as the link's round trips say, ``VehicleLink.request_params``), at most
    ``PARAM_TIMEOUT / PARAM_TRIES`` or that wait, if longer, of the vehicles' time: time
    the reads wait in the station's window (``commander.link.pacing``) is not counted,
    so a slow fleet's parameters are read late, not missed; all rounds together end
    within ``PARAM_TIMEOUT + PACED_WAIT_MAX``."""
    assert run.transport is not None

    def missing() -> list[VehicleLink]:
        return [lk for lk in run.links() if lk.missing_params(PID_PARAMS)]

    def settled() -> bool:
        return not any(lk.params_reading(PID_PARAMS) for lk in missing())

    until = run.now() + PARAM_TIMEOUT + PACED_WAIT_MAX  # all rounds together
    for _ in range(PARAM_TRIES):
        if not missing() or run.now() >= until:
            return
        now = run.now()
        for lk in missing():
            lk.request_params(lk.missing_params(PID_PARAMS), now)
        run.transport.flush()
        pacer = run.station.pacer if run.station is not None else None
        wait = PARAM_TIMEOUT / PARAM_TRIES
        if pacer is not None:  # as long as one read may wait for its answer, at least
            wait = max(wait, pacer.rto(wait))
        await run.wait(settled, wait, "preflight", paced=True, params=True, until=until)


def velocity_pid(lk: VehicleLink | None) -> dict[str, float | None] | None:
    """The vehicle's velocity-PID parameters as it reported them, name -> value (None for
    one it did not send), or None if it sent none. Values are PARAM_VALUE's float32,
    given to 7 significant digits (1.8, not 1.7999999523)."""
    got = lk.telemetry.params if lk is not None else {}
    if not any(n in got for n in PID_PARAMS):
        return None
    return {n: float(f"{got[n]:.7g}") if n in got else None for n in PID_PARAMS}


def _gains(values: dict[str, float | None]) -> str:
    return ", ".join(f"{name} {values[name]:g}" for name in PID_PARAMS)


def velocity_pid_check(run: SwarmRun, waited: float = PARAM_TIMEOUT) -> None:
    """Say which vehicles did not tell their velocity-PID gains, and how the others' gains
    compare with what the mission models: with ``controller.vehicle_model: px4``, which
    vehicles fly other gains than its beliefs (``controller.xy_vel_p_acc`` ...); with
    ``lag``, that they fly PX4's PID, which ``px4`` would model."""
    cp = run.mission.controller_params()
    read = {lk.sysid: pid for lk in run.links()
            if (pid := velocity_pid(lk)) is not None and None not in pid.values()}
    silent = [s for s in run.sysids if s not in read]
    if silent:
        run.event("preflight", f"vehicle(s) {vehicle_list(silent)} did not send their velocity PID "
                  f"parameters ({', '.join(PID_PARAMS)}) within {waited:.3g} s; flying "
                  "on without them", sysids=silent)
    if not read:
        return
    if cp.vehicle_model == "lag":
        groups: dict[str, list[int]] = {}
        for s, values in read.items():
            groups.setdefault(_gains(values), []).append(s)
        said = "; ".join(f"vehicle(s) {vehicle_list(ids)}: {g}" for g, ids in groups.items())
        run.event("preflight", f"the vehicles report PX4's velocity PID ({said}); the mission "
                  "models a first-order lag (controller.vehicle_model: lag): "
                  "controller.vehicle_model: px4, with controller.xy_vel_p_acc ... "
                  "z_vel_d_acc set to these gains, would model it", velocity_pid=read)
        return
    belief = {n: float(getattr(cp, param_field(n))) for n in PID_PARAMS}
    off: dict[str, dict[int, float]] = {}
    for s, values in read.items():
        for n in PID_PARAMS:
            v, b = values[n], belief[n]
            if abs(v - b) > PARAM_RTOL * max(abs(v), abs(b)):
                off.setdefault(n, {})[s] = v
    if not off:
        run.event("preflight", f"vehicle(s) {vehicle_list(sorted(read))} fly the velocity "
                  f"PID gains the mission models (controller.vehicle_model: px4; {_gains(belief)})")
        return
    parts = []
    for n, by in off.items():
        by_value: dict[float, list[int]] = {}
        for s, v in by.items():
            by_value.setdefault(v, []).append(s)
        flown = ", ".join(f"{v:g} on vehicle(s) {ids}" for v, ids in by_value.items())
        parts.append(f"{n} {flown}, the mission's controller.{param_field(n)} "
                     f"{belief[n]:g}")
    bad = sorted({s for by in off.values() for s in by})
    run.event("warning", f"vehicle(s) {vehicle_list(bad)} fly other velocity PID gains "
              f"than the mission models (controller.vehicle_model: px4): {'; '.join(parts)}; "
              "the prediction and the safety filter assume the mission's: set "
              f"{', '.join(f'controller.{param_field(n)}' for n in off)} to what the "
              "vehicles fly", sysids=bad,
              params={n: {"mission": belief[n], "vehicles": {str(s): v for s, v in by.items()}}
                      for n, by in off.items()})


# --- preflight -------------------------------------------------------------------------

async def preflight(run: SwarmRun) -> None:
    run.phase = "preflight"
    now = run.now()
    thr = run.mission.safety.low_battery.threshold
    silent: list[int] = []
    airborne: dict[int, list[int]] = {}
    battery: list[str] = []
    for lk in run.links():
        t = lk.telemetry
        if now - t.t_position > run.mission.safety.stale_timeout:
            silent.append(lk.sysid)
        if not t.landed:
            airborne.setdefault(t.landed_state, []).append(lk.sysid)
        if math.isfinite(t.battery_remaining) and t.battery_remaining <= thr:
            battery.append(f"vehicle {vehicle_name(lk.sysid)}: battery "
                           f"{t.battery_remaining:.0%} at or below the {thr:.0%} threshold")
    # One line per kind of problem, the vehicles as ranges: a thousand vehicles that all
    # miss their position make one readable reason, not a thousand.
    problems = []
    if silent:
        problems.append(f"no recent position from {len(silent)} of {run.n} vehicle(s) "
                        f"{vehicle_ranges(silent)}")
    for state, vids in sorted(airborne.items()):
        problems.append(f"not on the ground (landed state {state}): vehicle(s) "
                        f"{vehicle_ranges(vids)}")
    problems += battery
    if problems:
        raise PhaseFailed("preflight", "; ".join(problems))
    # PX4 refuses to arm while its pre-arm checks fail (estimator settling after boot; on
    # PX4 v1.15 SIH SITL for 31-39 s after launch): wait for them, as a pilot waits for
    # "ready to fly". SYS_STATUS (1 Hz) says so; give it a moment to arrive.
    t0 = run.now()
    timeout = run.mission.safety.arm_timeout
    await run.wait(lambda: all(lk.telemetry.sensors is not None for lk in run.links()), 3.0,
                   "preflight")

    def unready() -> list[VehicleLink]:
        return [lk for lk in run.links() if lk.telemetry.prearm_ok is False]

    if unready():
        run.event("preflight", f"waiting for PX4's pre-arm checks of vehicle(s) "
                  f"{[lk.sysid for lk in unready()]}")
    if not await run.wait(lambda: not unready(), timeout, "preflight",
                          lambda: (run.n - len(unready()), run.n)):
        # Ask PX4 why (MAV_CMD_RUN_PREARM_CHECKS makes it report its failing checks).
        t_ask = run.now()
        await run.transport.run_all([lk.command(RUN_PREARM_CHECKS, now=t_ask)
                                     for lk in unready()])
        await run.wait(lambda: all(lk.telemetry.messages_since(t_ask, WARNING)
                                   for lk in unready()), 1.0, "preflight")
        raise PhaseFailed("preflight", "; ".join(
            f"vehicle {vehicle_name(lk.sysid)}: pre-arm checks failing after {timeout:g} s"
            f"{px4_says(lk, t0 - 5.0)}" for lk in unready()))
    # The estimators are good now: place the vehicles in the mission frame and say if one
    # stands far from where the layout wants it (before anything is armed).
    t1 = run.now()
    if not await fresh_origins(run, t1, "preflight"):
        run.event("warning", "vehicle(s) " + str([lk.sysid for lk in run.links()
                                                  if lk.telemetry.t_home <= t1])
                  + " sent no fresh home position; the frame uses the one heard before")
    build_frame(run)
    estimate_check(run)
    t_pid = run.now()
    await read_velocity_pid(run)
    velocity_pid_check(run, max(PARAM_TIMEOUT, run.now() - t_pid))
    run.event("preflight", "all vehicles ready")


# --- arm and take off ------------------------------------------------------------------

async def arm(run: SwarmRun) -> None:
    """Arm every vehicle; 'temporarily rejected' is retried until ``safety.arm_timeout``.

    PX4 disarms a vehicle that does not take off within COM_DISARM_PRFLT (10 s) of arming:
    a fleet slow to answer (its commands paced, ``commander.link.pacing``) can see its
    first vehicles disarm before its last are armed. Those are armed again, once each,
    within the same ``safety.arm_timeout``, and said so; one disarmed a second time fails
    the phase (that may be a person disarming it)."""
    assert run.transport is not None
    run.phase = "arm"
    t0 = run.now()
    deadline = t0 + run.mission.safety.arm_timeout
    todo = run.links()
    said: set[int] = set()
    seen_armed: set[int] = set()
    rearmed: set[int] = set()

    def look() -> None:
        run.take_link_events()  # armed_at: also a vehicle armed and disarmed since
        seen_armed.update(s for s, t in run.armed_at.items() if t >= t0)
        seen_armed.update(lk.sysid for lk in run.links() if lk.telemetry.armed)

    while todo:
        now = run.now()
        pcs = [lk.arm(now) for lk in todo]
        try:
            # Bounded by the phase's own time: a fleet answering so slowly that its arm
            # commands are still being paced at arm_timeout fails (and is disarmed).
            res = await asyncio.wait_for(run.transport.run_all(pcs),
                                         max(0.0, deadline - now) / run.opt.speed)
        except TimeoutError:
            late = [pc.sysid for pc in pcs if not pc.done]
            raise PhaseFailed("arm", f"vehicle(s) {vehicle_list(late)} had not answered the arm "
                              f"command after {run.mission.safety.arm_timeout:g} s (of "
                              f"{run.n}; the vehicles answer too slowly: "
                              f"{pacing_said(run)})") from None
        look()
        again, hard = [], []
        for lk in todo:
            err = res.get(lk.sysid)
            if err is None:
                continue
            (again if isinstance(err, CommandTemporarilyRejected) else hard).append((lk, err))
        if hard:
            raise PhaseFailed("arm", refusals(hard, t0))
        for lk, e in again:
            if lk.sysid not in said:
                said.add(lk.sysid)
                run.event("arm", f"{refusal(lk, e, t0)}; retrying", sysid=lk.sysid)
        accepted = [lk for lk in todo if res.get(lk.sysid) is None]
        # PX4 shows the armed flag with the next heartbeat (up to ~1 s after the ACK);
        # one that showed it and was disarmed since counts as shown (it lapsed).
        def shown(accepted: list[VehicleLink] = accepted) -> bool:
            look()
            return all(lk.sysid in seen_armed for lk in accepted)

        await run.wait(shown, 3.0, "arm")
        never = [lk.sysid for lk in accepted if lk.sysid not in seen_armed]
        if never:
            raise PhaseFailed("arm", f"vehicle(s) {vehicle_list(never)} acknowledged but never "
                              "reported armed"
                              + "".join(px4_says(lk, t0) for lk in run.links()
                                        if lk.sysid in never))
        lapsed = [lk for lk in run.links()
                  if lk.sysid in seen_armed and not lk.telemetry.armed]
        twice = [lk.sysid for lk in lapsed if lk.sysid in rearmed]
        if twice:
            raise PhaseFailed("arm", f"vehicle(s) {vehicle_list(twice)} disarmed again after "
                              "being armed twice (PX4's auto-disarm without takeoff, "
                              "COM_DISARM_PRFLT, or someone disarming them): not armed a "
                              "third time" + "".join(px4_says(lk, t0) for lk in lapsed
                                                     if lk.sysid in twice))
        if lapsed:
            rearmed.update(lk.sysid for lk in lapsed)
            seen_armed.difference_update(lk.sysid for lk in lapsed)
            run.event("arm", f"vehicle(s) {vehicle_list([lk.sysid for lk in lapsed])} "
                      "disarmed by PX4 before the whole fleet was armed (no takeoff within "
                      "COM_DISARM_PRFLT); arming them again",
                      sysids=[lk.sysid for lk in lapsed])
        todo = [lk for lk, _ in again] + lapsed
        if todo and run.now() >= deadline:
            if again:
                raise PhaseFailed("arm", refusals(
                    again, t0, f" for {run.mission.safety.arm_timeout:g} s"))
            raise PhaseFailed("arm", f"vehicle(s) {vehicle_list([lk.sysid for lk in lapsed])} "
                              "disarmed by PX4 (no takeoff within COM_DISARM_PRFLT) while "
                              "the fleet was being armed, for "
                              f"{run.mission.safety.arm_timeout:g} s: the vehicles answer "
                              "too slowly to arm them all within PX4's auto-disarm time")
        if again and not lapsed:
            await run.wait(lambda: False, 0.5, "arm")
    run.event("arm", "all vehicles armed"
              + (f" ({len(rearmed)} armed again after PX4 disarmed them)" if rearmed else ""))


async def refresh_home(run: SwarmRun, since: float) -> None:
    """Rebuild the frame on the home PX4 set at arming.

    PX4 moves home to the vehicle's current estimate when it arms; the estimator's ground
    altitude is not 0 (it drifts after boot: 0.27-0.92 m seen on PX4 v1.15 SIH), so the
    home height changes by tenths of a metre. The takeoff altitude and the frame's heights
    must both refer to this new home, or the takeoff check fails by that much.
    """
    before = run.offsets[:, 2].copy()
    if not await fresh_origins(run, since, "arm"):
        stale = [lk.sysid for lk in run.links() if lk.telemetry.t_home <= since]
        run.event("warning", f"vehicle(s) {vehicle_list(stale)} sent no home position after "
                  "arming; their heights stay relative to the home heard before")
    build_frame(run, warn=False)
    moved = [f"{vehicle_name(run.sysids[i])} ({d:+.2f} m)"
             for i, d in enumerate(run.offsets[:, 2] - before) if abs(d) > 0.05]
    if moved:
        run.event("arm", "home moved at arming, heights re-anchored: " + ", ".join(moved))


async def takeoff(run: SwarmRun) -> None:
    assert run.transport is not None
    run.phase = "takeoff"
    alt = run.altitude()
    t0 = run.now()
    pcs = [lk.takeoff(t0, lk.telemetry.home_geo.alt + alt) for lk in run.links()]
    res = await run.transport.run_all(pcs)
    bad = [(run.station.link(s), e) for s, e in res.items() if e is not None]
    if bad:
        raise PhaseFailed("takeoff", refusals(bad, t0))

    def up() -> np.ndarray:
        return np.abs(-run.positions()[:, 2] - alt) < 0.25

    # Spool-up (~1 s) and PX4's takeoff speed ramp (~3 s) come before the climb.
    timeout = alt / DESCENT_SPEED + 15.0
    if not await run.wait(lambda: bool(up().all()), timeout, "takeoff",
                          lambda: (int(up().sum()), run.n)):
        h = -run.positions()[:, 2]
        low = [f"{vehicle_name(run.sysids[i])} at {h[i]:.2f} m" for i in np.flatnonzero(~up())]
        raise PhaseFailed("takeoff", f"vehicle(s) {', '.join(low)} did not reach {alt:g} m "
                          f"(+-0.25 m) within {timeout:g} s")
    run.event("takeoff", f"all vehicles at {alt:g} m")


async def start_offboard(run: SwarmRun) -> None:
    assert run.transport is not None
    run.phase = "offboard"
    now = run.now()
    for lk in run.links():
        lk.set_velocity((0.0, 0.0, 0.0), now)
    run.transport.flush()
    # PX4 refuses OFFBOARD unless setpoints are already streaming.
    t_start = run.now()
    await run.wait(lambda: run.now() - t_start >= 0.5, 1.0, "offboard")
    now = run.now()
    res = await run.transport.run_all([lk.set_mode("OFFBOARD", now) for lk in run.links()])
    bad = [(run.station.link(s), e) for s, e in res.items() if e is not None]
    if bad:
        raise PhaseFailed("offboard", refusals(bad, now))
    if not await run.wait(lambda: all(lk.telemetry.mode == "OFFBOARD"
                                      for lk in run.links()), 3.0, "offboard"):
        bad_ids = [lk.sysid for lk in run.links() if lk.telemetry.mode != "OFFBOARD"]
        raise PhaseFailed("offboard", f"vehicle(s) {vehicle_list(bad_ids)} not in OFFBOARD")
    run.event("offboard", "all vehicles in OFFBOARD")


# --- land ------------------------------------------------------------------------------

def in_air(lk: VehicleLink) -> bool:
    t = lk.telemetry
    return t.armed and not t.landed


async def land(run: SwarmRun, links: list[VehicleLink], action: str = "land") -> None:
    """Bring ``links``' vehicles down, or hold them (``action``), and wait for the landing.

    LAND is sent once (the command protocol retries it until acknowledged) and only to
    vehicles in the air; one that is on the ground and still armed is disarmed (normally,
    never forced); one that is disarmed is left alone. Then the wait lasts for the descent
    plus ``safety.land_timeout`` for PX4's land detector, and a vehicle detected landed
    but still armed a few seconds later is disarmed.
    """
    assert run.transport is not None
    now = run.now()
    pcs: list[PendingCommand] = []
    airborne = [lk for lk in links if in_air(lk)]
    grounded = [lk for lk in links if lk.telemetry.armed and lk.telemetry.landed]
    for lk in links:
        lk.stop_stream()
    if action == "hold":
        pcs = [lk.set_mode("HOLD", now) for lk in airborne]
    else:
        pcs = [lk.land(now) for lk in airborne]
    pcs += [lk.disarm(now) for lk in grounded]
    run.transport.flush()
    if pcs:
        res = await run.transport.run_all(pcs)
        for s, e in res.items():
            if e is not None:
                run.event("error", refusal(run.station.link(s), e, now), sysid=s)
    if action == "hold" or not links:
        return
    # Landed since when: from the wait's start for a vehicle already down, else from PX4's
    # first ON_GROUND report after it (the link's LandedStateChanged, kept by the run).
    t_wait = run.now()
    run.take_link_events()
    landed_at = {lk.sysid: t_wait for lk in links if lk.telemetry.landed}
    disarm_sent: set[int] = set()

    def down() -> list[bool]:
        run.take_link_events()
        t = run.now()
        for lk in links:
            if lk.sysid not in landed_at:
                first = next((x for x in run.touchdowns[lk.sysid] if x >= t_wait), None)
                if first is not None:
                    landed_at[lk.sysid] = first
            if (lk.telemetry.armed and lk.sysid in landed_at and lk.sysid not in disarm_sent
                    and t - landed_at[lk.sysid] > DISARM_AFTER_LANDED):
                disarm_sent.add(lk.sysid)
                lk.disarm(t)
                run.transport.flush()
                run.event("land", f"vehicle {vehicle_name(lk.sysid)}: landed but still armed, "
                          "disarming",
                          sysid=lk.sysid)
        return [lk.telemetry.landed and not lk.telemetry.armed for lk in links]

    h = np.nanmax(np.abs(run.positions()[:, 2])) if run.n else 0.0
    timeout = float(np.nan_to_num(h)) / DESCENT_SPEED + run.mission.safety.land_timeout
    if not await run.wait(lambda: all(down()), timeout, "landing",
                          lambda: (sum(down()), len(links))):
        still = [lk for lk, d in zip(links, down(), strict=True) if not d]
        air = [lk.sysid for lk in still if not lk.telemetry.landed]
        armed = [lk.sysid for lk in still if lk.telemetry.landed]
        parts = []
        if air:
            parts.append(f"vehicle(s) {vehicle_list(air)} not detected landed")
        if armed:
            parts.append(f"vehicle(s) {vehicle_list(armed)} landed but still armed")
        run.event("warning", f"{' and '.join(parts)} after {timeout:.0f} s")
    else:
        run.event("landed", f"{len(links)} vehicle(s) landed and disarmed")
