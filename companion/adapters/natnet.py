"""OptiTrack NatNet client: frames of data as Motive sends them, turned into NED poses.

Written from the NatNet SDK's packet layout (``NatNetTypes.h``, ``PacketClient.cpp``, the
SDK's ``NatNetClient.py``). Every packet is ``int16 message id, uint16 payload size`` and
the payload, little-endian. NAT_FRAMEOFDATA (NatNet 3.x / 4.x) is

    int32 frame number
    marker sets, legacy markers, rigid bodies, skeletons, [4.1+: assets], labeled markers,
    force plates, devices: each ``int32 count`` [4.1+: ``int32 byte count``] and the items
    suffix: uint32 timecode, timecode sub, float64 timestamp (s), uint64 mid-exposure /
    data-received / transmit stamps (server clock ticks), [4.1+: uint32 precision
    timestamp s, fraction], int16 frame params, [int32 end-of-data tag]

and a rigid body is ``int32 id, float32 x y z, float32 qx qy qz qw, float32 mean marker
error (m), int16 params`` (bit 0: tracking valid), 38 bytes.

:func:`parse_frame`, :func:`parse_server_info` and :func:`to_ned` are pure; the asyncio
shell :class:`NatNetReceiver` owns the sockets. In unicast the client sends NAT_CONNECT
from its command socket and Motive streams frames back to that socket (keep-alives keep
the subscription); in multicast the frames arrive on the data port of the group.
"""
from __future__ import annotations

import asyncio
import logging
import math
import socket
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from companion.config import MocapConfig
from companion.flight.values import MocapPose

__all__ = [
    "NatNetError", "RigidBody", "MocapFrame", "ServerInfo", "RigidBodyDescription",
    "parse_frame", "frame_fields", "parse_server_info", "parse_modeldef", "connect_packet", "to_ned",
    "axes_matrix",
    "NatNetCounters", "NatNetReceiver",
    "NAT_CONNECT", "NAT_SERVERINFO", "NAT_REQUEST_MODELDEF", "NAT_MODELDEF",
    "NAT_FRAMEOFDATA", "NAT_KEEPALIVE",
]

log = logging.getLogger("companion.mocap")

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST, NAT_RESPONSE = 0, 1, 2, 3
NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_REQUEST_FRAMEOFDATA, NAT_FRAMEOFDATA = 4, 5, 6, 7
NAT_MESSAGESTRING, NAT_DISCONNECT, NAT_KEEPALIVE, NAT_UNRECOGNIZED_REQUEST = 8, 9, 10, 100

KEEPALIVE_INTERVAL = 1.0  # s; Motive drops a silent unicast client after some seconds
RECONNECT_AFTER = 2.0     # s without any packet: ask for NAT_SERVERINFO again (server restart)
# s the stream's source must be silent before frames from another address are taken: a
# Motive restart (a new socket) takes seconds; a second sender on the group (another
# Motive, a misconfigured or hostile host) is ignored while the stream flows, however
# fast it sends and whatever frame numbers and timestamps it claims.
SOURCE_SILENCE = 0.5
# s: a frame delivered this much after its undelayed arrival (FrameClock) was queued
# while this process was not reading: a busy host delays frames by tens of ms, not 0.1 s.
LATE = 0.1
MAX_PACKET = 65507        # largest UDP payload


class NatNetError(ValueError):
    """A packet that does not follow the NatNet layout (truncated, bad counts, wrong type)."""


@dataclass(frozen=True)
class RigidBody:
    """A rigid body as Motive sends it: position (m) and quaternion (qx, qy, qz, qw) in
    Motive's streaming axes, mean marker error (m), tracking-valid flag."""

    id: int
    position: tuple[float, float, float]
    q_xyzw: tuple[float, float, float, float]
    mean_error: float
    tracking_valid: bool


