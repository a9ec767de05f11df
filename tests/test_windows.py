"""Tracking figures over the fixed window (companion.lab.windows), on synthetic flights:
a check on them fails for a flight that tracks badly, passes for one that tracks well,
and a flight with no window has nan figures, never an exception."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.lab.windows import MIN_SAMPLES, ON_CYCLE_M, SETTLE_S, tracking_figures

T_FOLLOW, T_END, HZ = 5.0, 25.0, 100.0  # s, s, Hz: FOLLOW starts at 5 s, the field ends at 25 s
T = np.arange(0.0, 30.0, 1.0 / HZ)  # truth samples, before FOLLOW and after the field too
RNG = np.random.default_rng(3)


def noise(sigma: float) -> np.ndarray:
    return RNG.normal(0.0, sigma, T.size)


def test_settle_is_the_documented_constant():
    assert SETTLE_S == 3.0 and ON_CYCLE_M == 0.02


def test_oscillating_flight_that_settles_late_fails_the_check():
    """6 cm radial oscillation over FOLLOW, settled only in the field's last 2.5 s: its
    RMS over the window is ~4 cm, so a < 2 cm check fails; the RMS after the last sample
    outside 2 cm (converged_s) stays under 2 cm by construction and would have passed."""
    settled = T >= T_END - 2.5
    rad = np.where(settled, 0.002, 0.06) * np.sin(2 * np.pi * 0.7 * T)
    alt = 0.002 * np.sin(2 * np.pi * 0.3 * T)
    f = tracking_figures(T, rad, alt, T_FOLLOW, T_END)
    print(f)
    assert 0.035 < f["radial_rms_m"] < 0.045
    assert not f["radial_rms_m"] < 0.02
    assert f["radial_max_m"] == pytest.approx(0.06, abs=1e-3)
    assert f["altitude_rms_m"] < 0.002 and f["altitude_max_m"] < 0.0021
    # It does converge, late: the first in-band sample after the last 6 cm swing.
    assert T_END - 2.5 - 1.0 < T_FOLLOW + f["converged_s"] <= T_END - 2.5 + 1e-9
    tail = (T >= T_FOLLOW + f["converged_s"]) & (T <= T_END)
    assert np.sqrt(np.mean(rad[tail] ** 2)) < 0.02  # the blind figure


def test_good_flight_passes_and_its_entry_transient_is_outside_the_window():
    """1.5 mm noise and a 10 cm entry transient decaying in the first second of FOLLOW."""
    dt = T - T_FOLLOW
    transient = np.where(dt >= 0, 0.10 * np.exp(-np.clip(dt, 0, None) / 0.2), 0.3)
    rad = transient + noise(0.0015)
    alt = 0.5 * transient + noise(0.0015)
    f = tracking_figures(T, rad, alt, T_FOLLOW, T_END)
    assert f["radial_rms_m"] < 0.01 and f["radial_max_m"] < 0.02
    assert f["altitude_rms_m"] < 0.01 and f["altitude_max_m"] < 0.02
    assert 0.0 < f["converged_s"] < SETTLE_S


def test_window_is_fixed_by_follow_and_field_end():
    """An error just after FOLLOW + SETTLE_S counts; one just before it, or after the
    field's end, does not."""
    rad = noise(0.001)
    alt = noise(0.001)
    before, inside, after = (np.abs(T - t) < 0.05 for t in
                             (T_FOLLOW + SETTLE_S - 0.1, T_FOLLOW + SETTLE_S + 0.1, T_END + 0.1))
    base = tracking_figures(T, rad, alt, T_FOLLOW, T_END)
    assert base["radial_max_m"] < 0.005
    for mask, counted in ((before, False), (inside, True), (after, False)):
        f = tracking_figures(T, np.where(mask, 0.5, rad), alt, T_FOLLOW, T_END)
        assert (f["radial_max_m"] == 0.5) is counted


def test_flight_that_never_converges():
    rad = 0.05 + noise(0.002)  # a standing 5 cm offset
    alt = noise(0.002)
    f = tracking_figures(T, rad, alt, T_FOLLOW, T_END)
    assert math.isnan(f["converged_s"])
    assert f["radial_rms_m"] == pytest.approx(0.05, abs=2e-3)
    assert not f["radial_rms_m"] < 0.02


def test_converged_only_in_the_last_few_samples_is_not_converged():
    rad = np.where(T < T_END - (MIN_SAMPLES - 2) / HZ, 0.05, 0.0)
    f = tracking_figures(T, rad, np.zeros_like(T), T_FOLLOW, T_END)
    assert math.isnan(f["converged_s"])


@pytest.mark.parametrize("t, t_follow, t_end", [
    (T, T_FOLLOW, T_FOLLOW + SETTLE_S - 0.5),  # the field ended before the window opened
    (T, T_FOLLOW, T_FOLLOW + SETTLE_S + (MIN_SAMPLES - 2) / HZ),  # too few samples in it
    (T, math.nan, T_END),  # never in FOLLOW
    (T, T_FOLLOW, math.nan),
    (np.array([]), T_FOLLOW, T_END),  # no truth at all
])
def test_no_window_gives_nan_figures(t, t_follow, t_end):
    rad = np.full(len(t), 0.001)
    f = tracking_figures(t, rad, rad, t_follow, t_end)
    for k in ("radial_rms_m", "radial_max_m", "altitude_rms_m", "altitude_max_m"):
        assert math.isnan(f[k]), k
        assert not f[k] < 0.02  # a check on a missing figure fails
    assert set(f) == {"radial_rms_m", "radial_max_m", "altitude_rms_m", "altitude_max_m",
                      "converged_s"}


def test_nan_errors_are_never_in_band():
    rad = noise(0.001)
    rad[(T > T_END - 1.0) & (T < T_END - 0.9)] = np.nan  # truth lost late in the field
    f = tracking_figures(T, rad, noise(0.001), T_FOLLOW, T_END)
    assert math.isnan(f["radial_rms_m"])  # a lost sample is not a good one
    assert T_FOLLOW + f["converged_s"] >= T_END - 0.9
