"""Missions: YAML in, one typed and validated :class:`Mission` out.

The simulator, the ground station and the benchmarks all read the same object, built
once at load time. Every problem with the input (unknown keys, wrong types, bad ranges,
obstacles on top of the start, formations that do not fit the fleet, unknown solvers) is
collected and raised together as one :class:`MissionError` whose lines each name the
field path and the offending value, e.g. ``formations[1].spacing: must be > 0 (got -1.0)``.

Frame: the mission frame is NED (x north, y east, z down) [m], anchored at an optional
geographic ``origin``; the ground is ``z = 0``, altitude is ``-z``. Points can be written
as NED lists ``[n, e, d]`` or as ``{north, east, alt}`` mappings; leader waypoints may
also be ``[n, e]`` (flown at ``leader.altitude``). Angles in YAML are degrees.
"""

from __future__ import annotations

import math
import operator
from functools import reduce
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from commander import formation as fm
from commander.obstacles import SHAPES, Box, Cylinder, ObstacleSet, Sphere

if TYPE_CHECKING:  # the parameter classes belong to other modules; imported when converted
    from commander.arrival import ArrivalRule
    from commander.avoidance import AvoidanceParams
    from commander.controller import ControllerParams
    from commander.failsafe import DroppedObstacleParams, SafetySettings
    from commander.game import GameParams
    from sitl.physics import PhysicsParams

KNOWN_SOLVERS = ("ivya-nash", "ivya", "ipso", "ga", "aco", "apf")
"""Solver names accepted when the solver registry cannot be imported."""


class MissionError(ValueError):
    """A mission that cannot be flown; ``problems`` lists every reason, one per line."""

    def __init__(self, problems: list[str], source: str = "<mission>"):
        self.problems = list(problems)
        self.source = source
        n = len(self.problems)
        head = f"{source}: {n} problem{'s' if n != 1 else ''}"
        super().__init__(head + "".join(f"\n  - {p}" for p in self.problems))


def available_solvers() -> list[str]:
    """Names of the solvers a mission may select (the registry when importable)."""
    try:
        from commander.solvers import available

        return list(available())
    except (ImportError, AttributeError):
        return list(KNOWN_SOLVERS)


# ---------------------------------------------------------------------------------------
# Field types


