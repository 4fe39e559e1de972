"""``swarm``: the command line of the swarm commander.

    swarm run MISSION.yaml [--connect URL ...] [--speed K] [--solver NAME] [--out DIR]
    swarm check MISSION.yaml
    swarm plot RUN_DIR
    swarm replay RUN_DIR [--tolerance M_S] [--set KEY=VALUE] [--figures]
    swarm mcap RUN_DIR
    swarm placement MISSION.yaml [--format sih|gazebo|json]
    swarm bench table2|table3|convergence|solver|faults [options]
    swarm sitl [fleet options] [--key FILE]
    swarm keys new FILE

Exit codes: 0 mission completed (or check passed), 1 mission failed or aborted,
2 bad input (mission, connection string, arguments), 3 mission degraded (the formation
arrived but vehicles dropped out; summary.json ``outcome.dropped`` names each and why).
``swarm bench faults``: 0 no contact in any run, 1 a contact (two vehicles or a vehicle and
an obstacle) in some run, 2 bad input (an unknown profile, a malformed profile file).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from sitl import cli as sitl_cli


def _load(path: str):
    from .mission import MissionError, load_mission

    try:
        return load_mission(path)
    except MissionError as e:
        print(f"swarm: {e}", file=sys.stderr)
        return None


def cmd_check(args: argparse.Namespace) -> int:
    m = _load(args.mission)
    if m is None:
        return 2
    import numpy as np

    path = m.leader.waypoints_ned()
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    print(f"mission {m.name}: OK")
    if m.description:
        print(f"  {m.description}")
    print(f"  vehicles     {m.n} (radius {m.vehicles.radius:g} m, layout "
          f"{m.vehicles.layout.type})")
    for k, f in enumerate(m.formations):
        when = "start" if f.at.is_start else (f"waypoint {f.at.waypoint}"
                                             if f.at.waypoint is not None else f"t={f.at.time:g} s")
        print(f"  formation {k}  {f.shape}, spacing {f.spacing:g} m, from {when}")
    print(f"  leader path  {len(path)} waypoints, {length:.1f} m at {m.leader.speed:g} m/s, "
          f"arrival at t = {m.arrival_time:.1f} s, altitude {-path[0, 2]:g} m")
    print(f"  obstacles    {len(m.obstacles)}"
          + "".join(f"\n    - {type(o.shape()).__name__.lower()}" for o in m.obstacles))
    print(f"  solver       {m.solver.name} (population {m.solver.population}, "
          f"{m.solver.iterations} iterations), control {m.controller.rate:g} Hz, "
          f"v_max {m.controller.v_max:g} m/s")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from sitl.faults import FaultSpecError, faults_from_flags, parse_faults

    from .link.urls import ConnectionStringError, parse_all
    from .mission import available_solvers
    from .swarm import RunOptions, main, speed_from_env

    m = _load(args.mission)
    if m is None:
        return 2
    if args.solver is not None and args.solver not in available_solvers():
        print(f"swarm: --solver: unknown solver {args.solver!r} (choose from "
              f"{', '.join(available_solvers())})", file=sys.stderr)
        return 2
    try:
        speed = speed_from_env(args.speed)
        if not speed > 0:
            raise ValueError
    except ValueError:
        print("swarm: --speed / PX4_SIM_SPEED_FACTOR: must be a number > 0", file=sys.stderr)
        return 2
    if args.connect:
        try:
            for group in args.connect:
                parse_all(group)
        except ConnectionStringError as e:
            print(f"swarm: --connect: {e}", file=sys.stderr)
            return 2
    if args.mirror:
        try:
            if len(parse_all([args.mirror])) != 1:
                raise ConnectionStringError(f"{args.mirror!r}: one endpoint, not a range")
        except ConnectionStringError as e:
            print(f"swarm: --mirror: {e}", file=sys.stderr)
            return 2
    elif args.mirror_rw:
        print("swarm: --mirror-rw needs --mirror URL", file=sys.stderr)
        return 2
    faults = None
    if args.connect and m.simulation.faults:
        print("swarm: note: the mission's simulation.faults are for the bundled emulator; "
              "with --connect they are not used", file=sys.stderr)
    if (args.cut or args.fail or args.loss or args.false_landing or args.pilot
            or args.lose_link or args.estimate_error):
        if args.connect:
            print("swarm: --cut/--fail/--loss/--false-landing/--pilot/--lose-link/"
                  "--estimate-error inject faults into the bundled emulator; they cannot be "
                  "used with --connect", file=sys.stderr)
            return 2
        try:
            faults = parse_faults(faults_from_flags(
                m.n, loss=args.loss, cuts=args.cut, failures=args.fail,
                false_landings=args.false_landing, pilots=args.pilot,
                lose_links=args.lose_link, estimate_errors=args.estimate_error), m.n,
                path="flags")
        except FaultSpecError as e:
            print(f"swarm: {e}", file=sys.stderr)
            return 2
    key = None
    if args.key:
        from .dialect.signing import KeyFileError, load_key

        try:
            key = load_key(args.key)
        except KeyFileError as e:
            print(f"swarm: --key: {e}", file=sys.stderr)
            return 2
    elif args.provision:
        print("swarm: --provision sends the key of --key FILE; give --key", file=sys.stderr)
        return 2
    display = "json" if args.json else "quiet" if args.quiet else "live"
    opts = RunOptions(key=key, provision=args.provision,
                      connect=(None if not args.connect else args.connect[0]
                               if len(args.connect) == 1 else args.connect),
                      speed=speed, solver=args.solver,
                      out_dir=Path(args.out or m.recording.output_dir), display=display,
                      abort_action=args.abort_action, kill_on_abort=args.kill_on_abort,
                      connect_timeout=args.connect_timeout, faults=faults, seed=args.seed,
                      plots=not args.no_plots, mirror=args.mirror,
                      mirror_rw=args.mirror_rw)
    result = asyncio.run(main(m, opts))
    met = result.summary.get("metrics", {})
    if display == "json":
        print(json.dumps({"outcome": result.outcome, "reason": result.reason,
                          "run_dir": str(result.run_dir), "metrics": met}, default=str))
    else:
        print(f"{result.outcome}: {result.reason}")
        if met:
            rec = met.get("recovery_time_s")
            print(f"  formation accuracy {met.get('formation_accuracy_invariant_pct', 0):.1f} % "
                  f"(frame-invariant), terminal error {met.get('terminal_error_mean_m', 0):.3f} m,"
                  f" recovery {'not recovered' if rec is None else f'{rec:.1f} s'}, "
                  f"collisions {met.get('collisions')}, min separation "
                  f"{met.get('min_separation_m') or float('nan'):.2f} m")
        print(f"  results in {result.run_dir}")
    return result.exit_code


def cmd_plot(args: argparse.Namespace) -> int:
    import numpy as np

    from . import plot
    from .mission import MissionError, load_mission
    from .record import read_telemetry

    run_dir = Path(args.run_dir)
    try:
        mission = load_mission(run_dir / "mission.yaml")
        tel = read_telemetry(run_dir)
    except (OSError, ValueError, MissionError) as e:
        print(f"swarm plot: {run_dir}: {e}", file=sys.stderr)
        return 2
    mask = tel["phase"] == "mission"
    t = tel["t"][mask]
    true = np.stack([tel["true_x"], tel["true_y"], tel["true_z"]], axis=-1)[mask]
    rep = np.stack([tel["x"], tel["y"], tel["z"]], axis=-1)[mask]
    pos = true if np.isfinite(true).any() else rep
    slots = np.stack([tel["slot_x"], tel["slot_y"], tel["slot_z"]], axis=-1)[mask]
    active = tel["active"][mask] > 0.5
    ms = np.nanmax(tel["solver_ms"][mask], axis=1) if mask.any() else np.zeros(0)
    paths = plot.run_figures(run_dir, t, pos, slots, active, mission.obstacle_set(), ms,
                             mission.vehicles.radius, title=mission.name)
    for p in paths:
        print(p)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    import yaml

    from .replay import ReplayError, load_record, redraw_figures, replay, write_report

    run_dir = Path(args.run_dir)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            print(f"swarm replay: --set {item!r}: expected KEY=VALUE", file=sys.stderr)
            return 2
        overrides[key] = yaml.safe_load(value)
    try:
        record = load_record(run_dir, args.source)
        report = replay(record, method=args.solver, overrides=overrides,
                        tolerance=args.tolerance)
    except (ReplayError, ValueError, KeyError) as e:
        print(f"swarm replay: {run_dir}: {e}", file=sys.stderr)
        return 2
    out = write_report(report, Path(args.out) if args.out else run_dir / "replay.json")
    if args.json:
        print(json.dumps({**report.to_dict(), "report": str(out)}))
    else:
        print(report.table())
        print(f"  report in {out}")
    if args.figures:
        for p in redraw_figures(record):
            print(p, file=sys.stderr if args.json else sys.stdout)
    return 1 if (args.check and report.diverged) else 0


def cmd_mcap(args: argparse.Namespace) -> int:
    from .mcap_export import McapError, write_run_mcap

    try:
        path = write_run_mcap(Path(args.run_dir), Path(args.out) if args.out else None)
    except McapError as e:
        print(f"swarm mcap: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0


def cmd_placement(args: argparse.Namespace) -> int:
    from .placement import render

    m = _load(args.mission)
    if m is None:
        return 2
    try:
        print(render(m, args.format, networks=args.networks))
    except ValueError as e:
        print(f"swarm placement: {e}", file=sys.stderr)
        return 2
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from . import bench

    return bench.main(args)


def cmd_keys(args: argparse.Namespace) -> int:
    from .dialect.signing import KeyFileError, new_key_file

    try:
        path = new_key_file(args.file)
    except (KeyFileError, OSError) as e:
        print(f"swarm: keys new: {e}", file=sys.stderr)
        return 2
    print(f"new 32-byte MAVLink 2 signing key in {path} (mode 0600); keep it secret: "
          f"whoever holds it can command the vehicles")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm", description="IVYA-Nash swarm commander for PX4.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="fly a mission (bundled emulator unless --connect)")
    r.add_argument("mission", help="mission YAML file")
    r.add_argument("--connect", nargs="+", metavar="URL", action="append",
                   help="vehicle connections, e.g. udpin://0.0.0.0:14540+20 (default: start "
                        "the bundled emulator). All URLs of one --connect are one MAVLink "
                        "network (system ids 1..254); give --connect once per network to "
                        "fly more than 254 vehicles: the mission's vehicles split in order "
                        "over the networks in sizes differing by at most one (1,000 on 4 "
                        "networks: 250 each, system ids 1..250 on each), as `swarm sitl -n "
                        "1000` serves them, e.g. --connect udpin://0.0.0.0:14540+250 "
                        "--connect udpin://0.0.0.0:14790+250 ...")
    r.add_argument("--speed", type=float, default=None,
                   help="time scale (default $PX4_SIM_SPEED_FACTOR or 1)")
    r.add_argument("--solver", help="solver name, overriding the mission")
    r.add_argument("--out", help="parent directory of the run directory (default: the "
                                 "mission's recording.output_dir)")
    r.add_argument("--seed", type=int, default=None, help="seed for the emulator and solver")
    r.add_argument("--abort-action", choices=["land", "hold"], default="land",
                   help="what Ctrl-C / SIGTERM commands (default land)")
    r.add_argument("--kill-on-abort", action="store_true",
                   help="force-disarm on abort: motors stop in the air. Dangerous.")
    r.add_argument("--connect-timeout", type=float, default=10.0, metavar="S")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    r.add_argument("--mirror", metavar="URL",
                   help="show every vehicle's MAVLink to a ground station (QGroundControl: "
                        "udpout://127.0.0.1:14550); its own messages are dropped. With "
                        "several --connect networks it sees one network: up to 254 vehicles "
                        "renumbered in fleet order (network 0's ids kept; the mapping is in "
                        "the events), a larger fleet's network 0 alone")
    r.add_argument("--mirror-rw", action="store_true",
                   help="pass the --mirror ground station's messages to the vehicles they "
                        "address (each command is logged in the events)")
    r.add_argument("--key", metavar="FILE",
                   help="MAVLink 2 signing key (32 bytes, mode 0600; `swarm keys new FILE`): "
                        "sign every frame, believe only correctly signed ones")
    r.add_argument("--provision", action="store_true",
                   help="send the --key to vehicles that have none (SETUP_SIGNING; PX4 takes "
                        "a first key on any link, unsigned, while disarmed; the key travels "
                        "in clear, so use a trusted link)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="only the final result")
    g.add_argument("--json", action="store_true", help="JSON lines on stdout")
    f = r.add_argument_group(
        "fault injection (bundled emulator only)",
        "VEH is an emulator instance (0-based, like px4 -i): instance i is system id i+1, "
        "the number every message of the run uses. Times are emulator seconds.")
    f.add_argument("--cut", action="append", default=[], metavar="VEH:T1:T2",
                   help="cut vehicles' links from T1 to T2 [s] (PX4 holds, then lands)")
    f.add_argument("--lose-link", action="append", default=[], metavar="VEH:T",
                   help="the link dies for good at T [s]; the vehicle keeps hovering")
    f.add_argument("--fail", action="append", default=[], metavar="VEH:T",
                   help="stop vehicles' motors at T [s]")
    f.add_argument("--false-landing", action="append", default=[], metavar="VEH:T",
                   help="PX4's land detector fires in the air at T [s]; PX4 disarms")
    f.add_argument("--pilot", action="append", default=[], metavar="VEH:T[:MODE]",
                   help="a pilot takes over at T [s] (MODE POSCTL, HOLD or LAND)")
    f.add_argument("--estimate-error", action="append", default=[], metavar="VEH:SIGMA[:TAU]",
                   help="vehicles' position estimates wander off the truth by SIGMA [m] "
                        "(horizontal RMS, correlated over TAU s), as PX4 reports in "
                        "ESTIMATOR_STATUS")
    f.add_argument("--loss", type=float, default=0.0, help="datagram loss share")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("check", help="validate a mission and print a summary")
    c.add_argument("mission")
    c.set_defaults(func=cmd_check)

    pz = sub.add_parser(
        "placement", help="where each PX4 SITL instance must stand for a mission",
        description="Print, for each vehicle of MISSION, where its PX4 SITL instance must "
                    "start (instance i = system id i+1 on one network; more than 254 "
                    "vehicles are split over MAVLink networks as swarm sitl and swarm run "
                    "split them): SIH parameters / environment "
                    "(degrees x 1e7, as PX4 v1.15's SIH wants them), Gazebo's PX4_HOME_* "
                    "variables, JSON, or the bundled emulator's --positions file.")
    pz.add_argument("mission")
    pz.add_argument("--format", choices=["sih", "gazebo", "json", "sitl"], default="sih",
                    help="sih (default), gazebo, json, or sitl: a --positions file for "
                         "swarm sitl")
    pz.add_argument("--networks", type=int, metavar="K",
                    help="MAVLink networks the fleet flies on (default: as few as hold it, "
                         "254 vehicles each)")
    pz.set_defaults(func=cmd_placement)

    pl = sub.add_parser("plot", help="draw the figures of a run directory")
    pl.add_argument("run_dir")
    pl.set_defaults(func=cmd_plot)

    rp = sub.add_parser(
        "replay", help="run today's control law again on a recorded flight",
        description="Feed every recorded mission tick of RUN_DIR through today's control "
                    "law (same mission, same solver random stream, same measured inputs) "
                    "and report, per vehicle, how far its setpoints are from the ones the "
                    "flight sent, and the first tick where they diverge. Writes "
                    "RUN_DIR/replay.json.")
    rp.add_argument("run_dir")
    rp.add_argument("--source", choices=["auto", "ticks", "csv"], default="auto",
                    help="ticks.npz (exact, default when present) or telemetry.csv "
                         "(rounded and thinned: approximate)")
    rp.add_argument("--tolerance", type=float, default=1e-9, metavar="M_S",
                    help="a setpoint differing by more than this [m/s] has diverged")
    rp.add_argument("--solver", help="replay with another solver")
    rp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="replay with a mission setting changed, e.g. --set eta2=2.0")
    rp.add_argument("--out", help="report path (default RUN_DIR/replay.json)")
    rp.add_argument("--figures", action="store_true",
                    help="redraw the run's figures from the record")
    rp.add_argument("--check", action="store_true", help="exit 1 if the setpoints diverge")
    rp.add_argument("--json", action="store_true", help="the report as JSON on stdout")
    rp.set_defaults(func=cmd_replay)

    mc = sub.add_parser("mcap", help="write a run directory as MCAP (Foxglove)",
                        description="Convert RUN_DIR to RUN_DIR/flight.mcap: positions, slots "
                                    "and setpoints as Foxglove 3-D scene channels.")
    mc.add_argument("run_dir")
    mc.add_argument("--out", help="MCAP path (default RUN_DIR/flight.mcap)")
    mc.set_defaults(func=cmd_mcap)

    b = sub.add_parser("bench", help="reproduce the paper's tables and figures in simulation; "
                                     "fault campaigns (bench faults)")
    from . import bench

    bench.add_arguments(b)
    b.set_defaults(func=cmd_bench)

    s = sub.add_parser("sitl", help="run the bundled emulated PX4 fleet",
                       description="Emulated PX4 multicopter fleet over MAVLink/UDP.")
    sitl_cli.add_arguments(s)
    s.set_defaults(func=sitl_cli.run_args)

    k = sub.add_parser("keys", help="MAVLink 2 signing keys")
    ksub = k.add_subparsers(dest="keys_command", required=True)
    kn = ksub.add_parser("new", help="write a new random 32-byte key to FILE (mode 0600; "
                                     "an existing file is never overwritten)")
    kn.add_argument("file", metavar="FILE")
    kn.set_defaults(func=cmd_keys)
    return p


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(run())
