"""Frames used to initialize (the paper's Table 6): ORB-only against depth-aided (Algorithm 1).

Prints ONE JSON object::

    {"normal": {"orb_only": N, "depth_aided": N, ...}, "weak_texture": {...},
     "strong_lighting": {...}, "kitti_mini": {...}, "settings": {...}}

For each scene, the initializer is started at several start frames; from each start the frames
are pushed until it initializes or ``--budget`` frames are used.  ``frames_used`` counts the
frames pushed, the first and the successful one included (two consecutive frames that
initialize = 2).  ``orb_only`` / ``depth_aided`` are the mean over the starts, a start that never
initialized counted as the budget (so the mean is then a lower bound; ``*_failed`` says how many);
``*_frames`` lists every start (null = failed within the budget).

Synthetic scenes (lvo.data.synthetic, rendered at --height x --width, which is also the front
end's resolution): depth function = ground-truth depth by default (optionally scaled by
``--depth-scale`` and corrupted with multiplicative log-normal ``--depth-noise``), or the depth
network with ``--checkpoint``.  kitti_mini (real KITTI frames, native 1226x370) has no
ground-truth depth: depth-aided runs only with ``--checkpoint``.  tum_mini (real TUM RGB-D
freiburg1/rpy, 640x480): depth-aided with the Kinect's depth (``depth_aided_sensor``) and, with
``--checkpoint``, the network's (``depth_aided_network``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lvo.errors import InputError, cli_entry
from lvo.frontend import FrontendConfig, InitConfig, Initializer

REPO = Path(__file__).resolve().parents[1]
SCENES = {"normal": ("normal", "normal"), "weak_texture": ("weak", "normal"), "strong_lighting": ("normal", "strong")}


class LookupDepth:
    """A depth function over known frames: the image's bytes -> that frame's depth map.

    Ground truth stands in for a depth network; ``scale`` and ``noise`` (sigma of a per-pixel
    log-normal factor) make it up-to-scale and noisy like a network's.
    """

    def __init__(self, scale: float = 1.0, noise: float = 0.0, seed: int = 0):
        self.table: dict[bytes, np.ndarray] = {}
        self.scale = float(scale)
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)

    @staticmethod
    def key(image: np.ndarray) -> bytes:
        return hashlib.blake2b(np.ascontiguousarray(image, np.float32).tobytes(), digest_size=16).digest()

    def add(self, image: np.ndarray, depth: np.ndarray) -> None:
        self.table[self.key(image)] = depth

    def __call__(self, image: np.ndarray) -> np.ndarray:
        d = self.table.get(self.key(image))
        if d is None:
            return np.full(image.shape[:2], np.nan, np.float32)
        d = d.astype(np.float64) * self.scale
        if self.noise > 0:
            d = d * np.exp(self.rng.normal(0.0, self.noise, d.shape))
        return d


def network_depth(checkpoint: str):
    from lvo.nets.inference import NetworkPredictor  # lazy: torch only when asked for

    pred = NetworkPredictor.from_checkpoint(checkpoint)
    return lambda img: pred.predict_depth(np.asarray(img, np.float32)[None])[0]


def run_starts(frames_at, n_frames: int, starts: list[int], budget: int, mode: str, depth_fn, init_cfg, fe_cfg):
    """frames_used per start (None = not initialized within ``budget`` frames)."""
    out = []
    for s in starts:
        init = Initializer(mode, depth_fn if mode == "depth_aided" else None, init_cfg, fe_cfg)
        used = None
        for i in range(s, min(n_frames, s + budget)):
            res = init.push(frames_at(i))
            if res is not None:
                used = res.frames_used
                break
        out.append(used)
    return out


def summarize(key: str, frames: list, budget: int) -> dict:
    vals = [budget if f is None else f for f in frames]
    return {key: float(np.mean(vals)) if vals else None, f"{key}_frames": frames,
            f"{key}_failed": int(sum(f is None for f in frames))}


def synthetic_scene(texture, lighting, args, init_cfg, fe_cfg, depth_fn_net, pbar) -> dict:
    from lvo.data.frames import make_frame
    from lvo.data.synthetic import SyntheticSequence

    starts = list(range(0, args.starts * args.start_step, args.start_step))
    n = starts[-1] + args.budget
    seq = SyntheticSequence(args.seq_index, n, args.height, args.width, texture=texture, lighting=lighting,
                            seed=args.seed)
    gt_depth = LookupDepth(args.depth_scale, args.depth_noise, args.seed)
    frames = []
    for i in range(n):
        rgb, depth = seq.render(i)[:2]
        f = make_frame(i, i * 0.1, rgb, seq.intrinsics, None, depth=depth)
        gt_depth.add(f.image, depth)
        frames.append(f)
        pbar.update(1)
    depth_fn = depth_fn_net if depth_fn_net is not None else gt_depth
    out = {}
    for mode in ("orb_only", "depth_aided"):
        out.update(summarize(mode, run_starts(frames.__getitem__, n, starts, args.budget, mode, depth_fn, init_cfg,
                                              fe_cfg), args.budget))
    out["starts"] = starts
    out["depth"] = "network" if depth_fn_net is not None else "ground_truth"
    return out


def kitti_scene(args, init_cfg, depth_fn_net) -> dict:
    from lvo.data.kitti import KittiOdometrySequence

    root = Path(args.kitti_mini)
    if not root.is_dir():
        return {"orb_only": None, "depth_aided": None, "note": f"kitti_mini not found at {root}"}
    seq = KittiOdometrySequence(root, "seq1")
    frames = [seq[i] for i in range(len(seq))]
    starts = list(range(0, len(seq) - args.budget + 1, max(1, (len(seq) - args.budget) // max(1, args.starts - 1))))
    starts = starts[:args.starts]
    fe = FrontendConfig(size=None, n_features=args.features)
    out = summarize("orb_only", run_starts(frames.__getitem__, len(seq), starts, args.budget, "orb_only", None,
                                           init_cfg, fe), args.budget)
    if depth_fn_net is not None:
        out.update(summarize("depth_aided", run_starts(frames.__getitem__, len(seq), starts, args.budget,
                                                       "depth_aided", depth_fn_net, init_cfg, fe), args.budget))
        out["depth"] = "network"
    else:
        out["depth_aided"] = None
        out["note"] = "no ground-truth depth for real KITTI frames and no --checkpoint given: depth-aided not run"
    out["starts"] = starts
    out["resolution"] = [seq.intrinsics.height, seq.intrinsics.width]
    return out


def tum_scene(args, init_cfg, depth_fn_net) -> dict:
    """The real TUM RGB-D sample (freiburg1/rpy, 640x480, undistorted): ORB-only against depth-aided with the
    Kinect's depth and, with ``--checkpoint``, the network's."""
    from lvo.data.source import open_input

    root = Path(args.tum_mini)
    if not root.is_dir():
        return {"orb_only": None, "depth_aided": None, "note": f"tum_mini not found at {root}"}
    seq = open_input(root, depth=True)
    n = min(len(seq), (args.starts - 1) * args.start_step * 2 + args.budget)
    frames = [seq[i] for i in range(n)]
    starts = list(range(0, n - args.budget + 1, max(1, args.start_step * 2)))[:args.starts]
    fe = FrontendConfig(size=None, n_features=args.features)
    sensor = LookupDepth()
    for f in frames:
        sensor.add(f.image, f.depth)
    out = summarize("orb_only", run_starts(frames.__getitem__, n, starts, args.budget, "orb_only", None, init_cfg, fe),
                    args.budget)
    sens = summarize("depth_aided", run_starts(frames.__getitem__, n, starts, args.budget, "depth_aided", sensor,
                                               init_cfg, fe), args.budget)
    out.update({"depth_aided_sensor" + k[len("depth_aided"):]: v for k, v in sens.items()})
    if depth_fn_net is not None:
        net = summarize("depth_aided", run_starts(frames.__getitem__, n, starts, args.budget, "depth_aided",
                                                  depth_fn_net, init_cfg, fe), args.budget)
        out.update({"depth_aided_network" + k[len("depth_aided"):]: v for k, v in net.items()})
    out["starts"] = starts
    out["resolution"] = [seq.intrinsics.height, seq.intrinsics.width]
    return out


def bench(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti-mini", default=str(REPO.parent / "shared" / "data" / "kitti_mini"))
    ap.add_argument("--tum-mini", default=str(REPO.parent / "shared" / "data" / "tum_mini" / "rgbd_dataset_freiburg1_rpy"))
    ap.add_argument("--checkpoint", default=None, help="depth network checkpoint (default: ground-truth depth)")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=832)
    ap.add_argument("--seq-index", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--starts", type=int, default=5)
    ap.add_argument("--start-step", type=int, default=10)
    ap.add_argument("--budget", type=int, default=15, help="frames a start may use before it counts as failed")
    ap.add_argument("--M", type=int, default=100, help="threshold on the matched features")
    ap.add_argument("--features", type=int, default=1500,
                    help="ORB features per frame (the README's table; lvo-run's front end uses 1000)")
    ap.add_argument("--depth-scale", type=float, default=1.0)
    ap.add_argument("--depth-noise", type=float, default=0.0)
    ap.add_argument("--scenes", default="normal,weak_texture,strong_lighting,kitti_mini,tum_mini")
    args = ap.parse_args(argv)
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        raise InputError("checkpoint not found", args.checkpoint)
    scenes = [s for s in args.scenes.split(",") if s]
    for s in scenes:
        if s not in SCENES and s not in ("kitti_mini", "tum_mini"):
            raise InputError(f"unknown scene {s!r} (normal, weak_texture, strong_lighting, kitti_mini, tum_mini)",
                             "--scenes")
    if min(args.height, args.width, args.starts, args.budget, args.M, args.features) <= 0:
        raise InputError("sizes, --starts, --budget, --M and --features must be positive", "arguments")
    init_cfg = InitConfig(min_matches=args.M)
    fe_cfg = FrontendConfig(size=(args.height, args.width), n_features=args.features)
    depth_net = network_depth(args.checkpoint) if args.checkpoint else None
    out = {}
    n_synth = sum(s in SCENES for s in scenes) * ((args.starts - 1) * args.start_step + args.budget)
    with tqdm(total=n_synth, desc="render", file=sys.stderr, disable=n_synth == 0) as pbar:
        for s in scenes:
            if s in SCENES:
                out[s] = synthetic_scene(*SCENES[s], args, init_cfg, fe_cfg, depth_net, pbar)
    if "kitti_mini" in scenes:
        out["kitti_mini"] = kitti_scene(args, init_cfg, depth_net)
    if "tum_mini" in scenes:
        out["tum_mini"] = tum_scene(args, init_cfg, depth_net)
    out["settings"] = {"M": args.M, "synthetic_resolution": [args.height, args.width], "budget": args.budget,
                       "seq_index": args.seq_index, "depth_scale": args.depth_scale, "depth_noise": args.depth_noise,
                       "frames_used": "frames pushed from the start frame to the successful one, both included; "
                                      "a failed start counts as the budget"}
    return out


@cli_entry
def main(argv=None) -> int:
    print(json.dumps(bench(argv)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
