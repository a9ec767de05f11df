"""The companion's MAVLink 2 link to its autopilot, on asyncio.

Transports (``LinkConfig.url``):

* ``udpin:HOST:PORT``: bind HOST:PORT and answer the address the vehicle sends from
  (PX4 SITL sends from 14580 to the offboard port 14540). Until the vehicle has been
  heard there is nobody to send to, and sends are dropped (counted).
* ``udpout:HOST:PORT``: send to HOST:PORT (a vehicle that binds its port and answers
  whoever talks to it, e.g. the plant's local port or a MAVLink router).
* ``tcp:HOST:PORT``: connect; on a refused or dropped connection, reconnect with backoff.
* ``serial:DEVICE:BAUD``: a PX4 TELEM / ArduPilot SERIAL port via ``serial_asyncio_fast``;
  reopened the same way when the device goes away.

The wire format is pymavlink's generated ardupilotmega dialect (its structs, field
orders and CRC extras), coded here without pymavlink's per-message objects, which cost
tens of microseconds a message in pure Python: received frames are cut out of the bytes
and CRC-checked by message id, and only the messages the link handles are unpacked, each
with the dialect's precompiled struct; sent frames are packed the same way, byte for
byte what pymavlink's ``pack`` makes. mavutil's connections block and stay off the
loop. Nothing here blocks: datagram sends are non-blocking, stream writes are buffered
with a bounded backlog (a serial line gets at most ~0.1 s of queued bytes; beyond that
new messages are dropped and counted rather than delivered late).

Receiving: telemetry only from the autopilot component (1) of ``cfg.system_id`` is
decoded into :class:`companion.flight.values.VehicleTelemetry`; everything else is counted as
foreign. Malformed bytes are counted, never fatal. With ``cfg.signing_key`` every
message we send is signed and only correctly signed input is accepted (see
:class:`_SignatureCheck`). TIMESYNC requests from the vehicle are answered with our
clock, the same clock that stamps forwarded mocap poses, so PX4's timesync can map our
``usec`` stamps onto its own time (PROTOCOLS.md section 2.2).
"""
from __future__ import annotations

import asyncio
import collections
import dataclasses
import functools
import hashlib
import logging
import math
import os
import socket
import stat
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

try:  # pymavlink's own dependency: CRC-16/MCRF4XX in C
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover - pymavlink then falls back to pure Python too
    def _crc16(data: bytes) -> int:
        return mavlink.x25crc(data).crc

from companion.flight.autopilot import Flavour, flavour
from companion.config import LinkConfig
from companion.flight.values import MocapPose, Vec3, VehicleTelemetry
from fields.rotation import quat_to_euler_parts

__all__ = ["MavlinkLink", "BootClock", "LinkError", "HeartbeatTimeout", "LinkUrl", "LinkStats", "CommandResult", "parse_url",
           "load_signing_key"]

log = logging.getLogger("companion.link")

AUTOPILOT_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1
HEARTBEAT_PERIOD = 1.0  # s
STATUS_TEXT_GRACE = 0.1  # s: wait this long after a refusal for the autopilot's reason
RECONNECT_MIN, RECONNECT_MAX = 0.2, 2.0  # s, stream reconnect backoff
CONNECT_TIMEOUT = 5.0  # s, one TCP connect attempt
TCP_BACKLOG_LIMIT = 64 * 1024  # bytes queued for the socket before sends are dropped
SERIAL_BACKLOG_S = 0.1  # s of line time queued before sends are dropped

# Covariance of forwarded mocap poses (upper triangle of x, y, z, roll, pitch, yaw;
# diagonal at 0, 6, 11, 15, 18, 20). OptiTrack/Vicon rigid bodies are good to about a
# millimetre; 1 cm covers calibration error and the ~5 ms stamp jitter at 1 m/s. 0.02 rad
# (~1 deg) is what a few millimetres of marker error give over a 20 cm marker baseline.
# A frame whose reported mean marker error is larger uses that instead. PX4 floors these
# with EKF2_EVP_NOISE / EKF2_EVA_NOISE, ArduPilot with VISO_POS_M_NSE / VISO_YAW_M_NSE.
VISION_POS_SIGMA = 0.01  # m
VISION_ATT_SIGMA = 0.02  # rad
_COV_DIAG = (0, 6, 11, 15, 18, 20)
_UNKNOWN_VELOCITY_COV = (math.nan,) + (0.0,) * 20  # ODOMETRY: NaN first = velocity unknown

MAV_FRAME_BODY_FRD = 12
MAV_FRAME_LOCAL_FRD = 20
MAV_ESTIMATOR_TYPE_VISION = 2
MAV_RESULT_IN_PROGRESS = 5
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_MODE_FLAG_SAFETY_ARMED = 128

# MAV_PARAM_TYPE of the integer types -> struct format, for PX4's bytewise encoding
# (the integer's bytes sit in the float field; ArduPilot casts the value instead).
_INT_PARAM_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}
_MAV_PARAM_TYPE_REAL32 = 9

_SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z
_NEW_STREAM_WINDOW = 60 * 100_000  # one minute in 10 us units (mavlink.io signing rules)

# MAVLink framing (https://mavlink.io/en/guide/serialization.html). A MAVLink 2 frame is a
# 10-byte header (magic, payload length, incompat flags, compat flags, seq, sysid, compid,
# 24-bit message id), the payload, a 2-byte CRC and, if signed, a 13-byte signature; a
# MAVLink 1 frame has a 6-byte header (magic, length, seq, sysid, compid, 8-bit id).
_V2, _V1 = mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_V2_HEADER_LEN, _V1_HEADER_LEN = 10, 6
_V2_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGN_STAMP = struct.Struct("<BQ")  # link id, then the low 6 bytes of the stamp are sent
_MESSAGES = mavlink.mavlink_map  # message id -> pymavlink's generated class
_BY_NAME = {cls.msgname: cls for cls in _MESSAGES.values()}
# The CRC of a frame covers a per-message byte (CRC_EXTRA) that is never sent.
_CRC_EXTRA = {msgid: bytes([cls.crc_extra]) for msgid, cls in _MESSAGES.items()}


class LinkError(Exception):
    """The link cannot be set up or used as configured; the message says why."""


class HeartbeatTimeout(LinkError, TimeoutError):
    """No HEARTBEAT from the vehicle in time (also a TimeoutError for generic callers)."""


