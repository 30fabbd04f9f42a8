"""``lvo-stream``: stream a recorded sequence, a video, an image folder or a camera to ``lvo-serve``
and write what comes back as ``lvo-run`` does.  Thin over :mod:`lvo.serve.client`."""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path

from ..errors import InputError, cli_entry
from .common import add_verbose, setup_logging


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="lvo-stream",
        description="Stream frames to an lvo-serve server and write the returned trajectory (KITTI and TUM "
        "format) and, where the input has ground truth, the same report as lvo-run.",
    )
    p.add_argument(
        "--input",
        required=True,
        help="anything lvo-run's input layer reads (KITTI/TUM/EuRoC folder, bag, video, image folder) "
        "or a camera device number (0, 1, ...) read with OpenCV",
    )
    p.add_argument("--server", default="ws://127.0.0.1:8765", help="the server (default ws://127.0.0.1:8765)")
    p.add_argument("--token-file", help="file holding the server's shared token")
    p.add_argument("--camera", help="camera YAML (needed for a camera device, a video or images without one)")
    p.add_argument("--camera-name", help="which camera of the layout (KITTI 0..3, EuRoC cam0/cam1)")
    p.add_argument("--topic", help="image topic of a ROS bag")
    p.add_argument("--stride", type=int, default=1, help="stream every N-th frame")
    p.add_argument("--start", type=int, default=0, help="first frame")
    p.add_argument("--end", type=int, help="stop before this frame")
    p.add_argument("--max-frames", type=int, help="stream at most N frames")
    p.add_argument(
        "--rate",
        choices=("source", "max"),
        default="source",
        help="source: at the input's own frame times (default); max: as fast as the server takes them",
    )
    p.add_argument("--speed", type=float, default=1.0, help="with --rate source: play N times faster")
    p.add_argument(
        "--encoding",
        choices=("png", "jpeg"),
        default="png",
        help="frame encoding: png (lossless, default) or jpeg (smaller, lossy)",
    )
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality 1..100 (default 95)")
    p.add_argument("--name", help="session name shown in the live view (default: the input's name)")
    p.add_argument("--out", help="output folder (default runs/<name>-stream-<time>)")
    p.add_argument(
        "--compare", nargs="+", default=[], metavar="FILE", help="reference trajectories to compare with (KITTI format)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbose(p)
    return p


def open_source(args):
    """The input: a camera device for a bare number that is not a path, else :func:`open_input`."""
    from ..data.source import open_input

    if args.input.isdigit() and not Path(args.input).exists():
        from ..serve.client import CameraDevice

        if (args.stride, args.start, args.end) != (1, 0, None):
            raise InputError("--stride/--start/--end apply to recorded inputs, not a camera", "--input")
        return CameraDevice(int(args.input), args.camera, args.max_frames)
    return open_input(
        args.input,
        camera=args.camera,
        topic=args.topic,
        stride=args.stride,
        start=args.start,
        end=args.end,
        camera_name=args.camera_name,
    )


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    from ..serve.client import CameraDevice, StreamError, StreamOptions, session_url, stream

    if args.max_frames is not None and args.max_frames < 2:
        raise InputError("must be at least 2", "--max-frames")
    if not 1 <= args.jpeg_quality <= 100:
        raise InputError(f"must be 1..100, got {args.jpeg_quality}", "--jpeg-quality")
    session_url(args.server)  # a bad URL is refused before the input is opened
    token = None
    if args.token_file:
        from ..serve.server import read_token

        token = read_token(args.token_file)
    source = open_source(args)
    name = args.name or str(source.name)
    out = Path(args.out) if args.out else Path("runs") / f"{name}-stream-{_dt.datetime.now():%Y%m%d-%H%M%S}"
    from .. import outputs

    for path in args.compare:
        if not Path(path).is_file():
            raise InputError("comparison trajectory not found", path)
    compare = {str(source.name): [Path(path) for path in args.compare]}
    opts = StreamOptions(
        server=args.server,
        token=token,
        rate=args.rate,
        speed=args.speed,
        encoding=args.encoding,
        jpeg_quality=args.jpeg_quality,
        name=name,
        max_frames=args.max_frames,
        progress=not args.no_progress,
    )
    summary: dict = {}

    def report(run):
        summary["table"] = outputs.write_outputs(out, [run], compare)
        return _figures(out)

    try:
        res = stream(source, opts, report)
    except StreamError as exc:
        raise InputError(f"the server ended the session: {exc}", args.server) from None
    finally:
        if isinstance(source, CameraDevice):
            source.close()
    med, p95 = res.latency_ms()
    print(summary.get("table", ""))
    print(
        f"streamed {res.frames_sent} frames to {args.server} (session {res.session}): "
        f"{_num(res.fps)} frames/s, latency median {_num(med)} ms, p95 {_num(p95)} ms, "
        f"{len(res.dropped)} dropped, {len(res.refused)} refused"
        + ("; the server stopped during the stream" if res.shutdown else "")
    )
    print(f"outputs in {out}")
    return 0


def _num(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def _figures(out: Path) -> dict | None:
    import json

    try:
        report = json.loads((out / "report.json").read_text())
    except (OSError, ValueError):
        return None
    est = report.get("estimates") or {}
    # one sequence: {seq: {name: figures}} or {name: figures}
    if len(est) == 1 and all(isinstance(v, dict) and not ({"ate", "kitti"} & set(v)) for v in est.values()):
        est = next(iter(est.values()))
    return {
        name: {k: f.get(k) for k in ("ate", "kitti") if isinstance(f, dict) and k in f}
        for name, f in est.items()
        if isinstance(f, dict)
    }


if __name__ == "__main__":
    sys.exit(main())
