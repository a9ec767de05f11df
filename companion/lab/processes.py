"""The processes a harness starts, and their end however the harness ends.

A harness (`flatfield demo`, the benchmarks, the loopback flights, a SITL run) starts a
plant, services, a router or an autopilot binary, each in a session of its own (a
vehicle's processes are not its terminal's: a Ctrl-C must not land them out of order).
Stopped by a signal, a harness that exits at once leaves them running -- a plant under
SCHED_FIFO 50 and a service under SCHED_FIFO 40 flew on for 34 minutes after a `timeout`.

:class:`Children` starts them and ends them:

* on a normal end, and on SIGTERM, SIGINT or SIGHUP, in the same way: while a Children is
  active such a signal raises :class:`Stopped` in the main thread, so the harness's own
  clean-up runs (a service sent SIGTERM lands, then the plant under it stops); on the way
  out whatever still runs is stopped, the last started first. A second signal cuts every
  grace short: what is left is killed at once. The command line exits with
  :attr:`Stopped.exit_code`, 128 + the signal, as a shell reports a process it killed.
* on the harness's death by anything else (SIGKILL, a crash): each child has the
  kernel's parent-death signal (SIGKILL, companion.adapters.lifetime).

Stopping a child ends its process group too (each child leads one): what it started and
left behind goes with it. After a SIGKILL of the harness only the children get the
kernel's signal; a child's own processes must end with it by themselves, as the
service's field certifier does.

Children are forked from the main thread only: the parent-death signal follows the
thread that forks, and the main thread lives as long as the harness.
"""
from __future__ import annotations

import contextlib
import functools
import multiprocessing
import multiprocessing.pool
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from companion.adapters.lifetime import end_with_parent, pool_worker

__all__ = ["Children", "Stopped", "SIGNALS", "worker_pool"]

SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
POLL_S = 0.05  # s between looks at a child being stopped
# What every child gets over this process's environment: Python's output reaches its log
# as written (a harness reads a child's log while it runs), and no plot opens a window.
CHILD_ENV = {"PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg"}


