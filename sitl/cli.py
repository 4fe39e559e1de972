"""Command line of the emulator fleet: ``python -m sitl`` and ``swarm sitl``.

Ports: vehicle i sends to BASE_PORT + i and listens on BIND_PORT + i. BIND_PORT defaults
to max(14580, BASE_PORT + N): PX4's 14580 + i for up to 40 vehicles on the default base,
above the send range for more, so the two ranges never overlap; an explicit BIND_PORT that
makes them overlap is refused (exit status 2, naming both ranges).

More than 254 vehicles: MAVLink system ids are 8 bits, so the fleet is served as several
MAVLink networks, as a real fleet that size flies on several radios (``--networks K``,
default ceil(N/254)): the vehicles split in order into K networks of nearly equal size
(1,000 = 4 x 250), each numbering its vehicles from system id 1. Vehicle i still sends to
BASE_PORT + i, so each network is the port range of its vehicles; the fleet logs one
connection string per network, and ``swarm run`` takes one ``--connect`` per network, e.g.
``--connect udpin://127.0.0.1:14540+250 --connect udpin://127.0.0.1:14790+250 ...``.

The vehicles behave like PX4 v1.15 SITL by default (not ready to arm for a few seconds,
height estimate drift, home reset at arming, spool-up and takeoff ramp, a slow land
detector, the armed flag only in the next heartbeat); ``--ideal`` switches all of that off,
for debugging only.

``--key FILE``: every vehicle starts with that MAVLink 2 signing key (as PX4 with the key
on its SD card): it signs what it sends and refuses unsigned or wrongly signed commands and
setpoints. Without it the vehicles take a key by SETUP_SIGNING (``swarm run --provision``).

``--uplink-rate HZ`` (with ``--uplink-queue N``, default 256): the vehicles together take
in at most HZ datagrams per simulated second from the ground side, the rest waiting in one
queue of N (the overflow dropped), as a saturated emulator or a shared radio does: flying
1,000 emulated vehicles on a busy 2-core machine did this by accident, and commands ran out
of tries. Default: unlimited.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import signal
import sys

from commander.dialect import DEFAULT_HOME, GeoPoint
from commander.dialect.signing import KeyFileError, load_key

from .autopilot import DEFAULT_RATES, PARAMS
from .estimator import POSITION_ERROR_TAU
from .faults import PILOT_MODES, FaultSpecError, faults_from_flags, load_faults, parse_faults
from .fleet import Fleet, FleetConfig, network_sizes
from .physics import PhysicsParams

_DEFAULTS = FleetConfig()
_PHYS = PhysicsParams()


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number (got {text!r})") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be > 0 (got {text})")
    return value


def _queue_size(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number (got {text!r})") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (got {value})")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The fleet's options (shared by ``python -m sitl`` and ``swarm sitl``)."""
    g = p.add_argument_group("fleet")
    g.add_argument("-n", "--count", type=int, default=1,
                   help="number of vehicles (default 1); more than 254 are served as several "
                        "MAVLink networks (--networks)")
    g.add_argument("--networks", type=int, default=None, metavar="K",
                   help="split the vehicles in order into K MAVLink networks of nearly equal "
                        "size, each with system ids from 1 (default ceil(N/254): one network "
                        "up to 254 vehicles); the ground station connects once per network")
    g.add_argument("--host", default="127.0.0.1", help="address the vehicles send to")
    g.add_argument("--base-port", type=int, default=14540,
                   help="vehicle i sends to BASE_PORT+i (default 14540)")
    g.add_argument("--bind-port", type=int, default=None,
                   help="vehicle i listens on BIND_PORT+i (default max(14580, BASE_PORT+N): "
                        "PX4's 14580+i up to 40 vehicles, else right above the send range, so "
                        "the ranges never overlap; an overlapping BIND_PORT is an error; "
                        "0 = any free port)")
    g.add_argument("--shared-port", action="store_true",
                   help="all vehicles on one socket, sending to BASE_PORT (with several "
                        "networks: network k on one socket sending to BASE_PORT+k)")
    g.add_argument("--spacing", type=float, default=2.0, help="grid spacing [m] (default 2)")
    g.add_argument("--columns", type=int, default=None, help="grid columns (default sqrt(N))")
    g.add_argument("--positions", metavar="FILE",
                   help="YAML/JSON list of start positions [north, east, down] in metres")
    g.add_argument("--home", default=f"{DEFAULT_HOME.lat},{DEFAULT_HOME.lon},{DEFAULT_HOME.alt}",
                   help="LAT,LON,ALT of the home point (default PX4 SITL's)")
    g.add_argument("--shared-origin", action="store_true",
                   help="one local NED origin (home) for all vehicles, like a mocap room")
    g.add_argument("--speed", type=float, default=None,
                   help="simulation speed factor (default $PX4_SIM_SPEED_FACTOR or 1)")
    g.add_argument("--seed", type=int, default=0, help="random seed (noise, gusts, faults)")
    g.add_argument("--sim-rate", type=float, default=_DEFAULTS.rate, metavar="HZ",
                   help="physics and autopilot update rate [Hz of simulated time] (default "
                        f"{_DEFAULTS.rate:g}); lower costs less CPU for large fleets")
    g.add_argument("--rate", action="append", default=[], metavar="MSG=HZ",
                   help="stream rate, e.g. LOCAL_POSITION_NED=30 (repeatable)")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="PX4 parameter, e.g. COM_OF_LOSS_T=0.5 (repeatable); "
                        "COM_SPOOLUP_TIME=0 MPC_TKO_RAMP_T=0 remove spool-up and takeoff "
                        "ramp, COM_HOME_EN=0 keeps home where the vehicle booted")
    g = p.add_argument_group("PX4 behaviour (on by default, as PX4 v1.15 SITL)")
    g.add_argument("--ideal", action="store_true",
                   help="switch all PX4 quirks below off (and spool-up, home at arming, land "
                        "detector timing, armed-flag lag): an idealised vehicle, for debugging")
    g.add_argument("--ready-after", type=float, default=_DEFAULTS.ready_after, metavar="S",
                   help="arming refused (EKF/GPS settling) for S seconds after boot "
                        f"(default {_DEFAULTS.ready_after:g}; 0 = off)")
    g.add_argument("--baro-drift", type=float, default=_DEFAULTS.baro_drift_max, metavar="M",
                   help="largest height-estimate bias per vehicle [m] "
                        f"(default {_DEFAULTS.baro_drift_max:g}; 0 = off)")
    lo, hi = _DEFAULTS.land_detect_extra
    g.add_argument("--land-delay", default=f"{lo:g},{hi:g}", metavar="LO,HI",
                   help="extra land-detection delay per landing, uniform in [LO, HI] s "
                        f"(default {lo:g},{hi:g}, fitted to PX4 SIH; 0,0 = off)")
    g = p.add_argument_group("environment")
    g.add_argument("--pos-noise", type=float, default=0.05, help="position noise sigma [m]")
    g.add_argument("--vel-noise", type=float, default=0.05, help="velocity noise sigma [m/s]")
    g.add_argument("--wind", default="0,0,0", help="steady wind N,E,D [m/s]")
    g.add_argument("--gust", type=float, default=0.0, help="gust sigma [m/s]")
    g.add_argument("--velocity-loop", choices=("lag", "px4"), default="lag",
                   help="how vehicles follow velocity setpoints: 'lag' (idealised, default) "
                        "or 'px4' (PX4's velocity PID, drag not compensated, as SITL flies)")
    g.add_argument("--drag", type=float, default=_PHYS.drag,
                   help=f"linear drag [1/s] (default {_PHYS.drag:g}; PX4 SIH: 1.0)")
    g.add_argument("--downwash", type=float, default=0.0,
                   help="downwash cylinder radius [m] (0 = off)")
    g = p.add_argument_group("faults")
    g.add_argument("--faults", metavar="FILE", help="YAML fault list (see sitl/faults.py)")
    g.add_argument("--loss", type=float, default=0.0, help="datagram loss share, all vehicles")
    g.add_argument("--latency", type=float, default=0.0, help="one-way latency [s]")
    g.add_argument("--jitter", type=float, default=0.0, help="latency jitter sigma [s]")
    g.add_argument("--duplicate", type=float, default=0.0, help="duplicated datagram share")
    g.add_argument("--uplink-rate", type=_positive_float, default=None, metavar="HZ",
                   help="datagrams per second of simulated time the vehicles take in from "
                        "the ground side, all vehicles and sockets together (one slow "
                        "receiver: a saturated emulator, a shared radio); the rest wait "
                        "their turn (default: unlimited)")
    g.add_argument("--uplink-queue", type=_queue_size, default=_DEFAULTS.uplink_queue,
                   metavar="N",
                   help="datagrams that may wait for --uplink-rate; beyond N they are "
                        f"dropped, as by a full socket buffer (default {_DEFAULTS.uplink_queue})")
    g.add_argument("--cut", action="append", default=[], metavar="VEH:T1:T2",
                   help="cut the link of vehicles VEH (index, list or 'all') from T1 to T2 [s]")
    g.add_argument("--fail", action="append", default=[], metavar="VEH:T",
                   help="stop the motors of vehicles VEH at time T [s]")
    g.add_argument("--false-landing", action="append", default=[], metavar="VEH:T",
                   help="at T [s] (or once airborne after T) the land detector falsely reports "
                        "landed in the air: PX4 auto-disarms COM_DISARM_LAND later, the "
                        "vehicle falls")
    g.add_argument("--pilot", action="append", default=[], metavar="VEH:T[:MODE]",
                   help="at T [s] a pilot takes over by RC: mode MODE "
                        f"({', '.join(PILOT_MODES)}; default {PILOT_MODES[0]}, sticks "
                        "centred: holds position), offboard ignored and refused from then on")
    g.add_argument("--lose-link", action="append", default=[], metavar="VEH:T",
                   help="from T [s] the link is dead for good both ways; with the pilot's RC "
                        "present the vehicle hovers in position mode indefinitely (--cut: "
                        "hold, then land)")
    g.add_argument("--estimate-error", action="append", default=[],
                   metavar="VEH:SIGMA[:TAU]",
                   help="the position estimate of vehicles VEH wanders off the truth: a "
                        "horizontal bias of RMS SIGMA [m], correlated over TAU [s] (default "
                        f"{POSITION_ERROR_TAU:g}), reported in ESTIMATOR_STATUS")
    g = p.add_argument_group("security")
    g.add_argument("--key", metavar="FILE",
                   help="MAVLink 2 signing key (32 bytes, mode 0600; `swarm keys new FILE`) "
                        "every vehicle starts with; default: none until SETUP_SIGNING")
    g = p.add_argument_group("output")
    g.add_argument("-q", "--quiet", action="store_true", help="only warnings")
    g.add_argument("--duration", type=float, default=None,
                   help="stop after this many simulated seconds")
    g.add_argument("--stats", metavar="FILE", help="write counters as JSON on exit")


