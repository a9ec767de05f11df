"""The fleet seen from a ground station: the live table of every vehicle's state and
their recorded tracks (top-down, NED x north / y east, m), over a GroundStation."""
from __future__ import annotations

import asyncio
import math
import sys
import time

__all__ = ["format_table", "watch", "record", "plot_tracks"]


def format_table(latest: dict, now: float, gone: set[str] = frozenset()) -> str:
    """The fleet table. ``latest``: id -> (VehicleState, monotonic time heard);
    ``gone``: ids whose liveliness token has vanished."""
    head = (f"{'id':<10} {'mode':<10} {'x':>7} {'y':>7} {'z':>7} {'speed':>6} {'field':>5} "
            f"{'health':<9} {'ap link':>7} {'heard':>6}")
    lines = [head, "-" * len(head)]
    for vid in sorted(latest):
        st, t = latest[vid]
        link = "never" if math.isinf(st.link_age) else f"{st.link_age:.1f}s"
        heard = "gone" if vid in gone else f"{now - t:.1f}s"
        x, y, z = st.position
        lines.append(f"{vid:<10.10} {st.mode:<10.10} {x:7.2f} {y:7.2f} {z:7.2f} "
                     f"{st.speed:6.2f} {'v' + str(st.field_version):>5} {st.health:<9.9} "
                     f"{link:>7} {heard:>6}")
    if not latest:
        lines.append("(no vehicle heard)")
    return "\n".join(lines)


async def _collect(ground, latest: dict, tracks: dict | None, stop: asyncio.Event) -> None:
    async for st in ground.watch():
        latest[st.vehicle_id] = (st, time.monotonic())
        if tracks is not None:
            tracks.setdefault(st.vehicle_id, []).append(st.position)
        if stop.is_set():
            return


async def watch(ground, once: bool, wait: float) -> int:
    latest: dict = {}
    gone: set[str] = set()
    loop = asyncio.get_running_loop()

    def on_alive(vid: str, alive: bool) -> None:  # zenoh thread
        loop.call_soon_threadsafe(gone.discard if alive else gone.add, vid)

    alive_sub = ground.subscribe_alive(on_alive)
    stop = asyncio.Event()
    task = asyncio.create_task(_collect(ground, latest, None, stop))
    try:
        if once:
            await asyncio.sleep(wait)
            print(format_table(latest, time.monotonic(), gone))
            return 0 if latest else 1
        while True:
            sys.stdout.write("\x1b[H\x1b[2J" + format_table(latest, time.monotonic(), gone)
                             + "\n(ctrl-c to quit)\n")
            sys.stdout.flush()
            await asyncio.sleep(0.5)
    finally:
        task.cancel()
        alive_sub.undeclare()


async def record(ground, duration: float) -> dict:
    tracks: dict = {}
    task = asyncio.create_task(_collect(ground, {}, tracks, asyncio.Event()))
    await asyncio.sleep(duration)
    task.cancel()
    return tracks


def plot_tracks(tracks: dict, out: str) -> None:
    """Top-down tracks (north up, east right; NED x, y in m) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    for vid in sorted(tracks):
        pts = tracks[vid]
        east, north = [p[1] for p in pts], [p[0] for p in pts]
        (line,) = ax.plot(east, north, label=f"{vid} ({len(pts)} samples)")
        ax.plot(east[-1], north[-1], "o", color=line.get_color())
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title("fleet tracks (top-down, NED); dot: last position")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
