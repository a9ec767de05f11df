"""The autopilot's attitude response, identified online: what the feed-forward leads by.

The controller commands a thrust direction (its setpoint's body z axis); the autopilot
turns the vehicle to it through the attitude and rate loops its owner tuned (PX4
MC_ROLL_P/MC_PITCH_P and its rate PIDs, ArduPilot ATC_ANG_*_P, ATC_INPUT_TC and ATC_RAT_*)
and through the motors' lag. The horizontal acceleration follows that tilt, so the
flatness feed-forward -- the reference acceleration -- is realised through this response
and is led by its inverse (``companion.flight.control.Lead``). A constant lead fits one
tuning; a vehicle on the floor has its own, so the response is measured in flight.

Model. Per horizontal axis of the heading frame (``forward``: the tilt that pitches,
``lateral``: the one that rolls), from the commanded tilt c to the reported tilt y
(components of the body z axis in the heading frame; rad for small angles), at the low
frequencies a field is flown at:

    y = c + g1 dc/dt + g2 d2c/dt2 + b

the first two moments of the response ``G(s) = 1 + g1 s + g2 s^2 + ...`` and a trim
offset b. A pure delay L has ``g1 = -L, g2 = L^2/2``; a first-order lag tau ``g1 = -tau,
g2 = tau^2``; an attitude loop that takes our rate feed-forward (ArduPilot, or the rate
form) has ``g1 ~ 0`` and ``g2 ~ -(rate-loop lag) / (attitude gain)``: an overshoot, which
flies a circle tight. The lead that inverts G to second order is ``l1 = -g1``,
``l2 = g1^2 - g2``. The "lag" reported is -g1 (s): the delay the response amounts to.

Estimator. Both signals pass through the same third-order low-pass (FILTER_RAD_S, a state
variable filter): its states give the filtered command's first and second derivatives
exactly, without differencing noise, and filtering both sides alike keeps the model
true of the filtered signals. (g1, g2, b) are then a least-squares fit with exponential
forgetting (FORGET_S: a retuned autopilot is re-identified within a few seconds),
regularised towards a prior from the autopilot's parameters (``prior``). Each sample is
an interval average between two attitude reports -- the command integrated as the
autopilot holds it (zero-order), the report by the trapezoid -- so both sides are aligned
without interpolation, whatever the report rate. Nothing is learnt on the ground, while
a limit clips the command, or while the command hardly moves (hover: nothing to learn,
so nothing is forgotten either); the lead is bounded to LEAD_BOUNDS whatever the data.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from companion.flight.control import Lead

__all__ = ["AxisModel", "AxisPrior", "ResponseFit", "AttitudeResponse", "ThrustResponse",
           "RateResponse", "prior", "attitude_gain", "AXES", "LEAD_BOUNDS", "THRUST_LEAD_BOUNDS"]

AXES = ("forward", "lateral")
FILTER_RAD_S = 8.0  # rad/s: the state variable filter's triple pole (the band identified)
FORGET_S = 2.0  # s: time constant of the forgetting
# rad: what a filtered sample's residual is expected to be (report noise, unmodelled
# response); it weighs the data against the prior.
SAMPLE_NOISE = 2e-3
PRIOR_SIGMA = (0.1, 0.03, 0.05)  # g1 (s), g2 (s^2), b (rad): how far the prior may be off
EXCITATION = 0.02  # rad/s: a filtered command rate below this (and its acceleration
EXCITATION_ACCEL = 0.05  # rad/s^2 below this) is a hover's: frozen
WARMUP_S = 3.0 / FILTER_RAD_S  # s: the filters forget their start after a freeze
SETTLED_SAMPLES = 50  # samples learnt from (1 s of 50 Hz reports) between settling checks
SETTLED_CHANGE = 0.005  # s: a lag that moved less over them has settled
# (low, high) of l1 (s) and l2 (s^2): a slow attitude loop (P = 2 1/s) plus a slow rate
# loop is under 0.6 s; no response of a flying vehicle leads its command by 50 ms.
LEAD_BOUNDS = ((-0.05, 0.6), (-0.05, 0.25))
# s: the rate loop and the motors, for the prior only (a small quadrotor's 20-60 ms).
RATE_LOOP_LAG = 0.04
# s: a prior from the autopilot's gains leaves the rate loop and the motors unknown:
# 20-120 ms where RATE_LOOP_LAG says 40.
READ_TRUST = 0.08
# The thrust path: commanded specific thrust to the accelerometer's (m/s^2).
MOTOR_LAG = 0.04  # s: motor and ESC time constant, prior only
THRUST_NOISE = 0.05  # m/s^2: a filtered sample's residual (vibration, gusts)
THRUST_PRIOR_SIGMA = (0.05, 0.01, 1.0)  # g1 s, g2 s^2, b m/s^2 (a hover estimate still off)
THRUST_EXCITATION = (0.2, 1.0)  # m/s^3, m/s^4
THRUST_LEAD_BOUNDS = ((-0.02, 0.2), (-0.01, 0.04))  # l1 s, l2 s^2: motors of 10-150 ms
# The rate loop (rate form): the body rates commanded to the rates reported (rad/s).
RATE_NOISE = 0.01  # rad/s: a filtered sample's residual (gyro noise, vibration)
RATE_PRIOR_SIGMA = (0.04, 0.01, 0.1)  # g1 s, g2 s^2, b rad/s (a gyro bias)
RATE_EXCITATION = (0.1, 1.0)  # rad/s^2, rad/s^3
RATE_LAG_BOUNDS = ((0.0, 0.25), (-0.02, 0.06))  # l1 s, l2 s^2
# The attitude loop of the rate form closed over the rate loop's lag tau keeps this
# phase margin: its crossover k (1/s) is held to (pi/2 - margin) / tau.
PHASE_MARGIN = math.radians(65.0)


@dataclass(frozen=True)
class AxisPrior:
    g1: float  # s
    g2: float  # s^2
    why: str = ""
    # s: how far the identified lag may move the lead from the prior's (None: as far as
    # LEAD_BOUNDS). A prior from the autopilot's own gains knows its attitude loop; the
    # data then only refine the rest (rate loop, motors): in closed loop a fit's lag can
    # run off with the feedback's own correlations (seen on PX4 SIH: 0.6-1.8 s where the
    # truth showed 0.02), and a lead that follows it made the loop ring at the tilt limit.
    trust: float | None = None


@dataclass(frozen=True)
class AxisModel:
    """One axis's identified response (see the module docstring). residual: RMS (rad) of
    the fit's one-step residual; sigma_g1: 1-sigma of g1 (s) at SAMPLE_NOISE; samples
    fused since the start."""

    axis: str
    g1: float
    g2: float
    offset: float
    residual: float
    sigma_g1: float
    samples: int
    bounds: tuple = LEAD_BOUNDS  # of its lead (l1, l2)

    @property
    def lag(self) -> float:
        """s: the delay the response amounts to (-g1; negative: it leads)."""
        return -self.g1

    @property
    def lead(self) -> tuple[float, float]:
        """(l1 s, l2 s^2) inverting it at low frequency, within its bounds."""
        return self.lead_at(0.0)

    def lead_at(self, omega: float) -> tuple[float, float]:
        """(l1 s, l2 s^2) whose ``1 + l1 s + l2 s^2`` is the model's inverse exactly at
        s = i omega (rad/s; the motion's frequency now): on a circle the command is then
        the inverse, not its second-order series, which falls short by the series' next
        term (-g1^3 + 2 g1 g2) omega^3 -- 7 mrad of phase at 1.4 rad/s, 2.5 cm at 2.2 m/s
        on the limit cycle. omega 0: the series, l1 = -g1, l2 = g1^2 - g2. Within bounds."""
        (a, b), (c, d) = self.bounds
        g1, g2 = self.g1, self.g2
        if omega * abs(g1) < 1e-6:
            l1, l2 = -g1, g1 * g1 - g2
        else:
            inv = 1.0 / complex(1.0 - g2 * omega * omega, g1 * omega)
            l1, l2 = inv.imag / omega, (1.0 - inv.real) / (omega * omega)
        return min(max(l1, a), b), min(max(l2, c), d)

    def summary(self) -> dict:
        l1, l2 = self.lead
        return {"axis": self.axis, "lag_s": self.lag, "g2_s2": self.g2, "offset_rad": self.offset,
                "residual_rad": self.residual, "sigma_lag_s": self.sigma_g1,
                "samples": self.samples, "lead_s": l1, "lead2_s2": l2}


def prior(rate_feedforward: bool, gains: Mapping[str, float | None]) -> tuple[AxisPrior, AxisPrior]:
    """The response expected from the autopilot's attitude gains (1/s per axis name of
    AXES; None: not read): with our rate feed-forward taken (ArduPilot, or the rate form,
    whose gain is ours), the attitude error alone lags, ``g2 = -d/k``; without (PX4's
    attitude form ignores roll/pitch rates), a first-order lag 1/k after the rate loop's
    delay d = RATE_LOOP_LAG."""
    out = []
    d = RATE_LOOP_LAG
    for axis in AXES:
        k = gains.get(axis)
        if k is None or not math.isfinite(k) or k <= 0.5:
            # Unknown gain: a middling response, left to the data.
            out.append(AxisPrior(0.0 if rate_feedforward else -0.2, 0.0,
                                 "attitude gain unknown"))
        elif rate_feedforward:
            out.append(AxisPrior(0.0, -d / k, f"attitude gain {k:g} 1/s with rate feed-forward",
                                 READ_TRUST))
        else:
            tau = 1.0 / k
            out.append(AxisPrior(-(tau + d), tau * tau + tau * d + 0.5 * d * d,
                                 f"attitude gain {k:g} 1/s, no rate feed-forward", READ_TRUST))
    return out[0], out[1]


class ResponseFit:
    """The estimator of the module docstring on the channels ``axes``: ``command(t, c,
    learn)`` with the command (a value per axis, held until the next; None: none of
    ours), ``measure(t, y)`` with each report; ``models`` at any time.

    noise: what a filtered sample's residual is expected to be (report noise and
    unmodelled response, the channels' unit), weighing the data against the prior;
    sigma: how far the prior's (g1 s, g2 s^2, b) may be off; excitation: (rate,
    acceleration) of the filtered command below which a sample is a hover's;
    bounds: LEAD_BOUNDS' like for the lead."""

    def __init__(self, axes: tuple, priors: tuple, noise: float, sigma: tuple,
                 excitation: tuple, bounds: tuple) -> None:
        self.axes, self._noise, self._excitation, self.bounds = axes, noise, excitation, bounds
        self._sigma = sigma
        self.set_prior(priors)

    def set_prior(self, priors: tuple) -> None:
        """Start over from priors (one AxisPrior per axis)."""
        n = len(self.axes)
        self.priors = priors
        self._fits = [_Axis(p, self._sigma, self._noise) for p in priors]
        self.samples = 0
        self._models: tuple | None = None  # built from the fits until they learn again
        self.settled = [False] * n
        self._checked = [math.inf] * n  # each axis's lag at the last settling check
        self._next_check = SETTLED_SAMPLES
        self._restart()
        self._c_last: tuple | None = None  # (t, values) of the command held
        self._c_int = [0.0] * n  # integral of the held command since the last report
        self._learn = False  # every command since the last report may be learnt from

    def _restart(self) -> None:
        self._filtering = False  # the filters hold nothing yet
        self._y_last: tuple | None = None
        self._warm = 0.0  # s of filtering since the restart

    # -- inputs (plain floats: command() runs every tick, measure() with every report) --
    def command(self, t: float, c, learn: bool) -> None:
        """The command at t (held by the autopilot until the next); learn: whether the
        response to it may be learnt (we fly, unclipped, off the ground)."""
        last = self._c_last
        if last is not None and t > last[0]:
            dt, ci = t - last[0], self._c_int
            for i, v in enumerate(last[1]):
                ci[i] += v * dt
        if c is None:
            self._c_last, self._learn = None, False
            return
        self._c_last = (t, c)
        if not learn:
            self._learn = False

    def measure(self, t: float, y) -> bool:
        """A report at t; True when the model learnt from it."""
        last = self._c_last
        if y is None or last is None or not all(math.isfinite(v) for v in y):
            self._restart()
            return False
        # Close the interval: the held command up to t (and count t..its next from t).
        tc, held = last
        h = t - tc
        ci = [c + v * h for c, v in zip(self._c_int, held)]
        self._c_int = [-v * h for v in held]
        prev, learn = self._y_last, self._learn
        self._y_last, self._learn = (t, tuple(y)), True
        if prev is None or not learn or not 1e-4 < t - prev[0] < 0.2:
            # The first report, a command not to learn from, or a gap: filters anew.
            self._restart()
            self._y_last = (t, tuple(y))
            return False
        dt = t - prev[0]
        a = FILTER_RAD_S * dt
        step = (math.exp(-a), a)
        start = not self._filtering
        self._filtering = True
        self._warm += dt
        warm = self._warm >= WARMUP_S
        lam = math.exp(-dt / FORGET_S)
        learnt = False
        for fit, c, y0, y1 in zip(self._fits, ci, prev[1], y):
            learnt |= fit.step(step, c / dt, 0.5 * (y0 + y1), start, warm, lam, self._excitation)
        if learnt:
            self.samples += 1
            self._models = None
        return learnt

    # -- outputs -----------------------------------------------------------------------
    @property
    def models(self) -> tuple:
        """One AxisModel per axis. Asked for several times per learnt sample (the lead,
        the settling check): built once per sample learnt."""
        if self._models is None:
            self._models = self._build_models()
        return self._models

    def _build_models(self) -> tuple:
        return tuple(AxisModel(name, f.theta[0], f.theta[1], f.theta[2], math.sqrt(f.res2),
                               self._noise * math.sqrt(f.var_g1()), self.samples,
                               _trusted(self.bounds, p))
                     for name, f, p in zip(self.axes, self._fits, self.priors))

    def newly_settled(self) -> list:
        """Axes whose lag has just settled (each reported once): it moved less than
        SETTLED_CHANGE over the last SETTLED_SAMPLES samples learnt from."""
        if self.samples < self._next_check:
            return []
        self._next_check = self.samples + SETTLED_SAMPLES
        out = []
        for i, m in enumerate(self.models):
            if not self.settled[i] and abs(m.lag - self._checked[i]) < SETTLED_CHANGE:
                self.settled[i] = True
                out.append(m)
            self._checked[i] = m.lag
        return out


