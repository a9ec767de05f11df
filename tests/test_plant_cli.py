"""`python -m sitl_plant` as a process: starts on given ports, records truth, stops on SIGTERM."""
from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from companion.lab.processes import Children
from conftest import free_udp_port
from sitl_plant.truth import COLUMNS

pytestmark = pytest.mark.timeout(60)


def test_plant_process_streams_records_truth_and_exits_cleanly(tmp_path):
    mav = free_udp_port()
    truth = tmp_path / "truth.csv"
    log = tmp_path / "plant.log"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs, Children() as children:
        gcs.bind(("127.0.0.1", mav))
        gcs.settimeout(5.0)
        proc = children.spawn("plant", [
            sys.executable, "-m", "sitl_plant", "--vehicles", "2",
            "--mavlink", f"udp://127.0.0.1:{mav}?local={free_udp_port()}",
            "--natnet", f"127.0.0.1:{free_udp_port()}:1511", "--truth", str(truth)], log)
        data, _ = gcs.recvfrom(2048)  # telemetry arrives where an offboard API listens
        assert data[0] == 0xFD  # MAVLink 2
        time.sleep(1.5)  # the file is flushed at least once a second
        rows = list(csv.reader(truth.open()))
        assert tuple(rows[0]) == COLUMNS and len(rows) > 50
        assert {r[1] for r in rows[1:]} == {"1", "2"}
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    err = log.read_text()
    assert proc.returncode == 0, err
    assert "SIGTERM: stopping" in err and "plant stopped" in err
    assert "vehicle 2 (px4 profile)" in err
    rows = list(csv.DictReader(truth.open()))
    t = [float(r["t"]) for r in rows if r["sysid"] == "1"]
    assert all(b > a for a, b in zip(t, t[1:]))
    assert float(rows[-1]["y"]) == 1.0 and rows[-1]["mode"] == "AUTO.LOITER"


def test_flatfield_plant_help(capsys):
    from companion.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["plant", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--autopilot" in out and "--truth" in out and "--natnet" in out


def _python(code: str) -> str:
    """What ``python -c code`` prints; it must exit 0."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_the_plant_never_imports_the_companion():
    code = ("import sys, pkgutil, importlib, sitl_plant\n"
            "for m in pkgutil.walk_packages(sitl_plant.__path__, 'sitl_plant.'):\n"
            "    if m.name != 'sitl_plant.__main__':\n"
            "        importlib.import_module(m.name)\n"
            "print(sorted(n for n in sys.modules if n.split('.')[0] == 'companion'))")
    assert _python(code).strip() == "[]"


def test_the_plant_takes_the_realtime_scheduler_for_all_its_threads(tmp_path):
    """`--realtime 50`: every thread of the process runs under SCHED_FIFO 50, above the
    service's control loop (control.realtime_priority 40)."""
    from companion.config import Config
    from companion.lab.demo import PLANT_PRIORITY

    assert PLANT_PRIORITY > Config().control.realtime_priority
    log = tmp_path / "plant.log"
    with Children() as children:
        proc = children.spawn("plant", [
            sys.executable, "-m", "sitl_plant", "--realtime", str(PLANT_PRIORITY),
            "--mavlink", f"udp://127.0.0.1:{free_udp_port()}?local={free_udp_port()}",
            "--natnet", "off", "--truth", str(tmp_path / "truth.csv")], log)
        deadline = time.monotonic() + 30.0
        while "plant running" not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)
        assert f"the plant runs under SCHED_FIFO {PLANT_PRIORITY}" in log.read_text()
        policies = [(os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority)
                    for t in os.listdir(f"/proc/{proc.pid}/task")]
    # Stopped with SIGTERM on the way out of `children`.
    # Its BLAS threads from before the raise too, and the truth writer started after it.
    assert len(policies) >= 2 and set(policies) == {(os.SCHED_FIFO, PLANT_PRIORITY)}, policies
    assert proc.returncode == 0


def test_the_plant_refused_realtime_runs_on_and_says_why():
    code = ("import logging, os, resource, sys\n"
            "logging.basicConfig(level=logging.INFO, stream=sys.stdout)\n"
            "from sitl_plant.cli import take_realtime\n"
            "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
            "os.getuid() == 0 and os.setuid(65534)\n"
            "print('granted', take_realtime(50), os.sched_getscheduler(0) == os.SCHED_OTHER)")
    out = _python(code)
    assert "real-time scheduling (SCHED_FIFO 50) refused" in out
    assert "the plant runs under the normal scheduler" in out
    assert out.strip().endswith("granted False True")


def test_the_plant_refuses_a_priority_out_of_range():
    out = subprocess.run([sys.executable, "-m", "sitl_plant", "--realtime", "100"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "--realtime 100: a SCHED_FIFO priority is 1-99" in out.stderr
