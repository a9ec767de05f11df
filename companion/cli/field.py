"""`flatfield field check|plot|example|push|show`: inspect a field spec, send it to a vehicle.

SPEC is a JSON file, or the name of a bundled example (``flatfield field example``
lists them), so a new user can try the paper's fields with no files at hand.
``push`` sends SPEC to a vehicle over zenoh, which certifies it and answers: exit 0
accepted, 3 rejected (the reason is printed), 1 no answer. ``show`` prints the field a
vehicle flies.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from fields import SpecError, from_spec
from fields.paper import EXAMPLES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    check = sub.add_parser("check", help="validate and certify a spec against vehicle limits")
    check.add_argument("spec", help="JSON file or bundled example name")
    check.add_argument("--box", nargs=6, type=float, metavar=("XLO", "YLO", "ZLO", "XHI", "YHI", "ZHI"),
                       help="region to certify, NED m (default: 1.2 m around the field centre, 0.2 m vertically)")
    check.add_argument("--step", type=float, default=0.1, help="grid step, m (default 0.1)")
    check.add_argument("--yaw", choices=("fixed", "velocity"), default="fixed")
    check.add_argument("--mass", type=float, help="vehicle mass, kg")
    check.add_argument("--json", action="store_true", help="print the certificate as JSON")
    plot = sub.add_parser("plot", help="quiver plots of velocity, acceleration, jerk, snap (PNG)")
    plot.add_argument("spec", help="JSON file or bundled example name")
    plot.add_argument("-o", "--out", required=True, help="PNG file to write")
    plot.add_argument("--lo", nargs=2, type=float, metavar=("X", "Y"))
    plot.add_argument("--hi", nargs=2, type=float, metavar=("X", "Y"))
    plot.add_argument("--z", type=float, help="slice height, NED m")
    plot.add_argument("-n", type=int, default=21, help="arrows per axis")
    ex = sub.add_parser("example", help="list bundled examples, or print one as JSON")
    ex.add_argument("name", nargs="?", choices=sorted(EXAMPLES))
    from companion.cli.fleet import add_connection_arguments

    push = sub.add_parser("push", help="send a spec to a vehicle, which certifies it and answers")
    push.add_argument("vehicle", help="vehicle id")
    push.add_argument("spec", help="JSON file or bundled example name")
    push.add_argument("--yaw", choices=("fixed", "velocity"), help="yaw mode (default: the vehicle's)")
    push.add_argument("--region", nargs=6, type=float, metavar=("XLO", "YLO", "ZLO", "XHI", "YHI", "ZHI"),
                      help="certification region, NED m (default: the vehicle's geofence less margin)")
    push.add_argument("--timeout", type=float, default=10.0, help="wait for the answer, s")
    add_connection_arguments(push)
    show = sub.add_parser("show", help="print the field a vehicle flies, and its version")
    show.add_argument("vehicle", help="vehicle id")
    show.add_argument("--timeout", type=float, default=5.0, help="wait for the answer, s")
    add_connection_arguments(show)


def load_spec(arg: str) -> dict:
    """A spec from a JSON file, or a bundled example by name."""
    path = Path(arg)
    if path.exists():
        try:
            return json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SpecError("", f"{arg}: not readable as JSON: {exc}") from None
    if arg in EXAMPLES:
        return EXAMPLES[arg]()
    raise SpecError("", f"{arg}: no such file, and not an example ({', '.join(EXAMPLES)})")


def _centre(spec: dict) -> tuple[float, float, float]:
    """Where a field is about: the first centre/at/offset found, else the origin."""
    stack = [spec]
    while stack:
        node = stack.pop(0)
        if isinstance(node, dict):
            for key in ("center", "at", "offset"):
                v = node.get(key)
                if isinstance(v, list) and len(v) >= 2:
                    return (float(v[0]), float(v[1]), float(v[2]) if len(v) > 2 else 0.0)
            stack.extend(v for v in node.values() if isinstance(v, (dict, list)))
        elif isinstance(node, list):
            stack.extend(node)
    return (0.0, 0.0, 0.0)


def _remote(args: argparse.Namespace) -> int:
    """push / show: talk to the vehicle over zenoh."""
    from companion.cli.fleet import EXIT_SETUP, EXIT_UNREACHABLE, open_ground
    from companion.ground.station import Unreachable

    spec = None
    if args.action == "push":
        try:
            spec = load_spec(args.spec)  # sent as is: the vehicle is the one that judges it
        except SpecError as exc:
            print(f"field push: {exc}", file=sys.stderr)
            return EXIT_SETUP
    ground, code = open_ground(args)
    if ground is None:
        return code
    with ground:
        try:
            if args.action == "show":
                active = ground.show_field(args.vehicle, timeout=args.timeout)
                print(f"{args.vehicle}: field v{active.version}"
                      + (f", yaw {active.yaw}" if active.yaw else ""))
                print(json.dumps(active.spec, indent=2))
                return 0
            region = (tuple(args.region[:3]), tuple(args.region[3:])) if args.region else None
            decision = ground.push_field(args.vehicle, spec, yaw=args.yaw, region=region,
                                         timeout=args.timeout)
        except Unreachable as exc:
            print(f"{args.vehicle}: {exc}", file=sys.stderr)
            return EXIT_UNREACHABLE
    print(f"{args.vehicle}: {decision.summary()}")
    return 0 if decision.accepted else 3


def run(args: argparse.Namespace) -> int:
    if args.action in ("push", "show"):
        return _remote(args)
    if args.action == "example":
        if args.name is None:
            print("\n".join(sorted(EXAMPLES)))
        else:
            print(json.dumps(EXAMPLES[args.name](), indent=2))
        return 0
    try:
        spec = load_spec(args.spec)
        field = from_spec(spec)
    except SpecError as exc:
        print(f"field rejected: {exc}", file=sys.stderr)
        return 1
    c = _centre(spec)
    if args.action == "plot":
        from fields.plot import flow_figure

        lo = args.lo or (c[0] - 1.6, c[1] - 1.6)
        hi = args.hi or (c[0] + 1.6, c[1] + 1.6)
        fig = flow_figure(field, lo, hi, c[2] if args.z is None else args.z, n=args.n,
                          title=f"{args.spec}: flow derivatives at z = "
                                f"{c[2] if args.z is None else args.z:g} m (NED)")
        fig.savefig(args.out, dpi=110)
        print(f"wrote {args.out}")
        return 0
    from fields.certification import Box, Limits, certify
    from fields.flatness import YawMode

    box = Box(tuple(args.box[:3]), tuple(args.box[3:]), args.step) if args.box else Box(
        (c[0] - 1.2, c[1] - 1.2, c[2] - 0.2), (c[0] + 1.2, c[1] + 1.2, c[2] + 0.2), args.step)
    limits = Limits(mass=args.mass) if args.mass else Limits()
    cert = certify(field, box, limits, YawMode(args.yaw))
    if args.json:
        out = cert.to_dict()
        out["max_speed_scale"] = out["max_speed_scale"] if math.isfinite(
            out["max_speed_scale"]) else None
        print(json.dumps(out, indent=2))
    else:
        fmt = lambda v: "[" + ", ".join(f"{c:.2f}" for c in v) + "]"  # noqa: E731
        print(f"box {fmt(box.lo)} .. {fmt(box.hi)} (NED m), yaw {args.yaw}")
        print(cert.summary())
    return 0 if cert.feasible else 3
