"""Landing, touchdown and disarm against the autopilots' own land detectors (the plant's
models of ArduCopter's land_detector.cpp and PX4's MulticopterLandDetector), in
lockstep. Every figure from the plant's truth, except the estimate's own figures."""
import numpy as np
import pytest

import fields
from companion.config import Config
from companion.flight.values import FlightMode
from companion.lab.lockstep import LockstepSim
from fields.paper import limit_cycle
from sitl_plant.land_detector import ArduCopterLandDetector, PX4LandDetector
from sitl_plant.params import ParamStore, px4_params

LC = fields.from_spec(limit_cycle(1.4))
# Within 5 s of touchdown; ArduPilot's own chain is its land detector (1 s) plus the
# spool-down before the thrust demand reaches 0.
DISARM_WITHIN_S = 5.0
# m: how far below the floor the landing reference may reach: it never goes below the
# last mocap pose, so the mocap's noise (1 mm 1-sigma in lockstep, 0.2 mm from the plant's
# NatNet) at 5 sigma, not the metres of a reference that runs on.
GROUND_TOL = 0.005


def _land(profile: str, t_land: float = 8.0, duration: float = 20.0):
    def land_at(sim, t):
        if abs(t - t_land) < 1e-4:
            sim.core.command(t, "land")

    sim = LockstepSim(Config(), LC, profile=profile, start=(0.5, 0.0, 0.0), keep_ticks=True)
    return sim, sim.run(duration, on_tick=land_at)


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def landed(request):
    return request.param, *_land(request.param)


def test_land_command_touches_down_and_disarms_within_the_bound(landed):
    profile, sim, r = landed
    # Touchdown: the first truth sample on the ground after the landing was commanded.
    on_ground = r.position[:, 2] > -0.005
    after = r.t > 8.0
    touchdown = r.t[np.argmax(on_ground & after)]
    disarmed = [t.t for t in r.transitions if t.new is FlightMode.DISARMED]
    print(f"{profile}: touchdown at {touchdown:.2f} s, disarmed at "
          f"{disarmed[0] if disarmed else float('nan'):.2f} s; autopilot armed at the end: "
          f"{sim.plant.telemetry().status.armed}")
    assert disarmed and disarmed[0] - touchdown < DISARM_WITHIN_S, (touchdown, disarmed)
    assert not sim.plant.telemetry().status.armed


def test_on_the_ground_the_estimate_is_still_and_nothing_is_learnt(landed):
    profile, sim, r = landed
    ticks = r.ticks
    t = np.array([k.t for k in ticks])
    vz = np.array([k.estimate.velocity[2] for k in ticks])
    hover = np.array([k.extra["hover_thrust"] for k in ticks])
    z_ref = np.array([k.reference.position[2] if k.reference is not None else np.nan for k in ticks])
    ground = sim.core.ground_z  # the take-off point's height, as the service measured it
    on_ground = np.interp(t, r.t, (r.position[:, 2] > -0.005).astype(float)) > 0.5
    t_contact = t[np.argmax(on_ground & (t > 8.0))]
    t_down = sim.core.touchdown.t  # the service's touchdown (hold 0.3 s after the contact)
    assert t_down is not None and t_contact <= t_down < t_contact + 1.0, (t_contact, t_down)
    settled = on_ground & (t > t_down)  # the tick after the one that declared it
    between = (t >= t_contact) & (t < t_down)
    print(f"{profile}: touchdown seen {t_down - t_contact:.2f} s after the contact (estimate |vz| "
          f"meanwhile max {np.abs(vz[between]).max() * 1e3:.0f} mm/s); "
          f"estimate |vz| on the ground max {np.abs(vz[settled]).max() * 1e3:.1f} mm/s; "
          f"hover estimate {hover[t < 8.0][-1]:.3f} before the landing, {hover[-1]:.3f} at the end; "
          f"lowest landing reference z {np.nanmax(z_ref[t > 8.0]):+.3f} m")
    assert settled.sum() > 100
    assert np.abs(vz[settled]).max() < 0.01  # m/s
    assert abs(hover[-1] - hover[t < 8.0][-1]) < 0.02
    # Never below the ground: the final descent's reference is the estimate's own height.
    assert np.nanmax(z_ref[t > 8.0]) <= ground + GROUND_TOL