def _trusted(bounds: tuple, p: AxisPrior) -> tuple:
    """``bounds`` ((l1 low, high), (l2 low, high)) narrowed to the prior's trust."""
    if p.trust is None:
        return bounds
    (lo, hi), l2 = bounds
    l1 = -p.g1
    return (max(lo, min(hi, l1 - p.trust)), min(hi, max(lo, l1 + p.trust))), l2


class _Axis:
    """One channel of a ResponseFit: the two state variable filters (command, report)
    and the regularised least squares on (g1, g2, b), all on floats. The information
    matrix is symmetric: its six entries ``a00 a01 a02 a11 a12 a22`` (SAMPLE noise
    units), the prior's diagonal kept apart."""

    def __init__(self, p: AxisPrior, sigma: tuple, noise: float) -> None:
        self.theta0 = (p.g1, p.g2, 0.0)
        self.theta = self.theta0
        self.lam0 = tuple(x ** -2 for x in sigma)
        self.info = [0.0] * 6
        self.vec = [0.0, 0.0, 0.0]
        self.gain = noise ** -2
        self.res2 = 0.0
        self.fc = self.fy = (0.0, 0.0, 0.0)

    @staticmethod
    def _filter(x, u: float, e: float, a: float) -> tuple:
        """Three first-order stages at FILTER_RAD_S, exact for an input u held over dt
        (e = exp(-a), a = omega dt)."""
        d1, d2, d3 = x[0] - u, x[1] - u, x[2] - u
        return (u + e * d1, u + e * (d2 + a * d1), u + e * (d3 + a * d2 + 0.5 * a * a * d1))

    def step(self, step: tuple, c: float, y: float, start: bool, warm: bool, lam: float,
             excitation: tuple) -> bool:
        if start:  # at rest on the inputs
            self.fc, self.fy = (c, c, c), (y, y, y)
            return False
        e, a = step
        fc = self.fc = self._filter(self.fc, c, e, a)
        fy = self.fy = self._filter(self.fy, y, e, a)
        if not warm:
            return False
        w = FILTER_RAD_S
        rate = w * (fc[1] - fc[2])
        accel = w * w * (fc[0] - 2.0 * fc[1] + fc[2])
        if not (abs(rate) > excitation[0] or abs(accel) > excitation[1]):
            return False  # a hover's sample: nothing learnt, nothing forgotten
        err = fy[2] - fc[2]  # filtered report minus filtered command
        t0, t1, t2 = self.theta
        res = err - (t0 * rate + t1 * accel + t2)
        self.res2 = lam * self.res2 + (1.0 - lam) * res * res
        k = self.gain
        i, v = self.info, self.vec
        self.info = [lam * i[0] + k * rate * rate, lam * i[1] + k * rate * accel,
                     lam * i[2] + k * rate, lam * i[3] + k * accel * accel,
                     lam * i[4] + k * accel, lam * i[5] + k]
        self.vec = [lam * v[0] + k * rate * err, lam * v[1] + k * accel * err, lam * v[2] + k * err]
        self.theta = self._solve()
        return True

    def _total(self) -> tuple:
        i, l0 = self.info, self.lam0
        return i[0] + l0[0], i[1], i[2], i[3] + l0[1], i[4], i[5] + l0[2]

    def _solve(self) -> tuple:
        """(info + prior) theta = vec + prior theta0, by cofactors (symmetric 3x3)."""
        a, b, c, d, e, f = self._total()
        l0, th0, v = self.lam0, self.theta0, self.vec
        r0, r1, r2 = v[0] + l0[0] * th0[0], v[1] + l0[1] * th0[1], v[2] + l0[2] * th0[2]
        A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
        det = a * A + b * B + c * C
        D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
        return ((A * r0 + B * r1 + C * r2) / det, (B * r0 + D * r1 + E * r2) / det,
                (C * r0 + E * r1 + F * r2) / det)

    def var_g1(self) -> float:
        """(info + prior)^-1 [0, 0]: g1's variance in SAMPLE noise units."""
        a, b, c, d, e, f = self._total()
        A = d * f - e * e
        return A / (a * A + b * (c * e - b * f) + c * (b * e - c * d))


