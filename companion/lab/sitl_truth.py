"""A millimetre ground truth from what a SITL autopilot reports of its simulator.

Neither SITL gives its simulator's state at the precision a centimetre goal needs:

* PX4 SIH's HIL_STATE_QUATERNION (mavlink ``streams/HIL_STATE_QUATERNION.hpp``) puts the
  ground-truth latitude and longitude (double degrees) into int32 1e-7 deg, the altitude
  (float m) into int32 mm and the local velocity (float m/s) into int16 cm/s, each by a
  C conversion, which truncates toward zero; its "accelerations" are the local
  acceleration in m/s^2 truncated to an int16 (no mG scaling), which is no use.
* ArduPilot's SIM_STATE (``SITL::SIM::sim_state_send``) carries ``lat_int``/``lon_int``
  as int32 1e-7 deg from the simulator's Location, itself an int32 that the aircraft
  model (``SIM_Aircraft.cpp::update_position``) offsets from an origin moved to the
  vehicle once a second, by a truncated offset; its altitude is that Location's int32
  cm; its velocities ``vn``/``ve``/``vd`` are the model's floats.

One degree-e-7 is 1.11 cm north and 0.75 cm east at Zurich's 47.4 deg. Position and
velocity are fused per NED axis by a Kalman filter over (position, velocity,
acceleration) driven by white jerk, with each report's quantization as its noise (a
uniform step q has sigma q/sqrt(12)) after the truncation's mean is put back: the
velocity integrates smoothly, the positions pin it down over a few seconds.
``TruthFilter`` runs forward (what the harness's mocap serves in real time);
``smooth`` adds the Rauch-Tung-Striebel backward pass (what figures are taken on).
``tests/test_sitl_truth.py`` checks both on the bundled plant's exact truth put through
the same conversions.

Frames: NED metres about a reference point (the first report), as the SITL's own
projection makes them (PX4: ``MapProjection::project``, azimuthal equidistant on a
6,371,000 m sphere; ArduPilot: ``Location::offset``, LATLON_TO_M per 1e-7 deg scaled by
cos(latitude) east).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Report", "Projection", "Quantization", "PX4_QUANT", "ARDUPILOT_QUANT",
           "TruthFilter", "smooth", "from_hil_state", "from_sim_state", "JERK_PSD"]

PX4_EARTH_RADIUS = 6_371_000.0  # m: PX4 CONSTANTS_RADIUS_OF_EARTH (lib/geo)
AP_LATLON_TO_M = 0.011131884502145034  # m per 1e-7 deg: ArduPilot LOCATION_SCALING_FACTOR
# m^2/s^5: the white jerk's spectral density. The limit cycle's jerk is v w^2 ~ 2.7 m/s^3
# at 1.4 m/s on a 1 m circle; take-off and entry are harsher. The value trades the
# velocity's quantization (PX4: 1 cm/s) against following a jerk.
JERK_PSD = 40.0


@dataclass(frozen=True)
class Report:
    """One ground-truth report, decoded but not yet projected: lat/lon (int 1e-7 deg),
    alt (m AMSL, as reported), v (m/s NED as reported), q ([w, x, y, z] body-to-NED),
    rates (rad/s body FRD)."""

    lat_e7: int
    lon_e7: int
    alt: float
    v: tuple[float, float, float]
    q: tuple[float, float, float, float]
    rates: tuple[float, float, float]


@dataclass(frozen=True)
class Quantization:
    """How a SITL turns its state into a report. Steps (m or m/s) of the altitude and the
    velocity (0: exact float); truncated: C's toward-zero conversion (its mean error is
    half a step toward zero) rather than a moved origin's (either side)."""

    name: str
    alt_step: float
    vel_step: float
    latlon_truncated: bool

    def position_sigma(self, projection: "Projection") -> np.ndarray:
        """1-sigma (m) of a reported NED position after dequantize(): a uniform step is
        q/sqrt(12); ArduPilot's moved origin leaves the step's error on either side, a
        uniform of width 2q (sigma q/sqrt(3))."""
        n, e = projection.step
        k = 1.0 / math.sqrt(12.0) if self.latlon_truncated else 1.0 / math.sqrt(3.0)
        return np.array([n * k, e * k, self.alt_step / math.sqrt(12.0)])

    def velocity_sigma(self) -> np.ndarray:
        s = self.vel_step / math.sqrt(12.0) if self.vel_step else 1e-4  # float: ~exact
        return np.full(3, s)