@dataclass(frozen=True)
class MocapFrame:
    """One NAT_FRAMEOFDATA. timestamp: s since Motive started; stamp_*: server clock
    ticks (ServerInfo.clock_hz) at mid-exposure, data received, transmit; precision_*: PTP
    time (4.1+, 0 when not synchronised)."""

    frame_number: int
    rigid_bodies: tuple[RigidBody, ...]
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0
    stamp_camera_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_secs: int = 0
    precision_timestamp_frac: int = 0
    is_recording: bool = False
    tracked_models_changed: bool = False

    def body(self, rb_id: int) -> RigidBody | None:
        for b in self.rigid_bodies:
            if b.id == rb_id:
                return b
        return None


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO: application, its version, the NatNet bitstream version it streams,
    and (when sent) the high-resolution clock rate, data port and multicast settings."""

    application: str
    server_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_hz: int = 0
    data_port: int = 0
    multicast: bool = False
    multicast_group: str = ""

    @property
    def version(self) -> tuple[int, int]:
        return self.natnet_version[0], self.natnet_version[1]


@dataclass(frozen=True)
class RigidBodyDescription:
    id: int
    name: str
    parent_id: int


# ---- byte reader ------------------------------------------------------------------------
_I32, _U32, _H = struct.Struct("<i"), struct.Struct("<I"), struct.Struct("<hH")
_SIZED = struct.Struct("<ii")                       # 4.1+ section header: count, byte count
_RB = struct.Struct("<i3f4ffh")                     # 38 bytes
_LABELED = 26                                      # id, 3f, size, int16 params, residual
_SUFFIX = struct.Struct("<IId3Q")                  # timecode, sub, timestamp, 3 stamps
_PRECISION = struct.Struct("<II")
_PARAMS = struct.Struct("<h")
_SUFFIX41 = struct.Struct("<IId3QIIh")              # 4.1+: the three at once


class _Reader:
    """Bounds-checked cursor over a payload: every short read is a NatNetError."""

    __slots__ = ("data", "pos", "end")

    def __init__(self, data: bytes | memoryview, pos: int = 0, end: int | None = None) -> None:
        self.data = data
        self.pos = pos
        self.end = len(data) if end is None else end

    @property
    def left(self) -> int:
        return self.end - self.pos

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.end:
            raise NatNetError(f"truncated at byte {self.pos}: {what} needs {n} bytes, "
                              f"{self.left} left")

    def unpack(self, st: struct.Struct, what: str) -> tuple:
        self.need(st.size, what)
        out = st.unpack_from(self.data, self.pos)
        self.pos += st.size
        return out

    def i32(self, what: str) -> int:
        return self.unpack(_I32, what)[0]

    def count(self, what: str, item_min: int) -> int:
        """A non-negative item count whose items can fit in what is left (so a hostile
        count can neither loop for ever nor allocate)."""
        n = self.i32(what)
        if n < 0 or n * item_min > self.left:
            raise NatNetError(f"{what} {n} impossible with {self.left} bytes left")
        return n

    def section(self, what: str, item_min: int, sized: bool) -> tuple[int, int | None]:
        """A section's header: (item count, end offset where the version sends the
        section's byte count, 4.1+), read at once (the frame is a dozen sections, most
        of them empty: this is most of a frame's parse)."""
        if not sized:
            return self.count(what, item_min), None
        pos, end = self.pos, self.end
        if pos + 8 > end:
            raise NatNetError(f"truncated at byte {pos}: {what} and byte count need 8 "
                              f"bytes, {end - pos} left")
        n, size = _SIZED.unpack_from(self.data, pos)
        pos += 8
        if size < 0 or pos + size > end:
            raise NatNetError(f"{what}: byte count {size} with {end - pos} bytes left")
        if n < 0 or n * item_min > end - pos:
            raise NatNetError(f"{what} {n} impossible with {end - pos} bytes left")
        self.pos = pos
        return n, pos + size

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.pos += n

    def cstring(self, what: str) -> str:
        i = bytes(self.data[self.pos:self.end]).find(b"\0")
        if i < 0:
            raise NatNetError(f"{what}: unterminated string at byte {self.pos}")
        s = bytes(self.data[self.pos:self.pos + i]).decode("utf-8", "replace")
        self.pos += i + 1
        return s


