"""Preflight: are the autopilot's parameters what this service relies on?

Each flavour's ``required_params`` maps a parameter name to ``(need, why)``; need is

* a number: the value it must have; for a bit-mask parameter (``BITMASK_PARAMS``) the
  bits that must be set, other bits being the operator's business;
* a ``(low, high)`` pair: the closed range it must lie in.

:func:`preflight` reads every one and reports each problem in one line naming the
parameter, its value, what is needed and why, or, asked to, sets it and checks what the
autopilot reports back.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from companion.flight.autopilot import Flavour

__all__ = ["preflight", "BITMASK_PARAMS", "Requirement"]

log = logging.getLogger("companion.preflight")

# Parameters the autopilots document as bit masks (ArduPilot @Bitmask, PX4 "bit" lists).
BITMASK_PARAMS = frozenset({"GUID_OPTIONS", "EKF2_EV_CTRL", "EKF2_GPS_CTRL", "COM_RCL_EXCEPT",
                            "COM_RC_OVERRIDE"})

_REL_TOL = 1e-6  # values travel as float32


@dataclass(frozen=True)
class Requirement:
    """What one parameter must be: kind "bits" (these bits set), "equal" or "range"."""

    name: str
    kind: str
    value: float = 0.0  # bits / equal
    low: float = -math.inf  # range
    high: float = math.inf

    @classmethod
    def of(cls, name: str, need) -> "Requirement":
        if isinstance(need, tuple):
            low, high = need
            return cls(name, "range", low=float(low), high=float(high))
        if name in BITMASK_PARAMS:
            return cls(name, "bits", value=int(need))
        return cls(name, "equal", value=float(need))

    def met(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.kind == "bits":
            return value == round(value) and int(value) & int(self.value) == int(self.value)
        tol = _REL_TOL * max(1.0, abs(value))
        if self.kind == "equal":
            return abs(value - self.value) <= tol
        return self.low - tol <= value <= self.high + tol

    def fixed(self, value: float) -> float:
        """The value to set: the missing bits added, the value itself, or the nearest end
        of the range."""
        if self.kind == "bits":
            current = int(value) if math.isfinite(value) and value >= 0 else 0
            return float(current | int(self.value))
        if self.kind == "equal":
            return self.value
        return min(max(value, self.low), self.high) if math.isfinite(value) else self.high

    def describe(self) -> str:
        if self.kind == "bits":
            bits = [i for i in range(32) if int(self.value) >> i & 1]
            return (f"bit{'s' if len(bits) > 1 else ''} {', '.join(map(str, bits))} "
                    f"({int(self.value)})")
        if self.kind == "equal":
            return f"{self.value:g}"
        return f"{self.low:g}..{self.high:g}"


async def preflight(link, flavour: Flavour, set_params: bool) -> list[str]:
    """Check (or with set_params, set) the flavour's required parameters over link (a
    companion.adapters.link.MavlinkLink). Returns one message per remaining problem; [] = ready."""
    problems: list[str] = []
    for name, (need, why) in flavour.required_params.items():
        req = Requirement.of(name, need)
        value = await link.param_get(name)
        if value is None:
            problems.append(f"{name}: no answer from the autopilot, needs {req.describe()}: {why}")
            continue
        if req.met(value):
            continue
        problem = f"{name} = {value:g}, needs {req.describe()}: {why}"
        if not set_params:
            problems.append(problem)
            continue
        target = req.fixed(value)
        got = await link.param_set(name, target)
        if got is not None and req.met(got):
            log.info("preflight: set %s = %g (was %g): %s", name, got, value, why)
            continue
        problems.append(f"{problem}; setting {target:g} failed: the autopilot "
                        + ("did not answer" if got is None else f"reports {got:g}"))
    return problems
