"""Certification: what following a field demands of a quadrotor, and up to what speed.

Over a region (a box sampled on a grid, or given points), the flow derivatives are
evaluated once; the endogenous transform then gives at every point the thrust, tilt,
body rate, body angular acceleration and torque the vehicle must produce to follow the
field exactly. The worst of each, with the point where it occurs, is compared to the
vehicle's :class:`Limits`.

Speed scale: the field s V has flow derivatives s^k d_k (k = 1..4), so the demands of
every scaled field follow from the same single evaluation; the largest s with every
demand within limits on [0, s] is found by a scan and bisection on the stored
derivatives (no re-evaluation of the field). This answers the paper's open question --
which fields can a quadrotor follow -- for a given vehicle and region.

Points inside a repeller's keep-out core (``min_distance``) are excluded: the field
keeps the vehicle out of them, and at the obstacle centre the field has no direction.
A field that is NaN or infinite anywhere else in the region is infeasible.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from fields.field import Field
from fields.flatness import G0, YawMode, endogenous

__all__ = ["Limits", "Box", "Worst", "Certificate", "certify", "demands"]

MAX_POINTS = 60_000  # a box is sampled more coarsely rather than exceed this


@dataclass(frozen=True)
class Limits:
    """Vehicle parameters and the demands it can meet (SI units; defaults: a ~0.8 kg
    research quadrotor with margin). Torques per FRD axis; rates are magnitudes."""

    mass: float = 0.8  # kg
    inertia: tuple = (4.9e-3, 4.9e-3, 8.8e-3)  # kg m^2, FRD diagonal (or 3x3)
    g: float = G0  # m/s^2
    max_speed: float = 3.0  # m/s
    max_thrust_to_weight: float = 1.8
    min_thrust_to_weight: float = 0.3  # below this the vehicle is close to free fall
    max_tilt: float = math.radians(35.0)  # rad
    max_body_rate: float = 3.5  # rad/s, |omega|
    max_body_accel: float = 40.0  # rad/s^2, |omega_dot|
    max_torque: tuple = (0.4, 0.4, 0.1)  # N m about x, y, z (FRD)

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            vals = v if isinstance(v, (tuple, list)) else (v,)
            if not all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0
                       for x in np.ravel(vals)):
                raise ValueError(f"limits.{name}: must be finite and >= 0, got {v!r}")
        if self.max_thrust_to_weight <= max(1.0, self.min_thrust_to_weight):
            raise ValueError("limits.max_thrust_to_weight: must exceed 1 (hover) and the minimum")


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in NED metres, sampled every ``step`` m (coarser if needed to
    stay under MAX_POINTS)."""

    lo: tuple
    hi: tuple
    step: float = 0.05

    def points(self) -> np.ndarray:
        lo, hi = np.asarray(self.lo, dtype=float), np.asarray(self.hi, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi < lo) or not (
                np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"box: lo and hi must be 3 finite values with lo <= hi, "
                             f"got {self.lo}, {self.hi}")
        if not (self.step > 0 and math.isfinite(self.step)):
            raise ValueError(f"box: step must be > 0, got {self.step}")
        step = self.step
        while True:
            n = np.floor((hi - lo) / step + 1e-9).astype(int) + 1
            if np.prod(n) <= MAX_POINTS:
                break
            step *= 1.25
        axes = [np.linspace(lo[i], lo[i] + (n[i] - 1) * step, n[i]) if n[i] > 1
                else np.array([0.5 * (lo[i] + hi[i])]) for i in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


@dataclass(frozen=True)
class Worst:
    """The largest demand of one kind: value, its limit, and where (NED m)."""

    value: float
    limit: float
    point: tuple
    bound: str = "max"  # "min" for the thrust floor: there the smallest value is worst

    @property
    def ok(self) -> bool:
        return self.value <= self.limit if self.bound == "max" else self.value >= self.limit


# metric -> (unit for messages, human name)
METRICS = {
    "speed": ("m/s", "speed"),
    "thrust_to_weight": ("g", "thrust demand"),
    "thrust_to_weight_min": ("g", "thrust demand"),
    "tilt": ("deg", "tilt"),
    "body_rate": ("rad/s", "body rate"),
    "body_accel": ("rad/s^2", "angular acceleration"),
    "torque_x": ("N m", "roll torque"),
    "torque_y": ("N m", "pitch torque"),
    "torque_z": ("N m", "yaw torque"),
}


@dataclass(frozen=True)
class Certificate:
    feasible: bool
    worst: dict = field(default_factory=dict)  # metric -> Worst
    max_speed_scale: float = 0.0
    points: int = 0
    excluded: int = 0  # inside keep-out cores
    reason: str = ""

    def to_dict(self) -> dict:
        return {"feasible": self.feasible, "max_speed_scale": self.max_speed_scale,
                "points": self.points, "excluded": self.excluded, "reason": self.reason,
                "worst": {k: asdict(w) for k, w in self.worst.items()}}

    def summary(self) -> str:
        lines = [f"{'FEASIBLE' if self.feasible else 'INFEASIBLE'} over {self.points} points"
                 f" ({self.excluded} in keep-out cores excluded);"
                 f" max speed scale {self.max_speed_scale:.3g}"]
        if self.reason:
            lines.append(self.reason)
        for k, w in self.worst.items():
            unit, name = METRICS[k]
            v, lim = (math.degrees(w.value), math.degrees(w.limit)) if k == "tilt" else (
                w.value, w.limit)
            lines.append(f"  {name:<22} {v:10.4g} {unit:<8} limit {lim:8.4g}  at "
                         f"[{', '.join(f'{c:.2f}' for c in w.point)}]"
                         f"{'' if w.ok else '  EXCEEDED'}")
        return "\n".join(lines)


def demands(derivs: np.ndarray, limits: Limits, yaw: YawMode) -> dict[str, np.ndarray]:
    """Per-point demands (arrays over N) of following flow derivatives (4, N, 3)."""
    st = endogenous(derivs, yaw, limits.mass, limits.inertia, limits.g)
    weight = limits.mass * limits.g
    tw = st.thrust / weight
    b3z = st.rotation[..., 2, 2]  # cos(tilt) = e3 . b3
    out = {
        "speed": np.linalg.norm(derivs[0], axis=-1),
        "thrust_to_weight": tw,
        "thrust_to_weight_min": tw,
        "tilt": np.arccos(np.clip(b3z, -1.0, 1.0)),
        "body_rate": np.linalg.norm(st.body_rates, axis=-1),
        "body_accel": np.linalg.norm(st.body_accel, axis=-1),
    }
    for i, ax in enumerate("xyz"):
        out[f"torque_{ax}"] = np.abs(st.torque[..., i])
    return out


def _limit_values(limits: Limits) -> dict[str, float]:
    return {"speed": limits.max_speed, "thrust_to_weight": limits.max_thrust_to_weight,
            "thrust_to_weight_min": limits.min_thrust_to_weight, "tilt": limits.max_tilt, "body_rate": limits.max_body_rate,
            "body_accel": limits.max_body_accel, "torque_x": limits.max_torque[0],
            "torque_y": limits.max_torque[1], "torque_z": limits.max_torque[2]}


def _scaled(derivs: np.ndarray, s: float) -> np.ndarray:
    return derivs * (s ** np.arange(1, derivs.shape[0] + 1))[:, None, None]


def _feasible(derivs, limits, yaw, lims) -> bool:
    d = demands(derivs, limits, yaw)
    return all(bool(np.all(d[k] >= lims[k]) if k in _LOWER else np.all(d[k] <= lims[k]))
               for k in lims)


_LOWER = ("thrust_to_weight_min",)  # metrics bounded from below


def certify(field_: Field, region, limits: Limits | None = None,
            yaw: YawMode | None = None) -> Certificate:
    """Worst demands of following ``field_`` over ``region`` (a :class:`Box`, or points
    (N, 3) NED m), feasibility against ``limits``, and the largest speed scale s for
    which the scaled field s V stays feasible on the whole of [0, s]."""
    limits = limits or Limits()
    yaw = yaw or YawMode()
    pts = region.points() if isinstance(region, Box) else np.asarray(region, dtype=float)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"region points must have shape (N, 3), got {pts.shape}")
    inside = np.zeros(len(pts), dtype=bool)
    for k in field_.keep_out:
        inside |= k.contains(pts)
    pts_in = pts[~inside]
    if len(pts_in) == 0:
        return Certificate(False, {}, 0.0, 0, int(inside.sum()),
                           "no point of the region lies outside the keep-out cores")
    derivs = field_.flow(pts_in, order=4)
    lims = _limit_values(limits)
    bad = ~np.all(np.isfinite(derivs), axis=(0, 2))
    if bad.any():
        p = pts_in[np.argmax(bad)]
        return Certificate(False, {}, 0.0, len(pts_in), int(inside.sum()),
                           f"field is not finite at [{', '.join(f'{c:.3g}' for c in p)}]"
                           f" ({int(bad.sum())} of {len(pts_in)} points)")
    d = demands(derivs, limits, yaw)
    worst = {}
    for k, vals in d.items():
        low = k in _LOWER
        # A non-finite demand (e.g. free fall: no attitude) counts as the worst possible.
        vals = np.where(np.isfinite(vals), vals, -np.inf if low else np.inf)
        i = int(np.argmin(vals) if low else np.argmax(vals))
        worst[k] = Worst(float(vals[i]), float(lims[k]), tuple(float(c) for c in pts_in[i]),
                         "min" if low else "max")
    violated = [k for k, w in worst.items() if not w.ok]
    reason = "; ".join(_violation(k, worst[k]) for k in violated)
    # The speed scale is useful either way: below 1 it says how much slower would fly.
    return Certificate(not violated, worst, _max_scale(derivs, limits, yaw, lims),
                       len(pts_in), int(inside.sum()), reason)


def _violation(k: str, w: Worst) -> str:
    unit, name = METRICS[k]
    v, lim = (math.degrees(w.value), math.degrees(w.limit)) if k == "tilt" else (w.value, w.limit)
    where = ", ".join(f"{c:.2f}" for c in w.point)
    verb = "exceeds" if w.bound == "max" else "is below"
    return f"{name} {v:.3g} {unit} at [{where}] {verb} {lim:.3g} {unit}"


def _max_scale(derivs, limits, yaw, lims, coarse: int = 40, iters: int = 40) -> float:
    """sup{s : feasible for all s' in [0, s]} by doubling, a scan, then bisection."""
    hi = 1.0
    while _feasible(_scaled(derivs, hi), limits, yaw, lims):
        hi *= 2.0
        if hi > 1e4:  # a field demanding nothing at any speed (V = 0)
            return math.inf
    lo = 0.0
    for s in np.linspace(0.0, hi, coarse + 1)[1:]:  # the first infeasible scale on a grid
        if not _feasible(_scaled(derivs, s), limits, yaw, lims):
            hi = float(s)
            break
        lo = float(s)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if _feasible(_scaled(derivs, mid), limits, yaw, lims):
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-6 * hi:
            break
    return lo