@dataclass(frozen=True)
class LinkUrl:
    """A parsed ``LinkConfig.url``: scheme udpin/udpout/tcp with host and port, or
    serial with device and baud."""

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


_URL_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or serial:DEVICE:BAUD"


def parse_url(url: str) -> LinkUrl:
    """Parse a MAVLink link URL; LinkError says what is wrong with a bad one."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpin", "udpout", "tcp", "serial"):
        raise LinkError(f"MAVLink URL {url!r}: unknown scheme {scheme!r}; expected {_URL_FORMS}")
    head, sep, tail = rest.rpartition(":")
    what = "BAUD" if scheme == "serial" else "PORT"
    if not sep or not head:
        raise LinkError(f"MAVLink URL {url!r}: expected {scheme}:"
                        f"{'DEVICE' if scheme == 'serial' else 'HOST'}:{what}")
    try:
        number = int(tail)
    except ValueError:
        number = -1
    if scheme == "serial":
        if number <= 0:
            raise LinkError(f"MAVLink URL {url!r}: baud rate {tail!r} is not a positive integer")
        return LinkUrl(scheme, device=head, baud=number)
    if not 1 <= number <= 65535:
        raise LinkError(f"MAVLink URL {url!r}: port {tail!r} is not in 1..65535")
    host = head[1:-1] if head.startswith("[") and head.endswith("]") else head  # [::1]
    return LinkUrl(scheme, host=host, port=number)


def load_signing_key(path: str) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``: 32 raw bytes or 64 hex characters.

    The key lets anyone fly the vehicle, so a file that group or others may read or
    write is refused, as ssh refuses a private key with loose permissions."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise LinkError(f"MAVLink signing key {path}: {exc.strerror}") from None
    if st.st_mode & 0o077:
        raise LinkError(f"MAVLink signing key {path} is accessible to group/others (mode "
                        f"{stat.S_IMODE(st.st_mode):04o}); chmod 600 it")
    try:
        with open(path, "rb") as f:
            data = f.read(200)
    except OSError as exc:
        raise LinkError(f"MAVLink signing key {path}: {exc.strerror}") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise LinkError(f"MAVLink signing key {path}: expected 32 raw bytes or 64 hex characters, "
                    f"found {len(data)} bytes")


def _signing_now() -> int:
    """Signing timestamp from the wall clock: 10 us units since 2015-01-01."""
    return int((time.time() - _SIGNING_EPOCH) * 100_000)


class _SignatureCheck:
    """Receive side of MAVLink 2 signing (https://mavlink.io/en/guide/message_signing.html).

    Trailer: link_id (1), timestamp (6, 10 us units), first 6 bytes of
    SHA-256(key || frame..CRC || link_id || timestamp). Per (link_id, sysid, compid) the
    timestamp must increase; a new stream more than a minute behind is stale. Unlike
    pymavlink's ``check_signature``, which records a stream's timestamp before checking
    the signature, a timestamp is recorded only once the signature verified, so one
    forged frame with a far-future stamp cannot lock the vehicle's real stream out."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        self.timestamp = _signing_now()  # ratchets to the newest accepted stamp
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes, system: int, component: int) -> str | None:
        """None if the frame (as on the wire) from system/component is correctly signed
        and fresh, else the reason it is not."""
        if not (frame[0] == _V2 and frame[2] & _SIGNED and len(frame) > _SIGNATURE_LEN):
            return "unsigned"
        if hashlib.sha256(self.key + frame[:-6]).digest()[:6] != frame[-6:]:
            return "bad signature"
        lo, hi = struct.unpack("<IH", frame[-12:-6])
        stamp = lo | hi << 32
        stream = (frame[-13], system, component)
        last = self._streams.get(stream)
        if stamp <= (last if last is not None else self.timestamp - _NEW_STREAM_WINDOW):
            return "replayed"
        self._streams[stream] = stamp
        self.timestamp = max(self.timestamp, stamp)
        return None


class _Decoded:
    """Base of the decoded messages (named tuples of their fields): ``get_type()`` as
    pymavlink's messages have it, which ``mavutil.mode_string_v10`` asks for."""

    __slots__ = ()
    msgname = ""

    def get_type(self) -> str:
        return self.msgname


class _Codec:
    """One message of the dialect, coded with pymavlink's generated struct, field order
    and CRC extra, without its message objects.

    Fields go on the wire sorted by type size (``ordered_fieldnames``), not in the
    constructor's order: ``orders[i]`` is the wire slot of constructor argument i, and
    ``lengths[j]`` the number of struct values of wire field j (an array's elements; a
    char array is one bytes value)."""

    def __init__(self, cls) -> None:
        self.name, self.id = cls.msgname, cls.id
        self.crc_extra = _CRC_EXTRA[cls.id]
        self._struct = cls.unpacker
        self.size = cls.unpacker.size
        wire_to_arg = sorted(range(len(cls.orders)), key=cls.orders.__getitem__)
        self._args = tuple((i, cls.lengths[j]) for j, i in enumerate(wire_to_arg))
        # pymavlink's *_encode methods default the trailing (extension) arguments.
        encode = getattr(mavlink.MAVLink, cls.msgname.lower() + "_encode")
        self._defaults = tuple(encode.__defaults__ or ())
        spans, start = [], 0
        for j, i in enumerate(wire_to_arg):
            spans.append((start, cls.lengths[j], cls.fieldtypes[i] == "char"))
            start += cls.lengths[j]
        # None: every field one number, and a payload unpacks straight into the tuple
        self._spans = None if all(n == 1 and not char for _, n, char in spans) else tuple(spans)
        fields = collections.namedtuple(cls.msgname, cls.ordered_fieldnames)
        self._type = type(cls.msgname, (fields, _Decoded), {"__slots__": (),
                                                             "msgname": cls.msgname})

    def decode(self, frame: bytes, start: int, length: int):
        """The fields of the payload frame[start:start + length] as a named tuple, as
        pymavlink decodes them: MAVLink 2 drops a payload's trailing zero bytes, so a short
        payload is zero-filled (MAVLink 1 frames and older senders lack the extension
        fields too), bytes beyond the struct are ignored, arrays are lists and char
        arrays str."""
        if length >= self.size:
            values = self._struct.unpack_from(frame, start)
        else:
            values = self._struct.unpack(frame[start:start + length] + bytes(self.size - length))
        if self._spans is None:
            return self._type._make(values)
        out = []
        for k, n, char in self._spans:
            v = values[k] if n == 1 else list(values[k:k + n])
            # a C string: up to the first NUL (pymavlink decodes it the same way)
            out.append(v.split(b"\0", 1)[0].decode("ascii", "replace") if char else v)
        return self._type._make(out)

    def payload(self, args: tuple) -> bytes:
        """The MAVLink 2 payload of the message with the arguments of pymavlink's
        ``<name>_encode`` (trailing ones defaulted as there): trailing zero bytes are
        dropped, one byte is always sent."""
        missing = len(self._args) - len(args)
        if missing > 0:
            args += self._defaults[len(self._defaults) - missing:]
        flat = []
        for i, n in self._args:
            if n == 1:
                flat.append(args[i])
            else:
                flat.extend(args[i][:n])
        raw = self._struct.pack(*flat)
        return raw.rstrip(b"\0") or raw[:1]


