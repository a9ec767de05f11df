"""The ``mavlink`` target: :class:`MavlinkInput` (chunks for a fresh link, datagrams or
a stream, with or without the signing key), the strategies that build MAVLink 1 and 2
frames of the ardupilotmega dialect (fields over their whole range, signed, forged, stale
or unsigned) and mutate them, and :func:`mavlink`, which feeds them to
``MavlinkLink._feed`` and checks that telemetry stays finite."""
from __future__ import annotations

import asyncio
import dataclasses
import functools
import math
import struct
from dataclasses import dataclass

from hypothesis import strategies as st
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.adapters.link import MavlinkLink, _Pending
from companion.config import LinkConfig
from companion.flight.values import VehicleTelemetry
from companion.lab.fuzz.mutate import BYTE_PIECES, F32, F64, INF, Defect, _scratch, mutated


# ---- mavlink ---------------------------------------------------------------------------
@dataclass(frozen=True)
class MavlinkInput:
    """Chunks fed to a fresh link in turn: whole datagrams, or pieces of a byte stream.
    ``signed``: the link has the signing key (only correctly signed input accepted)."""

    chunks: tuple[bytes, ...]
    datagram: bool = True
    signed: bool = False
    autopilot: str = "auto"


SIGNING_KEY = bytes(range(32))
_FORGED_KEY = bytes(range(1, 33))
# The signature check's "now" (10 us units since 2015-01-01; here 2026-01-01), fixed so that
# the same seed generates the same bytes and they verify the same way at any time.
SIGNING_NOW = (1767225600 - 1420070400) * 100_000
_HANDLED = tuple(MavlinkLink(LinkConfig())._handlers)  # the messages the link decodes
_WAITED_PARAMS = (b"COM_OF_LOSS_T", b"GUID_OPTIONS")  # param_get pending on these
_WAITED_COMMAND = 400  # a command_long awaiting its COMMAND_ACK
_INT_RANGES = {f"{s}int{n}_t": ((0, 2**n - 1) if s else (-2**(n - 1), 2**(n - 1) - 1))
               for s in ("", "u") for n in (8, 16, 32, 64)}
# Values that select code paths in the link's handlers.
_FIELD_VALUES = {
    ("HEARTBEAT", "autopilot"): st.sampled_from((3, 12, 0, 8)),
    ("HEARTBEAT", "base_mode"): st.sampled_from((0, 1, 128, 129, 217)),
    ("HEARTBEAT", "custom_mode"): st.sampled_from((6 << 16, (6 << 16) | (4 << 24), 4, 20, 0)),
    ("PARAM_VALUE", "param_id"): st.sampled_from(_WAITED_PARAMS),
    ("PARAM_VALUE", "param_type"): st.integers(0, 12),
    ("COMMAND_ACK", "command"): st.just(_WAITED_COMMAND),
    ("COMMAND_ACK", "target_system"): st.sampled_from((0, 1)),
    ("TIMESYNC", "tc1"): st.just(0),
    ("EXTENDED_SYS_STATE", "landed_state"): st.integers(0, 5),
    ("SYS_STATUS", "voltage_battery"): st.sampled_from((0xFFFF, 12600)),
}


def _mav_value(cls, name: str) -> st.SearchStrategy:
    # fieldtypes follow the constructor's order, array_lengths the wire order
    ftype = cls.fieldtypes[cls.fieldnames.index(name)]
    n = cls.array_lengths[cls.ordered_fieldnames.index(name)]
    if ftype == "char":
        return st.binary(max_size=n) | st.just(b"\xff" * n)
    base = (F32 if ftype == "float" else F64 if ftype == "double"
            else st.integers(*_INT_RANGES[ftype]))
    special = _FIELD_VALUES.get((cls.msgname, name))
    if special is not None:
        base = special | base
    return st.lists(base, min_size=n, max_size=n) if n else base


_CODES = {"char": "s", "float": "f", "double": "d", "int8_t": "b", "uint8_t": "B", "int16_t": "h",
          "uint16_t": "H", "int32_t": "i", "uint32_t": "I", "int64_t": "q", "uint64_t": "Q"}


@functools.cache
def _formats(cls) -> tuple[tuple[str, bool], ...]:
    """struct format of each constructor argument of ``cls``, and whether it is a list."""
    out = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n, code = cls.array_lengths[cls.ordered_fieldnames.index(name)], _CODES[ftype]
        out.append((f"<{n}s" if code == "s" else f"<{max(n, 1)}{code}", bool(n) and code != "s"))
    return tuple(out)


def _unpacked(cls, raw: bytes) -> tuple:
    """Constructor arguments of ``cls`` read from raw bytes (any bit pattern: NaN, inf)."""
    out, pos = [], 0
    for fmt, is_list in _formats(cls):
        values = struct.unpack_from(fmt, raw, pos)
        pos += struct.calcsize(fmt)
        out.append(list(values) if is_list else values[0])
    return tuple(out)


@functools.cache
def _mav_values(cls) -> st.SearchStrategy:
    """Constructor arguments of message class ``cls``: field by field for the messages
    the link handles (extremes and the values that select code paths), from random bytes
    for the others (one draw: hypothesis is the cost here)."""
    if cls.msgname in _HANDLED:
        return st.tuples(*(_mav_value(cls, name) for name in cls.fieldnames))
    size = sum(struct.calcsize(fmt) for fmt, _ in _formats(cls))
    return st.binary(min_size=size, max_size=size).map(functools.partial(_unpacked, cls))


