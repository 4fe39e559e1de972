"""What really happened in a PX4 SITL (SIH) flight: the simulator's truth against what the
vehicles reported, from the run directory and the instances' ULogs.

``swarm run`` against real vehicles or PX4 SITL can only count contacts between reported
positions (PX4's EKF2 estimates). PX4 SIH logs its own ground truth
(``vehicle_global_position_groundtruth``, ``vehicle_local_position_groundtruth``) next
to the estimate, so a SITL flight can be judged on the truth. This script aligns each
instance's clock to the station's through the run's ``flight.tlog`` (every
LOCAL_POSITION_NED carries the vehicle's ``time_boot_ms`` and its receive time), and
prints per vehicle

- the estimate's error in flight (estimate minus truth, after the offset the two frames
  had on the ground before take-off): horizontal and vertical p50 / p95 / max [m];
- what PX4 said of it: ESTIMATOR_STATUS ``pos_horiz_accuracy`` / ``pos_vert_accuracy``
  p50 [m];

and per pair the closest approach in truth and between the estimates, in 3-D and
horizontally, while both were airborne (truth more than 0.5 m above its start), and
whether the truth came within two vehicle radii.

    .venv/bin/python benchmarks/px4_sitl_truth.py RUN_DIR ULOG_1 ULOG_2 ... [--radius 0.15]

ULOG_k is the log of the instance with system id k (``inst/<k-1>/log/<date>/<time>.ulg``
with the scripts of the README's PX4 SITL section). Needs pyulog (``pip install
'.[px4]'``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

EARTH_RADIUS = 6371000.0
STEP = 0.05
"""[s] the common time grid (station clock)."""


def boot_to_station(tlog: Path) -> dict[int, np.ndarray]:
    """Per system id, (K, 2) pairs of (vehicle boot time [s], station receive time [s])."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(tlog))
    pairs: dict[int, list[tuple[float, float]]] = {}
    while (msg := m.recv_match(type="LOCAL_POSITION_NED")) is not None:
        pairs.setdefault(msg.get_srcSystem(), []).append((msg.time_boot_ms * 1e-3,
                                                          msg._timestamp))
    return {s: np.array(sorted(p)) for s, p in pairs.items()}


def load(ulog: Path) -> dict[str, dict[str, np.ndarray]]:
    try:
        from pyulog import ULog
    except ImportError:
        sys.exit("px4_sitl_truth: needs pyulog (pip install '.[px4]')")
    topics = ["vehicle_global_position_groundtruth", "vehicle_global_position",
              "vehicle_local_position", "vehicle_local_position_groundtruth",
              "estimator_status"]
    u = ULog(str(ulog), topics)
    out = {d.name: d.data for d in u.data_list if d.multi_id == 0}
    missing = [t for t in topics[:4] if t not in out]
    if missing:
        sys.exit(f"px4_sitl_truth: {ulog} has no {', '.join(missing)} (not a SIH log?)")
    return out


