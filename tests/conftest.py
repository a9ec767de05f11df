"""Shared fixtures: free loopback ports and an emulated plant running in a background thread."""
from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import threading

import pytest

# Real-time tests run in serial lanes (pyproject: -n 3 --dist loadgroup, the scheduler
# below): two lanes of flights, each on a worker of its own, and a lane of the short
# real-time tests (a plant in a thread, a zenoh session, a subprocess on a clock) that
# the worker first done with its flights takes after them; flights-a with the short
# lane takes about as long as flights-b. The third worker runs the lockstep and unit
# tests from the start, and the other two join it once their lanes are done, below
# every real-time test's processes: a worker yields the machine (nice 19, in a session
# whose scheduling group is niced as well) before its first lockstep test, and the
# processes its tests start inherit it. Where the kernel shares the CPU by session
# (autogroup), each flight process, started in a session of its own, is a group of its
# own, and a nice orders only the processes of one group.
# A flight (a service and a plant process) takes about 0.3 of a core (a solo flight
# following its field: the service 16.1 %, the plant 15.4 %) and a fleet flight about
# 0.7 (three services at 13.4-13.9 %, the plant stepping three vehicles 24.7 %, the
# router 1.3 %), so the two lanes' flights fit in one core when the other is kept busy,
# and leave the lockstep worker the rest. Measured on fresh clones, pytest's time: two
# workers, the lockstep tests after the lanes, 574.1 s with one core busy; three
# workers, 408.7 s busy and 357.9 s idle with the fleet flights alone on the machine
# (each other real-time test waiting for them), 327.6 s idle beside the other lane.
# With the harnesses' signal tests (test_processes.py, 66 s) the lanes summed, idle:
# flights-a 306 s, flights-b 448 s, realtime 69 s, so test_soak.py (31 s) moved to
# flights-a.
# (A third worker once starved the flights of busy runs, each a mocap coasting hold or
# a plant behind real time: a service starved for a while then took its queued mocap
# frames for a step of Motive's clock and read them 65 at a time;
# companion.adapters.natnet now reads and times them as the stream sent them.)
# Flights shared by several tests (module-scoped fixtures in test_faults.py and
# test_bringup.py) rely on a module's tests running together, which a lane (one work
# unit) keeps.
FLIGHT_LANES = ("flights-a", "flights-b")
REALTIME_LANES = {
    **dict.fromkeys(("test_bringup.py", "test_faults.py", "test_plant_mavlink.py",
                     "test_security.py", "test_service_notify.py", "test_soak.py"), "flights-a"),
    **dict.fromkeys(("test_e2e.py", "test_faults_zenoh.py", "test_fleet.py",
                     "test_landing_flights.py", "test_processes.py", "test_sitl.py"),
                    "flights-b"),
    **dict.fromkeys(("test_bridge.py", "test_flightlog.py", "test_link.py", "test_mocap.py",
                     "test_plant_cli.py", "test_plant_mavsdk.py", "test_plant_natnet.py",
                     "test_zenoh_pose.py", "test_ground_cli.py", "test_pacing.py"), "realtime"),
}
LANES = (*FLIGHT_LANES, "realtime")  # in the order the lane workers take them
# A test in a lane's file that starts nothing on a clock (a lockstep flight, a parser or
# config property) is marked so: it goes with the lockstep and unit tests, not the lane.
LOCKSTEP_MARK = "lockstep"
LOCKSTEP_NICE = 19


def _lane(item) -> str | None:
    """The real-time lane of a test, or None for a lockstep or unit test."""
    if item.get_closest_marker(LOCKSTEP_MARK) is not None:
        return None
    return REALTIME_LANES.get(item.path.name)


def _worker_index(workerid: str) -> int:
    return int(workerid.removeprefix("gw"))


def _yield_the_machine() -> None:
    """Put this worker (and what it starts) below every real-time test's processes: nice
    LOCKSTEP_NICE, and where the kernel shares the CPU by session (autogroup) a session
    of its own whose group is niced as well."""
    os.nice(LOCKSTEP_NICE - os.nice(0))
    with contextlib.suppress(OSError):
        os.setsid()
        with open("/proc/self/autogroup", "w") as group:
            group.write(str(LOCKSTEP_NICE))


def pytest_runtest_setup(item):
    if (_lane(item) is None and hasattr(item.config, "workerinput")
            and os.nice(0) < LOCKSTEP_NICE):
        _yield_the_machine()  # inherited by the processes its tests start


def pytest_configure(config):
    config.addinivalue_line("markers", f"{LOCKSTEP_MARK}: starts nothing on a clock (not in "
                            "its file's real-time lane)")
    config.addinivalue_line("markers", "sitl: flies a real autopilot's SITL (skipped where "
                            "FLATFIELD_PX4_SITL / FLATFIELD_ARDUPILOT_SITL name no binary)")


@pytest.hookimpl(tryfirst=True)
def pytest_xdist_make_scheduler(config, log):
    """--dist loadgroup, with the lanes handed to the first two workers first (one takes
    flights-a, then realtime; the other flights-b), never to other workers (with -n
    above 2) while those live."""
    from xdist.scheduler import LoadGroupScheduling

    class LaneScheduling(LoadGroupScheduling):
        def _assign_work_unit(self, node) -> None:
            if _worker_index(node.workerinput["workerid"]) < len(FLIGHT_LANES):
                pick = next((lane for lane in LANES if lane in self.workqueue), None)
            else:  # anything but a lane, unless only lanes are left (never while those live)
                pick = next((scope for scope in self.workqueue if scope not in LANES), None)
            if pick is not None:
                self.workqueue.move_to_end(pick, last=False)
            super()._assign_work_unit(node)

    return LaneScheduling(config, log)


# The lockstep modules with the longest single tests, queued first so that no worker is
# left running one alone at the end: in collection order, the 57 s reproduce test began
# as the lanes ended and ran 30 s past every other test (idle run, 3 workers).
LONG_FIRST = ("test_reproduce.py", "test_robustness.py", "test_thrust_curve.py",
              "test_wind.py", "test_companion_lockstep.py", "test_fuzz.py")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    # stable: else as collected
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
    for item in items:
        lane = _lane(item)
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
