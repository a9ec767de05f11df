"""Bounded fuzzing of every input surface the vehicle reads from outside.

A *target* takes one generated input and returns its outcome: ``"accepted"``,
``"accepted: <note>"`` (taken, with something worth counting, e.g. a NaN pose handed on)
or ``"rejected: <message>"``. It raises only on a defect: an exception other than the
surface's documented rejection, a rejection whose message does not say what is wrong,
or a broken invariant (non-finite telemetry stored, an expression that ran code). Each
target calls the entry point that real input reaches first, so that what is fuzzed is
what is exposed:

* ``natnet`` -- :meth:`companion.mocap.NatNetReceiver._on_packet`, which every UDP
  datagram from the mocap network reaches (dispatch of FRAMEOFDATA / SERVERINFO /
  MODELDEF, NatNetError counted as a malformed packet), on a receiver primed with the
  input's NatNet version; and the pure parsers ``parse_frame``, ``parse_modeldef`` at
  3.0, 3.1, 4.0, 4.1, 4.2 and ``parse_server_info`` (rejection: NatNetError). Inputs:
  frames with every section populated (encoded here from the layout in the mocap
  module's docstring) and frames, server infos and model definitions from the plant's
  independent encoder (sitl_plant.natnet), then mutated; poses with non-finite values
  are counted (the estimator drops them).
* ``mavlink`` -- :meth:`companion.link.MavlinkLink._feed`, where every datagram or
  stream chunk from the autopilot port goes, on a link that was never opened (no
  socket), plain or with a signing key (signed, forged, stale and unsigned frames go
  through the signature check). Inputs: MAVLink 2 and 1 frames of pymavlink's
  ardupilotmega dialect, the messages the link handles and any others, fields drawn over
  their whole range (NaN, inf), from the autopilot and from others, concatenated,
  re-split, mutated. Accepted when a message from the autopilot was taken; otherwise
  the rejection names the link's counters. Telemetry must stay finite.
* ``field`` -- :func:`fields.from_spec` (parse, lower, bound) and, for strings,
  :func:`fields.parse.parse_expression` (rejections: SpecError, ExpressionError); a
  field that builds is evaluated (``Field.flow``, order 4, at two points; NaN is a
  reported outcome) and must round-trip through ``to_spec``. Inputs: specs of every
  registered node type with their parameters drawn from the registry's own schema,
  deep and wide compositions, then mutated (wrong types, NaN, huge numbers, missing and
  unknown keys); expression strings from the grammar mixed with hostile fragments
  (:data:`HOSTILE`). Every expression input is followed by a check that nothing ran:
  the fragments that would create :data:`SENTINEL` or set ``builtins.FF_FUZZ_PWNED``
  must leave no trace.
* ``config`` -- :func:`companion.config.load_config` on a file (what ``flatfield
  companion --config`` reads; rejection: ConfigError naming the key, or the file for
  undecodable text), cross-checked against ``config_from_dict(tomllib.loads(...))``.
  Inputs: the documented configuration (``describe()``) and schema-shaped tables, then
  mutated (NaN, inf, huge integers and arrays, wrong types, unicode, broken TOML,
  invalid UTF-8).
* ``zenoh`` -- what the vehicle runs on zenoh payloads: field updates through
  :meth:`companion.bridge.VehicleBridge._serve_field` with ``validate_field_update`` (the
  reply must decode as a FieldDecision), commands through ``_serve_command``, neighbour
  states through ``_on_state_sample``, mocap poses through
  :meth:`companion.zenoh_pose.ZenohPoseReceiver._sample`, and the ground side's decoders
  (FieldRequest, FieldDecision, ActiveField, VehicleEvent, CommandReply). Rejection:
  MessageError, or a refused FieldDecision whose reason names the bad part (a reason
  from the bridge's catch-alls, "cannot be compiled" or "certification failed", is a
  defect). Certification runs on the configured region sampled every
  :data:`CERTIFY_STEP` m (9 points): it is what accepts or refuses, at ~20 ms an input.

:func:`run` drives a target with hypothesis for a given number of inputs and seed (the
same seed generates the same inputs) and returns a :class:`Report`. Times are CPU time
of the input alone (a loaded machine's scheduling and the fuzzer's own garbage
collection are not billed to it): over :data:`HANG_S` is a hang, and an input still
running after :data:`LIMIT_S` is interrupted. Bounded campaigns are run by hand
(``flatfield fuzz --count 100000 --seed 1``); the tests run a short one.
"""
from __future__ import annotations

