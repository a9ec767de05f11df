"""The paper's fields (Zhou & Schwager 2014), as specs in this project's conventions.

NED metres: the paper flies at altitude 0.5 m, i.e. z = -0.5; every field is translated
to the centre [0.9, 1.5, -0.5] as in Figs. 4-8 and held at that altitude by an
``altitude_hold`` term (the paper's 2-D fields have vz = 0).
"""
from __future__ import annotations

CENTRE = (0.9, 1.5, -0.5)
ALTITUDE_HOLD = {"type": "altitude_hold", "z": CENTRE[2], "gain": 1.5}


def limit_cycle(speed: float = 1.4) -> dict:
    """Eq. (12) translated to CENTRE: the unit circle, flown at ``speed`` (hardware: 1.4 m/s)."""
    return {"type": "sum", "terms": [
        {"type": "limit_cycle", "center": list(CENTRE), "radius": 1.0, "speed": speed,
         "gain": 0.5, "direction": 1},
        ALTITUDE_HOLD]}


def log_spiral(b: float = 0.2, rate: float = 1.0) -> dict:
    """Eq. (13): log-spiral field with b = 0.2 around CENTRE, spiralling in."""
    return {"type": "sum", "terms": [
        {"type": "log_spiral", "center": list(CENTRE), "b": b, "rate": rate, "direction": 1},
        ALTITUDE_HOLD]}


def unit_limit_cycle() -> dict:
    """Eq. (12) exactly (centre 0, radius 1, speed 1), for Fig. 3."""
    return {"type": "limit_cycle", "center": [0.0, 0.0], "radius": 1.0, "speed": 1.0}


EXAMPLES = {
    "limit_cycle": limit_cycle,
    "log_spiral": log_spiral,
    "unit_limit_cycle": unit_limit_cycle,
}
