"""`flatfield router`: the fleet's zenoh router, run by the zenoh library in router mode.

Endpoints come from ``--listen``/``--connect`` or a zenoh JSON5 ``--config`` file. With
``--users FILE`` (lines of ``user:password``) every session must authenticate, and the
access control of :func:`companion.adapters.zenoh_session.router_acl` applies: ``--ground USER``
may push fields and commands, ``--vehicle ID[=USER]`` may publish only its own state.
Runs until SIGINT or SIGTERM, then closes the session and exits 0.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append",
                        help="endpoint(s) to listen on, comma-separated or repeated "
                             "(default tcp/0.0.0.0:7447 unless --config sets them)")
    parser.add_argument("--connect", action="append", default=[],
                        help="other routers to connect to")
    parser.add_argument("--config", help="zenoh JSON5 config file as the base")
    parser.add_argument("--users", help="usrpwd dictionary file (user:password lines)")
    parser.add_argument("--ground", action="append", default=[], metavar="USER",
                        help="a ground-station user (repeat for more)")
    parser.add_argument("--vehicle", action="append", default=[], metavar="ID[=USER]",
                        help="a vehicle and its user (default user: the id)")
    parser.add_argument("--tls-root-ca")
    parser.add_argument("--tls-cert", help="router certificate for tls/ endpoints")
    parser.add_argument("--tls-key", help="router private key for tls/ endpoints")
    parser.add_argument("--print-config", action="store_true",
                        help="print the generated zenoh config as JSON and exit")


def _split(values) -> list[str]:
    return [e for v in values or () for e in v.split(",") if e.strip()]


def build(args: argparse.Namespace) -> dict:
    from companion.adapters.zenoh_session import router_config

    vehicles = dict(v.split("=", 1) if "=" in v else (v, v) for v in args.vehicle)
    return router_config(_split(args.listen) or ["tcp/0.0.0.0:7447"], connect=_split(args.connect),
                         dictionary_file=args.users or "", ground_users=args.ground,
                         vehicles=vehicles, tls_root_ca=args.tls_root_ca or "",
                         tls_certificate=args.tls_cert or "",
                         tls_private_key=args.tls_key or "")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from companion.adapters.zenoh_session import ZenohSetupError, to_zenoh

    try:
        generated = build(args)
    except ZenohSetupError as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    if args.config:
        try:
            conf = zenoh.Config.from_file(args.config)
            # The file is the base; only what was asked for on the command line overrides it.
            overrides = {"mode": "router"}
            if args.listen:
                overrides["listen"] = generated["listen"]
            if args.connect:
                overrides["connect"] = generated["connect"]
            for k in ("transport", "access_control"):
                if k in generated:
                    overrides[k] = generated[k]
            for k, v in overrides.items():
                conf.insert_json5(k, json.dumps(v))
        except Exception as exc:
            print(f"router: {args.config}: {exc}".splitlines()[0], file=sys.stderr)
            return 2
    else:
        conf = to_zenoh(generated)
    if args.print_config:
        print(str(conf) if args.config else json.dumps(generated, indent=2))
        return 0
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        print(f"router: cannot start: {exc}".splitlines()[0], file=sys.stderr)
        return 1
    try:
        listen = conf.get_json("listen/endpoints")
        print(f"router {session.zid()} listening on {listen}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    print("router stopped", flush=True)
    return 0
