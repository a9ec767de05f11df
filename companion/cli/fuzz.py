"""`flatfield fuzz [TARGET ...] --count N --seed S`: bounded fuzzing of the input surfaces.

Feeds N generated inputs to each target of :mod:`companion.lab.fuzz` (natnet, mavlink,
field, config, zenoh), prints a table per target and a summary, and exits 1 if any input
crashed or hung; the input of each crash and hang is printed (``--json``: in full) so
that it can be kept as a regression case. The same seed generates the same inputs.
"""
from __future__ import annotations

import argparse
import json
import sys

TOP = 5  # rejection kinds shown per target


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("targets", nargs="*", metavar="TARGET",
                        help="natnet, mavlink, field, config or zenoh (default: all)")
    parser.add_argument("--count", type=int, default=1000, help="generated inputs per target")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generators")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (every report, failing inputs in full)")
    parser.add_argument("--progress", action="store_true",
                        help="a line on stderr every 10,000 inputs")


def format_report(rep) -> str:
    lines = [f"{rep.target}: {rep.inputs} inputs (seed {rep.seed}) in {rep.wall_s:.1f} s, "
             f"{rep.rate:.0f} inputs/s",
             f"  accepted {rep.accepted}, rejected {rep.rejected}, crashes {rep.crashes}, "
             f"hangs {rep.hangs}, slowest input {rep.max_input_s * 1e3:.1f} ms",
             f"  rejections: {len(rep.rejections)} kinds, top {TOP}:"]
    lines += [f"    {n:>7}  {msg}" for msg, n in rep.rejections.most_common(TOP)]
    if rep.notes:
        lines.append("  accepted with a note:")
        lines += [f"    {n:>7}  {msg}" for msg, n in rep.notes.most_common()]
    if rep.crash_kinds:
        lines.append("  crash kinds:")
        lines += [f"    {n:>7}  {kind}" for kind, n in rep.crash_kinds.most_common()]
    for f in rep.findings:
        text = f.input if len(f.input) <= 400 else f"{f.input[:400]}... ({len(f.input)} characters)"
        lines += [f"  {f.kind} (input {f.index}): {f.error}", f"    input: {text}"]
    return "\n".join(lines)


def format_summary(reports) -> str:
    head = (f"{'target':<8} {'inputs':>8} {'accepted':>9} {'rejected':>9} {'kinds':>6} "
            f"{'crashes':>8} {'hangs':>6} {'max ms':>8} {'inputs/s':>9} {'wall s':>8}")
    rows = [f"{r.target:<8} {r.inputs:>8} {r.accepted:>9} {r.rejected:>9} {len(r.rejections):>6} "
            f"{r.crashes:>8} {r.hangs:>6} {r.max_input_s * 1e3:>8.1f} {r.rate:>9.0f} "
            f"{r.wall_s:>8.1f}" for r in reports]
    return "\n".join([head, *rows])


def run(args: argparse.Namespace) -> int:
    from companion.lab import fuzz  # pymavlink, zenoh bridge, fields: only when fuzzing

    names = args.targets or list(fuzz.TARGETS)
    unknown = [n for n in names if n not in fuzz.TARGETS]
    if unknown:
        print(f"flatfield fuzz: unknown target {unknown[0]!r} (one of {', '.join(fuzz.TARGETS)})",
              file=sys.stderr)
        return 2

    def progress(rep) -> None:
        print(f"{rep.target}: {rep.inputs} inputs, {rep.crashes} crashes, {rep.hangs} hangs, "
              f"{rep.wall_s:.0f} s", file=sys.stderr, flush=True)

    reports = []
    for name in names:
        rep = fuzz.run(name, args.count, args.seed, progress=progress if args.progress else None)
        reports.append(rep)
        if not args.json:
            print(format_report(rep), end="\n\n", flush=True)
    if args.json:
        print(json.dumps({"count": args.count, "seed": args.seed,
                          "reports": [r.to_dict() for r in reports]}, indent=2))
    else:
        print(format_summary(reports))
    return 0 if all(r.ok for r in reports) else 1
