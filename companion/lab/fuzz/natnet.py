"""The ``natnet`` target: :class:`NatNetInput` (datagrams for a receiver told a NatNet
version), the strategies that build frames with every section, the plant's own frames,
server infos and model definitions, then mutate them, and :func:`natnet`, which feeds them
to the pure parsers and to ``NatNetReceiver._on_packet``."""
from __future__ import annotations

import dataclasses
import functools
import math
import struct
from dataclasses import dataclass

from hypothesis import strategies as st

from companion.adapters import natnet as mocap
from companion.config import MocapConfig
from companion.lab.fuzz.mutate import BYTE_PIECES, F32, F64, Defect, _message, mutated
from sitl_plant import natnet as plant


# ---- natnet ----------------------------------------------------------------------------
NATNET_VERSIONS = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))


@dataclass(frozen=True)
class NatNetInput:
    """Datagrams for a receiver that was told NatNet ``version`` by the server."""

    version: tuple[int, int]
    packets: tuple[bytes, ...]


def _natnet_packet(mid: int, payload: bytes) -> bytes:
    return struct.pack("<hH", mid, len(payload) & 0xFFFF) + payload


_RB = struct.Struct("<i3f4ffh")
_BODY_IDS = st.sampled_from((1, 1, 1, 2, 0, -1, 2**31 - 1))
_CNAME = st.binary(max_size=12).map(lambda b: b.replace(b"\0", b"") + b"\0")


@st.composite
def _natnet_frame(draw, version):
    """NAT_FRAMEOFDATA with every section (marker sets, legacy markers, rigid bodies,
    skeletons, assets, labeled markers, force plates, devices) and the suffix, laid out
    as the mocap module documents it."""
    small = st.integers(0, 3)

    def section(count, body):
        if draw(st.integers(0, 19)) == 0:  # an occasional lie about the count
            count = draw(st.sampled_from((-1, 255, 65535, 65536, 2**31 - 1, -2**31)))
        head = struct.pack("<i", count)
        if version >= (4, 1):
            size = (len(body) if draw(st.integers(0, 19))
                    else draw(st.sampled_from((-1, 0, 2**31 - 1))))
            head += struct.pack("<i", size)
        return head + body

    def items(make):
        got = [make() for _ in range(draw(small))]
        return len(got), b"".join(got)

    def counted(head: bytes, size: int) -> bytes:  # an item: head, count, count * size bytes
        k = draw(small)
        return head + struct.pack("<i", k) + bytes(size * k)

    def body():
        return _RB.pack(draw(_BODY_IDS), *(draw(F32) for _ in range(8)),
                        draw(st.integers(-2**15, 2**15 - 1)))

    def channels():
        n = draw(small)
        return struct.pack("<i", n) + b"".join(
            struct.pack("<i", k) + b"\0" * 4 * k for k in (draw(small) for _ in range(n)))

    parts = [struct.pack("<i", draw(st.integers(-2**31, 2**31 - 1)))]
    parts.append(section(*items(lambda: counted(draw(_CNAME), 12))))
    k = draw(small)
    parts.append(section(k, bytes(12 * k)))
    parts.append(section(*items(body)))
    parts.append(section(*items(lambda: counted(struct.pack("<i", draw(small)), 38))))
    if version >= (4, 1):
        parts.append(section(*items(lambda: struct.pack("<ii", draw(small), 1) + body()
                                    + struct.pack("<i", 1) + bytes(26))))  # assets
    k = draw(small)
    parts.append(section(k, bytes(26 * k)))
    for _ in ("force plates", "devices"):
        parts.append(section(*items(lambda: struct.pack("<i", draw(small)) + channels())))
    parts.append(struct.pack("<IId3Q", *(draw(st.integers(0, 2**32 - 1)) for _ in range(2)),
                             draw(F64), *(draw(st.integers(0, 2**64 - 1)) for _ in range(3))))
    if version >= (4, 1) or (version >= (4, 0) and draw(st.booleans())):
        parts.append(struct.pack("<II", draw(st.integers(0, 2**32 - 1)), 0))
    parts.append(struct.pack("<h", draw(st.integers(0, 3))))
    if draw(st.booleans()):
        parts.append(struct.pack("<i", 0))  # end-of-data tag
    return _natnet_packet(7, b"".join(parts))


