"""Figures of flown trajectories, in the paper's layout (Figs. 4, 6, 8).

Positions are NED metres; the plots show x and y as flown and the altitude as -z (as
the paper labels it). The vehicle is drawn at intervals as an X of two arms with its
thrust axis, from the attitude [w, x, y, z] body-to-NED, so roll and pitch can be seen.
Files only (Agg backend): a companion computer has no display.
"""
from __future__ import annotations

import numpy as np

from fields.rotation import quat_to_matrix

__all__ = ["pyplot", "trajectory_3d", "top_view", "error_figure"]

ARM = 0.12  # m: half-diagonal drawn for the vehicle (exaggerated for visibility)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _up(p: np.ndarray) -> np.ndarray:
    """NED points -> plot coordinates (x, y, altitude = -z)."""
    p = np.asarray(p, dtype=float)
    return np.stack([p[..., 0], p[..., 1], -p[..., 2]], axis=-1)


def _draw_vehicle(ax, position, q, colour="k") -> None:
    R = quat_to_matrix(np.asarray(q, dtype=float))
    c = np.asarray(position, dtype=float)
    for a in (np.array([1.0, 1.0, 0.0]), np.array([1.0, -1.0, 0.0])):
        arm = R @ (a / np.linalg.norm(a)) * ARM
        seg = _up(np.array([c - arm, c + arm]))
        ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], colour, lw=1.5)
    up = _up(np.array([c, c - R[:, 2] * ARM]))  # thrust axis: -b3
    ax.plot(up[:, 0], up[:, 1], up[:, 2], "r", lw=1.0)


def trajectory_3d(ax, position, q=None, t=None, every: float = 1.5, label="flown",
                  reference=None, reference_label="vector flow path") -> None:
    """A 3-D track with the vehicle drawn every ``every`` s (needs q and t)."""
    P = _up(position)
    ax.plot(P[:, 0], P[:, 1], P[:, 2], "b", lw=1.2, label=label)
    if reference is not None:
        Rf = _up(reference)
        ax.plot(Rf[:, 0], Rf[:, 1], Rf[:, 2], "g--", lw=1.0, label=reference_label)
    if q is not None and t is not None and len(t):
        for tk in np.arange(t[0], t[-1], every):
            i = int(np.searchsorted(t, tk))
            _draw_vehicle(ax, position[i], q[i])
    ax.set_xlabel("x (north), m")
    ax.set_ylabel("y (east), m")
    ax.set_zlabel("altitude = -z, m")
    ax.legend(loc="upper left", fontsize=8)


def top_view(ax, position, label="flown", style="b", **kw) -> None:
    ax.plot(position[:, 0], position[:, 1], style, lw=1.2, label=label, **kw)
    ax.set_xlabel("x (north), m")
    ax.set_ylabel("y (east), m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def error_figure(t, series: dict, title: str, events=()):
    """Stacked time plots: ``series`` maps a y-label (with unit) to a dict of
    {legend: values}; ``events`` are (t, text) marks drawn on every axis."""
    plt = pyplot()
    fig, axes = plt.subplots(len(series), 1, figsize=(9, 2.2 * len(series)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, (ylabel, lines) in zip(axes, series.items()):
        for name, y in lines.items():
            ax.plot(t, y, lw=1.0, label=name)
        for te, text in events:
            ax.axvline(te, color="0.5", lw=0.8, ls=":")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    for te, text in events:
        axes[0].annotate(text, (te, 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                         rotation=90, va="top", ha="right")
    axes[-1].set_xlabel("time, s")
    axes[0].set_title(title)
    fig.tight_layout()
    return fig
