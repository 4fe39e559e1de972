"""``python -m sitl``: run an emulated PX4 fleet (same as ``swarm sitl``)."""

from .cli import run

if __name__ == "__main__":
    raise SystemExit(run())