@st.composite
def _plant_packet(draw, version):
    """A frame, server info or model definition from the plant's own encoder."""
    what = draw(st.sampled_from(("frame", "frame", "server_info", "modeldef")))
    if what == "frame":
        bodies = tuple(plant.RigidBodySample(
            draw(_BODY_IDS), tuple(draw(F32) for _ in range(3)), tuple(draw(F32) for _ in range(4)),
            draw(F32), draw(st.booleans())) for _ in range(draw(st.integers(0, 3))))
        t = draw(st.floats(0, 1e5))
        return plant.encode_frame(plant.MocapFrame(draw(st.integers(-2**31, 2**31 - 1)), t,
                                                   t + draw(st.floats(0, 0.1)), bodies), version)
    if what == "server_info":
        packet = plant.encode_server_info(
            draw(st.sampled_from(NATNET_VERSIONS + ((2, 9), (255, 255)))),
            draw(st.integers(0, 65535)),
            draw(st.booleans()), ".".join(str(draw(st.integers(0, 255))) for _ in range(4)),
            draw(st.text(max_size=20)), tuple(draw(st.integers(0, 255)) for _ in range(4)))
        # without the sServer part (application, versions only)
        return packet if draw(st.booleans()) else _natnet_packet(1, packet[4:268])
    return plant.encode_modeldef([(draw(_BODY_IDS), draw(st.text(max_size=12)).replace("\0", ""))
                                  for _ in range(draw(st.integers(0, 3)))], version)


@st.composite
def _natnet_modeldef(draw, version):
    """NAT_MODELDEF with rigid bodies that have markers (names from 4.0), marker sets and
    description types the receiver skips (by byte count from 4.1)."""
    descriptions = []
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from((0, 1, 1, 2, 3, 5)))
        n = draw(st.integers(0, 3))
        names = b"".join(draw(_CNAME) for _ in range(n))
        if kind == 1:
            desc = (draw(_CNAME) + struct.pack("<ii3f", draw(_BODY_IDS), -1, 0, 0, 0)
                    + (struct.pack("<4f", 0, 0, 0, 1) if version >= (4, 2) else b"")
                    + struct.pack("<i", n) + bytes(16 * n) + (names if version >= (4, 0) else b""))
        elif kind == 0:
            desc = draw(_CNAME) + struct.pack("<i", n) + names
        else:
            desc = draw(st.binary(max_size=24))
        descriptions.append(struct.pack("<i", kind) + (
            struct.pack("<i", len(desc)) if version >= (4, 1) else b"") + desc)
    return _natnet_packet(5, struct.pack("<i", len(descriptions)) + b"".join(descriptions))


def _natnet_inputs() -> st.SearchStrategy:
    def datagrams(v):
        valid = st.one_of(_natnet_frame(v), _plant_packet(v), _natnet_modeldef(v),
                          st.binary(max_size=64))
        return st.tuples(mutated(valid, BYTE_PIECES | valid), st.booleans()).map(_resized)

    per_version = {v: st.lists(datagrams(v), min_size=1, max_size=3).map(
        lambda ps, v=v: NatNetInput(v, tuple(ps))) for v in NATNET_VERSIONS}
    return st.sampled_from(NATNET_VERSIONS).flatmap(per_version.__getitem__)


def _resized(t: tuple[bytes, bool]) -> bytes:
    """The packet with its header's payload size made right again (when asked): a
    mutation then reaches the parser instead of the size check."""
    data, fix = t
    if not fix or len(data) < 4:
        return data
    return data[:2] + struct.pack("<H", (len(data) - 4) & 0xFFFF) + data[4:]


def natnet(value: NatNetInput) -> str:
    parsers = [mocap.parse_server_info] + [functools.partial(p, version=v) for v in NATNET_VERSIONS
                                           for p in (mocap.parse_frame, mocap.parse_modeldef)]
    for data in value.packets:  # the pure parsers: a value or NatNetError, at any version
        for parse in parsers:
            try:
                parse(data)
            except mocap.NatNetError as exc:
                _message(str(exc), "NatNetError")
    poses: list = []
    rx = mocap.NatNetReceiver(MocapConfig(), poses.append, clock=lambda: 100.0)
    rx._on_packet(plant.encode_server_info(value.version, 1511, False, "0.0.0.0"))
    c = rx.counters
    accepted, reasons = 0, []
    for data in value.packets:
        before = dataclasses.replace(c)
        rx._on_packet(data)
        if c.malformed > before.malformed:
            reasons.append(_message(c.last_error, "malformed packet"))
        elif c.other > before.other:
            mid = struct.unpack_from("<h", data)[0]
            reasons.append(f"message id {mid}: not a frame, server info or model description "
                           "(counted as other)")
        else:
            accepted += 1
    if c.callback_errors or c.poses != len(poses):
        raise Defect(f"receiver counted {c.poses} poses, handed on {len(poses)}")
    if not accepted:
        return f"rejected: {reasons[0]}"
    if any(not all(map(math.isfinite, (p.t, *p.position, *p.q, p.mean_error))) for p in poses):
        return "accepted: pose with non-finite values handed on (the estimator drops it)"
    return "accepted"
