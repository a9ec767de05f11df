"""MAVLink 2 face of one vehicle: decode bytes into core inputs, encode telemetry.

Transport-agnostic and clock-free: ``receive(data, source)`` takes datagrams or stream
chunks (one parser per source keeps partial frames of a TCP stream apart), ``poll()``
emits what is due at the vehicle's simulated time through the ``send`` callable.
Uses pymavlink's generated codec only (``MAVLink(None, sysid, compid)`` + parse_char),
never its blocking connection helpers.

Telemetry defaults follow what PX4 streams on its onboard/offboard link
(``src/modules/mavlink/mavlink_main.cpp``, MAVLINK_MODE_ONBOARD), thinned where the
rate only costs CPU: HEARTBEAT 1 Hz, SYS_STATUS and EXTENDED_SYS_STATE 5 Hz, ATTITUDE,
ATTITUDE_QUATERNION and HIGHRES_IMU 50 Hz, LOCAL_POSITION_NED 30 Hz (only while the
position is valid), ATTITUDE_TARGET 10 Hz. SET_MESSAGE_INTERVAL / REQUEST_MESSAGE
change or trigger them.
"""
from __future__ import annotations

import logging
import math
import struct
from typing import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fields.rotation import euler_to_quat, quat_multiply, quat_to_euler

from .signing import (ARDUPILOT_UNSIGNED_ALLOWED, PX4_UNSIGNED_ALLOWED, SignatureVerifier,
                      signing_timestamp_now)
from .values import (AttitudeTarget, Command, ExternalPose, MavResult, PoseSource, Severity)
from .vehicle import Vehicle

log = logging.getLogger("sitl_plant.mavlink")

MAV_TYPE_QUADROTOR = 2
AUTOPILOT_COMPID = 1
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

DEFAULT_INTERVALS = {  # message id -> s
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 0.2,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.02,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 0.02,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 0.1,
}
MAX_RATE_HZ = 250.0

# ODOMETRY pose frames taken as-is (north-aligned mocap) and those converted from ENU/FLU.
_FRAMES_NED = (1, 20)       # MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD
_FRAMES_ENU = (4, 21)       # MAV_FRAME_LOCAL_ENU, MAV_FRAME_LOCAL_FLU
_Q_NED_ENU = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)  # maps ENU vectors to NED
_Q_FLU_FRD = (0.0, 1.0, 0.0, 0.0)                        # maps FRD vectors to FLU

SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


def _text(s) -> str:
    return s.decode("ascii", "replace") if isinstance(s, (bytes, bytearray)) else str(s)


