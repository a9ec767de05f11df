"""`flatfield bench sitl`: a sweep of flights on a real autopilot's SITL, as a table.

Each row is one flight of ``companion.lab.sitl.fly`` (the limit cycle, the service on
its defaults), its figures on the simulator's smoothed truth over the demo's window
(FOLLOW + SETTLE_S to the end of the field): radial and altitude RMS and max, the
attitude lag the service identified, and whether the flight ended landed and
disarmed with exit 0. The sweep is the default tuning, then each ``--param`` value in
turn (one parameter set changed at a time, the rest at the SITL's defaults); every
configuration is flown ``flights`` times, the last ``busy`` of them with one core kept
busy beside the SITL (a process spinning at the normal scheduler).

The SITL binaries come from ``--binary`` or the environment (``FLATFIELD_PX4_SITL``,
``FLATFIELD_ARDUPILOT_SITL``).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

__all__ = ["measure", "format_table", "parse_params", "GOAL_RMS_M", "GOAL_MAX_M"]

GOAL_RMS_M = 0.01  # m: radial and altitude RMS, the goal on the default tunings
GOAL_MAX_M = 0.03  # m: radial max
BUSY = [sys.executable, "-c", "while True: pass"]  # one core's worth of load


def parse_params(specs) -> list[tuple]:
    """``NAME[+NAME...]=V1[,V2...]`` strings to the sweep's configurations: one tuple of
    (NAME, value) pairs per value; the default tuning first."""
    configs: list[tuple] = [()]
    for spec in specs or ():
        names, sep, values = spec.partition("=")
        if not sep or not names or not values:
            raise ValueError(f"--param {spec!r}: NAME[+NAME...]=V1[,V2...]")
        for v in values.split(","):
            value = float(v)
            if not math.isfinite(value):
                raise ValueError(f"--param {spec!r}: {v!r} is not a finite number")
            configs.append(tuple((n.strip(), value) for n in names.split("+")))
    return configs


def measure(quick: bool = False, autopilot: str = "px4", param=(), flights: int = 1,
            busy: int = 0, form: str = "attitude", seconds: float = 60.0,
            binary: str | None = None, out: str = "sitl-bench", **_) -> dict:
    from companion.lab.processes import Children
    from companion.lab.sitl import SitlOptions, fly, sitl_binary, take_realtime

    path = Path(binary) if binary else sitl_binary(autopilot)
    if path is None:
        raise SystemExit(f"flatfield bench sitl: no {autopilot} SITL binary (--binary, or "
                         f"the environment's FLATFIELD_{autopilot.upper()}_SITL)")
    if quick:
        seconds = min(seconds, 20.0)
    take_realtime()
    rows = []
    for i, params in enumerate(parse_params(param)):
        for k in range(flights):
            loaded = k >= flights - busy
            opts = SitlOptions(autopilot, path, Path(out) / f"{autopilot}-{i}-{k}", seconds,
                               form, params)
            with Children() as children:
                if loaded:
                    children.spawn("busy", BUSY, None)
                s = fly(opts, children, log=lambda text: print(text, file=sys.stderr))
            s["busy"] = loaded
            rows.append(s)
    return {"autopilot": autopilot, "form": form, "seconds": seconds, "flights": rows}


def _mm(v) -> str:
    return f"{1000 * v:7.1f}" if isinstance(v, float) and math.isfinite(v) else "      -"


def format_table(f: dict) -> str:
    lines = [f"{f['autopilot']} SITL, {f['form']} form, {f['seconds']:.0f} s of the limit "
             f"cycle per flight; mm on the simulator's truth, FOLLOW + 3 s to the end",
             f"{'params':34s} {'busy':>4s} {'rad rms':>7s} {'rad max':>7s} {'alt rms':>7s} "
             f"{'alt max':>7s} {'lag f/l ms':>11s}  end"]
    for s in f["flights"]:
        params = " ".join(f"{k}={v:g}" for k, v in s["params"].items()) or "(defaults)"
        lag = s.get("identified_lag_s") or {}
        lags = "/".join(f"{1000 * lag[a]:.0f}" if a in lag else "-" for a in ("forward", "lateral"))
        end = "ok" if s.get("companion_exit") == 0 and not s.get("error") else (
            s.get("error") or f"exit {s.get('companion_exit')}")
        if s.get("failsafes"):
            end += f" ({len(s['failsafes'])} failsafe)"
        lines.append(f"{params[:34]:34s} {'yes' if s['busy'] else '':>4s} {_mm(s['radial_rms_m'])} "
                     f"{_mm(s['radial_max_m'])} {_mm(s['altitude_rms_m'])} "
                     f"{_mm(s['altitude_max_m'])} {lags:>11s}  {end}")
    return "\n".join(lines)