class AttitudeResponse(ResponseFit):
    """The tilt channels: ``command(t, q, learn)`` every control tick with the attitude
    commanded (or None), ``measure(t, q)`` with every attitude the autopilot reports.
    t: companion clock (s); q: [w, x, y, z] body-to-NED."""

    def __init__(self, priors: tuple = prior(False, {})) -> None:
        self._yaw_cs = (1.0, 0.0)
        super().__init__(AXES, priors, SAMPLE_NOISE, PRIOR_SIGMA, (EXCITATION, EXCITATION_ACCEL),
                         LEAD_BOUNDS)

    def command(self, t: float, q, learn: bool) -> None:
        if q is None:
            super().command(t, None, False)
            return
        w, x, y, z = q
        # The heading's cosine and sine: body x (R's first column) in the horizontal
        # plane, without trigonometry (this runs every tick).
        hx, hy = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z)
        n = math.hypot(hx, hy)
        if n > 1e-9:  # else pointing straight up or down: the last heading stays
            self._yaw_cs = (hx / n, hy / n)
        super().command(t, self._tilt(q), learn)

    def measure(self, t: float, q) -> bool:
        ok = q is not None and all(math.isfinite(v) for v in q)
        return super().measure(t, self._tilt(q) if ok else None)

    def _tilt(self, q) -> tuple:
        """Body z axis in the heading frame of the last command: (forward, lateral)."""
        w, x, y, z = q
        bx, by = 2.0 * (x * z + w * y), 2.0 * (y * z - w * x)
        c, s = self._yaw_cs
        return c * bx + s * by, c * by - s * bx

    def lead(self, vertical: tuple = (0.0, 0.0), omega: float = 0.0) -> Lead:
        """The controller's Lead from the models, exact at omega (rad/s, AxisModel.lead_at);
        vertical: (l1, l2) of the thrust path."""
        (f1, f2), (l1, l2) = (m.lead_at(omega) for m in self.models)
        return Lead((f1, l1, vertical[0]), (f2, l2, vertical[1]))


