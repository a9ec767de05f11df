"""The control loop's pacer (companion.adapters.pacing.TickPacer) against a real mocap
stream: the emulated plant's NatNet server in a thread, the companion's NatNetReceiver on
a real socket, and the process's loop held the way a starved companion computer holds
it."""
from __future__ import annotations

import asyncio
import time

import pytest

from companion.adapters.natnet import NatNetReceiver
from companion.config import MocapConfig
from companion.adapters.pacing import LoopStats, TickPacer
from companion.service import event_loop
from conftest import plant_in_thread
from sitl_plant.natnet import NatNetConfig
from sitl_plant.runner import PlantConfig

pytestmark = pytest.mark.timeout(60)

RATE_HZ = 200.0
STALL = 0.7  # s the loop is held: a process starved of its cores (SERVICE_STALL, test_faults)


def _fly_pacer(hold: str) -> tuple[int, int, list[float]]:
    """Ticks paced by a TickPacer at RATE_HZ, started by the poses of a real stream too;
    at the 100th pose the loop is held STALL s: in the work of the tick it started
    (``hold="tick"``), in a callback between the pose's arrival and its tick
    (``hold="pose"``), or just after the pacer's next look at the clock, which finds
    that tick due (``hold="clock"``). Returns (frames the plant had surely sent when the
    hold ended, the newest frame the receiver had handed on when the first tick after
    it started, the tick starts)."""
    nn = NatNetConfig(command_port=0, position_noise=0.0, attitude_noise=0.0, jitter=0.0)
    cfg = PlantConfig(vehicles=1, mavlink="udp://127.0.0.1:9?local=0", natnet=nn)
    with plant_in_thread(cfg) as plant:
        host, port = plant.natnet.command_address

        async def main():
            loop = asyncio.get_running_loop()
            newest = [0]
            sent = [None]
            held = [False]
            armed = [False]

            def stall():
                time.sleep(STALL)
                # Less the one the plant's thread may be sending right now (counted first).
                sent[0] = plant.natnet.frames_sent - 1

            def clock():
                t = time.monotonic()
                if armed[0]:
                    armed[0] = False
                    stall()  # held right after this read: the pacer acts on the old time
                return t

            pacer = TickPacer(RATE_HZ, LoopStats(), clock=clock)

            def on_pose(p):
                newest[0] = p.seq
                if p.seq >= 100 and not held[0] and hold in ("pose", "clock"):
                    held[0] = True
                    if hold == "pose":
                        loop.call_soon(stall)  # runs before the tick this pose wakes
                    else:
                        armed[0] = True
                pacer.pose_arrived(p.t_arrival)

            r = NatNetReceiver(MocapConfig(server=host, command_port=port), on_pose)
            await r.start()
            assert await r.wait_connected(5.0)
            starts, after = [], None
            try:
                while len(starts) < 1000:
                    starts.append(await pacer.next())
                    if sent[0] is not None and after is None:
                        after = newest[0]  # the first tick after the hold
                        break
                    if hold == "tick" and newest[0] >= 100 and not held[0]:
                        held[0] = True
                        stall()  # this tick's work held the loop
            finally:
                await r.close()
            return sent[0], after, starts

        with asyncio.Runner(loop_factory=event_loop) as runner:
            return runner.run(main())


@pytest.mark.parametrize("hold", ["tick", "pose", "clock"])
def test_the_first_tick_after_the_loop_was_held_has_read_the_frames_queued_meanwhile(hold):
    """Held 0.7 s, the loop starts its next tick only after its socket's queue (84 frames
    of the plant's 120 Hz) is read: that tick's newest pose is the last frame the plant
    sent before the hold ended, not one from before it, which would have the estimator
    judge the mocap lost (no pose for 0.7 s) and land the vehicle. Loopback UDP queues a
    datagram in the receiver's socket within sendto, so 'sent' is 'in the socket'."""
    sent, newest, starts = _fly_pacer(hold)
    assert sent is not None, "the loop was never held"
    gap = max(b - a for a, b in zip(starts, starts[1:]))
    print(f"held in the {hold}: tick gap {gap:.3f} s; {sent} frames sent by the end of it, "
          f"frame {newest} the newest at the first tick after")
    assert gap >= STALL
    assert newest >= sent


# What `realtime` does, in a child process of its own, so that neither its scheduling nor
# the privileges it drops reach the test process. A thread without CAP_SYS_NICE may
# lower its policy and set SCHED_RESET_ON_FORK, never clear that flag: as under systemd,
# where LimitRTPRIO= lets the service raise its thread and no capability is left to it.
# "before": the child gives up root (CAP_SYS_NICE) and its RLIMIT_RTPRIO before asking;
# "inside": it asks as root, and gives them up while under SCHED_FIFO.
_SCHED_CHILD = """
import json, os, resource, sys, threading
from companion.adapters.pacing import realtime
drop, priority = sys.argv[1], int(sys.argv[2])
def unprivileged():
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.getuid() == 0:
        os.setuid(65534)
flag = os.SCHED_RESET_ON_FORK
policy = lambda: os.sched_getscheduler(0) & ~flag
if drop == "before":
    unprivileged()
out = {"before": policy()}
with realtime(priority) as (granted, how):
    out.update(granted=granted, how=how, inside=policy(), prio=os.sched_getparam(0).sched_priority)
    seen = []
    t = threading.Thread(target=lambda: seen.append(policy()))
    t.start(); t.join()
    out["thread"] = seen[0]
    pid = os.fork()
    if pid == 0:
        os._exit(policy())
    out["child"] = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
    if drop == "inside":
        unprivileged()
out["after"] = policy()
print(json.dumps(out))
"""


def _sched_child(drop: str, priority: int) -> dict:
    import json
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-c", _SCHED_CHILD, drop, str(priority)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_realtime_raises_only_the_calling_thread_and_restores_it_unprivileged():
    import os
    out = _sched_child("inside", priority=40)
    assert out["granted"] and out["how"] == "SCHED_FIFO priority 40", out
    assert (out["before"], out["inside"], out["prio"]) == (os.SCHED_OTHER, os.SCHED_FIFO, 40)
    # What the thread starts runs under the normal scheduler: a thread, and a process.
    assert out["thread"] == os.SCHED_OTHER and out["child"] == os.SCHED_OTHER, out
    assert out["after"] == os.SCHED_OTHER


def test_realtime_refused_leaves_the_thread_as_it_was_and_says_why():
    import os
    out = _sched_child("before", priority=40)
    assert not out["granted"], out
    assert out["how"].startswith("normal scheduler: SCHED_FIFO 40 refused"), out
    assert "LimitRTPRIO=40" in out["how"]
    assert out["before"] == out["inside"] == out["after"] == os.SCHED_OTHER
    assert out["thread"] == out["child"] == os.SCHED_OTHER


def test_realtime_priority_zero_asks_for_nothing():
    import os
    from companion.adapters.pacing import realtime
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    with realtime(0) as (granted, how):
        assert not granted and how.startswith("normal scheduler")
        assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
