"""MAVLink 2 message signing, receive side, as the autopilots enforce it.

https://mavlink.io/en/guide/message_signing.html: the 13-byte trailer is link_id (1),
timestamp (6, units of 10 us since 2015-01-01) and the first 6 bytes of
SHA-256(key || header..CRC || link_id || timestamp). Per (link_id, sysid, compid) stream
the timestamp must strictly increase; a new stream more than a minute behind our own
timestamp is refused.

pymavlink's ``check_signature`` records a stream's timestamp *before* checking the
signature, so one forged packet with a far-future timestamp would lock the real sender
out; here the timestamp advances only after a valid signature, and unsigned, forged and
replayed messages are counted separately.
"""
from __future__ import annotations

import hashlib
import struct
import time
from dataclasses import dataclass

MAVLINK_IFLAG_SIGNED = 0x01
SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z, s since the Unix epoch
NEW_STREAM_WINDOW = 60 * 100_000  # one minute, in 10 us units

# Unsigned messages the autopilots accept with signing on. PX4 (docs mavlink/message_signing):
# HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION. ArduPilot (GCS_Signing.cpp): RADIO_STATUS
# and RADIO (on non-USB channels; this plant has no USB link).
PX4_UNSIGNED_ALLOWED = frozenset({0, 109, 246, 247})
ARDUPILOT_UNSIGNED_ALLOWED = frozenset({109, 166})


def signing_timestamp_now() -> int:
    """Current signing timestamp (10 us units since 2015-01-01) from the wall clock."""
    return int((time.time() - SIGNING_EPOCH) * 100_000)


@dataclass
class SigningCounters:
    accepted_signed: int = 0
    accepted_unsigned: int = 0    # allow-listed ids
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0


class SignatureVerifier:
    """Accept/reject decoded messages by their signature (msg.get_msgbuf() is the frame)."""

    def __init__(self, key: bytes, allow_unsigned: frozenset[int]) -> None:
        if len(key) != 32:
            raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
        self.key = key
        self.allow_unsigned = allow_unsigned
        self.counters = SigningCounters()
        self.timestamp = signing_timestamp_now()  # ratchets to the newest accepted stamp
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, msg) -> tuple[bool, str]:
        """(accepted, reason) for one decoded pymavlink message."""
        c = self.counters
        buf = bytes(msg.get_msgbuf())
        signed = buf[0] == 0xFD and buf[2] & MAVLINK_IFLAG_SIGNED and len(buf) > 13
        if not signed:
            if msg.get_msgId() in self.allow_unsigned:
                c.accepted_unsigned += 1
                return True, "unsigned, allow-listed"
            c.rejected_unsigned += 1
            return False, "unsigned"
        link_id = buf[-13]
        lo, hi = struct.unpack("<IH", buf[-12:-6])
        stamp = lo | (hi << 32)
        digest = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if digest != buf[-6:]:
            c.rejected_bad_signature += 1
            return False, "bad signature"
        key = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self._streams.get(key)
        if (last is not None and stamp <= last) or (
                last is None and stamp + NEW_STREAM_WINDOW < self.timestamp):
            c.rejected_replay += 1
            return False, "replayed or stale timestamp"
        self._streams[key] = stamp
        self.timestamp = max(self.timestamp, stamp)
        c.accepted_signed += 1
        return True, "signed"
