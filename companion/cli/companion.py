"""`flatfield companion --config FILE`: run the flight service for one vehicle."""
from __future__ import annotations

import asyncio
import logging
import logging.handlers
import queue
import signal
import sys


def add_arguments(parser) -> None:
    parser.add_argument("--config", metavar="FILE",
                        help="TOML configuration (default: the embedded defaults)")
    parser.add_argument("--print-config", action="store_true",
                        help="print every key with its unit, meaning and value, and exit")
    parser.add_argument("--check-config", action="store_true",
                        help="load and check the configuration, then exit (0 if valid)")


def run(args) -> int:
    from companion.config import ConfigError, describe, load_config
    from companion.service import run_service

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"flatfield companion: config: {exc}", file=sys.stderr)
        return 78
    if args.print_config:
        print(describe(cfg))
        return 0
    if args.check_config:
        print(f"{args.config or 'embedded defaults'}: valid")
        return 0
    # Records are queued by the caller and written to stderr (a file, or the pipe to
    # journald) by a thread of their own: a write may block behind the disk's writeback
    # or a full pipe, and on the control loop that is a stall (measured on a busy
    # machine: 211 ms inside one warning, a coasting failsafe).
    records: queue.SimpleQueue = queue.SimpleQueue()
    out = logging.StreamHandler(sys.stderr)
    out.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    writer = logging.handlers.QueueListener(records, out)
    root = logging.getLogger()
    root.setLevel(cfg.log.level.upper())
    root.addHandler(logging.handlers.QueueHandler(records))
    writer.start()
    try:
        return run_service(_main(cfg))
    finally:
        writer.stop()  # writes what is queued


async def _main(cfg) -> int:
    from companion.adapters.notify import Notifier
    from companion.service import CompanionService

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    service = CompanionService(cfg, notifier=Notifier.from_env())
    return await service.run(stop)