@functools.cache  # one per message type: each builds a named tuple class
def _codec(name: str) -> _Codec:
    return _Codec(_BY_NAME[name])


_HEARTBEAT = _codec("HEARTBEAT")
_SET_ATTITUDE_TARGET = _codec("SET_ATTITUDE_TARGET")
_SET_GPS_GLOBAL_ORIGIN = _codec("SET_GPS_GLOBAL_ORIGIN")
_VISION_POSITION_ESTIMATE = _codec("VISION_POSITION_ESTIMATE")
_ODOMETRY = _codec("ODOMETRY")
_COMMAND_LONG = _codec("COMMAND_LONG")
_PARAM_REQUEST_READ = _codec("PARAM_REQUEST_READ")
_PARAM_SET = _codec("PARAM_SET")
_TIMESYNC = _codec("TIMESYNC")


def _next_start(buf: bytes, start: int) -> int:
    """Index of the first MAVLink frame start (either magic) at or after start, or len(buf)."""
    a, b = buf.find(_V2, start), buf.find(_V1, start)
    if a < 0:
        return b if b >= 0 else len(buf)
    return a if b < 0 or a < b else b


class _Framer:
    """Cuts MAVLink 1 and 2 frames out of received bytes as pymavlink's robust parser
    does: the bytes before a frame start are one piece of junk, a frame is as long as
    its header says (so a false start swallows the bytes after it), and an incomplete
    frame is held for the next bytes. Nothing is checked or decoded here."""

    def __init__(self) -> None:
        self._held = b""

    def buf_len(self) -> int:
        """Bytes held: the start of a frame still incomplete."""
        return len(self._held)

    def drop(self) -> None:
        self._held = b""

    def split(self, data: bytes) -> list:
        """The whole frames (bytes) and junk (its length in bytes, an int) in data, in
        order, after what was held; an incomplete frame at the end is held."""
        buf = self._held + data if self._held else data
        n, pos, out = len(buf), 0, []
        while pos < n:
            magic = buf[pos]
            if magic != _V2 and magic != _V1:
                end = _next_start(buf, pos + 1)
                out.append(end - pos)
                pos = end
                continue
            if n - pos < 3:
                break
            if magic == _V2:
                size = _V2_HEADER_LEN + buf[pos + 1] + 2
                if buf[pos + 2] & _SIGNED:
                    size += _SIGNATURE_LEN
            else:
                size = _V1_HEADER_LEN + buf[pos + 1] + 2
            if n - pos < size:
                break
            out.append(buf[pos:pos + size])
            pos += size
        self._held = buf[pos:]
        return out


@dataclass
class LinkStats:
    """Live counters of one link (a snapshot is returned by :attr:`MavlinkLink.stats`)."""

    rx: int = 0                 # messages accepted (any source)
    tx: int = 0                 # messages handed to the transport
    bad: int = 0                # malformed input: junk bytes, frames failing length/CRC
    unsigned_rejected: int = 0  # signing on: unsigned messages dropped
    bad_signature: int = 0      # signing on: wrong key or forged
    replayed: int = 0           # signing on: old or repeated timestamp
    foreign: int = 0            # well-formed, but not from the vehicle's autopilot
    tx_dropped: int = 0         # no peer yet, stream down, or its backlog full
    vision_skipped: int = 0     # mocap poses not forwarded (tracking lost / not finite)
    connects: int = 0           # stream connections made (tcp/serial; > 1 = reconnected)
    callback_errors: int = 0    # exceptions raised by on_* callbacks (logged, swallowed)