PX4_QUANT = Quantization("px4", alt_step=1e-3, vel_step=0.01, latlon_truncated=True)
ARDUPILOT_QUANT = Quantization("ardupilot", alt_step=0.01, vel_step=0.0, latlon_truncated=False)


class Projection:
    """lat/lon (1e-7 deg) and altitude to NED metres about a reference report, as the
    autopilot's simulator projects them (see the module docstring)."""

    def __init__(self, kind: str, ref_lat_e7: int, ref_lon_e7: int, ref_alt: float) -> None:
        if kind not in ("px4", "ardupilot"):
            raise ValueError(f"projection {kind!r}: px4 or ardupilot")
        self.kind, self.ref_alt = kind, ref_alt
        self._lat0 = math.radians(ref_lat_e7 * 1e-7)
        self._lon0 = math.radians(ref_lon_e7 * 1e-7)
        self._ref = (ref_lat_e7, ref_lon_e7)
        r = PX4_EARTH_RADIUS * math.radians(1e-7) if kind == "px4" else AP_LATLON_TO_M
        self.step = (r, r * math.cos(self._lat0))  # m per 1e-7 deg: north, east

    def ned(self, lat_e7: float, lon_e7: float, alt: float) -> tuple[float, float, float]:
        down = self.ref_alt - alt
        if self.kind == "ardupilot":
            return ((lat_e7 - self._ref[0]) * self.step[0],
                    (lon_e7 - self._ref[1]) * self.step[1], down)
        # PX4 MapProjection::project: azimuthal equidistant about the reference.
        lat, dlon = math.radians(lat_e7 * 1e-7), math.radians(lon_e7 * 1e-7) - self._lon0
        s0, c0, s, c = math.sin(self._lat0), math.cos(self._lat0), math.sin(lat), math.cos(lat)
        cd = math.cos(dlon)
        arg = min(max(s0 * s + c0 * c * cd, -1.0), 1.0)
        ang = math.acos(arg)
        k = 1.0 if abs(ang) < 1e-12 else ang / math.sin(ang)
        return (k * (c0 * s - s0 * c * cd) * PX4_EARTH_RADIUS,
                k * c * math.sin(dlon) * PX4_EARTH_RADIUS, down)

    def geodetic(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """The inverse (lat, lon in unquantized 1e-7 deg; alt m): for building test data."""
        if self.kind == "ardupilot":
            return (self._ref[0] + north / self.step[0], self._ref[1] + east / self.step[1],
                    self.ref_alt - down)
        # PX4 MapProjection::reproject.
        x, y = north / PX4_EARTH_RADIUS, east / PX4_EARTH_RADIUS
        c = math.hypot(x, y)
        s0, c0 = math.sin(self._lat0), math.cos(self._lat0)
        if c < 1e-15:
            lat, lon = self._lat0, self._lon0
        else:
            sc, cc = math.sin(c), math.cos(c)
            lat = math.asin(cc * s0 + x * sc * c0 / c)
            lon = self._lon0 + math.atan2(y * sc, c * c0 * cc - x * s0 * sc)
        return math.degrees(lat) * 1e7, math.degrees(lon) * 1e7, self.ref_alt - down


def _untruncate(v: float, step: float) -> float:
    """The mean of what C's toward-zero conversion to ``step`` units maps to ``v``."""
    if v > 0.0:
        return v + 0.5 * step
    if v < 0.0:
        return v - 0.5 * step
    return 0.0  # (-step, step): centred already


def dequantize(lat_e7: int, lon_e7: int, alt: float, v, projection: Projection,
               quant: Quantization) -> tuple[np.ndarray, np.ndarray]:
    """(position m NED, velocity m/s NED) of a report's fields (Report), the
    truncations' means put back."""
    lat, lon = float(lat_e7), float(lon_e7)
    if quant.latlon_truncated:
        lat, lon = _untruncate(lat, 1.0), _untruncate(lon, 1.0)
    if quant.alt_step:
        # PX4's mm and ArduPilot's cm of a positive altitude are both floors.
        alt = _untruncate(alt, quant.alt_step)
    p = np.array(projection.ned(lat, lon, alt))
    v = np.array(v, dtype=float)
    if quant.vel_step:
        v = np.array([_untruncate(x, quant.vel_step) for x in v])
    return p, v


def _model(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of the white-jerk model over dt (s) for one axis: state (p, v, a)."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    d2, d3, d4, d5 = dt ** 2, dt ** 3, dt ** 4, dt ** 5
    Q = q * np.array([[d5 / 20, d4 / 8, d3 / 6], [d4 / 8, d3 / 3, d2 / 2], [d3 / 6, d2 / 2, dt]])
    return F, Q


_H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class TruthFilter:
    """The forward filter: ``update(t, p, v)`` with each dequantized report (p, v NED);
    ``x`` (3 axes x (p, v, a)) and ``predict_to(t)``. The three axes are three filters of
    one model stacked (north, east and down are quantized differently)."""

    def __init__(self, sigma_p: np.ndarray, sigma_v: np.ndarray, q: float = JERK_PSD) -> None:
        self.q = q
        self.R = np.zeros((3, 2, 2))
        self.R[:, 0, 0], self.R[:, 1, 1] = np.square(sigma_p), np.square(sigma_v)
        self.t: float | None = None
        self.x = np.zeros((3, 3))
        self.P = np.zeros((3, 3, 3))
        # For smooth(): (t, x, P) after each update and (x, P) predicted before it.
        self.history: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def update(self, t: float, p: np.ndarray, v: np.ndarray, keep: bool = False) -> None:
        if self.t is None:
            self.x[:, 0], self.x[:, 1], self.x[:, 2] = p, v, 0.0
            self.P[:] = 0.0
            self.P[:, 0, 0], self.P[:, 1, 1], self.P[:, 2, 2] = self.R[:, 0, 0], self.R[:, 1, 1], 1.0
            xp, Pp = self.x.copy(), self.P.copy()
        else:
            F, Q = _model(max(t - self.t, 1e-6), self.q)
            xp = self.x @ F.T
            Pp = F @ self.P @ F.T + Q
            S = _H @ Pp @ _H.T + self.R
            K = Pp @ _H.T @ np.linalg.inv(S)  # (3, 3, 2)
            y = np.stack([p, v], 1) - xp @ _H.T
            self.x = xp + np.einsum("aij,aj->ai", K, y)
            self.P = (np.eye(3) - K @ _H) @ Pp
        self.t = t
        if keep:
            self.history.append((t, self.x, self.P, xp, Pp))

    def predict_to(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) NED extrapolated to t (s, the updates' clock)."""
        dt = t - (self.t if self.t is not None else t)
        x = self.x
        return (x[:, 0] + x[:, 1] * dt + 0.5 * x[:, 2] * dt * dt, x[:, 1] + x[:, 2] * dt)


def smooth(t: np.ndarray, p: np.ndarray, v: np.ndarray, sigma_p: np.ndarray,
           sigma_v: np.ndarray, q: float = JERK_PSD) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoothed (position, velocity) NED at the report times t (s),
    from the dequantized positions p and velocities v (N x 3 each)."""
    f = TruthFilter(sigma_p, sigma_v, q)
    for k in range(len(t)):
        f.update(float(t[k]), p[k], v[k], keep=True)
    n = len(f.history)
    if not n:
        return np.empty((0, 3)), np.empty((0, 3))
    xs = np.empty((n, 3, 3))
    xs[-1], Ps = f.history[-1][1], f.history[-1][2]
    for k in range(n - 2, -1, -1):
        tk, xk, Pk, _, _ = f.history[k]
        t1, _, _, xp1, Pp1 = f.history[k + 1]
        F, _ = _model(max(t1 - tk, 1e-6), q)
        C = Pk @ F.T @ np.linalg.inv(Pp1)
        xs[k] = xk + np.einsum("aij,aj->ai", C, xs[k + 1] - xp1)
        Ps = Pk + C @ (Ps - Pp1) @ np.transpose(C, (0, 2, 1))
    return xs[:, :, 0], xs[:, :, 1]


def from_hil_state(m) -> Report:
    """A Report from a pymavlink HIL_STATE_QUATERNION (PX4: velocities in cm/s, alt mm)."""
    return Report(int(m.lat), int(m.lon), m.alt * 1e-3,
                  (m.vx * 0.01, m.vy * 0.01, m.vz * 0.01), tuple(m.attitude_quaternion),
                  (m.rollspeed, m.pitchspeed, m.yawspeed))


def from_sim_state(m) -> Report:
    """A Report from a pymavlink SIM_STATE (ArduPilot: lat_int/lon_int, float velocities)."""
    return Report(int(m.lat_int), int(m.lon_int), float(m.alt), (m.vn, m.ve, m.vd),
                  (m.q1, m.q2, m.q3, m.q4), (m.xgyro, m.ygyro, m.zgyro))
