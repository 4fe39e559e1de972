"""``swarm``: the command line of the swarm commander."""

from __future__ import annotations

import argparse

from sitl import cli as sitl_cli


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm", description="IVYA-Nash swarm commander for PX4.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sitl", help="run the bundled emulated PX4 fleet",
                       description="Emulated PX4 multicopter fleet over MAVLink/UDP.")
    sitl_cli.add_arguments(s)
    s.set_defaults(func=sitl_cli.run_args)
    return p


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(run())
