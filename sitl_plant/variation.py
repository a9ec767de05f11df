"""Random vehicles: airframe, autopilot tuning, sensors and mocap drawn from ranges, seeded.

A vehicle on the floor is never the one its configuration describes: its mass and
inertia are off the nominal, its motors scatter and lag, its battery sags, its
autopilot's hover thrust and thrust curve were never identified, and its mocap's latency
is not the one its companion assumes. ``draw_vehicle(seed)`` gives one such vehicle,
reproducible from the seed; ``Ranges`` holds the ranges (uniform between the bounds),
around the nominal ``AirframeConfig()``:

=====================  ================  ====================================================
mass                   0.68 .. 0.92 kg   0.8 kg +- 15 % (payload, battery, frame)
inertia                x 0.8 .. 1.25     per axis
arm length             0.108 .. 0.132 m  0.12 m +- 10 %
motor time constant    20 .. 60 ms       small brushless motors with props, ESC included
motor thrust scatter   +- 3 %            per motor
thrust curve (truth)   0.15 .. 0.45      thrust fraction (1 - k) c + k c^2 of a command c
rotor drag             0.05 .. 0.40 1/s  body x-y linear drag per kg (the nominal 0.125)
vertical drag          0.05 .. 0.25 1/s  per kg
quadratic drag         x 0.5 .. 1.5
battery sag            7 .. 13 %         thrust per command lost over ``battery_hover_time``
hover thrust parameter true x (1 +- 15 %)
thrust curve parameter true +- 0.25
mocap latency          4 .. 12 ms        exposure to arrival (a companion assumes 5 ms)
mocap jitter           0.2 .. 2 ms       1 sigma
gyro turn-on bias      0.003 rad/s       1 sigma per axis, with the IMU's default noise
attitude gains         PX4 4 .. 9 1/s    MC_ROLL_P, MC_PITCH_P apart (an owner's tuning)
                       AP 3 .. 9 1/s     ATC_ANG_RLL_P, ATC_ANG_PIT_P apart
=====================  ================  ====================================================

The air (air.AirCase) is chosen, not drawn: its wind's direction and its gusts' seed
are drawn with the vehicle.
"""
from __future__ import annotations

import dataclasses
import math
import random
from dataclasses import dataclass

from .air import STILL_AIR, AirCase
from .airframe import AirframeConfig
from .autopilot import CoreConfig, Tuning

Range = tuple[float, float]


@dataclass(frozen=True)
class Ranges:
    """Bounds of the uniform draws (see the module docstring for units and sources)."""

    mass: Range = (0.68, 0.92)
    inertia_scale: Range = (0.8, 1.25)
    arm_length: Range = (0.108, 0.132)
    motor_time_constant: Range = (0.020, 0.060)
    motor_scatter: float = 0.03
    thrust_curve: Range = (0.15, 0.45)
    rotor_drag: Range = (0.05, 0.40)
    vertical_drag: Range = (0.05, 0.25)
    quadratic_drag_scale: Range = (0.5, 1.5)
    battery_sag: Range = (0.07, 0.13)
    hover_error: float = 0.15
    thrust_curve_error: float = 0.25
    mocap_latency: Range = (0.004, 0.012)
    mocap_jitter: Range = (0.0002, 0.002)
    gyro_bias_std: float = 0.003
    px4_attitude_gain: Range = (4.0, 9.0)
    ardupilot_attitude_gain: Range = (3.0, 9.0)


