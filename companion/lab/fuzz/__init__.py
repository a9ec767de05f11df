"""Bounded fuzzing of every input surface the vehicle reads from outside.

A *target* takes one generated input and returns its outcome: ``"accepted"``,
``"accepted: <note>"`` (taken, with something worth counting, e.g. a NaN pose handed on)
or ``"rejected: <message>"``. It raises only on a defect: an exception other than the
surface's documented rejection, a rejection whose message does not say what is wrong,
or a broken invariant (non-finite telemetry stored, an expression that ran code). Each
target calls the entry point that real input reaches first, so that what is fuzzed is
what is exposed:

* ``natnet`` -- :meth:`companion.adapters.natnet.NatNetReceiver._on_packet`, which every UDP
  datagram from the mocap network reaches (dispatch of FRAMEOFDATA / SERVERINFO /
  MODELDEF, NatNetError counted as a malformed packet), on a receiver primed with the
  input's NatNet version; and the pure parsers ``parse_frame``, ``parse_modeldef`` at
  3.0, 3.1, 4.0, 4.1, 4.2 and ``parse_server_info`` (rejection: NatNetError). Inputs:
  frames with every section populated (encoded here from the layout in the mocap
  module's docstring) and frames, server infos and model definitions from the plant's
  independent encoder (sitl_plant.natnet), then mutated; poses with non-finite values
  are counted (the estimator drops them).
* ``mavlink`` -- :meth:`companion.adapters.link.MavlinkLink._feed`, where every datagram or
  stream chunk from the autopilot port goes, on a link that was never opened (no
  socket), plain or with a signing key (signed, forged, stale and unsigned frames go
  through the signature check). Inputs: MAVLink 2 and 1 frames of pymavlink's
  ardupilotmega dialect, the messages the link handles and any others, fields drawn over
  their whole range (NaN, inf), from the autopilot and from others, concatenated,
  re-split, mutated. Accepted when a message from the autopilot was taken; otherwise
  the rejection names the link's counters. Telemetry must stay finite.
* ``field`` -- :func:`fields.from_spec` (parse, lower, bound) and, for strings,
  :func:`fields.parse.parse_expression` (rejections: SpecError, ExpressionError); a
  field that builds is evaluated (``Field.flow``, order 4, at two points; NaN is a
  reported outcome) and must round-trip through ``to_spec``. Inputs: specs of every
  registered node type with their parameters drawn from the registry's own schema,
  deep and wide compositions, then mutated (wrong types, NaN, huge numbers, missing and
  unknown keys); expression strings from the grammar mixed with hostile fragments
  (:data:`HOSTILE`). Every expression input is followed by a check that nothing ran:
  the fragments that would create :data:`SENTINEL` or set ``builtins.FF_FUZZ_PWNED``
  must leave no trace.
* ``config`` -- :func:`companion.config.load_config` on a file (what ``flatfield
  companion --config`` reads; rejection: ConfigError naming the key, or the file for
  undecodable text), cross-checked against ``config_from_dict(tomllib.loads(...))``.
  Inputs: the documented configuration (``describe()``) and schema-shaped tables, then
  mutated (NaN, inf, huge integers and arrays, wrong types, unicode, broken TOML,
  invalid UTF-8).
* ``zenoh`` -- what the vehicle runs on zenoh payloads: field updates through
  :meth:`companion.adapters.bridge.VehicleBridge._serve_field` with ``validate_field_update`` (the
  reply must decode as a FieldDecision), commands through ``_serve_command``, neighbour
  states through ``_on_state_sample``, mocap poses through
  :meth:`companion.adapters.zenoh_pose.ZenohPoseReceiver._sample`, and the ground side's decoders
  (FieldRequest, FieldDecision, ActiveField, VehicleEvent, CommandReply). Rejection:
  MessageError, or a refused FieldDecision whose reason names the bad part (a reason
  from the bridge's catch-alls, "cannot be compiled" or "certification failed", is a
  defect). Certification runs on the configured region sampled every
  :data:`CERTIFY_STEP` m (9 points): it is what accepts or refuses, at ~20 ms an input.

:func:`run` drives a target with hypothesis for a given number of inputs and seed (the
same seed generates the same inputs) and returns a :class:`Report`. Times are CPU time
of the input alone (a loaded machine's scheduling and the fuzzer's own garbage
collection are not billed to it): over :data:`HANG_S` is a hang, and an input still
running after :data:`LIMIT_S` is interrupted. Bounded campaigns are run by hand
(``flatfield fuzz --count 100000 --seed 1``); the tests run a short one.

The package holds one module per concern: :mod:`~companion.lab.fuzz.mutate` (the values
and mutations all targets share), one module per target (``natnet``, ``mavlink``,
``field``, ``config``, ``zenoh``: its input type, strategies and target function) and
:mod:`~companion.lab.fuzz.runner` (:func:`run`, :class:`Report`, the target registry).
The names below are re-exported here; each target function shadows its module of the
same name as an attribute of this package (``companion.lab.fuzz.field`` is the function;
``from companion.lab.fuzz.field import ...`` still reaches the module).
"""
from __future__ import annotations

from companion.lab.fuzz.config import config
from companion.lab.fuzz.field import field
from companion.lab.fuzz.mavlink import MavlinkInput, mavlink
from companion.lab.fuzz.mutate import HOSTILE, PWNED, SENTINEL, Defect  # noqa: F401
from companion.lab.fuzz.natnet import NatNetInput, natnet
from companion.lab.fuzz.runner import (HANG_S, LIMIT_S, TARGETS, Finding, Report,  # noqa: F401
                                       cluster, run, strategy)
from companion.lab.fuzz.zenoh import CERTIFY_STEP, ZenohInput, _validation, zenoh  # noqa: F401

__all__ = ["NatNetInput", "MavlinkInput", "ZenohInput", "Finding", "Report", "TARGETS",
           "run", "strategy", "natnet", "mavlink", "field", "config", "zenoh", "HOSTILE",
           "SENTINEL", "HANG_S", "LIMIT_S", "CERTIFY_STEP"]
