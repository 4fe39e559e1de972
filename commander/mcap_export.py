"""A run directory as MCAP, the log format robotics tools open (Foxglove, ROS 2 bags).

``flight.mcap`` holds the mission ticks of a run as typed channels, every message JSON
under a JSON schema named after Foxglove's well-known schemas, so Foxglove's 3-D panel
draws the flight with no plug-in:

=========================  ======================  =========================================
topic                      schema                  what
=========================  ======================  =========================================
``/tf``                    foxglove.FrameTransform ``world`` (x east, y north, z up, as the
                                                   3-D panel expects) -> ``ned`` (the mission
                                                   frame), once
``/obstacles``             foxglove.SceneUpdate    the mission's pillars, balls and boxes, once
``/vehicles``              foxglove.SceneUpdate    a sphere per vehicle (grey out of formation)
``/slots``                 foxglove.SceneUpdate    a small cube per active vehicle's slot
``/setpoints``             foxglove.SceneUpdate    an arrow per commanded velocity, from the
                                                   vehicle, 1 m per m/s
``/poses``                 foxglove.PosesInFrame   the positions of the vehicles seen
``/fleet``                 ivyswarm.FleetTick      per vehicle (in system id order): position,
                                                   slot, setpoint, slot error, active: the
                                                   numbers behind the scene, for the Plot
                                                   panel (``/fleet.vehicles[0].slot_error``)
=========================  ======================  =========================================

Positions stay in the mission frame (NED) and the ``/tf`` transform turns them up the right
way, so every value read back from the file is the value the run recorded. Message times
are the run's wall clock at each tick when events.jsonl dates the mission loop, else the
mission time from the epoch.

The schemas are written here from the fields used (Foxglove picks a renderer by schema
name and reads the JSON by field name).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from .replay import FlightRecord, ReplayError, load_record

WORLD, NED = "world", "ned"
NED_IN_WORLD = {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0}
"""Rotation of the NED axes in an east-north-up world: half a turn about (1, 1, 0)/sqrt 2,
which swaps x and y and flips z."""

ACTIVE_COLOUR = {"r": 0.12, "g": 0.47, "b": 0.71, "a": 1.0}
INACTIVE_COLOUR = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.6}
SLOT_COLOUR = {"r": 0.17, "g": 0.63, "b": 0.17, "a": 0.8}
SETPOINT_COLOUR = {"r": 0.84, "g": 0.15, "b": 0.16, "a": 1.0}
OBSTACLE_COLOUR = {"r": 0.55, "g": 0.34, "b": 0.29, "a": 0.5}
SLOT_SIZE = 0.1
"""[m] edge of a slot's cube."""


class McapError(ValueError):
    """The run directory cannot be converted."""


# --- schemas -------------------------------------------------------------------------

def _obj(title: str, **props: Any) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


def _num() -> dict[str, str]:
    return {"type": "number"}


_TIME = _obj("time", sec={"type": "integer", "minimum": 0},
             nsec={"type": "integer", "minimum": 0, "maximum": 999_999_999})
_VEC3 = _obj("foxglove.Vector3", x=_num(), y=_num(), z=_num())
_QUAT = _obj("foxglove.Quaternion", x=_num(), y=_num(), z=_num(), w=_num())
_POSE = _obj("foxglove.Pose", position=_VEC3, orientation=_QUAT)
_COLOUR = _obj("foxglove.Color", r=_num(), g=_num(), b=_num(), a=_num())


