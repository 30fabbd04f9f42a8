"""KITTI odometry and KITTI raw readers.

KITTI odometry layout::

    ROOT/sequences/<name>/image_0|image_2/000000.png ...   (gray left / colour left)
    ROOT/sequences/<name>/calib.txt   P0..P3 (3x4 each, 12 numbers), Tr optional
    ROOT/sequences/<name>/times.txt   one timestamp per frame
    ROOT/sequences/<name>/depth/*.png optional ground-truth depth (lvo's synthetic world)
    ROOT/poses/<name>.txt             ground-truth T_w_i, 12 numbers a line (optional)

Frames are read lazily: a sequence object holds file names only.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.camera import Intrinsics
from .frames import Frame, make_frame, read_depth_png, read_image
from .trajectory import Trajectory, read_kitti, read_times

_IMG_EXT = (".png", ".jpg", ".jpeg")


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a KITTI odometry ``calib.txt``: ``KEY: 12 numbers`` per line -> {KEY: (3, 4)}."""
    path = Path(path)
    if not path.is_file():
        raise InputError("calibration file not found", path)
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise InputError("expected 'KEY: numbers'", path, lineno)
        try:
            vals = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise InputError(f"not a number in calibration entry {key.strip()!r}", path, lineno) from None
        if len(vals) != 12:
            raise InputError(f"calibration entry {key.strip()!r} has {len(vals)} numbers, expected 12", path, lineno)
        out[key.strip()] = vals.reshape(3, 4)
    if not any(k.startswith("P") for k in out):
        raise InputError("no projection matrix (P0..P3) in calibration file", path)
    return out


def _list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMG_EXT)


def available_sequences(root: str | Path) -> list[str]:
    seq_dir = Path(root) / "sequences"
    if not seq_dir.is_dir():
        return []
    return sorted(p.name for p in seq_dir.iterdir() if p.is_dir())


class KittiOdometrySequence:
    """One KITTI odometry sequence, read lazily.

    Args:
        root: the dataset root (holding ``sequences/`` and ``poses/``).
        name: the sequence name (``09``, ``seq1``, ...).
        camera: 2 (colour left, falls back to 0 if absent), 0 (gray left), or None (2 then 0).
        size: (height, width) to resize frames to; intrinsics are scaled to match.
        load_depth: attach the ground-truth depth of ``depth/`` (where present) to each frame;
            off for odometry runs, which never read it.
    """

    def __init__(self, root: str | Path, name: str, camera: int | None = None,
                 size: tuple[int, int] | None = None, load_depth: bool = True):
        self.root = Path(root)
        self.name = str(name)
        self.dir = self.root / "sequences" / self.name
        if not self.dir.is_dir():
            avail = available_sequences(self.root)
            hint = f" (available: {', '.join(avail[:20])})" if avail else " (no sequences/ folder there)"
            raise InputError(f"sequence {self.name!r} not found{hint}", self.dir)
        cams = [camera] if camera is not None else [2, 0]
        for cam in cams:
            folder = self.dir / f"image_{cam}"
            if folder.is_dir():
                self.camera = cam
                self.image_dir = folder
                break
        else:
            raise InputError(f"no image_{'/image_'.join(map(str, cams))} folder", self.dir)
        self.image_paths = _list_images(self.image_dir)
        if not self.image_paths:
            raise InputError("no images in folder", self.image_dir)
        calib = read_calib(self.dir / "calib.txt")
        key = f"P{self.camera}"
        if key not in calib:
            raise InputError(f"calibration has no {key} for camera {self.camera}", self.dir / "calib.txt")
        self.calib = calib
        h, w = read_image(self.image_paths[0]).shape[:2]
        self.native_intrinsics = Intrinsics.from_matrix(calib[key][:3, :3], w, h)
        self.size = size
        self.intrinsics = self.native_intrinsics if size is None else self.native_intrinsics.resized(size[1], size[0])
        times_path = self.dir / "times.txt"
        if times_path.is_file():
            self.times = read_times(times_path)
            if len(self.times) != len(self.image_paths):
                raise InputError(f"{len(self.times)} timestamps but {len(self.image_paths)} images in "
                                 f"{self.image_dir}", times_path)
        else:
            self.times = np.arange(len(self.image_paths)) * 0.1
        self.pose_path = self.root / "poses" / f"{self.name}.txt"
        self._gt: Trajectory | None = None
        if self.pose_path.is_file():
            gt = read_kitti(self.pose_path)
            if len(gt) != len(self.image_paths):
                raise InputError(f"{len(gt)} poses but {len(self.image_paths)} images in "
                                 f"{self.image_dir}", self.pose_path)
            gt.timestamps = self.times.copy()
            self._gt = gt
        self.depth_dir = self.dir / "depth"
        self.load_depth = bool(load_depth)

    def __len__(self) -> int:
        return len(self.image_paths)

    @property
    def ground_truth(self) -> Trajectory | None:
        """Ground-truth trajectory (T_w_i with timestamps) if ``poses/<name>.txt`` exists."""
        return self._gt

    @property
    def has_depth(self) -> bool:
        return self.depth_dir.is_dir()

    def read_raw(self, i: int) -> np.ndarray:
        return read_image(self.image_paths[i])

    def depth(self, i: int) -> np.ndarray | None:
        p = self.depth_dir / self.image_paths[i].name
        if not p.is_file():
            return None
        return read_depth_png(p)

    def __getitem__(self, i: int) -> Frame:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        depth = self.depth(i) if self.load_depth and self.has_depth else None
        return make_frame(i, self.times[i], self.read_raw(i), self.native_intrinsics, self.size,
                          str(self.image_paths[i]), depth)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