def _payload(data: bytes, message_id: int) -> memoryview:
    if len(data) < 4:
        raise NatNetError(f"{len(data)}-byte packet: shorter than the 4-byte header")
    mid, size = _H.unpack_from(data)
    if mid != message_id:
        raise NatNetError(f"message id {mid}, expected {message_id}")
    if size != len(data) - 4:
        raise NatNetError(f"header says {size} payload bytes, packet has {len(data) - 4}")
    return memoryview(data)[4:]


def _close(r: _Reader, end: int | None, what: str) -> None:
    if end is not None and r.pos != end:
        raise NatNetError(f"{what}: byte count says {end} but items end at {r.pos}")


def _rigid_body(r: _Reader) -> RigidBody:
    rb_id, x, y, z, qx, qy, qz, qw, err, params = r.unpack(_RB, "rigid body")
    return RigidBody(rb_id, (x, y, z), (qx, qy, qz, qw), err, bool(params & 1))


def parse_frame(data: bytes, version: tuple[int, int]) -> MocapFrame:
    """A NAT_FRAMEOFDATA packet (header included) of NatNet ``version`` (major, minor >= 3.0).

    Raises NatNetError on anything that does not parse; never IndexError/struct.error."""
    return MocapFrame(*frame_fields(data, version))


def frame_fields(data: bytes, version: tuple[int, int], only: int | None = None) -> tuple:
    """:class:`MocapFrame`'s fields, in its order, of a NAT_FRAMEOFDATA packet: what
    :func:`parse_frame` checks and reads, with ``only`` the id of the one rigid body
    wanted (its first, or none): the frame's other bodies are checked for room, not
    decoded (a fleet's frame carries every vehicle's)."""
    version = (int(version[0]), int(version[1]))
    if version < (3, 0):
        raise NatNetError(f"NatNet {version[0]}.{version[1]}: only 3.0 and later are read")
    sized = version >= (4, 1)
    r = _Reader(_payload(data, NAT_FRAMEOFDATA))
    frame_number = r.i32("frame number")

    n, end = r.section("marker set count", 5, sized)
    for _ in range(n):
        r.cstring("marker set name")
        r.skip(12 * r.count("marker count", 12), "marker positions")
    _close(r, end, "marker sets")

    n, end = r.section("legacy marker count", 12, sized)
    r.skip(12 * n, "legacy markers")
    _close(r, end, "legacy markers")

    n, end = r.section("rigid body count", _RB.size, sized)
    if only is None:
        bodies = tuple(_rigid_body(r) for _ in range(n))
    else:  # the count fits what is left (section), so every id read is in the payload
        bodies, start = (), r.pos
        for k in range(n):
            if _I32.unpack_from(r.data, start + k * _RB.size)[0] == only:
                r.pos = start + k * _RB.size
                bodies = (_rigid_body(r),)
                break
        r.pos = start + n * _RB.size
    _close(r, end, "rigid bodies")

    n, end = r.section("skeleton count", 8, sized)
    for _ in range(n):
        r.i32("skeleton id")
        r.skip(_RB.size * r.count("skeleton rigid body count", _RB.size), "skeleton bodies")
    _close(r, end, "skeletons")

    if sized:
        n, end = r.section("asset count", 12, sized)
        for _ in range(n):
            r.i32("asset id")
            r.skip(_RB.size * r.count("asset rigid body count", _RB.size), "asset bodies")
            r.skip(_LABELED * r.count("asset marker count", _LABELED), "asset markers")
        _close(r, end, "assets")

    n, end = r.section("labeled marker count", _LABELED, sized)
    r.skip(_LABELED * n, "labeled markers")
    _close(r, end, "labeled markers")

    for what in ("force plate", "device"):
        n, end = r.section(f"{what} count", 8, sized)
        for _ in range(n):
            r.i32(f"{what} id")
            for _ in range(r.count(f"{what} channel count", 4)):
                r.skip(4 * r.count(f"{what} frame count", 4), f"{what} channel data")
        _close(r, end, f"{what}s")

    if sized:
        (timecode, timecode_sub, timestamp, s_mid, s_recv, s_tx, p_secs, p_frac,
         params) = r.unpack(_SUFFIX41, "frame suffix")
    else:
        timecode, timecode_sub, timestamp, s_mid, s_recv, s_tx = r.unpack(_SUFFIX, "frame suffix")
        p_secs = p_frac = 0
        # 4.1 added the precision timestamp; a 4.0 stream carries it when Motive already
        # sends it (the suffix is the last thing, so what is left tells).
        if version >= (4, 0) and r.left >= _PRECISION.size + _PARAMS.size:
            p_secs, p_frac = r.unpack(_PRECISION, "precision timestamp")
        (params,) = r.unpack(_PARAMS, "frame params")
    if r.left not in (0, 4):  # an optional int32 end-of-data tag, nothing else
        raise NatNetError(f"{r.left} unexpected bytes after the frame suffix")
    return (frame_number, bodies, timecode, timecode_sub, timestamp, s_mid, s_recv, s_tx,
            p_secs, p_frac, bool(params & 1), bool(params & 2))


