"""Shared fixtures: free loopback ports and an emulated plant running in a background thread."""
from __future__ import annotations

import asyncio
import contextlib
import socket
import threading

import pytest

# Real-time flights (a service and a plant process, about 45 % of a core together, plus
# the test) run in two serial lanes, each lane on one of the two xdist workers
# (pyproject: -n 2 --dist loadgroup); the lockstep and unit tests fill in around them.
# A third worker running lockstep beside both lanes starved the flights on a 2-core
# machine (measured: 2-6 of ~470 tests failing per run on mocap gaps over 150 ms and
# control rates under 90 %, against 1 with two workers). The lanes hold about equal
# flight time (measured: a 310 s, b 290 s on an idle 2-core machine); the worker done
# first takes the lockstep and unit tests meanwhile. Flights shared by several tests
# (module-scoped fixtures in test_faults.py and test_bringup.py) rely on a module's
# tests running together, which a lane (one work unit of --dist loadgroup) keeps.
FLIGHT_LANES = {
    "test_faults.py": "flights-a", "test_plant_mavlink.py": "flights-a",
    "test_landing_flights.py": "flights-a",
    "test_fleet.py": "flights-b", "test_e2e.py": "flights-b", "test_faults_zenoh.py": "flights-b",
    "test_soak.py": "flights-b", "test_security.py": "flights-b", "test_bringup.py": "flights-b",
    "test_service_notify.py": "flights-b",
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        lane = FLIGHT_LANES.get(item.path.name)
        if lane is not None:
            item.add_marker(pytest.mark.xdist_group(lane))


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (bind to 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def plant_in_thread(cfg):
    """Run sitl_plant.runner.Plant(cfg) on its own event loop in a thread; yield the Plant.

    Ground truth can be read from plant.vehicles[i].truth() while it runs (the floats are
    replaced atomically under the GIL)."""
    from sitl_plant.runner import Plant

    plant = Plant(cfg)
    loop = asyncio.new_event_loop()
    started = threading.Event()
    stop_holder: dict = {}
    errors: list[BaseException] = []

    async def main():
        stop = asyncio.Event()
        stop_holder["stop"] = stop
        try:
            await plant.start()
            started.set()
            await plant.run(stop)
        except BaseException as exc:  # surfaced in the test thread
            errors.append(exc)
            started.set()
        finally:
            await plant.close()

    thread = threading.Thread(target=lambda: loop.run_until_complete(main()), daemon=True)
    thread.start()
    assert started.wait(10), "plant did not start"
    if errors:
        raise errors[0]
    try:
        yield plant
    finally:
        loop.call_soon_threadsafe(stop_holder["stop"].set)
        thread.join(10)
        loop.close()
        assert not thread.is_alive(), "plant thread did not stop"
    if errors:
        raise errors[0]