@dataclass(frozen=True)
class CommandResult:
    """Outcome of :meth:`MavlinkLink.command_long`: result is the MAV_RESULT of the
    matching COMMAND_ACK, or None if none came after ``tries`` sends; text names the
    result and carries the autopilot's STATUSTEXT reason when it gave one."""

    command: int
    result: int | None
    tries: int
    text: str = ""

    @property
    def ok(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED


@dataclass
class _Pending:
    """One command awaiting its COMMAND_ACK; status texts seen meanwhile are kept."""

    acks: asyncio.Queue
    texts: list
    text_arrived: asyncio.Event


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _flavour_or_none(autopilot: int) -> Flavour | None:
    try:
        return flavour(autopilot)
    except ValueError:
        return None


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


_new_object = object.__new__


class BootClock:
    """Maps the autopilot's ``time_boot_ms`` stamps onto the companion clock: the
    offset is the least arrival-minus-stamp seen (the message that came fastest), let
    to grow by the clocks' measured skew plus DRIFT; a stamp going back is a reboot, and
    starts over. So a sample's time excludes the link's delay back to us, which the
    attitude response must not count as the autopilot's.

    The skew is measured: two crystals part by up to 100 ppm, but a simulated autopilot
    keeps its own time -- PX4 SIH in lockstep ran at 0.985-0.991 of the wall, ArduPilot's
    SITL slows on a loaded host -- and an offset held to 100 ppm there falls behind by
    10 ms a second: half a minute in, every attitude report was stamped 0.3 s before it
    was sent, and the attitude response identified from them led its command. The skew
    is the Theil-Sen slope of the least arrival-minus-stamp of each BUCKET_S of stamps
    over the last BUCKETS of them (robust to a bucket whose messages all came late, as
    after the process was held)."""

    DRIFT = 1e-4  # s per s of stamps: beyond the measured skew
    BUCKET_S = 1.0  # s of autopilot time per bucket
    BUCKETS = 10  # buckets the skew is measured over (a simulator's pace changes slowly)
    MIN_BUCKETS = 4
    MAX_SKEW = 0.05  # s per s: faster or slower than that, a clock is broken, not skewed

    def __init__(self) -> None:
        self._offset: float | None = None
        self._last = 0.0  # the last sample's stamp
        self.skew = 0.0  # d(arrival - stamp)/d(stamp): 0.01 is an autopilot 1 % slow
        # The envelope's arrival - stamp at stamp 0 (s); -inf until the skew is measured.
        self._intercept = -math.inf
        self._bucket: list | None = None  # [index, stamp, least offset] being filled
        self._minima: collections.deque = collections.deque(maxlen=self.BUCKETS)

    def local(self, stamp: float, arrival: float) -> float:
        """Companion time (s) of an autopilot stamp (s since its boot) that arrived then."""
        off = arrival - stamp
        if self._offset is None or stamp < self._last:
            self._offset, self.skew, self._intercept, self._bucket = off, 0.0, -math.inf, None
            self._minima.clear()
        else:
            grow = (self.skew + self.DRIFT) * (stamp - self._last)
            # Not below the buckets' envelope either: before the skew was known the
            # offset grew by DRIFT alone, and would never catch up.
            floor = self._intercept + self.skew * stamp
            self._offset = min(max(self._offset + grow, floor), off)
        self._last = stamp
        self._note(stamp, off)
        return stamp + self._offset

    def _note(self, stamp: float, off: float) -> None:
        index = int(stamp // self.BUCKET_S)
        b = self._bucket
        if b is not None and b[0] == index:
            if off < b[2]:
                b[1], b[2] = stamp, off
            return
        if b is not None:
            self._minima.append((b[1], b[2]))
            if len(self._minima) >= self.MIN_BUCKETS:
                m = list(self._minima)
                slopes = sorted((o2 - o1) / (s2 - s1) for i, (s1, o1) in enumerate(m)
                                for s2, o2 in m[i + 1:] if s2 > s1)
                if slopes:
                    mid = slopes[len(slopes) // 2]
                    self.skew = min(max(mid, -self.MAX_SKEW), self.MAX_SKEW)
                    icpt = sorted(o - self.skew * s for s, o in m)
                    self._intercept = icpt[len(icpt) // 2]
        self._bucket = [index, stamp, off]


class _Datagrams(asyncio.DatagramProtocol):
    """Hands each datagram to the link, then drains the socket: asyncio reads one
    datagram per loop pass, so what arrives together (an autopilot sends its streams
    due at one instant back to back) would take a pass each, and after the process was
    not scheduled for a while the tick after it would see the telemetry queued
    meanwhile one pass at a time, the newest last. Read through a duplicate of the
    transport's socket (the transport's own is not exposed), on the same queue."""

    DRAIN = 64  # datagrams read per wake-up at most: a flood cannot hold the loop

    def __init__(self, link: "MavlinkLink") -> None:
        self.link = link
        self._sock: socket.socket | None = None

    def connection_made(self, transport) -> None:
        ts = transport.get_extra_info("socket")
        self._sock = socket.socket(ts.family, ts.type, ts.proto, fileno=os.dup(ts.fileno()))
        self._sock.setblocking(False)

    def connection_lost(self, exc) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def datagram_received(self, data: bytes, addr) -> None:
        link = self.link
        link._datagram(data, addr)
        if self._sock is None:
            return
        recv = self._sock.recvfrom
        for _ in range(self.DRAIN):
            try:
                data, addr = recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # a pending ICMP error (udpout, the vehicle not listening yet):
                return       # read here instead of by the transport, which only logs it
            link._datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while the vehicle is not listening (udpout): expected.
        log.debug("MAVLink UDP: %s", exc)


class MavlinkLink:
    """MAVLink 2 link to one vehicle (autopilot component 1 of ``cfg.system_id``).

    ``clock`` (s, monotonic) stamps telemetry and answers TIMESYNC; mocap poses passed to
    :meth:`send_vision` must be on the same clock. ``tlog(t_unix_usec, raw)`` is called
    with every message accepted or sent (the raw frame as on the wire), e.g. to write a
    .tlog (8-byte big-endian time, then the frame). Callbacks ``on_telemetry(tel)``,
    ``on_imu(t, accel_body)`` and ``on_status_text(severity, text)`` run on the loop and
    must not block; an exception in one is logged and counted, never propagated."""

    def __init__(self, cfg: LinkConfig, *, clock: Callable[[], float] = time.monotonic,
                 tlog: Callable[[int, bytes], None] | None = None) -> None:
        self.cfg = cfg
        self.url = parse_url(cfg.url)
        self._clock = clock
        self._tlog = tlog
        key = load_signing_key(cfg.signing_key) if cfg.signing_key else None
        self._key = key  # signs every message we send (link id 0)
        self._check = _SignatureCheck(key) if key is not None else None
        self._sign_stamp = _signing_now()  # of our next signed message (10 us units)
        self._seq = 0  # of our next message, mod 256
        self._parser = self._new_parser()
        self._flavour: Flavour | None = None if cfg.autopilot == "auto" else flavour(cfg.autopilot)
        self._autopilot: int | None = None
        # The latest value of every VehicleTelemetry field, set in place per message; a
        # VehicleTelemetry is built only when one is asked for (see telemetry).
        self._tel: dict = dict(vars(VehicleTelemetry()))
        self._boot_clock = BootClock()
        self._last_heartbeat: float | None = None
        self._heartbeat_seen = asyncio.Event()
        self._stats = LinkStats()
        self._pending: dict[int, _Pending] = {}
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._param_waiters: dict[str, asyncio.Queue] = {}
        self._param_locks: dict[str, asyncio.Lock] = {}
        self._param_types: dict[str, int] = {}
        self._transport: asyncio.DatagramTransport | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._backlog_limit = TCP_BACKLOG_LIMIT
        self._peer = None  # udpin: where the vehicle was last heard from
        self._tasks: list[asyncio.Task] = []
        self._last_error = ""
        self._closed = True
        self.on_telemetry: Callable[[VehicleTelemetry], None] | None = None
        self.on_imu: Callable[[float, Vec3], None] | None = None
        self.on_status_text: Callable[[int, str], None] | None = None
        self.origin: tuple | None = None  # GPS_GLOBAL_ORIGIN (lat, lon deg; alt m) once heard
        self.prearm_ok: bool | None = None  # SYS_STATUS pre-arm check health (None: unreported)
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "ATTITUDE": self._on_attitude,
            "ATTITUDE_QUATERNION": self._on_attitude_quaternion,
            "HIGHRES_IMU": self._on_highres_imu,
            "LOCAL_POSITION_NED": self._on_local_position,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "SYS_STATUS": self._on_sys_status,
            "GPS_GLOBAL_ORIGIN": self._on_gps_global_origin,
            "STATUSTEXT": self._on_status_text,
            "COMMAND_ACK": self._on_command_ack,
            "PARAM_VALUE": self._on_param_value,
            "TIMESYNC": self._on_timesync,
        }
        # message id -> (codec, handler): only these messages are unpacked
        self._receivers = {_BY_NAME[name].id: (_codec(name), handler)
                           for name, handler in self._handlers.items()}

    # ---- lifecycle -----------------------------------------------------------------------
    async def open(self) -> None:
        """Open the transport and start the 1 Hz heartbeat. UDP bind failures raise
        LinkError; tcp/serial keep trying to connect in the background."""
        loop = asyncio.get_running_loop()
        u = self.url
        self._closed = False
        try:
            if u.scheme == "udpin":
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=(u.host, u.port))
            elif u.scheme == "udpout":
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), remote_addr=(u.host, u.port))
            elif u.scheme == "tcp":
                self._tasks.append(asyncio.create_task(self._run_stream(self._connect_tcp)))
            else:
                # 10 bits per byte on the line; keep at most SERIAL_BACKLOG_S of it queued.
                self._backlog_limit = max(256, int(u.baud / 10 * SERIAL_BACKLOG_S))
                self._tasks.append(asyncio.create_task(self._run_stream(self._connect_serial)))
        except OSError as exc:
            self._closed = True
            raise LinkError(f"MAVLink {self.cfg.url}: {exc.strerror or exc}") from None
        self._tasks.append(asyncio.create_task(self._heartbeat_loop()))
        log.info("MAVLink link %s open (system %d, signing %s)", self.cfg.url, self.cfg.system_id,
                 "on" if self._check else "off")

    async def close(self) -> None:
        self._closed = True
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
        self._tasks.clear()
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    async def __aenter__(self) -> "MavlinkLink":
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # ---- state ---------------------------------------------------------------------------
    @property
    def telemetry(self) -> VehicleTelemetry:
        """Latest telemetry, heartbeat_age (s) from the clock now."""
        # Read every control tick. Built as copy.copy builds a copy (a bare instance, its
        # dict filled): ~1 us, where VehicleTelemetry(**fields) costs ~3 (the frozen
        # __init__ sets field by field) and dataclasses.replace ~8.
        tel = _new_object(VehicleTelemetry)
        fields = tel.__dict__
        fields.update(self._tel)
        if self._last_heartbeat is not None:
            fields["heartbeat_age"] = self._clock() - self._last_heartbeat
        return tel

    @property
    def autopilot(self) -> int | None:
        """HEARTBEAT.autopilot (MAV_AUTOPILOT) of the vehicle; None until heard."""
        return self._autopilot

    @property
    def flavour(self) -> Flavour | None:
        """Configured flavour, or the one the vehicle's HEARTBEAT names (auto)."""
        return self._flavour

    @property
    def stats(self) -> LinkStats:
        return dataclasses.replace(self._stats)

    async def wait_heartbeat(self, timeout: float) -> int:
        """Wait for the vehicle's HEARTBEAT; returns its MAV_AUTOPILOT. On timeout raises
        HeartbeatTimeout, which says what was heard instead (rejected, malformed, ...)."""
        try:
            await asyncio.wait_for(self._heartbeat_seen.wait(), timeout)
        except TimeoutError:
            s = self._stats
            hints = [f"{n} {what}" for n, what in ((s.rx, "messages accepted"),
                                                    (s.bad, "malformed"),
                                                    (s.unsigned_rejected, "unsigned rejected"),
                                                    (s.bad_signature, "bad signature"),
                                                    (s.foreign, "from other systems")) if n]
            if self._last_error:
                hints.append(f"last error: {self._last_error}")
            raise HeartbeatTimeout(f"no HEARTBEAT from system {self.cfg.system_id} within {timeout:g} s "
                            f"on {self.cfg.url}" + (f" ({'; '.join(hints)})" if hints else ""))
        return self._autopilot

    # ---- receive -------------------------------------------------------------------------
    def _new_parser(self) -> _Framer:
        return _Framer()

    def _datagram(self, data: bytes, addr) -> None:
        if self._feed(data, datagram=True) and self.url.scheme == "udpin" and addr != self._peer:
            # Only a valid (and, with signing, verified) message from the vehicle moves the
            # reply address, so junk from elsewhere cannot divert our setpoints.
            log.info("MAVLink %s: vehicle at %s:%d", self.cfg.url, *addr[:2])
            self._peer = addr

    def _feed(self, data: bytes, datagram: bool) -> bool:
        """Take in received bytes; True if a message from the vehicle's autopilot was
        accepted.

        A datagram holds whole frames, so a partial frame at its end is junk; a stream
        chunk (datagram=False) keeps it for the next chunk."""
        parser = self._parser
        from_vehicle = False
        for piece in parser.split(data):
            if piece.__class__ is int:
                self._count_bad(f"{piece} bytes before a frame start")
            else:
                from_vehicle |= self._accept(piece)
        if datagram and parser.buf_len():
            self._count_bad(f"{parser.buf_len()} trailing bytes of a partial frame")
            parser.drop()
        return from_vehicle

    def _count_bad(self, why: str) -> None:
        n = self._stats.bad = self._stats.bad + 1
        if n == 1 or n % 1000 == 0:
            log.warning("MAVLink %s: ignored malformed input (%d so far): %s", self.cfg.url, n, why)

    def _accept(self, frame: bytes) -> bool:
        """Check one whole frame and hand it on; True if it came from the vehicle's
        autopilot. Every frame is CRC-checked (and, with signing, verified) and goes to
        the tlog as received; only the messages in _handlers are unpacked."""
        if frame[0] == _V2:
            if frame[2] & ~_SIGNED:
                self._count_bad(f"unknown incompat_flags 0x{frame[2]:02x}")
                return False
            start, msgid, system, component = (_V2_HEADER_LEN, frame[7] | frame[8] << 8
                                               | frame[9] << 16, frame[5], frame[6])
        else:
            start, msgid, system, component = _V1_HEADER_LEN, frame[5], frame[3], frame[4]
        end = start + frame[1]
        extra = _CRC_EXTRA.get(msgid)
        # An id outside the dialect has no CRC extra to check against: such a message is
        # passed on undecoded, as pymavlink does (counted, logged, but foreign, see below).
        if extra is not None and _crc16(frame[1:end] + extra) != frame[end] | frame[end + 1] << 8:
            self._count_bad(f"bad CRC (message id {msgid})")
            return False
        if self._check is not None:
            why = self._check.check(frame, system, component)
            if why is not None:
                s = self._stats
                field = {"unsigned": "unsigned_rejected", "bad signature": "bad_signature"}.get(
                    why, "replayed")
                setattr(s, field, getattr(s, field) + 1)
                n = s.unsigned_rejected + s.bad_signature + s.replayed
                if n == 1 or n % 1000 == 0:  # a vehicle without our key sends ~200/s
                    cls = _MESSAGES.get(msgid)
                    log.warning("MAVLink %s: rejected %s from %d/%d: %s (%d rejected so far)",
                                self.cfg.url, cls.msgname if cls else f"message {msgid}",
                                system, component, why, n)
                return False
        self._stats.rx += 1
        if self._tlog is not None:
            self._call(self._tlog, time.time_ns() // 1000, frame)
        if system != self.cfg.system_id or component != AUTOPILOT_COMPID or extra is None:
            # An unchecked frame is nobody's: it must not move the reply address.
            self._stats.foreign += 1
            return False
        receiver = self._receivers.get(msgid)
        if receiver is not None:
            codec, handler = receiver
            handler(codec.decode(frame, start, end - start), self._clock())
        return True

    def _call(self, callback, *args) -> None:
        if callback is None:
            return
        try:
            callback(*args)
        except Exception:  # a consumer's bug must not stop the link
            n = self._stats.callback_errors = self._stats.callback_errors + 1
            if n == 1 or n % 100 == 0:
                log.exception("MAVLink %s: callback %r failed (%d so far)", self.cfg.url,
                              callback, n)

    def _update(self, t: float, **fields) -> None:
        tel = self._tel
        tel.update(fields)
        tel["t"] = t
        if self.on_telemetry is not None:
            self._call(self.on_telemetry, self.telemetry)

    def _on_heartbeat(self, msg, t: float) -> None:
        if self._autopilot != msg.autopilot:
            self._autopilot = msg.autopilot
            if self.cfg.autopilot == "auto":
                self._flavour = _flavour_or_none(msg.autopilot)
                if self._flavour is None:
                    log.warning("MAVLink %s: autopilot %d is neither PX4 nor ArduPilot; offboard "
                                "modes unknown", self.cfg.url, msg.autopilot)
            elif self._flavour is not _flavour_or_none(msg.autopilot):
                log.warning("MAVLink %s: configured for %s but the vehicle reports autopilot %d",
                            self.cfg.url, self._flavour.name, msg.autopilot)
        self._last_heartbeat = t
        self._heartbeat_seen.set()
        fl = self._flavour
        self._update(t, armed=bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
                     in_offboard=fl.in_offboard(msg.custom_mode) if fl is not None else False,
                     mode_name=mavutil.mode_string_v10(msg))

    def _on_attitude(self, msg, t: float) -> None:
        rates = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if self._vector_ok(rates):
            # Timed by the autopilot's stamp, as the attitude: stamped at their arrival,
            # the rates queued while this process was not scheduled (0.7 s of them after
            # a stall) would reach the estimator as the vehicle's rates now.
            self._update(t, body_rates=rates,
                         rates_t=self._boot_clock.local(msg.time_boot_ms / 1000.0, t))

    def _on_attitude_quaternion(self, msg, t: float) -> None:
        q = (msg.q1, msg.q2, msg.q3, msg.q4)
        if self._vector_ok(q):
            self._update(t, q=q, q_t=self._boot_clock.local(msg.time_boot_ms / 1000.0, t))

    def _on_highres_imu(self, msg, t: float) -> None:
        accel = (msg.xacc, msg.yacc, msg.zacc)
        if self._vector_ok(accel):
            self._update(t, accel_body=accel)
            self._call(self.on_imu, t, accel)

    def _on_local_position(self, msg, t: float) -> None:
        p, v = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
        if self._vector_ok(p + v):
            self._update(t, position=p, velocity=v)

    def _on_extended_sys_state(self, msg, t: float) -> None:
        state = msg.landed_state  # 0 undefined (keep what we knew), 1 on ground, 2-4 in air
        if state != mavlink.MAV_LANDED_STATE_UNDEFINED:
            self._update(t, landed=state == mavlink.MAV_LANDED_STATE_ON_GROUND)

    def _on_sys_status(self, msg, t: float) -> None:
        mv = msg.voltage_battery  # mV, UINT16_MAX = unknown
        self._update(t, battery_v=None if mv == 0xFFFF else mv / 1000.0)
        bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        if msg.onboard_control_sensors_present & bit:
            self.prearm_ok = bool(msg.onboard_control_sensors_health & bit)

    def _on_gps_global_origin(self, msg, t: float) -> None:
        lat, lon, alt = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
        if -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0:
            self.origin = (lat, lon, alt)

    def _vector_ok(self, values: tuple) -> bool:
        # Telemetry vectors are float32 on the wire: their sum cannot overflow a double,
        # so it is finite exactly when every value is (and costs one call, not one each).
        if math.isfinite(sum(values)):
            return True
        self._count_bad("non-finite telemetry")
        return False

    def _on_status_text(self, msg, t: float) -> None:
        text = msg.text
        for pending in self._pending.values():
            pending.texts.append(text)
            pending.text_arrived.set()
        self._call(self.on_status_text, msg.severity, text)

    def _on_command_ack(self, msg, t: float) -> None:
        if getattr(msg, "target_system", 0) not in (0, self.cfg.own_system_id):
            return
        pending = self._pending.get(msg.command)
        if pending is not None:
            pending.acks.put_nowait(msg.result)

    def _on_param_value(self, msg, t: float) -> None:
        name = msg.param_id
        self._param_types[name] = msg.param_type
        waiter = self._param_waiters.get(name)
        if waiter is not None:
            waiter.put_nowait(self._decode_param(msg.param_value, msg.param_type))

    def _on_timesync(self, msg, t: float) -> None:
        if msg.tc1 == 0:  # a request: our clock in ns, their ts1 mirrored
            self._send(_TIMESYNC, int(t * 1e9), msg.ts1)

    # ---- send ----------------------------------------------------------------------------
    def _send(self, codec: _Codec, *args) -> bytes:
        """Frame the message (the arguments of pymavlink's ``<name>_encode``) as
        pymavlink's ``pack`` does, signed if we sign, and hand it to the transport."""
        payload = codec.payload(args)
        seq = self._seq
        self._seq = (seq + 1) & 0xFF
        msgid = codec.id
        frame = _V2_HEADER.pack(_V2, len(payload), _SIGNED if self._key is not None else 0, 0,
                                seq, self.cfg.own_system_id, self.cfg.own_component_id,
                                msgid & 0xFFFF, msgid >> 16) + payload
        buf = frame + _CRC.pack(_crc16(frame[1:] + codec.crc_extra))
        if self._key is not None:
            # Never behind the wall clock nor a stamp we accepted (signing rules), so the
            # vehicle never sees our stream as stale, even across restarts.
            stamp = max(self._sign_stamp, _signing_now(), self._check.timestamp)
            self._sign_stamp = stamp + 1
            buf += _SIGN_STAMP.pack(0, stamp)[:7]
            buf += hashlib.sha256(self._key + buf).digest()[:6]
        if self._write(buf):
            self._stats.tx += 1
            if self._tlog is not None:
                self._call(self._tlog, time.time_ns() // 1000, buf)
        else:
            self._stats.tx_dropped += 1
        return buf

    def _write(self, buf: bytes) -> bool:
        if self._closed:
            return False
        if self._transport is not None:
            if self.url.scheme == "udpout":
                self._transport.sendto(buf)
                return True
            if self._peer is None:
                return False
            self._transport.sendto(buf, self._peer)
            return True
        w = self._writer
        if w is None or w.is_closing() or w.transport.get_write_buffer_size() > self._backlog_limit:
            return False
        w.write(buf)
        return True

    async def _heartbeat_loop(self) -> None:
        while True:
            self._send(_HEARTBEAT, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                       mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
            await asyncio.sleep(HEARTBEAT_PERIOD)

    def send_attitude_target(self, type_mask: int, q, body_rates, thrust: float,
                             time_boot_ms: int) -> bytes:
        """SET_ATTITUDE_TARGET to the vehicle: q [w, x, y, z] body-to-NED, body_rates
        rad/s FRD, thrust normalized (autopilot.Flavour.wire gives the fields). Returns
        the encoded frame (also when it could not be sent: see stats.tx_dropped)."""
        roll_rate, pitch_rate, yaw_rate = body_rates
        return self._send(_SET_ATTITUDE_TARGET, int(time_boot_ms) & 0xFFFFFFFF,
                          self.cfg.system_id, AUTOPILOT_COMPID, type_mask, q, roll_rate,
                          pitch_rate, yaw_rate, thrust)

    def send_gps_global_origin(self, lat: float, lon: float, alt: float) -> bytes:
        """SET_GPS_GLOBAL_ORIGIN: the EKF's origin (deg WGS84, m AMSL), which a
        vision-only vehicle never gets from a GPS."""
        return self._send(_SET_GPS_GLOBAL_ORIGIN, self.cfg.system_id, int(round(lat * 1e7)),
                          int(round(lon * 1e7)), int(round(alt * 1e3)), int(time.time() * 1e6))

    def send_vision(self, pose: MocapPose, kind: str = "vision") -> bytes:
        """Forward a mocap pose (NED, [w, x, y, z] body-to-NED) to the autopilot's EKF.

        kind "vision": VISION_POSITION_ESTIMATE (x, y, z, Z-Y-X roll, pitch, yaw);
        "odometry": ODOMETRY in MAV_FRAME_LOCAL_FRD with twist frame BODY_FRD and
        estimator type VISION (what PX4 EKF2 fuses; ArduPilot takes only LOCAL_FRD/BODY_FRD),
        velocities NaN = not provided (PX4 skips non-finite fields; ArduPilot's EKF3
        drops a NaN velocity). usec = pose.t (the exposure time on our clock) in us.
        Poses without valid tracking or with non-finite values are not sent (counted in
        stats.vision_skipped); returns the frame, or b"" for a skipped pose."""
        if kind not in ("vision", "odometry"):
            raise ValueError(f"send_vision kind {kind!r}: 'vision' or 'odometry'")
        if not (pose.tracking_valid and _finite(pose.t, *pose.position, *pose.q)
                and any(pose.q)):
            self._stats.vision_skipped += 1
            return b""
        usec = max(0, round(pose.t * 1e6))
        pos_var = max(VISION_POS_SIGMA, pose.mean_error if math.isfinite(pose.mean_error)
                      else 0.0) ** 2
        cov = [0.0] * 21
        for i, var in zip(_COV_DIAG, (pos_var,) * 3 + (VISION_ATT_SIGMA ** 2,) * 3):
            cov[i] = var
        x, y, z = pose.position
        if kind == "vision":
            roll, pitch, yaw = quat_to_euler_parts(pose.q)
            return self._send(_VISION_POSITION_ESTIMATE, usec, x, y, z, roll, pitch, yaw, cov)
        nan = math.nan
        return self._send(_ODOMETRY, usec, MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD, x, y, z,
                          pose.q, nan, nan, nan, nan, nan, nan, cov, _UNKNOWN_VELOCITY_COV,
                          0, MAV_ESTIMATOR_TYPE_VISION, 100)  # reset counter, type, quality

    # ---- commands ------------------------------------------------------------------------
    async def command_long(self, command: int, params7=()) -> CommandResult:
        """COMMAND_LONG to the autopilot until its COMMAND_ACK: up to cfg.command_retries
        sends, cfg.command_timeout s each, confirmation 0, 1, 2, ... IN_PROGRESS acks
        extend the wait without resending. Missing params are 0."""
        params = tuple(float(p) for p in params7)
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG {command}: {len(params)} params, at most 7")
        params += (0.0,) * (7 - len(params))
        cfg = self.cfg
        lock = self._command_locks.setdefault(command, asyncio.Lock())
        async with lock:  # one exchange per command id: acks carry no request id
            pending = _Pending(asyncio.Queue(), [], asyncio.Event())
            self._pending[command] = pending
            try:
                for attempt in range(cfg.command_retries):
                    self._send(_COMMAND_LONG, cfg.system_id, AUTOPILOT_COMPID, command,
                               attempt & 0xFF, *params)
                    result = await self._next_ack(pending)
                    if result is not None:
                        return CommandResult(command, result, attempt + 1,
                                             await self._explain(result, pending))
                return CommandResult(command, None, cfg.command_retries,
                                     f"no COMMAND_ACK after {cfg.command_retries} tries of "
                                     f"{cfg.command_timeout:g} s")
            finally:
                del self._pending[command]

    async def _next_ack(self, pending: _Pending) -> int | None:
        while True:
            try:
                result = await asyncio.wait_for(pending.acks.get(), self.cfg.command_timeout)
            except TimeoutError:
                return None
            if result != MAV_RESULT_IN_PROGRESS:
                return result

    async def _explain(self, result: int, pending: _Pending) -> str:
        if result != mavlink.MAV_RESULT_ACCEPTED and not pending.texts:
            # Autopilots state the reason in a STATUSTEXT sent around the ACK.
            try:
                await asyncio.wait_for(pending.text_arrived.wait(), STATUS_TEXT_GRACE)
            except TimeoutError:
                pass
        return "; ".join([_result_name(result)] + pending.texts)

    async def set_message_interval(self, msg_id: int, hz: float) -> CommandResult:
        """Ask for message msg_id at hz (MAV_CMD_SET_MESSAGE_INTERVAL); hz 0 stops it."""
        interval_us = 1e6 / hz if hz > 0 else -1.0
        return await self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))

    # ---- parameters ----------------------------------------------------------------------
    async def param_get(self, name: str) -> float | None:
        """The parameter's value (integers decoded per autopilot), None if unanswered."""
        pid = self._param_id(name)
        return await self._param_exchange(name, _PARAM_REQUEST_READ, self.cfg.system_id,
                                          AUTOPILOT_COMPID, pid, -1)

    async def param_set(self, name: str, value: float) -> float | None:
        """Set a parameter; returns the value the autopilot reports back (it may have
        refused or rounded: compare), None if unanswered."""
        pid = self._param_id(name)
        ptype = self._param_types.get(name)
        if ptype is None:  # the type decides the wire encoding: learn it first
            if await self.param_get(name) is None:
                return None
            ptype = self._param_types[name]
        wire = self._encode_param(value, ptype)
        return await self._param_exchange(name, _PARAM_SET, self.cfg.system_id,
                                          AUTOPILOT_COMPID, pid, wire, ptype)

    @staticmethod
    def _param_id(name: str) -> bytes:
        try:
            pid = name.encode("ascii")
        except UnicodeEncodeError:
            pid = b""
        if not 1 <= len(pid) <= 16:
            raise ValueError(f"parameter name {name!r}: 1..16 ASCII characters")
        return pid

    async def _param_exchange(self, name: str, codec: _Codec, *args) -> float | None:
        lock = self._param_locks.setdefault(name, asyncio.Lock())
        async with lock:
            waiter: asyncio.Queue = asyncio.Queue()
            self._param_waiters[name] = waiter
            try:
                for _ in range(self.cfg.command_retries):
                    self._send(codec, *args)
                    try:
                        return await asyncio.wait_for(waiter.get(), self.cfg.command_timeout)
                    except TimeoutError:
                        continue
                return None
            finally:
                del self._param_waiters[name]

    def _bytewise(self) -> bool:
        # PX4 puts an integer's bytes in the float (PARAM_ENCODE_BYTEWISE); ArduPilot casts.
        return self._flavour is not None and self._flavour.name == "px4"

    def _decode_param(self, value: float, ptype: int) -> float:
        fmt = _INT_PARAM_FORMATS.get(ptype)
        if fmt is None or not self._bytewise():
            return float(value)
        return float(struct.unpack(fmt, struct.pack("<f", value)[:struct.calcsize(fmt)])[0])

    def _encode_param(self, value: float, ptype: int) -> float:
        fmt = _INT_PARAM_FORMATS.get(ptype)
        if fmt is None:
            return float(value)
        if not self._bytewise():
            return float(round(value))
        raw = struct.pack(fmt, int(round(value))).ljust(4, b"\0")
        return struct.unpack("<f", raw)[0]

    # ---- streams (tcp, serial) ------------------------------------------------------------
    async def _connect_tcp(self):
        u = self.url
        return await asyncio.wait_for(asyncio.open_connection(u.host, u.port), CONNECT_TIMEOUT)

    async def _connect_serial(self):
        import serial_asyncio_fast  # only serial links need it

        u = self.url
        return await serial_asyncio_fast.open_serial_connection(url=u.device, baudrate=u.baud)

    async def _run_stream(self, connect) -> None:
        backoff, failures = RECONNECT_MIN, 0
        while True:
            try:
                reader, writer = await connect()
            except (OSError, TimeoutError, ValueError) as exc:  # SerialException is an OSError
                failures += 1
                self._last_error = str(exc) or type(exc).__name__
                if failures == 1 or failures % 30 == 0:
                    log.warning("MAVLink %s: cannot connect (%s); retrying", self.cfg.url,
                                self._last_error)
                await asyncio.sleep(backoff)
                backoff = min(2 * backoff, RECONNECT_MAX)
                continue
            failures, backoff = 0, RECONNECT_MIN
            self._stats.connects += 1
            self._parser = self._new_parser()  # no partial frame carried across connections
            self._writer = writer
            log.info("MAVLink %s: connected", self.cfg.url)
            try:
                while data := await reader.read(4096):
                    self._feed(data, datagram=False)
                self._last_error = "closed by the peer"
            except OSError as exc:
                self._last_error = str(exc)
            finally:
                self._writer = None
                writer.close()
            log.warning("MAVLink %s: connection lost (%s); reconnecting", self.cfg.url,
                        self._last_error)
            await asyncio.sleep(RECONNECT_MIN)

