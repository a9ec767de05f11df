"""Deployment pieces: the systemd units, the example configuration, and sd_notify.

The units are checked by systemd's own ``systemd-analyze verify`` (offline, with the
ExecStart path pointed at this environment's ``flatfield``), with any diagnostic line
counted as a failure: verify only warns about a misspelt directive. sd_notify is checked
against real AF_UNIX datagram sockets bound here (file-system and abstract), and its
datagrams against those of systemd's own ``systemd-notify``.

``python tests/test_systemd.py --write-example`` regenerates systemd/uav1.toml.example
after a change to the configuration schema.
"""
from __future__ import annotations

import dataclasses
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import pytest

from companion.config import Config, describe, load_config
from companion.adapters.notify import Notifier

ROOT = Path(__file__).resolve().parent.parent
UNITS = ROOT / "systemd"
EXAMPLE = UNITS / "uav1.toml.example"
INSTALLED_FLATFIELD = "/opt/flatfield/venv/bin/flatfield"
# unit file -> the name verified (a template is verified through an instance)
UNIT_NAMES = {
    "flatfield-companion@.service": "flatfield-companion@uav1.service",
    "flatfield-plant@.service": "flatfield-plant@bench.service",
    "flatfield-router.service": "flatfield-router.service",
}
EXAMPLE_HEADER = """\
# /etc/flatfield/uav1.toml: the configuration of vehicle uav1, read by
# flatfield-companion@uav1.service. Every key is optional and shown at its default;
# keep only the ones you change (a vehicle on a serial link needs at least link.url,
# e.g. "serial:/dev/ttyACM0:921600", and mocap.server / mocap.rigid_body).
# log.dir must stay under /var/lib/flatfield, the service's only writable place.

"""


def example_text() -> str:
    return EXAMPLE_HEADER + describe(Config())


# --- units --------------------------------------------------------------------------------

def _analyze() -> str:
    path = shutil.which("systemd-analyze")
    if path is None:
        pytest.fail("systemd-analyze not found (Debian: apt install systemd)")
    return path


def _flatfield() -> str:
    exe = Path(sys.executable).with_name("flatfield")
    assert exe.is_file(), f"no flatfield entry point next to {sys.executable}"
    return str(exe)


def _stage(tmp: Path, unit: str, text: str) -> Path:
    """Copy a unit into tmp with ExecStart pointing at this environment's flatfield."""
    assert INSTALLED_FLATFIELD in text, f"{unit}: ExecStart is not {INSTALLED_FLATFIELD}"
    (tmp / unit).write_text(text.replace(INSTALLED_FLATFIELD, _flatfield()))
    return tmp / UNIT_NAMES[unit]


def verify(tmp: Path, unit: str, text: str, dropin: str | None = None) -> list[str]:
    """Every problem systemd-analyze verify finds in the unit, as lines ([] = clean).

    Run twice: at the default level any output or a non-zero exit is a problem (missing
    binary, unknown key); at debug level, every ``FILE:LINE:`` diagnostic about the unit
    file is one too, because bad values (``DevicePolicy=shut``, ``WatchdogSec=2x``, an
    unknown system-call group) are reported only there. The one exception: a system call
    that systemd's own @system-service group names but this libseccomp does not know.
    ``dropin``: the text of a drop-in (``UNIT.d/test.conf``) verified along with the unit.
    """
    target = _stage(tmp, unit, text)
    if dropin is not None:
        (tmp / f"{unit}.d").mkdir()
        (tmp / f"{unit}.d" / "test.conf").write_text(dropin)
    problems = []
    for level in ("notice", "debug"):
        env = dict(os.environ, SYSTEMD_PAGER="", LC_ALL="C", SYSTEMD_LOG_LEVEL=level)
        r = subprocess.run([_analyze(), "verify", str(target)], capture_output=True,
                           text=True, timeout=60, env=env)
        if level == "notice":
            problems += [f"exit {r.returncode}"] * (r.returncode != 0)
            problems += (r.stdout + r.stderr).strip().splitlines()
            continue
        prefix = re.escape(str(tmp)) + r"/[^\s:]+"  # the unit or its drop-in
        for m in re.finditer(rf"({prefix}):(\d+): (.*?)(?={prefix}|\n|$)", r.stderr + r.stdout):
            syscall = re.fullmatch(r"Failed to parse system call, ignoring: (\w+)", m.group(3))
            if syscall and syscall.group(1) not in text:
                continue
            problems.append(f"{Path(m.group(1)).relative_to(tmp)}:{m.group(2)}: {m.group(3)}")
    return sorted(set(problems))