PORTS_RULE = ("Ports: vehicle i sends to BASE_PORT+i and listens on BIND_PORT+i; "
              "BIND_PORT defaults to max(14580, BASE_PORT+N), so the two ranges never "
              "overlap, and an explicit BIND_PORT that overlaps is refused. More than 254 "
              "vehicles are several MAVLink networks (system ids restart at 1 on each), "
              "network k being the ports of its vehicles; connect once per network: "
              "swarm run M.yaml --connect udpin://127.0.0.1:14540+250 --connect "
              "udpin://127.0.0.1:14790+250 ...")


class UsageError(ValueError):
    pass


def _pairs(items: list[str], flag: str) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"{flag}: expected NAME=NUMBER (got {item!r})") from None
    return out


def config_from_args(args: argparse.Namespace) -> FleetConfig:
    """Validated FleetConfig from parsed arguments; raises UsageError or FaultSpecError."""
    import yaml

    if args.count < 1:
        raise UsageError(f"--count: must be >= 1 (got {args.count})")
    speed = args.speed
    if speed is None:
        env = os.environ.get("PX4_SIM_SPEED_FACTOR", "1")
        try:
            speed = float(env)
        except ValueError:
            raise UsageError(f"PX4_SIM_SPEED_FACTOR: not a number (got {env!r})") from None
    if not speed > 0:
        raise UsageError(f"--speed: must be > 0 (got {speed})")
    try:
        lat, lon, alt = (float(x) for x in args.home.split(","))
    except ValueError:
        raise UsageError(f"--home: expected LAT,LON,ALT (got {args.home!r})") from None
    try:
        wind = tuple(float(x) for x in args.wind.split(","))
        if len(wind) != 3:
            raise ValueError
    except ValueError:
        raise UsageError(f"--wind: expected N,E,D (got {args.wind!r})") from None
    networks = getattr(args, "networks", None)
    try:
        network_sizes(args.count, networks)
    except ValueError as e:
        raise UsageError(f"--networks: {e}" if networks is not None else
                         f"--count: {e}") from None
    rates = dict(DEFAULT_RATES)
    for name, hz in _pairs(args.rate, "--rate").items():
        if name not in DEFAULT_RATES:
            raise UsageError(f"--rate: unknown stream {name!r} (streams: "
                             f"{', '.join(DEFAULT_RATES)})")
        if hz < 0:
            raise UsageError(f"--rate: {name} must be >= 0 Hz (got {hz})")
        rates[name] = hz
    params = _pairs(args.param, "--param")
    for name in params:
        if name not in PARAMS:
            raise UsageError(f"--param: unknown parameter {name!r} (known: {', '.join(PARAMS)})")
    positions = None
    if args.positions:
        try:
            with open(args.positions, encoding="utf-8") as f:
                positions = yaml.safe_load(f)
        except (OSError, yaml.YAMLError) as e:
            raise UsageError(f"--positions: cannot read {args.positions}: {e}") from None
    try:
        land_delay = tuple(float(x) for x in args.land_delay.split(","))
        if len(land_delay) != 2 or not 0 <= land_delay[0] <= land_delay[1]:
            raise ValueError
    except ValueError:
        raise UsageError(f"--land-delay: expected LO,HI with 0 <= LO <= HI "
                         f"(got {args.land_delay!r})") from None
    if not args.ready_after >= 0:
        raise UsageError(f"--ready-after: must be >= 0 s (got {args.ready_after})")
    if not args.baro_drift >= 0:
        raise UsageError(f"--baro-drift: must be >= 0 m (got {args.baro_drift})")
    entries = faults_from_flags(args.count, loss=args.loss, latency=args.latency,
                                jitter=args.jitter, duplicate=args.duplicate,
                                cuts=args.cut, failures=args.fail,
                                false_landings=args.false_landing, pilots=args.pilot,
                                lose_links=args.lose_link,
                                estimate_errors=args.estimate_error)
    faults = parse_faults(entries, args.count, path="flags")
    if args.faults:
        from_file = load_faults(args.faults, args.count)
        faults = [a.merge(b) for a, b in zip(faults, from_file, strict=True)]
    if not args.sim_rate > 0.0:
        raise UsageError(f"--sim-rate: must be > 0 Hz (got {args.sim_rate})")
    if not args.drag >= 0.0:
        raise UsageError(f"--drag: must be >= 0 1/s (got {args.drag})")
    phys = PhysicsParams(pos_noise=args.pos_noise, vel_noise=args.vel_noise, wind_mean=wind,
                         gust_sigma=args.gust, downwash_radius=args.downwash,
                         velocity_loop=args.velocity_loop, drag=args.drag)
    cfg = FleetConfig(count=args.count, host=args.host, base_port=args.base_port,
                      bind_base_port=args.bind_port, shared_port=args.shared_port,
                      spacing=args.spacing, columns=args.columns, positions=positions,
                      home=GeoPoint(lat, lon, alt), shared_origin=args.shared_origin,
                      speed=speed, rates=rates, params=params, physics=phys, faults=faults,
                      seed=args.seed, px4_quirks=not args.ideal, ready_after=args.ready_after,
                      baro_drift_max=args.baro_drift, land_detect_extra=land_delay,
                      networks=networks, rate=args.sim_rate,
                      uplink_rate=getattr(args, "uplink_rate", None),
                      uplink_queue=getattr(args, "uplink_queue", _DEFAULTS.uplink_queue))
    if getattr(args, "key", None):
        try:
            cfg.signing_key = load_key(args.key)
        except KeyFileError as e:
            raise UsageError(f"--key: {e}") from None
    try:
        cfg.start_positions()
    except ValueError as e:
        raise UsageError(f"--positions: {e}") from None
    conflict = cfg.port_conflict()
    if conflict is not None:
        raise UsageError(f"--bind-port: {conflict} (--base-port {cfg.base_port}, "
                         f"--count {cfg.count})")
    return cfg


