"""Fault injection for the emulator fleet: lossy links, delays, cuts and vehicle failures.

Faults come from CLI flags or from YAML, the same list a mission's ``simulation.faults``
holds, so a mission can replay the faults it was tested with::

    faults:
      - vehicles: all        # or a list of 0-based vehicle indices, or one index
        loss: 0.05           # share of datagrams dropped, each direction
        latency: 0.02        # one-way delay [s]
        jitter: 0.005        # standard deviation of the delay [s]
        duplicate: 0.01      # share of datagrams delivered twice
      - vehicles: [3]
        cut: [10.0, 15.0]    # link down both ways from t = 10 s to 15 s (simulated time)
      - vehicles: 7
        fail_at: 30.0        # motors stop at t = 30 s: the vehicle falls

Entries for the same vehicle combine: rates and delays take the larger value, cuts add up.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml


class FaultSpecError(ValueError):
    """Invalid fault specification; ``problems`` lists every error with its field path."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("invalid faults:\n  " + "\n  ".join(problems))


@dataclass
class VehicleFaults:
    """Everything injected into one vehicle and its link."""

    loss: float = 0.0
    latency: float = 0.0
    jitter: float = 0.0
    duplicate: float = 0.0
    cuts: list[tuple[float, float]] = field(default_factory=list)
    fail_at: float | None = None

    def link_cut(self, t: float) -> bool:
        return any(t0 <= t < t1 for t0, t1 in self.cuts)

    def merge(self, other: VehicleFaults) -> VehicleFaults:
        """Add ``other``'s faults to these: rates and delays take the larger value, cuts
        add up, the earlier failure wins. Returns self."""
        self.loss = max(self.loss, other.loss)
        self.duplicate = max(self.duplicate, other.duplicate)
        self.latency = max(self.latency, other.latency)
        self.jitter = max(self.jitter, other.jitter)
        self.cuts.extend(other.cuts)
        if other.fail_at is not None:
            self.fail_at = other.fail_at if self.fail_at is None else min(self.fail_at,
                                                                          other.fail_at)
        return self

    @property
    def any_link_fault(self) -> bool:
        return bool(self.loss or self.latency or self.jitter or self.duplicate or self.cuts)


_KEYS = {"vehicles", "loss", "latency", "jitter", "duplicate", "cut", "fail_at"}


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def parse_faults(data: Any, n_vehicles: int, path: str = "faults") -> list[VehicleFaults]:
    """Validate a fault list (or ``{"faults": [...]}``) -> one VehicleFaults per vehicle."""
    if isinstance(data, dict) and set(data) == {"faults"}:
        data = data["faults"]
    out = [VehicleFaults() for _ in range(n_vehicles)]
    if data is None:
        return out
    problems: list[str] = []
    if not isinstance(data, list):
        raise FaultSpecError([f"{path}: must be a list of fault entries (got {data!r})"])
    for k, entry in enumerate(data):
        where = f"{path}[{k}]"
        if not isinstance(entry, dict):
            problems.append(f"{where}: must be a mapping (got {entry!r})")
            continue
        for key in sorted(set(entry) - _KEYS):
            problems.append(f"{where}.{key}: unknown key (got {entry[key]!r})")
        targets = _targets(entry.get("vehicles", "all"), n_vehicles, f"{where}.vehicles", problems)
        spec = VehicleFaults()
        for key in ("loss", "duplicate"):
            if key in entry:
                v = entry[key]
                if not _number(v) or not 0.0 <= v <= 1.0:
                    problems.append(f"{where}.{key}: must be a number in [0, 1] (got {v!r})")
                else:
                    setattr(spec, key, float(v))
        for key in ("latency", "jitter"):
            if key in entry:
                v = entry[key]
                if not _number(v) or v < 0:
                    problems.append(f"{where}.{key}: must be a number >= 0 [s] (got {v!r})")
                else:
                    setattr(spec, key, float(v))
        if "cut" in entry:
            v = entry["cut"]
            if (not isinstance(v, list) or len(v) != 2 or not all(map(_number, v))
                    or v[0] < 0 or v[1] <= v[0]):
                problems.append(f"{where}.cut: must be [t_start, t_end] with 0 <= t_start < "
                                f"t_end (got {v!r})")
            else:
                spec.cuts.append((float(v[0]), float(v[1])))
        if "fail_at" in entry:
            v = entry["fail_at"]
            if not _number(v) or v < 0:
                problems.append(f"{where}.fail_at: must be a time >= 0 [s] (got {v!r})")
            else:
                spec.fail_at = float(v)
        for i in targets:
            out[i].merge(spec)
    if problems:
        raise FaultSpecError(problems)
    return out


def _targets(v: Any, n: int, where: str, problems: list[str]) -> list[int]:
    if v == "all":
        return list(range(n))
    items = [v] if isinstance(v, int) and not isinstance(v, bool) else v
    if not isinstance(items, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) for i in items
    ):
        problems.append(f"{where}: must be 'all', an index or a list of indices (got {v!r})")
        return []
    bad = [i for i in items if not 0 <= i < n]
    if bad:
        problems.append(f"{where}: vehicle index out of range 0..{n - 1} (got {bad!r})")
        return [i for i in items if 0 <= i < n]
    return list(items)


def load_faults(path: str, n_vehicles: int) -> list[VehicleFaults]:
    """Read a YAML fault file."""
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise FaultSpecError([f"{path}: not valid YAML: {e}"]) from e
    except OSError as e:
        raise FaultSpecError([f"{path}: cannot read: {e.strerror}"]) from e
    return parse_faults(data, n_vehicles, path=f"{path}: faults")


def _vehicle_list(token: str, n: int, flag: str) -> Sequence[int] | str:
    if token == "all":
        return "all"
    try:
        return [int(x) for x in token.split(",")]
    except ValueError as e:
        raise FaultSpecError([f"{flag}: vehicle must be 'all' or indices (got {token!r})"]) from e


def faults_from_flags(
    n_vehicles: int,
    *,
    loss: float = 0.0,
    latency: float = 0.0,
    jitter: float = 0.0,
    duplicate: float = 0.0,
    cuts: Iterable[str] = (),
    failures: Iterable[str] = (),
) -> list[dict[str, Any]]:
    """CLI flags -> fault entries (``--cut VEH:T1:T2``, ``--fail VEH:T``)."""
    entries: list[dict[str, Any]] = []
    link = {k: v for k, v in
            (("loss", loss), ("latency", latency), ("jitter", jitter), ("duplicate", duplicate))
            if v}
    if link:
        entries.append({"vehicles": "all", **link})
    for c in cuts:
        parts = c.split(":")
        if len(parts) != 3:
            raise FaultSpecError([f"--cut: expected VEHICLES:T_START:T_END (got {c!r})"])
        try:
            t0, t1 = float(parts[1]), float(parts[2])
        except ValueError as e:
            raise FaultSpecError([f"--cut: times must be numbers (got {c!r})"]) from e
        entries.append({"vehicles": _vehicle_list(parts[0], n_vehicles, "--cut"),
                        "cut": [t0, t1]})
    for fl in failures:
        parts = fl.split(":")
        if len(parts) != 2:
            raise FaultSpecError([f"--fail: expected VEHICLES:TIME (got {fl!r})"])
        try:
            t = float(parts[1])
        except ValueError as e:
            raise FaultSpecError([f"--fail: time must be a number (got {fl!r})"]) from e
        entries.append({"vehicles": _vehicle_list(parts[0], n_vehicles, "--fail"),
                        "fail_at": t})
    return entries
