"""The attitude response identified online (companion.flight.response): against known
responses, against the plant's own (measured on its truth), through a retune in flight,
and against hostile reports."""
from __future__ import annotations

import math

import numpy as np
import pytest

import fields
from companion.config import config_from_dict
from companion.flight.autopilot import flavour
from companion.flight.response import LEAD_BOUNDS, RATE_LOOP_LAG, AttitudeResponse, prior
from companion.flight.values import FlightMode
from companion.lab.lockstep import LockstepSim
from fields import paper
from fields.rotation import euler_to_quat, quat_to_matrix
from sitl_plant.autopilot import CoreConfig
from sitl_plant.vehicle import Vehicle

WRONG = prior(False, {"forward": 12.0, "lateral": 12.0})  # a stiff autopilot's: lag 0.12 s


def _q(forward: float, lateral: float) -> tuple:
    """The attitude whose body z axis tilts by these (rad, small) in the heading frame."""
    return tuple(float(v) for v in euler_to_quat(-lateral, forward, 0.0))


def _identify(respond, seconds=20.0, priors=WRONG, report_hz=50.0, noise=5e-4, seed=0,
              learn=lambda t: True) -> AttitudeResponse:
    """Fly the command through ``respond(t, c) -> y`` (per axis, rad, 1 kHz), commanding
    at 200 Hz and reporting at report_hz with noise; the identifier's result."""
    rng = np.random.default_rng(seed)
    ident = AttitudeResponse(priors)
    dt = 0.001
    held = np.zeros(2)
    next_cmd = next_rep = 0.0
    for k in range(int(seconds / dt)):
        t = k * dt
        if t >= next_cmd - 1e-9:
            # A circle's tilt plus a slower wander: what a field flown asks of the loop.
            held = 0.15 * np.array([math.sin(1.4 * t), math.cos(1.4 * t)]) + \
                0.05 * np.array([math.sin(0.37 * t + 1.0), math.sin(0.53 * t)])
            ident.command(t, _q(*held), learn(t))
            next_cmd += 0.005
        y = respond(t, held)
        if t >= next_rep - 1e-9:
            ident.measure(t, _q(*(y + rng.normal(0, noise, 2))))
            next_rep += 1.0 / report_hz
    return ident


class LagDelay:
    """y' = (c(t - d) - y) / tau per axis, integrated at 1 kHz."""

    def __init__(self, tau, d):
        self.tau, self.d, self.y, self.hist = tau, d, np.zeros(2), []

    def __call__(self, t, c):
        self.hist.append(c.copy())
        n = int(round(self.d / 0.001))
        u = self.hist[-1 - n] if len(self.hist) > n else np.zeros(2)
        self.y = self.y + 0.001 * (u - self.y) / np.asarray(self.tau)
        return self.y


@pytest.mark.parametrize("tau,d", [((0.25, 0.11), 0.04), ((0.15, 0.15), 0.02), ((0.08, 0.2), 0.06)])
def test_lag_and_delay_identified_from_a_wrong_prior(tau, d):
    ident = _identify(LagDelay(tau, d))
    for m, ta in zip(ident.models, tau):
        true_lag = ta + d  # -g1 of exp(-d s) / (1 + tau s)
        assert abs(m.lag - true_lag) <= 0.2 * true_lag, (m.axis, m.lag, true_lag)
        true_g2 = ta * ta + ta * d + 0.5 * d * d
        assert abs(m.g2 - true_g2) <= 0.3 * true_g2 + 2e-3, (m.axis, m.g2, true_g2)


def test_overshoot_of_a_fed_forward_loop_is_identified():
    """G = (s + k) / (T s^2 + s + k): an attitude loop fed our rate feed-forward with a
    rate loop of lag T -- no delay to speak of, but an overshoot (g2 = -T / k)."""
    k, T = 4.5, 0.06
    state = {"y": np.zeros(2), "yd": np.zeros(2), "c": None}

    def respond(t, c):
        prev = state["c"] if state["c"] is not None else c
        cdot = (c - prev) / 0.001
        state["c"] = c.copy()
        # T y'' + y' + k y = c' + k c
        ydd = (cdot + k * c - state["yd"] - k * state["y"]) / T
        state["yd"] = state["yd"] + 0.001 * ydd
        state["y"] = state["y"] + 0.001 * state["yd"]
        return state["y"]

    ident = _identify(respond, priors=prior(False, {}))
    for m in ident.models:
        assert abs(m.lag) < 0.02, m
        assert abs(m.g2 - (-T / k)) <= 0.3 * T / k, m


