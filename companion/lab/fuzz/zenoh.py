"""The ``zenoh`` target: :class:`ZenohInput` (a payload arriving as one of
:data:`ZENOH_KINDS`), the strategies for each kind's JSON shape, mutated, and odd
payloads, the stand-ins for a zenoh query, sample and event loop, and :func:`zenoh`, which
hands the payload to the vehicle bridge, the pose receiver or the ground side's decoders.
Field updates are certified on the configured region sampled every :data:`CERTIFY_STEP`
m."""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass

from hypothesis import strategies as st

from companion.adapters import bridge
from companion.adapters.bridge import MessageError
from companion.adapters.zenoh_pose import ZenohPoseReceiver
from companion.config import Config, MocapConfig, ZenohConfig
from companion.flight.core import limits_of
from companion.lab.fuzz.field import _specs
from companion.lab.fuzz.mutate import (BYTE_PIECES, COORD, NUMBER, TEXT_PIECES, WILD, Defect,
                                       _message, json_mutated, mutated)
from fields import Box

CERTIFY_STEP = 1.0  # m: grid of the certification region in the zenoh target


# ---- zenoh -----------------------------------------------------------------------------
ZENOH_KINDS = ("field_update", "command", "state", "pose", "field_request", "decision",
               "active", "event", "command_reply")


@dataclass(frozen=True)
class ZenohInput:
    """A payload arriving as ``kind`` (see ZENOH_KINDS); None: a query without payload."""

    kind: str
    payload: bytes | None


def _vec(n):
    return st.lists(COORD, min_size=n, max_size=n) | st.lists(NUMBER, min_size=n, max_size=n)


_REGION = st.fixed_dictionaries({"min": st.just([-0.2, 0.4, -1.0]) | _vec(3),
                                 "max": st.just([2.0, 2.6, -0.2]) | _vec(3)})
_CERTIFIED = st.fixed_dictionaries({k: NUMBER for k in (
    "max_speed", "max_thrust_to_weight", "min_thrust_to_weight", "max_tilt", "max_body_rate",
    "max_body_accel", "max_speed_scale", "points")} | {"max_torque": _vec(3)})


@functools.cache
def _zenoh_shapes() -> dict[str, st.SearchStrategy]:
    request = st.fixed_dictionaries({"spec": _specs()}, optional={
        "yaw": st.sampled_from(("fixed", "velocity")), "region": _REGION})
    text = st.sampled_from(("", "uav1", "hover", "fresh")) | st.text(max_size=8)
    return {
        "field_update": request, "field_request": request,
        "state": st.fixed_dictionaries({
            "id": st.sampled_from(("uav2", "uav1")) | text, "t": NUMBER, "stamp": NUMBER,
            "position": _vec(3), "velocity": _vec(3), "q": _vec(4), "mode": text,
            "field_version": st.integers(0, 9), "health": text, "link_age": NUMBER | st.none(),
            "seq": st.integers(0, 2**32)}),
        "pose": st.fixed_dictionaries(
            {"position": _vec(3), "q": _vec(4), "seq": st.integers(0, 2**32)},
            optional={"tracking_valid": st.booleans()}),
        "decision": st.fixed_dictionaries({"accepted": st.booleans(), "version": st.integers(0, 9),
                                           "reason": text, "certified": _CERTIFIED | st.none()}),
        "active": st.fixed_dictionaries({"version": st.integers(0, 9), "spec": _specs() | st.none(),
                                         "yaw": st.sampled_from(("fixed", None)),
                                         "region": _REGION | st.none()}),
        "event": st.fixed_dictionaries({"id": text, "kind": text, "text": text, "stamp": NUMBER},
                                       optional={"data": st.dictionaries(st.text(max_size=4), WILD,
                                                                         max_size=3)}),
        "command_reply": st.fixed_dictionaries({"ok": st.booleans(), "text": text}),
        "command": (st.sampled_from(bridge.COMMANDS + (" land\n", "LAND", "", "arm;land"))
                    | st.text(max_size=12)),
    }


def _json_bytes(obj) -> bytes:
    # NaN/Infinity literals on purpose: a sender that does not refuse them is what is faked.
    if isinstance(obj, str):
        return obj.encode("utf-8", "surrogatepass")
    return json.dumps(obj).encode()


