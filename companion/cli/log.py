"""`flatfield log summary|plot|csv FLIGHT_DIR`: what a recorded flight did, in figures, a
PNG, or its ticks as CSV."""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.adapters.flightlog import TICKS, FlightRecord, read_flight, write_csv
from fields.rotation import quat_to_matrix


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    summary = sub.add_parser("summary", help="duration, modes, transitions, rates, errors")
    summary.add_argument("flight", help="flight folder (<vehicle>-<UTC time>-<n>)")
    plot = sub.add_parser("plot", help="3-D track and error / command time plots (PNG)")
    plot.add_argument("flight", help="flight folder")
    plot.add_argument("-o", "--out", help="PNG file to write (default FLIGHT/flight.png)")
    export = sub.add_parser("csv", help="the ticks as CSV, one row per control tick")
    export.add_argument("flight", help="flight folder")
    export.add_argument("-o", "--out", help="CSV file to write (default: standard output)")


@dataclass(frozen=True)
class Summary:
    """Figures of a flight. mode_times: (mode, seconds) in order of first appearance;
    follow_rms: RMS distance (m) of estimate from reference over FOLLOW ticks (NaN if
    none); max_tilt_deg: largest setpoint tilt from vertical."""

    duration: float
    ticks: int
    tick_rate: float
    max_tick_gap: float
    setpoint_rate: float
    mode_times: tuple[tuple[str, float], ...]
    transitions: tuple[str, ...]
    failsafes: int
    follow_rms: float
    follow_max: float
    max_tilt_deg: float
    saturated_fraction: float


def _tilt_deg(q: np.ndarray) -> np.ndarray:
    """Angle (deg) between body down and NED down of [w, x, y, z] quaternions."""
    if len(q) == 0:
        return np.zeros(0)
    r22 = quat_to_matrix(q)[..., 2, 2]
    return np.degrees(np.arccos(np.clip(r22, -1.0, 1.0)))


def summarize(rec: FlightRecord) -> Summary:
    t = rec.t
    n = len(t)
    duration = float(t[-1] - t[0]) if n > 1 else 0.0
    dt = np.diff(t)
    # A tick lasts until the next one; the last tick gets the median period.
    period = np.append(dt, np.median(dt) if n > 1 else 0.0)
    modes: dict[str, float] = {}
    for m in dict.fromkeys(rec.mode):
        modes[str(m)] = float(period[rec.mode == m].sum())
    follow = (rec.mode == "follow") & rec.has_reference
    err = np.linalg.norm(rec.est_position[follow] - rec.ref_position[follow], axis=-1)
    sp = rec.has_setpoint
    tilt = _tilt_deg(rec.sp_q[sp])
    trans = [e for e in rec.events if e.kind == "transition"]
    return Summary(
        duration=duration, ticks=n,
        tick_rate=(n - 1) / duration if duration > 0 else 0.0,
        max_tick_gap=float(dt.max()) if n > 1 else 0.0,
        # Setpoints go out on ticks: the tick rate times the share of ticks that had one.
        setpoint_rate=float(sp.mean()) * (n - 1) / duration if duration > 0 else 0.0,
        mode_times=tuple(modes.items()),
        transitions=tuple(f"{e.t - (t[0] if n else 0.0):8.2f} s  {e.text}"
                          + ("  [FAILSAFE]" if e.fields.get("failsafe") else "") for e in trans),
        failsafes=sum(bool(e.fields.get("failsafe")) for e in trans),
        follow_rms=float(np.sqrt(np.mean(err ** 2))) if len(err) else float("nan"),
        follow_max=float(err.max()) if len(err) else float("nan"),
        max_tilt_deg=float(tilt.max()) if len(tilt) else float("nan"),
        saturated_fraction=float(rec.sp_saturated[sp].mean()) if sp.any() else 0.0)


