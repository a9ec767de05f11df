"""`flatfield reproduce`: the paper's simulation section, flown in lockstep.

Each scenario is a whole flight (take-off, entry spline, field following) of the
companion's core against the bundled plant's core, seeded and deterministic, and every
figure is measured on the plant's ground truth. Rows of the result table carry the
outcome the paper shows (its simulations are figures only: no error figure, time or
threshold), this project's own numeric goals, and PASS/FAIL:

* Fig. 3: the limit-cycle field's velocity, acceleration, jerk and snap;
* limit cycle (Fig. 4), from [0.5, 0.5, -0.5]: radial and altitude RMS and max error
  over FOLLOW + SETTLE_S to the end of the flight (companion.lab.windows), and the time
  to converge;
* logarithmic spiral (Figs. 5-6), b = 0.2, from [0.9, 0, -0.5]: the flown path against
  the analytic spiral r = a e^(-b theta) through the hand-over point;
* obstacle avoidance (Figs. 7-8): obstacle at [0.6, 1.2, -0.5] passed on the left, at
  [1.0, 1.2, -0.5] on the right, clearance >= r_ob, arrival at the destination;
* ablation: each scenario without the flatness feed-forward, with the error ratio; the
  limit cycle also with the acceleration feed-forward only (what the higher derivatives
  -- jerk, snap, body rates -- add);
* speed sweep: the limit cycle up to and beyond the certified maximum speed.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import fields
from companion.config import config_from_dict
from companion.flight.core import limits_of
from companion.flight.values import FlightMode
from companion.lab.processes import worker_pool
from companion.lab.windows import ON_CYCLE_M, SETTLE_S, tracking_figures
from fields import paper

__all__ = ["Flight", "Row", "fly", "run", "integral_curve"]

SPIRAL_END = 0.15  # m: the spiral comparison stops this close to the centre


@dataclass(frozen=True)
class Flight:
    """One lockstep flight to run (picklable, so flights run in worker processes)."""

    name: str
    spec: dict
    start: tuple  # NED m, on the ground under the hover point
    duration: float  # s
    feedforward: str = "full"  # control.feedforward: full, acceleration or none
    seed: int = 0


@dataclass
class Flown:
    flight: Flight
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    q: np.ndarray
    follow: np.ndarray  # bool per sample: in FOLLOW
    t_follow: float  # s, start of field following (nan if never)
    t_entry: float  # s, start of the entry spline from hover (nan if never)
    saturated: float  # fraction of FOLLOW ticks with a limit applied
    failsafes: list
    wall: float  # s


@dataclass(frozen=True)
class Row:
    name: str
    paper: str  # the outcome the paper's figures show ("" where the paper has no such run)
    goal: str  # this project's own numeric goals
    measured: str
    passed: bool  # both the paper's outcome and the goals hold
    figures: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"name": self.name, "paper": self.paper, "goal": self.goal,
                "measured": self.measured, "pass": self.passed, **self.figures}


def fly(f: Flight) -> Flown:
    from companion.lab.lockstep import LockstepSim

    t0 = time.perf_counter()
    cfg = config_from_dict({"control": {"feedforward": f.feedforward}})
    sim = LockstepSim(cfg, fields.from_spec(f.spec), start=(f.start[0], f.start[1], 0.0),
                      seed=f.seed, keep_ticks=True)
    r = sim.run(f.duration)
    follow = np.array([m is FlightMode.FOLLOW for m in r.modes])
    t_follow = float(r.t[follow][0]) if follow.any() else math.nan
    entry = np.array([m is FlightMode.ENTRY for m in r.modes])
    t_entry = float(r.t[entry][0]) if entry.any() else math.nan
    sat = [tk.setpoint.saturated for tk in r.ticks
           if tk.mode is FlightMode.FOLLOW and tk.setpoint is not None]
    return Flown(f, r.t, r.position, r.velocity, r.q, follow, t_follow, t_entry,
                 float(np.mean(sat)) if sat else 0.0,
                 [f"{tr.new.value}: {tr.reason}" for tr in r.transitions if tr.failsafe],
                 time.perf_counter() - t0)


def integral_curve(field_, p0, duration: float, dt: float = 0.01) -> np.ndarray:
    """RK4 integral curve of the field from p0 (NED m): the vector flow path."""
    ev = field_.evaluator(1)
    v = lambda p: np.array(ev(*p))
    out = [np.asarray(p0, dtype=float)]
    for _ in range(int(duration / dt)):
        p = out[-1]
        k1 = v(p)
        k2 = v(p + dt / 2 * k1)
        k3 = v(p + dt / 2 * k2)
        k4 = v(p + dt * k3)
        out.append(p + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    return np.array(out)


def path_deviation(flown: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) from each flown point to the nearest point of a dense path."""
    d = np.linalg.norm(flown[:, None, :] - path[None, ::2, :], axis=2)
    return d.min(axis=1)


