"""The paper's fields (Zhou & Schwager 2014), as specs in this project's conventions.

NED metres: the paper flies at altitude 0.5 m, i.e. z = -0.5; every field is translated
to the centre [0.9, 1.5, -0.5] as in Figs. 4-8 and held at that altitude by an
``altitude_hold`` term (the paper's 2-D fields have vz = 0).
"""
from __future__ import annotations

import numpy as np

CENTRE = (0.9, 1.5, -0.5)
RADIUS = 1.0  # m: the limit cycle's circle (eq. 12's unit circle)
ALTITUDE_HOLD = {"type": "altitude_hold", "z": CENTRE[2], "gain": 1.5}


def limit_cycle(speed: float = 1.4) -> dict:
    """Eq. (12) translated to CENTRE: the unit circle, flown at ``speed`` (hardware: 1.4 m/s)."""
    return {"type": "sum", "terms": [
        {"type": "limit_cycle", "center": list(CENTRE), "radius": RADIUS, "speed": speed,
         "gain": 0.5, "direction": 1},
        ALTITUDE_HOLD]}


def radial_error(position) -> np.ndarray:
    """Horizontal distance (m) of NED positions (..., 3) from the limit cycle's circle
    (RADIUS about CENTRE): positive outside, negative inside."""
    p = np.asarray(position, dtype=float)
    return np.hypot(p[..., 0] - CENTRE[0], p[..., 1] - CENTRE[1]) - RADIUS


def log_spiral(b: float = 0.2, rate: float = 1.0) -> dict:
    """Eq. (13): log-spiral field with b = 0.2 around CENTRE, spiralling in."""
    return {"type": "sum", "terms": [
        {"type": "log_spiral", "center": list(CENTRE), "b": b, "rate": rate, "direction": 1},
        ALTITUDE_HOLD]}


# Obstacle avoidance (Figs. 7-8). The paper gives the obstacle positions only; start,
# destination and Gaussian widths here are chosen so that its two outcomes hold: the
# path from START to DESTINATION runs at x = 0.8, so the obstacle at x = 0.6 is passed
# on the left and the one at x = 1.0 on the right (travel towards -y, seen from above
# with x to the right and y up, as the paper's plots).
OBSTACLE_START = (0.8, 2.0, -0.5)
DESTINATION = (0.8, 0.3, -0.5)
OBSTACLES = ((0.6, 1.2, -0.5), (1.0, 1.2, -0.5))
R_OB = 0.2  # m: the repeller's keep-out radius (r_ob)


def obstacle(at=OBSTACLES[0]) -> dict:
    """Destination attractor plus an obstacle repeller (vertical cylinders), at altitude."""
    return {"type": "sum", "terms": [
        {"type": "attractor", "at": list(DESTINATION), "amplitude": 1.2, "sigma": 0.8,
         "planar": True},
        {"type": "repeller", "at": list(at), "amplitude": 0.6, "sigma": 0.3,
         "min_distance": R_OB, "planar": True},
        ALTITUDE_HOLD]}


def unit_limit_cycle() -> dict:
    """Eq. (12) exactly (centre 0, radius 1, speed 1), for Fig. 3."""
    return {"type": "limit_cycle", "center": [0.0, 0.0], "radius": 1.0, "speed": 1.0}


EXAMPLES = {
    "limit_cycle": limit_cycle,
    "log_spiral": log_spiral,
    "unit_limit_cycle": unit_limit_cycle,
    "obstacle": obstacle,
}
