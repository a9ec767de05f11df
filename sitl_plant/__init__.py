"""The bundled emulated vehicle: physics, autopilot emulation, MAVLink endpoint, NatNet mocap.

Layers (each module owns one concern):

* pure core, no sockets or clocks: ``airframe`` (config), ``physics`` (rigid body,
  rotors, drag, battery, ground), ``air`` (wind, Dryden turbulence), ``imu`` (the
  autopilot's IMU and attitude filter), ``control`` (attitude, rate, mixer),
  ``position_control``, ``estimator``, ``params``, ``autopilot`` (shared machinery),
  ``px4`` / ``ardupilot`` (profiles), ``vehicle`` (the lockstep API), ``variation``
  (random vehicles), ``natnet`` encoders and ``MocapSampler``;
* asyncio shell: ``mavlink_endpoint`` (codec + telemetry), ``signing``, ``transport``
  (UDP/TCP), ``natnet.NatNetServer``, ``truth`` (CSV), ``runner`` (real time), ``cli``,
  ``bench``.

Lockstep use (no sockets): ``Vehicle(profile="px4")``, then ``external_pose``,
``set_attitude_target``, ``command`` (returns a ``CommandAck``), ``step(dt)``, and read
``truth()`` / ``telemetry()``. This package never imports the companion.

The vehicle does not share its numbers with whatever flies it: its autopilot flies and
reports its own attitude estimate (``CoreConfig.imu``), its hover-thrust and thrust-curve
parameters are off the truth (``CoreConfig.tuning``), its mixer is configured for the
nominal airframe (``CoreConfig.model``), and its mocap's latency is not a companion's
default. ``draw_vehicle(seed)`` gives a random one (mass, inertia, motors, drag, battery,
tuning, mocap); ``air.DRAUGHTY_HALL`` a wind with turbulence.
"""
from .air import DRAUGHTY_HALL, STILL_AIR, AirCase
from .airframe import AirframeConfig
from .autopilot import CoreConfig, Tuning
from .imu import FilterGains, ImuConfig
from .physics import TruthState
from .variation import Ranges, VehicleDraw, draw_vehicle
from .values import (AttitudeTarget, Command, CommandAck, ExternalPose, LandedState, MavResult,
                     PoseSource)
from .vehicle import Telemetry, Vehicle, arm_command, mode_command, vision_pose

__all__ = ["AirCase", "AirframeConfig", "AttitudeTarget", "Command", "CommandAck", "CoreConfig",
           "DRAUGHTY_HALL", "ExternalPose", "FilterGains", "ImuConfig", "LandedState",
           "MavResult", "PoseSource", "Ranges", "STILL_AIR", "Telemetry", "TruthState", "Tuning",
           "Vehicle", "VehicleDraw", "arm_command", "draw_vehicle", "mode_command",
           "vision_pose"]