# -- scenarios --------------------------------------------------------------------------
def flights(seed: int, speeds) -> list[Flight]:
    lc_start = (0.5, 0.5, -0.5)
    out = []
    for ff in ("full", "none"):
        tag = "" if ff == "full" else "_pd"
        out += [Flight("limit_cycle" + tag, paper.limit_cycle(1.4), lc_start, 32.0, ff, seed),
                Flight("log_spiral" + tag, paper.log_spiral(), (0.9, 0.0, -0.5), 26.0, ff, seed),
                Flight("obstacle_a" + tag, paper.obstacle(paper.OBSTACLES[0]),
                       paper.OBSTACLE_START, 18.0, ff, seed),
                Flight("obstacle_b" + tag, paper.obstacle(paper.OBSTACLES[1]),
                       paper.OBSTACLE_START, 18.0, ff, seed)]
    out.append(Flight("limit_cycle_acc", paper.limit_cycle(1.4), lc_start, 32.0, "acceleration",
                      seed))
    out += [Flight(f"sweep_{s:.2f}", paper.limit_cycle(s), lc_start, 26.0, "full", seed)
            for s in speeds]
    return out


def _radial(f: Flown) -> tuple[np.ndarray, np.ndarray]:
    return paper.radial_error(f.position), f.position[:, 2] - paper.CENTRE[2]


def limit_cycle_figures(f: Flown) -> dict:
    """Radial and altitude RMS and max over FOLLOW + SETTLE_S to the end of the flight
    (companion.lab.windows), converged_s from FOLLOW, and the entry spline's duration
    (the paper's Fig. 4 counts from leaving hover)."""
    rad, alt = _radial(f)
    out = tracking_figures(f.t, rad, alt, f.t_follow, float(f.t[-1]) if len(f.t) else math.nan)
    out["entry_s"] = f.t_follow - f.t_entry
    return out


def spiral_figures(f: Flown) -> dict:
    c = np.array(paper.CENTRE)
    P = f.position[f.follow]
    if len(P) < 10:
        return {"spiral_rms_m": math.nan, "final_distance_m": math.nan}
    d = P[:, :2] - c[:2]
    r = np.hypot(d[:, 0], d[:, 1])
    theta = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    r_an = r[0] * np.exp(-0.2 * (theta - theta[0]))  # through the hand-over point
    w = r_an > SPIRAL_END
    return {"spiral_rms_m": float(np.sqrt(np.mean((r[w] - r_an[w]) ** 2))),
            "final_distance_m": float(np.linalg.norm(f.position[-1] - c)),
            "spiral_a_m": float(r[0] * math.exp(0.2 * theta[0]))}


