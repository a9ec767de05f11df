"""OptiTrack NatNet emitter: frame-of-data packets as Motive sends them, and its command channel.

Packet layouts follow the NatNet SDK (``NatNetTypes.h``, ``PacketClient.cpp`` and the SDK's
``NatNetClient.py``): every packet is ``int16 message id, uint16 payload size`` then the
payload, little-endian. NAT_FRAMEOFDATA for NatNet 3.x/4.x:

    int32 frame number
    marker sets, legacy markers, rigid bodies, skeletons, [4.1+: assets], labeled
    markers, force plates, devices: each ``int32 count`` [4.1+: ``int32 byte count``]
    then the items; a rigid body is int32 id, float32 x y z, float32 qx qy qz qw,
    float32 mean marker error (m), int16 params (bit 0: tracking valid), 38 bytes
    suffix: uint32 timecode, uint32 timecode sub, float64 timestamp (s),
    uint64 camera mid-exposure / data received / transmit stamps (high-res clock ticks),
    [4.1+: uint32 precision timestamp s, uint32 fraction], int16 frame params,
    int32 end-of-data tag (0)

Poses are in Motive's default Y-up frame: a vehicle created upright with its nose along
Motive +X has, in NED terms, Motive x = N, y = -D, z = E, and q_motive (x, y, z) =
(q_ned.x, -q_ned.z, q_ned.y) (the PX4/ArduPilot recipe N = x, E = z, D = -y inverted).

The pure parts (``encode_*``, :class:`MocapSampler`) need no socket; :class:`NatNetServer`
is the asyncio shell.
"""
from __future__ import annotations

import asyncio
import logging
import math
import random
import socket
import struct
from collections import deque
from dataclasses import dataclass

import numpy as np

from fields.rotation import axis_angle_to_quat, quat_multiply

from .physics import TruthState

log = logging.getLogger("sitl_plant.natnet")

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST, NAT_RESPONSE = 0, 1, 2, 3
NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_REQUEST_FRAMEOFDATA, NAT_FRAMEOFDATA = 4, 5, 6, 7
NAT_MESSAGESTRING, NAT_DISCONNECT, NAT_KEEPALIVE, NAT_UNRECOGNIZED_REQUEST = 8, 9, 10, 100
DATASET_RIGIDBODY = 1
HIGH_RES_CLOCK_HZ = 10_000_000  # Motive reports QueryPerformanceCounter ticks (10 MHz)
CLIENT_TIMEOUT = 10.0           # s without a keep-alive before a unicast client is dropped


@dataclass(frozen=True)
class NatNetConfig:
    """Mocap emitter settings. Noise is 1-sigma white noise: position_noise in m per axis,
    attitude_noise in rad per axis (a small random rotation). latency: s from exposure to
    transmit, by default 8 ms, not the 5 ms a companion is configured to assume (a
    pipeline is never exactly what its user believes); jitter: s, 1-sigma, added to it
    (never reordering frames). dropout: chance
    a frame is lost; burst_probability / burst_frames: chance a burst of that many frames
    starts; lost_tracking_probability / lost_tracking_duration: chance per frame that a body
    loses tracking, and for how long (s). outages: (start, duration) pairs, s of plant
    time, without any frame (occluded cameras, a stalled Motive; duration inf: never
    back). clock_jumps: (at, step) pairs: from plant time ``at`` the server's clock reads
    ``step`` s off and frame numbers restart (Motive restarted, or its host's clock stepped).
    outage_below: (height, duration): no frame for ``duration`` s (inf: never back) from
    the first time the first body descends through ``height`` m above the ground plane
    (cameras that lose a landing vehicle behind a pad or in the floor's reflections)."""

    host: str = "127.0.0.1"
    command_port: int = 1510
    data_port: int = 1511
    multicast: bool = False
    multicast_group: str = "239.255.42.99"
    version: tuple[int, int] = (4, 1)
    rate_hz: float = 120.0
    position_noise: float = 0.0002
    attitude_noise: float = 0.001
    latency: float = 0.008
    jitter: float = 0.001
    dropout: float = 0.0
    burst_probability: float = 0.0
    burst_frames: int = 10
    lost_tracking_probability: float = 0.0
    lost_tracking_duration: float = 0.5
    mean_error: float = 0.0003
    seed: int = 1
    outages: tuple[tuple[float, float], ...] = ()
    clock_jumps: tuple[tuple[float, float], ...] = ()
    outage_below: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if tuple(self.version) not in ((3, 0), (3, 1), (4, 0), (4, 1)):
            raise ValueError(f"NatNet version {self.version}: supported 3.0, 3.1, 4.0, 4.1")
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise ValueError(f"mocap rate {self.rate_hz} Hz outside [1, 1000]")
        for start, duration in self.outages:
            if not (math.isfinite(start) and duration > 0):
                raise ValueError(f"mocap outage ({start}, {duration}): needs a start and a "
                                 "positive duration")
        if self.outage_below is not None and not (self.outage_below[0] > 0
                                                  and self.outage_below[1] > 0):
            raise ValueError(f"mocap outage below {self.outage_below}: needs a height > 0 m "
                             "and a positive duration")
        for at, step in self.clock_jumps:
            if not (math.isfinite(at) and math.isfinite(step)):
                raise ValueError(f"mocap clock jump ({at}, {step}): both must be finite")
        for name in ("dropout", "burst_probability", "lost_tracking_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability, got {getattr(self, name)}")