def test_ardupilot_land_detector_needs_zero_thrust_held_for_a_second():
    d = ArduCopterLandDetector()
    d.update(0.01, True, 0.3, (0.0, 0.0, 0.0), 0.0)  # thrust up: took off
    assert not d.landed
    for _ in range(300):  # 3 s on the ground at the 0.08 in-flight floor
        d.update(0.01, True, 0.08, (0.0, 0.0, 0.0), 0.0)
    assert not d.landed
    n = 0
    while not d.update(0.01, True, 0.0, (0.0, 0.0, 0.0), 0.0):
        n += 1
    assert n == pytest.approx(100, abs=1)  # LAND_DETECTOR_TRIGGER_SEC
    # A roll target over 15 deg or a moving vehicle holds it off.
    d = ArduCopterLandDetector()
    d.update(0.01, True, 0.3, (0.0, 0.0, 0.0), 0.0)
    for _ in range(300):
        d.update(0.01, True, 0.0, (0.0, 0.0, 0.0), np.radians(20.0))
    assert not d.landed


def test_px4_land_detector_stages_and_thresholds():
    p = ParamStore(px4_params(0.5, 0.3))
    d = PX4LandDetector(p)
    d.update(0.0, True, 0.5, (0.0, 0.0, 0.0), 0.0)
    assert not d.landed
    t = 0.0
    while t < 3.0:  # above MPC_MANTHR_MIN + 0.01: never landed (ground contact only)
        t += 0.01
        assert not d.update(t, True, 0.12, (0.0, 0.0, 0.0), 0.0)
    assert d.ground_contact
    while t < 4.0:  # above the low-thrust threshold (0.234 here): not even contact
        t += 0.01
        assert not d.update(t, True, 0.3, (0.0, 0.0, 0.0), 0.0)
    assert not d.ground_contact
    t0 = t
    while not d.update(t, True, 0.05, (0.0, 0.0, 0.0), 0.0):
        t += 0.01
    assert t - t0 == pytest.approx(1.0, abs=0.05)  # LNDMC_TRIG_TIME over three stages
    assert not d.update(t + 0.01, True, 0.05, (0.0, 0.0, 0.7), 0.0)  # descending: not landed


# Floors the service is not told about: a pad it takes off from (the landing, on the
# circle, ends 0.3 m lower) and a stage under the circle (0.2 m higher than the take-off
# point at the origin). Boxes (north_min, north_max, east_min, east_max, height), m.
PAD = (-0.3, 0.3, -0.3, 0.3, 0.3)
STAGE = (-0.5, 2.5, 0.4, 3.0, 0.2)


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
@pytest.mark.parametrize("platform, floor", [(PAD, 0.0), (STAGE, -0.2)], ids=["lower", "higher"])
def test_a_floor_at_another_height_than_the_take_off_point(profile, platform, floor):
    from sitl_plant.airframe import AirframeConfig
    from sitl_plant.vehicle import Vehicle

    t_land = 10.0  # s: following the circle (never over the origin) since about 5 s
    modes = []

    def land_at(sim, t):
        if t >= t_land and not modes:
            modes.append(sim.core.supervisor.mode)
            sim.core.command(t, "land")

    plant = Vehicle(profile=profile, airframe=AirframeConfig(platforms=(platform,)))
    sim = LockstepSim(Config(), LC, profile=profile, plant=plant, keep_ticks=True)
    r = sim.run(t_land + 12.0, on_tick=land_at)
    assert modes == [FlightMode.FOLLOW]
    on_floor = (r.t > t_land) & (np.abs(r.position[:, 2] - floor) < 0.005)
    assert on_floor.any(), r.position[-1]
    touchdown = r.t[np.argmax(on_floor)]
    disarmed = [t.t for t in r.transitions if t.new is FlightMode.DISARMED]
    ticks = [k for k in r.ticks if k.t > t_land]
    t = np.array([k.t for k in ticks])
    vz = np.array([k.estimate.velocity[2] for k in ticks])
    z_ref = np.array([k.reference.position[2] if k.reference is not None else np.nan for k in ticks])
    t_down = sim.core.touchdown.t
    print(f"{profile}, floor {-floor:+.1f} m: touchdown {touchdown:.2f} s, seen {t_down - touchdown:.2f} s "
          f"later, disarmed {disarmed[0] - touchdown if disarmed else float('nan'):.2f} s after it; "
          f"estimate |vz| on the ground max {np.abs(vz[t > t_down]).max() * 1e3:.1f} mm/s; "
          f"lowest reference {np.nanmax(z_ref) - floor:+.4f} m from the floor; new ground "
          f"{sim.core.ground_z:+.3f} m")
    assert disarmed and disarmed[0] - touchdown < DISARM_WITHIN_S, (touchdown, disarmed)
    assert not sim.plant.telemetry().status.armed
    assert np.abs(vz[t > t_down]).max() < 0.01  # m/s
    assert np.nanmax(z_ref) <= floor + GROUND_TOL
    assert abs(sim.core.ground_z - floor) < 0.01  # the next take-off starts from here