async def main(cfg: FleetConfig, duration: float | None = None, stats_file: str | None = None
               ) -> int:
    """Run the fleet until SIGINT/SIGTERM (or ``duration`` simulated seconds)."""
    fleet = Fleet(cfg)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        await fleet.start()
    except OSError as e:
        logging.getLogger("sitl").error("cannot open UDP ports: %s", e)
        return 1
    logging.getLogger("sitl").info("fleet of %d running at %.2gx real time; Ctrl-C stops",
                                   cfg.count, cfg.speed)
    urls = cfg.connect_urls()
    if len(urls) > 1:
        # Said even with --quiet: the ground station needs it to connect at all.
        logging.getLogger("sitl").warning(
            "%d vehicles on %d MAVLink networks (system ids from 1 on each); connect with: "
            "%s", cfg.count, len(urls), " ".join(f"--connect {u}" for u in urls))
    try:
        if duration is None:
            await stop.wait()
        else:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=duration / cfg.speed)
    finally:
        cpu = fleet.cpu_share()
        await fleet.stop()
        stats = fleet.stats()
        stats["cpu_share"] = cpu
        bad = sum(v["rx_bad"] + v["rx_truncated"] for v in stats["vehicles"])
        refused = sum(sum(v["rx_rejected"].values()) for v in stats["vehicles"])
        logging.getLogger("sitl").info(
            "stopped at t=%.1f s: %d ticks, %d overruns, %d malformed datagrams dropped, "
            "%d frames refused by signing", stats["sim_time"], stats["ticks"],
            stats["overruns"], bad, refused)
        up = stats["uplink"]
        if up["rate"] is not None:
            logging.getLogger("sitl").info(
                "uplink at %g datagrams/s: %d delivered, %d dropped at a full queue of %d "
                "(at most %d waiting), longest wait %.2f s", up["rate"], up["delivered"],
                up["dropped"], up["queue"], up["max_queued"], up["max_wait_s"])
        if stats_file:
            with open(stats_file, "w", encoding="utf-8") as f:
                json.dump(stats, f, indent=1)
    return 0


def run_args(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(name)s %(message)s", datefmt="%H:%M:%S")
    try:
        cfg = config_from_args(args)
    except (UsageError, FaultSpecError) as e:
        print(f"swarm sitl: {e}", file=sys.stderr)
        return 2
    return asyncio.run(main(cfg, args.duration, args.stats))


def run(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl",
                                description="Emulated PX4 multicopter fleet over MAVLink/UDP.",
                                epilog=PORTS_RULE)
    add_arguments(p)
    return run_args(p.parse_args(argv))