def test_nothing_is_learnt_while_frozen_and_leads_stay_bounded_on_garbage():
    frozen = _identify(LagDelay((0.3, 0.3), 0.05), learn=lambda t: False)
    assert frozen.samples == 0
    assert [m.lag for m in frozen.models] == pytest.approx([-p.g1 for p in WRONG])
    # Reports that have nothing to do with the command, then a 1.5 s delay (beyond any
    # attitude loop): the lead never leaves its bounds.
    rng = np.random.default_rng(3)
    for respond in (lambda t, c: rng.normal(0, 0.3, 2), LagDelay((0.02, 0.02), 1.5)):
        ident = _identify(respond, seconds=10.0)
        lead = ident.lead()
        for l1, l2 in zip(lead.l1[:2], lead.l2[:2]):
            assert LEAD_BOUNDS[0][0] <= l1 <= LEAD_BOUNDS[0][1]
            assert LEAD_BOUNDS[1][0] <= l2 <= LEAD_BOUNDS[1][1]
    # NaN reports restart the filters instead of poisoning them.
    ident = AttitudeResponse(WRONG)
    ident.command(0.0, _q(0.1, 0.0), True)
    assert not ident.measure(0.01, (math.nan, 0.0, 0.0, 1.0))
    assert all(math.isfinite(m.lag) for m in ident.models)


def test_prior_from_the_autopilot_gains():
    f, l = prior(False, {"forward": 5.0, "lateral": 8.0})
    assert -f.g1 == pytest.approx(0.2 + RATE_LOOP_LAG) and -l.g1 == pytest.approx(0.125 + RATE_LOOP_LAG)
    f, _ = prior(True, {"forward": 4.0, "lateral": 4.0})
    assert f.g1 == 0.0 and f.g2 == pytest.approx(-RATE_LOOP_LAG / 4.0)


# -- on the plant ----------------------------------------------------------------------
OMEGA_FIT = np.linspace(0.8, 2.5, 341)  # rad/s searched for the circle's tilt frequency


def _heading_tilt(q, yaw: float) -> tuple:
    b = quat_to_matrix(np.asarray(q))[:, 2]
    c, s = math.cos(yaw), math.sin(yaw)
    return c * b[0] + s * b[1], c * b[1] - s * b[0]


def _phasor(t, y, omega) -> complex:
    X = np.c_[np.cos(omega * t), np.sin(omega * t), np.ones_like(t)]
    a, b, _ = np.linalg.lstsq(X, y, rcond=None)[0]
    return complex(a, -b)