def parse_server_info(data: bytes) -> ServerInfo:
    """A NAT_SERVERINFO packet (header included)."""
    r = _Reader(_payload(data, NAT_SERVERINFO))
    r.need(264, "sender name and versions")
    raw = bytes(r.data[0:256])
    name = raw.split(b"\0", 1)[0].decode("utf-8", "replace")
    server_version = tuple(r.data[256:260])
    natnet_version = tuple(r.data[260:264])
    r.pos = 264
    clock_hz, data_port, multicast, group = 0, 0, False, ""
    if r.left >= 15:  # sSender_Server (NatNet 3+): clock rate, data port, multicast group
        clock_hz, data_port, multicast = r.unpack(struct.Struct("<QH?"), "server settings")
        group = socket.inet_ntoa(bytes(r.data[r.pos:r.pos + 4]))
    return ServerInfo(name, server_version, natnet_version, clock_hz, data_port,
                      bool(multicast), group)


def parse_modeldef(data: bytes, version: tuple[int, int]) -> tuple[RigidBodyDescription, ...]:
    """Rigid-body descriptions of a NAT_MODELDEF packet. Other description types are
    skipped by their byte count (4.1+); before 4.1 reading stops at the first one it
    cannot size, keeping what it found."""
    version = (int(version[0]), int(version[1]))
    r = _Reader(_payload(data, NAT_MODELDEF))
    out = []
    for _ in range(r.count("description count", 4)):
        kind = r.i32("description type")
        end = None
        if version >= (4, 1):
            size = r.i32("description byte count")
            r.need(size, "description")
            end = r.pos + size
        if kind == 1:  # rigid body
            name = r.cstring("rigid body name")
            rb_id, parent = r.unpack(struct.Struct("<ii"), "rigid body ids")
            r.skip(12, "rigid body offset")
            if version >= (4, 2):
                r.skip(16, "rigid body orientation")
            n = r.count("rigid body marker count", 16)
            r.skip(16 * n, "marker offsets and labels")
            if version >= (4, 0):
                for _ in range(n):
                    r.cstring("marker name")
            out.append(RigidBodyDescription(rb_id, name, parent))
        elif kind == 0:  # marker set: name, count, names
            r.cstring("marker set name")
            for _ in range(r.count("marker name count", 1)):
                r.cstring("marker name")
        elif end is None:
            break
        if end is not None:
            r.pos = end
    return tuple(out)