# Payloads no shape produces: large, deep, not an object, not text.
_ODD_PAYLOADS = st.one_of(
    st.integers(0, 200_000).map(
        lambda n: b'{"spec": {"type": "uniform", "velocity": [1, 0, 0]}, "x": "' + b"a" * n + b'"}'),
    st.integers(1, 200_000).map(lambda n: b"[" * n + b"]" * n),
    st.integers(1, 60_000).map(lambda n: b'{"a":' * n + b"1" + b"}" * n),
    st.integers(1, 40_000).map(lambda n: b"[" + b"1e308," * n + b"1]"),
    st.sampled_from((b"null", b"1", b"[]", b'"x"', b"NaN", b"true", b"{}", b"\xff\xfe", b"",
                     b'{"a": 1, "a": 2}', b"1" * 5000, b"\xef\xbb\xbf{}")),
    st.binary(max_size=64))


@functools.cache
def _zenoh_inputs() -> st.SearchStrategy:
    shapes = _zenoh_shapes()

    def for_kind(kind):
        payload = json_mutated(shapes[kind]).map(_json_bytes)
        payload = mutated(payload, BYTE_PIECES | TEXT_PIECES, most=1)
        payload = st.one_of(payload, payload, payload, _ODD_PAYLOADS)
        return st.tuples(st.just(kind), payload | st.none() if kind == "command" else payload)
    return st.sampled_from(ZENOH_KINDS).flatmap(for_kind).map(lambda t: ZenohInput(*t))


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Query:
    """What the bridge uses of a zenoh query or sample: payload, key, reply, drop."""

    def __init__(self, payload: bytes | None, key_expr: str = "") -> None:
        self.payload = None if payload is None else _Payload(payload)
        self.key_expr = key_expr
        self.replies: list[bytes] = []

    def reply(self, key_expr, payload: bytes) -> None:
        self.replies.append(payload)

    def drop(self) -> None:
        pass


@functools.cache
def _validation():
    cfg = Config()
    return limits_of(cfg), Box(cfg.field.region_min, cfg.field.region_max, CERTIFY_STEP)


_CATCH_ALLS = ("spec: cannot be compiled", "certification failed", "validation failed",
               "the service could not take")


def zenoh(value: ZenohInput) -> str:
    kind, payload = value.kind, value.payload
    if kind in ("field_update", "command"):
        limits, region = _validation()
        b = bridge.VehicleBridge(
            ZenohConfig(), "uav1", on_command=lambda name: (True, f"{name} accepted"),
            validate=functools.partial(bridge.validate_field_update, limits=limits,
                                       default_region=region))
        q = _Query(payload)
        if kind == "command":
            b._serve_command(q)
            reply = bridge.CommandReply.decode(q.replies[0])
            return "accepted" if reply.ok else f"rejected: {_message(reply.text, 'command reply')}"
        b._pending += 1  # as _on_field_query does before handing over
        b._serve_field(q)
        decision = bridge.FieldDecision.decode(q.replies[0])
        if decision.accepted:
            if decision.certified is None or b.active.version != decision.version:
                raise Defect(f"accepted without figures or version: {decision}")
            return "accepted: field update certified and taken"
        reason = decision.reason.removesuffix("; keeping field v0")
        if reason == decision.reason or reason.startswith(_CATCH_ALLS):
            raise Defect(f"field update refused by a catch-all: {decision.reason}")
        return f"rejected: {_message(reason, 'field decision')}"
    counted = None  # state: whether the bridge counted it as a bad message
    try:
        if kind == "state":
            b = bridge.VehicleBridge(ZenohConfig(), "uav1", validate=None, on_command=None)
            b._on_state_sample(_Query(payload, bridge.key("uav2", "state")))
            counted = b.bad_messages
            bridge.VehicleState.decode(payload)
            if counted:
                raise Defect("a state that decodes was counted bad")
        elif kind == "pose":
            poses: list = []
            rx = ZenohPoseReceiver(ZenohConfig(), MocapConfig(), "uav1", poses.append,
                                   clock=lambda: 5.0)
            rx._loop = _Loop()
            rx._sample(_Query(payload))
            if rx.malformed or len(poses) != 1:
                bridge.PoseMessage.decode(payload)  # raises the reason it was dropped
                raise Defect("a pose that decodes was dropped")
        else:
            {"field_request": bridge.FieldRequest, "decision": bridge.FieldDecision,
             "active": bridge.ActiveField, "event": bridge.VehicleEvent,
             "command_reply": bridge.CommandReply}[kind].decode(payload)
    except MessageError as exc:
        if counted == 0:
            raise Defect("an undecodable state was not counted bad") from None
        return f"rejected: {_message(str(exc), 'MessageError')}"
    return "accepted"


class _Loop:
    """The event loop a zenoh callback hands poses to, calling at once."""

    @staticmethod
    def call_soon_threadsafe(callback, *args) -> None:
        callback(*args)
