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
import sys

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


def run(args: argparse.Namespace) -> int:
    from companion.ground.fleet import plot_tracks, record, watch

    ground, code = open_ground(args)
    if ground is None:
        return code
    try:
        if args.action == "watch":
            try:
                return asyncio.run(watch(ground, args.once, args.wait))
            except KeyboardInterrupt:
                return 0
        tracks = asyncio.run(record(ground, args.duration))
        if not tracks:
            print(f"no vehicle state heard in {args.duration:g} s", file=sys.stderr)
            return 1
        plot_tracks(tracks, args.out)
        print(f"wrote {args.out}: {', '.join(f'{k} ({len(v)} samples)' for k, v in sorted(tracks.items()))}")
        return 0
    finally:
        ground.close()
