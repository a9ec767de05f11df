"""End to end over real loopback sockets, in real time: the plant and the companion as
separate processes (MAVLink UDP, NatNet UDP, zenoh TCP), driven by `flatfield demo`.

Bounds, from the lockstep figures (tests/test_companion_lockstep.py: PX4 1.5 mm radial,
1.5 mm altitude; ArduPilot 10 mm radial): real time adds scheduling jitter of a loaded
2-core machine (ticks up to ~60 ms late measured) and a short window (FOLLOW + 3 s to
the spiral's push: about 7 s of this 16 s demo), so the radial RMS bound is 2 cm and the
altitude RMS bound 1.5 cm -- still 20x below the PD-only error (~39 cm) -- and the
largest errors in the window 5 cm and 4 cm."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.lab.demo import DemoOptions, read_truth, run_demo
from companion.adapters.flightlog import read_flight
from companion.flight.adaptation import LIMITS
from companion.flight.response import LEAD_BOUNDS
from fields.paper import CENTRE
from realtime import RATE_FLOOR

pytestmark = pytest.mark.timeout(240)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_demo_flight_over_loopback(tmp_path, autopilot):
    s = run_demo(DemoOptions(out=tmp_path, autopilot=autopilot, duration=16.0, headless=True))
    assert s["error"] is None, s["error"]
    assert s["exit_codes"] == {"companion": 0, "plant": 0}
    written = json.loads((tmp_path / "summary.json").read_text())
    for k in ("radial_rms_m", "radial_max_m", "altitude_rms_m", "altitude_max_m",
              "converged_s", "max_tilt_deg", "setpoint_rate_hz", "failsafes", "field_updates",
              "autopilot", "duration_s"):
        assert written[k] == s[k], k
    assert s["autopilot"] == autopilot and s["duration_s"] < 120
    print(f"{autopilot}: radial RMS {s['radial_rms_m'] * 1e3:.1f} mm, max "
          f"{s['radial_max_m'] * 1e3:.1f} mm, altitude RMS {s['altitude_rms_m'] * 1e3:.1f} mm, "
          f"max {s['altitude_max_m'] * 1e3:.1f} mm, converged {s['converged_s']:.1f} s, "
          f"setpoints {s['setpoint_rate_hz']:.1f} Hz, max tilt {s['max_tilt_deg']:.1f} deg")
    assert s["radial_rms_m"] < 0.02 and s["altitude_rms_m"] < 0.015
    assert s["radial_max_m"] < 0.05 and s["altitude_max_m"] < 0.04
    assert s["converged_s"] < 8.0
    assert s["failsafes"] == []  # in particular no offboard / guided loss
    # control.rate_hz = 200 held (RATE_FLOOR); each 120 Hz mocap pose also starts a tick,
    # and nothing more does (a late tick moves the schedule instead of bursting; 1 % for
    # the span's end points).
    assert RATE_FLOOR * 200.0 <= s["setpoint_rate_hz"] <= 1.01 * (200.0 + 120.0)
    assert s["field_updates"] == {"accepted": 1, "rejected": 1}
    # The spiral was flown: by the landing command the vehicle is well inside the circle.
    truth = read_truth(tmp_path / "truth.csv")
    t_land = next(t for t, text in s["events"] if text == "land commanded")
    i = np.searchsorted(truth.t, t_land)
    r = np.hypot(truth.position[i, 0] - CENTRE[0], truth.position[i, 1] - CENTRE[1])
    assert r < 0.6
    assert truth.landed[-1] and not truth.armed[-1]
    # The flight log says the same, and its tlog is MAVLink pymavlink reads.
    flight = next((tmp_path / "flights").glob("uav1-*"))
    rec = read_flight(flight)
    assert {"follow", "land", "disarmed"} <= set(rec.mode)
    assert set(rec.field_version) == {1, 2}
    assert any(e.kind == "field_rejected" for e in rec.events)
    # The control loop's scheduler is on record, as the host allowed it (pacing.realtime).
    (sched,) = [e for e in rec.events if e.kind == "scheduler"]
    assert sched.fields["realtime"] in (True, False)
    assert (sched.text == "control loop: SCHED_FIFO priority 40") is sched.fields["realtime"]
    # What it identified of the autopilot: both tilt axes of the attitude response
    # settled, each tick's lead within its bounds, and what limits tracking reported.
    settled = {e.fields["axis"] for e in rec.events if e.kind == "response"}
    assert {"forward", "lateral"} <= settled, settled
    for key in ("lead_forward", "lead_lateral"):
        lead = np.asarray(rec.extra[key])
        assert np.all((LEAD_BOUNDS[0][0] <= lead) & (lead <= LEAD_BOUNDS[0][1])), key
    track = [e for e in rec.events if e.kind == "tracking"]
    assert track and all(e.fields["limit"] in LIMITS
                         and math.isfinite(e.fields["lag_s"]["forward"]) for e in track)
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(rec.tlog_path))
    types = set()
    while (m := mlog.recv_match()) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "SET_ATTITUDE_TARGET", "ATTITUDE"} <= types
    for name in ("trajectory_3d.png", "errors.png"):
        assert (tmp_path / name).stat().st_size > 20_000
