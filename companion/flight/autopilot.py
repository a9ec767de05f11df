"""What differs between PX4 and ArduPilot, in one place (facts: PROTOCOLS.md §1).

* PX4: SET_ATTITUDE_TARGET is honoured in OFFBOARD (main mode 6) only, after the
  setpoint stream has run for a second; it takes quaternion + thrust (``type_mask`` 7,
  or 3 to use the body yaw rate as feed-forward) or body rates + thrust (128), never
  both (mask 0 publishes both branches in PX4 >= 1.15). Thrust is normalized collective.
  Its attitude loop (mc_att_control ``AttitudeControl::update``) is a P law, rate
  setpoint ``P * 2 imag(q^-1 q_d)`` per body axis (MC_ROLL_P, MC_PITCH_P), and takes no
  roll or pitch rate from the message: the attitude then follows its target a first-
  order lag 1/P behind (0.25 s at the SIH airframe's P = 4), whatever the target's
  rates. With the gains read, :meth:`Flavour.wire` folds our body rates into the
  quaternion sent, ``q_d * [sqrt(1 - |e|^2), e]`` with ``e = w / (2 P)`` on roll and
  pitch: at q = q_d the law then commands exactly ``w``, and off it ``P err + w``, the
  rate feed-forward ArduPilot takes natively (mask 0).
* ArduPilot Copter: honoured in GUIDED (4) / GUIDED_NOGPS (20); quaternion plus all
  three body rates as feed-forward (mask 0) or rates only (128); mixed rate bits,
  THROTTLE_IGNORE and non-unit quaternions are rejected; thrust is a climb rate unless
  GUID_OPTIONS bit 3 (value 8) is set -- this service needs that bit. That thrust then
  goes through ``set_throttle_out(thrust, apply_angle_boost=true)`` (mode_guided.cpp
  ``angle_control_run``), which divides it by the cosine of the vehicle's current lean
  angle (AC_AttitudeControl_Multi::get_throttle_boosted); :meth:`Flavour.wire` undoes
  that, or every tilted tick would carry 1/cos(tilt) too much thrust (2 % at the limit
  cycle's 11 deg, enough to pull the vehicle 8 cm inside the circle).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

from companion.flight.values import Setpoint, SetpointForm
from fields.rotation import quat_product

__all__ = ["Flavour", "PX4", "ARDUPILOT", "flavour", "MAV_CMD_DO_SET_MODE",
           "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_NAV_LAND"]

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_NAV_LAND = 21
FORCE_MAGIC = 21196.0  # ARM_DISARM param2 that overrides the autopilot's checks
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12


@dataclass(frozen=True)
class Flavour:
    name: str
    offboard_modes: tuple  # custom modes in which our setpoints are obeyed
    offboard_param2: float  # DO_SET_MODE param2 (custom main mode / mode number)
    masks: dict  # SetpointForm -> type_mask
    required_params: dict  # name -> (value, why)
    angle_boost: bool = False  # the autopilot divides thrust by cos(current lean angle)
    # Per SetpointForm: whether the autopilot's attitude loop takes our body rates as
    # feed-forward. PX4 uses none with a quaternion target (type_mask 3: only the yaw
    # rate); ArduPilot does (mask 0); in the rate form the attitude loop is ours, fed
    # forward. It shapes the attitude response expected before any is measured
    # (companion.flight.response.prior).
    rate_feedforward: dict = dataclasses.field(default_factory=dict)
    # The autopilot's attitude gains (1/s), forward (pitch) and lateral (roll) axes:
    # read at preflight to seed the attitude response.
    attitude_gains: tuple = ()
    # Whether the rates are folded into the quaternion of the attitude form (PX4), and
    # the gains they are folded with once read: (roll P, pitch P) in 1/s (with_gains).
    folds_rates: bool = False
    fold_gains: tuple | None = None

    def __post_init__(self) -> None:
        # wire()'s per-tick lookup by identity: hashing an enum member for the dict is a
        # Python-level call.
        object.__setattr__(self, "_wire_masks", tuple(self.masks.items()))

    def type_mask(self, form: SetpointForm) -> int:
        return self.masks[form]

    def with_gains(self, gains: Mapping[str, float | None]) -> "Flavour":
        """This flavour once its ``attitude_gains`` were read (name -> value; None or
        missing: unread): a PX4 that folds the rates needs both gains, finite and above
        0.5 1/s (below, a rate folded in is a tilt of more than the rate's own second)."""
        if not self.folds_rates:
            return self
        pitch, roll = (gains.get(n) for n in self.attitude_gains)
        ok = all(g is not None and math.isfinite(g) and g > 0.5 for g in (roll, pitch))
        return dataclasses.replace(self, fold_gains=(float(roll), float(pitch)) if ok else None)

    def takes_rates(self, form: SetpointForm) -> bool:
        """Whether the autopilot's attitude loop gets our body rates as feed-forward in
        ``form`` (natively, or folded into the quaternion)."""
        return self.rate_feedforward.get(form, False) or (
            form is SetpointForm.ATTITUDE and self.fold_gains is not None)

    def wire(self, sp: Setpoint, q_now) -> tuple[int, tuple, tuple, float]:
        """SET_ATTITUDE_TARGET fields (type_mask, q, body_rates, thrust) for setpoint sp,
        given the vehicle's current attitude q_now ([w, x, y, z] body-to-NED)."""
        thrust = sp.thrust
        if self.angle_boost:
            w, x, y, z = q_now
            cos_tilt = 1.0 - 2.0 * (x * x + y * y)  # R[2, 2]: body z against NED down
            # ArduPilot clamps its divisor at 0.1 and fades the boost out beyond 84 deg.
            thrust *= min(1.0, max(cos_tilt, 0.1))
        form = sp.form
        q = sp.q
        if self.fold_gains is not None and form is SetpointForm.ATTITUDE:
            q = _fold(q, sp.body_rates, self.fold_gains)
        for f, mask in self._wire_masks:
            if f is form:
                return mask, q, sp.body_rates, thrust
        return self.masks[form], q, sp.body_rates, thrust  # KeyError for a form not here

    def in_offboard(self, custom_mode: int) -> bool:
        return self.mode_of(custom_mode) in self.offboard_modes

    def mode_of(self, custom_mode: int) -> int:
        # PX4 packs the main mode in bits 16-23 of HEARTBEAT.custom_mode.
        return (custom_mode >> 16) & 0xFF if self.name == "px4" else custom_mode

    def action_command(self, action: str) -> tuple[int, tuple]:
        """COMMAND_LONG (command, 7 params) for a supervisor Action."""
        if action == "start_offboard":
            return self.set_offboard()
        if action in ("arm", "disarm"):
            return MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if action == "arm" else 0.0,) + (0.0,) * 6
        if action == "force_disarm":  # MAV_CMD_COMPONENT_ARM_DISARM param2: PX4 and ArduPilot
            return MAV_CMD_COMPONENT_ARM_DISARM, (0.0, FORCE_MAGIC) + (0.0,) * 5
        if action == "autopilot_land":
            return MAV_CMD_NAV_LAND, (0.0,) * 7
        raise ValueError(f"unknown action {action!r}")

    def set_offboard(self) -> tuple[int, tuple]:
        """COMMAND_LONG (command, 7 params) that switches to offboard / guided."""
        return MAV_CMD_DO_SET_MODE, (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), self.offboard_param2,
                                     0.0, 0.0, 0.0, 0.0, 0.0)


