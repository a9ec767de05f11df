"""Two computations of the same quantity agreeing to within floating-point rounding.

Two paths to one result (float code and numpy, a C module and Python, a fast path and
the general one) round differently, and numpy picks its transcendental kernels by CPU
(its AVX-512 sin, cos, arctan2, exp... are not libm's to the last bit), so bit equality
between them is a property of the machine. :func:`assert_ulps` asks for what rounding
allows instead: ``|a - b| <= n_ulps * eps * max(|a|, |b|, scale)``, ``scale`` being the
magnitude of what fed the computation (for a result of cancellation, the terms').

``FLATFIELD_ULP_NUDGE=k`` moves every float of the first argument k ulps away from the
second before comparing: the equivalence tests pass with a small k and fail with a
large one, so their bounds hold a margin and are not loose."""
from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

EPS = float(np.finfo(float).eps)  # 2**-52: an ulp of a number in [1, 2)


def _nudged(a: float, b: float) -> float:
    """a moved FLATFIELD_ULP_NUDGE ulps away from b; a zero stays (its ulp is the
    smallest subnormal, not a rounding's) and so do NaN and the infinities."""
    k = int(os.environ.get("FLATFIELD_ULP_NUDGE", "0"))
    away = math.inf if a >= b else -math.inf
    for _ in range(k if a != 0.0 and math.isfinite(a) else 0):
        a = math.nextafter(a, away)
    return a


def _leaves(a, b, scale, path: str):
    """(path, a, b, scale) for every value of two like structures; scale a number for
    all or a dict of them by dataclass field (absent: 0)."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), f"{path}: {type(a).__name__} vs {type(b).__name__}"
        for f in dataclasses.fields(a):
            s = scale.get(f.name, 0.0) if isinstance(scale, dict) else scale
            yield from _leaves(getattr(a, f.name), getattr(b, f.name), s, f"{path}.{f.name}")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, f"{path}: shapes {a.shape} vs {b.shape}"
        for i in np.ndindex(a.shape):
            at = f"[{', '.join(map(str, i))}]" if i else ""
            yield path + at, a[i].item(), b[i].item(), scale
    elif isinstance(a, (tuple, list)):
        assert isinstance(b, (tuple, list)) and len(a) == len(b), f"{path}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            yield from _leaves(x, y, scale, f"{path}[{i}]")
    else:
        yield path, a, b, scale


def _floats(a, b) -> bool:
    """Two numbers to compare within rounding: reals, at least one of them a float."""
    real = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b))
    return real and (isinstance(a, float) or isinstance(b, float))


def ulps_apart(a: float, b: float, scale: float = 0.0) -> float:
    """|a - b| in units of eps * max(|a|, |b|, scale); NaN against NaN and equal
    infinities are 0 apart, anything else against a NaN or an infinity infinitely."""
    if a == b or (a != a and b != b):
        return 0.0
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.inf
    return abs(a - b) / (EPS * max(abs(a), abs(b), scale))


def assert_ulps(actual, desired, n_ulps: float, scale=0.0) -> None:
    """Every float of ``actual`` (a number, an array, nested tuples or lists, a
    dataclass) within ``n_ulps`` of ``desired``'s (:func:`ulps_apart`), other values
    (bools, enums, None) equal. ``scale``: a number, or a dict by dataclass field."""
    worst, over = None, 0
    for path, a, b, s in _leaves(actual, desired, scale, ""):
        if not _floats(a, b):
            assert a == b, f"{path or 'value'}: {a!r} vs {b!r}"
            continue
        a = _nudged(float(a), float(b))
        d = ulps_apart(a, b, s)
        if d > n_ulps:
            over += 1
            if worst is None or d > worst[0]:
                worst = (d, path, a, b, s)
    if worst is not None:
        d, path, a, b, s = worst
        raise AssertionError(
            f"{path or 'value'}: {a!r} vs {b!r} are {d:.4g} ulps apart (of "
            f"{max(abs(a), abs(b), s):.4g}), bound {n_ulps}; {over} element(s) over")