class CircleFlight:
    """The paper's limit cycle flown by the PX4 plant with the attitude gain ``gain``
    (MC_ROLL_P = MC_PITCH_P), the service seeded with the prior of ``prior_gain``: the
    commanded and true tilts per tick, and the identified models."""

    def __init__(self, gain: float, prior_gain: float, seconds: float, retune=None):
        plant = Vehicle("px4", position=(0.5, 0.0, 0.0), core_config=CoreConfig(
            params=(("MC_ROLL_P", gain), ("MC_PITCH_P", gain))))
        sim = LockstepSim(config_from_dict({}), fields.from_spec(paper.limit_cycle(1.4)),
                          profile="px4", plant=plant, keep_ticks=True)
        # The attitude loop's own lag, our rates not folded in: as an autopilot whose
        # gains were read wrong (prior_gain) would be flown.
        sim.flavour = flavour("px4")
        sim.core.set_autopilot(sim.flavour, {"MC_ROLL_P": prior_gain, "MC_PITCH_P": prior_gain})
        self.rows, self.models = [], []
        self.t_follow = None

        def on_tick(s, t):
            sp = s.core.last_setpoint
            follow = s.core.supervisor.mode is FlightMode.FOLLOW
            if follow and self.t_follow is None:
                self.t_follow = t
            if retune is not None and self.t_follow is not None and t >= self.t_follow + retune[0]:
                for name in ("MC_ROLL_P", "MC_PITCH_P"):
                    assert s.plant.set_param(name, retune[1]) is None
            if sp is None or not follow:
                return
            w, x, y, z = sp.q
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            self.rows.append((t, *_heading_tilt(sp.q, yaw), *_heading_tilt(s.plant.truth().q, yaw)))
            self.models.append((t, s.core.adapt.attitude.models))

        self.result = sim.run(seconds, on_tick=on_tick)
        self.rows = np.array(self.rows)
        self.ticks = self.result.ticks

    def true_lags(self, t0: float, t1: float) -> tuple:
        """Per axis: the lag (s) of the true tilt behind the commanded one at the circle's
        frequency, over [t0, t1] s after FOLLOW began; and that frequency."""
        r = self.rows
        w = (r[:, 0] >= self.t_follow + t0) & (r[:, 0] <= self.t_follow + t1)
        t = r[w, 0]
        omega = max(OMEGA_FIT, key=lambda om: abs(_phasor(t, r[w, 1], om)))
        lags = tuple(-np.angle(_phasor(t, r[w, 3 + i], omega) / _phasor(t, r[w, 1 + i], omega)) / omega
                     for i in range(2))
        return lags, omega

    def identified_lags(self, at: float, omega: float) -> tuple:
        """Per axis: the lag (s) of the identified model at omega, ``at`` s after FOLLOW."""
        _, models = min(self.models, key=lambda m: abs(m[0] - self.t_follow - at))
        return tuple(-np.angle(1 + m.g1 * 1j * omega - m.g2 * omega ** 2) / omega for m in models)


@pytest.mark.parametrize("gain", [4.0, 6.5, 9.0])
def test_plant_attitude_response_identified_within_a_fifth_from_a_wrong_prior(gain):
    """From the prior of a stiffer autopilot (12 1/s, lag 0.12 s), each tuning's true lag
    (measured on the plant's truth against the commands, 3-12 s into the circle) is
    identified to within 20 % 12 s into the circle; the lead stays in bounds throughout."""
    f = CircleFlight(gain, prior_gain=12.0, seconds=22.0)
    assert f.t_follow is not None
    true, omega = f.true_lags(3.0, 12.0)
    ident = f.identified_lags(12.0, omega)
    for axis, tl, il in zip(("forward", "lateral"), true, ident):
        assert abs(il - tl) <= 0.2 * tl, (gain, axis, il, tl)
    for tick in f.ticks:
        for key in ("lead_forward", "lead_lateral"):
            assert LEAD_BOUNDS[0][0] <= tick.extra[key] <= LEAD_BOUNDS[0][1]


def test_a_retune_in_flight_is_identified_within_five_seconds():
    """MC_ROLL_P/MC_PITCH_P 6.5 -> 4.0 six seconds into the circle: five seconds later the
    identified lag is within 20 % of the new true lag (truth over 1-10 s after the change)
    -- and was not before the change (the check can tell the two tunings apart)."""
    f = CircleFlight(6.5, prior_gain=6.5, seconds=24.0, retune=(6.0, 4.0))
    new, omega = f.true_lags(7.0, 16.0)
    old, _ = f.true_lags(1.0, 6.0)
    assert min(new) > 1.25 * max(old)  # the tunings are told apart by more than the tolerance
    for tl, il in zip(new, f.identified_lags(11.0, omega)):
        assert abs(il - tl) <= 0.2 * tl, (il, tl)
    for tl, il in zip(old, f.identified_lags(6.0, omega)):
        assert abs(il - tl) <= 0.2 * tl, (il, tl)


