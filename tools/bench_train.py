#!/usr/bin/env python
"""Training and inference benchmark of the depth + pose networks; prints JSON.

    python tools/bench_train.py [--height 128] [--width 416] [--batch 4] [--frames 3] [--steps 3]
                                [--widths 0.25 1.0] [--devices cpu cuda] [--threads N] [--ssim]

For every network width (0.25 = the slim CPU nets, 1.0 = the paper's DispNet) and device (CPU,
and CUDA where present), in a fresh subprocess each (so peak memory is per configuration):

* ``params``: depth and pose network parameter counts;
* ``forward_s``: one training-mode forward pass of a batch (depth of the targets, poses of the
  windows) and the loss;
* ``train_step_s``: forward + loss + backward + Adam step (median of ``--steps`` after one
  warm-up step); ``samples_per_s`` = batch / train_step_s;
* ``inference_ms_per_frame``: what the run-time pipeline pays per frame: the depth of one frame
  plus one pose window, batch 1, ``torch.inference_mode``;
* ``peak_memory_mb``: CPU: the subprocess's peak resident set size; CUDA:
  ``torch.cuda.max_memory_allocated``.

Timings are wall-clock and depend on the machine's load; compare configurations measured in the
same run.  The subprocesses run with ``OMP_WAIT_POLICY=PASSIVE`` (unless set): on a shared CPU,
busy-waiting OpenMP threads otherwise make every multi-threaded timing meaningless.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time


def bench_one(width: float, device: str, H: int, W: int, B: int, n: int, steps: int, threads: int | None,
              ssim: bool) -> dict:
    import torch

    from lvo.geometry import se3_torch
    from lvo.learn.losses import LossOptions, window_loss
    from lvo.nets.depth import DispNet, count_parameters
    from lvo.nets.pose import PoseNet

    if threads:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    torch.manual_seed(0)
    depth, pose = DispNet(width).to(dev), PoseNet(n, width).to(dev)
    opt = torch.optim.Adam(list(depth.parameters()) + list(pose.parameters()), lr=2e-4)
    images = torch.rand(B, n, 3, H, W, device=dev)
    K = torch.tensor([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1.0]], device=dev).expand(B, 3, 3)
    opts = LossOptions(ssim=ssim)
    amp = dev.type == "cuda"

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def forward():
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=amp):
            disps = depth(images[:, 0])
            adj, _ = pose(images)
        return window_loss(images, K, [d.float() for d in disps], se3_torch.vec_to_mat(adj.float()), 0, opts)

    fwd, step = [], []
    for i in range(steps + 1):
        sync()
        t0 = time.perf_counter()
        out = forward()
        sync()
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        sync()
        t2 = time.perf_counter()
        if i > 0:
            fwd.append(t1 - t0)
            step.append(t2 - t0)
    depth.eval()
    pose.eval()
    one = torch.rand(1, 3, H, W, device=dev)
    win = torch.rand(1, n, 3, H, W, device=dev)
    inf = []
    with torch.inference_mode():
        for i in range(steps + 3):
            sync()
            t0 = time.perf_counter()
            depth(one)
            pose(win)
            sync()
            if i >= 2:
                inf.append(time.perf_counter() - t0)
    if dev.type == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2 ** 20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {
        "width": width, "device": device, "height": H, "width_px": W, "batch": B, "frames": n,
        "threads": torch.get_num_threads() if dev.type == "cpu" else None,
        "params": {"depth": count_parameters(depth), "pose": count_parameters(pose)},
        "forward_s": statistics.median(fwd), "train_step_s": statistics.median(step),
        "samples_per_s": B / statistics.median(step),
        "inference_ms_per_frame": 1000 * statistics.median(inf),
        "peak_memory_mb": round(peak, 1),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=416)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--frames", type=int, default=3)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--widths", type=float, nargs="+", default=[0.25, 1.0])
    p.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda when available")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--ssim", action="store_true", help="use the SSIM + L1 photometric error")
    p.add_argument("--one", nargs=2, metavar=("WIDTH", "DEVICE"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        print(json.dumps(bench_one(float(a.one[0]), a.one[1], a.height, a.width, a.batch, a.frames, a.steps,
                                   a.threads, a.ssim)))
        return 0
    import torch

    devices = a.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    rows = []
    for dev in devices:
        for w in a.widths:
            cmd = [sys.executable, os.path.abspath(__file__), "--one", str(w), dev, "--height", str(a.height),
                   "--width", str(a.width), "--batch", str(a.batch), "--frames", str(a.frames),
                   "--steps", str(a.steps)] + (["--threads", str(a.threads)] if a.threads else []) + \
                  (["--ssim"] if a.ssim else [])
            env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
            res = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if res.returncode != 0:
                rows.append({"width": w, "device": dev, "error": res.stderr.strip().splitlines()[-1:]})
            else:
                rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    info = {"torch": torch.__version__, "cpu_count": os.cpu_count(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    print(json.dumps({"machine": info, "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
