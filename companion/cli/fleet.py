"""`flatfield fleet watch|plot`: every vehicle on the zenoh network, as a table or tracks.

``watch`` redraws a terminal table (id, mode, position, speed, field version, health,
autopilot link age, time since last heard) twice a second; ``--once`` prints one table
after listening briefly and exits. ``plot`` records state messages for ``--duration``
seconds and draws the top-down tracks (north up, east right) to a PNG.

The connection options here are shared by ``flatfield field push|show`` and
``flatfield command``.
"""
from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time

from companion.config import ConfigError, ZenohConfig, load_config

EXIT_UNREACHABLE = 1
EXIT_SETUP = 2


def add_connection_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh connection")
    g.add_argument("--connect", help="comma-separated endpoints (default: the config's, "
                                     "else tcp/127.0.0.1:7447)")
    g.add_argument("--mode", choices=("client", "peer"), default="client",
                   help="zenoh session mode (default client)")
    g.add_argument("--user", help="zenoh user name (authentication)")
    g.add_argument("--password-file", help="file holding the zenoh password (mode 0600)")
    g.add_argument("--tls-root-ca", help="root CA certificate for tls/ endpoints")
    g.add_argument("--config", help="companion TOML config whose [zenoh] section is the base")


def zenoh_config(args: argparse.Namespace) -> ZenohConfig:
    """The ground station's ZenohConfig: ``--config``'s [zenoh] section (or defaults),
    overridden by the options given. Multicast scouting stays off."""
    import dataclasses

    base = load_config(args.config).zenoh if args.config else ZenohConfig()
    changes = {"mode": args.mode, "scouting": False, "listen": ""}
    changes["connect"] = args.connect or base.connect or "tcp/127.0.0.1:7447"
    for name in ("user", "password_file", "tls_root_ca"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    return dataclasses.replace(base, **changes)


def open_ground(args: argparse.Namespace):
    """A connected GroundStation, or (None, exit code) after printing why not."""
    from companion.ground.station import GroundStation
    from companion.adapters.zenoh_session import ZenohSetupError

    try:
        cfg = zenoh_config(args)
    except ConfigError as exc:
        print(f"config: {exc}", file=sys.stderr)
        return None, EXIT_SETUP
    try:
        return GroundStation(cfg), 0
    except ZenohSetupError as exc:
        print(f"zenoh: {exc}", file=sys.stderr)
        return None, EXIT_SETUP
    except Exception as exc:  # zenoh.ZError: nothing answered at the endpoints
        print(f"zenoh: cannot connect to {cfg.connect}: {exc}".splitlines()[0], file=sys.stderr)
        return None, EXIT_UNREACHABLE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    watch = sub.add_parser("watch", help="live table of every vehicle")
    watch.add_argument("--once", action="store_true", help="print one table and exit")
    watch.add_argument("--wait", type=float, default=1.5,
                       help="--once: listen this long before printing, s (default 1.5)")
    add_connection_arguments(watch)
    plot = sub.add_parser("plot", help="top-down tracks of every vehicle (PNG)")
    plot.add_argument("-o", "--out", required=True, help="PNG file to write")
    plot.add_argument("--duration", type=float, default=10.0, help="record this long, s")
    add_connection_arguments(plot)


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


async def _watch(ground, once: bool, wait: float) -> int:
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


async def _record(ground, duration: float) -> dict:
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


def run(args: argparse.Namespace) -> int:
    ground, code = open_ground(args)
    if ground is None:
        return code
    try:
        if args.action == "watch":
            try:
                return asyncio.run(_watch(ground, args.once, args.wait))
            except KeyboardInterrupt:
                return 0
        tracks = asyncio.run(_record(ground, args.duration))
        if not tracks:
            print(f"no vehicle state heard in {args.duration:g} s", file=sys.stderr)
            return 1
        plot_tracks(tracks, args.out)
        print(f"wrote {args.out}: {', '.join(f'{k} ({len(v)} samples)' for k, v in sorted(tracks.items()))}")
        return 0
    finally:
        ground.close()