def obstacle_figures(f: Flown, at) -> dict:
    P, V = f.position[f.follow], f.velocity[f.follow]
    if len(P) < 10:
        return {"clearance_m": math.nan, "side": "none", "arrival_error_m": math.nan}
    d = np.hypot(P[:, 0] - at[0], P[:, 1] - at[1])
    i = int(np.argmin(d))
    disp = P[i, :2] - np.asarray(at[:2])
    # Side as seen from above with x to the right and y up (the paper's plots).
    cross = V[i, 0] * disp[1] - V[i, 1] * disp[0]
    return {"clearance_m": float(d.min()), "side": "left" if cross > 0 else "right",
            "arrival_error_m": float(np.linalg.norm(f.position[-1] - np.array(paper.DESTINATION)))}


def flow_path_rms(f: Flown) -> float:
    """RMS distance of the followed path from the field's own integral curve through the
    hand-over point: the error measure of the ablation (a perfect follower has 0)."""
    if not f.follow.any():
        return math.nan
    i0 = int(np.argmax(f.follow))
    field_ = fields.from_spec(f.flight.spec)
    path = integral_curve(field_, f.position[i0], f.t[-1] - f.t[i0])
    return float(np.sqrt(np.mean(path_deviation(f.position[f.follow], path) ** 2)))


def certified_speed(spec_at_unit_speed: dict, limits) -> float:
    """Largest limit-cycle speed certified feasible on a band around the circle."""
    c = paper.CENTRE
    r = np.linspace(0.8, 1.2, 9)
    a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    R, A = np.meshgrid(r, a)
    pts = np.stack([c[0] + R.ravel() * np.cos(A.ravel()), c[1] + R.ravel() * np.sin(A.ravel()),
                    np.full(R.size, c[2])], axis=1)
    cert = fields.certify(fields.from_spec(spec_at_unit_speed), pts, limits)
    return float(cert.max_speed_scale)


# -- the table --------------------------------------------------------------------------
LC_RMS = 0.01  # m: limit cycle, radial and altitude RMS over the window (goal)
LC_MAX = ON_CYCLE_M  # m: ... and largest error: on the cycle through the whole window (goal)
SWEEP_RMS, SWEEP_MAX = 0.02, 0.05  # m: "tracks" in the speed sweep (goal)
RATIO = 2.0  # ablations: error ratio against full flatness (goal)


def _mm(x: float) -> str:
    return f"{x * 1e3:.1f} mm"


