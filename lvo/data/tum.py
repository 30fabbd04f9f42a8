"""TUM RGB-D: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` and timestamp association.

A TUM RGB-D sequence folder holds ``rgb.txt`` / ``depth.txt`` (``timestamp filename`` per line,
``#`` comments), ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``), and the images.
Depth PNGs are 16-bit with a factor of 5000 per metre.  Association matches each RGB stamp
to the nearest stamp of another stream within ``max_diff`` seconds, one-to-one, greedily by
time difference (the scheme of the TUM benchmark's ``associate.py``).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.camera import Intrinsics
from .frames import Frame, make_frame, read_image
from .trajectory import Trajectory, read_tum

TUM_DEPTH_FACTOR = 5000.0

# Default intrinsics of the TUM RGB-D cameras (freiburg1/2/3), from the benchmark's documentation.
TUM_INTRINSICS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}


def read_file_list(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """``timestamp filename`` lines -> (stamps (N,), filenames)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    stamps, names = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) < 2:
            raise InputError("expected 'timestamp filename'", path, lineno)
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise InputError(f"bad timestamp {parts[0]!r}", path, lineno) from None
        names.append(parts[1])
    return np.array(stamps, dtype=np.float64), names


def associate(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.02,
              offset: float = 0.0) -> list[tuple[int, int]]:
    """One-to-one association of two timestamp lists, closest pairs first, |Δt| <= max_diff.

    Returns index pairs (i, j) sorted by i.
    """
    a = np.asarray(stamps_a, dtype=np.float64)
    b = np.asarray(stamps_b, dtype=np.float64) + offset
    order = np.argsort(b)
    bs = b[order]
    cands = []
    for i, t in enumerate(a):
        lo = np.searchsorted(bs, t - max_diff, "left")
        hi = np.searchsorted(bs, t + max_diff, "right")
        for k in range(lo, hi):
            cands.append((abs(t - bs[k]), i, int(order[k])))
    cands.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cands:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


class TumRgbdSequence:
    """A TUM RGB-D sequence: RGB frames associated with depth (and ground truth if present)."""

    def __init__(self, folder: str | Path, camera: str = "fr1", max_diff: float = 0.02,
                 size: tuple[int, int] | None = None):
        self.dir = Path(folder)
        if not self.dir.is_dir():
            raise InputError("TUM sequence folder not found", self.dir)
        self.rgb_stamps, self.rgb_files = read_file_list(self.dir / "rgb.txt")
        self.depth_stamps, self.depth_files = read_file_list(self.dir / "depth.txt")
        self.pairs = associate(self.rgb_stamps, self.depth_stamps, max_diff)
        if not self.pairs:
            raise InputError(f"no rgb/depth timestamp pairs within {max_diff} s", self.dir / "depth.txt")
        gt_path = self.dir / "groundtruth.txt"
        self.groundtruth: Trajectory | None = read_tum(gt_path) if gt_path.is_file() else None
        if camera not in TUM_INTRINSICS:
            raise InputError(f"unknown TUM camera {camera!r} (fr1, fr2 or fr3)", self.dir)
        fx, fy, cx, cy = TUM_INTRINSICS[camera]
        self.native_intrinsics = Intrinsics(fx, fy, cx, cy, 640, 480)
        self.size = size

    def __len__(self) -> int:
        return len(self.pairs)

    @property
    def times(self) -> np.ndarray:
        return self.rgb_stamps[[i for i, _ in self.pairs]]

    def __getitem__(self, k: int) -> Frame:
        i, j = self.pairs[k]
        raw = read_image(self.dir / self.rgb_files[i])
        dpath = self.dir / self.depth_files[j]
        d = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError("unreadable depth image", dpath)
        depth = d.astype(np.float32) / TUM_DEPTH_FACTOR
        intr = self.native_intrinsics
        if raw.shape[:2] != (intr.height, intr.width):
            intr = Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, raw.shape[1], raw.shape[0])
        return make_frame(k, self.rgb_stamps[i], raw, intr, self.size, str(self.dir / self.rgb_files[i]), depth)

    def groundtruth_at_frames(self, max_diff: float = 0.02) -> tuple[list[int], Trajectory]:
        """Ground-truth poses associated with the frames: (frame indices, Trajectory)."""
        if self.groundtruth is None:
            raise InputError("no groundtruth.txt", self.dir)
        pairs = associate(self.times, self.groundtruth.timestamps, max_diff)
        idx = [i for i, _ in pairs]
        gt = Trajectory(self.groundtruth.poses[[j for _, j in pairs]], self.times[idx], name="groundtruth")
        return idx, gt
