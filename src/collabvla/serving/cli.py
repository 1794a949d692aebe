"""``collabvla serve``: serve a checkpoint over openpi's websocket protocol (docs/serving.md)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from pathlib import Path

from collabvla.cli_args import add_dtype, non_negative_float, port, positive_float, positive_int

API_KEY_ENV = "COLLABVLA_API_KEY"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a folder written by CollabVLA.save_pretrained")
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default: loopback only)")
    parser.add_argument("--port", type=port, default=8000, help="TCP port; 0 picks a free one (default 8000)")
    parser.add_argument(
        "--api-key",
        default=None,
        help=f"require 'Authorization: Api-Key KEY' (default: ${API_KEY_ENV}, else none)",
    )
    parser.add_argument(
        "--max-message-mb",
        type=positive_float,
        default=16.0,
        help="larger requests get a payload_too_large error reply (default 16)",
    )
    parser.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="inference threads sharing the model (default 1: requests queue in order)",
    )
    parser.add_argument("--threads", type=positive_int, default=1, help="torch intra-op threads (default 1)")
    add_dtype(parser)
    parser.add_argument(
        "--drain-timeout",
        type=non_negative_float,
        default=30.0,
        help="seconds to let requests in flight finish on SIGINT/SIGTERM (default 30)",
    )
    parser.add_argument(
        "--console-port",
        type=port,
        default=None,
        help="also serve the operator console (a web page: watch and answer the robots) on this port of --host; "
        "0 picks a free one (default: no console)",
    )
    parser.add_argument(
        "--console-log",
        default="runs/console",
        help="folder of the console's dialogue logs, per session and episode (default runs/console)",
    )
    parser.add_argument(
        "--console-timeout",
        type=positive_float,
        default=30.0,
        help="seconds a question waits for the operator before the policy goes on (default 30)",
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="level of the server's own log (DEBUG: one line per request); libraries log INFO",
    )


def run(args: argparse.Namespace) -> int:
    checkpoint = Path(args.checkpoint)
    if not checkpoint.is_dir():
        return _fail(f"--checkpoint {checkpoint}: no such folder")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("collabvla").setLevel(args.log_level)
    api_key = args.api_key or os.environ.get(API_KEY_ENV) or None
    if args.host not in ("127.0.0.1", "localhost", "::1") and api_key is None:
        if args.console_port is not None:
            return _fail(f"--console-port on --host {args.host} (not loopback) needs --api-key or ${API_KEY_ENV}")
        logging.getLogger("collabvla.serving").warning("binding %s without an API key", args.host)

    import torch

    from collabvla import CollabVLA
    from collabvla.serving.server import PolicyServer, ServerConfig

    torch.set_num_threads(args.threads)
    try:
        model = CollabVLA.from_pretrained(checkpoint, dtype=args.dtype)
    except ValueError as exc:  # the project's CheckpointError is a ValueError naming what is wrong
        return _fail(str(exc))
    model.eval()
    config = ServerConfig(
        host=args.host,
        port=args.port,
        api_key=api_key,
        workers=args.workers,
        max_message_bytes=int(args.max_message_mb * 2**20),
        drain_timeout_s=args.drain_timeout,
    )
    if args.console_port is None:
        asyncio.run(PolicyServer.for_model(model, config).serve())
        return 0
    from collabvla.serving.console import Console
    from collabvla.serving.console_http import ConsoleServer

    console = Console(args.console_log, timeout_s=args.console_timeout)
    try:
        page = ConsoleServer(console, args.host, args.console_port, api_key).start()
    except OSError as exc:
        return _fail(f"--console-port {args.console_port}: {exc}")
    print(f"operator console: {page.url}" + ("?token=<your API key>" if api_key else ""), flush=True)
    try:
        asyncio.run(PolicyServer.for_model(model, config, console).serve())
    finally:
        console.shutdown()
        page.stop()
    return 0


def _fail(message: str) -> int:
    sys.stderr.write(f"collabvla serve: {message}\n")
    return 2
