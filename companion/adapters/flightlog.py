"""The flight log: one folder per flight with the control ticks, the events and a tlog.

    <root>/<vehicle>-<UTC yyyymmddTHHMMSS>-<n>/
        meta.json      vehicle, flight number, start time, columns, caller's metadata
        ticks.csv      one row per control tick (estimate, reference, setpoint, extras)
        events.jsonl   one JSON object per event: {"t", "kind", "text", ...fields}
        flight.tlog    MAVLink as pymavlink writes tlogs: 8-byte big-endian UNIX usec + raw

Writers only append to in-memory buffers (no system call on the control path); a writer
thread moves them to the files every FLUSH_INTERVAL and on close, so a disk stall never
blocks the event loop and a SIGKILL loses at most the last interval. Files are plain
appends, so a killed flight leaves readable files whose last line may be cut short;
:func:`read_flight` drops such a line.

Times in ticks/events are the companion's monotonic clock (s); tlog stamps are UNIX usec.
"""
from __future__ import annotations

import csv
import dataclasses
import enum
import json
import logging
import math
import re
import shutil
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.flight.values import TickLog, Transition

__all__ = ["FlightLog", "FlightRecord", "FlightEvent", "read_flight", "list_flights",
           "TICK_COLUMNS", "FLUSH_INTERVAL"]

log = logging.getLogger("companion.flightlog")

FLUSH_INTERVAL = 0.5  # s between writes to disk (half the one-second loss budget)

_V3, _Q = ("x", "y", "z"), ("w", "x", "y", "z")
# The fixed columns of ticks.csv, in order; TickLog.extra keys follow.
TICK_COLUMNS: tuple[str, ...] = (
    "t", "mode", "field_version",
    *(f"est_p{a}" for a in _V3), *(f"est_v{a}" for a in _V3), *(f"est_q{a}" for a in _Q),
    *(f"est_w{a}" for a in _V3), "est_health", "est_sigma", "est_age",
    *(f"ref_p{a}" for a in _V3), *(f"ref_v{a}" for a in _V3), *(f"ref_a{a}" for a in _V3),
    "ref_yaw", *(f"ref_q{a}" for a in _Q), *(f"ref_w{a}" for a in _V3), "ref_thrust",
    *(f"sp_q{a}" for a in _Q), *(f"sp_w{a}" for a in _V3), "sp_thrust", "sp_thrust_n",
    "sp_form", "sp_saturated",
)
# Blank cells when a tick has no reference / setpoint.
_N_REF = sum(c.startswith("ref_") for c in TICK_COLUMNS)
_N_SP = sum(c.startswith("sp_") for c in TICK_COLUMNS)
_FOLDER = re.compile(r"^(?P<vid>.+)-(?P<stamp>\d{8}T\d{6})-(?P<n>\d+)$")