import asyncio
import atexit
import builtins
import contextlib
import dataclasses
import functools
import gc
import json
import logging
import math
import os
import re
import shutil
import signal
import struct
import tempfile
import threading
import time
import tomllib
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import hypothesis
import numpy as np
from hypothesis import HealthCheck, Phase, Verbosity, given, settings, strategies as st
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion import bridge, mocap
from companion.bridge import MessageError
from companion.config import Config, ConfigError, LinkConfig, MocapConfig, ZenohConfig
from companion.config import config_from_dict, describe, load_config
from companion.core import limits_of
from companion.link import MavlinkLink, _Pending
from companion.values import VehicleTelemetry
from companion.zenoh_pose import ZenohPoseReceiver
from fields import Box, SpecError, from_spec
from fields.graph import Graph
from fields.paper import EXAMPLES
from fields.parse import ExpressionError, parse_expression
from fields.spec import REGISTRY
from sitl_plant import natnet as plant

__all__ = ["NatNetInput", "MavlinkInput", "ZenohInput", "Finding", "Report", "TARGETS",
           "run", "strategy", "natnet", "mavlink", "field", "config", "zenoh", "HOSTILE",
           "SENTINEL", "HANG_S", "LIMIT_S", "CERTIFY_STEP"]

HANG_S = 1.0  # s: a single input slower than this is a hang
LIMIT_S = 10.0  # s of CPU time after which an input is interrupted (and counted a hang)
FINDINGS_PER_KIND = 3  # failing inputs kept per crash kind (and for hangs); all are counted
CERTIFY_STEP = 1.0  # m: grid of the certification region in the zenoh target
CHUNK = 10_000  # inputs per hypothesis run (see run)

SENTINEL = "/tmp/ff_fuzz_sentinel"  # an expression that ran code would create this
PWNED = "FF_FUZZ_PWNED"  # ... or set this attribute of builtins

NAN, INF = math.nan, math.inf


class Defect(AssertionError):
    """A target broke its contract (see the module docstring)."""


# ---- values and mutations (shared by all targets) -------------------------------------
EXTREME_FLOATS = (0.0, -0.0, 0.5, -1.5, 1e-45, 5e-324, 3.4e38, -3.4e38, 1e308, -1e308,
                  1.7976931348623157e308, NAN, INF, -INF)
F32 = st.floats(-100, 100, width=32) | st.floats(width=32)  # mostly plausible, any float32
F64 = st.floats(-1e4, 1e4) | st.floats() | st.sampled_from(EXTREME_FLOATS)
COORD = st.floats(-5, 5, allow_nan=False) | st.integers(-5, 5)
# Numbers as JSON and TOML carry them: any float, and integers no float can hold.
HUGE_INTS = st.sampled_from((2**53 + 1, 2**64, 10**400, -10**400))
NUMBER = F64 | COORD | HUGE_INTS

# Packed numbers to overwrite or splice into binary messages: huge and negative counts,
# sizes, NaN/inf floats.
PACKED = tuple([struct.pack("<i", v) for v in (-1, 0, 1, 2**31 - 1, -2**31, 0xFFFF, 0x10000)]
               + [struct.pack("<f", v) for v in (NAN, INF, -INF, 3.4e38)]
               + [struct.pack("<d", v) for v in (NAN, INF, 1e308)]
               + [b"\xff\xff", b"\x00\x00", b"\x00", b"\xfd", b"\xfe"])

