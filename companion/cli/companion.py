"""`flatfield companion --config FILE`: run the flight service for one vehicle."""
from __future__ import annotations

import asyncio
import logging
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
    logging.basicConfig(level=cfg.log.level.upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    return asyncio.run(_main(cfg))


async def _main(cfg) -> int:
    from companion.adapters.notify import Notifier
    from companion.service import CompanionService

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    service = CompanionService(cfg, notifier=Notifier.from_env())
    return await service.run(stop)
