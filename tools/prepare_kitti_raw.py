#!/usr/bin/env python
"""Training and validation frame lists from a KITTI raw download.

    python tools/prepare_kitti_raw.py RAW_ROOT [--out DIR] [--purpose depth|pose] [--cameras 2 3]
           [--static-method auto|oxts|flow] [--min-motion 0.2] [--min-flow 1.0] [--val-fraction 0.1]
           [--seed 8964]

RAW_ROOT holds ``<date>/<date>_drive_<id>_sync/image_0X/data/*.png`` and ``<date>/calib_cam_to_cam.txt``.
Output (default ``RAW_ROOT/lvo_lists``): ``train.txt`` and ``val.txt``, one kept frame a line,
``<date>/<drive> <camera> <frame>`` (read by ``lvo.data.windows.read_frame_list``; a training
window is n consecutive kept frames of one drive and camera), and ``summary.json``.

Exclusions:

* the 28 Eigen test scenes (``lvo/data/lists/test_scenes_eigen.txt``), always;
* with ``--purpose pose``, also the raw drives of KITTI odometry 09 and 10
  (``lvo/data/lists/odometry_test_drives.txt``: 2011_09_30_drive_0033, _0034), which are not
  Eigen test scenes but are the pose test sequences;
* static frames, removed for every camera of the drive (the car stands still: the frame adds
  no parallax).  Frame i (i >= 1) is static when its motion from frame i-1 is below a threshold;
  frame 0 takes frame 1's verdict.  Two detectors:

  - ``oxts`` (where ``oxts/data/*.txt`` exists): the distance travelled between the frames,
    ``|v| * dt`` with ``|v|`` the mean of the two frames' horizontal speed ``sqrt(vf^2 + vl^2)``
    (oxts fields 9 and 10) and ``dt`` from ``oxts/timestamps.txt`` (0.1 s without it), below
    ``--min-motion`` metres (default 0.2 m, i.e. 2 m/s at 10 Hz);
  - ``flow``: the median displacement of up to 300 Shi-Tomasi corners tracked by pyramidal
    Lucas-Kanade (OpenCV) from frame i-1 to i of camera 2 (gray, native resolution), below
    ``--min-flow`` pixels (default 1.0 px); fewer than 20 tracked corners counts as moving.

  ``auto`` uses oxts where a drive has it, else flow.

Validation: a random ``--val-fraction`` of the remaining drives (at least one when there are two
or more), drawn with ``--seed``; both cameras of a drive are always in the same set, so no
scene is shared between training and validation.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from lvo.data.frames import read_image
from lvo.data.kitti import find_raw_drives, parse_raw_timestamps
from lvo.errors import InputError, cli_entry
from lvo.fileio import atomic_write_text

LISTS = Path(__file__).resolve().parent.parent / "lvo" / "data" / "lists"


def read_scene_list(path: Path) -> set[str]:
    """Scene names (``<date>_drive_<id>``), one a line; blank and ``#`` lines skipped."""
    if not path.is_file():
        raise InputError("scene list not found", path)
    return {s.strip() for s in path.read_text().splitlines() if s.strip() and not s.startswith("#")}


def scene_of(drive: str) -> str:
    """``2011_09_26_drive_0001_sync`` -> ``2011_09_26_drive_0001``."""
    return drive[:-5] if drive.endswith("_sync") else drive


def oxts_motion(drive_dir: Path, n_frames: int) -> np.ndarray | None:
    """Distance travelled (m) from frame i-1 to i, (N,) with entry 0 = entry 1; None without oxts."""
    data = drive_dir / "oxts" / "data"
    if not data.is_dir():
        return None
    files = sorted(data.glob("*.txt"))
    if len(files) != n_frames:
        raise InputError(f"{len(files)} oxts records but {n_frames} images", data)
    speed = np.empty(n_frames)
    for i, f in enumerate(files):
        vals = f.read_text().split()
        try:
            vf, vl = float(vals[8]), float(vals[9])
        except (IndexError, ValueError):
            raise InputError("oxts record needs at least 10 numbers (vf is field 9, vl field 10)", f, 1) from None
        speed[i] = np.hypot(vf, vl)
    ts = drive_dir / "oxts" / "timestamps.txt"
    t = parse_raw_timestamps(ts) if ts.is_file() else np.arange(n_frames) * 0.1
    if len(t) != n_frames:
        raise InputError(f"{len(t)} timestamps but {n_frames} oxts records", ts)
    dist = np.zeros(n_frames)
    if n_frames > 1:
        dist[1:] = 0.5 * (speed[1:] + speed[:-1]) * np.diff(t)
        dist[0] = dist[1]
    return dist


def flow_motion(paths: list[Path]) -> np.ndarray:
    """Median LK corner displacement (px) from frame i-1 to i, (N,) with entry 0 = entry 1."""
    n = len(paths)
    disp = np.full(n, np.inf)
    prev = None
    for i, p in enumerate(paths):
        img = read_image(p)
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        if prev is not None:
            pts = cv2.goodFeaturesToTrack(prev, maxCorners=300, qualityLevel=0.01, minDistance=7)
            if pts is not None and len(pts) >= 20:
                nxt, status, _ = cv2.calcOpticalFlowPyrLK(prev, gray, pts, None, winSize=(21, 21), maxLevel=3)
                ok = status.ravel() == 1
                if ok.sum() >= 20:
                    disp[i] = float(np.median(np.linalg.norm((nxt - pts).reshape(-1, 2)[ok], axis=1)))
        prev = gray
    if n > 1:
        disp[0] = disp[1]
    return disp


