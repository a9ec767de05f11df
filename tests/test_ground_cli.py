"""Ground-station CLI against a real vehicle bridge on 127.0.0.1: field push/show,
command, fleet watch/plot in process, and `flatfield router` as a subprocess."""
from __future__ import annotations

import json
import signal
import sys
from pathlib import Path

import pytest

from companion.cli import main
from companion.lab.processes import Children
from test_bridge import SPEC, endpoint, running_vehicle, wait_for


@pytest.fixture
def vehicle():
    ep = endpoint()
    with running_vehicle(listen=ep) as (bridge, updates):
        yield ep, bridge, updates


def test_field_push_show_and_exit_codes(vehicle, tmp_path, capsys):
    ep, bridge, updates = vehicle
    good = tmp_path / "good.json"
    good.write_text(json.dumps(SPEC))
    assert main(["field", "push", "uav1", str(good), "--connect", ep]) == 0
    out = capsys.readouterr().out
    assert "field accepted: version 2" in out and "speed <=" in out
    assert [u.version for u in updates] == [2]

    fast = json.loads(json.dumps(SPEC))
    fast["terms"][0]["speed"] = 30.0
    bad = tmp_path / "fast.json"
    bad.write_text(json.dumps(fast))
    assert main(["field", "push", "uav1", str(bad), "--connect", ep]) == 3
    out = capsys.readouterr().out
    assert "field rejected: infeasible: speed" in out and "keeping field v2" in out

    assert main(["field", "show", "uav1", "--connect", ep]) == 0
    out = capsys.readouterr().out
    assert out.startswith("uav1: field v2") and json.loads(out.split("\n", 1)[1]) == SPEC

    # A vehicle nobody serves, and an endpoint nobody listens on.
    assert main(["field", "push", "uav9", str(good), "--connect", ep, "--timeout", "0.5"]) == 1
    assert main(["field", "show", "uav1", "--connect", endpoint()]) == 1
    assert "cannot connect" in capsys.readouterr().err
    # check / example still work beside push / show
    assert main(["field", "check", "limit_cycle", "--step", "0.2"]) == 0


def test_command_exit_codes(vehicle, capsys):
    ep, _, _ = vehicle
    assert main(["command", "uav1", "land", "--connect", ep]) == 0
    assert "uav1 land: ok" in capsys.readouterr().out
    assert main(["command", "uav1", "arm", "--connect", ep]) == 3
    assert "refused: arm: already armed" in capsys.readouterr().out


def test_fleet_watch_once_and_plot(tmp_path, capsys):
    ep = endpoint()
    with running_vehicle("uav1", listen=ep, position=(1.0, 2.0, -0.5)):
        with running_vehicle("uav2", connect=ep, position=(-1.5, 0.25, -1.0)):
            assert main(["fleet", "watch", "--once", "--wait", "1.0", "--connect", ep]) == 0
            table = capsys.readouterr().out.splitlines()
            print("\n".join(table))
            assert table[0].split()[:3] == ["id", "mode", "x"]
            rows = {line.split()[0]: line.split() for line in table[2:]}
            assert set(rows) == {"uav1", "uav2"}
            assert rows["uav2"][1:5] == ["follow", "-1.50", "0.25", "-1.00"]
            assert rows["uav1"][5:8] == ["1.00", "v1", "fresh"]
            png = tmp_path / "tracks.png"
            assert main(["fleet", "plot", "-o", str(png), "--duration", "1.0",
                         "--connect", ep]) == 0
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert "uav1 (" in capsys.readouterr().out


def test_router_subprocess_routes_a_push_and_stops_on_sigterm(tmp_path):
    ep = endpoint()
    log = tmp_path / "router.log"
    with Children() as children:
        proc = children.spawn("router", [sys.executable, "-m", "companion", "router",
                                         "--listen", ep], log,
                              cwd=Path(__file__).resolve().parent.parent)
        # Its start-up (a process, zenoh's imports) on a busy machine: seconds.
        wait_for(lambda: "listening on" in log.read_text() or proc.poll() is not None, 60.0)
        assert "listening on" in log.read_text(), log.read_text()
        # A vehicle and a ground station that only know the router.
        with running_vehicle("uav1", connect=ep, mode="client") as (_, updates):
            good = tmp_path / "good.json"
            good.write_text(json.dumps(SPEC))
            assert main(["field", "push", "uav1", str(good), "--connect", ep]) == 0
            assert wait_for(lambda: len(updates) == 1)
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    assert proc.returncode == 0, log.read_text()
    assert "router stopped" in log.read_text()