@pytest.mark.parametrize("unit", sorted(UNIT_NAMES))
def test_unit_verifies_clean(unit, tmp_path):
    assert verify(tmp_path, unit, (UNITS / unit).read_text()) == []


@pytest.mark.parametrize("mutation", [
    ("WatchdogSec=2s", "WachdogSec=2s"),          # misspelt directive: verify only warns
    ("[Service]", "[Servce]"),                    # misspelt section
    ("Restart=on-failure", "Restart=on-failur"),  # bad value
    ("DevicePolicy=closed", "DevicePolicy=shut"),  # reported at debug level only
    ("WatchdogSec=2s", "WatchdogSec=2x"),
    ("DeviceAllow=char-ttyACM rw", "DeviceAllow=char-ttyACM rwz"),
    ("SystemCallFilter=~@privileged", "SystemCallFilter=~@privilegd"),
    ("Type=notify", "Type=notify-reload"),        # not in systemd 252
    ("ExecStart=/opt/flatfield/venv/bin/flatfield ", "ExecStart=/opt/flatfield/venv/bin/flatfield-gone "),
], ids=["directive", "section", "value", "policy", "time", "rights", "syscalls", "type", "exec"])
def test_verify_catches_a_broken_unit(mutation, tmp_path):
    unit = "flatfield-companion@.service"
    text = (UNITS / unit).read_text()
    # The directive itself, not a comment that quotes it.
    broken, n = re.subn("^" + re.escape(mutation[0]), lambda m: mutation[1], text, count=1, flags=re.M)
    assert n == 1
    problems = verify(tmp_path, unit, broken)
    print(mutation[1], "->", problems)
    assert problems, f"{mutation[1]!r} went unnoticed"


def test_the_unit_lets_the_control_thread_take_its_realtime_priority(tmp_path):
    """The service raises its control thread to SCHED_FIFO itself (pacing.realtime): the
    unit grants the configured priority by RLIMIT_RTPRIO, with no capability, and does
    not forbid it; README.md says so. A bad value is a problem systemd reports."""
    unit = "flatfield-companion@.service"
    text = (UNITS / unit).read_text()
    one = {k: v[-1] for k, v in _directives(text).items()}
    assert int(one["Service.LimitRTPRIO"]) >= Config().control.realtime_priority > 0
    assert "Service.RestrictRealtime" not in one and one["Service.CapabilityBoundingSet"] == ""
    readme = (ROOT / "README.md").read_text()
    assert f"`LimitRTPRIO={one['Service.LimitRTPRIO']}`" in readme
    assert f"`control.realtime_priority`, {Config().control.realtime_priority}" in readme
    assert verify(tmp_path, unit, text) == []
    broken = tmp_path / "broken"
    broken.mkdir()
    problems = verify(broken, unit, text.replace("LimitRTPRIO=40", "LimitRTPRIO=forty"))
    assert any(p.startswith(unit) and "forty" in p for p in problems), problems


def test_the_plant_unit_runs_it_above_the_services_control_loops(tmp_path):
    """The plant's unit asks for the harnesses' priority (companion.lab.demo), above the
    service's, grants it by RLIMIT_RTPRIO and lets it be set (sched_setscheduler is in
    @resources)."""
    from companion.lab.demo import PLANT_PRIORITY

    unit = "flatfield-plant@.service"
    text = (UNITS / unit).read_text()
    d = _directives(text)
    one = {k: v[-1] for k, v in d.items()}
    assert f"plant --realtime {PLANT_PRIORITY} " in one["Service.ExecStart"]
    assert int(one["Service.LimitRTPRIO"]) >= PLANT_PRIORITY > Config().control.realtime_priority
    assert "Service.RestrictRealtime" not in one
    assert not any("@resources" in v for v in d["Service.SystemCallFilter"])
    assert verify(tmp_path, unit, text) == []


