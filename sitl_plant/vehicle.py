"""The lockstep API: one emulated vehicle (physics + autopilot core), no sockets, no clock.

    v = Vehicle(profile="px4")
    v.external_pose(vision_pose(v.truth()))       # what a mocap bridge would send
    ack = v.command(arm_command())                # CommandAck(result=ACCEPTED, ...)
    v.set_attitude_target(AttitudeTarget(7, q, (0, 0, 0), 0.6))
    v.step(0.001)                                 # 1 ms of flight
    v.truth(), v.telemetry()

Every input is applied at the vehicle's current simulated time; ``step`` runs the
autopilot loops that are due and then the physics.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from fields.rotation import quat_to_euler

from .airframe import AirframeConfig
from .ardupilot import ArduPilotCore
from .autopilot import MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE, AutopilotCore, CoreConfig
from .physics import QuadrotorPhysics, TruthState
from .px4 import Px4Core
from .values import (AttitudeSetpointEcho, AttitudeTarget, Command, CommandAck, Estimate,
                     ExternalPose, ImuSample, PoseSource, StatusText, VehicleStatus)

PROFILES = {"px4": Px4Core, "ardupilot": ArduPilotCore}


@dataclass(frozen=True)
class Telemetry:
    """Everything the MAVLink shell reports, sampled at one instant."""

    t: float
    status: VehicleStatus
    estimate: Estimate
    attitude_target: AttitudeSetpointEcho


class Vehicle:
    """One emulated vehicle. ``profile`` is "px4" or "ardupilot"; sysid is its MAVLink id."""

    def __init__(self, profile: str = "px4", airframe: AirframeConfig | None = None,
                 core_config: CoreConfig | None = None, sysid: int = 1,
                 position: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw: float = 0.0,
                 mocap_id: int | None = None) -> None:
        if profile not in PROFILES:
            raise ValueError(f"unknown autopilot profile {profile!r}; choose from {sorted(PROFILES)}")
        self.profile = profile
        self.sysid = sysid
        self.mocap_id = sysid if mocap_id is None else mocap_id
        self.physics = QuadrotorPhysics(airframe, position, yaw)
        self.core: AutopilotCore = PROFILES[profile](self.physics, core_config, sysid=sysid)

    @property
    def t(self) -> float:
        """Simulated time since start, s."""
        return self.physics.t

    @property
    def params(self):
        """The autopilot's ParamStore: read here (``v.params["MPC_THR_HOVER"]``), change
        with :meth:`set_param` so that the controllers pick the value up."""
        return self.core.params

    # ---- inputs --------------------------------------------------------------------------
    def set_attitude_target(self, sp: AttitudeTarget) -> None:
        self.core.set_attitude_target(sp)

    def external_pose(self, pose: ExternalPose) -> None:
        self.core.external_pose(pose)

    def command(self, cmd: Command) -> CommandAck:
        return self.core.command(cmd)

    def set_param(self, name: str, value: float) -> str | None:
        """None on success, else the reason the value was refused."""
        return self.core.set_param(name, value)

    # ---- time ----------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance dt seconds (<= 2 ms): due autopilot loops, then physics."""
        if self.physics.t >= self.core.next_due:
            self.core.update()
        self.physics.step(dt)

    def run(self, duration: float, dt: float = 0.001) -> None:
        """Advance duration seconds in steps of dt with no new inputs."""
        core, phys = self.core, self.physics
        for _ in range(int(round(duration / dt))):
            if phys.t >= core.next_due:
                core.update()
            phys.step(dt)

    # ---- outputs -------------------------------------------------------------------------
    def truth(self) -> TruthState:
        return self.physics.truth()

    def telemetry(self) -> Telemetry:
        c = self.core
        return Telemetry(self.t, c.status(), c.estimate(), c.attitude_target())

    def imu(self) -> ImuSample:
        return self.core.imu()

    def status_texts(self) -> list[StatusText]:
        """STATUSTEXTs emitted since the last call."""
        return self.core.drain_status_texts()


# ---- small constructors for the common inputs (lockstep users, tests) --------------------
def arm_command(arm: bool = True, force: bool = False, target_system: int = 0) -> Command:
    return Command(MAV_CMD_COMPONENT_ARM_DISARM,
                   (1.0 if arm else 0.0, 21196.0 if force else 0.0, 0, 0, 0, 0, 0),
                   target_system=target_system)


def mode_command(custom_main: int, custom_sub: int = 0, target_system: int = 0) -> Command:
    """MAV_CMD_DO_SET_MODE with custom mode (PX4: main/sub; ArduPilot: mode number, sub 0)."""
    return Command(MAV_CMD_DO_SET_MODE, (1.0, float(custom_main), float(custom_sub), 0, 0, 0, 0),
                   target_system=target_system)


def vision_pose(truth: TruthState, time_usec: int | None = None) -> ExternalPose:
    """A VISION_POSITION_ESTIMATE-equivalent pose from the truth (a perfect mocap)."""
    usec = int(truth.t * 1e6) if time_usec is None else time_usec
    return ExternalPose(PoseSource.VISION_POSITION_ESTIMATE, usec, truth.position, truth.q)


def euler_deg(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of a [w, x, y, z] quaternion (human-facing edges)."""
    return tuple(math.degrees(float(a)) for a in quat_to_euler(q))