def _array(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": item}


_ENTITY = _obj(
    "foxglove.SceneEntity", timestamp=_TIME, frame_id={"type": "string"},
    id={"type": "string"}, lifetime=_obj("duration", sec={"type": "integer"},
                                         nsec={"type": "integer"}),
    frame_locked={"type": "boolean"},
    metadata=_array(_obj("foxglove.KeyValuePair", key={"type": "string"},
                         value={"type": "string"})),
    spheres=_array(_obj("foxglove.SpherePrimitive", pose=_POSE, size=_VEC3, color=_COLOUR)),
    cubes=_array(_obj("foxglove.CubePrimitive", pose=_POSE, size=_VEC3, color=_COLOUR)),
    cylinders=_array(_obj("foxglove.CylinderPrimitive", pose=_POSE, size=_VEC3,
                          bottom_scale=_num(), top_scale=_num(), color=_COLOUR)),
    arrows=_array(_obj("foxglove.ArrowPrimitive", pose=_POSE, shaft_length=_num(),
                       shaft_diameter=_num(), head_length=_num(), head_diameter=_num(),
                       color=_COLOUR)),
)

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransform": _obj(
        "foxglove.FrameTransform", timestamp=_TIME, parent_frame_id={"type": "string"},
        child_frame_id={"type": "string"}, translation=_VEC3, rotation=_QUAT),
    "foxglove.SceneUpdate": _obj(
        "foxglove.SceneUpdate",
        deletions=_array(_obj("foxglove.SceneEntityDeletion", timestamp=_TIME,
                              type={"type": "integer"}, id={"type": "string"})),
        entities=_array(_ENTITY)),
    "foxglove.PosesInFrame": _obj(
        "foxglove.PosesInFrame", timestamp=_TIME, frame_id={"type": "string"},
        poses=_array(_POSE)),
    "ivyswarm.FleetTick": _obj(
        "ivyswarm.FleetTick", timestamp=_TIME, t=_num(), vehicles=_array(_obj(
            "ivyswarm.VehicleTick", sysid={"type": "integer"}, active={"type": "boolean"},
            position=_VEC3, slot=_VEC3, setpoint=_VEC3,
            slot_error={"type": ["number", "null"]}))),
}
"""JSON schemas by name: Foxglove's well-known ones (the fields used here) and the tick."""


# --- messages ------------------------------------------------------------------------

def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vec(v: np.ndarray) -> dict[str, float | None]:
    # JSON has no NaN: a coordinate not known is null.
    return {k: (float(x) if math.isfinite(x) else None) for k, x in zip("xyz", v, strict=True)}


IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def arrow_orientations(d: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) turning +x onto each direction of ``d`` (M, 3), (M, 4).

    The shortest rotation: axis x × d, angle between them; a direction straight back is
    half a turn about z, and a zero vector keeps the identity."""
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    u = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
    q = np.stack([np.zeros(len(u)), -u[:, 2], u[:, 1], 1.0 + u[:, 0]], axis=1)  # (M, 4)
    back = q[:, 3] < 1e-9
    q[back] = (0.0, 0.0, 1.0, 0.0)
    q[norm[:, 0] == 0] = (0.0, 0.0, 0.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _obstacle_entity(obstacles, stamp: dict[str, int]) -> dict[str, Any]:
    lists: dict[str, list] = {"cylinder": [], "sphere": [], "cube": []}
    for o in obstacles:
        kind, centre, size = o.scene_primitive()
        item = {"pose": {"position": _vec(centre), "orientation": IDENTITY},
                "size": _vec(size), "color": OBSTACLE_COLOUR}
        if kind == "cylinder":
            item.update(bottom_scale=1.0, top_scale=1.0)
        lists[kind].append(item)
    cylinders, spheres, cubes = lists["cylinder"], lists["sphere"], lists["cube"]
    return {"timestamp": stamp, "frame_id": NED, "id": "obstacles",
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
            "cylinders": cylinders, "spheres": spheres, "cubes": cubes}


def _mission_wall_ns(run_dir: Path) -> int:
    """Wall clock of mission time 0 [ns since the epoch], from the mission event; 0 if the
    run directory does not date it."""
    try:
        lines = (run_dir / "events.jsonl").read_text(encoding="utf-8").splitlines()
    except OSError:
        return 0
    for line in lines:
        try:
            ev = json.loads(line)
        except ValueError:
            continue
        if ev.get("event") == "mission" and "wall" in ev:
            return int(round(float(ev["wall"]) * 1e9))
    return 0


def _template(obj: Any) -> str:
    """Compact JSON of ``obj`` in which every string value ``"@name@"`` is a ``%(name)s``
    slot: a tick's messages are these templates filled with numbers, about twenty times
    faster than building and encoding a dict per vehicle and tick."""
    text = json.dumps(obj, separators=(",", ":")).replace("%", "%%")
    return re.sub(r'"@(\w+)@"', r"%(\1)s", text)


def _vectors(a: np.ndarray) -> list[str]:
    """JSON Vector3 objects of the rows of ``a`` (M, 3); a coordinate not known is null
    (JSON has no NaN)."""
    cells = [repr(x) if math.isfinite(x) else "null" for x in a.ravel().tolist()]
    return [f'{{"x":{x},"y":{y},"z":{z}}}' for x, y, z in zip(*[iter(cells)] * 3, strict=True)]


def _quaternions(q: np.ndarray) -> list[str]:
    return [f'{{"x":{x!r},"y":{y!r},"z":{z!r},"w":{w!r}}}' for x, y, z, w in q.tolist()]


def write_mcap(record: FlightRecord, out: Path, wall_t0_ns: int = 0) -> Path:
    """Write ``record``'s mission ticks to ``out`` (see the module docstring)."""
    from mcap.writer import Writer

    out = Path(out)
    m = record.mission
    d = 2 * m.vehicles.radius
    sysids = record.sysids
    pose = {"position": "@p@", "orientation": IDENTITY}

    def entity(kind: str, s: int, **prims: Any) -> str:
        return _template({"timestamp": "@stamp@", "frame_id": NED, "id": f"{kind}/{s}",
                          "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                          "metadata": [{"key": "sysid", "value": str(s)}], **prims})

    sphere = {"x": d, "y": d, "z": d}
    vehicle_on = [entity("vehicle", s, spheres=[{"pose": pose, "size": sphere,
                                                 "color": ACTIVE_COLOUR}]) for s in sysids]
    vehicle_off = [entity("vehicle", s, spheres=[{"pose": pose, "size": sphere,
                                                  "color": INACTIVE_COLOUR}]) for s in sysids]
    cube = {"x": SLOT_SIZE, "y": SLOT_SIZE, "z": SLOT_SIZE}
    slot_t = [entity("slot", s, cubes=[{"pose": pose, "size": cube, "color": SLOT_COLOUR}])
              for s in sysids]
    arrow_t = [entity("setpoint", s, arrows=[{
        "pose": {"position": "@p@", "orientation": "@q@"}, "shaft_length": "@len@",
        "shaft_diameter": 0.03, "head_length": 0.08, "head_diameter": 0.08,
        "color": SETPOINT_COLOUR}]) for s in sysids]
    tick_t = [_template({"sysid": s, "active": "@active@", "position": "@p@", "slot": "@slot@",
                         "setpoint": "@sp@", "slot_error": "@err@"}) for s in sysids]
    pose_t = _template(pose)
    scene_t = _template({"deletions": [{"timestamp": "@stamp@", "type": 1, "id": ""}],
                         "entities": "@entities@"})
    poses_t = _template({"timestamp": "@stamp@", "frame_id": NED, "poses": "@poses@"})
    fleet_t = _template({"timestamp": "@stamp@", "t": "@t@", "vehicles": "@vehicles@"})

    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="ivyswarm")
        sid = {name: w.register_schema(name=name, encoding="jsonschema",
                                       data=json.dumps(s).encode()) for name, s in
               SCHEMAS.items()}

        def channel(topic: str, schema: str) -> int:
            return w.register_channel(topic=topic, message_encoding="json",
                                      schema_id=sid[schema])

        ch_tf = channel("/tf", "foxglove.FrameTransform")
        ch_obs = channel("/obstacles", "foxglove.SceneUpdate")
        ch_veh = channel("/vehicles", "foxglove.SceneUpdate")
        ch_slot = channel("/slots", "foxglove.SceneUpdate")
        ch_sp = channel("/setpoints", "foxglove.SceneUpdate")
        ch_poses = channel("/poses", "foxglove.PosesInFrame")
        ch_fleet = channel("/fleet", "ivyswarm.FleetTick")

        def put(ch: int, ns: int, text: str) -> None:
            w.add_message(channel_id=ch, log_time=ns, publish_time=ns, data=text.encode())

        t0 = wall_t0_ns + int(round(float(record.t[0]) * 1e9)) if len(record.t) else 0
        put(ch_tf, t0, json.dumps({
            "timestamp": _stamp(t0), "parent_frame_id": WORLD, "child_frame_id": NED,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": NED_IN_WORLD}))
        put(ch_obs, t0, json.dumps({"deletions": [], "entities": [
            _obstacle_entity(m.obstacle_set().obstacles, _stamp(t0))]}, allow_nan=False))
        slots = (record.slots if record.slots is not None
                 else np.full_like(record.pos, np.nan))
        seen_all = np.all(np.isfinite(record.pos), axis=-1)  # (T, N)
        has_slot_all = record.active & np.all(np.isfinite(slots), axis=-1)
        err_all = np.where(has_slot_all, np.linalg.norm(record.pos - slots, axis=-1), np.nan)
        cmd0 = np.nan_to_num(record.cmd)
        speed_all = np.linalg.norm(cmd0, axis=-1)  # (T, N)
        n = len(sysids)
        for k in range(len(record.t)):
            ns = wall_t0_ns + int(round(float(record.t[k]) * 1e9))
            sec, nsec = divmod(ns, 1_000_000_000)
            stamp = f'{{"sec":{sec},"nsec":{nsec}}}'
            act, seen, has_slot = record.active[k], seen_all[k], has_slot_all[k]
            p, sl, sp = _vectors(record.pos[k]), _vectors(slots[k]), _vectors(record.cmd[k])
            q = _quaternions(arrow_orientations(cmd0[k]))
            err = [repr(e) if math.isfinite(e) else "null" for e in err_all[k].tolist()]
            speed = speed_all[k].tolist()
            vehicles = [(vehicle_on if act[i] else vehicle_off)[i] % {"stamp": stamp, "p": p[i]}
                        for i in range(n) if seen[i]]
            slot_ents = [slot_t[i] % {"stamp": stamp, "p": sl[i]} for i in range(n)
                         if has_slot[i]]
            arrows = [arrow_t[i] % {"stamp": stamp, "p": p[i], "q": q[i], "len": repr(speed[i])}
                      for i in range(n) if seen[i] and act[i]]
            # Each update replaces the topic's entities: a vehicle that left is not drawn on.
            for ch, ents in ((ch_veh, vehicles), (ch_slot, slot_ents), (ch_sp, arrows)):
                put(ch, ns, scene_t % {"stamp": stamp, "entities": "[" + ",".join(ents) + "]"})
            put(ch_poses, ns, poses_t % {"stamp": stamp, "poses": "[" + ",".join(
                pose_t % {"p": p[i]} for i in range(n) if seen[i]) + "]"})
            rows = [tick_t[i] % {"active": "true" if act[i] else "false", "p": p[i],
                                 "slot": sl[i], "sp": sp[i], "err": err[i]} for i in range(n)]
            put(ch_fleet, ns, fleet_t % {"stamp": stamp, "t": repr(float(record.t[k])),
                                         "vehicles": "[" + ",".join(rows) + "]"})
        w.finish()
    return out


def write_run_mcap(run_dir: Path, out: Path | None = None) -> Path:
    """Convert a run directory to MCAP (default ``RUN_DIR/flight.mcap``)."""
    run_dir = Path(run_dir)
    try:
        record = load_record(run_dir)
    except ReplayError as e:
        raise McapError(str(e)) from e
    return write_mcap(record, out or run_dir / "flight.mcap", _mission_wall_ns(run_dir))