class Stopped(KeyboardInterrupt):
    """A signal of SIGNALS, raised in the main thread while a :class:`Children` is active.
    A KeyboardInterrupt, so that what lets Ctrl-C through lets it through: ``except
    Exception``, an asyncio task (which keeps any other BaseException to itself), pytest
    (which ends the session, after the teardowns)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class _Signals:
    """The handlers of SIGNALS while any Children is active: process-wide, as handlers
    are, so that Children nest and overlap in any order."""

    def __init__(self) -> None:
        self.users = 0
        self.previous: dict[int, object] = {}
        self.received: int | None = None  # the first signal
        self.raised = False
        self.hurry = False  # a second signal: no more grace
        self.deferring = 0  # spawns between their fork and their record

    def enter(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("Children: only in the main thread (signal handlers, and the "
                               "parent-death signal follows the thread that forks)")
        if self.users == 0:
            for s in SIGNALS:
                old = signal.getsignal(s)
                if old is not signal.SIG_IGN:  # nohup: a hang-up this harness was told to ignore
                    self.previous[s] = old
                    signal.signal(s, self._on_signal)
        self.users += 1

    def leave(self) -> None:
        self.users -= 1
        if self.users == 0:
            for s, old in self.previous.items():
                signal.signal(s, old)
            self.previous.clear()
            self.received, self.raised, self.hurry = None, False, False

    def _on_signal(self, signum: int, frame) -> None:
        if self.received is not None:
            self.hurry = True
            return
        self.received = signum
        self.raise_pending()

    def raise_pending(self) -> None:
        if self.received is not None and not self.raised and not self.deferring:
            self.raised = True
            raise Stopped(self.received)

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """No Stopped in here (a child forked and not yet recorded would be lost to the
        clean-up); one that came meanwhile is raised on the way out."""
        self.deferring += 1
        try:
            yield
        finally:
            self.deferring -= 1
        self.raise_pending()


_signals = _Signals()


@dataclass
class _Child:
    popen: subprocess.Popen
    grace: float  # s from SIGTERM to SIGKILL
    deadline: float | None = None  # monotonic s: set by the first stop


class Children:
    """The processes a harness started, by name. Used as a context manager: active (the
    signals above raise Stopped) from enter to exit; on exit stops what still runs, the
    last started first, and restores the signal handlers it found."""

    def __init__(self) -> None:
        self._children: dict[str, _Child] = {}  # in start order
        self._active = False

    def __enter__(self) -> Children:
        _signals.enter()
        self._active = True
        return self

    def __exit__(self, *exc) -> None:
        try:
            stopped = None
            for name in reversed(list(self._children)):
                try:
                    self.stop(name)
                except Stopped as s:  # came meanwhile: this stop goes on, within its grace
                    stopped = s
                    self.stop(name)
            if stopped is not None:
                raise stopped
        finally:
            self._active = False
            _signals.leave()

    @property
    def procs(self) -> Mapping[str, subprocess.Popen]:
        """The children by name, the latest of each name (read-only)."""
        return MappingProxyType({n: c.popen for n, c in self._children.items()})

    def spawn(self, name: str, argv: Sequence[str], logfile: Path | None, *,
              env: Mapping[str, str | None] | None = None, cwd: Path | None = None,
              grace: float = 10.0) -> subprocess.Popen:
        """Start ``argv`` as the child ``name`` (a name whose child has ended may be used
        again) in a session of its own, stdout and stderr to ``logfile`` (None: this
        process's), in ``cwd``, with ``env`` over this process's environment and
        CHILD_ENV (a value None removes the variable). ``grace`` (s) is how long it gets
        to end after SIGTERM."""
        if not self._active:
            raise RuntimeError("Children.spawn outside its `with`: nothing would stop the child")
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("Children.spawn: only from the main thread (the parent-death "
                               "signal follows the thread that forks)")
        old = self._children.get(name)
        if old is not None:
            if old.popen.poll() is None:
                raise ValueError(f"a child named {name!r} is running")
            self.stop(name)  # reaped, and its group's leftovers ended
        environ = {**os.environ, **CHILD_ENV, **(env or {})}
        out = open(logfile, "w") if logfile is not None else None
        try:
            with _signals.deferred():
                p = subprocess.Popen(
                    list(argv), stdin=subprocess.DEVNULL, stdout=out,
                    stderr=subprocess.STDOUT if out is not None else None,
                    env={k: v for k, v in environ.items() if v is not None}, cwd=cwd,
                    start_new_session=True,
                    preexec_fn=functools.partial(end_with_parent, os.getpid()))
                self._children.pop(name, None)  # re-inserted last: the stop order
                self._children[name] = _Child(p, grace)
        finally:
            if out is not None:
                out.close()  # the child has its own
        return p

    def stop(self, *which: str | subprocess.Popen) -> None:
        """Stop the children ``which`` (names or Popens): SIGTERM to each at once (a
        fleet's services land together), then each gets its grace (counted from the first
        stop) to end, it and what it started; then SIGKILL to its process group. Each is
        reaped; its exit code is its Popen's ``returncode``."""
        children = [self._child(w) for w in which]
        for c in children:
            if c.deadline is None:
                c.deadline = time.monotonic() + c.grace
                if c.popen.poll() is None:
                    c.popen.send_signal(signal.SIGTERM)
        for c in children:
            while (time.monotonic() < c.deadline and not _signals.hurry
                   and (c.popen.poll() is None or _group_alive(c.popen.pid))):
                time.sleep(POLL_S)
            # The group outlives its leader while any member lives: its id names no one else.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.popen.pid, signal.SIGKILL)
            c.popen.wait()

    def _child(self, which: str | subprocess.Popen) -> _Child:
        if isinstance(which, str):
            return self._children[which]
        for c in self._children.values():
            if c.popen is which:
                return c
        raise KeyError(f"not a child of this Children: pid {which.pid}")


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def worker_pool(jobs: int) -> Iterator[multiprocessing.pool.Pool]:
    """A pool of ``jobs`` worker processes that end with this one (SIGKILL included) and
    on the way out of its ``with``, terminated (a Stopped with work queued does not wait
    for it); meanwhile SIGNALS raise Stopped, as in a Children. In the main thread: the
    workers are forked there, and one that replaces a dead worker by the pool's own
    thread, which lives as long as the pool."""
    _signals.enter()
    try:
        with multiprocessing.Pool(jobs, initializer=pool_worker, initargs=(os.getpid(),)) as pool:
            yield pool
    finally:
        _signals.leave()