def _directives(text: str) -> dict[str, list[str]]:
    """'Section.Key' -> values, in order (a key may repeat); comments skipped."""
    out: dict[str, list[str]] = {}
    section = ""
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def _seconds(value: str) -> float:
    units = {"ms": 1e-3, "s": 1.0, "min": 60.0, "": 1.0}
    m = re.fullmatch(r"([0-9.]+)\s*(ms|s|min|)", value)
    assert m, value
    return float(m.group(1)) * units[m.group(2)]


def test_companion_unit_matches_the_service_and_its_configuration():
    d = _directives((UNITS / "flatfield-companion@.service").read_text())
    one = {k: v[-1] for k, v in d.items()}
    cfg = Config()
    assert one["Service.Type"] == "notify" and one["Service.NotifyAccess"] == "main"
    assert one["Service.ExecStart"] == f"{INSTALLED_FLATFIELD} companion --config /etc/flatfield/%i.toml"
    assert one["Unit.AssertPathExists"] == "/etc/flatfield/%i.toml"
    assert one["Service.Restart"] == "on-failure"
    assert one["Service.RestartPreventExitStatus"] == "78"  # `flatfield companion`: bad config
    # Logs go where the service may write.
    assert Path(cfg.log.dir) == Path("/var/lib") / one["Service.StateDirectory"]
    assert one["Service.ProtectSystem"] == "strict"
    # The watchdog is fed from a loop running far faster than half its interval.
    assert _seconds(one["Service.WatchdogSec"]) / 2 > 20 / cfg.control.rate_hz
    # An orderly landing from the geofence ceiling fits in the stop timeout, twice over.
    assert cfg.flight.on_stop == "land"
    land = -cfg.failsafe.geofence_min[2] / cfg.flight.land_speed
    assert _seconds(one["Service.TimeoutStopSec"]) >= 2 * land + 10
    # Serial ports stay reachable: by group and by device ACL, and not hidden.
    assert "dialout" in one["Service.SupplementaryGroups"].split()
    allowed = {v.split()[0] for v in d["Service.DeviceAllow"]}
    assert {"char-ttyACM", "char-ttyUSB", "char-ttyAMA"} <= allowed
    assert one.get("Service.PrivateDevices", "no") == "no"
    assert set(one["Service.RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert one["Service.CapabilityBoundingSet"] == ""
    assert "Service.RestrictRealtime" not in one


@pytest.mark.parametrize("unit", sorted(UNIT_NAMES))
def test_unit_exposure_is_low(unit, tmp_path):
    target = _stage(tmp_path, unit, (UNITS / unit).read_text())
    r = subprocess.run([_analyze(), "security", "--offline=true", "--no-pager", str(target)],
                       capture_output=True, text=True, timeout=60, env=dict(os.environ, LC_ALL="C"))
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout)
    assert m, r.stdout[-500:] + r.stderr
    score = float(m.group(1))
    print(f"{UNIT_NAMES[unit]}: exposure {score}")
    assert score <= 2.5  # systemd rates <= 2.9 "OK"; a dropped hardening line shows here


# --- example configuration ---------------------------------------------------------------

def test_example_config_is_the_schema():
    assert EXAMPLE.read_text() == example_text(), (
        "systemd/uav1.toml.example is stale: python tests/test_systemd.py --write-example")


def test_example_config_reads_back_to_the_defaults():
    cfg = load_config(EXAMPLE)
    assert cfg == Config()
    assert cfg.vehicle.id == "uav1"
    # Every key of every section is in the file (describe() drops none).
    text = EXAMPLE.read_text()
    for sec in dataclasses.fields(Config):
        assert f"[{sec.name}]" in text
        for f in dataclasses.fields(getattr(cfg, sec.name)):
            assert re.search(rf"^{f.name} = ", text, re.M), f"{sec.name}.{f.name}"


def test_the_service_command_accepts_the_example_and_refuses_a_bad_one(tmp_path):
    """Through the command the unit runs; a bad file exits 78, which the unit does not restart."""
    def check(path):
        return subprocess.run([_flatfield(), "companion", "--check-config", "--config", str(path)],
                              capture_output=True, text=True, timeout=60)
    ok = check(EXAMPLE)
    assert ok.returncode == 0, ok.stderr
    bad = tmp_path / "uav1.toml"
    text = EXAMPLE.read_text()
    assert "\nrate_hz = " in text
    bad.write_text(re.sub(r"(?m)^rate_hz = .*$", "rate_hz = -1.0", text, count=1))
    refused = check(bad)
    assert refused.returncode == 78 and "control.rate_hz" in refused.stderr


# --- sd_notify ---------------------------------------------------------------------------

class Receiver:
    """A bound AF_UNIX datagram socket standing in for the service manager's."""

    def __init__(self, abstract: bool):
        if abstract:
            name = f"flatfield-test-{uuid.uuid4().hex}"
            self.address, self.env_value = "\0" + name, "@" + name
        else:
            self.dir = tempfile.mkdtemp(prefix="ffn", dir="/tmp")  # sun_path is 108 bytes
            self.address = self.env_value = os.path.join(self.dir, "notify")
        self.abstract = abstract
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.address)
        self.sock.settimeout(5.0)  # only guards a missing datagram; never reached when it works

    def recv(self) -> str:
        return self.sock.recv(4096).decode()

    def pending(self) -> list[str]:
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                out.append(self.sock.recv(4096).decode())
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(5.0)
        return out

    def close(self):
        self.sock.close()
        if not self.abstract:
            Path(self.address).unlink(missing_ok=True)

    def rebind(self):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.address)
        self.sock.settimeout(5.0)


