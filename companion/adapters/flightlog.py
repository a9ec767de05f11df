"""The flight log: one folder per flight with the control ticks, the events and a tlog.

    <root>/<vehicle>-<UTC yyyymmddTHHMMSS>-<n>/
        meta.json      vehicle, flight number, start time, columns, codes, caller's metadata
        ticks.f64      one record per control tick (estimate, reference, setpoint,
                       extras): meta's "columns" as little-endian float64, NaN where a
                       tick has no value, text columns as indexes into meta's "codes"
        events.jsonl   one JSON object per event: {"t", "kind", "text", ...fields}
        flight.tlog    MAVLink as pymavlink writes tlogs: 8-byte big-endian UNIX usec + raw

The tick records are binary: the control path only appends the tick's numbers to a
buffer (formatting 50 numbers a tick as text cost more than the rest of the logging),
and 200 Hz of ticks take 4.8 MB/min (50 columns of 8 bytes) instead of about 13 as text. ``flatfield log csv`` writes the
same columns as CSV; flights logged as ticks.csv (before the binary records) still read.

Writers only append to in-memory buffers (no system call on the control path); a writer
thread moves them to the files every FLUSH_INTERVAL and on close, so a disk stall never
blocks the event loop and a SIGKILL loses at most the last interval. Files are plain
appends, so a killed flight leaves readable files whose last line or record may be cut
short; :func:`read_flight` drops it.

Times in ticks/events are the companion's monotonic clock (s); tlog stamps are UNIX usec.
"""
from __future__ import annotations

import array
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

from companion.flight.values import FlightMode, Health, SetpointForm, TickLog, Transition

__all__ = ["FlightLog", "FlightRecord", "FlightEvent", "read_flight", "list_flights",
           "TICK_COLUMNS", "FLUSH_INTERVAL", "write_csv", "read_events"]

log = logging.getLogger("companion.flightlog")

FLUSH_INTERVAL = 0.5  # s between writes to disk (half the one-second loss budget)

_V3, _Q = ("x", "y", "z"), ("w", "x", "y", "z")
# The fixed columns of the tick records, in order; TickLog.extra keys follow.
TICK_COLUMNS: tuple[str, ...] = (
    "t", "mode", "field_version",
    *(f"est_p{a}" for a in _V3), *(f"est_v{a}" for a in _V3), *(f"est_q{a}" for a in _Q),
    *(f"est_w{a}" for a in _V3), "est_health", "est_sigma", "est_age",
    *(f"ref_p{a}" for a in _V3), *(f"ref_v{a}" for a in _V3), *(f"ref_a{a}" for a in _V3),
    "ref_yaw", *(f"ref_q{a}" for a in _Q), *(f"ref_w{a}" for a in _V3), "ref_thrust",
    *(f"sp_q{a}" for a in _Q), *(f"sp_w{a}" for a in _V3), "sp_thrust", "sp_thrust_n",
    "sp_form", "sp_saturated",
)
# NaN cells when a tick has no reference / setpoint.
_N_REF = sum(c.startswith("ref_") for c in TICK_COLUMNS)
_N_SP = sum(c.startswith("sp_") for c in TICK_COLUMNS)
_FOLDER = re.compile(r"^(?P<vid>.+)-(?P<stamp>\d{8}T\d{6})-(?P<n>\d+)$")
TICKS = "ticks.f64"
# The text columns, stored as indexes into these (meta.json "codes", so a reader of a
# later version with more modes still reads an older flight right).
CODES = {"mode": [m.value for m in FlightMode], "est_health": [h.value for h in Health],
         "sp_form": [f.value for f in SetpointForm]}
_MODE = {m: float(i) for i, m in enumerate(FlightMode)}
_HEALTH = {h: float(i) for i, h in enumerate(Health)}
_FORM = {f: float(i) for i, f in enumerate(SetpointForm)}
_NAN = math.nan
_NO_REF, _NO_SP = (_NAN,) * _N_REF, (_NAN,) * _N_SP