class MavlinkEndpoint:
    """The vehicle's MAVLink endpoint (autopilot component 1 of system vehicle.sysid)."""

    def __init__(self, vehicle: Vehicle, send: Callable[[bytes], None],
                 signing_key: bytes | None = None, name: str = "") -> None:
        self.vehicle = vehicle
        self.name = name or f"vehicle {vehicle.sysid}"
        self._send = send
        self._tx = mavlink.MAVLink(None, srcSystem=vehicle.sysid, srcComponent=AUTOPILOT_COMPID)
        self._parsers: dict[object, mavlink.MAVLink] = {}
        self.px4 = vehicle.profile == "px4"
        self.verifier: SignatureVerifier | None = None
        self.set_signing_key(signing_key)
        self.intervals = dict(DEFAULT_INTERVALS)
        self._due: dict[int, float] = {mid: vehicle.t for mid in self.intervals}
        self.counters = {"received": 0, "malformed": 0, "rejected_signing": 0,
                         "ignored_input": 0, "sent": 0}
        self._clients: set[tuple[int, int]] = set()
        self._emitters = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: self._highres_imu,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._attitude_target,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
        }
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "VISION_POSITION_ESTIMATE": self._on_vision_position_estimate,
            "ATT_POS_MOCAP": self._on_att_pos_mocap,
            "ODOMETRY": self._on_odometry,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "SETUP_SIGNING": self._on_setup_signing,
            "SET_GPS_GLOBAL_ORIGIN": self._on_set_gps_global_origin,
        }

    def set_signing_key(self, key: bytes | None) -> None:
        """Require and produce MAVLink 2 signatures with key (32 bytes); None disables."""
        sig = self._tx.signing
        if key is None:
            self.verifier = None
            sig.secret_key, sig.sign_outgoing = None, False
            return
        allow = PX4_UNSIGNED_ALLOWED if self.px4 else ARDUPILOT_UNSIGNED_ALLOWED
        self.verifier = SignatureVerifier(key, allow)
        sig.secret_key, sig.sign_outgoing, sig.link_id = key, True, 0
        sig.timestamp = signing_timestamp_now()

    # ---- receive -----------------------------------------------------------------------
    def receive(self, data: bytes, source: object = None, datagram: bool = True) -> None:
        """Bytes from one source (a UDP peer or a TCP connection). Never raises on bad input.

        A datagram holds whole frames, so a partial frame left at its end is dropped
        rather than allowed to swallow the start of the next datagram; a stream chunk
        (datagram=False) keeps it for the next chunk."""
        parser = self._parsers.get(source)
        if parser is None:
            parser = mavlink.MAVLink(None, srcSystem=self.vehicle.sysid,
                                     srcComponent=AUTOPILOT_COMPID)
            parser.robust_parsing = True
            self._parsers[source] = parser
        chunk = data
        while True:
            try:
                msg = parser.parse_char(chunk)
            except Exception as exc:  # pymavlink raises MAVError and, on odd input, others
                self._count_bad(f"undecodable frame ({exc})")
                chunk = b""
                continue
            chunk = b""
            if msg is None:
                break
            self._dispatch(msg)
        if datagram and parser.buf_len():
            self._count_bad(f"{parser.buf_len()} trailing bytes of a partial frame")
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mavlink.HEADER_LEN_V1 + 2

    def forget_source(self, source: object) -> None:
        self._parsers.pop(source, None)

    def _count_bad(self, why: str) -> None:
        n = self.counters["malformed"] = self.counters["malformed"] + 1
        if n == 1 or n % 100 == 0:
            log.warning("%s: ignored malformed MAVLink input (%d so far): %s", self.name, n, why)

    def _dispatch(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._count_bad(getattr(msg, "reason", "bad data"))
            return
        self.counters["received"] += 1
        if self.verifier is not None:
            ok, why = self.verifier.check(msg)
            if not ok:
                n = self.counters["rejected_signing"] = self.counters["rejected_signing"] + 1
                if n == 1 or n % 100 == 0:
                    log.warning("%s: ignored %s from %d/%d: %s (%d rejected so far)", self.name,
                                mtype, msg.get_srcSystem(), msg.get_srcComponent(), why, n)
                return
        handler = self._handlers.get(mtype)
        if handler is None:
            return
        try:
            handler(msg)
        except (ValueError, TypeError, OverflowError, ZeroDivisionError) as exc:
            n = self.counters["ignored_input"] = self.counters["ignored_input"] + 1
            if n == 1 or n % 100 == 0:
                log.warning("%s: ignored %s: %s (%d so far)", self.name, mtype, exc, n)

    def _for_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.vehicle.sysid) and tc in (0, AUTOPILOT_COMPID)

    # ---- inputs ------------------------------------------------------------------------
    def _on_heartbeat(self, msg) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        if key not in self._clients:
            self._clients.add(key)
            log.info("%s: peer %d/%d appeared (MAV_TYPE %d)", self.name, *key, msg.type)

    def _on_set_attitude_target(self, msg) -> None:
        self.vehicle.set_attitude_target(AttitudeTarget(
            msg.type_mask, tuple(msg.q), (msg.body_roll_rate, msg.body_pitch_rate,
                                          msg.body_yaw_rate), msg.thrust, msg.time_boot_ms,
            msg.target_system, msg.target_component))

    def _on_vision_position_estimate(self, msg) -> None:
        angles = (msg.roll, msg.pitch, msg.yaw)
        q = (tuple(float(v) for v in euler_to_quat(*angles)) if all(map(math.isfinite, angles))
             else (math.nan,) * 4)
        self.vehicle.external_pose(ExternalPose(PoseSource.VISION_POSITION_ESTIMATE, msg.usec,
                                                (msg.x, msg.y, msg.z), q))

    def _on_att_pos_mocap(self, msg) -> None:
        self.vehicle.external_pose(ExternalPose(PoseSource.ATT_POS_MOCAP, msg.time_usec,
                                                (msg.x, msg.y, msg.z), tuple(msg.q)))

    def _on_odometry(self, msg) -> None:
        p, q = (msg.x, msg.y, msg.z), tuple(msg.q)
        if msg.frame_id in _FRAMES_ENU:
            p = (msg.y, msg.x, -msg.z)
            if all(map(math.isfinite, q)):
                q = tuple(float(v) for v in quat_multiply(quat_multiply(_Q_NED_ENU, q), _Q_FLU_FRD))
        self.vehicle.external_pose(ExternalPose(
            PoseSource.ODOMETRY, msg.time_usec, p, q, (msg.vx, msg.vy, msg.vz), msg.frame_id,
            msg.child_frame_id, getattr(msg, "estimator_type", 0)))

    def _on_command_long(self, msg) -> None:
        self._command(Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                            msg.param5, msg.param6, msg.param7),
                              msg.get_srcSystem(), msg.get_srcComponent(), msg.target_system,
                              msg.target_component))

    def _on_command_int(self, msg) -> None:
        self._command(Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                            float(msg.x), float(msg.y), msg.z),
                              msg.get_srcSystem(), msg.get_srcComponent(), msg.target_system,
                              msg.target_component))

    def _on_set_mode(self, msg) -> None:
        if msg.target_system not in (0, self.vehicle.sysid):
            return
        cm = msg.custom_mode
        params = ((float(msg.base_mode), float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF))
                  if self.px4 else (float(msg.base_mode), float(cm), 0.0))
        ack = self.vehicle.command(Command(176, params + (0.0,) * 4, msg.get_srcSystem(),
                                           msg.get_srcComponent(), msg.target_system))
        self._ack(176, ack.result, ack.text, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_set_gps_global_origin(self, msg) -> None:
        if msg.target_system not in (0, self.vehicle.sysid):
            return
        if self.vehicle.core.set_origin(msg.latitude * 1e-7, msg.longitude * 1e-7,
                                        msg.altitude * 1e-3):
            self._gps_global_origin()  # both autopilots publish the new origin

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock (ns since boot), ts1 mirrored
            self._emit(self._tx.timesync_encode(int(self.vehicle.t * 1e9), msg.ts1))

    def _on_ping(self, msg) -> None:
        if msg.target_system == 0:
            self._emit(self._tx.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                            msg.get_srcComponent()))

    def _on_setup_signing(self, msg) -> None:
        # PX4 (docs mavlink/message_signing) / ArduPilot GCS_Signing: accepted while no key
        # is set; once a key is set only a message signed with it gets here (the verifier
        # drops the rest); refused while armed; an all-zero key disables signing.
        if msg.target_system not in (0, self.vehicle.sysid):
            return
        if self.vehicle.core.armed:
            self._statustext(Severity.WARNING, "Signing setup refused while armed")
            return
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self.set_signing_key(None)
            log.info("%s: MAVLink signing disabled by %d/%d", self.name, msg.get_srcSystem(),
                     msg.get_srcComponent())
            return
        self.set_signing_key(key)
        self._tx.signing.timestamp = max(self._tx.signing.timestamp, msg.initial_timestamp)
        log.info("%s: MAVLink signing key set by %d/%d", self.name, msg.get_srcSystem(),
                 msg.get_srcComponent())

    # ---- commands ----------------------------------------------------------------------
    def _command(self, cmd: Command) -> None:
        if cmd.target_system not in (0, self.vehicle.sysid) or \
                cmd.target_component not in (0, AUTOPILOT_COMPID):
            return
        c = cmd.command
        if c == MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(cmd.params[0]), cmd.params[1])
            self._ack(c, result, None, cmd.source_system, cmd.source_component)
        elif c == MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(cmd.params[0])
            self._ack(c, MavResult.ACCEPTED, None, cmd.source_system, cmd.source_component)
            iv = self.intervals.get(mid, -1.0)
            self._emit(self._tx.message_interval_encode(mid, int(iv * 1e6) if iv > 0 else -1))
        elif c in (MAV_CMD_REQUEST_MESSAGE, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
                   if c == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(cmd.params[0]))
            emitter = self._emitters.get(mid)
            result = MavResult.ACCEPTED if emitter else MavResult.UNSUPPORTED
            self._ack(c, result, None, cmd.source_system, cmd.source_component)
            if emitter:
                emitter()
        else:
            ack = self.vehicle.command(cmd)
            self._ack(c, ack.result, ack.text, cmd.source_system, cmd.source_component)

    def _set_interval(self, mid: int, interval_us: float) -> MavResult:
        if mid not in self._emitters or mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return MavResult.UNSUPPORTED
        if interval_us == 0:
            iv = DEFAULT_INTERVALS.get(mid, -1.0)
        elif interval_us < 0:
            iv = -1.0
        else:
            iv = max(interval_us * 1e-6, 1.0 / MAX_RATE_HZ)
        self.intervals[mid] = iv
        self._due[mid] = self.vehicle.t
        return MavResult.ACCEPTED

    def _ack(self, command: int, result: MavResult, text: str | None, sysid: int,
             compid: int) -> None:
        self._emit(self._tx.command_ack_encode(command, int(result), 0, 0, sysid, compid))
        if text and result != MavResult.ACCEPTED:
            self._statustext(Severity.CRITICAL, text)

    # ---- parameters --------------------------------------------------------------------
    def _param_value(self, name: str) -> None:
        store = self.vehicle.params
        spec = store.specs[name]
        value = store[name]
        if spec.is_int:
            ptype = MAV_PARAM_TYPE_INT32
            # PX4 sends integers bytewise in the float field; ArduPilot casts them.
            wire = (struct.unpack("<f", struct.pack("<i", int(value)))[0] if self.px4
                    else float(value))
        else:
            ptype, wire = MAV_PARAM_TYPE_REAL32, value
        self._emit(self._tx.param_value_encode(name.encode(), wire, ptype, len(store.names),
                                               store.index(name)))

    def _on_param_request_list(self, msg) -> None:
        if self._for_me(msg):
            for name in self.vehicle.params.names:
                self._param_value(name)

    def _on_param_request_read(self, msg) -> None:
        if not self._for_me(msg):
            return
        names = self.vehicle.params.names
        name = _text(msg.param_id) if msg.param_index < 0 else (
            names[msg.param_index] if msg.param_index < len(names) else "")
        if name in self.vehicle.params:
            self._param_value(name)

    def _on_param_set(self, msg) -> None:
        if not self._for_me(msg):
            return
        name = _text(msg.param_id)
        if name not in self.vehicle.params:
            self._statustext(Severity.WARNING, f"unknown parameter {name}")
            return
        value = msg.param_value
        if self.px4 and msg.param_type == MAV_PARAM_TYPE_INT32:
            value = struct.unpack("<i", struct.pack("<f", value))[0]
        err = self.vehicle.set_param(name, value)
        if err:
            self._statustext(Severity.WARNING, err)
        else:
            log.info("%s: parameter %s = %g", self.name, name, self.vehicle.params[name])
        self._param_value(name)  # the current value, whether or not the set was accepted

    # ---- send --------------------------------------------------------------------------
    def _emit(self, msg) -> None:
        if self.verifier is not None:
            # Our signing clock follows the wall clock and never falls behind a stamp we
            # accepted (the MAVLink signing rules), so peers never see us as a stale stream.
            sig = self._tx.signing
            sig.timestamp = max(sig.timestamp, signing_timestamp_now(), self.verifier.timestamp)
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        self.counters["sent"] += 1
        self._send(buf)

    def _statustext(self, severity: Severity, text: str) -> None:
        self._emit(self._tx.statustext_encode(int(severity), text[:50].encode()))

    def poll(self) -> None:
        """Send status texts and every telemetry message that is due at the vehicle's time."""
        for st in self.vehicle.status_texts():
            log.info("%s: %s", self.name, st.text)
            self._statustext(st.severity, st.text)
        t = self.vehicle.t
        for mid, due in self._due.items():
            iv = self.intervals[mid]
            if iv > 0 and t >= due:
                self._emitters[mid]()
                # Keep the phase, but never try to catch up a backlog.
                self._due[mid] = due + iv if due + iv > t else t + iv

    def _ms(self) -> int:
        return int(self.vehicle.t * 1000) & 0xFFFFFFFF

    def _heartbeat(self) -> None:
        s = self.vehicle.core.status()
        self._emit(self._tx.heartbeat_encode(MAV_TYPE_QUADROTOR, s.autopilot, s.base_mode,
                                             s.custom_mode, s.system_status))

    def _sys_status(self) -> None:
        est = self.vehicle.core.estimate()
        sensors = SENSORS | (mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
                             if est.position is not None else 0)
        # Both autopilots report their pre-arm checks as a sensor: healthy when they pass.
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        health = sensors | (prearm if self.vehicle.core.prearm_failure() is None else 0)
        self._emit(self._tx.sys_status_encode(sensors | prearm, sensors | prearm, health, 250,
                                              16200, 1500, 90, 0, 0, 0, 0, 0, 0))

    def _extended_sys_state(self) -> None:
        self._emit(self._tx.extended_sys_state_encode(0, int(self.vehicle.core.landed_state())))

    def _attitude(self) -> None:
        e = self.vehicle.core.estimate()
        roll, pitch, yaw = (float(a) for a in quat_to_euler(e.q))
        self._emit(self._tx.attitude_encode(self._ms(), roll, pitch, yaw, *e.rates))

    def _attitude_quaternion(self) -> None:
        e = self.vehicle.core.estimate()
        self._emit(self._tx.attitude_quaternion_encode(self._ms(), *e.q, *e.rates))

    def _highres_imu(self) -> None:
        s = self.vehicle.imu()
        z = self.vehicle.physics.pz
        # Standard atmosphere near sea level: about 12 Pa per metre.
        self._emit(self._tx.highres_imu_encode(int(s.t * 1e6), *s.accel, *s.gyro, 0.21, 0.0, 0.42,
                                               1013.25 + z * 0.12, 0.0, -z, 25.0,
                                               0x3F | 0x200 | 0x800 | 0x1000))

    def _local_position(self) -> None:
        e = self.vehicle.core.estimate()
        if e.position is None:
            return  # PX4/ArduPilot stop LOCAL_POSITION_NED while the estimate is invalid
        self._emit(self._tx.local_position_ned_encode(self._ms(), *e.position, *e.velocity))

    def _attitude_target(self) -> None:
        a = self.vehicle.core.attitude_target()
        self._emit(self._tx.attitude_target_encode(self._ms(), a.type_mask, a.q, *a.body_rates,
                                                   a.thrust))

    def _gps_global_origin(self) -> None:
        o = self.vehicle.core.origin
        if o is None:
            return  # no origin: the autopilots send nothing
        self._emit(self._tx.gps_global_origin_encode(int(round(o[0] * 1e7)), int(round(o[1] * 1e7)),
                                                     int(round(o[2] * 1e3)), int(self.vehicle.t * 1e6)))

    def _autopilot_version(self) -> None:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.px4
                   else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST))
        # Version word: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL.
        version = (1 << 24 | 15 << 16 | 0 << 8 | 255) if self.px4 else (4 << 24 | 6 << 16 | 255)
        self._emit(self._tx.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8,
                                                     [0] * 8, 0, 0, 0x5177_0000 + self.vehicle.sysid))
