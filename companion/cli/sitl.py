"""`flatfield sitl`: fly the service on a real autopilot's SITL (PX4 SIH or ArduCopter),
with a mocap made from the simulator's truth; summary.json and the truth in --out."""
from __future__ import annotations

import json
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    parser.add_argument("--binary", type=Path, metavar="PATH",
                        help="the SITL executable (PX4: build/px4_sitl_default/bin/px4; "
                             "ArduPilot: build/sitl/bin/arducopter); default: the environment's "
                             "FLATFIELD_PX4_SITL / FLATFIELD_ARDUPILOT_SITL")
    parser.add_argument("--running", action="store_true",
                        help="use a SITL already running on its usual ports instead")
    parser.add_argument("--out", type=Path, default=Path("sitl-flight"), metavar="DIR")
    parser.add_argument("--seconds", type=float, default=60.0, help="of field following (default 60)")
    parser.add_argument("--form", choices=("attitude", "rates"), default="attitude",
                        help="the service's setpoint form (default attitude)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="an autopilot parameter beyond the vision ones (repeatable)")
    parser.add_argument("--mocap-latency", type=float, default=0.005, metavar="S")
    parser.add_argument("--mocap-jitter", type=float, default=0.0005, metavar="S")
    parser.add_argument("--mocap-noise", type=float, default=0.0005, metavar="M",
                        help="position noise, 1 sigma (attitude: 4 mrad per mm)")


def run(args) -> int:
    from companion.lab.processes import Children
    from companion.lab.sitl import SitlOptions, fly, mocap_options, sitl_binary, take_realtime
    from companion.lab.sitl_bench import parse_params

    binary = None
    if not args.running:
        binary = args.binary or sitl_binary(args.autopilot)
        if binary is None:
            print(f"flatfield sitl: no {args.autopilot} SITL binary: give --binary, set "
                  f"FLATFIELD_{args.autopilot.upper()}_SITL, or use --running")
            return 2
    try:
        configs = parse_params([p for p in args.param])
    except ValueError as exc:
        print(f"flatfield sitl: {exc}")
        return 2
    params = tuple(kv for c in configs[1:] for kv in c)
    mocap = mocap_options(args.mocap_latency, args.mocap_jitter, args.mocap_noise)
    take_realtime()
    with Children() as children:  # a signal: Stopped, ended by the command line as a signal's
        s = fly(SitlOptions(args.autopilot, binary, args.out, args.seconds, args.form, params,
                            mocap), children)
    keys = ("radial_rms_m", "radial_max_m", "altitude_rms_m", "altitude_max_m", "identified_lag_s",
            "failsafes", "companion_exit", "error")
    print(json.dumps({k: s.get(k) for k in keys}, indent=2, default=float))
    print(f"wrote {args.out}/summary.json, truth.npz, reports.npz, flights/")
    return 0 if not s.get("error") and s.get("companion_exit") == 0 else 1