def rows(flown: dict[str, Flown], s_max: float, speeds) -> list[Row]:
    out = []
    lc = limit_cycle_figures(flown["limit_cycle"])
    out.append(Row("limit cycle (Fig. 4)",
                   "converges to (x-0.9)^2+(y-1.5)^2=1 at z=-0.5",
                   f"converged (within {ON_CYCLE_M * 100:.0f} cm); radial and altitude RMS "
                   f"<= {LC_RMS * 100:.0f} cm and max <= {LC_MAX * 100:.0f} cm",
                   f"converged {lc['converged_s']:.1f} s after FOLLOW "
                   f"({lc['converged_s'] + lc['entry_s']:.1f} s after leaving hover); radial RMS "
                   f"{_mm(lc['radial_rms_m'])}, max {_mm(lc['radial_max_m'])}; altitude RMS "
                   f"{_mm(lc['altitude_rms_m'])}, max {_mm(lc['altitude_max_m'])}",
                   lc["radial_rms_m"] <= LC_RMS and lc["altitude_rms_m"] <= LC_RMS
                   and lc["radial_max_m"] <= LC_MAX and lc["altitude_max_m"] <= LC_MAX
                   and math.isfinite(lc["converged_s"]), lc))
    for key, name, goal in (
            ("limit_cycle_acc", "ablation: limit cycle, acceleration feed-forward only",
             "tracks worse than full flatness (what jerk, snap and body rates add): radial "
             f"RMS ratio > {RATIO:g}"),
            ("limit_cycle_pd", "ablation: limit cycle without feed-forward",
             f"PD only tracks worse: radial RMS ratio to full flatness > {RATIO:g}")):
        ab = limit_cycle_figures(flown[key])
        ratio = ab["radial_rms_m"] / lc["radial_rms_m"]
        out.append(Row(name, "", goal,
                       f"radial RMS {_mm(ab['radial_rms_m'])}, max {_mm(ab['radial_max_m'])}; "
                       f"altitude RMS {_mm(ab['altitude_rms_m'])}, max "
                       f"{_mm(ab['altitude_max_m'])}; ratio {ratio:.1f}", ratio > RATIO,
                       {**ab, "ratio": ratio}))
    ls, lsp = spiral_figures(flown["log_spiral"]), spiral_figures(flown["log_spiral_pd"])
    out.append(Row("log spiral (Figs. 5-6)",
                   "flown path on r = a e^(-0.2 theta), into the centre [0.9, 1.5, -0.5]",
                   "RMS from the spiral <= 2 cm; ends within 5 cm of the centre",
                   f"RMS {ls['spiral_rms_m'] * 1e3:.1f} mm from the spiral (a = {ls['spiral_a_m']:.2f} m); "
                   f"ends {ls['final_distance_m'] * 1e3:.0f} mm from the centre",
                   ls["spiral_rms_m"] <= 0.02 and ls["final_distance_m"] <= 0.05, ls))
    ratio = lsp["spiral_rms_m"] / ls["spiral_rms_m"]
    out.append(Row("ablation: log spiral without feed-forward", "", f"error ratio > {RATIO:g}",
                   f"RMS {lsp['spiral_rms_m'] * 1e3:.1f} mm, ratio {ratio:.1f}", ratio > RATIO,
                   {"spiral_rms_m": lsp["spiral_rms_m"], "ratio": ratio}))
    for key, at, side in (("obstacle_a", paper.OBSTACLES[0], "left"),
                          ("obstacle_b", paper.OBSTACLES[1], "right")):
        ob = obstacle_figures(flown[key], at)
        ok = ob["side"] == side and ob["clearance_m"] >= paper.R_OB and ob["arrival_error_m"] <= 0.05
        out.append(Row(f"obstacle at {list(at[:2])} (Fig. 8)",
                       f"passed on the {side}, never inside r_ob; reaches the destination",
                       f"r_ob = {paper.R_OB} m; arrives within 5 cm",
                       f"passed on the {ob['side']}, clearance {ob['clearance_m']:.3f} m, "
                       f"arrival error {ob['arrival_error_m'] * 1e3:.0f} mm", ok, ob))
        e_ff, e_pd = flow_path_rms(flown[key]), flow_path_rms(flown[key + "_pd"])
        out.append(Row(f"ablation: obstacle at {list(at[:2])} without feed-forward", "",
                       f"deviation from the vector flow path: ratio > {RATIO:g}",
                       f"{e_ff * 1e3:.1f} mm with, {e_pd * 1e3:.1f} mm without: ratio {e_pd / e_ff:.1f}",
                       e_pd / e_ff > RATIO, {"flow_path_rms_m": e_ff, "flow_path_rms_pd_m": e_pd}))
    sweep = []
    for s in speeds:
        f = flown[f"sweep_{s:.2f}"]
        fig = limit_cycle_figures(f)
        sweep.append((s, fig["radial_rms_m"], fig["radial_max_m"], f.saturated, bool(f.failsafes)))
    inside = [(e, m) for s, e, m, sat, fs in sweep if s <= 0.9 * s_max]
    beyond = [(e, sat, fs) for s, e, m, sat, fs in sweep if s >= 1.15 * s_max]
    good = bool(inside) and all(e <= SWEEP_RMS and m <= SWEEP_MAX for e, m in inside)
    worst = max((e for e, _ in inside), default=math.nan)
    degraded = all((not math.isfinite(e)) or e > 3 * worst or sat > 0.05 or fs
                   for e, sat, fs in beyond) and bool(beyond)
    out.append(Row("speed sweep (certified max "
                   f"{s_max:.2f} m/s)", "",
                   f"tracks (radial RMS <= {SWEEP_RMS * 100:.0f} cm, max <= "
                   f"{SWEEP_MAX * 100:.0f} cm) up to 0.9x the certified speed; degrades "
                   "(saturation, >3x error or failsafe) beyond 1.15x",
                   "; ".join(f"{s:.2f} m/s: RMS {e * 1e3:.0f} mm, max {m * 1e3:.0f} mm, "
                             f"{sat * 100:.0f}% saturated" + (" (failsafe)" if fs else "")
                             for s, e, m, sat, fs in sweep),
                   good and degraded,
                   {"certified_max_speed": s_max,
                    "sweep": [{"speed": s, "radial_rms_m": e, "radial_max_m": m, "saturated": sat,
                               "failsafe": fs} for s, e, m, sat, fs in sweep]}))
    return out


