"""The SITL harness's millimetre truth (companion.lab.sitl_truth), checked on an exact
trajectory put through the same conversions the two SITLs apply to their simulator's
state (their sources are cited in the module): PX4 SIH's truncated 1e-7 deg, mm and
cm/s; ArduPilot's 1e-7 deg offsets from an origin moved each second, cm altitude and
float velocities."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.lab.sitl_truth import (ARDUPILOT_QUANT, PX4_QUANT, Projection, Report,
                                      TruthFilter, dequantize, smooth)

REF = (473977420, 85455940, 488.0)  # SIH's and ArduPilot's default home: Zurich


def trajectory(t: np.ndarray):
    """NED position and velocity: a 0.5 m smoothstep climb over 4 s, then a 1 m circle at
    1.4 m/s (the limit cycle's speed) about [0.9, 1.5]."""
    s = np.clip(t / 4.0, 0.0, 1.0)
    h, hd = 0.5 * (3 * s ** 2 - 2 * s ** 3), 0.5 * (6 * s - 6 * s ** 2) / 4.0 * (t < 4.0)
    a = 1.4 * np.maximum(t - 4.0, 0.0)
    p = np.stack([0.9 + np.cos(a) - 1.0, 1.5 + np.sin(a) - 1.5, -h], 1)
    on = (t >= 4.0).astype(float)
    v = np.stack([-1.4 * np.sin(a) * on, 1.4 * np.cos(a) * on, -hd], 1)
    return p, v


def reports(kind: str, hz: float, seconds: float = 16.0):
    t = np.arange(0.0, seconds, 1.0 / hz)
    p, v = trajectory(t)
    proj = Projection(kind, *REF)
    out = []
    for k in range(len(t)):
        lat, lon, alt = proj.geodetic(*p[k])
        if kind == "px4":  # HIL_STATE_QUATERNION: C casts, toward zero
            out.append(Report(int(lat), int(lon), int(alt * 1e3) * 1e-3,
                              tuple(np.trunc(v[k] * 100.0) / 100.0), (1, 0, 0, 0), (0, 0, 0)))
        else:  # SIM_STATE: a truncated offset from the origin of the last whole second
            o_lat, o_lon, _ = proj.geodetic(*trajectory(np.array([math.floor(t[k])]))[0][0])
            lat_i = int(o_lat) + int(lat - int(o_lat))
            lon_i = int(o_lon) + int(lon - int(o_lon))
            out.append(Report(lat_i, lon_i, int(alt * 100.0) * 0.01, tuple(v[k]),
                              (1, 0, 0, 0), (0, 0, 0)))
    return t, p, out


def errors(kind: str, hz: float, estimate: str, quant=None):
    """Per-sample position error (m) after 7 s, the reference's constant offset removed."""
    quant = quant or (PX4_QUANT if kind == "px4" else ARDUPILOT_QUANT)
    t, p, reps = reports(kind, hz)
    proj = Projection(kind, reps[0].lat_e7, reps[0].lon_e7, reps[0].alt)
    P, V = (np.array(a) for a in zip(*(dequantize(r.lat_e7, r.lon_e7, r.alt, r.v, proj, quant) for r in reps)))
    sp, sv = quant.position_sigma(proj), quant.velocity_sigma()
    if estimate == "raw":
        X = P
    elif estimate == "forward":
        f, rows = TruthFilter(sp, sv), []
        for k in range(len(t)):
            f.update(t[k], P[k], V[k])
            rows.append(f.x[:, 0].copy())
        X = np.array(rows)
    else:
        X = smooth(t, P, V, sp, sv)[0]
    e = X - p
    w = t > 7.0  # the circle from 3 s in: the filters settled on it
    e = e[w] - (e[w]).mean(0)  # the reference report's own quantization: a constant
    return np.linalg.norm(e, axis=1)


# Bounds: the 1 cm goals are taken on this truth, so it must be a few tenths of a mm in
# RMS (measured 0.3-0.5 mm RMS, 0.7-1.1 mm max smoothed; 1.2-3.2 mm max forward) where
# one report's step is 7.5-11 mm.
@pytest.mark.parametrize("kind,hz", [("px4", 100.0), ("px4", 50.0), ("ardupilot", 100.0)])
def test_smoothed_truth_is_a_millimetre_truth(kind, hz):
    r = errors(kind, hz, "smooth")
    assert math.sqrt(np.mean(r * r)) < 0.8e-3
    assert r.max() < 2.0e-3


@pytest.mark.parametrize("kind,hz", [("px4", 100.0), ("ardupilot", 100.0)])
def test_forward_truth_serves_mocap_within_a_few_millimetres(kind, hz):
    r = errors(kind, hz, "forward")
    assert math.sqrt(np.mean(r * r)) < 1.5e-3
    assert r.max() < 5.0e-3


def test_the_bound_fails_on_the_reports_alone():
    # The check can fail: the reports themselves are centimetre-quantized.
    r = errors("px4", 100.0, "raw")
    assert math.sqrt(np.mean(r * r)) > 2.0e-3


def test_the_bound_fails_without_the_truncations_put_back():
    # PX4's cm/s velocities truncated toward zero shrink the circle: left in, the fused
    # truth is off by more than the smoothed bound.
    wrong = PX4_QUANT.__class__("px4-as-rounded", 1e-3, 0.0, False)
    r = errors("px4", 100.0, "smooth", quant=wrong)
    assert r.max() > 2.0e-3


def test_projections_invert_each_other():
    for kind in ("px4", "ardupilot"):
        proj = Projection(kind, *REF)
        for ned in ((3.0, -2.0, -1.0), (-40.0, 25.0, 0.5)):
            back = proj.ned(*proj.geodetic(*ned))
            assert np.allclose(back, ned, atol=1e-9)
