"""What a harness starts, it stops: companion.lab.processes with tiny children (sleepers,
a child that starts one of its own) -- stopped on a normal end and on a signal, the last
started first, with what they started; gone when the harness is killed; the handlers
given back -- and the harnesses themselves (`flatfield demo`, `bench cpu`, `bench
soak-realtime`) as processes, signalled mid-flight: nothing of theirs is left."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.lab.demo import SERVICE_GRACE
from companion.lab.processes import Children
from test_bridge import wait_for

# A started Python child is up within this on a busy 2-core machine: its interpreter
# and our imports, about 0.3 s idle. The tests that start processes run in their lane
# at the normal priority: at nice 19 (the lockstep worker's) beside two busy cores a
# harness took 30-37 s to start and stop its four children, and once missed this.
START_S = 30.0
# A process sent SIGKILL (by a stop, or by the kernel as its parent died) is gone once
# it is next scheduled: milliseconds; this leaves a loaded 2-core machine its seconds.
GONE_S = 5.0

SLEEPER = "import time; time.sleep(60)"
# Starts a grandchild that sleeps (in its process group), says both pids, then sleeps;
# SIGTERM ends it (the default) and leaves the grandchild behind.
PARENT = """
import subprocess, sys, time
g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
print("pids", g.pid, flush=True)
time.sleep(60)
"""
# Says when SIGTERM came and when it ended, into argv[2]: a service landing, briefly.
RECORDER = """
import signal, sys, time
def stop(signum, frame):
    with open(sys.argv[2], "a") as f:
        f.write(f"{sys.argv[1]} term {time.monotonic()}\\n")
    time.sleep(0.3)
    with open(sys.argv[2], "a") as f:
        f.write(f"{sys.argv[1]} end {time.monotonic()}\\n")
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
print("up", flush=True)
time.sleep(60)
"""
# A harness: two recorders (or, with "stubborn", a child that ignores SIGTERM and has a
# minute's grace) and a worker pool; exits as the command line does on a Stopped.
HARNESS = """
import signal, sys, time
from companion.lab.processes import Children, Stopped, worker_pool
record, kind = sys.argv[1], sys.argv[2]
# As started from a terminal: a background job (a CI runner's, `cmd &`) inherits SIGINT
# ignored, and a harness keeps a signal it was told to ignore.
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.signal(signal.SIGHUP, signal.SIG_DFL)
try:
    with Children() as children, worker_pool(2) as pool:
        pool.map_async(time.sleep, [60, 60])
        if kind == "stubborn":
            children.spawn("stubborn", [sys.executable, "-c",
                           "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
                           "print('up', flush=True); time.sleep(60)"], record + ".stubborn",
                           grace=60.0)
        else:
            for name in ("plant", "service"):
                children.spawn(name, [sys.executable, "-c", sys.argv[3], name, record],
                               record + "." + name)
        print("running", flush=True)
        time.sleep(60)
except Stopped as exc:
    sys.exit(exc.exit_code)
"""


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting for init)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def _marked(mark: str) -> list[int]:
    """The running processes whose environment holds FLATFIELD_TEST_RUN=mark: set in a
    harness's, it is in every process started under it, whoever is its parent now."""
    needle = f"FLATFIELD_TEST_RUN={mark}".encode()
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if needle in (d / "environ").read_bytes().split(b"\0") and _alive(int(d.name)):
                    found.append(int(d.name))
            except OSError:
                continue
    return found


@contextlib.contextmanager
def _harness(tmp_path: Path, kind: str) -> Iterator[tuple[subprocess.Popen, str, Path]]:
    """HARNESS as a process, its children up; yields it, its mark and its record file.
    Whatever of it a failed test leaves is killed."""
    mark = uuid.uuid4().hex
    record = tmp_path / "record"
    h = subprocess.Popen([sys.executable, "-c", HARNESS, str(record), kind, RECORDER],
                         stdout=subprocess.PIPE, text=True, start_new_session=True,
                         env={**os.environ, "FLATFIELD_TEST_RUN": mark})
    try:
        assert h.stdout.readline().strip() == "running"
        logs = list(tmp_path.glob("record.*"))
        assert wait_for(lambda: all("up" in f.read_text() for f in logs), START_S), logs
        yield h, mark, record
    finally:
        _kill_all(mark)


