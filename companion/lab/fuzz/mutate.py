"""The generic machinery every target shares: :class:`Defect` (a broken contract), the
extreme values (floats, numbers, packed binary fields, hostile text fragments with the
:data:`SENTINEL` and :data:`PWNED` traces they would leave), the byte and text mutations
(:func:`mutated`) and the structural ones of JSON-like values (:func:`json_mutated`), the
check that a rejection says something (:func:`_message`), and the scratch directory for
the files targets read."""
from __future__ import annotations

import atexit
import functools
import math
import re
import shutil
import struct
import tempfile
from pathlib import Path

from hypothesis import strategies as st

SENTINEL = "/tmp/ff_fuzz_sentinel"  # an expression that ran code would create this
PWNED = "FF_FUZZ_PWNED"  # ... or set this attribute of builtins

NAN, INF = math.nan, math.inf


class Defect(AssertionError):
    """A target broke its contract (see the package docstring)."""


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



@functools.cache
def _scratch() -> Path:
    """A directory for the files targets read (removed at exit)."""
    path = Path(tempfile.mkdtemp(prefix="ff_fuzz_"))
    atexit.register(shutil.rmtree, path, True)
    return path