def _point(value: Any) -> Any:
    """Accept ``{north, east[, alt]}`` for a point; returns an NED list (or [n, e])."""
    if isinstance(value, dict):
        keys = set(value)
        if not {"north", "east"} <= keys or keys - {"north", "east", "alt"}:
            raise ValueError("a point mapping has keys north, east and optionally alt")
        out = [value["north"], value["east"]]
        if "alt" in value:
            alt = value["alt"]
            out.append(-alt if isinstance(alt, int | float) and not isinstance(alt, bool) else alt)
        return out
    return value


Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
PosInt = Annotated[int, Field(ge=1)]
Unit = Annotated[float, Field(ge=0, le=1)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Point3 = Annotated[list[float], BeforeValidator(_point), Field(min_length=3, max_length=3)]
Point23 = Annotated[list[float], BeforeValidator(_point), Field(min_length=2, max_length=3)]
Range = Annotated[list[float], Field(min_length=2, max_length=2)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


# ---------------------------------------------------------------------------------------
# Sections


class Origin(_Model):
    """Geographic anchor of the mission frame (WGS84 degrees, AMSL metres)."""

    lat: Annotated[float, Field(ge=-90, le=90)]
    lon: Annotated[float, Field(ge=-180, le=180)]
    alt: float = 0.0


class Layout(_Model):
    """Where the vehicles stand before take-off, on the ground (z = 0 unless given)."""

    type: Literal["grid", "explicit"] = "grid"
    rows: PosInt | None = None
    columns: PosInt | None = None
    spacing: Pos = 1.0
    """Distance between neighbours in a row [m]."""
    row_spacing: Pos | None = None
    """Distance between rows [m] (default: spacing)."""
    origin: Vec2 = [0.0, 0.0]
    """[north, east] of the centre of the layout [m]."""
    heading: float = 0.0
    """Direction the rows face [deg, 0 = north]."""
    positions: list[Point23] | None = None
    """Explicit positions [n, e] or [n, e, d] (or {north, east, alt}) [m]."""

    @model_validator(mode="after")
    def _form(self) -> Layout:
        if self.type == "explicit" and self.positions is None:
            raise ValueError("an explicit layout needs positions")
        if self.type == "grid" and self.positions is not None:
            raise ValueError("positions belong to an explicit layout (type: explicit)")
        return self


class Vehicles(_Model):
    count: PosInt
    radius: Pos = 0.15
    """Vehicle radius [m]; two vehicles collide below 2 * radius."""
    layout: Layout = Layout()


class Trigger(_Model):
    """When a formation takes over: from the start, at a waypoint index, or at a time."""

    waypoint: Annotated[int, Field(ge=0)] | None = None
    time: NonNeg | None = None

    @model_validator(mode="before")
    @classmethod
    def _start(cls, value: Any) -> Any:
        if value == "start" or value is None:
            return {}
        if isinstance(value, str):
            raise ValueError("use 'start', {waypoint: k} or {time: t}")
        return value

    @model_validator(mode="after")
    def _one(self) -> Trigger:
        if self.waypoint is not None and self.time is not None:
            raise ValueError("give either waypoint or time, not both")
        return self

    @property
    def is_start(self) -> bool:
        return self.waypoint is None and self.time is None


class Formation(_Model):
    """One formation of the sequence; offsets are in the leader frame (fwd, right, down)."""

    shape: str
    spacing: Pos = 1.0
    """Neighbour distance across the shape [m]."""
    row_spacing: Pos | None = None
    """Distance between rows along the direction of travel [m]."""
    rows: PosInt | None = None
    columns: PosInt | None = None
    angle: Annotated[float, Field(gt=0, lt=90)] = 45.0
    """V half-angle [deg]."""
    radius: Pos | None = None
    """Circle radius [m] (default from spacing)."""
    offsets: list[Vec3] | None = None
    """Custom slots [forward, right, down] [m]."""
    at: Trigger = Trigger()

    @field_validator("shape")
    @classmethod
    def _shape(cls, v: str) -> str:
        if v not in fm.FORMATIONS:
            raise ValueError(f"unknown formation shape (choose from {', '.join(fm.FORMATIONS)})")
        return v

    @model_validator(mode="after")
    def _offsets(self) -> Formation:
        if self.shape == "custom" and not self.offsets:
            raise ValueError("a custom formation needs offsets")
        if self.shape != "custom" and self.offsets is not None:
            raise ValueError("offsets belong to a custom formation (shape: custom)")
        return self

    def spec(self) -> fm.FormationSpec:
        return fm.FormationSpec(
            shape=self.shape,
            spacing=self.spacing,
            row_spacing=self.row_spacing,
            rows=self.rows,
            columns=self.columns,
            angle=self.angle,
            radius=self.radius,
            offsets=None if self.offsets is None else tuple(tuple(o) for o in self.offsets),
        )


def _heading(value: Any) -> Any:
    if value in ("path", "along_path"):
        return "path"
    if isinstance(value, dict) and set(value) == {"fixed"}:
        value = value["fixed"]
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    raise ValueError("heading is 'path' or a fixed heading in degrees")


class Leader(_Model):
    """The virtual leader the formation follows."""

    waypoints: Annotated[list[Point23], Field(min_length=1)]
    """[n, e] (at ``altitude``), [n, e, d] NED, or {north, east, alt} [m]."""
    speed: Pos
    """Leader ground speed [m/s]."""
    altitude: Pos = 1.5
    """Flight altitude for waypoints given without one [m]."""
    heading: Annotated[Literal["path"] | float, BeforeValidator(_heading)] = "path"
    """'path' (face along the current segment) or a fixed heading [deg]."""
    start_delay: NonNeg = 0.0
    """Time the leader waits at the first waypoint while the swarm assembles [s]."""

    def waypoints_ned(self) -> np.ndarray:
        """(K, 3) [m, NED]."""
        return np.array([w if len(w) == 3 else [*w, -self.altitude] for w in self.waypoints])


# Obstacles: one YAML model per shape class of commander.obstacles (its ``type`` takes the
# names the shape is registered under), selected through SHAPES.


class SphereObstacle(_Model):
    type: Literal[Sphere.names]
    center: Point3
    """[n, e, d] NED or {north, east, alt} [m]."""
    radius: Pos
    name: str | None = None

    def shape(self) -> Sphere:
        return SHAPES[self.type](center=tuple(self.center), radius=self.radius)


class PillarObstacle(_Model):
    type: Literal[Cylinder.names]
    center: Vec2
    """[north, east] of the axis [m]."""
    radius: Pos
    height: Pos
    """Altitude of the top [m]."""
    base: float = 0.0
    """Altitude of the bottom [m]."""
    name: str | None = None

    @model_validator(mode="after")
    def _span(self) -> PillarObstacle:
        if self.height <= self.base:
            raise ValueError(f"height must be above base (got {self.height} <= {self.base})")
        return self

    def shape(self) -> Cylinder:
        return SHAPES[self.type](
            center_xy=tuple(self.center), radius=self.radius, z_min=-self.height, z_max=-self.base
        )


class BoxObstacle(_Model):
    """Axis-aligned box: NED corners ``lo``/``hi``, or a footprint ``center`` + ``size``."""

    type: Literal[Box.names]
    lo: Point3 | None = None
    hi: Point3 | None = None
    center: Vec2 | None = None
    """[north, east] of the footprint centre [m]."""
    size: Annotated[list[Pos], Field(min_length=3, max_length=3)] | None = None
    """[length north, width east, height] [m]."""
    base: float = 0.0
    """Altitude of the bottom for the center/size form [m]."""
    name: str | None = None

    @model_validator(mode="after")
    def _form(self) -> BoxObstacle:
        corners = self.lo is not None and self.hi is not None
        footprint = self.center is not None and self.size is not None
        partial = (self.lo is None) != (self.hi is None) or (self.center is None) != (
            self.size is None
        )
        if corners == footprint or partial:
            raise ValueError("give either lo and hi, or center and size")
        if corners and not all(a < b for a, b in zip(self.lo, self.hi, strict=True)):
            raise ValueError(f"lo must be below hi on every axis (got {self.lo}, {self.hi})")
        return self

    def corners(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        if self.lo is not None and self.hi is not None:
            return tuple(self.lo), tuple(self.hi)
        (cn, ce), (ln, we, h) = self.center, self.size
        lo = (cn - ln / 2, ce - we / 2, -(self.base + h))
        hi = (cn + ln / 2, ce + we / 2, -self.base)
        return lo, hi

    def shape(self) -> Box:
        lo, hi = self.corners()
        return SHAPES[self.type](lo=lo, hi=hi)


_OBSTACLE_MODELS: dict[type, type[_Model]] = {
    Sphere: SphereObstacle,
    Cylinder: PillarObstacle,
    Box: BoxObstacle,
}
"""The YAML model of each shape class; its ``type`` takes the shape's registered names."""


def _obstacle_tag(value: Any) -> str | None:
    kind = value.get("type") if isinstance(value, dict) else getattr(value, "type", None)
    cls = SHAPES.get(kind) if isinstance(kind, str) else None
    return f"#{cls.kind}" if cls in _OBSTACLE_MODELS else None


ObstacleSpec = Annotated[
    reduce(operator.or_, [Annotated[model, Tag(f"#{cls.kind}")]
                          for cls, model in _OBSTACLE_MODELS.items()]),
    Discriminator(
        _obstacle_tag,
        custom_error_type="obstacle_type",
        custom_error_message="unknown obstacle type",
    ),
]


class Solver(_Model):
    """The solver of the per-tick game, selected by registry name."""

    name: str = "ivya-nash"
    population: PosInt = 20
    iterations: PosInt = 100
    mode: Literal["joint", "per-vehicle"] | None = None
    """None: the solver's own default."""
    warm_start: bool = False
    """Seed each tick's search with the previous tick's solution (reported as such)."""
    p_chaos: Unit | None = None
    """Chaotic perturbation probability of IVYA-C (None: solver default)."""
    options: dict[str, Any] = {}
    """Further solver-specific options, passed through by name."""

    @field_validator("name")
    @classmethod
    def _known(cls, v: str) -> str:
        names = available_solvers()
        if v not in names:
            raise ValueError(f"unknown solver (choose from {', '.join(names)})")
        return v


class Controller(_Model):
    """Gains of the game, the avoidance field and the total controller (DESIGN 5.2-5.5)."""

    rate: Pos = 20.0
    """Control rate [Hz]."""
    alpha: Unit = 0.7
    """Blend u = alpha v_formation + (1 - alpha) v_obs."""
    smoothing: Annotated[float, Field(gt=0, le=1)] = 0.5
    """a_s of v_cmd = a_s u + (1 - a_s) v_cmd_prev."""
    v_max: Pos = 1.0
    """Speed bound of strategies and commands [m/s]."""
    k_a: Pos = 1.0
    """Attraction gain of the avoidance field [1/s]."""
    k_r: NonNeg = 0.25
    """Repulsion gain [m^3/s]."""
    k_v: Pos = 1.0
    """Field-to-velocity gain."""
    d_safe: Pos = 1.0
    """Obstacle influence distance [m]."""
    mu: Annotated[float, Field(gt=-1, lt=1)] = -0.3
    """Orthogonal-projection threshold on cos(chi)."""
    d2: Annotated[float, Field(gt=-1, le=1)] = 0.0
    """Upper end of the smooth projection step."""
    v_m: Pos | None = None
    """Field saturation [m/s] (default: v_max)."""
    hard_radius: NonNeg = 0.3
    """Surface distance below which the field never projects [m]."""
    hard_ramp: NonNeg = 0.1
    """Width of the blend out of the hard zone [m]."""
    tie_break: NonNeg = 0.3
    """Minimum sideways push head-on, as a fraction of the removed push."""
    feedforward: bool = True
    """Feed each slot's velocity forward into the avoidance field's attraction."""
    horizon: Pos | None = 0.3
    """Prediction horizon of the geofence and separation filter [s] (one tick plus the
    vehicles' velocity lag); null = one control period."""
    filter_iterations: PosInt | None = None
    """Passes of the separation filter (default: the controller's)."""
    eta1: NonNeg = 1.0
    """Game weight: action change."""
    eta2: NonNeg = 32.0
    """Game weight: distance to own slot."""
    eta3: NonNeg = 2.0
    """Game weight: separation from other vehicles."""
    eta4: NonNeg = 50.0
    """Game weight: obstacle clearance."""
    d_sep: Pos = 0.6
    """Separation distance of the game [m]."""
    d_obs: Pos = 0.6
    """Obstacle clearance margin of the game [m]."""
    spread: NonNeg = 0.0
    """Weight of Var_i(J_i) in the fitness."""

    @model_validator(mode="after")
    def _steps(self) -> Controller:
        if self.d2 <= self.mu:
            raise ValueError(f"d2 must be above mu (got d2={self.d2}, mu={self.mu})")
        return self


class Geofence(_Model):
    north: Range
    east: Range
    alt: Range

    @model_validator(mode="after")
    def _ordered(self) -> Geofence:
        for axis in ("north", "east", "alt"):
            lo, hi = getattr(self, axis)
            if lo >= hi:
                raise ValueError(f"{axis} range must be [min, max] with min < max (got {lo}, {hi})")
        return self

    def box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """NED corners (lo, hi)."""
        return (
            (self.north[0], self.east[0], -self.alt[1]),
            (self.north[1], self.east[1], -self.alt[0]),
        )


class LowBattery(_Model):
    threshold: Unit = 0.2
    """Remaining charge fraction that triggers the action."""
    action: Literal["land", "rtl", "hold"] = "land"


class Safety(_Model):
    geofence: Geofence | None = None
    min_separation: Pos = 0.5
    """Separation the safety filter enforces [m]."""
    link_loss: Literal["hold", "land"] = "hold"
    stale_timeout: Pos = 1.0
    """Telemetry older than this marks a vehicle stale [s]."""
    min_vehicles: PosInt = 1
    """Abort the mission (land all) below this many healthy vehicles."""
    low_battery: LowBattery = LowBattery()
    mode_change: Literal["release", "land"] = "release"
    """A vehicle that leaves OFFBOARD mid-mission (a pilot took over, PX4's own failsafe):
    ``release`` leaves it to whoever has it now, ``land`` sends it LAND."""
    land_timeout: Pos = 30.0
    """Time PX4 may take, after the descent, to detect the landing and disarm [s] (PX4 v1.15
    SITL disarmed 12-26 s after LAND from 1.5 m). The wait is height / 0.5 m/s + this."""
    arm_timeout: Pos = 60.0
    """How long preflight waits for PX4's pre-arm checks and arming is retried while PX4
    answers 'temporarily rejected' [s] (PX4 v1.15 SIH SITL: 31-39 s after launch)."""
    dropped_uncertainty_growth: NonNeg = 0.25
    """A vehicle outside the formation is an obstacle at its last known position, with an
    uncertainty radius growing by this much per second of data age [m/s] ..."""
    dropped_uncertainty_max: NonNeg = 0.3
    """... up to this bound [m] (PX4 holds a hover within a few decimetres)."""


class Downwash(_Model):
    radius: NonNeg = 0.0
    """0 disables downwash [m]."""
    depth: Pos = 1.5
    accel: NonNeg = 3.0


class Wind(_Model):
    mean: Point3 = [0.0, 0.0, 0.0]
    """Steady wind [m/s, NED]."""
    gust_sigma: NonNeg = 0.0
    gust_tau: Pos = 2.0


class Dropout(_Model):
    """A vehicle leaving the formation (lands in place) at a mission time."""

    vehicle: Annotated[int, Field(ge=0)]
    time: NonNeg


class Simulation(_Model):
    pos_noise: NonNeg = 0.05
    """Position measurement noise sigma [m]."""
    vel_noise: NonNeg = 0.05
    """Velocity measurement noise sigma [m/s]."""
    delay: NonNeg = 0.02
    """One-way link latency [s], applied to telemetry and to setpoints."""
    packet_loss: Annotated[float, Field(ge=0, lt=1)] = 0.0
    """Probability that a setpoint is lost (the vehicle keeps its previous one)."""
    downwash: Downwash = Downwash()
    wind: Wind = Wind()
    seed: Annotated[int, Field(ge=0)] = 0
    speed_factor: Pos = 1.0
    """Emulator/commander time scale (PX4_SIM_SPEED_FACTOR); no effect in-process."""
    physics_rate: Pos = 50.0
    """Physics integration rate [Hz] (longest physics substep = 1 / rate)."""
    time_limit: Pos | None = None
    """Give up after this mission time [s] (default: 1.5 x arrival time + 30 s)."""
    arrival_tolerance: Pos = 0.2
    """All vehicles within this of their final slot [m] ..."""
    arrival_hold: NonNeg = 1.0
    """... for this long [s] ends the mission."""
    arrival_share: Annotated[float, Field(gt=0, le=1)] = 0.9
    """Share of the hold window's ticks each vehicle's low-passed error must be within the
    tolerance (see ``commander.arrival``)."""
    arrival_tau: Pos = 0.5
    """Time constant of the low-pass of the slot error the arrival test judges [s]."""
    dropouts: list[Dropout] = []


class Recording(_Model):
    output_dir: str = "runs"
    telemetry_rate: Pos | None = None
    """Rows per vehicle and second of the telemetry CSV [Hz]; null: one per control tick."""
    tlog: bool = True
    plots: bool = True
    nash_gap_every: Annotated[int, Field(ge=0)] = 1
    """Compute the Nash gap of the solution every k-th control tick (0: never). It is a
    diagnostic (N best responses per tick), kept out of the solver's time."""


class MetricsOptions(_Model):
    eps_rec: Pos = 0.1
    """Recovery tolerance [m]."""
    rec_hold: Pos = 1.0
    """Recovery hold time [s]."""


class Mission(_Model):
    """A validated mission. Build with :func:`load_mission` or :func:`parse_mission`."""

    name: str
    description: str = ""
    origin: Origin | None = None
    vehicles: Vehicles
    formations: Annotated[list[Formation], Field(min_length=1)]
    leader: Leader
    obstacles: list[ObstacleSpec] = []
    solver: Solver = Solver()
    controller: Controller = Controller()
    safety: Safety = Safety()
    simulation: Simulation = Simulation()
    recording: Recording = Recording()
    metrics: MetricsOptions = MetricsOptions()

    # -- geometry --------------------------------------------------------------------

    @property
    def n(self) -> int:
        return self.vehicles.count

    def initial_positions(self) -> np.ndarray:
        """Where the vehicles stand before take-off, (N, 3) [m, NED]."""
        return _layout_positions(self.vehicles)

    def leader_path(self) -> fm.LeaderPath:
        h = self.leader.heading
        return fm.LeaderPath(
            waypoints=self.leader.waypoints_ned(),
            speed=self.leader.speed,
            heading=None if h == "path" else math.radians(h),
            start_delay=self.leader.start_delay,
        )

    def formation_schedule(self) -> fm.FormationSchedule:
        times = self.leader_path().waypoint_times()
        stages = []
        for f in self.formations:
            if f.at.waypoint is not None:
                t0 = float(times[min(f.at.waypoint, len(times) - 1)])
            else:
                t0 = f.at.time or 0.0
            stages.append(fm.FormationStage(spec=f.spec(), start_time=t0))
        return fm.FormationSchedule(tuple(stages))

    @property
    def arrival_time(self) -> float:
        return self.leader_path().arrival_time

    @property
    def time_limit(self) -> float:
        tl = self.simulation.time_limit
        return tl if tl is not None else 1.5 * self.arrival_time + 30.0

    @property
    def spacing(self) -> float:
        """Nominal neighbour spacing L of the first formation [m]."""
        return self.formations[0].spacing

    def obstacle_set(self) -> ObstacleSet:
        return ObstacleSet([o.shape() for o in self.obstacles])

    def geofence_box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        g = self.safety.geofence
        return None if g is None else g.box()

    # -- parameters of the other modules ---------------------------------------------

    def game_params(self) -> GameParams:
        from commander.game import GameParams

        c = self.controller
        return GameParams(
            eta1=c.eta1,
            eta2=c.eta2,
            eta3=c.eta3,
            eta4=c.eta4,
            d_sep=c.d_sep,
            d_obs=c.d_obs,
            v_max=c.v_max,
            spread=c.spread,
        )

    def avoidance_params(self) -> AvoidanceParams:
        from commander.avoidance import AvoidanceParams

        c = self.controller
        return AvoidanceParams(
            k_a=c.k_a,
            k_r=c.k_r,
            k_v=c.k_v,
            d_safe=c.d_safe,
            mu=c.mu,
            d2=c.d2,
            v_m=c.v_max if c.v_m is None else c.v_m,
            hard_radius=c.hard_radius,
            hard_ramp=c.hard_ramp,
            tie_break=c.tie_break,
        )

    def controller_params(self) -> ControllerParams:
        from commander.controller import ControllerParams

        c = self.controller
        return ControllerParams(
            alpha=c.alpha,
            smoothing=c.smoothing,
            v_max=c.v_max,
            dt=1.0 / c.rate,
            min_separation=self.safety.min_separation,
            geofence=self.geofence_box(),
            horizon=c.horizon,
            **({} if c.filter_iterations is None else {"filter_iterations": c.filter_iterations}),
        )

    def arrival_rule(self) -> ArrivalRule:
        from commander.arrival import ArrivalRule

        s = self.simulation
        return ArrivalRule(tolerance=s.arrival_tolerance, hold=s.arrival_hold,
                           share=s.arrival_share, tau=s.arrival_tau)

    def safety_settings(self) -> SafetySettings:
        from commander.failsafe import SafetySettings

        s = self.safety
        return SafetySettings(
            stale_timeout=s.stale_timeout, link_loss=s.link_loss, mode_change=s.mode_change,
            geofence=self.geofence_box(), low_battery_threshold=s.low_battery.threshold,
            low_battery_action=s.low_battery.action, min_vehicles=s.min_vehicles)

    def dropped_obstacle_params(self) -> DroppedObstacleParams:
        from commander.failsafe import DroppedObstacleParams

        s = self.safety
        return DroppedObstacleParams(growth=s.dropped_uncertainty_growth,
                                     max_radius=s.dropped_uncertainty_max)

    def physics_params(self) -> PhysicsParams:
        from sitl.physics import PhysicsParams

        s = self.simulation
        return PhysicsParams(
            wind_mean=tuple(s.wind.mean),
            gust_sigma=s.wind.gust_sigma,
            gust_tau=s.wind.gust_tau,
            downwash_radius=s.downwash.radius,
            downwash_depth=s.downwash.depth,
            downwash_accel=s.downwash.accel,
            pos_noise=s.pos_noise,
            vel_noise=s.vel_noise,
            # A hair above 1/rate, so that a segment of exactly k substeps is not split
            # into k + 1 by rounding in physics.step's ceil(dt / max_substep).
            max_substep=(1.0 + 1e-9) / s.physics_rate,
        )

    @property
    def solver_name(self) -> str:
        return self.solver.name

    def solver_options(self, method: str | None = None) -> dict[str, Any]:
        """Keyword arguments for ``commander.solvers.solve`` (without game, rng, warm_start).

        Options that belong to the mission's own solver (``p_chaos``, ``options``) are
        left out when another ``method`` is asked for, so any registry method can fly
        the mission with the same budget.
        """
        s = self.solver
        own = method is None or method == s.name
        out: dict[str, Any] = {"population": s.population, "iterations": s.iterations}
        if own:
            out["mode"] = s.mode
            if s.p_chaos is not None:
                out["p_chaos"] = s.p_chaos
            out.update(s.options)
        return out

    # -- serialisation ---------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists, dicts, numbers, strings) that parses back to this mission."""
        return self.model_dump(mode="json", exclude_none=True)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def with_overrides(self, **overrides: Any) -> Mission:
        """A copy with fields replaced, validated again.

        A key is a section name with a mapping (``simulation={"delay": 0.0}``) or a field
        name that occurs in exactly one section (``iterations=20``, ``time_limit=5.0``);
        ``solver="ga"`` selects a solver by name.
        """
        data = self.to_dict()
        sections = [k for k, f in type(self).model_fields.items() if _is_section(f.annotation)]
        for key, value in overrides.items():
            if key == "solver" and isinstance(value, str):
                data["solver"] = {**data.get("solver", {}), "name": value}
            elif key in type(self).model_fields:
                if isinstance(value, dict) and key in sections:
                    data[key] = {**data.get(key, {}), **value}
                else:
                    data[key] = value
            else:
                owners = [
                    s for s in sections if key in type(self).model_fields[s].annotation.model_fields
                ]
                if len(owners) != 1:
                    where = "no section" if not owners else f"sections {owners}"
                    raise TypeError(f"override {key!r} matches {where}")
                data[owners[0]] = {**data.get(owners[0], {}), key: value}
        return parse_mission(data, source=f"{self.name} (overridden)")


def _is_section(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, _Model)


def _layout_positions(v: Vehicles) -> np.ndarray:
    lay = v.layout
    if lay.type == "explicit":
        pts = np.array([[*p, 0.0] if len(p) == 2 else p for p in lay.positions or []], float)
        return pts.reshape(-1, 3)
    spec = fm.FormationSpec(
        shape="grid",
        spacing=lay.spacing,
        row_spacing=lay.row_spacing,
        rows=lay.rows,
        columns=lay.columns,
    )
    r = fm.formation_offsets(spec, v.count)  # (N, 3) forward, right, down
    ground = np.array([lay.origin[0], lay.origin[1], 0.0])
    return fm.slot_positions(ground, math.radians(lay.heading), r)


# ---------------------------------------------------------------------------------------
# Errors


def _fmt(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(part, str) and part.startswith("#"):
            continue  # a tag of the obstacle union, not a field
        else:
            out += f".{part}" if out else str(part)
    return out or "<mission>"


_MESSAGES = {
    "extra_forbidden": "unknown field",
    "missing": "required field missing",
    "float_type": "must be a number",
    "int_type": "must be an integer",
    "bool_type": "must be true or false",
    "string_type": "must be a string",
    "list_type": "must be a list",
    "dict_type": "must be a mapping",
    "model_type": "must be a mapping",
    "model_attributes_type": "must be a mapping",
    "finite_number": "must be a finite number",
}


def _problem(err: dict[str, Any]) -> str:
    kind, ctx, loc = err["type"], err.get("ctx") or {}, tuple(err["loc"])
    value = err.get("input")
    if kind == "obstacle_type":
        loc = (*loc, "type")
        value = value.get("type") if isinstance(value, dict) else value
        msg = f"unknown obstacle type (choose from {', '.join(SHAPES)})"
    elif kind in _MESSAGES:
        msg = _MESSAGES[kind]
    elif kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<"}.get(kind, "<=")
        bound = next(iter(ctx.values()))
        shown = f"{bound:g}" if isinstance(bound, int | float) else bound
        msg = f"must be {op} {shown}"
    elif kind == "literal_error":
        msg = f"must be one of {ctx.get('expected')}"
    elif kind == "too_short":
        msg = f"must have at least {ctx.get('min_length')} items"
    elif kind == "too_long":
        msg = f"must have at most {ctx.get('max_length')} items"
    elif kind in ("value_error", "assertion_error"):
        msg = str(ctx.get("error", err["msg"]))
    else:
        msg = err["msg"]
    if kind == "missing":
        return f"{_path(loc)}: {msg}"
    return f"{_path(loc)}: {msg} (got {_fmt(value)})"


# ---------------------------------------------------------------------------------------
# Cross-field checks, run on every section that parsed


def _semantic_problems(sec: dict[str, Any]) -> list[str]:
    out: list[str] = []
    veh: Vehicles | None = sec.get("vehicles")
    forms: list[tuple[int, Formation]] | None = sec.get("formations")
    leader: Leader | None = sec.get("leader")
    obstacles: list[tuple[int, Any]] = sec.get("obstacles", [])
    safety: Safety | None = sec.get("safety", Safety())
    sim: Simulation | None = sec.get("simulation", Simulation())

    start: np.ndarray | None = None
    if veh is not None:
        lay = veh.layout
        if lay.type == "explicit":
            got = len(lay.positions or [])
            if got != veh.count:
                out.append(
                    f"vehicles.layout.positions: {got} positions for {veh.count} vehicles "
                    f"(got {got})"
                )
        elif lay.rows is not None and lay.columns is not None:
            if lay.rows * lay.columns < veh.count:
                out.append(
                    f"vehicles.layout: a {lay.rows}x{lay.columns} grid has fewer places than "
                    f"{veh.count} vehicles (got rows={lay.rows}, columns={lay.columns})"
                )
        if not out:
            start = _layout_positions(veh)
            d = _min_pair_distance(start)
            if d < 2 * veh.radius:
                out.append(
                    f"vehicles.layout: vehicles closer than 2 * radius = {2 * veh.radius:g} m "
                    f"at the start (got {d:.3g} m)"
                )

    path = None
    if leader is not None:
        path = fm.LeaderPath(leader.waypoints_ned(), leader.speed)
    if forms is not None:
        for i, f in forms:
            where = f"formations[{i}]"
            if i == 0 and not f.at.is_start:
                out.append(
                    f"{where}.at: the first formation applies from the start "
                    f"(got {f.at.model_dump(exclude_none=True)})"
                )
            if i > 0 and f.at.is_start:
                out.append(f"{where}.at: only the first formation applies from the start")
            if leader is not None and f.at.waypoint is not None:
                k = len(leader.waypoints)
                if f.at.waypoint >= k:
                    out.append(
                        f"{where}.at.waypoint: index beyond the {k} waypoints "
                        f"(got {f.at.waypoint})"
                    )
            if veh is not None:
                cap = f.spec().capacity()
                if cap is not None and cap != veh.count:
                    what = "more" if cap > veh.count else "fewer"
                    out.append(
                        f"{where}: the {f.shape} has {what} slots than vehicles "
                        f"(got {cap} slots for {veh.count} vehicles)"
                    )
                    continue
                if f.shape in ("grid", "square") and (f.rows or 0) > veh.count:
                    out.append(
                        f"{where}.rows: more rows than vehicles "
                        f"(got {f.rows} for {veh.count} vehicles)"
                    )
                    continue
                d = _min_pair_distance(f.spec().slots(veh.count))
                if d < 2 * veh.radius:
                    out.append(
                        f"{where}: slots closer than 2 * radius = {2 * veh.radius:g} m "
                        f"(got {d:.3g} m)"
                    )
        if path is not None and leader is not None:
            times = path.waypoint_times() + leader.start_delay
            t = [
                float(times[min(f.at.waypoint, len(times) - 1)])
                if f.at.waypoint is not None
                else (f.at.time or 0.0)
                for _, f in forms
            ]
            for k in range(1, len(t)):
                if t[k] < t[k - 1]:
                    out.append(
                        f"formations[{forms[k][0]}].at: starts before formations[{forms[k - 1][0]}]"
                        f" (got t={t[k]:g} s < {t[k - 1]:g} s)"
                    )

    # Obstacles on top of the start: the initial positions (on the ground and in the
    # hover at the first waypoint's altitude) and the first formation's slots at t = 0.
    if obstacles and veh is not None and start is not None:
        oset = ObstacleSet([o.shape() for _, o in obstacles])
        probes = [("initial position", start)]
        if leader is not None:
            hover = start.copy()
            hover[:, 2] = leader.waypoints_ned()[0, 2]
            probes.append(("hover position", hover))
            if forms and forms[0][0] == 0:
                try:
                    lp = fm.LeaderPath(
                        leader.waypoints_ned(),
                        leader.speed,
                        None if leader.heading == "path" else math.radians(leader.heading),
                    )
                    pose = lp.pose(0.0)
                    r = forms[0][1].spec().slots(veh.count)
                    probes.append(("first slot", fm.slot_positions(pose.pos, pose.heading, r)))
                except fm.FormationShapeError:
                    pass
        dists = np.stack([oset.distance(pts)[0] for _, pts in probes])  # (P, N, K)
        worst = dists.argmin(axis=0)  # (N, K) probe with the least clearance
        for col, j in enumerate(oset.order):  # columns are in ObstacleSet order
            k = obstacles[j][0]
            hit = np.flatnonzero(dists[:, :, col].min(axis=0) < veh.radius)
            for i in hit[:3]:
                w = worst[i, col]
                what, pts = probes[w]
                out.append(
                    f"obstacles[{k}]: overlaps the {what} of vehicle {i + 1} at "
                    f"{np.round(pts[i], 3).tolist()} (got clearance {dists[w, i, col]:.3g} m, "
                    f"radius {veh.radius:g} m)"
                )
            if len(hit) > 3:
                out.append(f"obstacles[{k}]: overlaps {len(hit) - 3} more vehicles at the start")

    if safety is not None and veh is not None:
        if safety.min_vehicles > veh.count:
            out.append(
                f"safety.min_vehicles: more than the {veh.count} vehicles "
                f"(got {safety.min_vehicles})"
            )
        if safety.min_separation < 2 * veh.radius:
            out.append(
                f"safety.min_separation: must be >= 2 * vehicles.radius = {2 * veh.radius:g} m "
                f"(got {safety.min_separation})"
            )
    if safety is not None and safety.geofence is not None:
        lo, hi = (np.array(c) for c in safety.geofence.box())
        pts = []
        if leader is not None:
            pts += [(f"leader.waypoints[{i}]", w) for i, w in enumerate(leader.waypoints_ned())]
        if start is not None:
            pts += [(f"vehicle {i + 1} start", p) for i, p in enumerate(start)]
        for name, p in pts:
            outside = np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9)
            if outside and "start" not in name:
                out.append(f"{name}: outside the geofence (got {np.round(p, 3).tolist()} NED)")
            elif outside and not np.all((p[:2] >= lo[:2]) & (p[:2] <= hi[:2])):
                out.append(
                    f"vehicles.layout: {name} outside the geofence "
                    f"(got {np.round(p, 3).tolist()} NED)"
                )
    if sim is not None and veh is not None:
        for i, d in enumerate(sim.dropouts):
            if d.vehicle >= veh.count:
                out.append(
                    f"simulation.dropouts[{i}].vehicle: no such vehicle among {veh.count} "
                    f"(got {d.vehicle})"
                )
    return out


def _min_pair_distance(p: np.ndarray) -> float:
    if len(p) < 2:
        return math.inf
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    return float(d[np.triu_indices(len(p), 1)].min())


# ---------------------------------------------------------------------------------------
# Entry points


def parse_mission(data: Any, source: str = "<dict>") -> Mission:
    """Validate plain data (as loaded from YAML) into a :class:`Mission`.

    Raises :class:`MissionError` with every problem found: structural problems of all
    sections, and the cross-field checks of every section that parsed on its own.
    """
    if not isinstance(data, dict):
        raise MissionError([f"<mission>: must be a mapping (got {_fmt(data)})"], source)
    try:
        mission = Mission.model_validate(data)
    except ValidationError as exc:
        problems = [_problem(e) for e in exc.errors()]
        sections = _parse_sections(data)
        problems += [p for p in _semantic_problems(sections) if p not in problems]
        raise MissionError(problems, source) from None
    problems = _semantic_problems(
        {
            "vehicles": mission.vehicles,
            "formations": list(enumerate(mission.formations)),
            "leader": mission.leader,
            "obstacles": list(enumerate(mission.obstacles)),
            "safety": mission.safety,
            "simulation": mission.simulation,
        }
    )
    if problems:
        raise MissionError(problems, source)
    return mission


def _parse_sections(data: dict[str, Any]) -> dict[str, Any]:
    """Each section that validates on its own, for the cross-field checks."""
    from pydantic import TypeAdapter

    out: dict[str, Any] = {}
    for name, info in Mission.model_fields.items():
        if name not in data:
            if not info.is_required():
                out[name] = info.get_default(call_default_factory=True)
            continue
        value = data[name]
        if name in ("formations", "obstacles") and isinstance(value, list):
            # Item by item, so one bad formation does not hide the checks of the others.
            item = TypeAdapter(Formation if name == "formations" else ObstacleSpec)
            good = []
            for i, v in enumerate(value):
                try:
                    good.append((i, item.validate_python(v, strict=True)))
                except ValidationError:
                    pass
            out[name] = good
            continue
        try:
            out[name] = TypeAdapter(info.rebuild_annotation()).validate_python(value, strict=True)
        except ValidationError:
            pass
    return out


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission YAML file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise MissionError([f"{p}: cannot read ({exc.strerror})"], str(p)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown line"
        raise MissionError(
            [f"{p.name}: YAML syntax error at {where}: {exc.problem or exc}"], str(p)
        ) from None
    except yaml.YAMLError as exc:
        raise MissionError([f"{p.name}: YAML error: {exc}"], str(p)) from None
    return parse_mission(data, source=str(p))
