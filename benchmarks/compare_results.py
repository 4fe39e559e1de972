"""Which numbers of a ``swarm bench`` table moved between two runs.

    python benchmarks/compare_results.py OLD.json NEW.json

OLD and NEW are ``table2.json``/``table3.json`` files (e.g. ``git show REV:FILE > old.json``
for the committed one). Prints one line per scenario, method and metric whose mean
differs, with both means, standard deviations and missing counts; exit status 1 if any
differs, so the same command checks that a restructure regenerated the tables unchanged.
Wall and solver times differ from run to run and are left out.
"""

from __future__ import annotations

import json
import sys

TIMINGS = ("wall", "solver_ms")


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


def moved(old: dict, new: dict) -> list[str]:
    lines = []
    for scenario, block in new["scenarios"].items():
        for method, metrics in block["methods"].items():
            before = old["scenarios"].get(scenario, {}).get("methods", {}).get(method, {})
            for key, s in metrics.items():
                if not isinstance(s, dict) or "mean" not in s or key.startswith(TIMINGS):
                    continue
                o = before.get(key) or {}
                if o.get("mean") != s["mean"]:
                    lines.append(
                        f"{scenario:18s} {method:18s} {key:36s} {_fmt(o.get('mean')):>10s} -> "
                        f"{_fmt(s['mean']):>10s}  std {_fmt(o.get('std'))} -> "
                        f"{_fmt(s.get('std'))}  missing {o.get('missing')} -> {s.get('missing')}")
    return lines


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    old, new = (json.loads(open(p, encoding="utf-8").read()) for p in argv)
    lines = moved(old, new)
    print("\n".join(lines) if lines else "no mean moved")
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