def _rate_form_flight(motor_lag: float, adapt: bool, seconds: float = 20.0):
    """The limit cycle in the rate form on a plant whose motors lag ``motor_lag`` s; adapt
    False keeps the configured attitude gain (what the service did before it measured
    the rate loop). The roll/pitch rate commands' spread over the last 6 s (rad/s) and
    the gain used."""
    import dataclasses

    from sitl_plant.airframe import AirframeConfig

    plant = Vehicle("px4", position=(0.5, 0.0, 0.0), airframe=dataclasses.replace(
        AirframeConfig(), motor_time_constant=motor_lag))
    sim = LockstepSim(config_from_dict({"control": {"form": "rates"}}),
                      fields.from_spec(paper.limit_cycle(1.4)), profile="px4", plant=plant,
                      keep_ticks=True)
    if not adapt:
        sim.core.adapt._take_attitude_gain = lambda: None
        sim.core.controller.set_attitude_gain(sim.cfg.control.kr)
    r = sim.run(seconds)
    rates = np.array([tk.setpoint.body_rates[:2] for tk in r.ticks
                      if tk.setpoint is not None and tk.t > seconds - 6.0])
    return float(rates.std(axis=0).max()), sim.core.controller.attitude_gain, sim


def test_rate_form_attitude_gain_keeps_the_loop_stable_over_slow_motors():
    """60 ms motors (the slow end of a small quadrotor's): with the configured gain
    (8 1/s, plus the rate feed-forward's velocity term) the rate form's attitude loop
    rings; with the gain held to the rate loop identified, it does not. The ring is
    read from the rate commands' spread (the circle alone asks about 0.2 rad/s)."""
    fixed, k_fixed, _ = _rate_form_flight(0.06, adapt=False)
    adapted, k, sim = _rate_form_flight(0.06, adapt=True)
    assert k[0] < k_fixed[0] and k[1] < k_fixed[1]
    assert adapted < 0.35, adapted
    assert fixed > 2 * adapted, (fixed, adapted)
    lag = sim.core.adapt.rates.lag()
    assert 0.02 < lag < 0.12, lag  # 1/(rate P) plus what the 60 ms motors add
    # A quick vehicle (20 ms motors) keeps most of the configured gain.
    _, k_quick, _ = _rate_form_flight(0.02, adapt=True, seconds=12.0)
    assert k_quick[0] >= 0.75 * k_fixed[0], k_quick


def test_boot_clock_maps_autopilot_stamps_without_the_link_delay():
    from companion.adapters.link import BootClock

    clock = BootClock()
    rng = np.random.default_rng(1)
    offset = 100.0  # the companion clock read 100 s at the autopilot's boot
    got = []
    for k in range(500):
        stamp = 0.02 * k
        delay = 0.002 + abs(rng.normal(0, 0.003))  # the link's, never below 2 ms
        got.append(clock.local(stamp, offset + stamp + delay) - (offset + stamp))
    assert max(abs(e - 0.002) for e in got[50:]) < 0.002  # the fastest message's delay
    # A reboot: stamps start again from 0; the mapping follows at once.
    assert clock.local(0.01, 200.0) == pytest.approx(200.0)


@pytest.mark.parametrize("motor_lag", [0.02, 0.06])
def test_thrust_path_lag_follows_the_motors(motor_lag):
    """The thrust path's lag (commanded thrust to the accelerometer), identified over the
    take-off, the entry and the circle, from the prior's 40 ms: within 50 % of the
    motors' time constant (the path also holds the autopilot's mixer and the IMU's
    filtering, and the take-off is most of its excitation)."""
    import dataclasses

    from sitl_plant.airframe import AirframeConfig

    plant = Vehicle("px4", position=(0.5, 0.0, 0.0), airframe=dataclasses.replace(
        AirframeConfig(), motor_time_constant=motor_lag))
    sim = LockstepSim(config_from_dict({}), fields.from_spec(paper.limit_cycle(1.4)),
                      profile="px4", plant=plant)
    sim.run(12.0)
    lag = sim.core.adapt.thrust.models[0].lag
    assert abs(lag - motor_lag) <= 0.5 * motor_lag, lag
    # ... and leads the vertical feed-forward.
    assert sim.core.controller.lead.l1[2] == pytest.approx(
        sim.core.adapt.thrust.models[0].lead[0])
