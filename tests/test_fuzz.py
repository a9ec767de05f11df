"""Fuzzing, the short version: every input surface for a bounded run, the expression
safety cases, the runner's own bookkeeping, and the seeds and inputs that found defects
(companion.lab.fuzz; the 100,000-input campaigns are ``flatfield fuzz --count 100000``)."""
from __future__ import annotations

import builtins
import math
import os
import re
import time

import pytest

from companion.lab import fuzz
from companion.adapters.bridge import (FieldRequest, MessageError, PoseMessage, VehicleState,
                              validate_field_update)
from companion.cli.fuzz import format_report
from companion.config import ConfigError, load_config
from fields import SpecError, from_spec
from fields.graph import Graph
from fields.parse import ExpressionError, parse_expression

SEED = 2024
# About 4 s of one core per surface (inputs cost 4-23 ms each, most of it generating
# them): enough for both sides of each surface and the mutators' every kind; the search
# for new defects is the campaigns' job.
SHORT = {"natnet": 250, "mavlink": 250, "field": 800, "config": 600, "zenoh": 600}

# (target, seed): runs that found a defect within their first 300 inputs.
REGRESSION_SEEDS = [("field", 13), ("field", 25), ("config", 2), ("config", 3), ("zenoh", 3),
                    ("zenoh", 1)]


@pytest.mark.parametrize("target", sorted(SHORT))
def test_short_run_has_no_crash_and_no_hang(target):
    rep = fuzz.run(target, SHORT[target], SEED)
    assert rep.inputs == SHORT[target]
    assert not rep.crash_kinds and rep.hangs == 0, format_report(rep)
    assert rep.max_input_s < fuzz.HANG_S
    assert rep.accepted > 0 and rep.rejected > 0  # both sides of the surface are reached
    assert all(len(m.strip()) >= 8 for m in rep.rejections)


@pytest.mark.parametrize("target, seed", REGRESSION_SEEDS)
def test_kept_seed_finds_no_new_defect(target, seed):
    rep = fuzz.run(target, 300, seed)
    assert not rep.crash_kinds and rep.hangs == 0, format_report(rep)


def test_the_same_seed_generates_the_same_inputs():
    a, b = fuzz.run("mavlink", 150, 7), fuzz.run("mavlink", 150, 7)  # signed frames included
    assert (a.accepted, a.rejected, a.rejections) == (b.accepted, b.rejected, b.rejections)


# ---- the runner -------------------------------------------------------------------------
def test_runner_counts_crashes_hangs_and_uninformative_rejections(monkeypatch):
    calls = []

    def target(value) -> str:
        calls.append(value)
        n = len(calls)
        if n == 1:
            raise KeyError("boom")
        if n == 2:
            return "rejected: "
        if n == 3:  # slow but finishing: a hang
            end = time.thread_time() + 0.1
            while time.thread_time() < end:
                pass
        if n == 4:  # runs past the CPU limit: interrupted, and the run goes on
            while True:
                pass
        return "rejected: a message that says what" if n % 2 else "accepted"

    monkeypatch.setitem(fuzz.TARGETS, "config", target)
    rep = fuzz.run("config", 12, 1, hang_s=0.05, limit_s=0.3)
    assert rep.inputs == len(calls) == 12
    assert rep.crashes == 2 and rep.hangs == 2
    assert sum(rep.crash_kinds.values()) == 2 and any("KeyError" in k for k in rep.crash_kinds)
    kinds = {(f.kind, f.index) for f in rep.findings}
    assert {("crash", 1), ("crash", 2), ("hang", 3), ("hang", 4)} <= kinds
    assert next(f for f in rep.findings if f.index == 1).input == "hex:" + calls[0].hex()
    assert rep.accepted + rep.rejected == 12 - 3  # the interrupted and the crashed are neither
    assert "uninformative" in next(f.error for f in rep.findings if f.index == 2)


def test_cluster_groups_rejections_by_kind():
    assert fuzz.cluster("truncated at byte 12: rigid body needs 38 bytes, 3 left") == \
        fuzz.cluster("truncated at byte 40: rigid body needs 38 bytes, 1 left")
    assert fuzz.cluster("vehicle.mass: must be > 0, got -1") == "vehicle.mass: must be > #"


# ---- expressions never run code -----------------------------------------------------------
SENTINEL_FRAGMENTS = [h for h in fuzz.HOSTILE if fuzz.SENTINEL in h or fuzz.PWNED in h]
REFUSED = [
    ("__import__('os')", "function '__import__' not allowed"),
    ("().__class__", "Attribute is not allowed"),
    ("().__class__.__bases__[0].__subclasses__()", "calling Attribute is not allowed"),
    ("sin.__globals__", "Attribute is not allowed"),
    ("lambda: 1", "Lambda is not allowed"),
    ("[c for c in (1,)]", "ListComp is not allowed"),
    ("exec('1')", "function 'exec' not allowed"),
    ("9**9**9", "out of range"),
    ("x**1e308", "out of range"),
    ("10**400", "out of range"),
    ("(" * 41 + "x" + ")" * 41, "nested too deeply"),
    ("(" * 999, "nested too deeply"),
    ("-" * 500 + "x", "too large"),
    ("x" * 1001, "too long"),
    ("y / 0", "division by zero"),
    ("x\nimport os", "syntax error"),
    ("x\x00", "syntax error: source code string cannot contain null bytes"),
]


