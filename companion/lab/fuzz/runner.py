"""The runner: :func:`run` drives a target with hypothesis for a number of inputs and a
seed and tallies every outcome in a :class:`Report` (rejections clustered by kind with
:func:`cluster`, crashes and hangs kept as :class:`Finding`), timing each input in CPU
time with garbage collection paused and interrupting it after :data:`LIMIT_S`; and the
registry of targets (:data:`TARGETS`) and their input strategies (:func:`strategy`)."""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import gc
import logging
import re
import signal
import threading
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import hypothesis
from hypothesis import HealthCheck, Phase, Verbosity, given, settings, strategies as st

from companion.lab.fuzz.config import _config_inputs, config
from companion.lab.fuzz.field import _expressions, _specs, field
from companion.lab.fuzz.mavlink import _mavlink_inputs, mavlink
from companion.lab.fuzz.mutate import Defect, _message, json_mutated
from companion.lab.fuzz.natnet import _natnet_inputs, natnet
from companion.lab.fuzz.zenoh import _zenoh_inputs, zenoh

HANG_S = 1.0  # s: a single input slower than this is a hang
LIMIT_S = 10.0  # s of CPU time after which an input is interrupted (and counted a hang)
FINDINGS_PER_KIND = 3  # failing inputs kept per crash kind (and for hangs); all are counted
CHUNK = 10_000  # inputs per hypothesis run (see run)


# ---- runner ----------------------------------------------------------------------------
TARGETS: dict[str, Callable[[Any], str]] = {
    "natnet": natnet, "mavlink": mavlink, "field": field, "config": config, "zenoh": zenoh}

_STRATEGIES = {"natnet": _natnet_inputs, "mavlink": _mavlink_inputs,
               "field": lambda: st.one_of(_expressions(), json_mutated(_specs()),
                                          json_mutated(_specs())),
               "config": _config_inputs, "zenoh": _zenoh_inputs}


@functools.cache
def strategy(target: str) -> st.SearchStrategy:
    """The hypothesis strategy generating inputs for ``target``."""
    return _STRATEGIES[target]()


@dataclass(frozen=True)
class Finding:
    """A crash or hang: the input (repr; bytes as hex) to keep as a regression case, and
    its place in the run (the same seed generates it again as input ``index``)."""

    kind: str  # "crash" or "hang"
    index: int
    input: str
    error: str  # exception and where it was raised, or the time taken
    seconds: float


@dataclass
class Report:
    """One bounded run of one target."""

    target: str
    seed: int
    inputs: int = 0
    accepted: int = 0
    rejected: int = 0
    crashes: int = 0
    hangs: int = 0
    rejections: Counter = dc_field(default_factory=Counter)  # clustered message -> count
    crash_kinds: Counter = dc_field(default_factory=Counter)  # exception and place -> count
    notes: Counter = dc_field(default_factory=Counter)  # accepted with a note -> count
    findings: list[Finding] = dc_field(default_factory=list)
    max_input_s: float = 0.0  # CPU time of the slowest input
    slowest: str = ""  # the slowest input (repr, cut at 500 characters)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not (self.crashes or self.hangs)

    @property
    def rate(self) -> float:
        return self.inputs / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["rejections"] = dict(self.rejections.most_common())
        d["notes"] = dict(self.notes)
        d["crash_kinds"] = dict(self.crash_kinds.most_common())
        d["rate"] = self.rate
        return d


def cluster(message: str) -> str:
    """Rejections grouped by kind: numbers as '#', the quoted bad value cut, 60 chars."""
    message = re.sub(r"\d+(\.\d+)?(e[-+]?\d+)?", "#", message)
    return re.split(r",? got ", message, maxsplit=1)[0][:60]


def _show(value: Any) -> str:
    return "hex:" + value.hex() if isinstance(value, bytes) else repr(value)


class _Interrupted(BaseException):
    """Raised into an input that ran past LIMIT_S (BaseException: no ``except Exception``
    in the code under test may swallow it)."""


@dataclass
class _Cpu:
    seconds: float = 0.0  # CPU time of one input