def _kill_all(mark: str) -> None:
    for pid in _marked(mark):
        os.kill(pid, signal.SIGKILL)


@pytest.mark.timeout(60)
def test_a_stop_ends_the_child_and_what_it_left_behind(tmp_path):
    log = tmp_path / "parent.log"
    with Children() as children:
        p = children.spawn("parent", [sys.executable, "-c", PARENT], log, grace=1.0)
        assert wait_for(lambda: "pids" in log.read_text(), START_S), log.read_text()
        grandchild = int(log.read_text().split()[1])
        try:
            assert _alive(grandchild)
            children.stop("parent")
            assert p.returncode == -signal.SIGTERM
            # The parent ended at SIGTERM; its grandchild, in its group, at SIGKILL once
            # the grace was over.
            assert wait_for(lambda: not _alive(grandchild), GONE_S)
        finally:
            if _alive(grandchild):
                os.kill(grandchild, signal.SIGKILL)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP],
                         ids=lambda s: signal.Signals(s).name)
def test_a_signal_stops_the_children_last_started_first(tmp_path, sig):
    with _harness(tmp_path, "recorders") as (h, mark, record):
        assert len(_marked(mark)) == 5  # the harness, 2 pool workers, plant and service
        h.send_signal(sig)
        assert h.wait(START_S) == 128 + sig
        # Nothing left: the children were reaped, the pool workers terminated.
        assert wait_for(lambda: not _marked(mark), GONE_S), _marked(mark)
    events = [line.split()[:2] for line in record.read_text().splitlines()]
    # The service (started last) was stopped and ended before the plant was stopped.
    assert events == [["service", "term"], ["service", "end"], ["plant", "term"],
                      ["plant", "end"]], events


@pytest.mark.timeout(60)
def test_a_second_signal_cuts_the_grace_short(tmp_path):
    with _harness(tmp_path, "stubborn") as (h, mark, _):
        h.send_signal(signal.SIGTERM)
        time.sleep(0.5)  # the child ignores it, and has a minute
        assert h.poll() is None
        t = time.monotonic()
        h.send_signal(signal.SIGTERM)
        assert h.wait(START_S) == 128 + signal.SIGTERM
        assert time.monotonic() - t < 10.0  # not its grace: killed at once
        assert wait_for(lambda: not _marked(mark), GONE_S), _marked(mark)


@pytest.mark.timeout(60)
def test_a_killed_harness_takes_its_children_and_workers_with_it(tmp_path):
    with _harness(tmp_path, "recorders") as (h, mark, record):
        assert len(_marked(mark)) == 5, _marked(mark)
        h.kill()
        h.wait()
        # The kernel's parent-death signal (SIGKILL) to each, at the harness's death.
        assert wait_for(lambda: not _marked(mark), GONE_S), _marked(mark)
    assert not record.exists()  # none was stopped: they were killed


@pytest.mark.lockstep
def test_the_handlers_are_given_back_and_an_ignored_signal_stays_ignored():
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    old_hup = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with Children():
            assert signal.getsignal(signal.SIGTERM) is not before[signal.SIGTERM]
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            with Children():  # nested: handlers stay until the outer one leaves
                pass
            assert signal.getsignal(signal.SIGTERM) is not before[signal.SIGTERM]
        assert {s: signal.getsignal(s) for s in before} == before
    finally:
        signal.signal(signal.SIGHUP, old_hup)


@pytest.mark.lockstep
def test_children_are_forked_from_the_main_thread_only(tmp_path):
    errors: list[BaseException] = []

    def other(action) -> None:
        try:
            action()
        except RuntimeError as exc:
            errors.append(exc)

    with Children() as children:
        t = threading.Thread(target=other, args=(lambda: children.spawn(
            "x", [sys.executable, "-c", SLEEPER], tmp_path / "x.log"),))
        t.start()
        t.join()
        assert not children.procs
    t = threading.Thread(target=other, args=(lambda: Children().__enter__(),))
    t.start()
    t.join()
    assert len(errors) == 2, errors
    with pytest.raises(RuntimeError):  # and only inside its `with`
        Children().spawn("x", [sys.executable, "-c", SLEEPER], tmp_path / "x.log")


# -- the harnesses, flying ------------------------------------------------------------

