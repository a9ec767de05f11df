"""`flatfield bench TARGET [--json]`: measure this machine and print the figures.

A target is a module with ``measure(quick: bool, **options) -> dict`` (the figures,
JSON-ready) and ``format_table(figures: dict) -> str`` (the human-readable table).
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import json

TARGETS = {  # name -> (module, options for its measure())
    "fields": ("fields.benchmark", {}),
    "plant": ("sitl_plant.bench", {}),
    "tick": ("companion.lab.bench", {"what": "tick"}),
    "loop": ("companion.lab.bench", {"what": "loop"}),
    "cpu": ("companion.lab.bench", {"what": "cpu"}),
    "fleet": ("companion.lab.bench", {"what": "fleet"}),
    "floor": ("companion.lab.floor", {}),
    "soak": ("companion.lab.bench", {"what": "soak"}),
    "soak-realtime": ("companion.lab.bench", {"what": "soak_realtime"}),
    "robustness": ("companion.lab.robustness", {}),
    "sitl": ("companion.lab.sitl_bench", {}),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", choices=sorted(TARGETS), help="what to measure")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true",
                        help="fewer repetitions (a smoke run; figures are noisier)")
    parser.add_argument("--vehicles", type=int, metavar="N",
                        help="robustness: random vehicles per autopilot profile (default 50)")
    parser.add_argument("--seed", type=int, metavar="S",
                        help="robustness: seed of the vehicles drawn (default 0)")
    sitl = parser.add_argument_group("sitl")
    sitl.add_argument("--autopilot", choices=("px4", "ardupilot"), help="sitl: which SITL")
    sitl.add_argument("--binary", metavar="PATH", help="sitl: the SITL executable")
    sitl.add_argument("--param", action="append", metavar="NAME[+NAME]=V1[,V2]",
                      help="sitl: a tuning swept, one flight per value (repeatable)")
    sitl.add_argument("--flights", type=int, metavar="N", help="sitl: flights per tuning (default 1)")
    sitl.add_argument("--busy", type=int, metavar="K",
                      help="sitl: of them, the last K with one core kept busy (default 0)")
    sitl.add_argument("--form", choices=("attitude", "rates"), help="sitl: setpoint form")
    sitl.add_argument("--seconds", type=float, help="sitl: of field following per flight (60)")
    sitl.add_argument("--out", metavar="DIR", help="sitl: where the flights go (sitl-bench)")


def run(args: argparse.Namespace) -> int:
    name, options = TARGETS[args.target]
    module = importlib.import_module(name)
    options = dict(options)
    params = inspect.signature(module.measure).parameters
    any_keyword = any(p.kind is p.VAR_KEYWORD for p in params.values())
    for opt in ("vehicles", "seed", "autopilot", "binary", "param", "flights", "busy", "form",
                "seconds", "out"):
        value = getattr(args, opt, None)
        if value is None:
            continue
        if opt not in params and not any_keyword:
            print(f"flatfield bench {args.target}: --{opt} does not apply to this target")
            return 2
        options[opt] = value
    figures = module.measure(quick=args.quick, **options)
    print(json.dumps(figures, indent=2) if args.json else module.format_table(figures))
    return 0