@contextlib.contextmanager
def _timed_input(limit: float, cpu: _Cpu):
    """Run one input with garbage collection paused (a collection of the fuzzer's own,
    growing heap is not the input's time), interrupted after ``limit`` s of CPU time
    (ITIMER_PROF: SIGALRM, which pytest-timeout uses, is left alone); its CPU time goes
    to ``cpu``."""
    collecting = gc.isenabled()
    gc.disable()
    main = threading.current_thread() is threading.main_thread()
    if main:
        def interrupt(signum, frame):
            raise _Interrupted()
        old = signal.signal(signal.SIGPROF, interrupt)
        signal.setitimer(signal.ITIMER_PROF, limit)
    t0 = time.thread_time()
    try:
        yield
    finally:
        cpu.seconds = time.thread_time() - t0
        if main:
            signal.setitimer(signal.ITIMER_PROF, 0)
            signal.signal(signal.SIGPROF, old)
        if collecting:
            gc.enable()


@contextlib.contextmanager
def _quiet():
    # Every rejected input would log a warning (first of its kind per receiver or link).
    loggers = [logging.getLogger(n) for n in ("companion", "fields", "sitl_plant")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings():  # ast.parse warns about odd literals in expressions
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _where(exc: BaseException) -> tuple[str, str]:
    """(kind, detail): the exception type and the innermost frame outside this package
    (the same bug), and its message."""
    frames = traceback.extract_tb(exc.__traceback__)
    f = ([f for f in frames if "/companion/lab/fuzz/" not in f.filename] or frames)[-1]
    kind = f"{type(exc).__name__} at {Path(f.filename).name}:{f.lineno} in {f.name}"
    return kind, f"{kind}: {str(exc)[:200]}"


def run(target: str, count: int, seed: int = 0, *, hang_s: float = HANG_S,
        limit_s: float = LIMIT_S, progress: Callable[[Report], None] | None = None,
        every: int = 10_000) -> Report:
    """Feed ``count`` generated inputs to ``target`` (hypothesis, seeded by ``seed``);
    every outcome is tallied, crashes and hangs recorded with their input. A hang that
    finished is also tallied by its outcome; an interrupted one and a crash are not."""
    fn, strat = TARGETS[target], strategy(target)
    rep = Report(target, seed)
    kept: Counter = Counter()

    def keep(kind: str, key: str, value, error: str, dt: float) -> None:
        kept[key] += 1
        if kept[key] <= FINDINGS_PER_KIND:
            rep.findings.append(Finding(kind, rep.inputs, _show(value), error, dt))

    def one(value) -> None:
        if rep.inputs >= count:
            return
        rep.inputs += 1
        cpu = _Cpu()
        try:
            with _timed_input(limit_s, cpu):
                outcome = fn(value)
            if outcome == "accepted" or outcome.startswith("accepted: "):
                rep.accepted += 1
                if outcome != "accepted":
                    rep.notes[outcome[10:]] += 1
            elif outcome.startswith("rejected: "):
                kind = cluster(_message(outcome[10:], target))
                rep.rejected += 1
                rep.rejections[kind] += 1
            else:
                raise Defect(f"outcome {outcome!r}")
        except _Interrupted:
            rep.hangs += 1
            keep("hang", "hang", value, f"interrupted after {cpu.seconds:.1f} s", cpu.seconds)
        except Exception as exc:
            kind, detail = _where(exc)
            rep.crashes += 1
            rep.crash_kinds[kind] += 1
            keep("crash", kind, value, detail, cpu.seconds)
        else:
            if cpu.seconds > hang_s:
                rep.hangs += 1
                keep("hang", "hang", value, f"took {cpu.seconds:.2f} s", cpu.seconds)
        if cpu.seconds > rep.max_input_s:
            rep.max_input_s, rep.slowest = cpu.seconds, _show(value)[:500]
        if progress is not None and rep.inputs % every == 0:
            rep.wall_s = time.perf_counter() - start
            progress(rep)

    start = time.perf_counter()
    attempt = 0
    # Runs of at most CHUNK inputs, each seeded from ``seed``: a run's data tree (memory
    # growing with its inputs) is dropped after it, and one that stops early (its space
    # exhausted) is followed by the next.
    while rep.inputs < count:
        before = rep.inputs
        test = settings(max_examples=min(count - rep.inputs, CHUNK), database=None, deadline=None,
                        derandomize=False, phases=[Phase.generate], verbosity=Verbosity.quiet,
                        suppress_health_check=list(HealthCheck))(given(strat)(one))
        with _quiet():
            hypothesis.seed(seed + 1_000_003 * attempt)(test)()
        attempt += 1
        if rep.inputs == before:
            break
    rep.wall_s = time.perf_counter() - start
    return rep
