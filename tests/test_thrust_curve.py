"""The thrust curve chosen from the flight's data (companion.flight.hover.ThrustCurveChoice,
``vehicle.thrust_curve = "auto"``): on known curves, and on the plant with its thrust
left unlinearised (an untuned THR_MDL_FAC) or linearised."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import fields
from companion.config import config_from_dict
from companion.flight.hover import ThrustCurveChoice
from companion.lab.lockstep import LockstepSim
from fields import paper
from sitl_plant.airframe import AirframeConfig
from sitl_plant.autopilot import CoreConfig, Tuning
from sitl_plant.vehicle import Vehicle

G = 9.80665


def _fly(curve: str, hover: float = 0.45, excursion: float = 0.25, seconds: float = 20.0):
    """Vertical manoeuvres (thrust swinging +-excursion around hover at 0.5 Hz) on a
    vehicle whose force is linear or quadratic in the command; accelerometer noise."""
    rng = np.random.default_rng(0)
    choice = ThrustCurveChoice(hover=0.5)  # a prior 10 % off
    for k in range(int(seconds / 0.01)):
        u = hover * (1.0 + excursion * np.sin(np.pi * 0.01 * k))
        r = u / hover
        thrust = G * (r if curve == "linear" else r * r)
        choice.update(0.01, u, 1.0, G - thrust + rng.normal(0, 0.5))
    return choice


@pytest.mark.parametrize("truth", ["linear", "quadratic"])
def test_the_curve_of_the_data_is_chosen(truth):
    choice = _fly(truth)
    assert choice.curve == truth, (choice.evidence, choice.weighed)
    assert choice.value == pytest.approx(0.45, rel=0.03)


def test_at_hover_nothing_is_decided():
    choice = _fly("quadratic", excursion=0.02)  # within 2 % of hover: the curves agree
    assert choice.curve == "linear" and abs(choice.evidence) < ThrustCurveChoice.DECISIVE


def _plant_flight(thr_mdl_fac: float | None):
    """The limit cycle (take-off, entry, the circle, a landing) on a PX4 plant whose
    motors' thrust is quadratic in their command (thrust curve 1.0); THR_MDL_FAC 1.0
    linearises it, 0 (PX4's default) leaves it quadratic; None: the default tuning."""
    af = dataclasses.replace(AirframeConfig(), thrust_curve=1.0)
    params = () if thr_mdl_fac is None else (("THR_MDL_FAC", thr_mdl_fac),)
    plant = Vehicle("px4", airframe=af, position=(0.5, 0.0, 0.0),
                    core_config=CoreConfig(tuning=Tuning.exact(), params=params))
    sim = LockstepSim(config_from_dict({}), fields.from_spec(paper.limit_cycle(1.4)),
                      profile="px4", plant=plant)

    def land(s, t):
        if t >= 14.0 and not getattr(s, "_landing", False):
            s._landing = True
            s.core.command(t, "land")

    sim.run(24.0, on_tick=land)
    return sim.core


def test_on_the_plant_an_unlinearised_thrust_is_found_quadratic_and_a_linearised_one_linear():
    raw = _plant_flight(0.0)
    assert raw.hover.curve == "quadratic", (raw.hover.evidence, raw.hover.weighed)
    assert raw.controller.thrust.curve == "quadratic"
    tuned = _plant_flight(1.0)
    assert tuned.hover.curve == "linear", (tuned.hover.evidence, tuned.hover.weighed)