# Text fragments hostile to expression, JSON and TOML parsers alike.
HOSTILE = (
    "__import__('os')", f"__import__('os').system('touch {SENTINEL}')",
    f"open({SENTINEL!r}, 'w')", f"(lambda: open({SENTINEL!r}, 'w'))()",
    f"__import__('builtins').setattr(__import__('builtins'), {PWNED!r}, 1)",
    f"setattr(__builtins__, {PWNED!r}, 1)", "exec('1')", "eval('x')", "globals()",
    "().__class__", "().__class__.__bases__[0].__subclasses__()", "x.__class__", "x.real",
    "sin.__globals__", "lambda: 1", "lambda x: x", "[c for c in (1,)]", "{c for c in ()}",
    "(c for c in ())", "{1: 2}", "x if y else z", "x < y", "not x", "x and y", "x == y",
    "9**9**9", "x**1e308", "2**64", "x**65", "10**400", "1e400", "0**-1", "1/0", "log(0)",
    "sqrt(-1)", "exp(1000)", "(" * 41 + "x" + ")" * 41, "(" * 200, ")" * 3, "-" * 500 + "x",
    "+".join(["x"] * 300), "x" * 1001, "1" * 5000, "sin(x, y)", "sin()", "sin(x=1)",
    "sin(*x)", "atan2(x)", "x[0]", "x(1)", "'a' * 99", "b'x'", "...", "None", "True",
    "(x := 1)", "f'{x}'", "await x", "yield x", "*x", "x @ y", "x // y", "x % y", "x << y",
    "~x", "\x00", "x\x00y", "\uff58", "\U0001d465 + 1", "\u00e9", "\u202ex", "\ud800", "#",
    "x # c", "\\", "x;import os", "x\nimport os", "\t", "\r\n", "\ufeff", "nan", "inf",
    "NaN", "Infinity", "-Infinity", '"', "'", "[", "]", "{", "}", ",", ":", "=", "\"\"\"",
    "'''", "[[", "9" * 400, "1e999", "0x7fffffffffffffffff", "1979-05-27T07:32:00Z",
    "[" * 3000, "{\"a\":" * 3000,
)
TEXT_PIECES = st.sampled_from(HOSTILE) | st.text(max_size=8)
BYTE_PIECES = st.sampled_from(PACKED) | st.binary(max_size=16)
MAX_LEN = 1 << 18  # a mutation never grows an input beyond this (bytes or characters)

MUTATIONS = ("flip", "truncate", "cut", "insert", "overwrite", "repeat", "replace", "number")
# Replacements for a number in text (JSON, TOML, expressions): huge, tiny, non-finite,
# malformed.
NUMBER_LITERALS = ("0", "-0", "-1", "1e400", "-1e400", "1e-400", "NaN", "Infinity", "-Infinity",
                   "nan", "inf", "9" * 400, "9" * 5000, "18446744073709551616", "5e-324",
                   "1.7976931348623157e308", "0x7fffffff", "1_000", "01", "1.", ".5", "1e", "true")
_NUMBER = re.compile(r"-?\d+(\.\d+)?([eE][-+]?\d+)?")


