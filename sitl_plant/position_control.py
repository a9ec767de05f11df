"""Outer loops the emulated autopilots run themselves: hold, land, take-off, climb rate.

Cascade as PX4's ``mc_pos_control`` (``PositionControl.cpp``): P on position to a
velocity setpoint, PID on velocity to an acceleration setpoint, acceleration to a thrust
vector through the hover thrust, thrust vector + yaw to an attitude
(``ControlMath::bodyzToAttitude``), tilt limited. ArduPilot's AC_PosControl has the
same structure. Runs at the outer-loop rate (50 Hz), so numpy and fields.rotation are
affordable here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fields.rotation import matrix_to_quat

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
NAN = float("nan")


@dataclass(frozen=True)
class PositionGains:
    """PX4 defaults: MPC_XY_P, MPC_Z_P (1/s); MPC_XY_VEL_{P,I,D}_ACC, MPC_Z_VEL_{P,I,D}_ACC;
    velocity limits MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP / _DN (m/s)."""

    xy_p: float = 0.95
    z_p: float = 1.0
    xy_vel_p: float = 1.8
    xy_vel_i: float = 0.4
    xy_vel_d: float = 0.2
    z_vel_p: float = 4.0
    z_vel_i: float = 2.0
    xy_vel_max: float = 5.0
    z_vel_max_up: float = 3.0
    z_vel_max_dn: float = 1.5


class PositionController:
    """Position/velocity setpoints (NED) -> attitude quaternion + collective thrust."""

    def __init__(self, gravity: float, gains: PositionGains | None = None) -> None:
        self.g = gravity
        self.gains = gains or PositionGains()
        self.reset()

    def reset(self) -> None:
        self._int = np.zeros(3)
        self._prev_vel = None

    def update(self, dt: float, position: Vec3, velocity: Vec3, position_sp: Vec3,
               velocity_ff: Vec3, yaw_sp: float, hover_thrust: float,
               tilt_max: float) -> tuple[Quat, float]:
        """One outer-loop step. position_sp components that are NaN leave that axis in pure
        velocity control at velocity_ff (m/s, NED). Returns (q_sp, thrust normalized)."""
        gn = self.gains
        p = np.asarray(position, float)
        v = np.asarray(velocity, float)
        psp = np.asarray(position_sp, float)
        vsp = np.asarray(velocity_ff, float).copy()
        kp = np.array([gn.xy_p, gn.xy_p, gn.z_p])
        held = np.isfinite(psp)
        vsp[held] += kp[held] * (psp[held] - p[held])
        vxy = math.hypot(vsp[0], vsp[1])
        if vxy > gn.xy_vel_max:
            vsp[:2] *= gn.xy_vel_max / vxy
        vsp[2] = min(gn.z_vel_max_dn, max(-gn.z_vel_max_up, vsp[2]))
        err = vsp - v
        acc_d = np.zeros(3) if self._prev_vel is None else (v - self._prev_vel) / dt
        self._prev_vel = v
        kvp = np.array([gn.xy_vel_p, gn.xy_vel_p, gn.z_vel_p])
        kvi = np.array([gn.xy_vel_i, gn.xy_vel_i, gn.z_vel_i])
        kvd = np.array([gn.xy_vel_d, gn.xy_vel_d, 0.0])
        acc = kvp * err + self._int - kvd * acc_d
        # Integrate with a clamp (PX4 limits the integral to keep thrust bounded).
        self._int = np.clip(self._int + kvi * err * dt, -3.0, 3.0)
        return self.attitude_from_acceleration(acc, yaw_sp, hover_thrust, tilt_max)

    def attitude_from_acceleration(self, acc: np.ndarray, yaw: float, hover_thrust: float,
                                   tilt_max: float) -> tuple[Quat, float]:
        """Desired NED acceleration (m/s^2) -> (q_sp, collective thrust), tilt <= tilt_max rad."""
        # Thrust vector (normalized units, NED): a = g e3 + thrust_vec * g / hover.
        t = (np.asarray(acc, float) - np.array([0.0, 0.0, self.g])) * (hover_thrust / self.g)
        if t[2] > -0.1 * hover_thrust:
            t[2] = -0.1 * hover_thrust  # always keep some upward thrust to stay controllable
        txy = math.hypot(t[0], t[1])
        lim = -t[2] * math.tan(tilt_max)
        if txy > lim:
            t[:2] *= lim / txy
        thrust = float(np.linalg.norm(t))
        return self.attitude_from_body_z(-t / thrust, yaw), min(1.0, thrust)

    @staticmethod
    def attitude_from_body_z(body_z: np.ndarray, yaw: float) -> Quat:
        """PX4 ControlMath::bodyzToAttitude: attitude whose z axis is body_z, heading yaw."""
        y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        bx = np.cross(y_c, body_z)
        if body_z[2] < 0:
            bx = -bx  # keep the nose forward when inverted
        bx /= np.linalg.norm(bx)
        by = np.cross(body_z, bx)
        q = matrix_to_quat(np.column_stack([bx, by, body_z]))
        return tuple(float(v) for v in q)

    def climb_thrust(self, dt: float, velocity_z: float, climb_rate_sp: float,
                     hover_thrust: float, tilt_cos: float) -> float:
        """Collective thrust tracking a climb rate (m/s up), tilt-compensated (ArduPilot
        angle boost / PX4 altitude mode): vertical velocity PI around the hover thrust."""
        gn = self.gains
        err = -climb_rate_sp - velocity_z
        self._int[2] = min(3.0, max(-3.0, self._int[2] + gn.z_vel_i * err * dt))
        acc_z = gn.z_vel_p * err + self._int[2]
        thrust = hover_thrust * (1.0 - acc_z / self.g) / max(tilt_cos, 0.5)
        return min(1.0, max(0.0, thrust))
