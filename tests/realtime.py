"""What the real-time tests may assert about time, derived from what the service
promises, so that a busy machine (CI on a shared host, another build beside it) does not
turn a scheduling delay into a red test. Tight timing figures are printed by the
benchmarks (`flatfield bench loop`, `bench soak-realtime`), not asserted here."""
from __future__ import annotations

import time
from pathlib import Path

from companion.adapters.flightlog import read_events

# The service promises the autopilot an unbroken setpoint stream: PX4 wants >= 2 Hz
# (COM_OF_LOSS_T 1 s after that), ArduPilot GUID_TIMEOUT 3 s. A control loop that never
# pauses longer than half of PX4's 0.5 s proof-of-life interval keeps that promise with
# the other half left for the link. A busy 2-core machine was measured pausing the loop
# 50-60 ms (a scheduling quantum or two): far inside this bound, far outside 5 ms.
STALL_S = 0.25

# Ticks per second the loop must hold over a window of seconds: it never bursts to
# catch up (a late tick moves the schedule), so time lost to a busy machine is lost
# ticks (measured on a loaded 2-core CI run: down to 84 % of 100 Hz with three services
# and a three-vehicle plant). What must fail does: a loop that waits on a certification
# (20 ms, 20 a second: 40 % lost) or runs at 100 Hz in place of 200 (50 %).
RATE_FLOOR = 0.75

# The flight log's events reach the disk every FLUSH_INTERVAL (0.5 s): a test waiting
# for one polls at a tenth of that.
_POLL_S = 0.05


def wait_for_event(flights: Path, match, timeout: float, *, alive=None, runs: str = "*",
                   what: str = "the event"):
    """Wait until a flight log under `flights` whose folder matches the glob `runs` holds
    an event for which `match(event)` is true; return that event. `alive()` returning
    False (the service died) or `timeout` s passing fails the wait, naming `what`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for events in sorted(flights.glob(f"{runs}/events.jsonl")):
            for e in read_events(events):
                if match(e):
                    return e
        if alive is not None and not alive():
            raise AssertionError(f"the service stopped before {what}")
        time.sleep(_POLL_S)
    raise AssertionError(f"no {what} within {timeout} s")


def wait_for_mode(flights: Path, mode: str, timeout: float, *, alive=None,
                  runs: str = "*") -> float:
    """Wait until the flight log under `flights` (one vehicle's, or the runs matching the
    glob `runs`) records a transition to `mode`; return its time (s, the service's
    monotonic clock). `alive()` returning False (the service died) or `timeout` s passing
    fails the wait."""
    e = wait_for_event(flights, lambda e: e.kind == "transition" and e.fields.get("new") == mode,
                       timeout, alive=alive, runs=runs, what=f"transition to {mode}")
    return e.t
