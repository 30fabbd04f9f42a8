#!/usr/bin/env python
"""Throughput and latency of ``lvo-serve`` against the offline pipeline on the same frames.

Renders a synthetic 128x416 sequence (``lvo-synth``'s renderer), runs it offline
(``run_sequence``, in a child process, as ``lvo-run`` does), then starts ``lvo-serve`` on a free
localhost port and streams the same frames to it with 1 and with 4 concurrent clients:

* ``max`` runs: every client sends as fast as the server takes them (backpressure ``block``):
  frames/s per client and in total (frames over the wall time from the first frame sent to the
  last result), and the latency send -> pose (which then includes the wait in the queue);
* ``paced`` runs (``--paced``): the clients send at the sequence's own frame rate, so latency
  is the service time of one frame (decode, pipeline, reply) plus any wait behind other sessions.

Every streamed trajectory is compared with the offline one (``identical``: bit-for-bit).  Prints
one JSON object.  Keep it short on a shared machine: the defaults take about a minute.

    python tools/bench_serve.py [--frames 100] [--clients 1 4] [--paced] [--geometry-only]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _offline(seq_dir: str, checkpoint, geometry_only: bool, q) -> None:
    from lvo.data.source import open_input
    from lvo.pipeline import load_predictor, run_sequence

    seq = open_input(seq_dir)
    predictor = None if geometry_only else load_predictor(checkpoint)
    t0 = time.perf_counter()
    res = run_sequence(seq, predictor, progress=False)
    wall = time.perf_counter() - t0
    q.put({"fps": len(seq) / wall, "fps_pipeline": res.stats["fps"], "frames": len(seq), "mode": res.stats["mode"],
           "poses": res.optimized.poses})


def _start_server(args) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "lvo.cli.serve", "--port", "0", "--max-sessions", str(max(args.clients))]
    if args.checkpoint:
        cmd += ["--checkpoint", args.checkpoint]
    if args.geometry_only:
        cmd += ["--geometry-only"]
    if args.config:
        cmd += ["--config", args.config]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
    if not m:
        proc.kill()
        raise SystemExit(f"lvo-serve did not start: {line!r} {proc.stderr.read() if proc.stderr else ''}")
    return proc, int(m.group(1))


async def _clients(seq_dir: str, port: int, k: int, rate: str) -> dict:
    from lvo.data.source import open_input
    from lvo.serve.client import StreamOptions, stream_async

    sources = [open_input(seq_dir) for _ in range(k)]
    opts = [StreamOptions(server=f"ws://127.0.0.1:{port}", rate=rate, name=f"bench-{k}-{rate}-{c}") for c in range(k)]
    t0 = time.perf_counter()
    results = await asyncio.gather(*(stream_async(s, o) for s, o in zip(sources, opts)))
    wall = time.perf_counter() - t0
    lat = np.concatenate([np.fromiter(r.latency_s.values(), float) for r in results]) * 1000.0
    frames = sum(len(r.latency_s) for r in results)
    return {"clients": k, "rate": rate, "frames": frames, "wall_s": wall,
            "fps_total": frames / wall, "fps_per_client": [r.fps for r in results],
            "latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                           "max": float(lat.max())},
            "dropped": sum(len(r.dropped) for r in results),
            "poses": [r.run.optimized.poses for r in results]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--paced", action="store_true", help="also stream at the sequence's own frame rate")
    ap.add_argument("--checkpoint")
    ap.add_argument("--geometry-only", action="store_true")
    ap.add_argument("--config", help="the server's run config (lvo-serve --config), e.g. prefetch: false")
    ap.add_argument("--sequence", type=int, default=9)
    ap.add_argument("--repeat", type=int, default=2, help="offline and 1-client runs, alternated (median reported)")
    args = ap.parse_args()

    from lvo.data.synthetic import sequence_name, write_synthetic_dataset

    out: dict = {"frames": args.frames, "height": 128, "width": 416, "sequence": sequence_name(args.sequence),
                 "networks": "none" if args.geometry_only else (args.checkpoint or "demo model"),
                 "cpus": os.cpu_count(), "load_1min_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="lvo-bench-serve-") as tmp:
        write_synthetic_dataset(tmp, [args.sequence], frames=args.frames, height=128, width=416, seed=0,
                                progress=False)
        seq_dir = str(Path(tmp) / "sequences" / sequence_name(args.sequence))
        ctx = mp.get_context("spawn")

        def offline_run() -> tuple[dict, np.ndarray]:
            q = ctx.Queue()
            p = ctx.Process(target=_offline, args=(seq_dir, args.checkpoint, args.geometry_only, q))
            p.start()
            res = q.get()
            p.join()
            return res, res.pop("poses")

        proc, port = _start_server(args)
        offline, runs, ref = [], [], None
        try:
            # offline and streamed runs alternate, so that the load of a shared machine falls on both alike
            rates = ["max"] + (["source"] if args.paced else [])
            for rep in range(args.repeat):
                res, ref = offline_run()
                offline.append(res)
                for rate in rates:
                    for k in args.clients:
                        if rep > 0 and (k != 1 or rate != "max"):
                            continue   # only the 1-client throughput run is repeated
                        r = asyncio.run(_clients(seq_dir, port, k, rate))
                        poses = r.pop("poses")
                        r["identical"] = all(np.array_equal(P, ref) for P in poses)
                        runs.append(r)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        off_fps = float(np.median([o["fps"] for o in offline]))
        out["offline"] = {"fps_runs": [o["fps"] for o in offline], "fps": off_fps, "mode": offline[0]["mode"]}
        for r in runs:
            if r["rate"] == "max":
                r["fps_ratio_to_offline"] = r["fps_total"] / off_fps
        one = [r["fps_total"] for r in runs if r["clients"] == 1 and r["rate"] == "max"]
        if one:
            out["one_client"] = {"fps_runs": one, "fps": float(np.median(one)),
                                 "fps_ratio_to_offline": float(np.median(one)) / off_fps}
        out["stream"] = runs
        out["server_exit_code"] = proc.returncode
    out["load_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
