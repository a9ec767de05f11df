"""Tracking figures over a window fixed before the flight.

Every tracking figure of a flight (the demo's summary, the reproduce table, the soaks)
is taken over the same window: from ``SETTLE_S`` after field following (FOLLOW) starts
to the end of that field. The window depends only on the flight's events, never on its
errors, so a flight that oscillates shows it in its figures: an RMS taken only after
the last sample outside a band can never exceed that band, and a check against it can
only fail on a missing figure.

The time to converge is reported beside the figures, not used to choose their window.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["SETTLE_S", "ON_CYCLE_M", "MIN_SAMPLES", "tracking_figures", "figures_over",
           "converged_after", "follow_time"]

# s after FOLLOW starts: the entry's transient (the hand-over from the entry spline to
# the field, and the feedback settling on it) is left out of the figures. Fixed before
# any flight, the same for every flight and every controller compared.
SETTLE_S = 3.0

ON_CYCLE_M = 0.02  # m: radial and altitude error both within this: converged

# Fewer samples than this in a window: its figures are nan (a check on them fails)
# rather than figures from a handful of points.
MIN_SAMPLES = 20


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))


def figures_over(t, radial, altitude, t0: float, t1: float) -> dict:
    """RMS and largest absolute radial and altitude error (m) of the samples with
    ``t0 <= t <= t1``; nan figures if the window holds fewer than MIN_SAMPLES samples
    (or is empty, or its bounds are nan)."""
    t, radial, altitude = (np.asarray(a, dtype=float).ravel() for a in (t, radial, altitude))
    w = (t >= t0) & (t <= t1)  # False everywhere for a nan bound
    out = {"radial_rms_m": math.nan, "radial_max_m": math.nan,
           "altitude_rms_m": math.nan, "altitude_max_m": math.nan}
    if np.count_nonzero(w) < MIN_SAMPLES:
        return out
    rad, alt = radial[w], altitude[w]
    out.update(radial_rms_m=_rms(rad), radial_max_m=float(np.abs(rad).max()),
               altitude_rms_m=_rms(alt), altitude_max_m=float(np.abs(alt).max()))
    return out


def converged_after(t, radial, altitude, t_follow: float, t_end: float) -> float:
    """First time (s after ``t_follow``) after which both errors stay within ON_CYCLE_M
    up to ``t_end``; nan if they never do (or do for fewer than MIN_SAMPLES samples)."""
    t, radial, altitude = (np.asarray(a, dtype=float).ravel() for a in (t, radial, altitude))
    w = (t >= t_follow) & (t <= t_end)
    tw = t[w]
    ok = (np.abs(radial[w]) < ON_CYCLE_M) & (np.abs(altitude[w]) < ON_CYCLE_M)  # nan: not ok
    bad = np.nonzero(~ok)[0]
    i0 = int(bad[-1]) + 1 if len(bad) else 0
    if len(tw) - i0 < MIN_SAMPLES:
        return math.nan
    return float(tw[i0] - t_follow)


def tracking_figures(t, radial, altitude, t_follow: float, t_end: float) -> dict:
    """A flight's tracking figures: ``radial_rms_m``, ``radial_max_m``,
    ``altitude_rms_m``, ``altitude_max_m`` over [t_follow + SETTLE_S, t_end], and
    ``converged_s`` (converged_after).

    t: sample times (s); radial, altitude: the errors (m) at those times, measured on
    the plant's truth; t_follow: start of FOLLOW; t_end: end of the field (s, same
    clock). Never raises on a short or empty flight: its figures are nan."""
    out = figures_over(t, radial, altitude, t_follow + SETTLE_S, t_end)
    out["converged_s"] = converged_after(t, radial, altitude, t_follow, t_end)
    return out


def follow_time(flights) -> float | None:
    """When FOLLOW first began (s, the service's clock) in the flights logged under the
    folder ``flights`` (companion.adapters.flightlog); None before it has."""
    from companion.adapters.flightlog import read_events

    t = [e.t for path in sorted(flights.glob("*/events.jsonl")) for e in read_events(path)
         if e.kind == "transition" and e.fields.get("new") == "follow"]
    return t[0] if t else None