def _record(tick: TickLog, extra: Sequence[str]) -> tuple:
    """The tick's numbers in TICK_COLUMNS order, then the extras (NaN where none)."""
    e, r, s = tick.estimate, tick.reference, tick.setpoint
    ref = _NO_REF if r is None else (*r.position, *r.velocity, *r.acceleration, r.yaw,
                                     *r.q, *r.body_rates, r.thrust)
    sp = _NO_SP if s is None else (*s.q, *s.body_rates, s.thrust, s.thrust_n,
                                   _FORM[s.form], 1.0 if s.saturated else 0.0)
    x = tick.extra
    return (tick.t, _MODE[tick.mode], tick.field_version, *e.position, *e.velocity, *e.q,
            *e.body_rates, _HEALTH[e.health], e.position_sigma, e.age, *ref, *sp,
            *(_NAN if x.get(k) is None else x[k] for k in extra))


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
        self._ticks = array.array("d")
        self._events: list[str] = []
        self._tlog: list[bytes] = []
        self._files = {"ticks": open(self.path / TICKS, "wb"),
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
                self.event(tick.t, "log", "extra values without a tick column",
                           keys=sorted(unknown))
        rec = _record(tick, self._extra)
        with self._lock:
            self._ticks.extend(rec)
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
        self._meta["codes"] = CODES
        self._known_extra = frozenset(self._extra)
        self._write_meta()

    def _writer(self) -> None:
        while not self._closed:
            self._wake.wait(FLUSH_INTERVAL)
            self.flush()

    def flush(self) -> None:
        """Write what is buffered (called by the writer thread; safe from any thread)."""
        with self._lock:
            ticks, events, tlog = self._ticks, self._events, self._tlog
            self._ticks, self._events, self._tlog = array.array("d"), [], []
        if ticks and struct.pack("=d", 1.0) != struct.pack("<d", 1.0):
            ticks.byteswap()  # the records are little-endian on any host
        for name, chunk in (("ticks", ticks.tobytes()), ("events", "".join(events)),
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


_TEXT_COLUMNS = frozenset(CODES)


def read_flight(path: Path | str) -> FlightRecord:
    """Read a flight folder written by FlightLog; a cut-short last record is dropped (as
    is any CSV row that does not parse, counted in skipped_rows)."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, json.JSONDecodeError):
        meta = {}
    if (path / TICKS).exists() or not (path / "ticks.csv").exists():
        header, m, texts, skipped = _read_records(path / TICKS, meta)
    else:
        header, m, texts, skipped = _read_csv(path / "ticks.csv", meta)
    n = len(m)
    where = {name: i for i, name in enumerate(header)}

    def nums(*names: str) -> np.ndarray:
        a = np.full((n, len(names)), math.nan)
        for j, name in enumerate(names):
            if name in where:
                a[:, j] = m[:, where[name]]
        return a[:, 0] if len(names) == 1 else a

    def strs(name: str) -> np.ndarray:
        return texts.get(name, np.full(n, "", dtype=str))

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
        events=read_events(path / "events.jsonl"), skipped_rows=skipped)


def _read_records(path: Path, meta: dict) -> tuple[list, np.ndarray, dict, int]:
    """(header, numbers (records x columns; NaN in text columns), text columns, records
    cut short) of a ticks.f64 file."""
    header = list(meta.get("columns", TICK_COLUMNS))
    raw = path.read_bytes() if path.exists() else b""
    width = 8 * len(header)
    whole = len(raw) // width * width
    m = np.frombuffer(raw[:whole], dtype="<f8").reshape(-1, len(header)).astype(float)
    texts = {}
    for name, codes in meta.get("codes", CODES).items():
        if name in header:
            i = header.index(name)
            k = m[:, i]
            ok = np.isfinite(k) & (k >= 0) & (k < len(codes))
            names = np.array([*codes, ""], dtype=str)  # "" for NaN (no setpoint) or unknown
            texts[name] = names[np.where(ok, k, len(codes)).astype(int)]
            m[:, i] = math.nan
    return header, m, texts, int(whole != len(raw))


def _read_csv(path: Path, meta: dict) -> tuple[list, np.ndarray, dict, int]:
    """The same from a ticks.csv (flights logged before the binary records)."""
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.splitlines()
    skipped = 0
    if lines and not text.endswith("\n"):
        lines.pop()  # written up to the kill: incomplete
        skipped += 1
    reader = csv.reader(lines)
    header = next(reader, None) or list(meta.get("columns", TICK_COLUMNS))
    text_idx = [i for i, name in enumerate(header) if name in _TEXT_COLUMNS]
    values: list[list[float]] = []
    texts: list[list[str]] = []
    for cells in reader:
        if len(cells) != len(header):
            skipped += 1
            continue
        try:
            values.append([math.nan if (not c or i in text_idx) else float(c)
                           for i, c in enumerate(cells)])
        except ValueError:
            skipped += 1
            continue
        texts.append([cells[i] for i in text_idx])
    m = np.array(values, dtype=float).reshape(len(values), len(header))
    cols = {header[i]: np.array([r[k] for r in texts], dtype=str).reshape(len(texts))
            for k, i in enumerate(text_idx)}
    return header, m, cols, skipped


def write_csv(rec: FlightRecord, out) -> int:
    """The flight's ticks as CSV to the text stream ``out`` (the columns of meta.json,
    text columns as text, empty cells where a tick had no value); returns the rows."""
    cols = {"t": rec.t, "mode": rec.mode, "field_version": rec.field_version.astype(float),
            "est_health": rec.est_health, "est_sigma": rec.est_sigma, "est_age": rec.est_age,
            "ref_yaw": rec.ref_yaw, "ref_thrust": rec.ref_thrust, "sp_thrust": rec.sp_thrust,
            "sp_thrust_n": rec.sp_thrust_n, "sp_form": rec.sp_form,
            "sp_saturated": np.where(rec.has_setpoint, rec.sp_saturated.astype(float), math.nan),
            **rec.extra}
    for prefix, arr, axes in (("est_p", rec.est_position, _V3), ("est_v", rec.est_velocity, _V3),
                              ("est_q", rec.est_q, _Q), ("est_w", rec.est_rates, _V3),
                              ("ref_p", rec.ref_position, _V3), ("ref_v", rec.ref_velocity, _V3),
                              ("ref_a", rec.ref_acceleration, _V3), ("ref_q", rec.ref_q, _Q),
                              ("ref_w", rec.ref_rates, _V3), ("sp_q", rec.sp_q, _Q),
                              ("sp_w", rec.sp_rates, _V3)):
        for j, a in enumerate(axes):
            cols[f"{prefix}{a}"] = arr[:, j]
    header = list(rec.meta.get("columns", [*TICK_COLUMNS, *rec.extra]))
    data = [cols[name] for name in header]
    w = csv.writer(out, lineterminator="\n")
    w.writerow(header)
    for i in range(len(rec)):
        w.writerow([c[i] if isinstance(c[i], str) else ("" if c[i] != c[i] else repr(float(c[i])))
                    for c in data])
    return len(rec)


def read_events(path: Path) -> tuple[FlightEvent, ...]:
    """The events of an events.jsonl; a line cut short (being written, or by a kill) is
    left out."""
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