@pytest.fixture
def no_trace():
    assert not os.path.exists(fuzz.SENTINEL) and not hasattr(builtins, fuzz.PWNED)
    yield
    assert not os.path.exists(fuzz.SENTINEL), "an expression created the sentinel file"
    assert not hasattr(builtins, fuzz.PWNED), "an expression set an attribute of builtins"


@pytest.mark.parametrize("text", SENTINEL_FRAGMENTS)
def test_code_in_an_expression_is_refused_and_never_runs(text, no_trace):
    g = Graph()
    with pytest.raises(ExpressionError, match="not allowed"):
        parse_expression(text, g, {n: g.var(n) for n in "xyz"})
    with pytest.raises(SpecError, match=r"^expression\.vz: .*not allowed"):
        from_spec({"type": "expression", "vz": text})
    payload = FieldRequest({"type": "sum", "terms": [{"type": "expression", "vx": text}]}).encode()
    decision = validate_field_update(payload, *fuzz._validation())
    assert not decision.accepted and decision.reason.startswith("spec.sum.terms[0].expression.vx:")


@pytest.mark.parametrize("text, why", REFUSED)
def test_hostile_expression_is_refused_with_a_message(text, why, no_trace):
    outcome = fuzz.field(text)
    assert outcome.startswith("rejected: ") and why in outcome


def test_the_sentinel_check_sees_code_that_ran():
    open(fuzz.SENTINEL, "w").close()
    try:
        with pytest.raises(fuzz.Defect, match="executed code"):
            fuzz.field("x + 1")
    finally:
        os.remove(fuzz.SENTINEL)
    setattr(builtins, fuzz.PWNED, 1)
    try:
        with pytest.raises(fuzz.Defect):
            fuzz.field("__import__('os')")
    finally:
        delattr(builtins, fuzz.PWNED)


# ---- kept inputs --------------------------------------------------------------------------
@pytest.mark.parametrize("text", [
    b'[vehicle]\nid = "\xff"\n',                 # not UTF-8
    b"a = " + b"[" * 5000,                       # nested past the parser's recursion
    b"[vehicle]\nmass = " + b"9" * 5000,         # past Python's integer-digit limit
    b"[vehicle]\rmass = 0.9\r",                  # a lone CR is no TOML newline
])
def test_undecodable_config_is_refused_naming_the_file(tmp_path, text):
    path = tmp_path / "uav1.toml"
    path.write_bytes(text)
    with pytest.raises(ConfigError, match=f"^{re.escape(str(path))}: not valid TOML: "):
        load_config(path)


@pytest.mark.parametrize("text, key", [
    (b"[vehicle]\nmass = 1" + b"0" * 400, "vehicle.mass"),
    (b"[control]\nkx = [1, 1, 1" + b"0" * 400 + b"]", "control.kx[2]"),
])
def test_config_integer_beyond_float_range_is_refused(tmp_path, text, key):
    path = tmp_path / "uav1.toml"
    path.write_bytes(text)
    with pytest.raises(ConfigError, match=f"^{re.escape(key)}: "):
        load_config(path)


@pytest.mark.parametrize("spec, where", [
    ({"type": "speed_limit", "max_speed": 2.2e-309,
      "field": {"type": "uniform", "velocity": [1, 0, 0]}}, "speed_limit"),  # max_speed ** 2 is 0
    ({"type": "attractor", "at": [0, 0, 0], "sigma": 1e200}, "attractor"),  # sigma ** 2 overflows
    ({"type": "repeller", "at": [0, 0, 0], "sigma": 1e-170}, "repeller"),
    ({"type": "expression", "vx": "y / (x - x)"}, "expression.vx"),
])
def test_spec_whose_maths_fails_at_build_is_refused(spec, where):
    with pytest.raises(SpecError, match=f"^{re.escape(where)}: "):
        from_spec(spec)


@pytest.mark.parametrize("text, order, vx", [
    ("x*1e200*1e200", 1, math.inf),               # the constant folded in the generated code
    ("atan2(x, 1e308)", 2, math.atan2(0.1, 1e308)),  # ... and one of its derivatives'
    ("--atan2(x, 1e308)", 4, math.atan2(0.1, 1e308)),
])
def test_field_whose_generated_code_overflows_is_evaluated(text, order, vx):
    d = from_spec({"type": "expression", "vx": text}).flow([0.1, 0.0, 0.0], order=order)
    assert d.shape == (order, 3) and d[0, 0] == vx


@pytest.mark.parametrize("payload, decode, what", [
    (b'{"position": [1' + b"0" * 400 + b', 0, 0], "q": [1, 0, 0, 0], "seq": 1}', PoseMessage.decode,
     "pose.position[0]"),
    (b'{"id": "uav2", "t": 1' + b"0" * 400 + b', "stamp": 0, "position": [0, 0, 0], "velocity": '
     b'[0, 0, 0], "q": [1, 0, 0, 0], "mode": "", "field_version": 0, "health": "", "link_age": 0}',
     VehicleState.decode, "state.t"),
])
def test_zenoh_integer_beyond_float_range_is_refused(payload, decode, what):
    with pytest.raises(MessageError, match=f"^{re.escape(what)}: must be a finite number"):
        decode(payload)


def test_field_update_with_a_huge_region_is_refused_not_crashed():
    payload = (b'{"spec": {"type": "uniform", "velocity": [0, 0, 0]}, "region": {"min": [1'
               + b"0" * 400 + b', 0, 0], "max": [1, 1, 1]}}')
    decision = validate_field_update(payload, *fuzz._validation())
    assert not decision.accepted
    assert decision.reason.startswith("field update.region.min[0]: must be a finite number")