@dataclass(frozen=True)
class RigidBodySample:
    """One rigid body in Motive axes: position m (Y up), q (qx, qy, qz, qw)."""

    id: int
    position: tuple[float, float, float]
    q_xyzw: tuple[float, float, float, float]
    mean_error: float
    tracking_valid: bool


@dataclass(frozen=True)
class MocapFrame:
    """A frame ready to encode: frame number, exposure time and transmit time (s, plant
    time: they schedule the frame), and what the server's clock reads beyond plant time
    (stamp_offset, s: added to the encoded timestamps only)."""

    frame_number: int
    t_exposure: float
    t_transmit: float
    bodies: tuple[RigidBodySample, ...]
    stamp_offset: float = 0.0


def ned_to_motive(position, q_wxyz) -> tuple[tuple, tuple]:
    """NED position and [w, x, y, z] body-to-NED -> Motive Y-up position and (qx, qy, qz, qw)."""
    n, e, d = position
    w, x, y, z = q_wxyz
    return (n, -d, e), (x, -z, y, w)


def motive_to_ned(position, q_xyzw) -> tuple[tuple, tuple]:
    """Inverse of :func:`ned_to_motive`: N = x, E = z, D = -y; q_ned = (qw, qx, qz, -qy)."""
    x, y, z = position
    qx, qy, qz, qw = q_xyzw
    return (x, z, -y), (qw, qx, qz, -qy)


# ---- encoding ----------------------------------------------------------------------------
def _packet(message_id: int, payload: bytes) -> bytes:
    return struct.pack("<hH", message_id, len(payload)) + payload


def _section(version: tuple[int, int], count: int, body: bytes = b"") -> bytes:
    if version >= (4, 1):
        return struct.pack("<ii", count, len(body)) + body
    return struct.pack("<i", count) + body


_RB = struct.Struct("<i3f4ffh")


def encode_frame(frame: MocapFrame, version: tuple[int, int] = (4, 1)) -> bytes:
    """NAT_FRAMEOFDATA packet for frame (rigid bodies only; other sections empty)."""
    v = tuple(version)
    bodies = b"".join(_RB.pack(b.id, *b.position, *b.q_xyzw, b.mean_error,
                               1 if b.tracking_valid else 0) for b in frame.bodies)
    parts = [struct.pack("<i", frame.frame_number),
             _section(v, 0),                     # marker sets
             _section(v, 0),                     # legacy unlabeled markers
             _section(v, len(frame.bodies), bodies),
             _section(v, 0)]                     # skeletons
    if v >= (4, 1):
        parts.append(_section(v, 0))             # assets
    parts += [_section(v, 0), _section(v, 0), _section(v, 0)]  # labeled, force plates, devices
    ticks = HIGH_RES_CLOCK_HZ
    t_exp, t_tx = frame.t_exposure + frame.stamp_offset, frame.t_transmit + frame.stamp_offset
    parts.append(struct.pack("<IId3Q", 0, 0, t_exp, max(0, int(t_exp * ticks)),
                             max(0, int((t_exp + 0.5 * (t_tx - t_exp)) * ticks)),
                             max(0, int(t_tx * ticks))))
    if v >= (4, 1):
        parts.append(struct.pack("<II", 0, 0))   # precision (PTP) timestamp: not synced
    parts.append(struct.pack("<hi", 0, 0))       # frame params, end-of-data tag
    return _packet(NAT_FRAMEOFDATA, b"".join(parts))


