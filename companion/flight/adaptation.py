"""What the core learns of the autopilot in flight, and what the controller makes of it.

The responses identified (companion.flight.response): the attitude's, from the attitude
commanded to the one the autopilot reports; the thrust path's, from the thrust commanded
to the accelerometer; in the rate form the rate loop's. From them: the controller's
feed-forward lead (the attitude's inverse at the motion's frequency, the thrust path's
vertically), unless ``control.lead`` fixes one, and the rate form's attitude gain. And
what an operator reads of it: the ``tracking`` report (what limits tracking now) and the
state topic's ``model``.
"""
from __future__ import annotations

import math

from companion.config import Config
from companion.flight.control import SE3Controller
from companion.flight.response import (AXES, AttitudeResponse, RateResponse, ThrustResponse,
                                       attitude_gain, prior)
from companion.flight.values import Reference, Setpoint, SetpointForm, VehicleTelemetry
from fields.flatness import G0

__all__ = ["Adaptation", "SATURATED_LIMIT", "MAX_MOTION_FREQUENCY", "LIMITS"]

SATURATED_LIMIT = 0.02  # of the ticks: beyond, a limit is what bounds the tracking
MAX_MOTION_FREQUENCY = 6.0  # rad/s: the lead is matched no higher (the identified band)
LIMITS = ("none", "response", "gusts", "saturation")  # what a tracking report may name
_RATES = SetpointForm.RATES  # command() runs every tick: a global beats the enum lookup


