"""`flatfield reproduce`: the paper's simulations in lockstep, as figures and a table."""
from __future__ import annotations

import os
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="reproduce", metavar="DIR",
                        help="output folder (default ./reproduce)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                        help="flights run in parallel (default: up to 2)")


def run(args) -> int:
    from companion.lab.reproduce import run as reproduce

    table = reproduce(Path(args.out), seed=args.seed, jobs=args.jobs)
    return 0 if all(r.passed for r in table) else 1
