"""Rigid-body quadrotor physics: four lagged rotors, body drag, wind, ground contact.

Model (PAPER.md, NED world, FRD body, q = [w, x, y, z] body-to-NED):

    m v_dot  = m g e3 + R (f_drag(R^T (v - wind)) - F e3)
    J w_dot  = tau - w x J w
    q_dot    = 1/2 q (x) [0, w]
    T_i_dot  = (T_i_cmd - T_i) / tau_motor
    T_i_cmd  = s_i k_bat T_max ((1 - k) c_i + k c_i^2)

with s_i each motor's thrust scatter, k_bat = 1 - sag min(1, charge / capacity) the
battery's sag (charge drawn counted as thrust x time over the weight, i.e. in seconds
of hover) and wind the mean wind plus Dryden turbulence (air.py) updated every 10 ms.

Integration (second order, one derivative evaluation per step): two-step
Adams-Bashforth for v and w, second-order Taylor for p, and for q the exact quaternion
exponential of the midpoint body rate, so q stays on the unit sphere up to rounding
without renormalisation. The motor lag is integrated exactly for a zero-order-held
command. The multistep history restarts (one Euler-like step) after a change of dt, a
placement or a ground contact. Measured in tests/test_plant_physics.py against a
DOP853 reference: global error order 2.00 in dt (1e-4 max-norm after 2 s of tumbling
at 1 kHz), |q| drift 1e-14 after 60 s.

The step is written with scalar Python floats: for a state of 17 numbers, numpy's
per-call overhead (several microseconds per call, e.g. 40 us for one
fields.rotation.quat_multiply) would dominate, and the lockstep goal is 60 s of flight
at 1 kHz in under half a second of CPU.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from fields.rotation import euler_to_quat, quat_to_euler

from .air import DrydenWind
from .airframe import AirframeConfig

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

# Below this altitude (m above ground, i.e. z > -eps) with weight exceeding lift the
# vehicle rests on its landing gear.
_GROUND_EPS = 1e-4


@dataclass(frozen=True)
class TruthState:
    """Ground truth of one vehicle at time ``t`` (s since the plant started).

    position/velocity NED (m, m/s); q body-to-NED [w, x, y, z]; rates body FRD (rad/s);
    accel_ned: kinematic acceleration over the last step, NED (m/s^2);
    motor_thrusts: per-motor thrust, N, PX4 motor order; landed: resting on the ground.
    """

    t: float
    position: Vec3
    velocity: Vec3
    q: Quat
    rates: Vec3
    accel_ned: Vec3
    motor_thrusts: tuple[float, float, float, float]
    landed: bool


def _exp_step(qw: float, qx: float, qy: float, qz: float,
              wx: float, wy: float, wz: float, h: float) -> Quat:
    """q (x) exp([0, w] h / 2): rotate q by body rate w (rad/s) held for h seconds."""
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    a = 0.5 * n * h
    if a < 1e-9:
        c, s = 1.0, 0.5 * h  # sin(a)/n -> h/2
    else:
        c, s = math.cos(a), math.sin(a) / n
    ex, ey, ez = wx * s, wy * s, wz * s
    return (qw * c - qx * ex - qy * ey - qz * ez,
            qw * ex + qx * c + qy * ez - qz * ey,
            qw * ey - qx * ez + qy * c + qz * ex,
            qw * ez + qx * ey - qy * ex + qz * c)


class QuadrotorPhysics:
    """Steppable rigid-body plant. Inputs: per-motor commands in [0, 1] (zero-order hold).

    ``step(dt)`` advances by dt seconds (dt <= 2 ms recommended; tests run 1 kHz).
    """

    __slots__ = ("cfg", "t", "px", "py", "pz", "vx", "vy", "vz", "qw", "qx", "qy", "qz",
                 "wx", "wy", "wz", "thrust", "commands", "landed", "accel", "charge", "placements",
                 "_prev", "_prev_dt", "_lag_dt", "_lag_e", "_geom", "_inv_m", "_j", "_drag", "_wind",
                 "_tmax", "_sag", "_inv_cap", "_gusts", "_gust_next")

    def __init__(self, cfg: AirframeConfig | None = None, position: Vec3 = (0.0, 0.0, 0.0),
                 yaw: float = 0.0) -> None:
        self.cfg = cfg or AirframeConfig()
        c = self.cfg
        self.t = 0.0
        self.px, self.py, self.pz = (float(v) for v in position)
        self.vx = self.vy = self.vz = 0.0
        self.qw, self.qx, self.qy, self.qz = (float(v) for v in euler_to_quat(0.0, 0.0, yaw))
        self.wx = self.wy = self.wz = 0.0
        self.thrust = (0.0, 0.0, 0.0, 0.0)
        self.commands = (0.0, 0.0, 0.0, 0.0)
        floor = c.floor_z(self.px, self.py)
        self.landed = self.pz >= floor - _GROUND_EPS
        if self.landed:
            self.pz = floor
        self.accel = (0.0, 0.0, 0.0)
        self._lag_dt = -1.0
        self._prev = None  # last step's derivatives (multistep history)
        self._prev_dt = 0.0
        self._lag_e = 0.0
        # Per motor: roll-torque arm (-y), pitch-torque arm (+x), yaw torque per newton.
        self._geom = tuple((-y, x, s * c.drag_torque_coeff) for x, y, s in c.motor_layout)
        self._inv_m = 1.0 / c.mass
        self._j = tuple(float(v) for v in c.inertia)
        self._drag = tuple(float(v) for v in c.drag_linear + c.drag_quadratic)
        self._wind = tuple(float(v) for v in c.wind_ned)
        self._tmax = tuple(c.motor_thrust_max * k for k in c.motor_thrust_scale)
        self._sag = c.battery_sag
        self._inv_cap = 1.0 / (c.battery_hover_time * c.mass * c.gravity)  # 1/(N s)
        self.charge = 0.0  # N s of thrust drawn from the battery
        self.placements = 0  # counts set_state: the vehicle moved by a scenario, not by physics
        self._gusts = (DrydenWind(c.wind_ned, c.turbulence_std, c.turbulence_length,
                                  c.turbulence_seed) if max(c.turbulence_std) > 0 else None)
        self._gust_next = self.t

    # -- inputs --------------------------------------------------------------------------
    def set_motor_commands(self, commands: tuple[float, float, float, float]) -> None:
        """Per-motor commands in [0, 1] (PX4 actuator outputs); NaN or out of range clipped."""
        self.commands = tuple(min(1.0, max(0.0, v)) if v == v else 0.0 for v in commands)

    def set_state(self, position: Vec3, velocity: Vec3 = (0.0, 0.0, 0.0),
                  q: Quat = (1.0, 0.0, 0.0, 0.0), rates: Vec3 = (0.0, 0.0, 0.0),
                  motor_thrusts: tuple[float, ...] | None = None) -> None:
        """Place the vehicle (tests, scenario set-up). q is normalised here."""
        self.px, self.py, self.pz = (float(v) for v in position)
        self.vx, self.vy, self.vz = (float(v) for v in velocity)
        n = math.sqrt(sum(v * v for v in q))
        self.qw, self.qx, self.qy, self.qz = (float(v) / n for v in q)
        self.wx, self.wy, self.wz = (float(v) for v in rates)
        if motor_thrusts is not None:
            self.thrust = tuple(float(v) for v in motor_thrusts)
        self.landed = False
        self._prev = None
        self.placements += 1

    @property
    def wind(self) -> Vec3:
        """The wind now (mean plus turbulence), NED, m/s."""
        return self._wind

    @property
    def battery_factor(self) -> float:
        """Thrust per command now relative to a full battery (1 = no sag yet)."""
        return 1.0 - self._sag * min(1.0, self.charge * self._inv_cap)

    # -- dynamics ------------------------------------------------------------------------
    def _deriv(self, vx: float, vy: float, vz: float, qw: float, qx: float, qy: float,
               qz: float, wx: float, wy: float, wz: float, f: float, tx: float, ty: float,
               tz: float) -> tuple[float, float, float, float, float, float]:
        """(a_ned, w_dot_body) for total thrust f (N) and body torques (N m)."""
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wxq, wyq, wzq = qw * qx, qw * qy, qw * qz
        r11, r12, r13 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - wzq), 2.0 * (xz + wyq)
        r21, r22, r23 = 2.0 * (xy + wzq), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wxq)
        r31, r32, r33 = 2.0 * (xz - wyq), 2.0 * (yz + wxq), 1.0 - 2.0 * (xx + yy)
        wnx, wny, wnz = self._wind
        ux, uy, uz = vx - wnx, vy - wny, vz - wnz
        bx = r11 * ux + r21 * uy + r31 * uz
        by = r12 * ux + r22 * uy + r32 * uz
        bz = r13 * ux + r23 * uy + r33 * uz
        l1, l2, l3, k1, k2, k3 = self._drag
        fx = -(l1 + k1 * abs(bx)) * bx
        fy = -(l2 + k2 * abs(by)) * by
        fz = -(l3 + k3 * abs(bz)) * bz - f
        im = self._inv_m
        jx, jy, jz = self._j
        return ((r11 * fx + r12 * fy + r13 * fz) * im,
                (r21 * fx + r22 * fy + r23 * fz) * im,
                (r31 * fx + r32 * fy + r33 * fz) * im + self.cfg.gravity,
                (tx - (jz - jy) * wy * wz) / jx,
                (ty - (jx - jz) * wz * wx) / jy,
                (tz - (jy - jx) * wx * wy) / jz)

    def step(self, dt: float) -> None:
        """Advance the state by dt seconds under the current motor commands."""
        cfg = self.cfg
        if dt != self._lag_dt:
            tau = cfg.motor_time_constant
            self._lag_dt, self._lag_e = dt, math.exp(-dt / tau)
        e = self._lag_e
        tmin, k = cfg.motor_thrust_min, cfg.thrust_curve
        s1, s2, s3, s4 = self._tmax
        if self._sag:
            b = self.battery_factor
            s1, s2, s3, s4 = s1 * b, s2 * b, s3 * b, s4 * b
        gusts = self._gusts
        if gusts is not None and self.t >= self._gust_next - 1e-9:
            self._wind = gusts.sample()
            self._gust_next += gusts.dt
        c1, c2, c3, c4 = self.commands
        # Commanded thrust through the motor's thrust curve (held over the step); commands
        # are in [0, 1] and the curve is monotonic, so only the lower limit can bind.
        g1 = s1 * ((1.0 - k) * c1 + k * c1 * c1)
        g2 = s2 * ((1.0 - k) * c2 + k * c2 * c2)
        g3 = s3 * ((1.0 - k) * c3 + k * c3 * c3)
        g4 = s4 * ((1.0 - k) * c4 + k * c4 * c4)
        if tmin > 0.0:
            g1, g2, g3, g4 = (g if g > tmin else tmin for g in (g1, g2, g3, g4))
        # Forces at the start of the step (what the multistep formula needs); the lag itself
        # is integrated exactly over the step.
        m1, m2, m3, m4 = t1, t2, t3, t4 = self.thrust
        self.thrust = (g1 + (t1 - g1) * e, g2 + (t2 - g2) * e, g3 + (t3 - g3) * e, g4 + (t4 - g4) * e)
        (x1, y1, z1), (x2, y2, z2), (x3, y3, z3), (x4, y4, z4) = self._geom
        f = m1 + m2 + m3 + m4
        self.charge += f * dt
        tx = x1 * m1 + x2 * m2 + x3 * m3 + x4 * m4
        ty = y1 * m1 + y2 * m2 + y3 * m3 + y4 * m4
        tz = z1 * m1 + z2 * m2 + z3 * m3 + z4 * m4

        vx, vy, vz = self.vx, self.vy, self.vz
        qw, qx, qy, qz = self.qw, self.qx, self.qy, self.qz
        wx, wy, wz = self.wx, self.wy, self.wz
        if self.landed:
            # Resting on the gear: lift-off only once lift exceeds weight (the ground takes
            # the rest); while resting, nothing moves.
            r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
            if f * r33 <= cfg.mass * cfg.gravity:
                self._prev = None
                self.t += dt
                self.accel = (0.0, 0.0, 0.0)
                return
            self.landed = False

        # One derivative evaluation per step: second-order Adams-Bashforth for v and w,
        # second-order Taylor for p, and the exact exponential of the midpoint body rate
        # for q. (The explicit midpoint rule, also second order, costs twice as much.)
        ax, ay, az, bx, by, bz = self._deriv(vx, vy, vz, qw, qx, qy, qz, wx, wy, wz,
                                             f, tx, ty, tz)
        prev = self._prev
        if prev is None or self._prev_dt != dt:
            pax, pay, paz, pbx, pby, pbz = ax, ay, az, bx, by, bz  # restart: Euler-like
        else:
            pax, pay, paz, pbx, pby, pbz = prev
        self._prev, self._prev_dt = (ax, ay, az, bx, by, bz), dt
        hh = 0.5 * dt * dt
        self.px += dt * vx + hh * ax
        self.py += dt * vy + hh * ay
        self.pz += dt * vz + hh * az
        h1, h0 = 1.5 * dt, 0.5 * dt
        self.vx, self.vy, self.vz = (vx + h1 * ax - h0 * pax, vy + h1 * ay - h0 * pay,
                                     vz + h1 * az - h0 * paz)
        self.wx, self.wy, self.wz = (wx + h1 * bx - h0 * pbx, wy + h1 * by - h0 * pby,
                                     wz + h1 * bz - h0 * pbz)
        self.qw, self.qx, self.qy, self.qz = _exp_step(
            qw, qx, qy, qz, wx + h0 * bx, wy + h0 * by, wz + h0 * bz, dt)
        self.accel = (ax, ay, az)
        self.t += dt
        floor = cfg.floor_z(self.px, self.py) if cfg.platforms else 0.0
        if self.pz > floor - _GROUND_EPS:
            self._ground_contact(f, floor)

    def _ground_contact(self, f: float, floor: float) -> None:
        """Inelastic contact with the floor at NED z = floor: no sinking, settle when lift
        < weight."""
        cfg = self.cfg
        if self.pz > floor:
            self.pz = floor
            if self.vz > 0.0:
                self.vz = 0.0
        r33 = 1.0 - 2.0 * (self.qx * self.qx + self.qy * self.qy)
        if f * r33 <= cfg.mass * cfg.gravity and self.vz >= 0.0:
            # Touch-down: the gear levels the airframe (keeping heading) and friction stops it.
            self.pz = floor
            self.vx = self.vy = self.vz = 0.0
            self.wx = self.wy = self.wz = 0.0
            psi = float(quat_to_euler((self.qw, self.qx, self.qy, self.qz))[2])
            self.qw, self.qx, self.qy, self.qz = (float(v) for v in euler_to_quat(0.0, 0.0, psi))
            self.accel = (0.0, 0.0, 0.0)
            self.landed = True
            self._prev = None

    # -- outputs -------------------------------------------------------------------------
    def truth(self) -> TruthState:
        return TruthState(self.t, (self.px, self.py, self.pz), (self.vx, self.vy, self.vz),
                          (self.qw, self.qx, self.qy, self.qz), (self.wx, self.wy, self.wz),
                          self.accel, self.thrust, self.landed)
