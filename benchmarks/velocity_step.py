"""How one vehicle follows velocity steps: the same flight against PX4 SITL, a real vehicle
or the bundled emulator, and which model of the velocity loop explains it.

The script connects to one vehicle with pymavlink, waits until it is ready to arm, arms,
takes off (PX4's TAKEOFF), streams velocity setpoints (SET_POSITION_TARGET_LOCAL_NED,
velocity only) at 20 Hz, switches to OFFBOARD and flies a plan of steps; then lands. It
records every LOCAL_POSITION_NED (asked for at 50 Hz) and the setpoint in force. Printed:

- per step: the speed along the step 0.5 / 1 / 2 / 3 s after it, as a share of the step,
  and the time to 63 %;
- the speed 2 s after a stop command from cruise (PX4's integrator keeps the vehicle
  creeping: drag it does not cancel, unwound slowly);
- the rms difference between the recorded speed and the emulator's two models of the
  velocity loop (``sitl.physics``: the idealised lag, and PX4's PID with drag ``--drag``)
  flown on the recorded setpoints from the recorded speed at the start of OFFBOARD.

    .venv/bin/python benchmarks/velocity_step.py --connect udpin:127.0.0.1:14540 \\
        [--drag 1.0] [--json FILE]

Against the emulator: ``swarm sitl -n 1 --velocity-loop px4 --drag 1.0`` in another
terminal (or ``--velocity-loop lag``). Against PX4 SITL: one SIH instance
(``PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx``; its drag is SIH_KDV / SIH_MASS =
1.0 /s). Measured 2026-12-16 (README, "What PX4 SITL really did").
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sitl import physics as ph

RATE = 20.0
"""[Hz] setpoint rate."""
PLAN = ((3.0, (0.0, 0.0, 0.0)), (5.0, (1.0, 0.0, 0.0)), (5.0, (0.0, 0.0, 0.0)),
        (5.0, (0.0, 1.0, 0.0)), (5.0, (0.0, -1.0, 0.0)), (5.0, (0.0, 0.0, 0.0)))
"""(seconds, (vn, ve, vd)) of the OFFBOARD part [s, m/s]."""
TYPE_MASK_VELOCITY = 0b110111000111
"""SET_POSITION_TARGET_LOCAL_NED: velocity only (no position, acceleration, yaw)."""
OFFBOARD = 6
"""PX4 custom main mode OFFBOARD."""
SMOOTH_N = 11
"""Samples of the moving average the shares are read from (0.2 s at 50 Hz)."""


def fly(connect: str, takeoff_timeout: float = 120.0) -> dict:
    """Fly the plan; returns the record (times on this clock)."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(connect, source_system=255, source_component=190)
    if m.wait_heartbeat(timeout=30) is None:
        raise SystemExit(f"no heartbeat on {connect} within 30 s")
    sysid = m.target_system
    mav = mavutil.mavlink

    def command(cmd: int, *p: float) -> None:
        m.mav.command_long_send(sysid, 1, cmd, 0, *(list(p) + [0.0] * (7 - len(p))))

    def setpoint(v: tuple[float, float, float]) -> None:
        m.mav.set_position_target_local_ned_send(0, sysid, 1, mav.MAV_FRAME_LOCAL_NED,
                                                 TYPE_MASK_VELOCITY, 0, 0, 0, *v, 0, 0, 0,
                                                 0, 0)

    rec: list[tuple[float, float, float, float, float]] = []
    sp_log: list[tuple[float, float, float, float]] = []

    def drain() -> None:
        while (msg := m.recv_match(blocking=False)) is not None:
            if msg.get_type() == "LOCAL_POSITION_NED":
                rec.append((time.monotonic(), msg.vx, msg.vy, msg.vz, msg.z))

    command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20_000)  # LOCAL_POSITION_NED at 50 Hz
    t0 = time.monotonic()
    while time.monotonic() - t0 < takeoff_timeout:  # PX4's pre-arm checks
        msg = m.recv_match(type="SYS_STATUS", blocking=True, timeout=1)
        if msg and msg.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK:
            break
    else:
        raise SystemExit("the vehicle did not become ready to arm")
    command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30.0:  # climb and settle: 3 s with no vertical motion
        drain()
        if rec and rec[-1][0] - t0 > 8.0 and all(
                abs(r[3]) < 0.1 for r in rec if r[0] > rec[-1][0] - 3.0):
            break
        time.sleep(0.02)
    for _ in range(20):  # PX4 enters OFFBOARD only with setpoints already streaming
        setpoint((0.0, 0.0, 0.0))
        drain()
        time.sleep(1.0 / RATE)
    m.mav.command_long_send(sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                            mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, OFFBOARD, 0, 0, 0, 0, 0)
    start = time.monotonic()
    for seconds, v in PLAN:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            setpoint(v)
            sp_log.append((time.monotonic(), *v))
            drain()
            time.sleep(1.0 / RATE)
    command(mav.MAV_CMD_NAV_LAND)
    drain()
    return {"connect": connect, "offboard_start": start, "record": rec, "setpoints": sp_log}