def encode_server_info(version: tuple[int, int], data_port: int, multicast: bool,
                       group: str, app_name: str = "Motive",
                       server_version: tuple[int, int, int, int] = (3, 1, 0, 0)) -> bytes:
    """NAT_SERVERINFO: sSender (name[256], version[4], NatNet version[4]) + sSender_Server
    (high-res clock frequency, data port, multicast flag, group address)."""
    name = app_name.encode()[:255].ljust(256, b"\0")
    payload = (name + bytes(server_version) + bytes((*version, 0, 0))
               + struct.pack("<QH?", HIGH_RES_CLOCK_HZ, data_port, multicast)
               + socket.inet_aton(group))
    return _packet(NAT_SERVERINFO, payload)


def encode_modeldef(bodies: list[tuple[int, str]], version: tuple[int, int]) -> bytes:
    """NAT_MODELDEF with one rigid-body description per (id, name), no markers."""
    v = tuple(version)
    out = [struct.pack("<i", len(bodies))]
    for rb_id, name in bodies:
        desc = name.encode() + b"\0" + struct.pack("<ii3f", rb_id, -1, 0.0, 0.0, 0.0)
        if v >= (4, 2):
            desc += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)
        if v >= (3, 0):
            desc += struct.pack("<i", 0)  # marker count
        out.append(struct.pack("<i", DATASET_RIGIDBODY))
        if v >= (4, 1):
            out.append(struct.pack("<i", len(desc)))
        out.append(desc)
    return _packet(NAT_MODELDEF, b"".join(out))