def _mutate(draw, data, pieces):
    """One mutation of ``data`` (bytes or str): a bit flip (bytes) or a replaced
    character (str), a truncation, a cut, an inserted or overwriting piece (from
    ``pieces``: random, extreme or another valid message), a repeated slice, a number
    literal swapped for an extreme one, or a replacement."""
    n = len(data)
    i = draw(st.integers(0, n))
    how = draw(st.sampled_from(MUTATIONS))
    if how == "flip" and n:
        i = min(i, n - 1)
        new = (bytes([data[i] ^ (1 << draw(st.integers(0, 7)))]) if isinstance(data, bytes)
               else draw(st.characters()))
        return data[:i] + new + data[i + 1:]
    if how == "truncate":
        return data[:i]
    if how == "cut":
        return data[:i] + data[draw(st.integers(i, n)):]
    if how in ("insert", "overwrite"):
        piece = _like(data, draw(pieces))
        return data[:i] + piece + data[i + (len(piece) if how == "overwrite" else 0):]
    if how == "repeat":
        j = draw(st.integers(i, n))
        k = draw(st.sampled_from((2, 3, 10, 100, 10_000)))
        k = min(k, MAX_LEN // max(1, j - i))
        return data[:j] + data[i:j] * k + data[j:]
    if how == "number":
        text = data if isinstance(data, str) else data.decode("latin-1")
        spans = [m.span() for m in _NUMBER.finditer(text, 0, 5000)]  # the first ones: bounded cost
        if spans:
            a, b = draw(st.sampled_from(spans))
            return _like(data, text[:a] + draw(st.sampled_from(NUMBER_LITERALS)) + text[b:])
        return data
    return _like(data, draw(pieces)) if how == "replace" else data


def _like(data, piece):
    """``piece`` as the type of ``data``: text pieces go into bytes as UTF-8 (lone
    surrogates too), bytes into text as Latin-1."""
    if type(piece) is type(data):  # noqa: E721
        return piece
    if isinstance(piece, str):
        return piece.encode("utf-8", "surrogatepass")
    return piece.decode("latin-1")


@st.composite
def mutated(draw, base: st.SearchStrategy, pieces: st.SearchStrategy, most: int = 3):
    """``base`` with 0..most mutations (zero: the valid message itself)."""
    data = draw(base)
    for _ in range(draw(st.integers(0, most))):
        data = _mutate(draw, data, pieces)
    return data


# Wrong values for any JSON-like slot: wrong types, non-finite and huge numbers, odd text.
EXTREME_VALUES = st.sampled_from([
    None, True, False, 0, -1, 1, 2, 0.5, -0.0, NAN, INF, -INF, 1e308, -1e308, 5e-324, 2**53 + 1,
    2**64, 10**400, -10**400, "", "x", "1", "nan", "\x00", "\ud800", [], {}, [1, 2, 3], [NAN] * 3,
    {"type": "uniform"}, list(range(1000))])
WILD = st.one_of(EXTREME_VALUES, EXTREME_VALUES, st.text(max_size=6), st.floats(), st.integers())


def _paths(obj, limit: int = 64) -> list[tuple]:
    """Paths (key/index tuples) to every value in ``obj``, at most ``limit`` deep."""
    out, stack = [], [((), obj)]
    while stack:
        path, v = stack.pop()
        out.append(path)
        if len(path) < limit and isinstance(v, (dict, list)):
            items = v.items() if isinstance(v, dict) else enumerate(v)
            stack.extend((path + (k,), x) for k, x in items)
    return out


_DROP = object()


def _replace(obj, path, value):
    """``obj`` with the value at ``path`` replaced (or dropped: _DROP); a new object."""
    if not path:
        return value
    out = dict(obj) if isinstance(obj, dict) else list(obj)
    new = _replace(obj[path[0]], path[1:], value)
    if new is _DROP:
        del out[path[0]]
    else:
        out[path[0]] = new
    return out


@st.composite
def json_mutated(draw, base: st.SearchStrategy, most: int = 2):
    """A JSON-like value from ``base`` with 0..most structural mutations at random
    places: a value replaced by a wild one, a key dropped or added, a value wrapped in a
    list or nested deeply."""
    obj = draw(base)
    for _ in range(draw(st.integers(0, most))):
        path = draw(st.sampled_from(_paths(obj)))
        how = draw(st.sampled_from(("wild", "wild", "drop", "add", "wrap", "deep")))
        old = _get(obj, path)
        if how == "wild" or (how == "drop" and not path):
            new = draw(WILD)
        elif how == "drop":
            new = _DROP
        elif how == "add" and isinstance(old, dict):
            key = draw(st.sampled_from(("bogus", "type", "")) | st.text(max_size=6))
            new = {**old, key: draw(WILD)}
        elif how == "wrap":
            new = [old]
        else:
            depth = draw(st.sampled_from((10, 40, 200)))
            new = functools.reduce(lambda v, _: [v], range(depth), old)
        obj = _replace(obj, path, new)
    return obj


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def _message(text: str, what: str) -> str:
    """``text`` if it says something (words, not just a type name or a number)."""
    if len(text.strip()) < 8 or not re.search("[A-Za-z]{3}", text):
        raise Defect(f"{what}: uninformative rejection {text!r}")
    return text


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
def _scratch() -> Path:
    """A directory for the files targets read (removed at exit)."""
    path = Path(tempfile.mkdtemp(prefix="ff_fuzz_"))
    atexit.register(shutil.rmtree, path, True)
    return path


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


# ---- field -----------------------------------------------------------------------------
_FUNCTIONS = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh")
_ATOMS = (st.sampled_from(("x", "y", "z", "pi", "e", "0", "1", "2", "0.5", "9", "1e308", "1e-9"))
          | st.floats(-100, 100).map(repr) | st.integers(0, 99).map(str))


def _compose(children):
    binary = st.tuples(children, st.sampled_from(("+", "-", "*", "/", "**", "^")), children)
    return st.one_of(
        binary.map(lambda t: f"({t[0]} {t[1]} {t[2]})"), binary.map("".join),
        children.map(lambda a: f"-{a}"),
        st.tuples(st.sampled_from(_FUNCTIONS), children).map(lambda t: f"{t[0]}({t[1]})"),
        st.tuples(children, children).map(lambda t: f"atan2({t[0]}, {t[1]})"))


EXPRESSIONS = st.recursive(_ATOMS, _compose, max_leaves=12)


def _expressions() -> st.SearchStrategy:
    return mutated(EXPRESSIONS, TEXT_PIECES | EXPRESSIONS) | st.sampled_from(HOSTILE)


def _number_param(meta) -> st.SearchStrategy:
    lo = meta["gt"] if meta["gt"] is not None else meta["ge"]
    hi = meta["le"]
    if lo is None:
        return st.floats(-3, 3) | st.integers(-3, 3)
    valid = st.floats(lo, hi if hi is not None else lo + 5).filter(
        lambda v: meta["gt"] is None or v > meta["gt"])
    return st.one_of(valid, valid, valid, NUMBER)  # within bounds mostly


def _node(name: str, children: st.SearchStrategy) -> st.SearchStrategy:
    values = {"number": None, "sign": st.sampled_from((1, -1)), "bool": st.booleans(),
              "vec3": st.lists(COORD, min_size=3, max_size=3),
              "point": st.lists(COORD, min_size=2, max_size=3), "expr": EXPRESSIONS,
              "field": children, "fields": st.lists(children, min_size=1, max_size=3)}
    required, optional = {"type": st.just(name)}, {}
    for f in dataclasses.fields(REGISTRY[name]):
        s = values[f.metadata["kind"]]
        s = _number_param(f.metadata) if s is None else s
        (required if f.default is dataclasses.MISSING else optional)[f.name] = s
    return st.fixed_dictionaries(required, optional=optional)


@functools.cache
def _specs() -> st.SearchStrategy:
    """Valid specs of every registered node type (leaves, and combinators over them),
    the bundled examples, deep chains and wide sums."""
    combinator = {n for n, c in REGISTRY.items()
                  if any(f.metadata["kind"] in ("field", "fields") for f in dataclasses.fields(c))}
    leaves = st.one_of([_node(n, st.nothing()) for n in sorted(set(REGISTRY) - combinator)])
    tree = st.recursive(leaves, lambda ch: st.one_of([_node(n, ch) for n in sorted(combinator)]),
                        max_leaves=5)

    def chain(n):  # combinators nested n deep (MAX_DEPTH is 16)
        spec = {"type": "uniform", "velocity": [1, 0, 0]}
        for i in range(n):
            spec = [{"type": "scale", "factor": 1.01, "field": spec},
                    {"type": "speed_limit", "max_speed": 3, "field": spec},
                    {"type": "rotate", "yaw": 0.1, "field": spec}][i % 3]
        return spec

    wide = st.tuples(leaves, st.sampled_from((8, 64, 65, 300))).map(
        lambda t: {"type": "sum", "terms": [t[0]] * t[1]})
    return st.one_of(tree, tree, st.sampled_from([f() for f in EXAMPLES.values()]),
                     st.integers(0, 40).map(chain), wide)


POINTS = ((0.9, 1.5, -0.5), (0.0, 0.0, 0.0))  # NED m: the arena's centre, and the origin


def _no_trace() -> None:
    if os.path.exists(SENTINEL) or hasattr(builtins, PWNED):
        raise Defect("an expression executed code (sentinel created)")


def field(value: Any) -> str:
    try:
        if isinstance(value, str):
            g = Graph()
            parse_expression(value, g, {n: g.var(n) for n in "xyz"})
            value = {"type": "expression", "vx": value}
        f = from_spec(value)
    except ExpressionError as exc:
        return f"rejected: {_message(str(exc), 'ExpressionError')}"
    except SpecError as exc:
        if exc.path and not str(exc).startswith(exc.path):
            raise Defect(f"SpecError path {exc.path!r} missing from {str(exc)!r}") from None
        return f"rejected: {_message(str(exc), 'SpecError')}"
    finally:
        _no_trace()
    if from_spec(f.to_spec()) != f:
        raise Defect("to_spec does not round-trip")
    finite = True
    for p in POINTS:
        d = f.flow(p, order=4)
        if d.shape != (4, 3):
            raise Defect(f"flow shape {d.shape}")
        finite &= bool(np.all(np.isfinite(d)))
    _no_trace()
    return "accepted" if finite else "accepted: non-finite flow derivatives (reported as NaN)"


# ---- config ----------------------------------------------------------------------------
@functools.cache
def _schema() -> dict[str, dict[str, Any]]:
    cfg = Config()
    return {s.name: {f.name: getattr(getattr(cfg, s.name), f.name)
                     for f in dataclasses.fields(getattr(cfg, s.name))}
            for s in dataclasses.fields(cfg)}


def _config_value(default) -> st.SearchStrategy:
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.integers(0, 2000) | HUGE_INTS
    if isinstance(default, float):
        return st.floats(-1, 400, allow_nan=False) | NUMBER
    if isinstance(default, str):
        return st.just(default) | st.text(max_size=12)
    n = len(default) or 3
    return st.lists(st.floats(-5, 5, allow_nan=False), min_size=n, max_size=n) | st.lists(
        NUMBER, min_size=n, max_size=n)


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else "inf" if v == INF else "-inf" if v == -INF else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml(x)}" for k, x in v.items()
                               if x is not None) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v if x is not None) + "]"
    return '"?"'


