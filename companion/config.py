"""The service's configuration: one schema, declared once, with unit, default and meaning.

A TOML file (``/etc/flatfield/<vehicle>.toml``) overrides the embedded defaults section
by section; every key is checked against this schema, so a typo or a bad value fails
at start with the key named (``control.kx: must be >= 0, got -1``). ``flatfield
companion --print-config`` writes the full annotated schema.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Config", "ConfigError", "load_config", "config_from_dict", "describe"]


class ConfigError(ValueError):
    pass


def opt(default: Any, unit: str = "", doc: str = "", *, ge: float | None = None,
        gt: float | None = None, le: float | None = None, choices: tuple | None = None,
        booleans: tuple[str, str] | None = None):
    """booleans: the (true, false) choices that a boolean stands for, where an option
    that was a switch became a choice (older files keep working)."""
    meta = {"unit": unit, "doc": doc, "ge": ge, "gt": gt, "le": le, "choices": choices,
            "booleans": booleans}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class VehicleConfig:
    id: str = opt("uav1", "", "vehicle id: zenoh key prefix flatfield/<id>/, log folder")
    mass: float = opt(0.8, "kg", "take-off mass", gt=0)
    inertia: tuple = opt((4.9e-3, 4.9e-3, 8.8e-3), "kg m^2", "FRD diagonal inertia")
    hover_thrust: float = opt(0.5, "1", "normalized thrust that hovers (prior of the online estimate)", gt=0, le=1)
    drag: float = opt(0.0, "1/s", "rotor drag: body x-y deceleration per m/s of airspeed (prior of the online estimate)", ge=0, le=2)
    thrust_curve: str = opt("auto", "", "normalized thrust -> force: linear, quadratic (force ~ u^2), or auto: linear until the flight's thrust changes tell them apart",
                            choices=("auto", "linear", "quadratic"))
    max_thrust: float = opt(0.95, "1", "normalized thrust ceiling", gt=0, le=1)
    min_thrust: float = opt(0.08, "1", "normalized thrust floor in flight", ge=0, le=1)
    max_tilt_deg: float = opt(35.0, "deg", "tilt limit (vertical axis has priority)", gt=0, le=80)
    max_rate: tuple = opt((3.5, 3.5, 2.0), "rad/s", "body-rate limits p, q, r")
    max_speed: float = opt(3.0, "m/s", "speed limit for certification and entry", gt=0)
    max_torque: tuple = opt((0.4, 0.4, 0.1), "N m", "torque authority about x, y, z (certification)")
    max_body_accel: float = opt(40.0, "rad/s^2", "angular-acceleration limit (certification)", gt=0)
    max_thrust_to_weight: float = opt(1.8, "1", "thrust-to-weight the field may demand", gt=1)


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = opt(200.0, "Hz", "control loop / SET_ATTITUDE_TARGET rate: a timer tick whenever no mocap pose started one for 1/rate_hz s", gt=0, le=1000)
    realtime_priority: int = opt(40, "", "SCHED_FIFO priority of the control loop's thread while it flies (1-99; 0: the normal scheduler): ticks start on time on a busy host. Needs CAP_SYS_NICE or LimitRTPRIO= in the unit; refused, the loop runs under the normal scheduler with a warning", ge=0, le=99)
    spin_ms: float = opt(0.0, "ms", "before each tick, poll instead of sleeping for this long (0: none; the service's event loop sleeps to the microsecond, companion.service.event_loop)", ge=0, le=5)
    form: str = opt("attitude", "", "setpoint form: attitude (q + thrust [+ rates]) or rates (body rates + thrust)",
                    choices=("attitude", "rates"))
    kx: tuple = opt((6.0, 6.0, 8.0), "1/s^2", "position gain (NED x, y, z)")
    kv: tuple = opt((4.0, 4.0, 5.0), "1/s", "velocity gain")
    ki: tuple = opt((0.0, 0.0, 0.0), "1/s^3", "position integral gain (0: off)")
    kr: tuple = opt((8.0, 8.0, 4.0), "1/s", "attitude gain of the rate form (rad/s per rad)")
    feedforward: str = opt("full", "", "flatness feed-forward: full (reference acceleration led by the lag with jerk and snap, body rates), acceleration (the reference acceleration only), none (PD only)",
                           choices=("full", "acceleration", "none"), booleans=("full", "none"))
    lead: float = opt(-1.0, "s", "fixed feed-forward lead (a delay) for the autopilot's lag in turning to our attitude; < 0: the attitude response identified in flight, seeded from the autopilot's gains (companion.flight.response)", ge=-1, le=0.5)
    guidance: str = opt("estimate", "", "evaluate the field at the estimate, or at a virtual reference point",
                        choices=("estimate", "virtual"))
    virtual_leash: float = opt(0.3, "m", "virtual point: max distance it may run ahead of the vehicle", gt=0)
    hover_estimation: bool = opt(True, "", "estimate the hover thrust online")
    drag_estimation: bool = opt(True, "", "estimate the rotor drag online and compensate it")
    wind_estimation: bool = opt(True, "", "estimate the horizontal force thrust and drag leave unexplained (wind) from the accelerometer, and compensate it")
    hover_noise: float = opt(0.036, "1/s", "hover-thrust process noise (random walk)", gt=0)


@dataclass(frozen=True)
class EstimatorConfig:
    sigma_position: float = opt(0.002, "m", "mocap position noise (1 sigma)", gt=0)
    sigma_attitude: float = opt(0.01, "rad", "mocap attitude noise (1 sigma)", gt=0)
    accel_noise: float = opt(0.5, "m/s^2/sqrt(Hz)", "process noise: unmodelled acceleration (thrust-model error, gusts); lower is smoother, slower to follow a model error", gt=0)
    rate_noise: float = opt(5.0, "rad/s^2/sqrt(Hz)", "process noise: body-rate change", gt=0)
    gate_chi2: float = opt(22.5, "1", "chi-square gate of a 6-D pose innovation (99.9%: 22.5)", gt=0)
    coast_after: float = opt(0.15, "s", "no pose for this long: coasting (hold); 18 frames at 120 Hz, so a loaded computer's scheduling hiccup is not a failsafe", gt=0)
    lost_after: float = opt(0.5, "s", "no pose for this long: lost", gt=0)
    lost_sigma: float = opt(0.25, "m", "position sigma beyond which the estimate is lost", gt=0)


@dataclass(frozen=True)
class MocapConfig:
    source: str = opt("natnet", "", "natnet or zenoh", choices=("natnet", "zenoh"))
    server: str = opt("127.0.0.1", "", "NatNet server address")
    local: str = opt("127.0.0.1", "", "local address for NatNet")
    multicast: str = opt("", "", "NatNet multicast group ('' = unicast)")
    command_port: int = opt(1510, "", "NatNet command port", gt=0)
    data_port: int = opt(1511, "", "NatNet data port", gt=0)
    rigid_body: int = opt(1, "", "rigid-body id of this vehicle")
    axes: str = opt("y_up", "", "mocap axes: y_up (Motive default) or ned", choices=("y_up", "z_up", "ned"))
    latency: float = opt(0.005, "s", "mocap pipeline latency (exposure to arrival)", ge=0)
    forward: str = opt("vision", "", "forward to the autopilot as vision (VISION_POSITION_ESTIMATE), odometry, or none",
                       choices=("vision", "odometry", "none"))
    forward_hz: float = opt(50.0, "Hz", "forwarding rate", gt=0)


@dataclass(frozen=True)
class LinkConfig:
    url: str = opt("udpin:127.0.0.1:14540", "", "MAVLink: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, serial:DEV:BAUD")
    autopilot: str = opt("auto", "", "auto (from HEARTBEAT), px4 or ardupilot", choices=("auto", "px4", "ardupilot"))
    system_id: int = opt(1, "", "target system id", ge=1, le=255)
    own_system_id: int = opt(1, "", "our system id", ge=1, le=255)
    own_component_id: int = opt(191, "", "our component id (191: MAV_COMP_ID_ONBOARD_COMPUTER)", ge=1, le=255)
    signing_key: str = opt("", "", "MAVLink 2 signing key file (32 bytes, mode 0600; '' = unsigned)")
    command_retries: int = opt(5, "", "COMMAND_LONG retries before giving up", ge=1)
    command_timeout: float = opt(0.5, "s", "wait for COMMAND_ACK per try", gt=0)
    set_params: bool = opt(False, "", "set required autopilot parameters instead of refusing")
    heartbeat_timeout: float = opt(1.5, "s", "no autopilot HEARTBEAT for this long: link lost", gt=0)
    origin: tuple = opt((47.397742, 8.545594, 488.0), "deg, deg, m", "the arena's latitude, longitude (WGS84) and altitude (AMSL), sent as the EKF origin (SET_GPS_GLOBAL_ORIGIN) when the autopilot has none (vision only); the default is PX4 SITL's home, set your own")


@dataclass(frozen=True)
class FlightConfig:
    takeoff_altitude: float = opt(0.5, "m", "hover altitude above the take-off point", gt=0)
    takeoff_speed: float = opt(0.5, "m/s", "mean climb speed", gt=0)
    land_speed: float = opt(0.3, "m/s", "mean descent speed", gt=0)
    land_timeout: float = opt(30.0, "s", "on SIGTERM, the longest the service's own landing may take to end disarmed; then the vehicle is handed to the autopilot's LAND mode", gt=0)
    force_disarm_after: float = opt(5.0, "s", "after touchdown and spool-down, the autopilot still not reporting the vehicle landed: force the disarm once the mocap has shown it sitting still this long", gt=0)
    entry_point: tuple = opt((), "m", "NED field entry point ([] = ahead of the hover point along the field)")
    auto_follow: bool = opt(True, "", "take off and enter the field without a command")
    yaw: str = opt("fixed", "", "yaw along the field: fixed or velocity", choices=("fixed", "velocity"))
    yaw_fixed: float = opt(0.0, "rad", "heading for fixed yaw")
    blend_time: float = opt(1.0, "s", "field change: reference blend time", ge=0)
    on_stop: str = opt("land", "", "on SIGTERM: land or hold", choices=("land", "hold"))


@dataclass(frozen=True)
class FailsafeConfig:
    geofence_min: tuple = opt((-3.0, -3.0, -2.5), "m", "NED box, lower corner")
    geofence_max: tuple = opt((5.0, 5.0, 0.2), "m", "NED box, upper corner")
    hold_on_coast: bool = opt(True, "", "mocap coasting -> hold on the estimate")
    land_on_lost: bool = opt(True, "", "estimate lost -> autopilot land")


@dataclass(frozen=True)
class FieldConfig:
    spec: str = opt("limit_cycle", "", "initial field: JSON file or bundled example name")
    # Where a field must be feasible (fields.certify) before it is flown or accepted.
    # Not the whole geofence by default: the paper's limit cycle speeds up without bound
    # away from its circle, so it is certifiable only around the arena it is flown in.
    region_min: tuple = opt((-0.2, 0.4, -1.0), "m", "certification box, NED lower corner (the paper's arena)")
    region_max: tuple = opt((2.0, 2.6, -0.2), "m", "certification box, NED upper corner")


@dataclass(frozen=True)
class ZenohConfig:
    enabled: bool = opt(True, "", "join the zenoh network (field updates, state, commands)")
    mode: str = opt("peer", "", "zenoh session mode: client behind a fleet router (peers do not reach each other through it), peer otherwise", choices=("peer", "client"))
    connect: str = opt("", "", "comma-separated zenoh endpoints to connect to, e.g. tcp/10.0.0.1:7447")
    listen: str = opt("", "", "comma-separated zenoh endpoints to listen on ('' = none)")
    scouting: bool = opt(False, "", "multicast scouting (off: only the configured endpoints)")
    user: str = opt("", "", "zenoh user name for authentication ('' = none)")
    password_file: str = opt("", "", "file holding the zenoh password (mode 0600)")
    tls_root_ca: str = opt("", "", "TLS root CA certificate file for tls/ endpoints")
    state_hz: float = opt(20.0, "Hz", "flatfield/<id>/state publication rate", gt=0, le=200)
    neighbour_radius: float = opt(0.0, "m", "repel neighbouring vehicles within this radius (0 = off)", ge=0)
    neighbour_amplitude: float = opt(2.0, "m/s", "peak push away from (and around) a neighbour", gt=0, le=5)
    neighbour_timeout: float = opt(1.0, "s", "forget a neighbour not heard from for this long", gt=0)


@dataclass(frozen=True)
class LogConfig:
    level: str = opt("info", "", "log level", choices=("debug", "info", "warning", "error"))
    dir: str = opt("/var/lib/flatfield", "", "flight logs and tlogs (one folder per flight)")
    keep_flights: int = opt(50, "", "flights kept (older ones deleted)", ge=1)


@dataclass(frozen=True)
class Config:
    vehicle: VehicleConfig = dataclasses.field(default_factory=VehicleConfig)
    control: ControlConfig = dataclasses.field(default_factory=ControlConfig)
    estimator: EstimatorConfig = dataclasses.field(default_factory=EstimatorConfig)
    mocap: MocapConfig = dataclasses.field(default_factory=MocapConfig)
    link: LinkConfig = dataclasses.field(default_factory=LinkConfig)
    flight: FlightConfig = dataclasses.field(default_factory=FlightConfig)
    failsafe: FailsafeConfig = dataclasses.field(default_factory=FailsafeConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    zenoh: ZenohConfig = dataclasses.field(default_factory=ZenohConfig)
    log: LogConfig = dataclasses.field(default_factory=LogConfig)

    def replace(self, **sections) -> Config:
        return dataclasses.replace(self, **sections)


def _show(value: Any) -> str:
    # A bad value is quoted in the error, but never at any length (a whole table pasted
    # under a number's key would drown the key that names the problem).
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def finite_number(v: Any) -> bool:
    """A real number a float can hold: a finite float, or an int (not a bool) within
    float range (TOML and JSON integers are unbounded; math.isfinite overflows on them)."""
    if isinstance(v, float):
        return math.isfinite(v)
    return isinstance(v, int) and not isinstance(v, bool) and abs(v) < 2 ** 1023


def _check(value: Any, default: Any, meta: dict, key: str) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: must be true or false, got {_show(value)}")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: must be a number, got {_show(value)}")
        if not finite_number(value):
            raise ConfigError(f"{key}: must be finite, got {_show(value)}")
        for b, ok, text in (("ge", value >= (meta["ge"] or 0), ">="),
                            ("gt", value > (meta["gt"] or 0), ">"),
                            ("le", value <= (meta["le"] or 0), "<=")):
            if meta[b] is not None and not ok:
                raise ConfigError(f"{key}: must be {text} {meta[b]:g}, got {_show(value)}")
        if isinstance(default, int) and not isinstance(value, int):
            raise ConfigError(f"{key}: must be an integer, got {_show(value)}")
        return type(default)(value)
    if isinstance(default, str):
        if isinstance(value, bool) and meta["booleans"]:
            value = meta["booleans"][0 if value else 1]
        if not isinstance(value, str):
            raise ConfigError(f"{key}: must be a string, got {_show(value)}")
        if meta["choices"] and value not in meta["choices"]:
            raise ConfigError(f"{key}: must be one of {', '.join(meta['choices'])}, got {_show(value)}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or (default and len(value) != len(default)) or (
                not default and len(value) not in (0, 3)):
            n = len(default) or 3
            raise ConfigError(f"{key}: must be a list of {n} numbers, got {_show(value)}")
        for i, v in enumerate(value):
            if not finite_number(v):
                raise ConfigError(f"{key}[{i}]: must be a finite number, got {_show(v)}")
        return tuple(float(v) for v in value)
    raise AssertionError(key)


def config_from_dict(data: dict, base: Config | None = None) -> Config:
    """Overlay ``data`` ({section: {key: value}}) on ``base`` (default: embedded)."""
    base = base or Config()
    if not isinstance(data, dict):
        raise ConfigError("config must be a table of sections")
    sections = {f.name: f for f in dataclasses.fields(Config)}
    out = {}
    for name, value in data.items():
        if name not in sections:
            raise ConfigError(f"{name}: unknown section (sections: {', '.join(sections)})")
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: must be a table")
        current = getattr(base, name)
        fields = {f.name: f for f in dataclasses.fields(current)}
        changes = {}
        for key, v in value.items():
            if key not in fields:
                raise ConfigError(f"{name}.{key}: unknown key (keys: {', '.join(fields)})")
            changes[key] = _check(v, getattr(current, key), fields[key].metadata, f"{name}.{key}")
        out[name] = dataclasses.replace(current, **changes)
    cfg = dataclasses.replace(base, **out)
    _cross_checks(cfg)
    return cfg


def _cross_checks(cfg: Config) -> None:
    v, e, f = cfg.vehicle, cfg.estimator, cfg.failsafe
    if v.min_thrust >= v.max_thrust:
        raise ConfigError("vehicle.min_thrust: must be below vehicle.max_thrust")
    if not v.min_thrust < v.hover_thrust < v.max_thrust:
        raise ConfigError("vehicle.hover_thrust: must lie between min_thrust and max_thrust")
    if e.lost_after <= e.coast_after:
        raise ConfigError("estimator.lost_after: must exceed estimator.coast_after")
    if any(lo >= hi for lo, hi in zip(f.geofence_min, f.geofence_max)):
        raise ConfigError("failsafe.geofence_min: must be below geofence_max on every axis")
    if any(lo >= hi for lo, hi in zip(cfg.field.region_min, cfg.field.region_max)):
        raise ConfigError("field.region_min: must be below field.region_max on every axis")
    if any(x <= 0 for x in v.inertia) or any(x <= 0 for x in v.max_rate):
        raise ConfigError("vehicle.inertia / vehicle.max_rate: must be > 0")
    lat, lon, _ = cfg.link.origin
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ConfigError("link.origin: latitude must lie in [-90, 90] and longitude in [-180, 180] deg")


def load_config(path: str | Path | None) -> Config:
    """Embedded defaults, overlaid with the TOML file at ``path`` (if given)."""
    if path is None:
        return Config()
    try:
        data = tomllib.loads(Path(path).read_bytes().decode())  # UTF-8, newlines as written (TOML)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError, UnicodeDecodeError, 5000 digits
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(data)


def describe(cfg: Config | None = None) -> str:
    """The whole schema as annotated TOML (every key with unit, meaning, value)."""
    cfg = cfg or Config()
    lines = ["# flatfield companion configuration: every key, with its unit and default.", ""]
    for sec in dataclasses.fields(cfg):
        lines.append(f"[{sec.name}]")
        obj = getattr(cfg, sec.name)
        for f in dataclasses.fields(obj):
            m = f.metadata
            unit = f" [{m['unit']}]" if m["unit"] else ""
            lines.append(f"# {m['doc']}{unit}")
            lines.append(f"{f.name} = {_toml(getattr(obj, f.name))}")
        lines.append("")
    return "\n".join(lines)


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)
