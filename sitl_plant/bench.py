"""`flatfield bench plant`: CPU cost of the plant, lockstep and real time, on this machine.

Lockstep: a 60 s flight (take-off, climb, tilts both ways, hover) of one PX4-profile
vehicle with a companion's 50 Hz attitude setpoints and vision poses handed in through
the lockstep API, at 1 kHz and at 500 Hz physics; figures are process CPU seconds.
Real time: the asyncio plant (1 kHz physics, default telemetry, NatNet at 120 Hz to one
connected client) flying offboard on 50 Hz MAVLink setpoints + vision for a few seconds;
the figure is its CPU use as a percentage of one core. Goals: <= 15 % of one core in
real time; a 60 s flight in < 0.5 s CPU (>= 120x real time) in lockstep.
"""
from __future__ import annotations

import asyncio
import math
import socket
import struct
import time

from fields.rotation import euler_to_quat

from .natnet import NAT_CONNECT, NatNetConfig
from .runner import Plant, PlantConfig
from .values import AttitudeTarget
from .vehicle import Vehicle, arm_command, mode_command, vision_pose

GOAL_REALTIME_CPU_PERCENT = 15.0
GOAL_LOCKSTEP_FACTOR = 120.0


def _scenario_attitude(t: float, hover: float) -> AttitudeTarget:
    """Setpoint of the benchmark flight at time t (s): climb, tilt north/east, hover."""
    if t < 3.0:
        return AttitudeTarget(7, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hover + 0.08)
    roll = math.radians(8.0) * math.sin(0.5 * t)
    pitch = math.radians(8.0) * math.sin(0.3 * t)
    q = tuple(float(v) for v in euler_to_quat(roll, pitch, 0.0))
    return AttitudeTarget(7, q, (0.0, 0.0, 0.0), hover / (math.cos(roll) * math.cos(pitch)))


def lockstep_flight(duration: float = 60.0, dt: float = 0.001) -> tuple[float, Vehicle]:
    """CPU seconds of one flight of `duration` s at physics step dt; returns (cpu, vehicle)."""
    v = Vehicle("px4")
    hover = v.params["MPC_THR_HOVER"]
    stream_dt = 0.02
    steps_per_msg = max(1, int(round(stream_dt / dt)))
    n = int(round(duration / dt))
    # The companion's side (setpoint generation) is not the plant's cost: precomputed.
    setpoints = [_scenario_attitude(max(0.0, i * dt - 1.2), hover)
                 for i in range(0, n, steps_per_msg)]
    arm_at = int(round(1.2 / stream_dt))
    cpu0 = time.process_time()
    for k, sp in enumerate(setpoints):
        v.external_pose(vision_pose(v.truth()))
        v.set_attitude_target(sp)
        if k == arm_at:
            v.command(arm_command())
            v.command(mode_command(6))
        v.run(steps_per_msg * dt, dt)
    return time.process_time() - cpu0, v


async def _realtime(duration: float) -> dict:
    port_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port_sock.bind(("127.0.0.1", 0))
    port_sock.setblocking(False)
    mav_port = port_sock.getsockname()[1]
    cfg = PlantConfig(mavlink=f"udp://127.0.0.1:{mav_port}?local=0",
                      natnet=NatNetConfig(command_port=0))
    plant = Plant(cfg)
    await plant.start()
    v = plant.vehicles[0]
    g = v.physics.cfg
    v.physics.set_state((0.0, 0.0, -20.0), motor_thrusts=(g.mass * g.gravity / 4,) * 4)
    # A NatNet client registers, so frames are really encoded and sent.
    port_sock.sendto(struct.pack("<hH", NAT_CONNECT, 5) + b"Ping\0", plant.natnet.command_address)
    link = plant.links[0]
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    mav = mavlink.MAVLink(None, 1, 195)
    hover = v.params["MPC_THR_HOVER"]
    sp = mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, hover).pack(mav)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    runner = asyncio.create_task(plant.run(stop))

    async def companion():  # 50 Hz setpoints + vision, as the companion would send
        while not stop.is_set():
            t = v.truth()
            vpe = mav.vision_position_estimate_encode(int(t.t * 1e6), *t.position, 0, 0, 0)
            port_sock.sendto(vpe.pack(mav), link.local)
            port_sock.sendto(sp, link.local)
            try:
                while True:  # drain what the plant sends (telemetry, mocap frames)
                    port_sock.recv(65536)
            except BlockingIOError:
                pass
            await asyncio.sleep(0.02)

    feeder = asyncio.create_task(companion())
    await asyncio.sleep(1.3)
    v.command(arm_command())
    v.command(mode_command(6))
    wall0, cpu0 = loop.time(), time.process_time()
    await asyncio.sleep(duration)
    cpu, wall = time.process_time() - cpu0, loop.time() - wall0
    stop.set()
    await runner
    await feeder
    await plant.close()
    port_sock.close()
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu, 3),
            "cpu_percent_one_core": round(100.0 * cpu / wall, 1),
            "mocap_frames_sent": plant.natnet.frames_sent,
            "mavlink_messages_sent": plant.endpoints[0].counters["sent"],
            "airborne": not v.truth().landed, "mode": v.core.status().mode_name}


def measure(quick: bool = False) -> dict:
    """The figures, JSON-ready. quick: shorter runs (noisier)."""
    duration = 20.0 if quick else 60.0
    out: dict = {"lockstep": {}, "goals": {"realtime_cpu_percent_max": GOAL_REALTIME_CPU_PERCENT,
                                           "lockstep_60s_cpu_s_max": 60.0 / GOAL_LOCKSTEP_FACTOR}}
    for rate in (1000, 500):
        runs = [lockstep_flight(duration, 1.0 / rate)[0] for _ in range(1 if quick else 3)]
        cpu = min(runs) * 60.0 / duration
        out["lockstep"][f"{rate}Hz"] = {"cpu_s_per_60s_flight": round(cpu, 3),
                                        "real_time_factor": round(60.0 / cpu, 1),
                                        "us_per_step": round(cpu / (60.0 * rate) * 1e6, 2)}
    out["realtime"] = asyncio.run(_realtime(3.0 if quick else 10.0))
    out["quick"] = quick
    return out


def format_table(figures: dict) -> str:
    lines = ["sitl_plant benchmark" + (" (quick)" if figures.get("quick") else ""), ""]
    lines.append("lockstep, 60 s PX4 flight with 50 Hz setpoints + vision:")
    lines.append(f"  {'physics':>8}  {'CPU s':>7}  {'x real time':>11}  {'us/step':>8}")
    for rate, f in figures["lockstep"].items():
        lines.append(f"  {rate:>8}  {f['cpu_s_per_60s_flight']:>7.3f}  "
                     f"{f['real_time_factor']:>11.1f}  {f['us_per_step']:>8.2f}")
    r = figures["realtime"]
    lines += ["", "real time, 1 kHz physics + telemetry + 120 Hz NatNet to one client:",
              f"  CPU {r['cpu_percent_one_core']:.1f} % of one core over {r['wall_s']} s "
              f"({r['mavlink_messages_sent']} MAVLink messages, {r['mocap_frames_sent']} frames, "
              f"{r['mode']}, {'airborne' if r['airborne'] else 'landed'})",
              "", f"goals: <= {GOAL_REALTIME_CPU_PERCENT:g} % of one core; 60 s lockstep flight "
              f"in < {60.0 / GOAL_LOCKSTEP_FACTOR:g} s CPU"]
    return "\n".join(lines)
