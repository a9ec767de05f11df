"""Bring-up through the real processes: the EKF origin a vision-only vehicle lacks, and
arming that waits on the autopilot's pre-arm state instead of asking once a second; the
same flight, stopped by SIGTERM in the hover, lands, touches down and disarms."""
from __future__ import annotations

import time

import pytest

from companion.adapters.flightlog import read_flight
from companion.config import Config
from companion.lab.loopback import solo
from realtime import wait_for_mode
from test_landing_flights import _check_landing, _sigterm_in_hover

PREARM_S = 6.0  # s of plant time the plant's pre-arm checks fail after boot


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def flown(request, tmp_path_factory):
    """One flight per autopilot profile: pre-arm checks failing for PREARM_S, take-off,
    and SIGTERM in the hover (the service lands). set_params: the service sets what it
    needs (ArduPilot's GUID_OPTIONS 8, ...). Returns (autopilot, Solo, exit code)."""
    autopilot = request.param
    folder = tmp_path_factory.mktemp(f"bringup_{autopilot}")
    with solo(folder, {"link": {"set_params": True}},
              ("--autopilot", autopilot, "--prearm-delay", str(PREARM_S))) as v:
        wait_for_mode(v.flights, "takeoff", 60.0, alive=lambda: v.companion.poll() is None)
        code = _sigterm_in_hover(v)
        time.sleep(0.5)
    return autopilot, v, code


@pytest.mark.timeout(150)
def test_origin_is_set_and_arming_waits_for_the_prearm_checks(flown):
    autopilot, v, _ = flown
    comp_log = (v.folder / "companion.log").read_text()
    plant_log = (v.folder / "plant.log").read_text()
    rec = read_flight(next(v.flights.glob("uav1-*")))
    # The origin: none from the autopilot, so the configured one, echoed back.
    origin = [e for e in rec.events if e.kind == "origin"]
    assert origin and origin[0].fields["origin"] is not None, [e.text for e in rec.events][:12]
    lat, lon, alt = Config().link.origin
    assert origin[0].fields["origin"] == pytest.approx([lat, lon, alt], abs=1e-6)
    assert ("EKF3 IMU0 origin set" if autopilot == "ardupilot" else "EKF origin set") in plant_log
    # Arming: the service saw the checks fail, asked nothing meanwhile, armed once they passed.
    prearm = [(e.t, e.fields["ok"]) for e in rec.events if e.kind == "prearm"]
    assert [ok for _, ok in prearm][:2] == [False, True], prearm
    arms = [e for e in rec.events if e.kind == "command" and e.text.startswith("arm")]
    asked_early = [e for e in arms if e.t < prearm[1][0]]
    assert not asked_early, [e.text for e in asked_early]
    assert arms and "accepted" == arms[0].text.split(": ", 1)[1], [e.text for e in arms]
    waiting = comp_log.count("pre-arm checks fail")
    assert waiting == 1, comp_log[-2000:]
    print(f"{autopilot}: origin {origin[0].text!r}; pre-arm failed for "
          f"{prearm[1][0] - prearm[0][0]:.1f} s, arm asked {len(arms)} time(s), accepted "
          f"{arms[0].t - prearm[1][0]:.2f} s after the checks passed")


@pytest.mark.timeout(150)
def test_sigterm_lands_touches_down_and_disarms(flown):
    """SIGTERM in the hover after take-off: the service's own landing, touchdown and
    disarm (tests/test_landing_flights.py checks the landing; the pre-arm delay this
    flight also has is over long before it)."""
    autopilot, v, code = flown
    assert code == 0, (v.folder / "companion.log").read_text()[-2000:]
    stop = [e for e in read_flight(next(v.flights.glob("uav1-*"))).events if e.kind == "stop"][0]
    _check_landing(f"{autopilot} SIGTERM", v.flights, v.truth, stop.t)