def static_frames(drive_dir: Path, image_paths: list[Path], method: str, min_motion: float,
                  min_flow: float) -> tuple[np.ndarray, str]:
    """Boolean (N,) static mask and the detector used."""
    if method in ("auto", "oxts"):
        dist = oxts_motion(drive_dir, len(image_paths))
        if dist is not None:
            return dist < min_motion, "oxts"
        if method == "oxts":
            raise InputError("--static-method oxts but the drive has no oxts/data", drive_dir)
    return flow_motion(image_paths) < min_flow, "flow"


def build_lists(root: Path, purpose: str = "depth", cameras=(2, 3), method: str = "auto", min_motion: float = 0.2,
                min_flow: float = 1.0, val_fraction: float = 0.1, seed: int = 8964) -> dict:
    """Compute the lists; returns {"train": [lines], "val": [lines], "summary": {...}} (nothing written)."""
    if not root.is_dir():
        raise InputError("KITTI raw root not found", root)
    drives = find_raw_drives(root)
    if not drives:
        raise InputError("no <date>/<date>_drive_<id>_sync folders under the KITTI raw root", root)
    test_scenes = read_scene_list(LISTS / "test_scenes_eigen.txt")
    odo_test = read_scene_list(LISTS / "odometry_test_drives.txt")
    excluded_test, excluded_odo, kept = [], [], []
    for date_dir, drive in drives:
        scene = scene_of(drive)
        if scene in test_scenes:
            excluded_test.append(scene)
        elif purpose == "pose" and scene in odo_test:
            excluded_odo.append(scene)
        else:
            kept.append((date_dir, drive))
    per_drive = {}
    static_count = 0
    total = 0
    for date_dir, drive in kept:
        ddir = date_dir / drive
        cam_paths = {}
        for cam in cameras:
            folder = ddir / f"image_{cam:02d}" / "data"
            if folder.is_dir():
                cam_paths[cam] = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg"))
        if not cam_paths:
            raise InputError(f"no image_{'/image_'.join(f'{c:02d}' for c in cameras)} data", ddir)
        counts = {len(v) for v in cam_paths.values()}
        if len(counts) != 1:
            raise InputError(f"cameras have different frame counts {sorted(counts)}", ddir)
        ref_cam = 2 if 2 in cam_paths else sorted(cam_paths)[0]
        static, how = static_frames(ddir, cam_paths[ref_cam], method, min_motion, min_flow)
        frames = [i for i in range(len(static)) if not static[i]]
        static_count += int(static.sum())
        total += len(static)
        per_drive[f"{date_dir.name}/{drive}"] = {"cameras": sorted(cam_paths), "frames": frames,
                                                 "static": int(static.sum()), "detector": how}
    names = sorted(per_drive)
    rng = np.random.default_rng(seed)
    n_val = int(round(val_fraction * len(names)))
    if len(names) >= 2 and val_fraction > 0:
        n_val = min(max(n_val, 1), len(names) - 1)
    else:
        n_val = 0
    val_set = set(rng.permutation(names)[:n_val].tolist()) if n_val else set()
    lines = {"train": [], "val": []}
    for name in names:
        info = per_drive[name]
        key = "val" if name in val_set else "train"
        for cam in info["cameras"]:
            lines[key] += [f"{name} {cam} {f}" for f in info["frames"]]
    summary = {
        "root": str(root), "purpose": purpose, "drives_found": len(drives), "drives_used": len(names),
        "excluded_eigen_test_scenes": sorted(excluded_test), "excluded_odometry_test_drives": sorted(excluded_odo),
        "frames_total": total, "static_frames_removed": static_count,
        "train_lines": len(lines["train"]), "val_lines": len(lines["val"]), "val_drives": sorted(val_set),
        "static_method": method, "min_motion_m": min_motion, "min_flow_px": min_flow,
        "per_drive": {k: {kk: vv for kk, vv in v.items() if kk != "frames"} for k, v in per_drive.items()},
    }
    return {**lines, "summary": summary}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="KITTI raw training/validation lists (Eigen test scenes and static "
                                            "frames excluded).")
    p.add_argument("root", type=Path, help="KITTI raw root (<date>/<date>_drive_<id>_sync/...)")
    p.add_argument("--out", type=Path, help="output folder (default ROOT/lvo_lists)")
    p.add_argument("--purpose", choices=("depth", "pose"), default="depth",
                   help="pose: also exclude odometry 09/10's drives (2011_09_30_drive_0033/0034)")
    p.add_argument("--cameras", type=int, nargs="+", default=[2, 3], help="cameras to list (default 2 3)")
    p.add_argument("--static-method", choices=("auto", "oxts", "flow"), default="auto")
    p.add_argument("--min-motion", type=float, default=0.2, help="oxts: metres between frames below which a "
                                                                 "frame is static (default 0.2)")
    p.add_argument("--min-flow", type=float, default=1.0, help="flow: median corner displacement in pixels below "
                                                               "which a frame is static (default 1.0)")
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=8964)
    return p


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0.0 <= args.val_fraction < 1.0:
        raise InputError(f"--val-fraction must be in [0, 1), got {args.val_fraction}")
    res = build_lists(args.root, args.purpose, tuple(args.cameras), args.static_method, args.min_motion,
                      args.min_flow, args.val_fraction, args.seed)
    if not res["train"]:
        raise InputError("no training frame left after the exclusions", args.root)
    out = args.out if args.out is not None else args.root / "lvo_lists"
    atomic_write_text(out / "train.txt", "".join(s + "\n" for s in res["train"]))
    atomic_write_text(out / "val.txt", "".join(s + "\n" for s in res["val"]))
    atomic_write_text(out / "summary.json", json.dumps(res["summary"], indent=2) + "\n")
    print(json.dumps({k: v for k, v in res["summary"].items() if k != "per_drive"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
