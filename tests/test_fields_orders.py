"""A lower-order flow evaluator computes the leading derivatives as a higher-order one
does (its first passes are the same generated lines): the field following tick
evaluates the drift's second point at order 2 and relies on these values being the
order-4 ones, within rounding (tests/ulps.py)."""
from __future__ import annotations

import numpy as np
import pytest

from fields import from_spec
from fields.paper import limit_cycle, log_spiral, obstacle
from ulps import assert_ulps

SPECS = {
    "limit_cycle": limit_cycle(1.4),
    "log_spiral": log_spiral(),
    "obstacle": obstacle(),
    "repeller_3d": {"type": "repeller", "at": [0.6, 1.2, -0.5], "amplitude": 0.8, "sigma": 0.9},
    "speed_limit": {"type": "speed_limit", "max_speed": 0.9,
                    "field": {"type": "limit_cycle", "center": [0, 0], "speed": 2.5}},
    "all_functions": {"type": "expression", "vx": "sin(x)*cos(y) + tan(0.3*z) - 1.5e-1*x",
                      "vy": "exp(-x^2/2)*sqrt(1 + y**2) + log(2 + sin(x*y))",
                      "vz": "tanh(z)*atan2(y, x + 3) + pi/4 - e^(-y^2/3)"},
    "powers_and_domains": {"type": "expression", "vx": "2**x**2/64 + (1 + z^2)^0.5",
                           "vy": "log(x) - y/(3 + x^2)", "vz": "sqrt(y + 1) * x^3"},
    "rotated_sum": {"type": "rotate", "yaw": 0.7, "field": {"type": "sum", "terms": [
        {"type": "scale", "factor": 0.7, "field": {"type": "limit_cycle", "center": [0, 0]}},
        {"type": "expression", "vx": "0.2*sin(y)", "vy": "x*z/4", "vz": "tanh(x - y)/3"}]}},
}


def _size(d) -> float:
    """A derivative's size: its largest component (NaN left out)."""
    return max((abs(x) for x in d if x == x), default=0.0)


@pytest.mark.parametrize("name", list(SPECS))
@pytest.mark.parametrize("low", [1, 2, 3])
def test_low_order_evaluator_is_a_prefix_of_the_order_4_one(name, low):
    f = from_spec(SPECS[name])
    f4, fl = f.evaluator(4), f.evaluator(low)
    rng = np.random.default_rng(low * 100 + len(name))
    undefined = 0
    for p in rng.uniform([-2.5, -2.5, -2.0], [2.5, 2.5, 1.0], (400, 3)).tolist():
        a, b = f4(*p), fl(*p)
        assert len(b) == 3 * low
        for k in range(low):
            # Two generated functions, the same lines for these passes on Python floats
            # (CPython rounds every operation, fuses none) and the same libm calls on the
            # same arguments: nothing rounds apart; 1 ulp of the derivative's size is the
            # nudge's margin (ulps of the vector, for a component made by cancellation).
            d = a[3 * k: 3 * k + 3]
            assert_ulps(b[3 * k: 3 * k + 3], d, 1, scale=_size(d))
        undefined += a[0] != a[0]
    if name == "powers_and_domains":
        assert undefined > 0  # the NaN of a domain error is reproduced too (NaN for NaN)
    # The bound tells a real difference: the velocity at a point 1e-12 off in x.
    p = (0.3, -0.7, -0.4)
    with pytest.raises(AssertionError):
        assert_ulps(fl(p[0] + 1e-12, *p[1:])[:3], f4(*p)[:3], 1, scale=_size(f4(*p)[:3]))
