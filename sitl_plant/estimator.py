"""The emulated autopilot's state estimate: IMU attitude plus fused external vision.

What is modelled (and what is not): the attitude and body rates come from the core's
IMU and attitude filter (imu.py), never the truth; the local position exists only while an
external pose is fused: it is the last fused vision position, dead-reckoned with the
inertial velocity (truth) from its measurement time (arrival minus the configured
vision delay), and it is declared invalid after the no-aiding timeout (PX4
EKF2_NOAID_TOUT). So a biased or delayed mocap feed biases the autopilot's holds
exactly as it would on the vehicle, and a lost feed ends position control.
"""
from __future__ import annotations

import math

Vec3 = tuple[float, float, float]


class VisionFusion:
    """Bookkeeping of fused external-vision samples (NED position, yaw)."""

    def __init__(self) -> None:
        self.count = 0
        self.rejected = 0
        self._pos: Vec3 | None = None
        self._t = -math.inf
        self.yaw: float | None = None

    def fuse(self, t: float, position: Vec3, yaw: float | None) -> None:
        """A sample that the profile decided to fuse, taken at time t (s, plant clock)."""
        self._pos = position
        self._t = t
        if yaw is not None:
            self.yaw = yaw
        self.count += 1

    def heading(self, t: float, timeout: float) -> tuple[float | None, float]:
        """(heading in rad, its measurement time in s) of the last fused pose: the attitude
        filter's heading reference; heading None if there is none or it is older than
        timeout s at time t."""
        if self.yaw is None or t - self._t > timeout:
            return None, math.nan
        return self.yaw, self._t

    def position(self, t: float, velocity: Vec3, timeout: float) -> Vec3 | None:
        """Local position estimate at t (NED, m), or None when not valid."""
        if self._pos is None:
            return None
        dt = t - self._t
        if dt > timeout:
            return None
        x, y, z = self._pos
        return (x + velocity[0] * dt, y + velocity[1] * dt, z + velocity[2] * dt)