@pytest.fixture(params=["path", "abstract"])
def receiver(request):
    r = Receiver(request.param == "abstract")
    yield r
    r.close()
    if not r.abstract:
        shutil.rmtree(r.dir, ignore_errors=True)


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_notify_messages(receiver, monkeypatch):
    monkeypatch.setenv("NOTIFY_SOCKET", receiver.env_value)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    with Notifier.from_env() as n:
        assert n.enabled and n.watchdog_interval is None
        assert n.ready()
        assert receiver.recv() == "READY=1"
        assert n.ready("following limit_cycle")
        assert receiver.recv() == "READY=1\nSTATUS=following limit_cycle"
        assert n.status("hold: mocap coasting")
        assert receiver.recv() == "STATUS=hold: mocap coasting"
        # A status line cannot smuggle in another assignment.
        assert n.status("landing\nREADY=1\r\nWATCHDOG=trigger\0x")
        assert receiver.recv() == "STATUS=landing READY=1 WATCHDOG=trigger x"
        assert n.extend_timeout(30)
        assert receiver.recv() == "EXTEND_TIMEOUT_USEC=30000000"
        assert not n.extend_timeout(float("nan")) and not n.extend_timeout(-1)
        assert n.stopping("landing")
        assert receiver.recv() == "STOPPING=1\nSTATUS=landing"
        assert not n.watchdog()  # no WatchdogSec: nothing sent
        assert receiver.pending() == []
        assert (n.sent, n.errors) == (6, 0)


def test_notify_datagrams_match_systemd_notify(receiver):
    """The same bytes as systemd's own systemd-notify(1) sends."""
    tool = shutil.which("systemd-notify")
    assert tool, "systemd-notify not found (Debian: apt install systemd)"
    env = dict(os.environ, NOTIFY_SOCKET=receiver.env_value)
    n = Notifier.from_env(env)
    cases = [(["--ready", "--status=following"], lambda: n.ready("following")),
             (["--status=hold"], lambda: n.status("hold")),
             (["STOPPING=1"], n.stopping)]
    for args, ours in cases:
        subprocess.run([tool, "--no-block", *args], env=env, check=True, timeout=10)
        theirs = receiver.recv()
        assert ours()
        assert receiver.recv() == theirs
    n.close()


