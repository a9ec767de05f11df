"""The bundled emulated vehicle: physics, autopilot emulation, MAVLink endpoint, NatNet mocap.

Layers (each module owns one concern):

* pure core, no sockets or clocks: ``airframe`` (config), ``physics`` (rigid body,
  rotors, drag, ground), ``control`` (attitude, rate, mixer), ``position_control``,
  ``estimator``, ``params``, ``autopilot`` (shared machinery), ``px4`` / ``ardupilot``
  (profiles), ``vehicle`` (the lockstep API), ``natnet`` encoders and ``MocapSampler``;
* asyncio shell: ``mavlink_endpoint`` (codec + telemetry), ``signing``, ``transport``
  (UDP/TCP), ``natnet.NatNetServer``, ``truth`` (CSV), ``runner`` (real time), ``cli``,
  ``bench``.

Lockstep use (no sockets): ``Vehicle(profile="px4")``, then ``external_pose``,
``set_attitude_target``, ``command`` (returns a ``CommandAck``), ``step(dt)``, and read
``truth()`` / ``telemetry()``. This package never imports the companion.
"""
from .airframe import AirframeConfig
from .physics import TruthState
from .values import (AttitudeTarget, Command, CommandAck, ExternalPose, LandedState, MavResult,
                     PoseSource)
from .vehicle import Telemetry, Vehicle, arm_command, mode_command, vision_pose

__all__ = ["AirframeConfig", "AttitudeTarget", "Command", "CommandAck", "ExternalPose",
           "LandedState", "MavResult", "PoseSource", "Telemetry", "TruthState", "Vehicle",
           "arm_command", "mode_command", "vision_pose"]