class ThrustResponse(ResponseFit):
    """The thrust channel: ``command(t, f, learn)`` with the specific thrust commanded
    (N/kg, our thrust model's), ``measure(t, s)`` with the accelerometer's specific force
    along -body z (m/s^2): the motors' lag and the autopilot's thrust filtering, and (in
    b) what the thrust model has still wrong."""

    def __init__(self, priors: tuple = (AxisPrior(-MOTOR_LAG, MOTOR_LAG ** 2, "motors"),)) -> None:
        super().__init__(("vertical",), priors, THRUST_NOISE, THRUST_PRIOR_SIGMA,
                         THRUST_EXCITATION, THRUST_LEAD_BOUNDS)


class RateResponse(ResponseFit):
    """The rate loop (rate form only, where the attitude loop is ours): ``command(t,
    (p, q), learn)`` with the roll and pitch rates commanded (rad/s, FRD), ``measure(t,
    (p, q))`` with those the autopilot reports. Its lag is what our attitude loop is
    closed over (``attitude_gain``)."""

    def __init__(self) -> None:
        super().__init__(("roll rate", "pitch rate"),
                         (AxisPrior(-RATE_LOOP_LAG, RATE_LOOP_LAG ** 2, "rate loop"),) * 2,
                         RATE_NOISE, RATE_PRIOR_SIGMA, RATE_EXCITATION, RATE_LAG_BOUNDS)

    def lag(self) -> float:
        """s: the slower axis's lag, within its bounds."""
        return max(m.lead[0] for m in self.models)


def attitude_gain(configured: float, loop_lag: float, added: float) -> float:
    """The rate form's attitude gain (rad/s per rad): the configured one, held down so
    that the attitude loop -- its gain plus ``added`` (what the rate feed-forward's
    feedback terms add, 1/s) -- keeps PHASE_MARGIN over a loop of lag ``loop_lag`` (s:
    the rate loop and our own delays). Never below a quarter of the configured gain: a
    lag that long is a fault for the supervisor, not a tuning."""
    if not loop_lag > 0.0:
        return configured
    k = (0.5 * math.pi - PHASE_MARGIN) / loop_lag - added
    return min(configured, max(k, 0.25 * configured))
