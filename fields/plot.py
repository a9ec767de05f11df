"""Figures of a field: velocity, acceleration, jerk and snap over a horizontal slice (the
paper's Fig. 3), as quiver plots with unit-length arrows coloured by magnitude.

Axes follow the paper's top-down view: x (north) to the right, y (east) up. Pure:
returns a matplotlib Figure; the CLI writes the PNG.
"""
from __future__ import annotations

import numpy as np

from fields.field import Field

__all__ = ["flow_figure"]

NAMES = ("velocity", "acceleration", "jerk", "snap")
UNITS = ("m/s", "m/s²", "m/s³", "m/s⁴")


def flow_figure(field: Field, lo=(-1.5, -1.5), hi=(1.5, 1.5), z: float = 0.0, n: int = 21,
                order: int = 4, title: str | None = None, circle=None):
    """Quiver plots of the first ``order`` flow derivatives on the slice z = ``z`` (NED m)
    over [lo, hi] in x-y, n x n arrows. ``circle``: (cx, cy, r) drawn for reference."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a companion computer
    import matplotlib.pyplot as plt

    xs = np.linspace(lo[0], hi[0], n)
    ys = np.linspace(lo[1], hi[1], n)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=-1)
    d = field.flow(pts, order=order)
    fig, axes = plt.subplots(1, order, figsize=(4.2 * order, 4.4), constrained_layout=True)
    axes = np.atleast_1d(axes)
    for k, ax in enumerate(axes):
        u, v = d[k, :, 0], d[k, :, 1]
        mag = np.hypot(u, v)
        scale = np.where(mag > 1e-12, mag, 1.0)
        q = ax.quiver(X, Y, (u / scale).reshape(X.shape), (v / scale).reshape(X.shape),
                      mag.reshape(X.shape), cmap="viridis", angles="xy", pivot="mid",
                      scale=n * 1.1, width=0.004)
        fig.colorbar(q, ax=ax, shrink=0.8, label=f"|{NAMES[k]}| ({UNITS[k]})")
        if circle is not None:
            t = np.linspace(0, 2 * np.pi, 200)
            ax.plot(circle[0] + circle[2] * np.cos(t), circle[1] + circle[2] * np.sin(t),
                    "r--", lw=1, label="limit cycle")
        ax.set_title(f"({'abcdefgh'[k]}) {NAMES[k].capitalize()}")
        ax.set_xlabel("x, north (m)")
        ax.set_ylabel("y, east (m)")
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    fig.suptitle(title or f"Flow derivatives at z = {z:g} m (arrows unit length, colour = magnitude)")
    return fig