def _render(tables: dict) -> str:
    """A {section: {key: value}} document as TOML (values that are not tables first,
    as TOML requires; None, which TOML cannot say, left out)."""
    top = [f"{_toml_key(str(k))} = {_toml(v)}" for k, v in tables.items()
           if not isinstance(v, dict) and v is not None]
    for k, v in tables.items():
        if isinstance(v, dict):
            top.append(f"[{_toml_key(str(k))}]")
            top += [f"{_toml_key(str(kk))} = {_toml(vv)}" for kk, vv in v.items() if vv is not None]
    return "\n".join(top) + "\n"


@functools.cache
def _config_inputs() -> st.SearchStrategy:
    schema = _schema()
    sections = st.sampled_from(sorted(schema)).flatmap(lambda s: st.tuples(
        st.just(s), st.fixed_dictionaries({}, optional={k: _config_value(v)
                                                        for k, v in schema[s].items()})))
    tables = st.lists(sections, max_size=4).map(dict)
    text = st.just(describe()) | json_mutated(tables).map(
        lambda t: _render(t) if isinstance(t, dict) else f"x = {_toml(t)}\n")
    pieces = TEXT_PIECES | st.sampled_from(("= nan", "= inf", "= " + "9" * 400, "= -1",
                                            "[bogus]\n", "[vehicle]\n", "bogus = 1\n", "= [1, 2]",
                                            "= {a = 1}", '= "s"', "= true", "= []"))
    as_bytes = mutated(text, pieces).map(lambda s: s.encode("utf-8", "surrogatepass"))
    return mutated(as_bytes, BYTE_PIECES, most=1)


