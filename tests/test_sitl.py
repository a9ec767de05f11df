"""The service on the real autopilots' SITLs (companion.lab.sitl): PX4 SIH and ArduCopter.

They run where the binaries are configured: FLATFIELD_PX4_SITL (PX4's
build/px4_sitl_default/bin/px4) and FLATFIELD_ARDUPILOT_SITL (ArduPilot's
build/sitl/bin/arducopter); elsewhere each is skipped with that reason. One SITL at a
time (PX4 SITL is instance 0 on fixed ports), so they share a lane. Figures on the
simulator's smoothed truth (companion.lab.sitl_truth), over FOLLOW + 3 s to the end of
the 60 s field.
"""
from __future__ import annotations

import pytest

from companion.lab.processes import Children
from companion.lab.sitl import ENV_BINARY, SitlOptions, fly, sitl_binary

pytestmark = pytest.mark.sitl

FIELD_S = 60.0


def _binary(autopilot: str):
    path = sitl_binary(autopilot)
    if path is None:
        pytest.skip(f"no {autopilot} SITL configured: set {ENV_BINARY[autopilot]} to its binary")
    return path


def _fly(tmp_path_factory, autopilot: str, form: str = "attitude", **kw) -> dict:
    opts = SitlOptions(autopilot, _binary(autopilot), tmp_path_factory.mktemp(f"{autopilot}-{form}"),
                       FIELD_S, form, **kw)
    with Children() as children:
        return fly(opts, children, log=lambda text: None)


@pytest.fixture(scope="module", params=[("px4", "attitude"), ("px4", "rates"),
                                        ("ardupilot", "attitude")], ids=lambda p: "-".join(p))
def flight(request, tmp_path_factory):
    return _fly(tmp_path_factory, *request.param)


def test_takes_off_follows_lands_and_disarms(flight):
    assert flight["error"] is None
    assert flight["companion_exit"] == 0
    assert flight["disarmed"]
    assert flight["failsafes"] == []


def test_limit_cycle_within_the_goals(flight):
    # The real-autopilot goals: 1 cm RMS radial and altitude, 3 cm radial max.
    assert flight["radial_rms_m"] <= 0.01, flight
    assert flight["altitude_rms_m"] <= 0.01, flight
    assert flight["radial_max_m"] <= 0.03, flight


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_mocap_outage_is_held_through_and_the_flight_ends_landed(autopilot, tmp_path_factory):
    # 0.3 s without a frame, 20 s into the field: coasting (0.15 s) holds on the
    # estimate where the vehicle is (on the circle), the frames come back before it is
    # lost (0.5 s: the autopilot's LAND), and SIGTERM lands it from the hold.
    s = _fly(tmp_path_factory, autopilot, mocap_outage=(20.0, 0.3))
    assert s["error"] is None and s["companion_exit"] == 0 and s["disarmed"]
    assert any("coasting" in f for f in s["failsafes"]), s["failsafes"]
    assert not any("lost" in f for f in s["failsafes"]), s["failsafes"]
    assert s["radial_max_m"] <= 0.15, s