# --------------------------------------------------------------------------- KITTI raw
def read_calib_cam_to_cam(path: str | Path) -> dict[str, np.ndarray]:
    """Parse ``calib_cam_to_cam.txt`` (``KEY: numbers``; ``calib_time`` is skipped)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("calibration file not found", path)
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        key, sep, rest = line.partition(":")
        if not sep or key.strip() == "calib_time":
            continue
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise InputError(f"not a number in calibration entry {key.strip()!r}", path, lineno) from None
    return out


def parse_raw_timestamps(path: str | Path) -> np.ndarray:
    """KITTI raw ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff``) -> seconds from the first."""
    path = Path(path)
    from datetime import datetime

    stamps = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        m = re.match(r"(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})(?:\.(\d+))?$", s)
        if not m:
            raise InputError("not a KITTI raw timestamp", path, lineno)
        base = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").timestamp()
        frac = float("0." + m.group(2)) if m.group(2) else 0.0
        stamps.append(base + frac)
    t = np.array(stamps)
    return t - t[0] if len(t) else t


@dataclass
class KittiRawDrive:
    """One KITTI raw drive and camera: ``<date>/<date>_drive_<id>_sync/image_0X/data/*.png``."""

    date_dir: Path
    drive: str
    camera: int = 2
    size: tuple[int, int] | None = None

    def __post_init__(self):
        self.date_dir = Path(self.date_dir)
        self.dir = self.date_dir / self.drive
        self.image_dir = self.dir / f"image_{self.camera:02d}" / "data"
        if not self.image_dir.is_dir():
            raise InputError("image folder not found", self.image_dir)
        self.image_paths = _list_images(self.image_dir)
        if not self.image_paths:
            raise InputError("no images in folder", self.image_dir)
        calib = read_calib_cam_to_cam(self.date_dir / "calib_cam_to_cam.txt")
        key = f"P_rect_{self.camera:02d}"
        if key not in calib or calib[key].size != 12:
            raise InputError(f"no 12-number {key} entry", self.date_dir / "calib_cam_to_cam.txt")
        h, w = read_image(self.image_paths[0]).shape[:2]
        self.native_intrinsics = Intrinsics.from_matrix(calib[key].reshape(3, 4)[:3, :3], w, h)
        self.intrinsics = self.native_intrinsics if self.size is None else \
            self.native_intrinsics.resized(self.size[1], self.size[0])
        ts = self.dir / f"image_{self.camera:02d}" / "timestamps.txt"
        self.times = parse_raw_timestamps(ts) if ts.is_file() else np.arange(len(self.image_paths)) * 0.1
        if len(self.times) != len(self.image_paths):
            raise InputError(f"{len(self.times)} timestamps but {len(self.image_paths)} images", ts)

    @property
    def name(self) -> str:
        return f"{self.drive}/image_{self.camera:02d}"

    def __len__(self) -> int:
        return len(self.image_paths)

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(i)
        return make_frame(i, self.times[i], read_image(self.image_paths[i]), self.native_intrinsics,
                          self.size, str(self.image_paths[i]))


def find_raw_drives(root: str | Path) -> list[tuple[Path, str]]:
    """All (date_dir, drive_name) pairs under a KITTI raw root."""
    root = Path(root)
    out = []
    for date_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        for drive in sorted(p for p in date_dir.iterdir() if p.is_dir() and p.name.endswith("_sync")):
            out.append((date_dir, drive.name))
    return out