# ---- sampling (pure) ---------------------------------------------------------------------
class MocapSampler:
    """Turns truth into Motive frames with the configured imperfections (seeded)."""

    def __init__(self, cfg: NatNetConfig) -> None:
        self.cfg = cfg
        self.rng = random.Random(cfg.seed)
        self._np_rng = np.random.default_rng(cfg.seed)
        self.frame_number = 0
        self._burst_left = 0
        self._lost_until: dict[int, float] = {}
        self._last_transmit = -math.inf
        self.dropped = 0
        self._stamp_offset = 0.0
        self._jumps = sorted(cfg.clock_jumps)  # not yet applied
        self._dq = np.empty((0, 4))  # pre-drawn attitude-noise quaternions (drawn in batches)
        self._outages = list(cfg.outages)  # (start, duration), plant time
        self._below = cfg.outage_below  # (height, duration) until it has fired
        self._height = -math.inf  # the first body's last height (m), for outage_below

    def _attitude_noise(self, n: int) -> np.ndarray:
        """n small random rotations, [w, x, y, z]; drawn 512 at a time (numpy per-call cost)."""
        if len(self._dq) < n:
            rv = self._np_rng.normal(0.0, self.cfg.attitude_noise, (max(512, n), 3))
            self._dq = np.concatenate([self._dq, axis_angle_to_quat(rv)])
        out, self._dq = self._dq[:n], self._dq[n:]
        return out

    def sample(self, t: float, bodies: list[tuple[int, TruthState]]) -> MocapFrame | None:
        """The frame exposed at t (s), or None if it is lost (dropout / burst)."""
        c, r = self.cfg, self.rng
        while self._jumps and t >= self._jumps[0][0]:
            self._stamp_offset += self._jumps.pop(0)[1]
            self.frame_number = 0
        self.frame_number += 1
        if self._below is not None and bodies:
            h, self._height = self._height, -bodies[0][1].position[2]
            if h > self._below[0] >= self._height:
                self._outages.append((t, self._below[1]))
                self._below = None  # once
        if any(start <= t < start + duration for start, duration in self._outages):
            self.dropped += 1
            return None
        if self._burst_left > 0:
            self._burst_left -= 1
            self.dropped += 1
            return None
        if c.burst_probability and r.random() < c.burst_probability:
            self._burst_left = max(0, c.burst_frames - 1)
            self.dropped += 1
            return None
        if c.dropout and r.random() < c.dropout:
            self.dropped += 1
            return None
        tracked = []
        for rb_id, truth in bodies:
            if c.lost_tracking_probability and r.random() < c.lost_tracking_probability:
                self._lost_until[rb_id] = max(self._lost_until.get(rb_id, -1.0),
                                              t + c.lost_tracking_duration)
            tracked.append(t >= self._lost_until.get(rb_id, -1.0))
        qs = [truth.q for _, truth in bodies]
        if c.attitude_noise and any(tracked):
            qs = quat_multiply(np.array(qs), self._attitude_noise(len(qs))).tolist()
        out = []
        for (rb_id, truth), q, ok in zip(bodies, qs, tracked):
            if not ok:
                # Untracked: flag clear and a zero pose, so ignoring the flag is visible.
                out.append(RigidBodySample(rb_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0,
                                           False))
                continue
            p = truth.position
            if c.position_noise:
                p = tuple(v + r.gauss(0.0, c.position_noise) for v in p)
            mp, mq = ned_to_motive(p, q)
            err = c.mean_error * (1.0 + 0.1 * r.gauss(0.0, 1.0))
            out.append(RigidBodySample(rb_id, mp, mq, abs(err), True))
        transmit = t + c.latency + (r.gauss(0.0, c.jitter) if c.jitter else 0.0)
        transmit = max(transmit, self._last_transmit, t)  # a stream never reorders
        self._last_transmit = transmit
        return MocapFrame(self.frame_number, t, transmit, tuple(out), self._stamp_offset)


