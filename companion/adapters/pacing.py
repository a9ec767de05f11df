"""When the control loop's ticks start, and the figures of how well they kept time.

:class:`TickPacer` is the control loop's clock: it waits (on the event loop, serving its
I/O meanwhile) for the next tick, started by the arrival of a mocap pose or by a timer
on absolute deadlines, and counts each tick's lateness into :class:`LoopStats`.
:func:`realtime` puts the thread that runs it under the kernel's real-time scheduler,
so that a timer's wake-up is not queued behind the host's other processes. Times are
the companion's monotonic clock, in seconds.
"""
from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import itertools
import math
import os
import resource
from collections import deque
from collections.abc import Callable, Iterator

import numpy as np

__all__ = ["LoopStats", "TickPacer", "realtime"]


@dataclasses.dataclass
class LoopStats:
    """Control-loop timing, for `flatfield bench loop` and the summary (seconds)."""

    ticks: int = 0
    pose_ticks: int = 0  # ticks a mocap pose's arrival started
    overruns: int = 0  # timer ticks started more than one period late
    setpoints: int = 0
    poses_used: int = 0  # entries ever added to pose_to_setpoint
    # How late each tick started: after its timer's deadline, or after the arrival of the
    # pose that woke it.
    lateness: deque = dataclasses.field(default_factory=lambda: deque(maxlen=20000))
    compute: deque = dataclasses.field(default_factory=lambda: deque(maxlen=20000))
    pose_to_setpoint: deque = dataclasses.field(default_factory=lambda: deque(maxlen=20000))
    _last: tuple | None = None  # (t, cpu s, ticks, overruns, poses_used) at the last report

    def report(self, t: float) -> dict | None:
        """The loop since the last report (None the first time): the process's CPU (all
        its threads, from its own rusage) in % of one core, the achieved rate, late
        ticks, the tick-start jitter (how late ticks started, against what was due) and
        the latency from a mocap pose's arrival to the first setpoint bytes that used it
        (ms, p50/p99), and the wall time of each tick's work, from its start to its end
        (ms, p50/p99)."""
        ru = resource.getrusage(resource.RUSAGE_SELF)
        now = (t, ru.ru_utime + ru.ru_stime, self.ticks, self.overruns, self.poses_used)
        last, self._last = self._last, now
        if last is None or t <= last[0]:
            return None
        wall, n, m = t - last[0], now[2] - last[2], now[4] - last[4]
        jitter = [x * 1e3 for x in _newest(self.lateness, n)]
        latency = [x * 1e3 for x in _newest(self.pose_to_setpoint, m)]
        compute = [x * 1e3 for x in _newest(self.compute, n)]
        return {"cpu_pct": round(100.0 * (now[1] - last[1]) / wall, 2),
                "rate_hz": round(n / wall, 2), "overruns": now[3] - last[3],
                "jitter_p50_ms": _percentile(jitter, 50), "jitter_p99_ms": _percentile(jitter, 99),
                "latency_p50_ms": _percentile(latency, 50),
                "latency_p99_ms": _percentile(latency, 99),
                "compute_p50_ms": _percentile(compute, 50),
                "compute_p99_ms": _percentile(compute, 99), "window_s": round(wall, 3)}


def _newest(values: deque, n: int) -> list:
    return list(itertools.islice(reversed(values), min(n, len(values))))


def _percentile(values: list, q: float) -> float:
    return round(float(np.percentile(values, q)), 4) if values else math.nan


