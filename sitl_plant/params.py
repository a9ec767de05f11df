"""Emulated autopilot parameters: declared once with unit, range and default.

Names, meanings and defaults are the real autopilots' (PX4 ``*_params.yaml`` /
``*_params.c``, ArduPilot ``Parameters.cpp``) wherever this plant emulates the
behaviour they control; a few are set to what a mocap-flown vehicle is configured with,
and say so. Values travel over the MAVLink parameter protocol as float32 (ints too).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), default, closed range, unit, integer-ness."""

    name: str
    default: float
    minimum: float
    maximum: float
    unit: str
    is_int: bool
    description: str


def _f(name, default, lo, hi, unit, desc) -> ParamSpec:
    return ParamSpec(name, float(default), lo, hi, unit, False, desc)


def _i(name, default, lo, hi, desc) -> ParamSpec:
    return ParamSpec(name, float(default), lo, hi, "", True, desc)


def px4_params(hover_thrust: float, thrust_curve: float) -> tuple[ParamSpec, ...]:
    """PX4 parameters emulated; hover thrust and thrust curve are the vehicle's values
    (autopilot.Tuning: by default off the airframe's truth, as before tuning)."""
    return (
        _f("MPC_THR_HOVER", hover_thrust, 0.1, 0.8, "norm",
           "hover thrust, used by position hold and land"),
        _f("THR_MDL_FAC", thrust_curve, 0.0, 1.0, "", "thrust model factor of the motors"),
        _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "offboard setpoint timeout"),
        _i("COM_OBL_RC_ACT", 0, 0, 7,
           "offboard loss action: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, "
           "6 Terminate, 7 Disarm"),
        _f("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s", "auto-disarm delay after landing (<0: off)"),
        _f("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, "s", "auto-disarm if no take-off (<0: off)"),
        # The land detector (src/modules/land_detector, its parameter defaults).
        _f("MPC_THR_MIN", 0.12, 0.05, 1.0, "norm", "minimum collective thrust in auto modes"),
        _f("MPC_MANTHR_MIN", 0.08, 0.0, 1.0, "norm", "minimum collective thrust without climb-rate control"),
        _f("LNDMC_TRIG_TIME", 1.0, 0.1, 10.0, "s", "land detection time over its three stages"),
        _f("LNDMC_Z_VEL_MAX", 0.25, 0.0, 10.0, "m/s", "vertical speed below which it may be landed"),
        _f("LNDMC_XY_VEL_MAX", 1.5, 0.0, 10.0, "m/s", "horizontal speed below which it may be landed"),
        _f("LNDMC_ROT_MAX", 20.0, 0.0, 360.0, "deg/s", "roll/pitch rate below which it may be landed"),
        # PX4's default is 0 (nothing fused); a mocap vehicle is configured for
        # horizontal + vertical position + yaw (1 + 2 + 8 = 11), as the PX4 docs instruct.
        _i("EKF2_EV_CTRL", 11, 0, 15,
           "external vision aiding: 1 horiz pos, 2 vert pos, 4 velocity, 8 yaw"),
        _f("EKF2_EV_DELAY", 0.0, 0.0, 300.0, "ms", "external vision delay"),
        _f("EKF2_NOAID_TOUT", 5.0, 0.5, 10.0, "s",
           "dead-reckoning time before the position is declared invalid (s here; us in PX4)"),
        _f("MPC_LAND_SPEED", 0.7, 0.3, 2.0, "m/s", "landing descent rate"),
        _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "tilt limit in position control"),
        _f("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "roll angle gain"),
        _f("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "pitch angle gain"),
        _f("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "yaw angle gain"),
        _f("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "", "yaw priority in the attitude error"),
        _f("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "roll rate limit"),
        _f("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "pitch rate limit"),
        _f("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "yaw rate limit"),
        _i("MAV_FWDEXTSP", 1, 0, 1, "accept external setpoints"),
    )


def ardupilot_params(hover_thrust: float, thrust_curve: float) -> tuple[ParamSpec, ...]:
    """ArduCopter parameters emulated (defaults of Copter 4.5+; hover throttle and thrust
    curve the vehicle's values, as for PX4)."""
    return (
        _f("MOT_THST_HOVER", hover_thrust, 0.125, 0.6875, "norm", "hover throttle"),
        _f("MOT_THST_EXPO", thrust_curve, -1.0, 1.0, "", "thrust curve exponent"),
        _i("GUID_OPTIONS", 0, 0, 255,
           "guided options: bit 3 (8) = SET_ATTITUDE_TARGET thrust is thrust, not climb rate"),
        _f("GUID_TIMEOUT", 3.0, 0.1, 5.0, "s", "guided attitude/rate target timeout"),
        _f("WPNAV_SPEED_UP", 250.0, 10.0, 1000.0, "cm/s", "climb speed"),
        _f("WPNAV_SPEED_DN", 150.0, 10.0, 500.0, "cm/s", "descent speed"),
        _f("LAND_SPEED", 50.0, 30.0, 200.0, "cm/s", "final landing speed"),
        _f("DISARM_DELAY", 10.0, 0.0, 127.0, "s", "auto-disarm delay when landed"),
        _f("ANGLE_MAX", 3000.0, 1000.0, 8000.0, "cdeg", "tilt limit"),
        _f("ATC_ANG_RLL_P", 4.5, 0.0, 12.0, "1/s", "roll angle gain"),
        _f("ATC_ANG_PIT_P", 4.5, 0.0, 12.0, "1/s", "pitch angle gain"),
        _f("ATC_ANG_YAW_P", 4.5, 0.0, 12.0, "1/s", "yaw angle gain"),
        _i("VISO_TYPE", 1, 0, 3, "visual odometry source (1 MAVLink)"),
        _i("EK3_SRC1_POSXY", 6, 0, 6, "position source (6 ExternalNav)"),
        _f("VISO_DELAY_MS", 10.0, 0.0, 250.0, "ms", "visual odometry delay"),
    )


class ParamStore:
    """Current values of a declared parameter set. Rejects unknown names, NaN, out of range."""

    def __init__(self, specs: tuple[ParamSpec, ...]) -> None:
        self.specs = {s.name: s for s in specs}
        self.names = tuple(s.name for s in specs)  # stable order = PARAM_VALUE index
        self._values = {s.name: s.default for s in specs}

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def index(self, name: str) -> int:
        return self.names.index(name)

    def set(self, name: str, value: float) -> str | None:
        """Set name = value; returns None on success, else why it was refused."""
        spec = self.specs.get(name)
        if spec is None:
            return f"unknown parameter {name!r}"
        value = float(value)
        if not math.isfinite(value):
            return f"{name}: value {value} is not finite; keeping {self._values[name]:g}"
        if spec.is_int:
            value = float(round(value))
        if not spec.minimum <= value <= spec.maximum:
            return (f"{name}: {value:g} outside [{spec.minimum:g}, {spec.maximum:g}]; "
                    f"keeping {self._values[name]:g}")
        self._values[name] = value
        return None