PREAMBLE = f"""\
# flatfield reproduce: the paper's simulations, in lockstep

The paper (Zhou & Schwager, ICRA 2014) shows its simulations as figures only, with no
error figure, time or threshold. *paper* is the outcome its figures show, checked as
stated; every number in *goal* is this project's own (r_ob too: the paper names it
without a value). Rows with no *paper* entry are this project's own runs.

Tracking figures (limit cycle, its ablations, the speed sweep) are taken over a window
fixed before the flight: from FOLLOW + {SETTLE_S:g} s (the entry's transient) to the end
of the field, on the plant's ground truth. *converged* is the time after FOLLOW from
which radial and altitude errors stay within {ON_CYCLE_M * 100:g} cm; it is reported
beside the figures and never chooses their window.

"""


def markdown(table: list[Row]) -> str:
    lines = ["| scenario | paper | goal | measured | result |", "|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r.name} | {r.paper or '-'} | {r.goal} | {r.measured} | "
                     f"{'PASS' if r.passed else 'FAIL'} |")
    return PREAMBLE + "\n".join(lines) + "\n"


# -- figures ----------------------------------------------------------------------------
def figures(out: Path, flown: dict[str, Flown], s_max: float, speeds) -> list[Path]:
    from companion.lab.plots import pyplot, top_view, trajectory_3d
    from fields.plot import flow_figure

    plt = pyplot()
    written = []

    def save(fig, name):
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    save(flow_figure(fields.from_spec(paper.unit_limit_cycle()), circle=(0.0, 0.0, 1.0),
                     title="Fig. 3: limit-cycle field, eq. (12)"), "fig3_flow_derivatives.png")

    f, fp = flown["limit_cycle"], flown["limit_cycle_pd"]
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    a = np.linspace(0, 2 * np.pi, 200)
    c = paper.CENTRE
    circle = np.stack([c[0] + np.cos(a), c[1] + np.sin(a), np.full_like(a, c[2])], axis=1)
    trajectory_3d(ax, f.position, f.q, f.t, every=1.0, reference=circle,
                  reference_label="limit cycle")
    ax.set_title("Fig. 4: limit cycle, from [0.5, 0.5, -0.5]")
    ax2 = fig.add_subplot(1, 2, 2)
    for fl, label in ((f, "flatness feed-forward"),
                      (flown["limit_cycle_acc"], "acceleration feed-forward only (ablation)"),
                      (fp, "PD only (ablation)")):
        rad, _ = _radial(fl)
        ax2.plot(fl.t - fl.t_follow, rad * 1e3, label=label, lw=1.0)
    ax2.set_xlim(left=0)
    ax2.set_ylim(-150, 150)
    ax2.set_xlabel("time since field entry, s")
    ax2.set_ylabel("radial error, mm")
    ax2.grid(True, alpha=0.3)
    ax2.legend()
    fig.tight_layout()
    save(fig, "fig4_limit_cycle.png")

    f = flown["log_spiral"]
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    i0 = int(np.argmax(f.follow))
    d0 = f.position[i0, :2] - np.array(c[:2])
    th0 = math.atan2(d0[1], d0[0])
    th = th0 + np.linspace(0, 25, 2000)
    r = np.hypot(*d0) * np.exp(-0.2 * (th - th0))
    spiral = np.stack([c[0] + r * np.cos(th), c[1] + r * np.sin(th), np.full_like(th, c[2])], axis=1)
    trajectory_3d(ax, f.position, f.q, f.t, every=1.0, reference=spiral,
                  reference_label="log spiral r = a e^(-0.2 theta)")
    ax.set_title("Fig. 6: log spiral, from [0.9, 0, -0.5]")
    ax2 = fig.add_subplot(1, 2, 2)
    top_view(ax2, spiral, label="analytic spiral", style="g--")
    top_view(ax2, f.position, label="flown (truth)")
    ax2.legend()
    fig.tight_layout()
    save(fig, "fig6_log_spiral.png")

    fig = plt.figure(figsize=(12, 5))
    for k, (key, at) in enumerate((("obstacle_a", paper.OBSTACLES[0]),
                                   ("obstacle_b", paper.OBSTACLES[1]))):
        f = flown[key]
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        i0 = int(np.argmax(f.follow))
        path = integral_curve(fields.from_spec(f.flight.spec), f.position[i0], f.t[-1] - f.t[i0])
        trajectory_3d(ax, f.position, f.q, f.t, every=1.5, reference=path)
        zz = np.linspace(0, 1.0, 2)
        aa = np.linspace(0, 2 * np.pi, 40)
        A, Z = np.meshgrid(aa, zz)
        ax.plot_surface(at[0] + paper.R_OB * np.cos(A), at[1] + paper.R_OB * np.sin(A), Z,
                        color="k", alpha=0.4)
        ax.scatter(*paper.DESTINATION[:2], -paper.DESTINATION[2], marker="*", s=80, c="g")
        ax.set_title(f"Fig. 8({'ab'[k]}): obstacle at {list(at)}")
    fig.tight_layout()
    save(fig, "fig8_obstacle.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    errs = [limit_cycle_figures(flown[f"sweep_{s:.2f}"])["radial_rms_m"] * 1e3 for s in speeds]
    ax.semilogy(speeds, errs, "o-", label=f"radial RMS, FOLLOW + {SETTLE_S:g} s to the end (truth)")
    ax.axvline(s_max, color="r", ls="--", label=f"certified max {s_max:.2f} m/s")
    ax.set_xlabel("limit-cycle speed, m/s")
    ax.set_ylabel("radial RMS error, mm")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title("Speed sweep: where tracking degrades")
    fig.tight_layout()
    save(fig, "speed_sweep.png")
    return written


def run(out: Path, seed: int = 0, jobs: int = 2, log=print) -> list[Row]:
    """Fly every scenario, write figures, results.md and results.json to ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    s_max = certified_speed(paper.limit_cycle(1.0), limits_of(config_from_dict({})))
    speeds = sorted({0.5, 1.0, 1.4, round(0.9 * s_max, 2), round(1.2 * s_max, 2),
                     round(1.4 * s_max, 2)})
    todo = flights(seed, speeds)
    log(f"flying {len(todo)} lockstep scenarios ({jobs} worker(s)); certified limit-cycle "
        f"speed {s_max:.2f} m/s")
    flown: dict[str, Flown] = {}
    with worker_pool(max(1, jobs)) as pool:  # the workers end with this process
        for f in pool.imap(fly, todo):
            flown[f.flight.name] = f
            log(f"  {f.flight.name:18s} {f.wall:5.1f} s" + (f"  failsafes: {f.failsafes}" if f.failsafes else ""))
    table = rows(flown, s_max, speeds)
    paths = figures(out, flown, s_max, speeds)
    (out / "results.md").write_text(markdown(table))
    (out / "results.json").write_text(json.dumps(
        {"seed": seed, "certified_max_speed": s_max, "wall_s": time.perf_counter() - t0,
         "rows": [r.to_dict() for r in table]}, indent=2, default=float))
    log(markdown(table))
    log("wrote " + ", ".join(p.name for p in paths) + ", results.md, results.json in " + str(out))
    return table
