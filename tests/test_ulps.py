"""The rounding bound of the equivalence tests (tests/ulps.py): it takes results a few
ulps apart, and fails, naming the element, on a real discrepancy."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from ulps import EPS, assert_ulps, ulps_apart


@pytest.fixture(autouse=True)
def _no_nudge(monkeypatch):
    monkeypatch.delenv("FLATFIELD_ULP_NUDGE", raising=False)  # these tests set it themselves


@dataclass(frozen=True)
class Pair:
    q: tuple
    rates: np.ndarray
    ok: bool


def steps(x: float, k: int) -> float:
    for _ in range(k):
        x = np.nextafter(x, math.inf)
    return float(x)


def test_results_a_few_ulps_apart_pass():
    rng = np.random.default_rng(1)
    x = rng.normal(size=50) * 10.0 ** rng.uniform(-8, 8, 50)
    moved = np.array([steps(v, 3) for v in x])
    assert_ulps(moved, x, 3)
    assert_ulps(x, moved, 3)
    # Nested, a dataclass, NaN against NaN, equal infinities, bools compared as they are.
    a = Pair((1.0, (math.nan, math.inf)), x, True)
    assert_ulps(Pair((steps(1.0, 2), (math.nan, math.inf)), moved, True), a, 3)


def test_a_scale_counts_ulps_of_the_terms_not_of_a_small_result():
    # 1e-17 from a cancellation of terms of 1: 0.05 ulp of the terms, 1e16 of itself.
    assert ulps_apart(1e-17, 0.0, scale=1.0) == pytest.approx(1e-17 / EPS)
    assert_ulps(1e-17, 0.0, 1, scale=1.0)
    with pytest.raises(AssertionError):
        assert_ulps(1e-17, 0.0, 1)
    assert_ulps(Pair((1.0,), np.array([1e-17]), True), Pair((1.0,), np.array([0.0]), True),
                1, scale={"rates": 1.0})


@pytest.mark.parametrize("change", [
    lambda x: x * (1 + 1e-9),  # a relative discrepancy of 1e-9 everywhere
    lambda x: np.where(np.arange(len(x)) == 7, steps(x[7], 20), x),  # one element, 20 ulps
    lambda x: np.where(np.arange(len(x)) == 3, math.nan, x),  # a NaN for a number
    lambda x: -x,  # a sign
])
def test_a_real_discrepancy_fails_and_names_the_element(change):
    x = np.random.default_rng(2).normal(size=10) + 3.0
    with pytest.raises(AssertionError, match=r"\[\d\]: .* vs .* ulps apart .* bound 8"):
        assert_ulps(change(x), x, 8)


def test_the_failure_says_which_element_both_values_and_the_ulps():
    want = Pair((0.5, 0.25), np.array([1.0, 2.0]), True)
    got = Pair((0.5, 0.25), np.array([1.0, steps(2.0, 40)]), True)
    with pytest.raises(AssertionError) as e:
        assert_ulps(got, want, 4)
    assert str(e.value).startswith(f".rates[1]: {steps(2.0, 40)!r} vs 2.0 are 40 ulps apart")
    with pytest.raises(AssertionError, match=r"\.ok: False vs True"):
        assert_ulps(Pair((0.5, 0.25), want.rates, False), want, 4)
    with pytest.raises(AssertionError, match="shapes"):
        assert_ulps(np.zeros(3), np.zeros(4), 4)


def test_the_nudge_moves_the_first_argument_away_from_the_second(monkeypatch):
    x = np.array([1.0, -2.5, 3e-300, 0.0, math.nan])
    monkeypatch.setenv("FLATFIELD_ULP_NUDGE", "3")
    assert_ulps(x, x, 3)  # 3 ulps: 3 units of eps |x| at a power of 2, fewer elsewhere
    with pytest.raises(AssertionError, match=r"\[0\]: 1.0000000000000007 vs 1.0 are 3 ulps"):
        assert_ulps(x, x, 2)
    # Away from the second argument: a side an ulp off moves to 4 ulps off, not 2.
    b = steps(-2.5, 1)
    with pytest.raises(AssertionError, match=r"-2.5000000000000013 vs -2.4999999999999996"):
        assert_ulps(-2.5, b, 3)
    assert_ulps(-2.5, b, 3.3)  # 4 ulps of 2.5 are 3.2 units of eps * 2.5