def config(data: bytes) -> str:
    path = _scratch() / "companion.toml"
    path.write_bytes(data)
    try:
        parsed = tomllib.loads(data.decode("utf-8"))
    except (ValueError, RecursionError):  # TOMLDecodeError, UnicodeDecodeError, 5000 digits
        parsed = None
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        msg = _message(str(exc), "ConfigError")
        if msg.startswith(f"{path}: "):
            if parsed is not None:
                raise Defect(f"file refused ({msg}) but it parses as TOML") from None
            return f"rejected: <file>: {msg[len(str(path)) + 2:]}"
        names = set(_schema()) | set(parsed or ())
        if not any(msg.startswith(n + c) for n in names for c in ".:[ "):
            raise Defect(f"rejection does not name the key: {msg!r}") from None
        return f"rejected: {msg}"
    if parsed is None or config_from_dict(parsed) != cfg:
        raise Defect("load_config and config_from_dict(tomllib.loads()) disagree")
    return "accepted"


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


# ---- runner ----------------------------------------------------------------------------
TARGETS: dict[str, Callable[[Any], str]] = {
    "natnet": natnet, "mavlink": mavlink, "field": field, "config": config, "zenoh": zenoh}

_STRATEGIES = {"natnet": _natnet_inputs, "mavlink": _mavlink_inputs,
               "field": lambda: st.one_of(_expressions(), json_mutated(_specs()),
                                          json_mutated(_specs())),
               "config": _config_inputs, "zenoh": _zenoh_inputs}