class Adaptation:
    """Owned by the core: ``command(t, sp, ref, wind)`` every tick (sp: the controller's
    setpoint, None when it made none), ``on_telemetry(tel)`` and ``on_specific_force(t,
    accel_body)`` with what the autopilot reports; it sets the controller's lead and
    attitude gain as it learns. ``notes`` collects what the flight log should say."""

    def __init__(self, cfg: Config, controller: SE3Controller) -> None:
        self.cfg, self.controller = cfg, controller
        self._mass = cfg.vehicle.mass  # kg, read every tick
        self.attitude = AttitudeResponse()
        self.thrust = ThrustResponse()
        self.rates = RateResponse()
        self.notes: list = []  # (kind, text, JSON-ready fields)
        self._q_t = self._rates_t = -math.inf  # the last reports learnt from (companion s)
        self._ref: Reference | None = None
        # Since the last tracking report: ticks we controlled, of them saturated, and the
        # external force's sum and sum of squares (m/s^2, NED x y).
        self._track = [0, 0, 0.0, 0.0, 0.0, 0.0]

    def set_autopilot(self, flavour, params: dict | None = None) -> None:
        """Seed the attitude response from the autopilot's attitude gains where they were
        read (``flavour.attitude_gains`` name -> value), or from ours in the rate form."""
        c, form = self.cfg.control, self.controller.form
        if form is SetpointForm.RATES:  # the attitude loop is ours: forward = pitch
            gains = {"forward": c.kr[1], "lateral": c.kr[0]}
        else:
            gains = {axis: (params or {}).get(name) for axis, name in zip(AXES, flavour.attitude_gains)}
        self.attitude.set_prior(prior(flavour.takes_rates(form), gains))
        self._take_lead()
        if form is SetpointForm.RATES:
            self._take_attitude_gain()

    # -- inputs ------------------------------------------------------------------------
    def command(self, t: float, sp: Setpoint | None, ref: Reference | None, wind: tuple) -> None:
        """This tick's: the responses learn from the controller's own commands in the
        air, unclipped."""
        self._ref = ref
        if sp is None:
            for fit in (self.attitude, self.thrust, self.rates):
                fit.command(t, None, False)
            return
        track = self._track
        wx, wy = wind
        track[0] += 1
        track[1] += sp.saturated
        track[2] += wx
        track[3] += wy
        track[4] += wx * wx
        track[5] += wy * wy
        learn = not sp.saturated
        self.attitude.command(t, sp.q, learn)
        self.thrust.command(t, (sp.thrust_n / self._mass,), learn)
        if sp.form is _RATES:
            self.rates.command(t, sp.body_rates[:2], learn)

    def on_telemetry(self, tel: VehicleTelemetry) -> None:
        """The attitude (once per ATTITUDE_QUATERNION) and, in the rate form, the body
        rates (once per ATTITUDE) the autopilot reports."""
        if (tel.body_rates is not None and tel.rates_t > self._rates_t
                and self.controller.form is SetpointForm.RATES):
            self._rates_t = tel.rates_t
            if self.rates.measure(tel.rates_t, tel.body_rates[:2]):
                self._learnt(self.rates)
                self._take_attitude_gain()
        if tel.q is not None and tel.q_t > self._q_t:
            self._q_t = tel.q_t
            if self.attitude.measure(tel.q_t, tel.q):
                self._learnt(self.attitude)

    def on_specific_force(self, t: float, accel_body) -> None:
        """The accelerometer's specific force (m/s^2, FRD): the thrust path's report."""
        if self.thrust.measure(t, (-accel_body[2],)):
            self._learnt(self.thrust)

    # -- what the controller makes of it -----------------------------------------------
    def _learnt(self, fit) -> None:
        self._take_lead()
        for m in fit.newly_settled():
            self.notes.append(("response", f"{m.axis} response settled: lag {m.lag * 1000:.0f} ms "
                               f"(g2 {m.g2:+.4f} s^2), fit residual {m.residual:.2g}", m.summary()))

    def _take_lead(self) -> None:
        if self.cfg.control.lead < 0:  # a configured lead >= 0 overrides the identified one
            self.controller.lead = self.attitude.lead(self.thrust.models[0].lead,
                                                      self._motion_frequency())

    def _motion_frequency(self) -> float:
        """rad/s at which the reference's horizontal acceleration turns now: |j| / |a|
        (a circle's omega); 0 while it hardly accelerates (hover, straight lines)."""
        ref = self._ref
        if ref is None:
            return 0.0
        a, j = ref.acceleration, ref.jerk
        na = math.hypot(a[0], a[1])
        return min(math.hypot(j[0], j[1]) / na, MAX_MOTION_FREQUENCY) if na > 0.2 else 0.0

    def _take_attitude_gain(self) -> None:
        """The rate form's attitude loop kept stable over the rate loop identified: its
        lag, plus the tick our setpoint is held, against the gain of the attitude loop
        and of the rate feed-forward's velocity term (kv; control._control, step 5)."""
        c = self.cfg.control
        lag = self.rates.lag() + 1.0 / c.rate_hz
        added = c.kv[0] if self.controller.feedforward == "full" else 0.0
        k = tuple(attitude_gain(kr, lag, added if i < 2 else 0.0) for i, kr in enumerate(c.kr))
        self.controller.set_attitude_gain(k)

    # -- what an operator reads of it --------------------------------------------------
    def summary(self) -> dict:
        """The responses identified now (name -> number, SI), for the state topic."""
        (f, l), th = self.attitude.models, self.thrust.models[0]
        return {"lag_forward_s": f.lag, "lag_lateral_s": l.lag, "thrust_lag_s": th.lag}

    def report(self) -> dict:
        """What limits tracking now, over the ticks since the last call (JSON-ready, SI):
        the responses identified (the attitude's lag per axis and the share of it the
        model leaves unexplained, the thrust path's lag, the rate loop's and the rate
        form's attitude gain), the ticks a limit clipped, and the external force (its
        mean: the wind, countered; its spread: the gusts, countered only after the
        estimate's time constant). ``limit`` (one of LIMITS) names the largest, as the
        acceleration error each leaves (m/s^2): g x the attitude fit's residual, the
        gusts' spread -- or saturation, when more than SATURATED_LIMIT of the ticks were
        clipped; none below 0.02 m/s^2."""
        n, sat, sx, sy, sxx, syy = self._track
        self._track = [0, 0, 0.0, 0.0, 0.0, 0.0]
        att = self.attitude.models
        out = {"ticks": n, "saturated_pct": 100.0 * sat / n if n else 0.0,
               "lag_s": {m.axis: m.lag for m in att},
               "lead_s": list(self.controller.lead.l1),
               "response_residual_rad": max(m.residual for m in att),
               "thrust_lag_s": self.thrust.models[0].lag}
        if self.controller.form is SetpointForm.RATES:
            out["rate_loop_lag_s"] = self.rates.lag()
            out["attitude_gain"] = list(self.controller.attitude_gain)
        if n:
            mx, my = sx / n, sy / n
            out["wind_m_s2"] = math.hypot(mx, my)
            out["gusts_m_s2"] = math.sqrt(max(sxx / n - mx * mx, 0.0) + max(syy / n - my * my, 0.0))
        errors = {"response": G0 * out["response_residual_rad"], "gusts": out.get("gusts_m_s2", 0.0)}
        if n and sat / n > SATURATED_LIMIT:
            out["limit"] = "saturation"
        else:
            out["limit"] = max(errors, key=errors.get) if max(errors.values()) > 0.02 else "none"
        return out

    def take_notes(self) -> tuple:
        notes, self.notes = tuple(self.notes), []
        return notes
