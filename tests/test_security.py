"""Security of a vehicle in flight, through the real path: MAVLink 2 signing end to end
(the service signs; the autopilot, holding the key, ignores forged, unsigned and replayed
commands) and no listening socket beyond the configured ones."""
from __future__ import annotations

import os
import re
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.lab.demo import _clock_offset, free_port, read_truth
from companion.adapters.flightlog import read_flight
from companion.lab.loopback import solo
from realtime import wait_for_mode

_TCP_LISTEN = "0A"


def _hex_address(text: str) -> tuple[str, int]:
    """'0100007F:1F90' (/proc/net/{tcp,udp}) -> ('127.0.0.1', 8080); IPv6 shown as hex."""
    addr, port = text.split(":")
    if len(addr) == 8:
        host = socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1])
    else:
        words = [bytes.fromhex(addr[i:i + 8])[::-1] for i in range(0, 32, 8)]
        host = socket.inet_ntop(socket.AF_INET6, b"".join(words))
    return host, int(port, 16)


def open_ports(pid: int) -> set[tuple[str, str, int]]:
    """(protocol, local host, local port) of every UDP socket and every listening TCP
    socket that process `pid` and its children hold: what a remote could send to."""
    pids = [pid] + [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    inodes = set()
    for p in pids:
        for fd in Path(f"/proc/{p}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue  # closed meanwhile
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    out = set()
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            f = line.split()
            local, state, inode = f[1], f[3], f[9]
            if inode in inodes and (proto.startswith("udp") or state == _TCP_LISTEN):
                host, port = _hex_address(local)
                out.add((proto.rstrip("6"), host, port))
    return out


def _disarm(sender: mavlink.MAVLink) -> bytes:
    """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM, forced (21196: even in flight)."""
    return sender.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                      0, 21196, 0, 0, 0, 0, 0).pack(sender)


def _signed(key: bytes, stamp: int) -> mavlink.MAVLink:
    """A sender posing as the service (1/191, link 0), signing with `key` at `stamp`."""
    m = mavlink.MAVLink(None, 1, 191)
    m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = key, True, stamp
    return m


@pytest.mark.timeout(150)
def test_signed_flight_ignores_forged_commands_and_listens_only_where_configured(tmp_path):
    key = os.urandom(32)
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(key.hex())
    key_file.chmod(0o600)
    zenoh_port = free_port(socket.SOCK_STREAM)
    with solo(tmp_path, {"link": {"signing_key": str(key_file)},
                         "zenoh": {"enabled": True, "listen": f"tcp/127.0.0.1:{zenoh_port}"}},
              ("--signing-key", key.hex())) as v:
        # Following, on signed setpoints, and on the cycle.
        wait_for_mode(v.flights, "follow", 60.0, alive=lambda: v.companion.poll() is None)
        time.sleep(2.0)
        assert v.companion.poll() is None, (tmp_path / "companion.log").read_text()[-2000:]
        ports = open_ports(v.companion.pid)
        # Forced disarms at the autopilot's port, as an intruder on the network would.
        now = int((time.time() - 1420070400) * 100_000)  # 10 us since 2015 (signing epoch)
        forged = {"unsigned": _disarm(mavlink.MAVLink(None, 1, 191)),
                  "wrong key": _disarm(_signed(os.urandom(32), now)),
                  "replayed (10 s old)": _disarm(_signed(key, now - 1_000_000))}
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for frame in forged.values():
                s.sendto(frame, ("127.0.0.1", v.ports["local"]))
        t_forged = time.monotonic()
        time.sleep(7.0)
        assert v.companion.poll() is None
    # Only what the configuration names: the MAVLink port, the zenoh listener, and the
    # NatNet client's socket on mocap.local (unicast frames come back to it).
    expected = {("udp", "127.0.0.1", v.ports["mavlink"]), ("tcp", "127.0.0.1", zenoh_port)}
    natnet = {x for x in ports - expected if x[0] == "udp" and x[1] == "127.0.0.1"}  # mocap.local
    print(f"open ports of the service: {sorted(ports)}")
    assert len(natnet) == 1 and ports == expected | natnet, sorted(ports)
    # Signing: the flight went on, armed and airborne, through the forged disarms.
    rec = read_flight(next((tmp_path / "flights").glob("uav1-*")))
    w = (rec.t > t_forged) & (rec.t < t_forged + 6.0)
    assert set(rec.mode[w]) == {"follow"}
    truth = read_truth(v.truth)
    tw = truth.t + _clock_offset(truth, rec, 0.0)
    tw = (tw > t_forged) & (tw < t_forged + 6.0)
    assert tw.sum() > 500 and truth.armed[tw].all() and not truth.landed[tw].any()
    plant_log = (tmp_path / "plant.log").read_text()
    rejects = [int(n) for n in re.findall(r"(\d+) signing rejects", plant_log)]
    stats = [e.fields["link"] for e in rec.events if e.kind == "stop" and e.fields.get("link")][-1]
    print(f"forged disarms sent: {list(forged)}; the plant's signing rejects {max(rejects)}; "
          f"service link: {stats}")
    assert max(rejects) == len(forged)  # and none of the service's own frames
    assert "ignored COMMAND_LONG from 1/191: unsigned" in plant_log
    assert stats["unsigned_rejected"] == stats["bad_signature"] == stats["replayed"] == 0