@functools.cache
def strategy(target: str) -> st.SearchStrategy:
    """The hypothesis strategy generating inputs for ``target``."""
    return _STRATEGIES[target]()


@dataclass(frozen=True)
class Finding:
    """A crash or hang: the input (repr; bytes as hex) to keep as a regression case, and
    its place in the run (the same seed generates it again as input ``index``)."""

    kind: str  # "crash" or "hang"
    index: int
    input: str
    error: str  # exception and where it was raised, or the time taken
    seconds: float


@dataclass
class Report:
    """One bounded run of one target."""

    target: str
    seed: int
    inputs: int = 0
    accepted: int = 0
    rejected: int = 0
    crashes: int = 0
    hangs: int = 0
    rejections: Counter = dc_field(default_factory=Counter)  # clustered message -> count
    crash_kinds: Counter = dc_field(default_factory=Counter)  # exception and place -> count
    notes: Counter = dc_field(default_factory=Counter)  # accepted with a note -> count
    findings: list[Finding] = dc_field(default_factory=list)
    max_input_s: float = 0.0  # CPU time of the slowest input
    slowest: str = ""  # the slowest input (repr, cut at 500 characters)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not (self.crashes or self.hangs)

    @property
    def rate(self) -> float:
        return self.inputs / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["rejections"] = dict(self.rejections.most_common())
        d["notes"] = dict(self.notes)
        d["crash_kinds"] = dict(self.crash_kinds.most_common())
        d["rate"] = self.rate
        return d


def cluster(message: str) -> str:
    """Rejections grouped by kind: numbers as '#', the quoted bad value cut, 60 chars."""
    message = re.sub(r"\d+(\.\d+)?(e[-+]?\d+)?", "#", message)
    return re.split(r",? got ", message, maxsplit=1)[0][:60]


def _show(value: Any) -> str:
    return "hex:" + value.hex() if isinstance(value, bytes) else repr(value)


class _Interrupted(BaseException):
    """Raised into an input that ran past LIMIT_S (BaseException: no ``except Exception``
    in the code under test may swallow it)."""


@dataclass
class _Cpu:
    seconds: float = 0.0  # CPU time of one input


@contextlib.contextmanager
def _timed_input(limit: float, cpu: _Cpu):
    """Run one input with garbage collection paused (a collection of the fuzzer's own,
    growing heap is not the input's time), interrupted after ``limit`` s of CPU time
    (ITIMER_PROF: SIGALRM, which pytest-timeout uses, is left alone); its CPU time goes
    to ``cpu``."""
    collecting = gc.isenabled()
    gc.disable()
    main = threading.current_thread() is threading.main_thread()
    if main:
        def interrupt(signum, frame):
            raise _Interrupted()
        old = signal.signal(signal.SIGPROF, interrupt)
        signal.setitimer(signal.ITIMER_PROF, limit)
    t0 = time.thread_time()
    try:
        yield
    finally:
        cpu.seconds = time.thread_time() - t0
        if main:
            signal.setitimer(signal.ITIMER_PROF, 0)
            signal.signal(signal.SIGPROF, old)
        if collecting:
            gc.enable()


