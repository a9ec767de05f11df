"""`flatfield companion` as systemd runs it: a separate process with NOTIFY_SOCKET and
WATCHDOG_USEC, flying the plant (another process) over loopback. READY=1 comes only once
the link, the mocap and the estimator are up; STATUS= carries the flight mode; WATCHDOG=1
comes from the control loop; SIGTERM lands the vehicle, says STOPPING=1 and exits 0 with
the flight log closed."""
from __future__ import annotations

import contextlib
import signal
import socket
import sys
import time

import pytest

from companion.config import config_from_dict, describe
from companion.lab.demo import free_port
from companion.lab.processes import Children
from companion.adapters.flightlog import read_flight

pytestmark = pytest.mark.timeout(120)


def test_companion_speaks_sd_notify_and_stops_orderly_on_sigterm(tmp_path):
    ports = {k: free_port() for k in ("mavlink", "local", "natnet", "data")}
    cfg = config_from_dict({
        "link": {"url": f"udpin:127.0.0.1:{ports['mavlink']}"},
        "mocap": {"command_port": ports["natnet"], "data_port": ports["data"]},
        "zenoh": {"enabled": False}, "log": {"dir": str(tmp_path / "flights")}})
    (tmp_path / "uav1.toml").write_text(describe(cfg))
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(0.2)
    env = {"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": None}
    messages: list[tuple[float, str]] = []
    # Each in a session of its own, as a vehicle's processes are and as systemd starts one.
    with Children() as children, contextlib.closing(sock):
        children.spawn("plant", [sys.executable, "-m", "sitl_plant", "--mavlink",
                                 f"udp://127.0.0.1:{ports['mavlink']}?local={ports['local']}",
                                 "--natnet", f"127.0.0.1:{ports['natnet']}:{ports['data']}"],
                       tmp_path / "plant.log")
        comp = children.spawn("companion", [sys.executable, "-m", "companion", "companion",
                                            "--config", str(tmp_path / "uav1.toml")],
                              tmp_path / "companion.log", env=env)
        t0 = time.monotonic()
        t_follow = sent_term = None
        while time.monotonic() - t0 < 60 and comp.poll() is None:
            try:
                messages.append((time.monotonic(), sock.recv(4096).decode()))
            except socket.timeout:
                pass
            if t_follow is None and any("follow" in m for _, m in messages if m.startswith("STATUS=")):
                t_follow = time.monotonic()
            if t_follow is not None and sent_term is None and time.monotonic() > t_follow + 2.0:
                comp.send_signal(signal.SIGTERM)
                sent_term = time.monotonic()
        assert sent_term is not None, (tmp_path / "companion.log").read_text()[-2000:]
        assert comp.wait(30) == 0, (tmp_path / "companion.log").read_text()[-2000:]
    texts = [m for _, m in messages]
    ready = [i for i, m in enumerate(texts) if m.startswith("READY=1")]
    assert len(ready) == 1, texts[:10]
    assert "estimator up" in texts[ready[0]]
    statuses = [m for m in texts if m.startswith("STATUS=")]
    assert any("takeoff" in m for m in statuses) and any("follow" in m for m in statuses)
    # Watchdog pings from the loop, at most one per half interval (0.5 s).
    pings = [t for t, m in messages if m == "WATCHDOG=1"]
    assert len(pings) >= 5
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    # Timed where they arrive, so one late delivery shortens the next gap: count them
    # over the whole span rather than bound each gap from below.
    assert len(gaps) <= (pings[-1] - pings[0]) / 0.5 + 1 and max(gaps) < 1.0, gaps
    assert any(m.startswith("STOPPING=1") for m in texts)
    # The orderly stop landed the vehicle and the flight log is complete.
    flight = next((tmp_path / "flights").glob("uav1-*"))
    rec = read_flight(flight)
    assert rec.mode[-1] == "disarmed"
    assert rec.events[-1].kind == "stop" and rec.events[-1].text == "service stopped"