def format_summary(rec: FlightRecord, s: Summary) -> str:
    meta = rec.meta
    lines = [f"flight {rec.path.name}: vehicle {meta.get('vehicle_id', '?')}, "
             f"started {meta.get('started_utc', '?')}",
             f"duration {s.duration:.2f} s, {s.ticks} ticks at {s.tick_rate:.1f} Hz "
             f"(longest gap {1000 * s.max_tick_gap:.1f} ms), setpoints at {s.setpoint_rate:.1f} Hz"]
    if rec.skipped_rows:
        lines.append(f"{rec.skipped_rows} unreadable row(s) skipped (flight cut short?)")
    lines.append("modes:")
    lines += [f"  {m:<11} {sec:8.2f} s" for m, sec in s.mode_times]
    lines.append(f"transitions: {len(s.transitions)} ({s.failsafes} failsafe)")
    lines += [f"  {line}" for line in s.transitions]
    lines.append(f"position error in follow: RMS {s.follow_rms:.3f} m, max {s.follow_max:.3f} m")
    lines.append(f"setpoints: max tilt {s.max_tilt_deg:.1f} deg, "
                 f"{100 * s.saturated_fraction:.1f} % saturated")
    return "\n".join(lines)


def flight_figure(rec: FlightRecord):
    """3-D track (estimate and reference, north/east/up) and time plots of the position
    error, setpoint tilt and thrust. Returns a matplotlib Figure."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a companion computer
    import matplotlib.pyplot as plt

    t = rec.t - (rec.t[0] if len(rec.t) else 0.0)
    fig = plt.figure(figsize=(12, 8), constrained_layout=True)
    grid = fig.add_gridspec(3, 2)
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")
    p, r = rec.est_position, rec.ref_position
    ax3.plot(p[:, 0], p[:, 1], -p[:, 2], lw=1.2, label="estimate")
    ax3.plot(r[:, 0], r[:, 1], -r[:, 2], lw=0.8, ls="--", label="reference")
    ax3.set_xlabel("north (m)")
    ax3.set_ylabel("east (m)")
    ax3.set_zlabel("up (m)")
    ax3.legend(loc="upper left")
    ax3.set_title(rec.path.name)
    axes = [fig.add_subplot(grid[i, 1]) for i in range(3)]
    err = np.linalg.norm(p - r, axis=-1)
    axes[0].plot(t, err, lw=0.8)
    axes[0].set_ylabel("|estimate - reference| (m)")
    sp = rec.has_setpoint  # ticks without a setpoint are left out, not drawn as gaps
    axes[1].plot(t[sp], _tilt_deg(rec.sp_q[sp]), lw=0.8)
    axes[1].set_ylabel("setpoint tilt (deg)")
    axes[2].plot(t[sp], rec.sp_thrust[sp], lw=0.8, label="setpoint")
    if "hover_thrust" in rec.extra:
        axes[2].plot(t, rec.extra["hover_thrust"], lw=0.8, label="hover estimate")
    axes[2].set_ylabel("thrust (normalised)")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="upper right")
    # Mode changes as vertical lines on every time plot.
    changes = np.flatnonzero(rec.mode[1:] != rec.mode[:-1]) + 1 if len(t) > 1 else []
    for ax in axes:
        for i in changes:
            ax.axvline(t[i], color="grey", lw=0.5)
        ax.grid(alpha=0.3)
    for i in changes:
        axes[0].annotate(str(rec.mode[i]), (t[i], 1.0), xycoords=("data", "axes fraction"),
                         fontsize=7, rotation=90, va="top")
    return fig


def run(args: argparse.Namespace) -> int:
    path = Path(args.flight)
    if not ((path / TICKS).exists() or (path / "ticks.csv").exists()):
        print(f"flatfield log: {path}: not a flight folder (no {TICKS})", file=sys.stderr)
        return 1
    rec = read_flight(path)
    if args.action == "summary":
        print(format_summary(rec, summarize(rec)))
        return 0
    if args.action == "csv":
        if not args.out:
            write_csv(rec, sys.stdout)
            return 0
        with open(args.out, "w", encoding="utf-8", newline="") as f:
            n = write_csv(rec, f)
        print(f"wrote {args.out} ({n} rows)", file=sys.stderr)
        return 0
    out = Path(args.out) if args.out else path / "flight.png"
    fig = flight_figure(rec)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    return 0
