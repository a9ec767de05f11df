"""Typed values that cross the boundary between the autopilot core and its shells.

The MAVLink shell decodes bytes into these and encodes the core's outputs from them; a
lockstep simulation hands them to the core directly. Frames and units are MAVLink's:
NED local frame, FRD body, q = [w, x, y, z] body-to-NED, SI units, time in s unless the
field name says otherwise.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

# ATTITUDE_TARGET_TYPEMASK bits (common.xml): a set bit means "ignore this input".
BODY_ROLL_RATE_IGNORE = 1
BODY_PITCH_RATE_IGNORE = 2
BODY_YAW_RATE_IGNORE = 4
THRUST_BODY_SET = 32
THROTTLE_IGNORE = 64
ATTITUDE_IGNORE = 128


class MavResult(enum.IntEnum):
    """MAV_RESULT (common.xml)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class PoseSource(enum.IntEnum):
    """Which MAVLink message carried an external pose (the autopilots route them differently)."""

    VISION_POSITION_ESTIMATE = 102
    ATT_POS_MOCAP = 138
    ODOMETRY = 331


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE (common.xml)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(enum.IntEnum):
    """MAV_SEVERITY (common.xml), for STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@dataclass(frozen=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET (82): q [w, x, y, z] body-to-NED, body rates FRD rad/s, thrust
    normalized (0..1, PX4: collective; ArduPilot: climb-rate demand unless GUID_OPTIONS 8)."""

    type_mask: int
    q: Quat
    body_rates: Vec3
    thrust: float
    time_boot_ms: int = 0
    target_system: int = 0
    target_component: int = 0

    @property
    def attitude_used(self) -> bool:
        return not self.type_mask & ATTITUDE_IGNORE


@dataclass(frozen=True)
class ExternalPose:
    """An external-vision / mocap pose as sent to the autopilot.

    position NED (m; NaN = not provided); q body-to-NED (NaN = not provided); velocity in
    the message's child frame (m/s) or None. time_usec is the sender's stamp.
    estimator_type: MAV_ESTIMATOR_TYPE (ODOMETRY only); frame_id: MAV_FRAME of the pose.
    """

    source: PoseSource
    time_usec: int
    position: Vec3
    q: Quat
    velocity: Vec3 | None = None
    frame_id: int = 1
    child_frame_id: int = 12
    estimator_type: int = 0


@dataclass(frozen=True)
class Command:
    """COMMAND_LONG (76) / COMMAND_INT (75), or a SET_MODE (11) mapped onto DO_SET_MODE."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    source_system: int = 255
    source_component: int = 0
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True)
class CommandAck:
    """COMMAND_ACK (77) to send back; a refusal's text also goes out as a STATUSTEXT."""

    command: int
    result: MavResult
    text: str | None = None


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT the autopilot emits (refusals, mode changes, failsafes)."""

    severity: Severity
    text: str


@dataclass(frozen=True)
class VehicleStatus:
    """What HEARTBEAT, SYS_STATUS and EXTENDED_SYS_STATE report."""

    autopilot: int          # MAV_AUTOPILOT
    base_mode: int          # MAV_MODE_FLAG bits
    custom_mode: int
    system_status: int      # MAV_STATE
    landed_state: LandedState
    armed: bool
    mode_name: str


@dataclass(frozen=True)
class Estimate:
    """The autopilot's own state estimate (what its telemetry reports).

    Attitude and rates come from its IMU and attitude filter (imu.py: noisy, biased gyro,
    the filter's own error), not the truth; position exists only while external vision
    is being fused.
    """

    t: float
    q: Quat
    rates: Vec3
    position: Vec3 | None
    velocity: Vec3 | None


@dataclass(frozen=True)
class ImuSample:
    """HIGHRES_IMU content: specific force (m/s^2) and rates (rad/s) in body FRD, as the
    sensor gives them (noise, and the gyro's bias)."""

    t: float
    accel: Vec3
    gyro: Vec3


@dataclass(frozen=True)
class AttitudeSetpointEcho:
    """ATTITUDE_TARGET (83) content: what the attitude controller is tracking."""

    type_mask: int
    q: Quat
    body_rates: Vec3
    thrust: float
