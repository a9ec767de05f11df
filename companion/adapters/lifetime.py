"""Processes that end with the process that started them: Linux's parent-death signal.

A child outlives its parent unless told otherwise: a parent killed by SIGKILL, the OOM
killer or a crash leaves it running, handed to init. ``prctl(PR_SET_PDEATHSIG)``, set in
the child, has the kernel send it a signal when its parent ends. The kernel ties it to
the *thread* that forked, not the process: a child forked from a thread that ends early
(asyncio.to_thread, a thread pool) gets the signal then, so fork from a thread that lives
as long as the child is wanted (the main thread, an event loop's).
"""
from __future__ import annotations

import ctypes
import os
import signal

__all__ = ["end_with_parent", "pool_worker"]

PR_SET_PDEATHSIG = 1  # linux/prctl.h
# Loaded here, in the parent: between fork and exec (a preexec_fn) only calls are safe.
_prctl = ctypes.CDLL(None, use_errno=True).prctl


def end_with_parent(parent: int, signum: int = signal.SIGKILL) -> None:
    """In a child of ``parent`` (its pid, read before the fork): be sent ``signum`` when
    the parent ends. A parent that ended before this call (between the fork and here)
    never signals: the child ends now. SIGKILL by default: nothing waits for a child whose
    parent is gone, and a busy child cannot delay it."""
    if _prctl(PR_SET_PDEATHSIG, signum, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG)")
    if os.getppid() != parent:
        os.kill(os.getpid(), signum)


def pool_worker(parent: int, nice: int = 0) -> None:
    """A process pool's initializer (``initargs=(os.getpid(), nice)``): the worker runs
    ``nice`` below its parent and ends with it. Its parent decides when the pool ends: a
    terminal's Ctrl-C or hang-up, sent to the whole foreground process group, is left to
    the parent, and SIGTERM (the pool's terminate) ends the worker at once, whatever
    handlers a forked worker inherited."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if nice:
        os.nice(nice)
    end_with_parent(parent)