def _f(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same double


def _fs(values) -> list[str]:
    # repr(float(x)) for each, with no Python-level call per value (the control loop
    # formats ~50 numbers a tick).
    return list(map(repr, map(float, values)))


def _row(tick: TickLog, extra: Sequence[str]) -> str:
    e = tick.estimate
    cells = [_f(tick.t), tick.mode.value, str(int(tick.field_version)),
             *_fs(e.position + e.velocity + e.q + e.body_rates),
             e.health.value, _f(e.position_sigma), _f(e.age)]
    r = tick.reference
    if r is None:
        cells += [""] * _N_REF
    else:
        cells += _fs((*r.position, *r.velocity, *r.acceleration, r.yaw, *r.q, *r.body_rates,
                      r.thrust))
    s = tick.setpoint
    if s is None:
        cells += [""] * _N_SP
    else:
        cells += _fs((*s.q, *s.body_rates, s.thrust, s.thrust_n))
        cells += [s.form.value, "1" if s.saturated else "0"]
    for key in extra:
        v = tick.extra.get(key)
        cells.append("" if v is None else _f(v))
    return ",".join(cells) + "\n"


def _jsonable(v):
    if isinstance(v, enum.Enum):
        return v.value
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return dataclasses.asdict(v)
    if isinstance(v, (tuple, set, np.ndarray)):
        return list(v)
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


class FlightLog:
    """Writes one flight's folder under ``root`` (see the module docstring).

    keep: flights of this vehicle kept, this one included (older folders are deleted).
    clock: UNIX time source for the folder name and meta.json. extra: the TickLog.extra
    keys given columns (default: those of the first tick); a key outside them is reported
    once as an event. meta: JSON-able facts about the flight (config, autopilot, ...)."""

    def __init__(self, root: Path | str, vehicle_id: str, keep: int, *,
                 clock: Callable[[], float] = time.time, extra: Sequence[str] | None = None,
                 meta: dict | None = None) -> None:
        if keep < 1:
            raise ValueError(f"keep {keep}: at least the current flight is kept")
        if not vehicle_id or "/" in vehicle_id or vehicle_id in (".", ".."):
            raise ValueError(f"vehicle id {vehicle_id!r}: not usable as a folder name")
        self.root = Path(root)
        self.vehicle_id = vehicle_id
        self.root.mkdir(parents=True, exist_ok=True)
        previous = list_flights(self.root, vehicle_id)
        self.number = (previous[-1][0] + 1) if previous else 1
        # The last run of this vehicle's service did not stop in order (killed, crashed,
        # power lost): its log has no closing "stop" event.
        self.previous_unclean = bool(previous) and not ended_in_order(previous[-1][1])
        started = clock()
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(started))
        self.path = self.root / f"{vehicle_id}-{stamp}-{self.number}"
        self.path.mkdir()
        for _, old in previous[:max(0, len(previous) + 1 - keep)]:
            shutil.rmtree(old, ignore_errors=True)
            log.info("flight log %s deleted (keeping %d flights)", old.name, keep)
        self._extra: tuple[str, ...] | None = tuple(extra) if extra is not None else None
        self._meta = {"vehicle_id": vehicle_id, "flight": self.number, "started_unix": started,
                      "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
                      **(meta or {})}
        self._unknown_extra: set[str] = set()
        self._write_meta()
        self._lock = threading.Lock()
        self._ticks: list[str] = []
        self._events: list[str] = []
        self._tlog: list[bytes] = []
        self._files = {"ticks": open(self.path / "ticks.csv", "w", encoding="utf-8", newline=""),
                       "events": open(self.path / "events.jsonl", "w", encoding="utf-8"),
                       "tlog": open(self.path / "flight.tlog", "wb")}
        self.rows = 0
        self.write_errors = 0
        self._closed = False
        self._wake = threading.Event()
        if self._extra is not None:
            self._write_header()
        self._thread = threading.Thread(target=self._writer, name="flightlog", daemon=True)
        self._thread.start()
        log.info("flight log %s", self.path)

    # ---- the control path: buffer only -----------------------------------------------------
    def tick(self, tick: TickLog) -> None:
        if self._closed:
            return
        if self._extra is None:
            self._extra = tuple(tick.extra)
            self._write_header()
        if tick.extra.keys() != self._known_extra:
            unknown = tick.extra.keys() - self._known_extra - self._unknown_extra
            if unknown:
                self._unknown_extra |= unknown
                self.event(tick.t, "log", "extra values without a ticks.csv column",
                           keys=sorted(unknown))
        row = _row(tick, self._extra)
        with self._lock:
            self._ticks.append(row)
        self.rows += 1

    def event(self, t: float, kind: str, text: str, **fields) -> None:
        """One line of events.jsonl: t (s, companion clock), kind (transition, field,
        message, failsafe, ...), text for humans, fields for machines."""
        if self._closed:
            return
        line = json.dumps({"t": t, "kind": kind, "text": text, **fields}, default=_jsonable)
        with self._lock:
            self._events.append(line + "\n")

    def transition(self, tr: Transition) -> None:
        self.event(tr.t, "transition", f"{tr.old.value} -> {tr.new.value}: {tr.reason}",
                   old=tr.old, new=tr.new, reason=tr.reason, failsafe=tr.failsafe)

    def tlog(self, t_unix_usec: int, raw: bytes) -> None:
        """One MAVLink message as sent or received (raw wire bytes), stamped UNIX usec."""
        if self._closed:
            return
        with self._lock:
            self._tlog.append(struct.pack(">Q", int(t_unix_usec)) + bytes(raw))

    # ---- writing ------------------------------------------------------------------------
    def _write_meta(self) -> None:
        # Small and written twice per flight (start, first tick): not worth the thread.
        (self.path / "meta.json").write_text(json.dumps(self._meta, default=_jsonable,
                                                        indent=1) + "\n")

    def _write_header(self) -> None:
        self._meta["columns"] = [*TICK_COLUMNS, *self._extra]
        self._known_extra = frozenset(self._extra)
        self._write_meta()
        with self._lock:
            self._ticks.insert(0, ",".join(self._meta["columns"]) + "\n")

    def _writer(self) -> None:
        while not self._closed:
            self._wake.wait(FLUSH_INTERVAL)
            self.flush()

    def flush(self) -> None:
        """Write what is buffered (called by the writer thread; safe from any thread)."""
        with self._lock:
            ticks, events, tlog = self._ticks, self._events, self._tlog
            self._ticks, self._events, self._tlog = [], [], []
        for name, chunk in (("ticks", "".join(ticks)), ("events", "".join(events)),
                            ("tlog", b"".join(tlog))):
            if not chunk:
                continue
            f = self._files[name]
            try:
                f.write(chunk)
                f.flush()  # to the kernel: survives the process, not a power cut
            except (OSError, ValueError) as exc:
                self.write_errors += 1
                if self.write_errors == 1:
                    log.error("flight log %s: cannot write %s: %s", self.path, name, exc)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        self._thread.join()
        self.flush()
        for f in self._files.values():
            f.close()

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def list_flights(root: Path | str, vehicle_id: str) -> list[tuple[int, Path]]:
    """(flight number, folder) of a vehicle's flights under root, oldest first."""
    root = Path(root)
    out = []
    if root.is_dir():
        for p in root.iterdir():
            m = _FOLDER.match(p.name)
            if m and m["vid"] == vehicle_id and p.is_dir():
                out.append((int(m["n"]), p))
    return sorted(out)


