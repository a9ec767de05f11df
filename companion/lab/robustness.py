"""`flatfield bench robustness`: the paper's limit cycle flown by many random vehicles.

The tracking figures of `flatfield reproduce` come from one plant, the nominal one. Here
the same flight (take-off, entry, the limit cycle at 1.4 m/s, ``fields.paper.limit_cycle``)
is flown in lockstep by N vehicles drawn by ``sitl_plant.variation.draw_vehicle``: mass,
inertia, arm length, motor lag and scatter, thrust curve, rotor drag, a battery that
sags about 10 % over the flight, autopilot hover-thrust and thrust-curve parameters off
the truth, an IMU with noise and a wandering gyro bias under the autopilot's own
attitude filter, and a mocap whose latency and jitter are not the 5 ms the service
assumes. The service is configured as a user would configure it, with the nominal
values (``companion.config`` defaults); it is told nothing of the draw.

Each vehicle is flown by every autopilot profile (PX4 with attitude setpoints, PX4 with
body-rate setpoints, ArduPilot), in still air and in a draughty hall (2 m/s of wind
and Dryden turbulence, ``sitl_plant.air.DRAUGHTY_HALL``), so the profiles meet the same
vehicles. Figures per profile and air: median, 95th percentile and largest over the
vehicles of the radial RMS and radial max error and of the altitude RMS, on the plant's
ground truth over FOLLOW + SETTLE_S to the end of the flight
(``companion.lab.windows.tracking_figures``); and the vehicles that never converged
(both errors within 2 cm to the end), hit a failsafe, or never reached FOLLOW. The
goals printed beside them are this project's: p95 radial RMS <= 1 cm in still air and
<= 2 cm in the draughty hall, no failsafe, no divergence.

Flights run on a pool of worker processes (2 by default: both cores of the reference
machine), forked with everything a flight needs already imported; every flight is
seeded from (seed, vehicle), so the figures do not depend on the number of workers.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

import fields
from companion.config import config_from_dict
from companion.flight.values import FlightMode
from companion.lab.lockstep import LockstepSim, MocapModel
from companion.lab.processes import worker_pool
from companion.lab.windows import SETTLE_S, tracking_figures
from fields import paper
from sitl_plant.air import DRAUGHTY_HALL, STILL_AIR
from sitl_plant.variation import Ranges, draw_vehicle
from sitl_plant.vehicle import Vehicle

__all__ = ["PROFILES", "AIRS", "GOALS", "Case", "fly", "measure", "format_table"]

# name -> (autopilot profile, config overrides of the service)
PROFILES = {
    "px4 attitude": ("px4", {}),
    "px4 rates": ("px4", {"control": {"form": "rates"}}),
    "ardupilot": ("ardupilot", {}),
}
AIRS = ("still air", "draughty hall")
GOALS = {"still air": 0.01, "draughty hall": 0.02}  # m: p95 of the radial RMS
SPEED = 1.4  # m/s, the paper's hardware speed
START = (0.5, 0.0, 0.0)  # NED m, on the ground (as the reproduce table's limit cycle)
DURATION_S = 40.0  # s of flight: FOLLOW from about 5 s, so 32 s of figures
QUICK_DURATION_S = 20.0
DIVERGED_M = 0.5  # m: a radial or altitude error beyond this in the window is a divergence


@dataclass(frozen=True)
class Case:
    """One flight: a profile, an air, a vehicle (index into the draw), and the flight's
    length (s); picklable, for the worker processes."""

    profile: str
    air: str
    vehicle: int
    seed: int
    duration: float


def _vehicle_seed(seed: int, vehicle: int) -> int:
    return seed * 1_000_003 + vehicle


def fly(case: Case) -> dict:
    """Fly one case; its figures (m, s) and what went wrong, JSON-ready."""
    t0 = time.process_time()
    autopilot, overrides = PROFILES[case.profile]
    air = {"still air": STILL_AIR, "draughty hall": DRAUGHTY_HALL}[case.air]
    vseed = _vehicle_seed(case.seed, case.vehicle)
    # The battery sags over the flight itself: a whole battery's sag in one flight.
    draw = draw_vehicle(vseed, air=air, battery_hover_time=case.duration)
    plant = Vehicle(autopilot, airframe=draw.airframe, core_config=draw.core, position=START)
    mocap = MocapModel(latency=draw.mocap_latency, jitter=draw.mocap_jitter)
    sim = LockstepSim(config_from_dict(overrides), fields.from_spec(paper.limit_cycle(SPEED)),
                      profile=autopilot, mocap=mocap, seed=vseed, plant=plant)
    r = sim.run(case.duration)
    follow = np.array([m is FlightMode.FOLLOW for m in r.modes], dtype=bool)
    t_follow = float(r.t[follow][0]) if follow.any() else math.nan
    radial = paper.radial_error(r.position)
    altitude = r.position[:, 2] - paper.CENTRE[2]
    figs = tracking_figures(r.t, radial, altitude, t_follow, float(r.t[-1]))
    window = r.t >= t_follow + SETTLE_S if follow.any() else np.zeros(len(r.t), dtype=bool)
    worst = (float(max(np.abs(radial[window]).max(), np.abs(altitude[window]).max()))
             if window.any() else math.nan)
    failsafes = [f"{tr.new.value}: {tr.reason}" for tr in r.transitions if tr.failsafe]
    return {"profile": case.profile, "air": case.air, "vehicle": case.vehicle,
            "reached_follow": bool(follow.any()), "t_follow_s": t_follow, **figs,
            "converged": math.isfinite(figs["converged_s"]),
            "diverged": not (worst <= DIVERGED_M), "failsafes": failsafes,
            "cpu_s": time.process_time() - t0}


def _stats(values) -> dict:
    v = np.array([x for x in values if math.isfinite(x)], dtype=float)
    if not len(v):
        return {"median": math.nan, "p95": math.nan, "max": math.nan}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max())}


def _summarise(rows: list[dict], profile: str, air: str) -> dict:
    mine = [r for r in rows if r["profile"] == profile and r["air"] == air]
    out = {"profile": profile, "air": air, "flights": len(mine)}
    for key in ("radial_rms_m", "radial_max_m", "altitude_rms_m"):
        out[key] = _stats(r[key] for r in mine)
    out["without_figures"] = sum(not math.isfinite(r["radial_rms_m"]) for r in mine)
    out["not_converged"] = sum(not r["converged"] for r in mine)
    out["failsafe"] = sum(bool(r["failsafes"]) for r in mine)
    out["no_follow"] = sum(not r["reached_follow"] for r in mine)
    out["diverged"] = sum(r["diverged"] for r in mine)
    out["not_converged_or_failsafe"] = sum(not r["converged"] or bool(r["failsafes"])
                                           for r in mine)
    goal = GOALS[air]
    out["goal_p95_radial_rms_m"] = goal
    out["meets_goal"] = bool(out["radial_rms_m"]["p95"] <= goal and not out["failsafe"]
                             and not out["diverged"] and not out["without_figures"])
    return out


def measure(quick: bool = False, vehicles: int | None = None, seed: int = 0, jobs: int = 2,
            duration: float | None = None, airs: tuple = AIRS,
            profiles: tuple = tuple(PROFILES)) -> dict:
    """Fly ``vehicles`` random vehicles (default 50, 5 with ``quick``) for ``duration`` s
    (default 40, 20 with ``quick``) per profile and air on ``jobs`` worker processes
    (1: in this process). Returns the per-profile summaries, every flight's figures
    and the vehicles drawn, JSON-ready (m, s)."""
    n = vehicles if vehicles is not None else (5 if quick else 50)
    dur = duration if duration is not None else (QUICK_DURATION_S if quick else DURATION_S)
    if n < 1 or dur <= 0:
        raise ValueError(f"robustness: need vehicles >= 1 (got {n}) and a duration > 0 s "
                         f"(got {dur})")
    for a in airs:
        if a not in GOALS:
            raise ValueError(f"robustness: unknown air {a!r}; choose from {list(GOALS)}")
    cases = [Case(p, a, i, seed, dur) for a in airs for p in profiles for i in range(n)]
    t0 = time.perf_counter()
    if jobs <= 1:
        rows = [fly(c) for c in cases]
    else:
        with worker_pool(jobs) as pool:  # the workers end with this process
            rows = pool.map(fly, cases, chunksize=1)
    wall = time.perf_counter() - t0
    summaries = [_summarise(rows, p, a) for a in airs for p in profiles]
    drawn = [draw_vehicle(_vehicle_seed(seed, i), battery_hover_time=dur).summary()
             for i in range(n)]
    return {"vehicles": n, "seed": seed, "duration_s": dur, "speed_m_s": SPEED,
            "jobs": jobs, "airs": list(airs), "profiles": list(profiles),
            "goals_p95_radial_rms_m": {a: GOALS[a] for a in airs},
            "summary": summaries, "flights": rows, "drawn_vehicles": drawn,
            "ranges": asdict(Ranges()), "wall_s": wall,
            "cpu_s": sum(r["cpu_s"] for r in rows), "cpus": os.cpu_count()}


def _mm(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x * 1000:.1f}"


def format_table(figures: dict) -> str:
    n = figures["vehicles"]
    lines = [f"limit cycle at {figures['speed_m_s']} m/s, {n} random vehicle(s) per profile "
             f"(seed {figures['seed']}), {figures['duration_s']:g} s flights in lockstep, "
             f"{figures['jobs']} worker(s), {figures['wall_s']:.0f} s wall",
             "figures on the plant's truth over FOLLOW + 3 s to the end; mm; median / p95 / max "
             "over the vehicles",
             ""]
    head = (f"{'air':<14} {'profile':<13} {'radial RMS':>20} {'radial max':>20} "
            f"{'altitude RMS':>20} {'no conv.':>8} {'failsafe':>8} {'goal p95':>9}  result")
    lines += [head, "-" * len(head)]
    for s in figures["summary"]:
        trip = lambda k: " / ".join(_mm(s[k][q]) for q in ("median", "p95", "max"))
        goal = f"<= {s['goal_p95_radial_rms_m'] * 1000:.0f}"
        res = "meets" if s["meets_goal"] else "misses"
        extra = []
        if s["no_follow"]:
            extra.append(f"{s['no_follow']} never followed")
        if s["diverged"]:
            extra.append(f"{s['diverged']} diverged")
        lines.append(f"{s['air']:<14} {s['profile']:<13} {trip('radial_rms_m'):>20} "
                     f"{trip('radial_max_m'):>20} {trip('altitude_rms_m'):>20} "
                     f"{s['not_converged']:>8} {s['failsafe']:>8} {goal:>9}  {res}"
                     + (f" ({', '.join(extra)})" if extra else ""))
    lines += ["", "goals (this project's): p95 radial RMS <= 10 mm in still air, <= 20 mm in "
              "the draughty hall (2 m/s wind + turbulence); no failsafe, no divergence. "
              "'no conv.': never within 2 cm (radial and altitude) to the end of the flight."]
    return "\n".join(lines)
