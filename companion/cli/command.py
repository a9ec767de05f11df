"""`flatfield command <id> arm|takeoff|follow|hold|land`: ask a vehicle to act, over zenoh.

Exits 0 when the vehicle accepted the command, 3 when it refused (its reason is
printed), 1 when it did not answer.
"""
from __future__ import annotations

import argparse
import sys

from companion.adapters.bridge import COMMANDS
from companion.cli.fleet import EXIT_UNREACHABLE, add_connection_arguments, open_ground

EXIT_REFUSED = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("vehicle", help="vehicle id")
    parser.add_argument("name", choices=COMMANDS, help="the command")
    parser.add_argument("--timeout", type=float, default=5.0, help="wait for the reply, s")
    add_connection_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from companion.ground.station import Unreachable

    ground, code = open_ground(args)
    if ground is None:
        return code
    with ground:
        try:
            reply = ground.command(args.vehicle, args.name, timeout=args.timeout)
        except Unreachable as exc:
            print(f"{args.vehicle}: {exc}", file=sys.stderr)
            return EXIT_UNREACHABLE
    print(f"{args.vehicle} {args.name}: {'ok' if reply.ok else 'refused'}: {reply.text}")
    return 0 if reply.ok else EXIT_REFUSED