class TickPacer:
    """The start of each control tick: a mocap pose's arrival starts one (its setpoint
    leaves within the fusion and the tick's compute of the arrival, instead of up to a
    control period later), and a timer on absolute deadlines starts one whenever a
    control period has passed since the last, so the setpoint stream never pauses
    longer than that: at rate_hz with mocap below it, about rate_hz + the mocap rate
    ticks a second. The wait is the selector's (to the microsecond,
    companion.service.event_loop), not a spin, unless ``spin`` s asks for one.

    A tick starts only after the event loop has served what its sockets hold by then.
    A timer tick waits one pass of the loop for the callbacks of what the last select
    saw. A tick that starts more than a period late (the process was not scheduled, or
    a tick's work held the loop) waits two: the first pass's select is the first since
    the process ran again, and its callbacks run only after this task's turn in that
    pass. So do the passes again when the process was held during one, or between the
    look at the clock that found the tick due and its start. A tick straight after
    such a stall would judge the mocap by poses from before it, with the frames queued
    meanwhile still in the socket (measured: a 0.7 s stop of the process landed the
    vehicle on "estimate lost", once where it fell in a tick's work and once where it
    fell between a timer tick's pass and the select after it)."""

    def __init__(self, rate_hz: float, stats: LoopStats, *, spin: float = 0.0,
                 clock: Callable[[], float]) -> None:
        self.period = 1.0 / rate_hz
        # A pose flood (a misconfigured or hostile source) starts ticks no closer than
        # this after the last pose-started one: four times the control rate, far above
        # any mocap's. A pose just after a timer tick starts its own at once.
        self.min_gap = self.period / 4.0
        self.spin = spin
        self.stats = stats
        self.clock = clock
        self._next_tick: float | None = None
        self._last_pose_start = -math.inf
        self._pose_due: float | None = None  # arrival of the first pose since the last tick
        self._waiter: asyncio.Future | None = None

    def pose_arrived(self, t_arrival: float) -> None:
        """A mocap pose arrived at t_arrival: its tick is due (called on the loop)."""
        if self._pose_due is None:
            self._pose_due = t_arrival
        if self._waiter is not None:
            _wake(self._waiter)

    async def next(self) -> float:
        """Wait for the next tick; returns its start time."""
        loop = asyncio.get_running_loop()
        clock, period, spin = self.clock, self.period, self.spin
        if self._next_tick is None:
            self._next_tick = clock()
        passes, last = 0, -math.inf
        while True:
            now = clock()
            if now - last > period:
                passes = 0  # held since the last look: the passes start again
            last = now
            pose_due = self._pose_due
            due = (self._next_tick if pose_due is None
                   else max(pose_due, self._last_pose_start + self.min_gap))
            if now < due - spin:
                waiter = self._waiter = loop.create_future()
                timer = loop.call_later(due - spin - now, _wake, waiter)
                try:
                    await waiter
                finally:
                    timer.cancel()
                    self._waiter = None
                continue
            if now < due:  # spin: poll (I/O still served) for the rest
                await asyncio.sleep(0)
                continue
            if passes < (2 if now - due > period else 0 if pose_due is not None else 1):
                passes += 1
                await asyncio.sleep(0)
                continue
            start = clock()
            if start - now <= period:
                break
            # Held between the look and the start: look again.
        self._pose_due = None
        stats = self.stats
        stats.lateness.append(start - due)
        if pose_due is not None:
            self._last_pose_start = start
            stats.pose_ticks += 1
            self._next_tick = start + period
        elif start - self._next_tick > period:
            stats.overruns += 1
            self._next_tick = start + period  # late: do not burst to catch up
        else:
            self._next_tick += period
        return start


def _wake(waiter: asyncio.Future) -> None:
    if not waiter.done():
        waiter.set_result(None)


@contextlib.contextmanager
def realtime(priority: int) -> Iterator[tuple[bool, str]]:
    """The calling thread under SCHED_FIFO at ``priority`` (1-99) for the block, then
    under the policy it had; yields (whether it got it, what it got in words).

    Under the normal scheduler a timer's wake-up waits for whatever else runs on the
    core: measured on a 2-core host flying the plant, a thread woken by select() every
    5 ms started p99 0.44-0.74 ms late (max 3.4 ms), and 0.07 ms (max 0.21 ms) under
    SCHED_FIFO; a nice of -10 did not help (0.60 ms). Only this thread is raised:
    SCHED_RESET_ON_FORK gives the threads and processes it starts (the executor's, the
    field certification's) the normal scheduler, so that their work cannot hold a core
    from the rest of the host. The kernel's real-time throttling (95 % of each second by
    default) still bounds a thread that never blocks.

    Needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least ``priority`` (systemd:
    ``LimitRTPRIO=``); without, the thread keeps its policy and the text says why.
    0 asks for nothing."""
    if priority <= 0:
        yield False, "normal scheduler (control.realtime_priority 0)"
        return
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # EPERM, or a host without the call
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        yield False, (f"normal scheduler: SCHED_FIFO {priority} refused ({why}; needs "
                      f"CAP_SYS_NICE or LimitRTPRIO={priority})")
        return
    try:
        yield True, f"SCHED_FIFO priority {priority}"
    finally:
        # With the flag kept: a thread without CAP_SYS_NICE (systemd's LimitRTPRIO=) may
        # lower its policy but not clear SCHED_RESET_ON_FORK.
        os.sched_setscheduler(0, old[0] | os.SCHED_RESET_ON_FORK, old[1])