@dataclass(frozen=True)
class VehicleDraw:
    """One random vehicle: what flies (airframe), what its autopilot is and knows (core),
    and its mocap's latency and jitter (s), for whatever delivers its poses."""

    seed: int
    airframe: AirframeConfig
    core: CoreConfig
    mocap_latency: float
    mocap_jitter: float
    wind_direction: float  # rad from north, where the mean wind blows to

    def summary(self) -> dict:
        """The drawn values, JSON-ready (SI units)."""
        a, c = self.airframe, self.core
        return {"seed": self.seed, "mass_kg": a.mass, "inertia_kgm2": list(a.inertia),
                "arm_length_m": a.arm_length, "motor_time_constant_s": a.motor_time_constant,
                "motor_thrust_scale": list(a.motor_thrust_scale), "thrust_curve": a.thrust_curve,
                "drag_linear": list(a.drag_linear), "drag_quadratic": list(a.drag_quadratic),
                "battery_sag": a.battery_sag, "battery_hover_time_s": a.battery_hover_time,
                "true_hover_thrust": a.hover_thrust, "hover_error": c.tuning.hover_error,
                "thrust_curve_error": c.tuning.thrust_curve_error,
                "wind_ned": list(a.wind_ned), "turbulence_std": list(a.turbulence_std),
                "mocap_latency_s": self.mocap_latency, "mocap_jitter_s": self.mocap_jitter,
                "params": dict(c.params)}


def draw_vehicle(seed: int, ranges: Ranges = Ranges(), *, air: AirCase = STILL_AIR,
                 battery_hover_time: float = 300.0, base: AirframeConfig | None = None,
                 core: CoreConfig | None = None) -> VehicleDraw:
    """A random vehicle from ``ranges``, reproducible from ``seed``.

    air: the wind and turbulence it flies in (its direction drawn here).
    battery_hover_time: s of hover over which the drawn battery sag builds up (a flight's
    length, to see a whole battery's sag in one flight). base: the nominal airframe
    around which the draw is made (its platforms and other fields are kept); core: the
    autopilot configuration whose tuning, IMU bias and seed the draw replaces.
    """
    r = random.Random(f"vehicle {seed}")  # string seeds are stable across runs and versions
    u = r.uniform
    nominal = base or AirframeConfig()
    mass = u(*ranges.mass)
    inertia = tuple(j * u(*ranges.inertia_scale) for j in nominal.inertia)
    k_s = ranges.motor_scatter
    scale = tuple(u(1.0 - k_s, 1.0 + k_s) for _ in range(4))
    d_xy, d_z = u(*ranges.rotor_drag), u(*ranges.vertical_drag)
    quad = u(*ranges.quadratic_drag_scale)
    direction = u(-math.pi, math.pi)
    airframe = dataclasses.replace(
        nominal, mass=mass, inertia=inertia, arm_length=u(*ranges.arm_length),
        motor_layout=(), motor_time_constant=u(*ranges.motor_time_constant),
        motor_thrust_scale=scale, thrust_curve=u(*ranges.thrust_curve),
        drag_linear=(mass * d_xy, mass * d_xy, mass * d_z),
        drag_quadratic=tuple(quad * v for v in nominal.drag_quadratic),
        battery_sag=u(*ranges.battery_sag), battery_hover_time=battery_hover_time,
        wind_ned=air.wind_ned(direction), turbulence_std=air.turbulence_std,
        turbulence_length=air.turbulence_length, turbulence_seed=r.getrandbits(32))
    tuning = Tuning(u(-ranges.hover_error, ranges.hover_error),
                    u(-ranges.thrust_curve_error, ranges.thrust_curve_error))
    base_core = core or CoreConfig()
    imu = dataclasses.replace(base_core.imu, gyro_bias_std=ranges.gyro_bias_std, gyro_bias=None)
    # The tuning from a stream of its own: the airframe drawn for a seed stays the same.
    g = random.Random(f"vehicle {seed} tuning").uniform
    gains = (("MC_ROLL_P", g(*ranges.px4_attitude_gain)), ("MC_PITCH_P", g(*ranges.px4_attitude_gain)),
             ("ATC_ANG_RLL_P", g(*ranges.ardupilot_attitude_gain)),
             ("ATC_ANG_PIT_P", g(*ranges.ardupilot_attitude_gain)))
    core_cfg = dataclasses.replace(base_core, tuning=tuning, imu=imu, seed=r.getrandbits(31),
                                   params=base_core.params + gains)
    return VehicleDraw(seed, airframe, core_cfg, u(*ranges.mocap_latency),
                       u(*ranges.mocap_jitter), direction)


__all__ = ["Ranges", "VehicleDraw", "draw_vehicle"]