def _packet(message_id: int, payload: bytes = b"") -> bytes:
    return struct.pack("<hH", message_id, len(payload)) + payload


def connect_packet(version: tuple[int, int] = (4, 1)) -> bytes:
    """NAT_CONNECT as the SDK 4.1 client sends it: "Ping", padding, and the bitstream
    version it would like at bytes 265..268 of the payload."""
    payload = bytearray(b"Ping".ljust(271, b"\0"))
    payload[265:269] = bytes((version[0], version[1], 0, 0))
    return _packet(NAT_CONNECT, bytes(payload))


# ---- axes -------------------------------------------------------------------------------
# C with p_ned = C @ p_motive, per Motive streaming axes (rows: N, E, D).
_AXES = {
    # Motive default, right-handed Y up: north = +x, east = +z, down = -y.
    "y_up": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)),
    # Motive "Up Axis = Z": x as before, z up, y = z cross x (= west): east = -y, down = -z.
    "z_up": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),
    # Already NED (a server configured to stream it).
    "ned": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
}


def axes_matrix(axes: str) -> tuple[tuple[float, float, float], ...]:
    """C with p_ned = C p_motive (a proper rotation: det +1)."""
    try:
        return _AXES[axes]
    except KeyError:
        raise ValueError(f"mocap axes {axes!r}: one of {', '.join(_AXES)}") from None


def to_ned(position, q_xyzw, axes: str = "y_up") -> tuple[tuple, tuple]:
    """Motive position (m) and (qx, qy, qz, qw) -> NED position and [w, x, y, z] body-to-NED.

    The rigid body's local axes equal Motive's world axes at creation, so the same change
    of basis C applies to both sides: R_ned = C R C^T. For a rotation C that conjugation
    maps the quaternion (w, v) to (w, C v), which is what is computed here. The body frame
    is FRD when the vehicle was created upright with its nose along north."""
    return _to_ned(axes_matrix(axes), position, q_xyzw)


def _to_ned(c, position, q_xyzw) -> tuple[tuple, tuple]:
    (a, b, d), (e, f, g), (h, i, j) = c
    x, y, z = position
    qx, qy, qz, qw = q_xyzw
    return ((a * x + b * y + d * z, e * x + f * y + g * z, h * x + i * y + j * z),
            (qw, a * qx + b * qy + d * qz, e * qx + f * qy + g * qz, h * qx + i * qy + j * qz))


# ---- asyncio shell ----------------------------------------------------------------------
@dataclass
class NatNetCounters:
    """What the receiver has seen (monotonic counts since start)."""

    packets: int = 0
    frames: int = 0            # NAT_FRAMEOFDATA parsed
    poses: int = 0             # MocapPose handed on
    malformed: int = 0         # packets that did not parse
    not_tracked: int = 0       # our body present, tracking-valid flag clear
    missing_body: int = 0      # frames without our rigid body
    foreign_source: int = 0    # frames from an address other than the stream's, ignored
    before_version: int = 0    # frames dropped before NAT_SERVERINFO told the version
    other: int = 0             # other message types (responses, messages, unknown)
    callback_errors: int = 0   # on_pose raised (logged, never fatal)
    send_errors: int = 0
    server_infos: int = 0
    last_error: str = ""


