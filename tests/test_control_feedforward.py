"""The SE(3) controller's feed-forward levels (control.feedforward): full, the reference
acceleration only, none."""
from __future__ import annotations

import pytest

from companion.config import ConfigError, config_from_dict
from companion.flight.control import FEEDFORWARD, Gains, SE3Controller, ThrustModel, VehicleModel
from companion.flight.values import Estimate, Health, Reference

# On the reference, turning: acceleration, jerk, snap and body rates all nonzero.
EST = Estimate(0.0, (1.0, 0.0, -0.5), (0.0, 1.4, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
               Health.FRESH)
REF = Reference(position=(1.0, 0.0, -0.5), velocity=(0.0, 1.4, 0.0),
                acceleration=(-1.96, 0.0, 0.0), jerk=(0.0, -2.744, 0.0), snap=(3.84, 0.0, 0.0),
                yaw=0.0, body_rates=(0.0, 0.0, 0.3), body_accel=(0.1, 0.0, 0.0))


def control(level, lead=0.18):
    c = SE3Controller(Gains(), VehicleModel(), ThrustModel(), feedforward=level, lead=lead)
    return c.update(EST, REF, hover=0.5, dt=0.005)


def test_levels():
    full, acc, none = (control(level) for level in FEEDFORWARD)
    # acceleration: the reference acceleration, unled (no jerk or snap), no body rates.
    assert acc.accel_cmd == pytest.approx(REF.acceleration, abs=1e-9)
    assert acc.setpoint.body_rates == (0.0, 0.0, 0.0)
    # full: led by the lag with jerk and snap, and the attitude's own turning rates.
    lead = 0.18
    led = [a + lead * j + 0.5 * lead ** 2 * s for a, j, s in zip(REF.acceleration, REF.jerk, REF.snap)]
    assert full.accel_cmd == pytest.approx(led, abs=1e-9)
    assert max(abs(w) for w in full.setpoint.body_rates) > 0.1
    # none: on the reference, PD commands no acceleration at all.
    assert none.accel_cmd == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert none.setpoint.body_rates == (0.0, 0.0, 0.0)


def test_acceleration_only_is_full_without_lead_and_rates():
    full, acc = control("full", lead=0.0), control("acceleration", lead=0.0)
    assert acc.setpoint.q == pytest.approx(full.setpoint.q)
    assert acc.setpoint.thrust == pytest.approx(full.setpoint.thrust)


def test_booleans_stand_for_full_and_none():
    assert SE3Controller(Gains(), VehicleModel(), ThrustModel(), feedforward=True).feedforward == "full"
    assert SE3Controller(Gains(), VehicleModel(), ThrustModel(), feedforward=False).feedforward == "none"
    with pytest.raises(ValueError):
        SE3Controller(Gains(), VehicleModel(), ThrustModel(), feedforward="jerk")


def test_config_key():
    assert config_from_dict({}).control.feedforward == "full"
    assert config_from_dict({"control": {"feedforward": "acceleration"}}).control.feedforward == "acceleration"
    with pytest.raises(ConfigError, match="control.feedforward"):
        config_from_dict({"control": {"feedforward": "snap"}})
