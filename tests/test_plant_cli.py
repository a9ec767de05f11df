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

from conftest import free_udp_port
from sitl_plant.truth import COLUMNS

pytestmark = pytest.mark.timeout(60)


def test_plant_process_streams_records_truth_and_exits_cleanly(tmp_path):
    mav = free_udp_port()
    truth = tmp_path / "truth.csv"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", mav))
        gcs.settimeout(5.0)
        proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_plant", "--vehicles", "2",
             "--mavlink", f"udp://127.0.0.1:{mav}?local={free_udp_port()}",
             "--natnet", f"127.0.0.1:{free_udp_port()}:1511", "--truth", str(truth)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            data, _ = gcs.recvfrom(2048)  # telemetry arrives where an offboard API listens
            assert data[0] == 0xFD  # MAVLink 2
            time.sleep(1.5)  # the file is flushed at least once a second
            rows = list(csv.reader(truth.open()))
            assert tuple(rows[0]) == COLUMNS and len(rows) > 50
            assert {r[1] for r in rows[1:]} == {"1", "2"}
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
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


def test_the_plant_never_imports_the_companion():
    code = ("import sys, pkgutil, importlib, sitl_plant\n"
            "for m in pkgutil.walk_packages(sitl_plant.__path__, 'sitl_plant.'):\n"
            "    if m.name != 'sitl_plant.__main__':\n"
            "        importlib.import_module(m.name)\n"
            "print(sorted(n for n in sys.modules if n.split('.')[0] == 'companion'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
