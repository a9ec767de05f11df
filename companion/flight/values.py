"""Typed values that cross module boundaries inside the companion.

Frames and units everywhere: NED world, FRD body, quaternions [w, x, y, z] body-to-NED,
SI units, times in seconds on the companion's monotonic clock unless a name says
otherwise (``*_usec``: microseconds of the sender's clock).
"""
from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

ZERO3: Vec3 = (0.0, 0.0, 0.0)
IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)


def quick_init(cls):
    """A frozen dataclass built at the cost of a plain one: its ``__init__`` (same
    parameters and defaults) stores into the instance dict, where the generated one goes
    through ``object.__setattr__`` field by field -- twice the cost, for values built every
    control tick. Equality, hashing, repr, ``dataclasses.replace`` and immutability are
    the dataclass's own. Plain defaults only (no factories, no ``__post_init__``)."""
    fs = dataclasses.fields(cls)
    defaults, params = {}, []
    for f in fs:
        if f.default_factory is not dataclasses.MISSING or not f.init:
            raise TypeError(f"{cls.__name__}.{f.name}: quick_init takes plain fields only")
        if f.default is dataclasses.MISSING:
            params.append(f.name)
        else:
            defaults[f"_d_{f.name}"] = f.default
            params.append(f"{f.name}=_d_{f.name}")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__name__}: quick_init does not run __post_init__")
    body = "".join(f"    d[{f.name!r}] = {f.name}\n" for f in fs)
    src = f"def __init__(self, {', '.join(params)}):\n    d = self.__dict__\n{body}"
    ns = dict(defaults)
    exec(compile(src, f"<{cls.__name__}.__init__>", "exec"), ns)  # source built from field names
    init = ns["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    init.__annotations__ = {**{f.name: f.type for f in fs}, "return": None}
    cls.__init__ = init
    return cls


class Health(enum.Enum):
    """Estimator verdict: ``FRESH`` (pose fused recently), ``COASTING`` (predicting
    through a dropout, still usable for a hold), ``LOST`` (no usable estimate)."""

    FRESH = "fresh"
    COASTING = "coasting"
    LOST = "lost"


@quick_init
@dataclass(frozen=True)
class MocapPose:
    """One motion-capture pose of the vehicle's rigid body, already in NED.

    t: companion time at which the pose was *valid* (arrival minus latency); seq: the
    mocap frame number (drops out-of-order and duplicate frames); tracking_valid as
    flagged by the mocap system."""

    t: float
    position: Vec3
    q: Quat
    seq: int = 0
    tracking_valid: bool = True
    mean_error: float = 0.0  # m, as reported by the mocap system
    t_arrival: float = 0.0  # companion time of arrival (for latency figures)


@quick_init
@dataclass(frozen=True)
class Estimate:
    """The estimator's state, predicted to time ``t``."""

    t: float
    position: Vec3
    velocity: Vec3
    q: Quat
    body_rates: Vec3
    health: Health
    position_sigma: float = 0.0  # m, sqrt of the largest position variance
    age: float = 0.0  # s since the last fused pose


@quick_init
@dataclass(frozen=True)
class Reference:
    """What the vehicle should be doing now: flat outputs with derivatives and the
    endogenous state/input that follows them (fields.flatness)."""

    position: Vec3
    velocity: Vec3
    acceleration: Vec3
    jerk: Vec3
    snap: Vec3
    yaw: float
    yaw_rate: float = 0.0
    yaw_accel: float = 0.0
    q: Quat = IDENTITY
    body_rates: Vec3 = ZERO3
    body_accel: Vec3 = ZERO3
    thrust: float = 0.0  # N
    # How fast (position, velocity, acceleration) of this reference change beyond its
    # own flow because it is re-evaluated wherever the vehicle is (field following at
    # the estimate): (e_v, DV e_v, DA e_v) with e_v the vehicle's velocity off the
    # field. None for references that are trajectories of their own.
    drift: tuple | None = None


class SetpointForm(enum.Enum):
    """The two forms PX4 accepts (ArduPilot takes both at once)."""

    ATTITUDE = "attitude"  # quaternion + thrust (+ rates where the autopilot uses them)
    RATES = "rates"  # body rates + thrust; the companion closes the attitude loop


@quick_init
@dataclass(frozen=True)
class Setpoint:
    """One SET_ATTITUDE_TARGET worth of command. thrust: normalized 0..1 collective
    (through the thrust model); thrust_n the force it stands for (N)."""

    q: Quat
    body_rates: Vec3
    thrust: float
    thrust_n: float
    form: SetpointForm = SetpointForm.ATTITUDE
    saturated: bool = False  # a limit (tilt, rate, thrust) was applied


class FlightMode(enum.Enum):
    CONNECTING = "connecting"
    PREFLIGHT = "preflight"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    HOVER = "hover"
    ENTRY = "entry"
    FOLLOW = "follow"
    HOLD = "hold"
    LAND = "land"
    DISARMED = "disarmed"
    YIELDED = "yielded"  # the pilot or the autopilot took over: hands off


@dataclass(frozen=True)
class VehicleTelemetry:
    """What the autopilot reports, decoded from MAVLink (t: companion arrival time)."""

    t: float = 0.0
    armed: bool = False
    in_offboard: bool = False  # PX4 OFFBOARD or ArduPilot GUIDED/GUIDED_NOGPS
    landed: bool = True
    mode_name: str = ""
    body_rates: Vec3 | None = None  # ATTITUDE rollspeed.. (rad/s, FRD)
    rates_t: float = 0.0  # when the autopilot sampled those body rates (companion clock)
    q: Quat | None = None  # ATTITUDE_QUATERNION
    q_t: float = 0.0  # when the autopilot sampled that attitude (companion clock)
    accel_body: Vec3 | None = None  # HIGHRES_IMU specific force (m/s^2, FRD)
    position: Vec3 | None = None  # LOCAL_POSITION_NED (m)
    velocity: Vec3 | None = None
    battery_v: float | None = None
    heartbeat_age: float = float("inf")


@dataclass(frozen=True)
class Transition:
    """A flight-mode change and why it happened (every one is logged)."""

    t: float
    old: FlightMode
    new: FlightMode
    reason: str
    failsafe: bool = False


@dataclass
class TickLog:
    """One control tick, as written to the flight log."""

    t: float
    mode: FlightMode
    field_version: int
    estimate: Estimate
    reference: Reference | None
    setpoint: Setpoint | None
    extra: dict = field(default_factory=dict)
