"""Landing through the real processes and sockets, both autopilot profiles: the plant's
land detectors are the autopilots' (sitl_plant/land_detector.py), so the vehicle is
disarmed only if the service brings the thrust demand to its floor. Figures from the
plant's truth; the estimate's own figures from the flight log."""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from companion.adapters.flightlog import read_flight
from companion.lab.demo import _clock_offset, read_truth
from companion.lab.loopback import solo
from companion.service import EXIT_HANDED_OVER
from realtime import STALL_S, wait_for_mode

# Touchdown to disarmed: the service's touchdown hold (0.3 s) and spool-down (0.5 s),
# then the autopilot's land detector (ArduCopter 1 s, PX4 LNDMC_TRIG_TIME 1 s) and the
# disarm command; the brief's bound is 5 s.
DISARM_WITHIN_S = 5.0
GROUND = 0.005  # m above the floor that counts as on it (truth)


def _sigterm_in_hover(v, timeout: float = 60.0) -> int:
    """Wait for the hover after take-off, SIGTERM the service, return its exit code."""
    wait_for_mode(v.flights, "hover", timeout, alive=lambda: v.companion.poll() is None)
    time.sleep(0.5)
    v.companion.send_signal(signal.SIGTERM)
    return v.companion.wait(60.0)


def _touchdown_and_disarm(truth, t_from: float) -> tuple[float, float]:
    """(touchdown, disarmed) in plant time: the first truth sample on the floor after
    t_from, and the first disarmed one after that (inf if never)."""
    i = np.argmax((truth.t >= t_from) & (truth.position[:, 2] > -GROUND))
    j = np.flatnonzero((truth.t >= truth.t[i]) & ~truth.armed)
    return float(truth.t[i]), float(truth.t[j[0]]) if len(j) else float("inf")


@pytest.mark.timeout(150)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_sigterm_lands_touches_down_and_disarms(tmp_path, autopilot):
    # set_params: the service sets what it needs (ArduPilot's GUID_OPTIONS 8, ...).
    with solo(tmp_path, {"link": {"set_params": True}}, ("--autopilot", autopilot)) as v:
        code = _sigterm_in_hover(v)
        time.sleep(0.5)
    assert code == 0, (v.folder / "companion.log").read_text()[-2000:]
    rec, truth = read_flight(next(v.flights.glob("uav1-*"))), read_truth(v.truth)
    off = _clock_offset(truth, rec, 0.0)  # service time - plant time
    stop = [e for e in rec.events if e.kind == "stop"][0]
    touch, disarmed = _touchdown_and_disarm(truth, stop.t - off + 0.5)
    td = [e for e in rec.events if e.kind == "touchdown"]
    assert td, [e.text for e in rec.events][-10:]
    # Where it stood before the take-off: the first fresh estimate (the service's ground).
    ground = rec.est_position[np.flatnonzero(rec.est_health == "fresh")[0], 2]
    # On the ground: the ticks after the one that declared the touchdown (that tick's row
    # holds the estimate it was declared from, before the contact holds the velocity).
    after_td = rec.t > td[0].t
    flying = (rec.mode == "follow") | (rec.mode == "hover")
    hover = rec.extra["hover_thrust"]
    landing = rec.t >= stop.t
    print(f"{autopilot}: touchdown (truth) {touch + off - stop.t:.2f} s after SIGTERM, seen by "
          f"the service {td[0].t - (touch + off):.2f} s later; disarmed {disarmed - touch:.2f} s "
          f"after touchdown; estimate |vz| on the ground max "
          f"{np.abs(rec.est_velocity[after_td, 2]).max() * 1e3:.1f} mm/s; hover estimate "
          f"{hover[flying][-1]:.3f} in flight, {hover[-1]:.3f} at the end; lowest landing "
          f"reference {np.nanmax(rec.ref_position[landing, 2]) - ground:+.4f} m from the ground")
    assert disarmed - touch < DISARM_WITHIN_S
    assert not truth.armed[-1] and truth.landed[-1]
    assert np.abs(rec.est_velocity[after_td, 2]).max() < 0.01  # m/s
    assert abs(hover[-1] - hover[flying][-1]) < 0.02
    assert np.nanmax(rec.ref_position[landing, 2]) <= ground + 1e-9  # never below the ground


@pytest.mark.timeout(150)
def test_a_land_detector_that_never_fires_is_force_disarmed_once_still(tmp_path):
    """The autopilot never reports the landing: after the spool-down the service forces
    the disarm, but only once the mocap has shown the vehicle still for
    flight.force_disarm_after (5 s)."""
    with solo(tmp_path, plant_args=("--no-land-detector",)) as v:
        code = _sigterm_in_hover(v)
    assert code == 0, (v.folder / "companion.log").read_text()[-2000:]
    rec, truth = read_flight(next(v.flights.glob("uav1-*"))), read_truth(v.truth)
    td = [e.t for e in rec.events if e.kind == "touchdown"]
    forced = [e.t for e in rec.events if e.kind == "command" and e.text.startswith("force_disarm")]
    assert td and forced, [e.text for e in rec.events][-10:]
    # 0.5 s spool-down + 5 s still, then the first tick: within STALL_S of it.
    assert 5.5 <= forced[0] - td[0] < 5.5 + 1.0 + STALL_S  # REISSUE 1 s after the first try
    assert not truth.armed[-1]
    print(f"no land detector: forced disarm {forced[0] - td[0]:.2f} s after touchdown")


@pytest.mark.timeout(150)
def test_a_landing_that_does_not_end_is_handed_to_the_autopilots_land(tmp_path):
    """Neither the land detector nor the forced disarm (later than the stop's bound): the
    service hands the vehicle to the autopilot's LAND, says so, and exits 3."""
    cfg = {"flight": {"land_timeout": 6.0, "force_disarm_after": 60.0}}
    with solo(tmp_path, cfg, plant_args=("--no-land-detector",)) as v:
        code = _sigterm_in_hover(v)
        time.sleep(0.5)
        plant_log = (v.folder / "plant.log").read_text()
    assert code == EXIT_HANDED_OVER, (v.folder / "companion.log").read_text()[-2000:]
    rec = read_flight(next(v.flights.glob("uav1-*")))
    stops = [e.text for e in rec.events if e.kind == "stop"]
    assert any("handing the vehicle to the autopilot's LAND" in s for s in stops), stops
    assert any("exiting with the vehicle armed in the autopilot's" in s for s in stops), stops
    assert "AUTO.LAND" in plant_log
    print(f"handed over, exit {code}: {stops[-2]!r}")
