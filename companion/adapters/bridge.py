"""The vehicle's zenoh bridge: field updates, state, events, commands, liveliness, neighbours.

Key space per vehicle id ``V`` (DESIGN.md):

* ``flatfield/V/field`` (queryable): a get whose payload is a :class:`FieldRequest` is
  validated and certified on a worker thread and answered with a :class:`FieldDecision`;
  a get with no payload is answered with the :class:`ActiveField`.
* ``flatfield/V/state``: :class:`VehicleState` at ``state_hz``.
* ``flatfield/V/events``: :class:`VehicleEvent` (mode changes, failsafes, field updates).
* ``flatfield/V/command`` (queryable): ``arm|takeoff|follow|hold|land`` ->
  :class:`CommandReply`.
* liveliness token ``flatfield/V/alive``.

Threads: zenoh runs its callbacks on its own threads, where blocking or calling zenoh
is not allowed; they only hand work over. Certification (tens to hundreds of ms) runs on
one worker thread, commands on another, so a ``land`` never waits behind a field check.
``validate``, ``on_field`` and ``on_command`` are called on those worker threads: a service
on asyncio hands over with ``loop.call_soon_threadsafe`` / ``run_coroutine_threadsafe``.
The wire format is JSON, encoded and decoded only by the dataclasses below.
"""
from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from companion.config import ZenohConfig, finite_number
from companion.flight.values import Quat, Vec3
from companion.adapters.zenoh_session import PREFIX, open_session, session_config
from fields import Box, Certificate, Field, Limits, SpecError, certify, from_spec
from fields.flatness import YawMode
from fields.spec import MAX_TERMS

__all__ = ["MessageError", "FieldRequest", "Certified", "FieldUpdate", "FieldDecision",
           "ActiveField", "VehicleState", "VehicleEvent", "PoseMessage", "CommandReply", "Neighbour",
           "COMMANDS", "MAX_FIELD_BYTES", "validate_field_update", "neighbour_field",
           "VehicleBridge", "key"]

COMMANDS = ("arm", "takeoff", "follow", "hold", "land")
MAX_FIELD_BYTES = 64 * 1024  # a spec within the fields limits (256 nodes) is far smaller
MAX_PENDING = 4  # field requests queued for certification before "busy" replies


def key(vehicle_id: str, what: str) -> str:
    """``flatfield/<vehicle_id>/<what>``."""
    return f"{PREFIX}/{vehicle_id}/{what}"


class MessageError(ValueError):
    """A message that does not decode; the text names the bad part."""


# ---------------------------------------------------------------------------- JSON helpers