STOPPED = "service stopped"  # the text of the last event of a run that stopped in order


def ended_in_order(folder: Path | str) -> bool:
    """Whether the flight in ``folder`` ends with the service's closing stop event
    (read from the last 64 kB of its events)."""
    path = Path(folder) / "events.jsonl"
    try:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 65536))
            tail = f.read().decode("utf-8", errors="replace")
    except OSError:
        return False
    for line in reversed(tail.splitlines()):
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if e.get("kind") == "stop" and e.get("text") == STOPPED:
            return True
    return False


# ---- reading ------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlightEvent:
    t: float
    kind: str
    text: str
    fields: dict


@dataclass(frozen=True)
class FlightRecord:
    """A flight read back. Arrays have one row per tick; reference/setpoint values are NaN
    where the tick had none (has_reference / has_setpoint tell). Frames as logged: NED, m,
    m/s, m/s^2, rad, rad/s, quaternions [w, x, y, z]; thrust of the reference in N,
    setpoint thrust normalised (sp_thrust_n in N)."""

    path: Path
    meta: dict
    t: np.ndarray
    mode: np.ndarray             # FlightMode values (str)
    field_version: np.ndarray
    est_position: np.ndarray
    est_velocity: np.ndarray
    est_q: np.ndarray
    est_rates: np.ndarray
    est_health: np.ndarray       # Health values (str)
    est_sigma: np.ndarray
    est_age: np.ndarray
    has_reference: np.ndarray
    ref_position: np.ndarray
    ref_velocity: np.ndarray
    ref_acceleration: np.ndarray
    ref_yaw: np.ndarray
    ref_q: np.ndarray
    ref_rates: np.ndarray
    ref_thrust: np.ndarray
    has_setpoint: np.ndarray
    sp_q: np.ndarray
    sp_rates: np.ndarray
    sp_thrust: np.ndarray
    sp_thrust_n: np.ndarray
    sp_form: np.ndarray          # SetpointForm values (str, "" without setpoint)
    sp_saturated: np.ndarray
    extra: dict                  # column -> array (NaN where missing)
    events: tuple[FlightEvent, ...]
    skipped_rows: int            # rows that did not parse (a cut-short last line)

    @property
    def tlog_path(self) -> Path:
        return self.path / "flight.tlog"

    def __len__(self) -> int:
        return len(self.t)


