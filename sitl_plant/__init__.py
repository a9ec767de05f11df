"""The bundled emulated vehicle: physics, autopilot emulation, MAVLink endpoint, NatNet mocap."""
