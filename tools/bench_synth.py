"""Benchmark the synthetic street renderer: frames per second with and without PNG writing.

Prints JSON: {"frames", "height", "width", "fps" (render + colour/gray/depth PNGs, atomic),
"render_fps" (in memory only), CPU milliseconds per frame (all threads; a guide when the machine
is shared and wall-clock figures are noisy), the 1-minute load average, "texture", "lighting"}.

    python tools/bench_synth.py --frames 100 --height 128 --width 416
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

from lvo.data.synthetic import SyntheticSequence, write_synthetic_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=416)
    ap.add_argument("--texture", default="normal")
    ap.add_argument("--lighting", default="normal")
    ap.add_argument("--sequence", type=int, default=1)
    args = ap.parse_args()
    seq = SyntheticSequence(args.sequence, args.frames, args.height, args.width, args.texture, args.lighting)
    seq.render(0)  # warm caches (textures)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(args.frames):
        seq.render(i)
    render_s, render_cpu = time.perf_counter() - t0, time.process_time() - c0
    with tempfile.TemporaryDirectory(prefix="lvo_bench_synth_") as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        write_synthetic_dataset(tmp, [args.sequence], args.frames, args.height, args.width, args.texture,
                                args.lighting, progress=False)
        write_s, write_cpu = time.perf_counter() - t0, time.process_time() - c0
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    print(json.dumps({"frames": args.frames, "fps": round(args.frames / write_s, 2),
                      "render_fps": round(args.frames / render_s, 2),
                      "cpu_ms_per_frame": round(1e3 * write_cpu / args.frames, 2),
                      "render_cpu_ms_per_frame": round(1e3 * render_cpu / args.frames, 2),
                      "load_average_1min": load, "height": args.height,
                      "width": args.width, "texture": args.texture, "lighting": args.lighting,
                      "includes": "world setup, rendering, colour+gray+depth PNG atomic writes"}))


if __name__ == "__main__":
    main()