# ---- asyncio shell -----------------------------------------------------------------------
class _CommandProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: "NatNetServer") -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:
        self.server._on_command(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.server.send_errors += 1


class NatNetServer:
    """Command channel + data stream. In unicast, frames go to every client that connected
    or sent a keep-alive, to the address it sent from (as Motive's unicast mode does); in
    multicast, to the group's data port only."""

    def __init__(self, cfg: NatNetConfig, bodies: list[tuple[int, str]]) -> None:
        self.cfg = cfg
        self.bodies = bodies
        self.version = tuple(cfg.version)
        self.clients: dict[tuple[str, int], float] = {}
        self.send_errors = 0
        self.malformed = 0
        self.frames_sent = 0
        self._queue: list[MocapFrame] = []
        self._scheduled: deque[bytes] = deque()  # packets handed to call_later, in order
        self._latest: bytes | None = None
        self._cmd: asyncio.DatagramTransport | None = None
        self._mcast: socket.socket | None = None
        self._now = 0.0
        self.command_address: tuple[str, int] | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._cmd, _ = await loop.create_datagram_endpoint(
            lambda: _CommandProtocol(self), local_addr=(self.cfg.host, self.cfg.command_port))
        self.command_address = self._cmd.get_extra_info("sockname")[:2]
        if self.cfg.multicast:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.cfg.host))
            self._mcast = s
        log.info("NatNet %d.%d server on %s:%d (data %s %s:%d), %g Hz", *self.version,
                 *self.command_address, "multicast" if self.cfg.multicast else "unicast",
                 self.cfg.multicast_group if self.cfg.multicast else "to clients",
                 self.cfg.data_port, self.cfg.rate_hz)

    def close(self) -> None:
        if self._cmd is not None:
            self._cmd.close()
        if self._mcast is not None:
            self._mcast.close()

    # ---- command channel ---------------------------------------------------------------
    def _on_command(self, data: bytes, addr) -> None:
        if len(data) < 4:
            self._bad(addr, "short packet")
            return
        mid, size = struct.unpack_from("<hH", data)
        payload = data[4:4 + size]
        if len(payload) != size:
            self._bad(addr, f"size field {size} but {len(data) - 4} bytes")
            return
        addr = addr[:2]
        if mid == NAT_CONNECT:
            if addr not in self.clients:
                log.info("NatNet client %s:%d connected", *addr)
            self.clients[addr] = self._now
            self._reply(encode_server_info(self.version, self.cfg.data_port, self.cfg.multicast,
                                           self.cfg.multicast_group), addr)
        elif mid == NAT_KEEPALIVE:
            self.clients[addr] = self._now
        elif mid == NAT_REQUEST_MODELDEF:
            self._reply(encode_modeldef(self.bodies, self.version), addr)
        elif mid == NAT_REQUEST_FRAMEOFDATA:
            if self._latest is not None:
                self._reply(self._latest, addr)
        elif mid == NAT_DISCONNECT:
            if self.clients.pop(addr, None) is not None:
                log.info("NatNet client %s:%d disconnected", *addr)
        elif mid == NAT_REQUEST:
            self._on_request(payload.split(b"\0", 1)[0].decode("utf-8", "replace"), addr)
        else:
            self._reply(_packet(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    def _on_request(self, text: str, addr) -> None:
        name, _, arg = text.partition(",")
        if name == "Bitstream":
            try:
                major, minor = (int(v) for v in arg.split(".")[:2])
                NatNetConfig(version=(major, minor))
            except ValueError:
                self._reply(_packet(NAT_RESPONSE, struct.pack("<i", 1)), addr)
                return
            self.version = (major, minor)
            log.info("NatNet bitstream version set to %d.%d by %s:%d", major, minor, *addr)
            self._reply(_packet(NAT_RESPONSE, struct.pack("<i", 0)), addr)
        elif name in ("TimelinePlay", "TimelineStop", "SetPlaybackCurrentFrame"):
            self._reply(_packet(NAT_RESPONSE, struct.pack("<i", 0)), addr)
        else:
            self._reply(_packet(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    def _bad(self, addr, why: str) -> None:
        self.malformed += 1
        if self.malformed == 1 or self.malformed % 100 == 0:
            log.warning("NatNet: ignored malformed command from %s:%d: %s (%d so far)",
                        *addr[:2], why, self.malformed)

    def _reply(self, packet: bytes, addr) -> None:
        if self._cmd is not None and not self._cmd.is_closing():
            self._cmd.sendto(packet, addr)

    # ---- data --------------------------------------------------------------------------
    def queue(self, frame: MocapFrame) -> None:
        self._queue.append(frame)

    def flush(self, now: float, horizon: float = 0.0, call_later=None) -> None:
        """Send every queued frame whose transmit time (s, plant clock) has come; with
        call_later(delay_s, fn), frames due within the next `horizon` seconds are
        scheduled for their exact transmit time instead of waiting for the next flush."""
        self._now = now
        q = self._queue
        n = 0
        while n < len(q) and q[n].t_transmit <= now + horizon:
            frame = q[n]
            packet = encode_frame(frame, self.version)
            if call_later is None or (frame.t_transmit <= now and not self._scheduled):
                self._send(packet)
            else:
                # Each timer sends the oldest scheduled packet, not its own: timers due
                # together (a late loop) may fire in any order, a stream never reorders.
                self._scheduled.append(packet)
                call_later(max(0.0, frame.t_transmit - now), self._send_scheduled)
            n += 1
        if n:
            del q[:n]
        stale = [a for a, seen in self.clients.items() if now - seen > CLIENT_TIMEOUT]
        for a in stale:
            del self.clients[a]
            log.info("NatNet client %s:%d timed out", *a)

    def _send_scheduled(self) -> None:
        self._send(self._scheduled.popleft())

    def _send(self, packet: bytes) -> None:
        self._latest = packet
        self.frames_sent += 1
        if self._mcast is None:
            for addr in self.clients:
                self._reply(packet, addr)
        else:
            try:
                self._mcast.sendto(packet, (self.cfg.multicast_group, self.cfg.data_port))
            except OSError:
                self.send_errors += 1