_TEXT_COLUMNS = frozenset({"mode", "est_health", "sp_form"})


def read_flight(path: Path | str) -> FlightRecord:
    """Read a flight folder written by FlightLog; a cut-short last line is dropped (as is
    any row that does not parse, counted in skipped_rows)."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, json.JSONDecodeError):
        meta = {}
    ticks = path / "ticks.csv"
    text = ticks.read_text(encoding="utf-8", errors="replace") if ticks.exists() else ""
    lines = text.splitlines()
    skipped = 0
    if lines and not text.endswith("\n"):
        lines.pop()  # written up to the kill: incomplete
        skipped += 1
    reader = csv.reader(lines)
    header = next(reader, None) or list(meta.get("columns", TICK_COLUMNS))
    numeric = [i for i, name in enumerate(header) if name not in _TEXT_COLUMNS]
    text_idx = {name: header.index(name) for name in _TEXT_COLUMNS if name in header}
    values: list[list[float]] = []
    texts: list[list[str]] = []
    nan = math.nan
    for cells in reader:
        if len(cells) != len(header):
            skipped += 1
            continue
        try:
            values.append([float(cells[i]) if cells[i] else nan for i in numeric])
        except ValueError:
            skipped += 1
            continue
        texts.append([cells[i] for i in text_idx.values()])
    n = len(values)
    m = np.array(values, dtype=float).reshape(n, len(numeric))
    where = {header[i]: k for k, i in enumerate(numeric)}

    def nums(*names: str) -> np.ndarray:
        a = np.full((n, len(names)), nan)
        for j, name in enumerate(names):
            if name in where:
                a[:, j] = m[:, where[name]]
        return a[:, 0] if len(names) == 1 else a

    def strs(name: str) -> np.ndarray:
        if name not in text_idx:
            return np.full(n, "", dtype=str)
        k = list(text_idx).index(name)
        return np.array([r[k] for r in texts], dtype=str).reshape(n)

    sp_qw = nums("sp_qw")
    extra_cols = [c for c in header if c not in TICK_COLUMNS]
    return FlightRecord(
        path=path, meta=meta, t=nums("t"), mode=strs("mode"),
        field_version=np.nan_to_num(nums("field_version"), nan=-1).astype(int),
        est_position=nums(*(f"est_p{a}" for a in _V3)),
        est_velocity=nums(*(f"est_v{a}" for a in _V3)),
        est_q=nums(*(f"est_q{a}" for a in _Q)), est_rates=nums(*(f"est_w{a}" for a in _V3)),
        est_health=strs("est_health"), est_sigma=nums("est_sigma"), est_age=nums("est_age"),
        has_reference=~np.isnan(nums("ref_px")),
        ref_position=nums(*(f"ref_p{a}" for a in _V3)),
        ref_velocity=nums(*(f"ref_v{a}" for a in _V3)),
        ref_acceleration=nums(*(f"ref_a{a}" for a in _V3)), ref_yaw=nums("ref_yaw"),
        ref_q=nums(*(f"ref_q{a}" for a in _Q)), ref_rates=nums(*(f"ref_w{a}" for a in _V3)),
        ref_thrust=nums("ref_thrust"), has_setpoint=~np.isnan(sp_qw),
        sp_q=nums(*(f"sp_q{a}" for a in _Q)), sp_rates=nums(*(f"sp_w{a}" for a in _V3)),
        sp_thrust=nums("sp_thrust"), sp_thrust_n=nums("sp_thrust_n"), sp_form=strs("sp_form"),
        sp_saturated=nums("sp_saturated") == 1.0,
        extra={c: nums(c) for c in extra_cols},
        events=_read_events(path / "events.jsonl"), skipped_rows=skipped)


def _read_events(path: Path) -> tuple[FlightEvent, ...]:
    out = []
    if not path.exists():
        return ()
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            d = json.loads(line)
            t, kind, text = float(d.pop("t")), str(d.pop("kind")), str(d.pop("text"))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
            continue  # a line cut short by a kill
        out.append(FlightEvent(t, kind, text, d))
    return tuple(out)