@contextlib.contextmanager
def _quiet():
    # Every rejected input would log a warning (first of its kind per receiver or link).
    loggers = [logging.getLogger(n) for n in ("companion", "fields", "sitl_plant")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings():  # ast.parse warns about odd literals in expressions
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _where(exc: BaseException) -> tuple[str, str]:
    """(kind, detail): the exception type and the innermost frame outside this module
    (the same bug), and its message."""
    frames = traceback.extract_tb(exc.__traceback__)
    f = ([f for f in frames if "/companion/fuzz.py" not in f.filename] or frames)[-1]
    kind = f"{type(exc).__name__} at {Path(f.filename).name}:{f.lineno} in {f.name}"
    return kind, f"{kind}: {str(exc)[:200]}"


def run(target: str, count: int, seed: int = 0, *, hang_s: float = HANG_S,
        limit_s: float = LIMIT_S, progress: Callable[[Report], None] | None = None,
        every: int = 10_000) -> Report:
    """Feed ``count`` generated inputs to ``target`` (hypothesis, seeded by ``seed``);
    every outcome is tallied, crashes and hangs recorded with their input. A hang that
    finished is also tallied by its outcome; an interrupted one and a crash are not."""
    fn, strat = TARGETS[target], strategy(target)
    rep = Report(target, seed)
    kept: Counter = Counter()

    def keep(kind: str, key: str, value, error: str, dt: float) -> None:
        kept[key] += 1
        if kept[key] <= FINDINGS_PER_KIND:
            rep.findings.append(Finding(kind, rep.inputs, _show(value), error, dt))

    def one(value) -> None:
        if rep.inputs >= count:
            return
        rep.inputs += 1
        cpu = _Cpu()
        try:
            with _timed_input(limit_s, cpu):
                outcome = fn(value)
            if outcome == "accepted" or outcome.startswith("accepted: "):
                rep.accepted += 1
                if outcome != "accepted":
                    rep.notes[outcome[10:]] += 1
            elif outcome.startswith("rejected: "):
                kind = cluster(_message(outcome[10:], target))
                rep.rejected += 1
                rep.rejections[kind] += 1
            else:
                raise Defect(f"outcome {outcome!r}")
        except _Interrupted:
            rep.hangs += 1
            keep("hang", "hang", value, f"interrupted after {cpu.seconds:.1f} s", cpu.seconds)
        except Exception as exc:
            kind, detail = _where(exc)
            rep.crashes += 1
            rep.crash_kinds[kind] += 1
            keep("crash", kind, value, detail, cpu.seconds)
        else:
            if cpu.seconds > hang_s:
                rep.hangs += 1
                keep("hang", "hang", value, f"took {cpu.seconds:.2f} s", cpu.seconds)
        if cpu.seconds > rep.max_input_s:
            rep.max_input_s, rep.slowest = cpu.seconds, _show(value)[:500]
        if progress is not None and rep.inputs % every == 0:
            rep.wall_s = time.perf_counter() - start
            progress(rep)

    start = time.perf_counter()
    attempt = 0
    # Runs of at most CHUNK inputs, each seeded from ``seed``: a run's data tree (memory
    # growing with its inputs) is dropped after it, and one that stops early (its space
    # exhausted) is followed by the next.
    while rep.inputs < count:
        before = rep.inputs
        test = settings(max_examples=min(count - rep.inputs, CHUNK), database=None, deadline=None,
                        derandomize=False, phases=[Phase.generate], verbosity=Verbosity.quiet,
                        suppress_health_check=list(HealthCheck))(given(strat)(one))
        with _quiet():
            hypothesis.seed(seed + 1_000_003 * attempt)(test)()
        attempt += 1
        if rep.inputs == before:
            break
    rep.wall_s = time.perf_counter() - start
    return rep
