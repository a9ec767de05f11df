"""Physical description of the emulated quadrotor: one frozen config, SI units.

Defaults are those of a small research quadrotor (about 0.8 kg, 5-inch class props,
about 2:1 thrust-to-weight). Geometry follows PX4's "Quadrotor X" layout
(``ROMFS/px4fmu_common/init.d/airframes/4001_quad_x``): motor 1 front-right CCW,
2 rear-left CCW, 3 front-left CW, 4 rear-right CW. Body frame FRD.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

GRAVITY = 9.80665  # m/s^2, standard gravity (PAPER.md)


@dataclass(frozen=True)
class AirframeConfig:
    """Rigid body, rotors and aerodynamics. All SI; vectors are body FRD unless named NED.

    mass: kg. inertia: principal moments (Jxx, Jyy, Jzz), kg m^2.
    arm_length: motor distance from the centre of mass, m (motors at +-45 deg).
    motor_thrust_max: per-motor thrust at full command, N (motor_thrust_min likewise).
    thrust_curve: PX4 THR_MDL_FAC-style curve of the physical motor: thrust fraction
        = (1 - k) c + k c^2 for a command c in [0, 1].
    drag_torque_coeff: reaction torque per newton of thrust, m (yaw authority).
    motor_time_constant: first-order lag of each motor's thrust, s.
    drag_linear / drag_quadratic: body-frame translational drag, N/(m/s) and N/(m/s)^2
        per axis, applied to the air-relative velocity.
    motor_thrust_scale: each motor's thrust at a command relative to motor_thrust_max
        (manufacturing scatter of motors and props; PX4 motor order), 1.
    battery_sag: fraction of the thrust per command lost once the battery has given
        ``battery_hover_time`` seconds of hover (its voltage falling under load), 1; the
        loss grows linearly with the charge drawn, counted as thrust x time, so a vehicle
        on the ground draws nothing.
    battery_hover_time: s of hover that draw the battery down to ``battery_sag``.
    wind_ned: mean wind velocity, NED, m/s.
    turbulence_std: Dryden turbulence, 1 sigma (horizontal, vertical), m/s; (0, 0) = none.
    turbulence_length: its length scales (horizontal, vertical), m.
    turbulence_seed: seeds the gusts (see air.DrydenWind).
    platforms: the floor around it: raised flat boxes (north_min, north_max, east_min,
        east_max, height), m, height of the top above the ground plane z = 0 (a landing
        pad, a table, a stage); only their tops are modelled, not their sides.
    """

    mass: float = 0.8
    inertia: tuple[float, float, float] = (0.0045, 0.0045, 0.0080)
    arm_length: float = 0.12
    motor_thrust_max: float = 4.0
    motor_thrust_min: float = 0.0
    thrust_curve: float = 0.25
    drag_torque_coeff: float = 0.016
    motor_time_constant: float = 0.030
    drag_linear: tuple[float, float, float] = (0.10, 0.10, 0.15)
    drag_quadratic: tuple[float, float, float] = (0.02, 0.02, 0.04)
    motor_thrust_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    battery_sag: float = 0.0
    battery_hover_time: float = 300.0
    wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_std: tuple[float, float] = (0.0, 0.0)
    turbulence_length: tuple[float, float] = (2.0, 1.0)
    turbulence_seed: int = 0
    platforms: tuple[tuple[float, float, float, float, float], ...] = ()
    gravity: float = GRAVITY
    # Motor positions (x, y) in body FRD, m, and spin sign (+1 CCW seen from above, whose
    # reaction torque is +z FRD, i.e. nose right), in PX4 motor order.
    motor_layout: tuple[tuple[float, float, float], ...] = field(default=())

    def __post_init__(self) -> None:
        if self.mass <= 0 or min(self.inertia) <= 0:
            raise ValueError(f"airframe: mass {self.mass} kg and inertia {self.inertia} must be > 0")
        if not 0 <= self.motor_thrust_min < self.motor_thrust_max:
            raise ValueError("airframe: need 0 <= motor_thrust_min < motor_thrust_max, got "
                             f"{self.motor_thrust_min}, {self.motor_thrust_max} N")
        if self.motor_time_constant <= 0:
            raise ValueError(f"airframe: motor_time_constant {self.motor_time_constant} s must be > 0")
        if len(self.motor_thrust_scale) != 4 or min(self.motor_thrust_scale) <= 0:
            raise ValueError(f"airframe: motor_thrust_scale {self.motor_thrust_scale}: four "
                             "factors > 0")
        if not 0 <= self.battery_sag < 1 or self.battery_hover_time <= 0:
            raise ValueError(f"airframe: battery_sag {self.battery_sag} must be in [0, 1) and "
                             f"battery_hover_time {self.battery_hover_time} s > 0")
        if min(self.turbulence_std) < 0 or min(self.turbulence_length) <= 0:
            raise ValueError(f"airframe: turbulence_std {self.turbulence_std} m/s must be >= 0 "
                             f"and turbulence_length {self.turbulence_length} m > 0")
        if not self.motor_layout:
            d = self.arm_length / math.sqrt(2.0)
            object.__setattr__(self, "motor_layout", (
                (d, d, 1.0), (-d, -d, 1.0), (d, -d, -1.0), (-d, d, -1.0)))
        if len(self.motor_layout) != 4:
            raise ValueError("airframe: exactly four motors are modelled")
        for box in self.platforms:
            if len(box) != 5 or not (box[0] < box[1] and box[2] < box[3] and box[4] > 0):
                raise ValueError(f"platform {box}: need north_min < north_max, east_min < "
                                 "east_max and a height > 0 (m)")

    def floor_z(self, north: float, east: float) -> float:
        """The floor's NED z (m) under (north, east): the highest platform top there, else 0."""
        z = 0.0
        for n0, n1, e0, e1, h in self.platforms:
            if n0 <= north <= n1 and e0 <= east <= e1 and -h < z:
                z = -h
        return z

    @property
    def hover_thrust(self) -> float:
        """Collective normalized thrust (fraction of 4 x motor_thrust_max) that hovers, with
        a full battery: the truth, which the autopilot's parameters need not know."""
        return self.mass * self.gravity / (sum(self.motor_thrust_scale) * self.motor_thrust_max)