PX4 = Flavour("px4", (6,), 6.0,
              {SetpointForm.ATTITUDE: 3, SetpointForm.RATES: 128},
              {"COM_OF_LOSS_T": (1.0, "offboard-loss timeout, s (our loop streams far faster)"),
               # mavlink_receiver.cpp handles SET_ATTITUDE_TARGET only while MAV_FWDEXTSP = 1.
               "MAV_FWDEXTSP": (1, "PX4 ignores SET_ATTITUDE_TARGET from the companion otherwise"),
               # EKF2 fuses external vision only on the EKF2_EV_CTRL bits set (default 0: none):
               # 0 horizontal position, 1 vertical position, 3 yaw (params_external_vision.yaml).
               "EKF2_EV_CTRL": (11, "EKF2 must fuse the mocap position and yaw")},
              rate_feedforward={SetpointForm.ATTITUDE: False, SetpointForm.RATES: True},
              attitude_gains=("MC_PITCH_P", "MC_ROLL_P"), folds_rates=True)
ARDUPILOT = Flavour("ardupilot", (4, 20), 20.0,
                    {SetpointForm.ATTITUDE: 0, SetpointForm.RATES: 128},
                    {"GUID_OPTIONS": (8, "bit 3: SET_ATTITUDE_TARGET thrust is thrust, not climb rate"),
                     # mode_guided.cpp: an attitude target is flown for GUID_TIMEOUT s (default
                     # 3) after the last one. (low, high): a range.
                     "GUID_TIMEOUT": ((0.5, 1.0), "how long (s) the vehicle flies our last "
                                      "setpoint if we stop: short, yet above a scheduling hiccup"),
                     # AP_VisualOdom takes ODOMETRY / VISION_POSITION_ESTIMATE only with a
                     # backend (1 MAVLink, 2 T265, 3 VOXL); 0 drops them.
                     "VISO_TYPE": ((1, 3), "ArduPilot must accept the mocap poses we forward"),
                     # EKF3 source set 1: 6 = ExternalNav for horizontal position.
                     "EK3_SRC1_POSXY": (6, "EKF3 must take horizontal position from the mocap")},
                    angle_boost=True,
                    rate_feedforward={SetpointForm.ATTITUDE: True, SetpointForm.RATES: True},
                    attitude_gains=("ATC_ANG_PIT_P", "ATC_ANG_RLL_P"))


# rad: half the largest roll/pitch error a folded rate may add (a rate of 2 rad/s at P = 4
# is 0.25): beyond, the law's sin(angle/2) departs from the angle by more than 1 %.
FOLD_MAX = 0.25


def _fold(q, rates, gains) -> tuple:
    """q * [sqrt(1 - |e|^2), e_x, e_y, 0], e = (p / 2 P_roll, q / 2 P_pitch) (module doc)."""
    ex = min(max(0.5 * rates[0] / gains[0], -FOLD_MAX), FOLD_MAX)
    ey = min(max(0.5 * rates[1] / gains[1], -FOLD_MAX), FOLD_MAX)
    return quat_product(q, (math.sqrt(1.0 - ex * ex - ey * ey), ex, ey, 0.0))


def flavour(name_or_autopilot) -> Flavour:
    """By name ("px4", "ardupilot") or by HEARTBEAT.autopilot (12, 3)."""
    if name_or_autopilot in ("px4", MAV_AUTOPILOT_PX4):
        return PX4
    if name_or_autopilot in ("ardupilot", MAV_AUTOPILOT_ARDUPILOTMEGA):
        return ARDUPILOT
    raise ValueError(f"unsupported autopilot {name_or_autopilot!r} (px4 or ardupilot)")