@functools.cache
def _mav_messages(v1: bool) -> st.SearchStrategy:
    """(class, arguments): a message the link handles, or any of the dialect."""
    module = mavlink1 if v1 else mavlink2
    every = tuple(sorted(module.mavlink_map.values(), key=lambda c: c.id))
    handled = tuple(c for c in every if c.msgname in _HANDLED)
    return (st.sampled_from(handled) | st.sampled_from(every)).flatmap(
        lambda cls: st.tuples(st.just(cls), _mav_values(cls)))


_SOURCES = (st.sampled_from(((1, 1), (1, 1), (1, 1), (2, 1), (1, 191), (255, 190)))
            | st.tuples(st.integers(0, 255), st.integers(0, 255)))
_SIGNING = st.sampled_from(("none", "key", "key", "forged", "stale", "future"))


@st.composite
def _mav_frame(draw):
    """One frame: a handled or any message, fields over their range, from the autopilot
    (1, 1) or elsewhere; MAVLink 1 one time in five; MAVLink 2 signed with the key, a
    wrong key, a stale or a far-future stamp, or unsigned."""
    v1 = draw(st.integers(0, 4)) == 0
    cls, values = draw(_mav_messages(v1))
    system, component = draw(_SOURCES)
    mav = (mavlink1 if v1 else mavlink2).MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = draw(st.integers(0, 255))
    signing = "none" if v1 else draw(_SIGNING)
    if signing != "none":
        s = mav.signing
        s.secret_key = _FORGED_KEY if signing == "forged" else SIGNING_KEY
        s.sign_outgoing, s.link_id = True, draw(st.integers(0, 255))
        s.timestamp = {"stale": SIGNING_NOW - 120 * 100_000, "future": 2**48 - 10}.get(
            signing, SIGNING_NOW + draw(st.integers(1, 1000)))
    return bytes(cls(*values).pack(mav))


_FRAMES = st.lists(_mav_frame(), max_size=4).map(b"".join)
_CHUNKS = st.lists(mutated(_FRAMES, BYTE_PIECES | _mav_frame()), min_size=1, max_size=4)


@st.composite
def _mavlink_inputs(draw):
    chunks = draw(_CHUNKS)
    datagram = draw(st.booleans())
    if not datagram and draw(st.booleans()):  # a stream cut anywhere: frames span chunks
        whole = b"".join(chunks)
        cuts = sorted(draw(st.lists(st.integers(0, len(whole)), max_size=5)))
        chunks = [whole[a:b] for a, b in zip([0] + cuts, cuts + [len(whole)])]
    return MavlinkInput(tuple(chunks), datagram, draw(st.booleans()),
                        draw(st.sampled_from(("auto", "px4", "ardupilot"))))



@functools.cache
def _key_file() -> str:
    path = _scratch() / "signing.key"
    path.write_bytes(SIGNING_KEY)
    path.chmod(0o600)  # load_signing_key refuses a key others may read
    return str(path)


def _finite_telemetry(tel) -> bool:
    for f in dataclasses.fields(tel):
        v = getattr(tel, f.name)
        values = v if isinstance(v, tuple) else (v,)
        for x in values:
            if isinstance(x, float) and not math.isfinite(x) and not (
                    f.name == "heartbeat_age" and x == INF):
                return False
    return True


_LINK_COUNTERS = {"bad": "malformed", "unsigned_rejected": "unsigned",
                  "bad_signature": "bad signature", "replayed": "replayed or stale",
                  "foreign": "not from the autopilot"}


def mavlink(value: MavlinkInput) -> str:
    link = MavlinkLink(LinkConfig(url="udpin:127.0.0.1:14540", autopilot=value.autopilot,
                                  signing_key=_key_file() if value.signed else ""),
                       clock=lambda: 1000.0)
    if link._check is not None:
        link._check.timestamp = SIGNING_NOW
    seen: list = []  # what the callbacks received (a check raising there would be swallowed)
    link.on_telemetry = seen.append
    link.on_imu = lambda t, accel: seen.append(accel)
    link.on_status_text = lambda severity, text: seen.append(text)
    link._pending[_WAITED_COMMAND] = _Pending(asyncio.Queue(), [], asyncio.Event())
    for name in _WAITED_PARAMS:
        link._param_waiters[name.decode()] = asyncio.Queue()
    before = link.stats
    accepted = False
    for chunk in value.chunks:
        accepted |= link._feed(chunk, datagram=value.datagram)
    s = link.stats
    if s.callback_errors:
        raise Defect(f"{s.callback_errors} callback errors")
    for x in [link.telemetry, *seen]:  # telemetry, IMU samples, status texts
        if isinstance(x, VehicleTelemetry):
            ok = _finite_telemetry(x) and isinstance(x.mode_name, str)
        else:
            ok = isinstance(x, str) or all(map(math.isfinite, x))
        if not ok:
            raise Defect(f"non-finite telemetry handed on: {x!r}")
    if accepted:
        return "accepted"
    counts = [f"{getattr(s, k) - getattr(before, k)} {what}" for k, what in _LINK_COUNTERS.items()
              if getattr(s, k) != getattr(before, k)]
    if not counts:
        held = link._parser.buf_len()
        counts = [f"no complete frame ({held} bytes held for the next chunk)" if held else
                  "no frame in the input"]
    return "rejected: " + ", ".join(counts)