def ned(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, ref: tuple[float, float, float]
        ) -> np.ndarray:
    lat0, lon0, alt0 = ref
    return np.stack([np.radians(lat - lat0) * EARTH_RADIUS,
                     np.radians(lon - lon0) * EARTH_RADIUS * math.cos(math.radians(lat0)),
                     -(alt - alt0)], -1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("ulogs", type=Path, nargs="+")
    ap.add_argument("--radius", type=float, default=None,
                    help="vehicle radius [m] (default: the run's mission.yaml)")
    a = ap.parse_args(argv)
    radius = a.radius
    if radius is None:
        import yaml
        radius = float(yaml.safe_load((a.run_dir / "mission.yaml").read_text())
                       ["vehicles"].get("radius", 0.25))
    clock = boot_to_station(a.run_dir / "flight.tlog")
    logs = [load(p) for p in a.ulogs]
    g0 = logs[0]["vehicle_global_position_groundtruth"]
    ref = (float(g0["lat"][0]), float(g0["lon"][0]), float(g0["alt"][0]))
    truth, est, t_ranges = [], [], []
    print(f"{'vehicle':>7} {'clock':>6} {'horizontal error p50/p95/max':>29} "
          f"{'vertical error p50/p95/max':>27} {'PX4 says h/v (p50)':>19}")
    for s, d in enumerate(logs, start=1):
        if s not in clock:
            sys.exit(f"px4_sitl_truth: flight.tlog has no LOCAL_POSITION_NED of system id {s}")
        bt = clock[s]
        rate = np.polyfit(bt[:, 1], bt[:, 0], 1)[0]

        def station(ts: np.ndarray, bt: np.ndarray = bt) -> np.ndarray:
            return np.interp(ts * 1e-6, bt[:, 0], bt[:, 1])

        g, e = d["vehicle_global_position_groundtruth"], d["vehicle_global_position"]
        truth.append((station(g["timestamp"]), ned(g["lat"], g["lon"], g["alt"], ref)))
        est.append((station(e["timestamp"]), ned(e["lat"], e["lon"], e["alt"], ref)))
        t_ranges.append((truth[-1][0][0], truth[-1][0][-1]))
        # The estimate's error in its own local frame, against the local truth.
        lp, lg = d["vehicle_local_position"], d["vehicle_local_position_groundtruth"]
        grid = np.arange(lg["timestamp"][0], lg["timestamp"][-1], STEP * 1e6)
        pt = np.stack([np.interp(grid, lg["timestamp"], lg[k]) for k in "xyz"], -1)
        pe = np.stack([np.interp(grid, lp["timestamp"], lp[k]) for k in "xyz"], -1)
        up = np.flatnonzero(pt[:, 2] < pt[0, 2] - 0.3)
        if up.size == 0:
            print(f"{s:>7} never flew")
            continue
        before = slice(max(0, up[0] - int(5 / STEP)), max(1, up[0] - int(0.5 / STEP)))
        err = pe[up[0]:up[-1]] - pt[up[0]:up[-1]] - np.median(pe[before] - pt[before], axis=0)
        h, v = np.linalg.norm(err[:, :2], axis=1), np.abs(err[:, 2])
        says = "-"
        if "estimator_status" in d:
            es = d["estimator_status"]
            fl = (es["timestamp"] >= grid[up[0]]) & (es["timestamp"] <= grid[up[-1]])
            if fl.any():
                says = (f"{np.median(es['pos_horiz_accuracy'][fl]):.2f} / "
                        f"{np.median(es['pos_vert_accuracy'][fl]):.2f}")
        q = lambda x: f"{np.median(x):.2f} / {np.percentile(x, 95):.2f} / {x.max():.2f}"  # noqa: E731
        print(f"{s:>7} {1 / rate:6.3f} {q(h):>29} {q(v):>27} {says:>19}")
    t0, t1 = max(r[0] for r in t_ranges), min(r[1] for r in t_ranges)
    grid = np.arange(t0, t1, STEP)
    at = lambda x: np.stack([np.interp(grid, x[0], x[1][:, k]) for k in range(3)], -1)  # noqa: E731
    P = np.stack([at(x) for x in truth], 1)
    E = np.stack([at(x) for x in est], 1)
    start = P[: int(2 / STEP), :, 2].mean(axis=0)
    airborne = P[..., 2] < start[None, :] - 0.5  # (T, N)
    print(f"\ncontact below {2 * radius:.2f} m (2 x radius), while both are airborne")
    print(f"{'pair':>6} {'together':>9} {'truth 3-D':>10} {'truth horiz':>12} "
          f"{'estimate 3-D':>13} {'estimate horiz':>15}")
    contacts = 0
    n = len(logs)
    for i in range(n):
        for j in range(i + 1, n):
            flying = airborne[:, i] & airborne[:, j]
            if not flying.any():
                print(f"{i + 1:>3}-{j + 1:<2} {'never':>9}")
                continue
            dt, de = P[flying, i] - P[flying, j], E[flying, i] - E[flying, j]
            t3, th = np.linalg.norm(dt, axis=1).min(), np.linalg.norm(dt[:, :2], axis=1).min()
            e3, eh = np.linalg.norm(de, axis=1).min(), np.linalg.norm(de[:, :2], axis=1).min()
            contacts += t3 < 2 * radius
            print(f"{i + 1:>3}-{j + 1:<2} {flying.sum() * STEP:8.0f}s {t3:10.2f} {th:12.2f} "
                  f"{e3:13.2f} {eh:15.2f}"
                  + ("   CONTACT" if t3 < 2 * radius else ""))
    print(f"\npairs in contact in truth: {contacts}")
    return 1 if contacts else 0


if __name__ == "__main__":
    raise SystemExit(main())