def _setpoint_at(sp: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The setpoint in force at times t (zero-order hold), (T, 3)."""
    idx = np.searchsorted(sp[:, 0], t, side="right") - 1
    out = sp[np.clip(idx, 0, len(sp) - 1), 1:]
    out[idx < 0] = 0.0
    return out


def model_speeds(params: ph.PhysicsParams, t: np.ndarray, sp: np.ndarray, v0: np.ndarray,
                 ) -> np.ndarray:
    """The emulator's vehicle flown on the setpoints, speeds at t (T, 3)."""
    state = replace(ph.initial_state(np.array([[0.0, 0.0, -10.0]])), ground_z=np.zeros(1),
                    vel=v0.reshape(1, 3).copy())
    rng = np.random.default_rng(0)
    out = np.empty((t.size, 3))
    for k in range(t.size):
        if k:
            v = _setpoint_at(sp, np.array([t[k - 1]]))
            cmd = ph.Command(vel_sp=v.reshape(1, 3), pos_sp=np.full((1, 3), np.nan),
                             yaw_sp=np.full(1, np.nan), yaw_rate_sp=np.zeros(1),
                             motors_on=np.array([True]))
            state = ph.step(state, cmd, float(t[k] - t[k - 1]), params, rng)
        out[k] = state.vel[0]
    return out


def analyse(data: dict, drag: float) -> dict:
    rec = np.array(data["record"], dtype=float)
    sp = np.array(data["setpoints"], dtype=float)
    start = data["offboard_start"]
    rec = rec[(rec[:, 0] >= start) & (rec[:, 0] <= sp[-1, 0])]
    t, vel = rec[:, 0], rec[:, 1:4]
    # The shares are read from the speed averaged over SMOOTH s around each instant (the
    # reported velocity is noisy: 0.05 m/s per sample in the emulator); the rms below
    # compares the raw samples.
    smooth = np.column_stack([np.convolve(vel[:, k], np.ones(SMOOTH_N) / SMOOTH_N, "same")
                              for k in range(3)])
    steps = []
    for k in range(1, len(sp)):
        if np.any(sp[k, 1:] != sp[k - 1, 1:]):
            steps.append((sp[k, 0], sp[k - 1, 1:], sp[k, 1:]))
    out: dict = {"steps": []}
    for ts, a, b in steps:
        d = b - a
        axis = int(np.argmax(np.abs(d)))
        frac = (np.interp(ts + np.arange(0.0, 3.01, 0.01), t, smooth[:, axis]) - a[axis]) / d[axis]
        reach = np.flatnonzero(frac >= 1.0 - math.exp(-1.0))
        row = {"at_s": round(ts - start, 2), "axis": "NED"[axis],
               "from": float(a[axis]), "to": float(b[axis]),
               **{f"share_{x:g}s": round(float(frac[int(round(x * 100))]), 3)
                  for x in (0.5, 1.0, 2.0, 3.0)},
               "t63_s": None if reach.size == 0 else round(float(reach[0]) * 0.01, 2)}
        if b[axis] == 0.0:
            row["speed_2s_after_stop"] = round(float(np.interp(ts + 2.0, t, smooth[:, axis])),
                                              3)
        out["steps"].append(row)
    for name, params in (("lag", ph.PhysicsParams(drag=drag)),
                         ("px4", ph.PhysicsParams(velocity_loop="px4", drag=drag))):
        model = model_speeds(params, t, sp, vel[0])
        out[f"rms_{name}"] = round(float(np.sqrt(np.mean((model[:, :2] - vel[:, :2]) ** 2))), 4)
    return out


def _read(path: Path) -> str:
    raw = path.read_bytes()
    return (gzip.decompress(raw) if path.suffix == ".gz" else raw).decode()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", default="udpin:127.0.0.1:14540",
                    help="pymavlink connection string of the vehicle")
    ap.add_argument("--drag", type=float, default=1.0,
                    help="drag [1/s] of the models compared (PX4 SIH: 1.0)")
    ap.add_argument("--json", metavar="FILE",
                    help="write the record and the analysis (gzipped if FILE ends in .gz)")
    ap.add_argument("--load", metavar="FILE", help="analyse a record written by --json")
    args = ap.parse_args(argv)
    data = json.loads(_read(Path(args.load))) if args.load else fly(args.connect)
    res = analyse(data, args.drag)
    for row in res["steps"]:
        creep = (f", {row['speed_2s_after_stop']:+.2f} m/s 2 s after the stop"
                 if "speed_2s_after_stop" in row else "")
        print(f"{row['at_s']:6.1f} s  {row['axis']} {row['from']:+.1f} -> {row['to']:+.1f} "
              f"m/s: share {row['share_0.5s']:.2f} / {row['share_1s']:.2f} / "
              f"{row['share_2s']:.2f} / {row['share_3s']:.2f} at 0.5 / 1 / 2 / 3 s, "
              f"63 % after {row['t63_s']} s{creep}")
    print(f"rms speed difference, horizontal: lag model {res['rms_lag']:.3f} m/s, "
          f"PX4 PID model {res['rms_px4']:.3f} m/s (drag {args.drag:g} /s)")
    if args.json:
        text = json.dumps({**data, "analysis": res})
        out = Path(args.json)
        out.write_bytes(gzip.compress(text.encode()) if out.suffix == ".gz" else text.encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