def test_watchdog_is_rate_limited_to_half_the_interval(receiver):
    clock = Clock()
    env = {"NOTIFY_SOCKET": receiver.env_value, "WATCHDOG_USEC": "2000000",
           "WATCHDOG_PID": str(os.getpid())}
    n = Notifier.from_env(env, clock=clock)
    assert n.watchdog_interval == 2.0
    rate = 200  # control ticks per second
    sent_at = []
    for k in range(10 * rate):  # 10 s of ticks
        clock.t = k / rate
        if n.watchdog():
            sent_at.append(clock.t)
    got = receiver.pending()
    assert got == ["WATCHDOG=1"] * len(sent_at)
    assert sent_at[0] == 0.0 and len(sent_at) == 10
    gaps = [b - a for a, b in zip(sent_at, sent_at[1:])]
    assert min(gaps) >= 1.0  # at most one per half interval
    assert max(gaps) <= 1.0 + 1 / rate < 2.0  # and never near the timeout
    n.close()


@pytest.mark.parametrize("env", [
    {"WATCHDOG_USEC": "abc"}, {"WATCHDOG_USEC": "0"}, {"WATCHDOG_USEC": "-5"},
    {"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"},     # armed for another process
    {"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "self?"},
], ids=["text", "zero", "negative", "other-pid", "bad-pid"])
def test_watchdog_off_unless_meant_for_us(receiver, env):
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.env_value, **env})
    assert n.watchdog_interval is None
    assert not n.watchdog()
    assert n.ready()  # notification itself still works
    assert receiver.pending() == ["READY=1"]
    n.close()


@pytest.mark.parametrize("value", [None, "", "relative/notify", "@", "vsock:2:1234"])
def test_no_or_unusable_notify_socket_is_a_quiet_no_op(value):
    env = {"WATCHDOG_USEC": "1000000"} | ({} if value is None else {"NOTIFY_SOCKET": value})
    n = Notifier.from_env(env)
    assert not n.enabled and n.watchdog_interval is None
    assert not any([n.ready(), n.status("x"), n.watchdog(), n.stopping(), n.extend_timeout(5)])
    assert (n.sent, n.errors) == (0, 0)


def test_socket_that_disappears_and_comes_back(receiver):
    clock = Clock()
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.env_value, "WATCHDOG_USEC": "1000000"},
                          clock=clock)
    assert n.ready() and receiver.recv() == "READY=1"
    receiver.close()  # the manager's socket is gone (unlinked / closed)
    assert not n.status("following")
    assert not n.stopping()
    assert n.errors == 2
    # A vanished socket costs one attempt per half interval, not one per tick.
    for k in range(1000):
        clock.t = k / 1000
        assert not n.watchdog()
    assert n.errors == 4  # at t = 0 and t = 0.5
    receiver.rebind()
    clock.t = 1.0
    assert n.watchdog() and receiver.recv() == "WATCHDOG=1"
    assert n.status("back") and receiver.recv() == "STATUS=back"
    n.close()


def test_full_socket_queue_never_blocks(receiver):
    """A manager that does not read: sends fail fast (EAGAIN) instead of stalling the loop."""
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.env_value})
    results = [n.status(f"tick {i}") for i in range(2000)]
    assert results[0] and not results[-1]
    assert n.errors == results.count(False) > 0
    delivered = receiver.pending()
    assert len(delivered) == results.count(True) == n.sent
    assert delivered[0] == "STATUS=tick 0"
    assert n.status("after") and receiver.recv() == "STATUS=after"
    n.close()


if __name__ == "__main__":
    if sys.argv[1:] == ["--write-example"]:
        EXAMPLE.write_text(example_text())
        print(f"wrote {EXAMPLE}")
    else:
        sys.exit(f"usage: python {sys.argv[0]} --write-example")
