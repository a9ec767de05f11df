"""The `flatfield` command: one entry point, a subcommand per concern.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their subcommand runs, so
``flatfield field check`` does not pay for MAVLink or zenoh imports.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Modules outside companion (the plant) keep their own
# CLI so that they stay independent of the companion package.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "field": ("companion.cli.field", "check, plot and inspect vector-field specs"),
    "bench": ("companion.cli.bench", "benchmarks that print figures (fields, plant, ...)"),
    "plant": ("sitl_plant.cli", "run the bundled emulated vehicle(s) and mocap"),
    "log": ("companion.cli.log", "summarize or plot a recorded flight"),
    "command": ("companion.cli.command", "send arm, takeoff, follow, hold or land to a vehicle"),
    "fleet": ("companion.cli.fleet", "watch every vehicle (table) or plot their tracks"),
    "router": ("companion.cli.router", "run a zenoh router for a fleet (zenoh's own router)"),
    "demo": ("companion.cli.demo", "a demo flight on the bundled plant, with plots and a summary"),
    "sitl": ("companion.cli.sitl", "a flight on a real autopilot's SITL (PX4 SIH, ArduCopter)"),
    "companion": ("companion.cli.companion", "run the flight service for one vehicle"),
    "reproduce": ("companion.cli.reproduce", "the paper's simulations in lockstep: figures and a table"),
    "fuzz": ("companion.cli.fuzz", "bounded fuzzing of every input surface (NatNet, MAVLink, fields, config, zenoh)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flatfield", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text)
        sp.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(sp)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Build only the parser of the chosen subcommand: keeps start-up fast and isolates a
    # broken optional module from the others.
    if argv and argv[0] in SUBCOMMANDS:
        module_name, help_text = SUBCOMMANDS[argv[0]]
        parser = argparse.ArgumentParser(prog=f"flatfield {argv[0]}", description=help_text)
        module = importlib.import_module(module_name)
        module.add_arguments(parser)
        args = parser.parse_args(argv[1:])
        try:
            return int(module.run(args) or 0)
        except KeyboardInterrupt as exc:
            from companion.lab.processes import Stopped  # only a harness raises it

            if not isinstance(exc, Stopped):
                raise
            # The harness has stopped what it started; it ends as a signal's end reads.
            print(f"flatfield {argv[0]}: stopped by {exc}", file=sys.stderr)
            return exc.exit_code
    build_parser().parse_args(argv)  # prints usage / help and exits
    return 2


if __name__ == "__main__":
    sys.exit(main())
