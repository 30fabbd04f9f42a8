"""``lvo-serve``: the server of the robot-to-server deployment.  Thin over :mod:`lvo.serve.server`."""

from __future__ import annotations

import argparse
import sys

from ..errors import InputError, cli_entry
from .common import add_verbose, setup_logging


def build_parser() -> argparse.ArgumentParser:
    from ..serve.session import BACKPRESSURE, Limits

    d = Limits()
    p = argparse.ArgumentParser(
        allow_abbrev=False,  # no --token for --token-file: a token never goes on the command line
        prog="lvo-serve",
        description="Serve lvo to robots: each WebSocket session streams frames and gets every frame's pose "
        "back; the live view is at http://HOST:PORT/.",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; anything beyond localhost needs --token-file)",
    )
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--checkpoint", help="model checkpoint (default: the shipped demo model)")
    p.add_argument("--config", help="run config YAML, as lvo-run's (default: the built-in defaults)")
    p.add_argument("--geometry-only", action="store_true", help="no networks: ORB geometry alone")
    p.add_argument("--token-file", help="file holding the shared token every session and the live view must give")
    p.add_argument("--max-sessions", type=int, default=d.max_sessions, help=f"open sessions (default {d.max_sessions})")
    p.add_argument(
        "--queue",
        type=int,
        default=d.queue,
        help=f"frames waiting per session before backpressure acts (default {d.queue})",
    )
    p.add_argument(
        "--backpressure",
        choices=BACKPRESSURE,
        default="block",
        help="when a session's queue is full: block (stop reading until there is room) or drop-oldest "
        "(drop the oldest waiting frame and tell the client; default block)",
    )
    p.add_argument(
        "--max-frame-bytes",
        type=int,
        default=d.max_frame_bytes,
        help=f"largest encoded frame accepted; larger ones are refused with an error reply "
        f"(default {d.max_frame_bytes})",
    )
    p.add_argument(
        "--max-message-bytes",
        type=int,
        default=d.max_message_bytes,
        help=f"largest WebSocket message read; a larger one closes its session with 1009 "
        f"(default {d.max_message_bytes})",
    )
    p.add_argument("--max-side", type=int, default=d.max_side, help=f"largest image side (default {d.max_side})")
    p.add_argument("--max-frames", type=int, default=d.max_frames, help=f"frames per session (default {d.max_frames})")
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=d.idle_timeout_s,
        help=f"seconds a session may send nothing before it is closed (default {d.idle_timeout_s:g})",
    )
    p.add_argument(
        "--shutdown-grace", type=float, default=30.0, help="seconds open sessions get to finish on SIGTERM (default 30)"
    )
    p.add_argument(
        "--batch",
        choices=("auto", "on", "off"),
        default="auto",
        help="batch network calls across sessions (auto: where the networks run on a GPU)",
    )
    p.add_argument("--device", default="cpu", help="torch device of the networks: cpu (default), cuda, cuda:1, ...")
    add_verbose(p)
    return p


def _positive(value, flag: str, minimum: float = 1):
    if value is None or not value >= minimum:
        raise InputError(f"must be at least {minimum:g}, got {value!r}", flag)
    return value


def load_networks(checkpoint, device: str):
    """The networks for the server (None-free): the demo model when ``checkpoint`` is None."""
    from .. import pipeline

    if device == "cpu":
        return pipeline.load_predictor(checkpoint)
    from ..nets.inference import NetworkPredictor

    try:
        import torch

        torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise InputError(f"not a torch device: {device!r}", "--device") from None
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("CUDA is not available on this machine", "--device")
    return NetworkPredictor.from_checkpoint(checkpoint, device=device, threads=1)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    import logging

    from ..serve.server import LvoServer, ServeOptions, check_bind, read_token, run_server
    from ..serve.session import Limits

    if not 0 <= args.port <= 65535:
        raise InputError(f"must be 0..65535, got {args.port}", "--port")
    token = read_token(args.token_file) if args.token_file else None
    check_bind(args.host, token)  # before the networks load
    limits = Limits(
        max_sessions=_positive(args.max_sessions, "--max-sessions"),
        queue=_positive(args.queue, "--queue"),
        max_frame_bytes=_positive(args.max_frame_bytes, "--max-frame-bytes", 1024),
        max_message_bytes=_positive(args.max_message_bytes, "--max-message-bytes", 1024),
        max_side=_positive(args.max_side, "--max-side", 8),
        max_frames=_positive(args.max_frames, "--max-frames", 2),
        idle_timeout_s=_positive(args.idle_timeout, "--idle-timeout", 0.1),
    )
    if limits.max_message_bytes < limits.max_frame_bytes:
        raise InputError("must be at least --max-frame-bytes", "--max-message-bytes")
    _positive(args.shutdown_grace, "--shutdown-grace", 0)
    from .. import pipeline

    config = pipeline.load_run_config(args.config)
    predictor = None if args.geometry_only else load_networks(args.checkpoint, args.device)
    options = ServeOptions(
        host=args.host,
        port=args.port,
        token=token,
        limits=limits,
        backpressure=args.backpressure,
        shutdown_grace_s=float(args.shutdown_grace),
        batch=args.batch,
    )
    server = LvoServer(predictor, config, options)
    # aiohttp logs each failed handshake at INFO, lvo's loggers follow -v
    logging.getLogger("aiohttp.access").setLevel(logging.WARNING)

    def announce(line: str) -> None:
        print(line, flush=True)

    try:
        return run_server(server, announce)
    except OSError as exc:  # e.g. the port is taken
        raise InputError(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}", "--port") from None


if __name__ == "__main__":
    sys.exit(main())
