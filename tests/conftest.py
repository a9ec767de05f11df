"""Shared fixtures: free loopback ports and an emulated plant running in a background thread."""
from __future__ import annotations

import asyncio
import contextlib
import socket
import threading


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