class _Protocol(asyncio.DatagramProtocol):
    """Hands each datagram to the receiver, then drains the socket: asyncio reads one
    datagram per loop pass, so after the process was not scheduled for a while the
    frames queued in the socket would reach the control loop one pass at a time, the
    newest last; drained, the next tick sees them all."""

    DRAIN = 64  # datagrams read per wake-up at most: a flood cannot hold the loop
    # ... unless one of the poses read is late (NatNetReceiver.late): then up to this
    # many, the socket's whole queue (measured: 114 of the plant's frames, 0.95 s at
    # 120 Hz, in Linux's default 208 KiB), so that the tick after a stall (96 frames
    # queued in 0.8 s) judges the mocap by its newest frame, not by one of the first 65
    # (0.27 s old there: a coasting hold).
    BACKLOG = 512

    def __init__(self, receiver: "NatNetReceiver", sock: socket.socket) -> None:
        self.receiver = receiver
        self.sock = sock

    def datagram_received(self, data: bytes, addr) -> None:
        receiver = self.receiver
        on_packet = receiver._on_packet
        on_packet(data, addr)
        recv = self.sock.recvfrom
        n, late = 0, receiver.late
        while n < (self.BACKLOG if late else self.DRAIN):
            try:
                data, addr = recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # a pending socket error: left for the transport's own read
                return
            on_packet(data, addr)
            n += 1
            late = late or receiver.late  # one late pose: the whole queue is read

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when the server is not up yet: keep trying.
        self.receiver.counters.send_errors += 1


class FrameClock:
    """When a frame's data arrived, had nothing delayed it: Motive's timestamp (s) plus
    the smallest (arrival - timestamp) seen over the stream's last ``window`` s (by its
    timestamps, not by arrival: the frames a stall of this process queued are timed on
    the offset from before it, up to ``window`` s of them), the least delayed frame. A
    busy host delivers frames late and in bursts (measured: tens of ms on a loaded
    2-core machine); stamped by arrival, a late pose is taken for a newer one, and at
    1.4 m/s 20 ms is 28 mm, which the estimator's gate rejects as an outlier.

    A step of (arrival - timestamp) beyond ``step`` s re-anchors at once, so the time
    falls back to the arrival, when Motive's clock itself stepped: its timestamp went
    back (Motive restarted, its host's clock stepped back) or on by more than the
    arrivals did plus ``step`` (a clock stepped forward, an absurd timestamp). Frames
    whose stamps go on as the stream's always did are only late, however late: this
    host did not read them for a while (a process stalled 0.8 s behind a busy core,
    measured: 96 frames in one burst), and anchored on, every one of them was timed at
    its arrival, the burst's 0.8 s of motion in a millisecond, and the estimator
    re-initialised twice on the poses after it. A clock stepped back by less than the
    gap before the frame is taken for lateness too, until the window forgets the old
    offset."""

    def __init__(self, window: float = 2.0, step: float = 0.25) -> None:
        self.window, self.step = window, step
        self._mins: deque[tuple[float, float]] = deque()  # (timestamp, offset), offsets rising
        self._last = (math.nan, math.nan)  # (timestamp, arrival) of the last frame timed

    def arrival(self, stamp: float, arrival: float) -> float:
        d = arrival - stamp
        if not math.isfinite(d):
            return arrival
        mins = self._mins
        last_stamp, last_arrival = self._last
        self._last = (stamp, arrival)
        if mins and abs(d - mins[0][1]) > self.step and not (
                0.0 < stamp - last_stamp <= arrival - last_arrival + self.step):
            mins.clear()  # a clock step: this frame is the new anchor
        while mins and mins[-1][1] >= d:
            mins.pop()
        mins.append((stamp, d))
        while mins[0][0] < stamp - self.window:
            mins.popleft()
        return stamp + mins[0][1]