def _loads(payload: bytes | str, what: str) -> Any:
    def no_constants(name: str):
        raise MessageError(f"{what}: {name} is not a number JSON allows")
    try:
        text = payload.decode("utf-8") if isinstance(payload, (bytes, bytearray)) else payload
        return json.loads(text, parse_constant=no_constants)
    except MessageError:
        raise
    except UnicodeDecodeError as exc:
        raise MessageError(f"{what}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise MessageError(f"{what}: malformed JSON: {exc.msg} at line {exc.lineno} "
                           f"column {exc.colno}") from None
    except RecursionError:
        raise MessageError(f"{what}: JSON nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal with too many digits
        raise MessageError(f"{what}: {exc}") from None


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _num(v: Any, what: str, *, inf_ok: bool = False) -> float:
    """A finite float; with ``inf_ok``, null stands for +inf (an age never seen)."""
    if v is None and inf_ok:
        return math.inf
    if not finite_number(v):
        raise MessageError(f"{what}: must be a finite number, got {v!r}"[:120])
    return float(v)


def _vec(v: Any, what: str, n: int = 3) -> tuple:
    if not isinstance(v, list) or len(v) != n:
        raise MessageError(f"{what}: must be a list of {n} numbers")
    return tuple(_num(c, f"{what}[{i}]") for i, c in enumerate(v))


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _obj(data: Any, what: str) -> dict:
    if not isinstance(data, dict):
        raise MessageError(f"{what}: must be a JSON object")
    return data


def _str(v: Any, what: str) -> str:
    if not isinstance(v, str):
        raise MessageError(f"{what}: must be a string")
    return v


# ------------------------------------------------------------------------------ messages

@dataclass(frozen=True)
class FieldRequest:
    """A ground station's field update: a fields spec, a yaw mode (``None``: keep the
    vehicle's), and a certification region (NED box, m; ``None``: the vehicle's
    geofence less its margin)."""

    spec: dict
    yaw: str | None = None
    region: tuple[Vec3, Vec3] | None = None

    def encode(self) -> bytes:
        out: dict = {"spec": self.spec}
        if self.yaw is not None:
            out["yaw"] = self.yaw
        if self.region is not None:
            out["region"] = {"min": list(self.region[0]), "max": list(self.region[1])}
        return _dumps(out)

    @staticmethod
    def decode(payload: bytes) -> FieldRequest:
        data = _obj(_loads(payload, "field update"), "field update")
        extra = sorted(set(data) - {"spec", "yaw", "region"})
        if extra:
            raise MessageError(f"field update.{extra[0]}: unknown key (allowed: spec, yaw, region)")
        if "spec" not in data:
            raise MessageError("field update.spec: required")
        yaw = data.get("yaw")
        if yaw is not None and yaw not in ("fixed", "velocity"):
            raise MessageError(f"field update.yaw: must be 'fixed' or 'velocity', got {yaw!r}"[:120])
        region = None
        if data.get("region") is not None:
            r = _obj(data["region"], "field update.region")
            if set(r) != {"min", "max"}:
                raise MessageError("field update.region: must have exactly 'min' and 'max'")
            lo, hi = _vec(r["min"], "field update.region.min"), _vec(r["max"], "field update.region.max")
            if any(a > b for a, b in zip(lo, hi)):
                raise MessageError("field update.region: min must be <= max on every axis")
            region = (lo, hi)
        return FieldRequest(data["spec"], yaw, region)


@dataclass(frozen=True)
class Certified:
    """Certified worst-case demands of a field over its region (SI; tilt in rad). The
    maxima are over the region; ``min_thrust_to_weight`` is the smallest thrust demand;
    ``max_speed_scale`` is how much faster the field could be flown (inf: any)."""

    max_speed: float
    max_thrust_to_weight: float
    min_thrust_to_weight: float
    max_tilt: float
    max_body_rate: float
    max_body_accel: float
    max_torque: Vec3
    max_speed_scale: float
    points: int

    @staticmethod
    def from_certificate(c: Certificate) -> Certified:
        w = c.worst
        return Certified(w["speed"].value, w["thrust_to_weight"].value,
                         w["thrust_to_weight_min"].value, w["tilt"].value,
                         w["body_rate"].value, w["body_accel"].value,
                         (w["torque_x"].value, w["torque_y"].value, w["torque_z"].value),
                         c.max_speed_scale, c.points)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["max_torque"] = list(self.max_torque)
        d["max_speed_scale"] = _finite_or_none(self.max_speed_scale)
        return d

    @staticmethod
    def from_dict(d: Any) -> Certified:
        d = _obj(d, "certified")
        try:
            return Certified(*(_num(d[k], f"certified.{k}") for k in (
                "max_speed", "max_thrust_to_weight", "min_thrust_to_weight", "max_tilt",
                "max_body_rate", "max_body_accel")),
                _vec(d["max_torque"], "certified.max_torque"),
                _num(d["max_speed_scale"], "certified.max_speed_scale", inf_ok=True),
                int(_num(d["points"], "certified.points")))
        except KeyError as exc:
            raise MessageError(f"certified.{exc.args[0]}: required") from None

    def summary(self) -> str:
        scale = "any" if math.isinf(self.max_speed_scale) else f"{self.max_speed_scale:.3g}"
        return (f"speed <= {self.max_speed:.3g} m/s, thrust {self.min_thrust_to_weight:.3g}.."
                f"{self.max_thrust_to_weight:.3g} g, tilt <= {math.degrees(self.max_tilt):.3g} deg, "
                f"body rate <= {self.max_body_rate:.3g} rad/s, speed scale {scale} "
                f"({self.points} points)")


@dataclass(frozen=True, eq=False)
class FieldUpdate:
    """An accepted field, ready to fly: handed to the service, applied at a tick
    boundary. ``region`` is where it was certified (NED box)."""

    field: Field
    spec: dict
    yaw: str | None
    region: Box
    certified: Certified
    version: int = 0


@dataclass(frozen=True)
class FieldDecision:
    """The answer to a field update: accepted with its new version and certified
    figures, or rejected with the reason (naming the bad part) and the version kept.
    ``update`` stays on the vehicle (it is not sent)."""

    accepted: bool
    version: int
    reason: str = ""
    certified: Certified | None = None
    update: FieldUpdate | None = dataclasses.field(default=None, compare=False, repr=False)

    def encode(self) -> bytes:
        return _dumps({"accepted": self.accepted, "version": self.version,
                       "reason": self.reason,
                       "certified": self.certified.to_dict() if self.certified else None})

    @staticmethod
    def decode(payload: bytes) -> FieldDecision:
        d = _obj(_loads(payload, "field decision"), "field decision")
        accepted = d.get("accepted")
        if not isinstance(accepted, bool):
            raise MessageError("field decision.accepted: must be true or false")
        cert = d.get("certified")
        return FieldDecision(accepted, int(_num(d.get("version"), "field decision.version")),
                             _str(d.get("reason", ""), "field decision.reason"),
                             Certified.from_dict(cert) if cert is not None else None)

    def summary(self) -> str:
        if self.accepted:
            text = f"field accepted: version {self.version}"
            return text + (f"; {self.certified.summary()}" if self.certified else "")
        return f"field rejected: {self.reason}"


@dataclass(frozen=True)
class ActiveField:
    """The field a vehicle flies (answer to a get on ``flatfield/V/field`` without payload)."""

    version: int
    spec: dict | None
    yaw: str | None = None
    region: tuple[Vec3, Vec3] | None = None

    def encode(self) -> bytes:
        return _dumps({"version": self.version, "spec": self.spec, "yaw": self.yaw,
                       "region": None if self.region is None else
                       {"min": list(self.region[0]), "max": list(self.region[1])}})

    @staticmethod
    def decode(payload: bytes) -> ActiveField:
        d = _obj(_loads(payload, "active field"), "active field")
        r = d.get("region")
        region = None if r is None else (_vec(_obj(r, "active field.region").get("min"), "active field.region.min"),
                                         _vec(r.get("max"), "active field.region.max"))
        spec = d.get("spec")
        if spec is not None:
            _obj(spec, "active field.spec")
        return ActiveField(int(_num(d.get("version"), "active field.version")), spec,
                           d.get("yaw"), region)


@dataclass(frozen=True)
class VehicleState:
    """One telemetry sample. ``t``: companion monotonic clock (s); ``stamp``: UNIX time
    of publication (s); position/velocity NED (m, m/s); ``q`` body-to-NED [w, x, y, z];
    ``mode`` a FlightMode value; ``health`` an estimator Health value; ``link_age``: s
    since the autopilot's last HEARTBEAT (inf: never); ``seq`` counts the vehicle's
    publications (a receiver tells lost samples from a quiet vehicle by its gaps)."""

    vehicle_id: str
    t: float
    position: Vec3
    velocity: Vec3
    q: Quat = (1.0, 0.0, 0.0, 0.0)
    mode: str = ""
    field_version: int = 0
    health: str = ""
    link_age: float = math.inf
    stamp: float = 0.0
    seq: int = 0
    # What the vehicle has identified of itself (name -> number, SI: the attitude and
    # thrust lags, the drag, the hover thrust, the wind force); empty before flight.
    model: dict = field(default_factory=dict)

    @property
    def speed(self) -> float:
        return math.sqrt(sum(v * v for v in self.velocity))

    def encode(self) -> bytes:
        return _dumps({"id": self.vehicle_id, "t": self.t, "stamp": self.stamp,
                       "position": list(self.position), "velocity": list(self.velocity),
                       "q": list(self.q), "mode": self.mode, "field_version": self.field_version,
                       "health": self.health, "link_age": _finite_or_none(self.link_age),
                       "seq": self.seq, "model": self.model})

    @staticmethod
    def decode(payload: bytes) -> VehicleState:
        d = _obj(_loads(payload, "state"), "state")
        try:
            vid = _str(d["id"], "state.id")
            if not vid or "/" in vid:
                raise MessageError("state.id: must be a non-empty key chunk")
            return VehicleState(vid, _num(d["t"], "state.t"), _vec(d["position"], "state.position"),
                                _vec(d["velocity"], "state.velocity"), _vec(d["q"], "state.q", 4),
                                _str(d["mode"], "state.mode"),
                                int(_num(d["field_version"], "state.field_version")),
                                _str(d["health"], "state.health"),
                                _num(d["link_age"], "state.link_age", inf_ok=True),
                                _num(d["stamp"], "state.stamp"),
                                int(_num(d.get("seq", 0), "state.seq")),
                                _numbers(d.get("model", {}), "state.model"))
        except KeyError as exc:
            raise MessageError(f"state.{exc.args[0]}: required") from None


def _numbers(value, where: str) -> dict:
    """A flat object of finite numbers (at most 32 keys of at most 32 characters)."""
    d = _obj(value, where)
    if len(d) > 32:
        raise MessageError(f"{where}: at most 32 entries")
    out = {}
    for k, v in d.items():
        if len(k) > 32:
            raise MessageError(f"{where}: key longer than 32 characters")
        out[k] = _num(v, f"{where}.{k}")
    return out


@dataclass(frozen=True)
class PoseMessage:
    """A motion-capture pose published on ``flatfield/V/pose`` (a mocap bridge on the
    ground, when NatNet cannot reach the vehicle): position NED (m), q body-to-NED
    [w, x, y, z], the mocap frame number, and whether the body is tracked. No clock is
    carried: the vehicle stamps it on arrival minus its configured latency, as for
    NatNet."""

    position: Vec3
    q: Quat
    seq: int
    tracking_valid: bool = True

    def encode(self) -> bytes:
        return _dumps({"position": list(self.position), "q": list(self.q), "seq": self.seq,
                       "tracking_valid": self.tracking_valid})

    @staticmethod
    def decode(payload: bytes) -> PoseMessage:
        d = _obj(_loads(payload, "pose"), "pose")
        seq = d.get("seq")
        if isinstance(seq, bool) or not isinstance(seq, int):
            raise MessageError("pose.seq: must be an integer")
        valid = d.get("tracking_valid", True)
        if not isinstance(valid, bool):
            raise MessageError("pose.tracking_valid: must be true or false")
        return PoseMessage(_vec(d.get("position"), "pose.position"),
                           _vec(d.get("q"), "pose.q", 4), seq, valid)


@dataclass(frozen=True)
class VehicleEvent:
    """Something that happened on a vehicle: ``kind`` (e.g. ``mode``, ``failsafe``,
    ``field``), a human ``text``, extra JSON-ready ``data``; ``stamp`` UNIX s."""

    vehicle_id: str
    kind: str
    text: str
    stamp: float
    data: dict = dataclasses.field(default_factory=dict)

    def encode(self) -> bytes:
        return json.dumps({"id": self.vehicle_id, "kind": self.kind, "text": self.text,
                           "stamp": self.stamp, "data": self.data}, separators=(",", ":"),
                          default=str).encode()

    @staticmethod
    def decode(payload: bytes) -> VehicleEvent:
        d = _obj(_loads(payload, "event"), "event")
        return VehicleEvent(_str(d.get("id"), "event.id"), _str(d.get("kind"), "event.kind"),
                            _str(d.get("text"), "event.text"), _num(d.get("stamp"), "event.stamp"),
                            _obj(d.get("data", {}), "event.data"))


@dataclass(frozen=True)
class CommandReply:
    ok: bool
    text: str

    def encode(self) -> bytes:
        return _dumps({"ok": self.ok, "text": self.text})

    @staticmethod
    def decode(payload: bytes) -> CommandReply:
        d = _obj(_loads(payload, "command reply"), "command reply")
        if not isinstance(d.get("ok"), bool):
            raise MessageError("command reply.ok: must be true or false")
        return CommandReply(d["ok"], _str(d.get("text", ""), "command reply.text"))


class Neighbour(NamedTuple):
    """Another vehicle's latest state as heard here: NED m, m/s; ``age`` s since heard."""

    vehicle_id: str
    position: Vec3
    velocity: Vec3
    age: float


# ---------------------------------------------------------------------------- validation

def _inside(inner: Box, outer: Box) -> bool:
    return all(o_lo - 1e-9 <= i_lo and i_hi <= o_hi + 1e-9 for i_lo, i_hi, o_lo, o_hi in
               zip(inner.lo, inner.hi, outer.lo, outer.hi))


def validate_field_update(payload: bytes, limits: Limits, default_region: Box,
                          max_bytes: int = MAX_FIELD_BYTES,
                          default_yaw: str = "fixed") -> FieldDecision:
    """Check a field update end to end: size, JSON, request shape, spec
    (:func:`fields.from_spec`), region (inside ``default_region``), and certification
    (:func:`fields.certify` against ``limits``). Pure and thread-safe; never raises.

    Returns an accepted decision carrying the :class:`FieldUpdate` (version 0: the bridge
    numbers it), or a rejected one whose reason names the bad part."""
    def reject(reason: str) -> FieldDecision:
        return FieldDecision(False, 0, reason)

    if len(payload) > max_bytes:
        return reject(f"field update: {len(payload)} bytes exceeds the {max_bytes}-byte limit")
    try:
        req = FieldRequest.decode(payload)
    except MessageError as exc:
        return reject(str(exc))
    try:
        field_ = from_spec(req.spec)
    except SpecError as exc:
        return reject(f"spec.{exc}" if exc.path else f"spec: {exc}")
    except RecursionError:
        return reject("spec: nested too deeply")
    except Exception as exc:  # a bug in the maths must not take the bridge down
        return reject(f"spec: cannot be compiled: {type(exc).__name__}: {exc}"[:300])
    region = default_region
    if req.region is not None:
        region = Box(req.region[0], req.region[1], default_region.step)
        if not _inside(region, default_region):
            fmt = lambda v: "[" + ", ".join(f"{c:.2f}" for c in v) + "]"  # noqa: E731
            return reject(f"region: {fmt(region.lo)}..{fmt(region.hi)} is not inside the "
                          f"vehicle's certification bounds {fmt(default_region.lo)}.."
                          f"{fmt(default_region.hi)} (NED m)")
    yaw = req.yaw or default_yaw
    try:
        with np.errstate(all="ignore"):  # overflow is reported as infeasible, not logged
            cert = certify(field_, region, limits, YawMode(yaw))
    except Exception as exc:
        return reject(f"certification failed: {type(exc).__name__}: {exc}"[:300])
    if not cert.feasible:
        return reject(f"infeasible: {cert.reason}")
    certified = Certified.from_certificate(cert)
    update = FieldUpdate(field_, field_.to_spec(), req.yaw, region, certified)
    return FieldDecision(True, 0, "", certified, update)


# ---------------------------------------------------------------------- neighbour field

def neighbour_field(spec: dict, neighbours: Iterable[Neighbour], radius: float, *,
                    amplitude: float = 1.0, position: Vec3 | None = None,
                    quantum: float = 0.05, planar: bool = True, swirl: float = 1.0) -> dict:
    """``spec`` plus a repeller around each neighbour (fields "sum" of "repeller" terms).

    Each repeller pushes away at ``amplitude`` (m/s) times exp(-r^2 / 2 radius^2): 0.61 of
    it at ``radius``, 0.01 at three radii; its keep-out core (not certified) is half the
    radius. ``planar``: vertical cylinders, so the push never fights the altitude hold.
    Neighbours further than 4 radii from ``position`` (when given) add nothing and are
    left out, and at most the nearest that fit in a sum are kept. Positions are rounded
    to ``quantum`` m so that a hovering neighbour yields the same spec tick after tick
    (compiled code is cached per spec).

    ``swirl`` adds, with the same Gaussian profile, a flow of ``swirl x amplitude``
    around each neighbour, turning positively about NED z (clockwise seen from above,
    north up, east right): pure repulsion is symmetric, and two vehicles whose paths
    cross through one point meet at its saddle (in lockstep they closed to 3.5 cm); with
    every vehicle turning the same way they pass each other as in a roundabout.

    Neighbours are treated as quasi-static: the field ignores their velocity, so the flow
    derivatives (and the feed-forward) miss the terms from their motion; feedback absorbs
    them, which costs tracking error ~ relative speed x the repeller's gradient. Pure."""
    if radius <= 0:
        return spec
    near = list(neighbours)
    if position is not None:
        def dist2(n: Neighbour) -> float:
            d = [a - b for a, b in zip(n.position, position)]
            return d[0] ** 2 + d[1] ** 2 + (0.0 if planar else d[2] ** 2)
        near = sorted((n for n in near if dist2(n) < (4 * radius) ** 2), key=dist2)
    base = list(spec["terms"]) if spec.get("type") == "sum" else [spec]
    near = near[:max(0, MAX_TERMS - len(base))]
    if not near:
        return spec
    q = quantum if quantum > 0 else None
    terms = []
    for n in near:
        at = [round(c / q) * q if q else c for c in n.position]
        terms.append({"type": "repeller", "at": at, "amplitude": amplitude, "sigma": radius,
                      "min_distance": 0.5 * radius, "planar": planar})
        if swirl:
            terms.append(_swirl(at, swirl * amplitude, radius))
    return {"type": "sum", "terms": base + terms}


def _swirl(at, speed: float, sigma: float) -> dict:
    """Flow around ``at`` in x-y turning positively about NED z (north -> east: clockwise
    seen from above), of speed ``speed`` exp(-r^2 / 2 sigma^2)."""
    dx, dy = f"(x - ({at[0]!r}))", f"(y - ({at[1]!r}))"
    r2 = f"({dx}^2 + {dy}^2)"
    g = f"{speed!r} * exp(-{r2} / {2 * sigma * sigma!r}) / sqrt({r2})"
    return {"type": "expression", "vx": f"-{g} * {dy}", "vy": f"{g} * {dx}", "vz": "0"}


# --------------------------------------------------------------------------------- bridge

class VehicleBridge:
    """One vehicle on the zenoh network (see the module docstring for keys and threads).

    ``validate(payload) -> FieldDecision``: usually ``functools.partial(
    validate_field_update, limits=..., default_region=...)``. ``on_field(update)``
    receives each accepted :class:`FieldUpdate` with its new version. ``on_command(name)
    -> (ok, text)``. ``state() -> VehicleState | None``: polled at ``cfg.state_hz`` and
    published (None: skip); without it the service calls :meth:`publish_state`.
    ``active``: the field flown at start (its version, normally 1).
    ``start()`` opens the session (blocking); ``close()`` withdraws everything."""

    def __init__(self, cfg: ZenohConfig, vehicle_id: str, *,
                 validate: Callable[[bytes], FieldDecision],
                 on_command: Callable[[str], tuple[bool, str]],
                 state: Callable[[], VehicleState | None] | None = None,
                 on_field: Callable[[FieldUpdate], None] | None = None,
                 active: ActiveField = ActiveField(0, None),
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not vehicle_id or any(c in vehicle_id for c in "/*$?#"):
            raise ValueError(f"vehicle id {vehicle_id!r}: must be one zenoh key chunk")
        self.cfg, self.id = cfg, vehicle_id
        self._validate, self._on_command = validate, on_command
        self._state, self._on_field = state, on_field
        self._clock = clock
        self._lock = threading.Lock()
        self._active = active
        self._pending = 0
        self._neighbours: dict[str, tuple[VehicleState, float]] = {}
        self.bad_messages = 0  # undecodable neighbour states (counted, dropped)
        self._session = None
        self._entities: list = []
        self._stop = threading.Event()
        self._timer: threading.Thread | None = None
        self._fields = ThreadPoolExecutor(1, thread_name_prefix=f"{vehicle_id}-field")
        self._commands = ThreadPoolExecutor(1, thread_name_prefix=f"{vehicle_id}-command")

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> VehicleBridge:
        import zenoh

        s = self._session = open_session(session_config(self.cfg))
        self._state_pub = s.declare_publisher(key(self.id, "state"),
                                              congestion_control=zenoh.CongestionControl.DROP)
        self._event_pub = s.declare_publisher(key(self.id, "events"))
        self._entities = [
            self._state_pub, self._event_pub,
            s.declare_queryable(key(self.id, "field"), self._on_field_query),
            s.declare_queryable(key(self.id, "command"), self._on_command_query),
            s.declare_subscriber(f"{PREFIX}/*/state", self._on_state_sample),
            s.liveliness().declare_token(key(self.id, "alive")),
        ]
        if self._state is not None:
            self._timer = threading.Thread(target=self._publish_loop, daemon=True,
                                           name=f"{self.id}-state")
            self._timer.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._timer is not None:
            self._timer.join(2.0)
        self._fields.shutdown(wait=True, cancel_futures=True)
        self._commands.shutdown(wait=True, cancel_futures=True)
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # already gone with a lost session: nothing left to withdraw
                pass
        self._entities = []
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> VehicleBridge:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ outputs
    @property
    def active(self) -> ActiveField:
        return self._active

    def publish_state(self, st: VehicleState) -> None:
        """Publish one state sample (any thread). ``stamp`` is set here if left 0."""
        if st.stamp == 0.0:
            st = dataclasses.replace(st, stamp=time.time())
        self._state_pub.put(st.encode())

    def event(self, kind: str, text: str, **data: Any) -> None:
        """Publish a :class:`VehicleEvent` on ``flatfield/<id>/events`` (any thread)."""
        if self._session is not None and not self._stop.is_set():
            self._event_pub.put(VehicleEvent(self.id, kind, text, time.time(), data).encode())

    def neighbours(self) -> list[Neighbour]:
        """The other vehicles heard within ``cfg.neighbour_timeout`` (older ones dropped)."""
        now = self._clock()
        with self._lock:
            stale = [k for k, (_, t) in self._neighbours.items()
                     if now - t > self.cfg.neighbour_timeout]
            for k in stale:
                del self._neighbours[k]
            return [Neighbour(k, st.position, st.velocity, now - t)
                    for k, (st, t) in sorted(self._neighbours.items())]

    # ---------------------------------------------------------------- internals
    def _publish_loop(self) -> None:
        period = 1.0 / self.cfg.state_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                st = self._state()
                if st is not None:
                    self.publish_state(st)
            except Exception as exc:  # a bad sample must not end telemetry
                self.event("error", f"state publication failed: {type(exc).__name__}: {exc}")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (e.g. suspended): restart the schedule
                next_t, delay = time.monotonic(), 0.0
            self._stop.wait(max(0.0, delay))

    def _on_state_sample(self, sample) -> None:  # zenoh thread: decode and store only
        try:
            st = VehicleState.decode(sample.payload.to_bytes())
        except MessageError:
            self.bad_messages += 1
            return
        if st.vehicle_id == self.id or str(sample.key_expr) != key(st.vehicle_id, "state"):
            return  # ours, or a state whose id does not match the key it came on
        with self._lock:
            self._neighbours[st.vehicle_id] = (st, self._clock())

    def _on_field_query(self, query) -> None:  # zenoh thread: hand over only
        if query.payload is None:
            self._reply(query, self._active.encode())
            return
        with self._lock:
            busy = self._pending >= MAX_PENDING
            if not busy:
                self._pending += 1
        if busy:
            self._reply(query, FieldDecision(False, self._active.version,
                                             "busy: too many field updates in progress").encode())
            return
        try:
            self._fields.submit(self._serve_field, query)
        except RuntimeError:  # closing
            with self._lock:
                self._pending -= 1

    def _serve_field(self, query) -> None:  # field worker thread
        try:
            payload = query.payload.to_bytes()
            try:
                decision = self._validate(payload)
            except Exception as exc:
                decision = FieldDecision(False, 0, f"validation failed: {type(exc).__name__}: {exc}")
            kept = self._active.version
            if decision.accepted and decision.update is None:
                decision = FieldDecision(False, 0, "validation accepted no field")
            if decision.accepted and decision.update is not None:
                version = kept + 1
                update = dataclasses.replace(decision.update, version=version)
                try:
                    if self._on_field is not None:
                        self._on_field(update)
                except Exception as exc:
                    decision = FieldDecision(False, 0, f"the service could not take the "
                                                       f"field: {type(exc).__name__}: {exc}")
                else:
                    region = (tuple(update.region.lo), tuple(update.region.hi))
                    self._active = ActiveField(version, update.spec, update.yaw, region)
                    decision = dataclasses.replace(decision, version=version, update=update)
                    self.event("field", f"field v{version} accepted", version=version)
            if not decision.accepted:
                reason = decision.reason or "rejected"
                decision = FieldDecision(False, kept, f"{reason}; keeping field v{kept}")
                self.event("field_rejected", decision.reason, version=kept)
            self._reply(query, decision.encode())
        finally:
            with self._lock:
                self._pending -= 1

    def _on_command_query(self, query) -> None:  # zenoh thread: hand over only
        try:
            self._commands.submit(self._serve_command, query)
        except RuntimeError:
            pass

    def _serve_command(self, query) -> None:  # command worker thread
        name = ""
        if query.payload is not None:
            try:
                name = query.payload.to_bytes().decode("utf-8").strip()
            except UnicodeDecodeError:
                name = ""
        if name not in COMMANDS:
            reply = CommandReply(False, f"unknown command {name[:40]!r} "
                                        f"(one of {', '.join(COMMANDS)})")
        else:
            try:
                ok, text = self._on_command(name)
                reply = CommandReply(bool(ok), str(text))
            except Exception as exc:
                reply = CommandReply(False, f"{name} failed: {type(exc).__name__}: {exc}")
        self.event("command", f"{name or '?'}: {'ok' if reply.ok else 'refused'}: {reply.text}")
        self._reply(query, reply.encode())

    @staticmethod
    def _reply(query, payload: bytes) -> None:
        try:
            query.reply(query.key_expr, payload)
        finally:
            query.drop()  # finalises the query: the asker stops waiting
