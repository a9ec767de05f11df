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
from companion.config import ZenohConfig
from companion.ground.station import GroundStation
from companion.lab.demo import _clock_offset, read_truth
from companion.lab.loopback import fleet, solo
from companion.service import EXIT_HANDED_OVER
from fields.paper import limit_cycle
from realtime import STALL_S, wait_for_mode
from test_faults_zenoh import ARENA
from test_landing import GROUND_TOL, PAD, STAGE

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


def _touchdown_and_disarm(truth, t_from: float, floor: float = 0.0) -> tuple[float, float]:
    """(touchdown, disarmed) in plant time: the first truth sample on the floor (NED z
    ``floor``) after t_from, and the first disarmed one after that (inf if never)."""
    i = np.argmax((truth.t >= t_from) & (truth.position[:, 2] > floor - GROUND))
    j = np.flatnonzero((truth.t >= truth.t[i]) & ~truth.armed)
    return float(truth.t[i]), float(truth.t[j[0]]) if len(j) else float("inf")


def _check_landing(name: str, flights, truth_csv, t_asked: float, floor: float = 0.0,
                   touchdown_event: bool = True) -> None:
    """The landing asked at service time ``t_asked`` on the floor at NED z ``floor`` (m,
    truth): disarmed within DISARM_WITHIN_S of the touchdown, on the ground at the end,
    the estimate still on the ground, the hover estimate unchanged, the landing
    reference never below the floor. Prints the figures."""
    rec, truth = read_flight(next(flights.glob("uav1-*"))), read_truth(truth_csv)
    off = _clock_offset(truth, rec, 0.0)  # service time - plant time
    touch, disarmed = _touchdown_and_disarm(truth, t_asked - off + 0.5, floor)
    td = [e.t for e in rec.events if e.kind == "touchdown"]
    assert td or not touchdown_event, [e.text for e in rec.events][-10:]
    # On the ground: the ticks after the one that declared the touchdown (that tick's row
    # holds the estimate it was declared from, before the contact holds the velocity),
    # or, with no touchdown of the service's own, once the autopilot's disarm is seen.
    after = rec.t > td[0] if td else np.cumsum(rec.mode == "disarmed") > 1
    assert after.sum() > 50, after.sum()  # a ground phase was logged
    flying = (rec.mode == "follow") | (rec.mode == "hover")
    hover = rec.extra["hover_thrust"]
    landing = rec.t >= t_asked
    vz = np.abs(rec.est_velocity[after, 2])
    lowest = np.nanmax(rec.ref_position[landing, 2]) if np.isfinite(rec.ref_position[landing, 2]).any() else -np.inf
    print(f"{name}: touchdown (truth) {touch + off - t_asked:.2f} s after the landing was asked, "
          f"seen by the service {(td[0] - (touch + off)) if td else float('nan'):.2f} s later; "
          f"disarmed {disarmed - touch:.2f} s after touchdown; estimate |vz| on the ground max "
          f"{vz.max() * 1e3:.1f} mm/s; hover estimate {hover[flying][-1]:.3f} in flight, "
          f"{hover[-1]:.3f} at the end; lowest landing reference {lowest - floor:+.4f} m from "
          f"the floor")
    assert disarmed - touch < DISARM_WITHIN_S
    assert not truth.armed[-1] and truth.landed[-1]
    assert abs(truth.position[-1, 2] - floor) < GROUND
    assert vz.max() < 0.01  # m/s
    assert abs(hover[-1] - hover[flying][-1]) < 0.02
    assert lowest <= floor + GROUND_TOL  # never below the floor (GROUND_TOL: see there)


# SIGTERM in the hover, both profiles: tests/test_bringup.py
# (test_sigterm_lands_touches_down_and_disarms), on the flight that checks the bring-up,
# with _check_landing below.


def _land_commanded(tmp_path, autopilot: str, plant_args: tuple) -> tuple[float, int]:
    """One vehicle following the circle, landed by a ground station's command (over
    zenoh, through the router); 2 s on the ground after the disarm, then SIGTERM.
    Returns (the land transition's service time, the exit code)."""
    flights = tmp_path / "flights"
    with fleet(tmp_path, [limit_cycle()], region=ARENA, config={"link": {"set_params": True}},
               plant_args=("--autopilot", autopilot, *plant_args)) as f:
        uav = f.procs["uav1"]
        alive = lambda: uav.poll() is None  # noqa: E731
        wait_for_mode(flights, "follow", 60.0, alive=alive)
        time.sleep(1.0)
        gs = GroundStation(ZenohConfig(mode="client", connect=f.router))
        try:
            reply = gs.command("uav1", "land")
        finally:
            gs.close()
        assert reply.ok, reply.text
        t_land = wait_for_mode(flights, "land", 10.0, alive=alive)
        wait_for_mode(flights, "disarmed", 40.0, alive=alive)
        time.sleep(2.0)  # on the ground: the estimate must stay still
        uav.send_signal(signal.SIGTERM)
        code = uav.wait(30.0)
    assert code == 0, f.log("uav1")[-2000:]
    return t_land, code


@pytest.mark.timeout(150)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_land_command_on_a_floor_lower_than_the_take_off_pad(tmp_path, autopilot):
    """Take-off from a 0.3 m pad (the service is not told), the land command while
    following the circle (never over the pad): the descent goes on below the take-off
    height until the floor holds the vehicle, then touchdown, disarm, exit 0."""
    t_land, _ = _land_commanded(tmp_path, autopilot, ("--platform", *map(str, PAD)))
    _check_landing(f"{autopilot} land command, floor 0.3 m below the pad", tmp_path / "flights",
                   tmp_path / "truth.csv", t_land)


@pytest.mark.timeout(150)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mocap_lost_near_a_floor_higher_than_the_take_off_point(tmp_path, autopilot):
    """The land command over a 0.2 m stage (the service is not told); the mocap is lost
    for good 0.15 m above the stage: the estimate coasts, then is lost, the autopilot's
    own LAND takes the vehicle down and disarms it; on the ground the estimate is held
    still by the contact; exit 0."""
    t_land, _ = _land_commanded(tmp_path, autopilot, (
        "--platform", *map(str, STAGE), "--mocap-outage-below", str(STAGE[4] + 0.15), "inf"))
    rec = read_flight(next((tmp_path / "flights").glob("uav1-*")))
    assert rec.est_health[-1] == "lost"
    assert any(e.kind == "command" and e.text.startswith("autopilot_land") for e in rec.events)
    _check_landing(f"{autopilot} mocap lost 0.15 m above a 0.2 m stage", tmp_path / "flights",
                   tmp_path / "truth.csv", t_land, floor=-STAGE[4], touchdown_event=False)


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