# The harness's processes by what their command lines run.
ROLES = {"plant": "-m sitl_plant", "service": "companion companion", "router": "companion router",
         "certifier": "spawn_main", "tracker": "resource_tracker"}
HARNESSES = {  # the shortest command lines; each flies until the test's signal
    "demo": (["demo", "--duration", "30", "--headless", "--out", "{tmp}/demo"],
             {"plant", "service", "certifier"}),
    "bench cpu": (["bench", "cpu", "--quick"], {"plant", "service", "certifier", "router"}),
    "bench soak-realtime": (["bench", "soak-realtime", "--quick"], {"plant", "service"}),
}  # (a service certifies fields only with zenoh on: soak-realtime's has it off)
# Take-off comes about 8 s after the start on an idle machine; 60 s on a busy one (as
# the fault tests' flights).
TAKEOFF_S = 60.0
# After SIGTERM the harness stops its service, which lands (its grace: SERVICE_GRACE,
# the longest its landing and the autopilot's LAND may take), then the plant and the
# router, 10 s of grace each; 10 s more for the harness's own way out.
TERM_EXIT_S = SERVICE_GRACE + 2 * 10.0 + 10.0
# After a SIGKILL of the harness the kernel kills its children at once; the service's
# certifier goes as the service does (its own parent-death signal), the multiprocessing
# resource tracker once both have (it reads the end of their pipe and exits): a few
# lines of Python to schedule on a loaded 2-core machine.
KILLED_S = 10.0


def _roles(pids: list[int]) -> set[str]:
    out = set()
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        out |= {role for role, needle in ROLES.items() if needle in cmd}
    return out


def _took_off(tmp_path: Path) -> bool:
    for events in tmp_path.rglob("events.jsonl"):
        if '"new": "takeoff"' in events.read_text():
            return True
    return False


# One flight each (10-20 s): the demo both ways (`kill -TERM` of it, and SIGKILL), `bench
# cpu` by SIGTERM (as `timeout` ends it), the solo flight by SIGKILL. The unit tests above
# stop and kill every way with tiny children.
FLIGHTS = [("demo", signal.SIGTERM), ("demo", signal.SIGKILL), ("bench cpu", signal.SIGTERM),
           ("bench soak-realtime", signal.SIGKILL)]


@pytest.mark.timeout(180)
@pytest.mark.parametrize(("name", "sig"), FLIGHTS,
                         ids=[f"{n}-{signal.Signals(s).name}" for n, s in FLIGHTS])
def test_a_harness_signalled_mid_flight_leaves_nothing_running(tmp_path, name, sig):
    args, roles = HARNESSES[name]
    mark = uuid.uuid4().hex
    log = tmp_path / "harness.log"
    # TMPDIR: the benchmarks fly in a temporary folder, here where the test finds the
    # flight log.
    env = {**os.environ, "FLATFIELD_TEST_RUN": mark, "TMPDIR": str(tmp_path),
           "PYTHONUNBUFFERED": "1"}
    with log.open("w") as out:
        h = subprocess.Popen([sys.executable, "-m", "companion",
                              *[a.format(tmp=tmp_path) for a in args]],
                             stdout=out, stderr=subprocess.STDOUT, env=env,
                             start_new_session=True)
    try:
        assert wait_for(lambda: _took_off(tmp_path) or h.poll() is not None, TAKEOFF_S)
        assert h.poll() is None, log.read_text()[-2000:]
        seen = _roles(_marked(mark))
        assert roles <= seen, (roles, seen)
        h.send_signal(sig)
        if sig == signal.SIGKILL:
            h.wait()
            assert wait_for(lambda: not _marked(mark), KILLED_S), _roles(_marked(mark))
            return
        rc = h.wait(TERM_EXIT_S)
        assert wait_for(lambda: not _marked(mark), GONE_S), _roles(_marked(mark))
        assert rc == 128 + sig, log.read_text()[-2000:]
        assert f"stopped by {signal.Signals(sig).name}" in log.read_text()
        if name == "demo":  # the service was stopped first: it landed on the running plant
            events = next(tmp_path.rglob("events.jsonl")).read_text().splitlines()
            modes = [json.loads(e).get("new") for e in events if '"transition"' in e]
            assert modes[-1] == "disarmed", modes
    finally:
        if h.poll() is None:
            h.kill()
        _kill_all(mark)