class NatNetReceiver:
    """Receives the NatNet stream and hands the configured rigid body on as MocapPose.

    on_pose is called on the event loop for every frame that carries rigid body
    ``cfg.rigid_body``: position/attitude in NED (cfg.axes), t = the undelayed arrival
    (:class:`FrameClock`) - cfg.latency on ``clock`` (the companion's monotonic clock),
    seq = frame number, and the frame's own
    tracking flag and mean error (an untracked pose is passed on flagged; the estimator
    decides). Frames are taken from one source address, the first whose frames carry
    the rigid body, until it has sent no frame for SOURCE_SILENCE s; frames from any
    other are counted (``foreign_source``) and ignored. Malformed packets are counted and
    logged, never fatal."""

    def __init__(self, cfg: MocapConfig, on_pose: Callable[[MocapPose], None], *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._axes = axes_matrix(cfg.axes)
        self.cfg = cfg
        self.on_pose = on_pose
        self.clock = clock
        self.counters = NatNetCounters()
        self.server_info: ServerInfo | None = None
        self.bodies: dict[int, str] = {}  # id -> name, from NAT_MODELDEF when the server answers
        self.connected = asyncio.Event()
        self._cmd: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task | None = None
        self._last_packet = -math.inf
        self._warned_missing = False
        self._clock_map = FrameClock()
        # The last pose handed on arrived LATE s or more after its undelayed arrival: it
        # was queued while this process was not reading, and newer frames may be too.
        self.late = False
        self._source: tuple | None = None  # (host, port) the stream's frames come from
        self._source_t = -math.inf  # when its last frame arrived

    @property
    def version(self) -> tuple[int, int] | None:
        return self.server_info.version if self.server_info else None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) of the command socket (unicast frames arrive here)."""
        return self._cmd.get_extra_info("sockname")[:2] if self._cmd is not None else None

    async def start(self) -> None:
        """Open the sockets, send NAT_CONNECT and keep the subscription alive. Returns at
        once; ``connected`` is set when NAT_SERVERINFO arrives (see wait_connected)."""
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        cmd.setblocking(False)
        cmd.bind((cfg.local, 0))
        self._cmd, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self, cmd), sock=cmd)
        if cfg.multicast:
            data = self._multicast_socket()
            self._data, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self, data),
                                                                sock=data)
        self._send(connect_packet())
        self._task = asyncio.create_task(self._keepalive(), name="natnet-keepalive")
        log.info("NatNet client %s:%d -> server %s:%d (%s), rigid body %d, axes %s",
                 *self._cmd.get_extra_info("sockname")[:2], cfg.server, cfg.command_port,
                 f"multicast {cfg.multicast}:{cfg.data_port}" if cfg.multicast else "unicast",
                 cfg.rigid_body, cfg.axes)

    def _multicast_socket(self) -> socket.socket:
        cfg = self.cfg
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # other clients on this host
        s.setblocking(False)
        # Bound to the group (not INADDR_ANY) so unrelated unicast to the port is not read.
        s.bind((cfg.multicast, cfg.data_port))
        s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                     socket.inet_aton(cfg.multicast) + socket.inet_aton(cfg.local))
        return s

    async def wait_connected(self, timeout: float) -> bool:
        try:
            await asyncio.wait_for(self.connected.wait(), timeout)
            return True
        except asyncio.TimeoutError:
            return False

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        if self._cmd is not None and not self._cmd.is_closing():
            if not self.cfg.multicast:
                self._send(_packet(NAT_DISCONNECT))
            self._cmd.close()
        if self._data is not None:
            self._data.close()

    async def _keepalive(self) -> None:
        while True:
            await asyncio.sleep(KEEPALIVE_INTERVAL)
            silent = self.clock() - self._last_packet
            if self.server_info is None or silent > RECONNECT_AFTER:
                self._send(connect_packet())  # learn the version again after a restart
            if not self.cfg.multicast:
                self._send(_packet(NAT_KEEPALIVE))

    def _send(self, packet: bytes) -> None:
        if self._cmd is None or self._cmd.is_closing():
            return
        try:
            self._cmd.sendto(packet, (self.cfg.server, self.cfg.command_port))
        except OSError:
            self.counters.send_errors += 1

    # ---- packets ------------------------------------------------------------------------
    def _on_packet(self, data: bytes, source: tuple = ("", 0)) -> None:
        t_arrival = self.clock()
        c = self.counters
        c.packets += 1
        self._last_packet = t_arrival
        try:
            mid = _H.unpack_from(data)[0] if len(data) >= 4 else None
            if mid == NAT_FRAMEOFDATA:
                self._on_frame(data, t_arrival, source)
            elif mid == NAT_SERVERINFO:
                self._on_server_info(parse_server_info(data))
            elif mid == NAT_MODELDEF and self.version is not None:
                descs = parse_modeldef(data, self.version)
                self.bodies = {d.id: d.name for d in descs}
                if self.cfg.rigid_body in self.bodies:
                    log.info("NatNet rigid body %d is %r", self.cfg.rigid_body,
                             self.bodies[self.cfg.rigid_body])
                else:
                    log.warning("NatNet server describes rigid bodies %s, not %d",
                                sorted(self.bodies), self.cfg.rigid_body)
            elif mid is None:
                raise NatNetError(f"{len(data)}-byte packet: shorter than the 4-byte header")
            else:
                c.other += 1
        except NatNetError as exc:
            self._malformed(str(exc))

    def _on_server_info(self, info: ServerInfo) -> None:
        c = self.counters
        c.server_infos += 1
        if info.version < (3, 0):
            self._malformed(f"server streams NatNet {info.version[0]}.{info.version[1]}; "
                            "3.0 or later needed")
            return
        if self.server_info is None or info.version != self.server_info.version:
            log.info("NatNet server %s %s streams NatNet %d.%d", info.application,
                     ".".join(map(str, info.server_version)), *info.version)
        first = self.server_info is None
        self.server_info = info
        self.connected.set()
        if first:
            self._send(_packet(NAT_REQUEST_MODELDEF))

    def _on_frame(self, data: bytes, t_arrival: float, source: tuple) -> None:
        c = self.counters
        if self.version is None:
            c.before_version += 1
            return
        if source != self._source and t_arrival - self._source_t < SOURCE_SILENCE:
            c.foreign_source += 1  # not even parsed: a flood costs what its reads cost
            if c.foreign_source == 1 or c.foreign_source % 1000 == 0:
                log.warning("NatNet frames from %s:%d ignored: the stream comes from %s:%d "
                            "(%d ignored so far)", *source[:2], *self._source[:2], c.foreign_source)
            return
        rb_id = self.cfg.rigid_body
        fields = frame_fields(data, self.version, rb_id)
        frame_number, bodies, timestamp = fields[0], fields[1], fields[4]
        c.frames += 1
        if source == self._source:
            self._source_t = t_arrival  # the stream flows, with our body or without it
        if not bodies:
            c.missing_body += 1
            if not self._warned_missing:
                self._warned_missing = True
                log.warning("NatNet frame %d has no rigid body %d (has %s)", frame_number,
                            rb_id, [b.id for b in parse_frame(data, self.version).rigid_bodies])
            return
        (body,) = bodies
        if source != self._source:
            if self._source is not None:
                log.warning("NatNet stream now from %s:%d (%s:%d silent %.2f s)", *source[:2],
                            *self._source[:2], t_arrival - self._source_t)
            self._source, self._source_t = source, t_arrival
        if not body.tracking_valid:
            c.not_tracked += 1
        p, q = _to_ned(self._axes, body.position, body.q_xyzw)
        t_data = self._clock_map.arrival(timestamp, t_arrival)
        pose = MocapPose(t_data - self.cfg.latency, p, q, frame_number,
                         body.tracking_valid, body.mean_error, t_arrival)
        self.late = t_arrival - t_data >= LATE
        c.poses += 1
        try:
            self.on_pose(pose)
        except Exception:  # the consumer's bug must not stop the mocap stream
            c.callback_errors += 1
            if c.callback_errors == 1 or c.callback_errors % 1000 == 0:
                log.exception("NatNet pose consumer raised (%d so far)", c.callback_errors)

    def _malformed(self, why: str) -> None:
        c = self.counters
        c.malformed += 1
        c.last_error = why
        if c.malformed == 1 or c.malformed % 100 == 0:
            log.warning("NatNet: ignored malformed packet: %s (%d so far)", why, c.malformed)
