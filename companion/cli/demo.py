"""`flatfield demo`: fly the bundled plant through the paper's limit cycle and a live
field change, as real processes on loopback; plots, flight log and summary.json."""
from __future__ import annotations

from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="demo", metavar="DIR", help="output folder (default ./demo)")
    parser.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                        help="autopilot the plant emulates (default px4)")
    parser.add_argument("--field", metavar="SPEC.json", type=Path,
                        help="first field to fly (default: the paper's limit cycle)")
    parser.add_argument("--duration", type=float, default=40.0, metavar="S",
                        help="seconds of field following: 60%% limit cycle, then the spiral (default 40)")
    parser.add_argument("--headless", action="store_true",
                        help="never open a viewer for the figures")
    parser.add_argument("--seed", type=int, default=1, help="plant noise seed")


def run(args) -> int:
    from companion.lab.demo import DemoOptions, run_demo

    if args.duration <= 0:
        print("flatfield demo: --duration must be > 0")
        return 2
    summary = run_demo(DemoOptions(Path(args.out), args.autopilot, args.field, args.duration,
                                   args.headless, args.seed))
    return 0 if not summary.get("error") else 1
