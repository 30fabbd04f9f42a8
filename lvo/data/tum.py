"""TUM RGB-D: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, timestamp association, the Kinect cameras.

A TUM RGB-D sequence folder holds ``rgb.txt`` / ``depth.txt`` (``timestamp filename`` per line,
``#`` comments), ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``: the colour camera's
optical centre in the motion-capture world, 100 Hz), and the images.  Depth PNGs are 16-bit
with a factor of 5000 per metre (0 = no value), registered to the colour image.

Association matches each RGB stamp to the nearest stamp of another stream within ``max_diff``
seconds, one-to-one, greedily by time difference (the scheme of the TUM benchmark's
``associate.py``).  The frames of a :class:`TumRgbdSequence` are the RGB images that have a
depth image (all RGB images when there is no ``depth.txt``), so a monocular and an RGB-D run
see the same frames.  Ground truth is given at every frame time that has a motion-capture
sample within ``max_diff`` (:func:`lvo.data.source.ground_truth_at`); the full stream is
``ground_truth_raw``.

The camera: a camera YAML (``camera`` argument, or ``camera.yaml`` in the folder), else the
benchmark's published calibration of the Kinect named by the folder (``freiburg1``/``fr1`` ...):
:data:`TUM_CAMERAS`.  The images are undistorted with precomputed maps and so is the depth
(nearest neighbour, staying registered); frames carry the undistorted pinhole intrinsics.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .calibration import CameraCalibration, read_camera_yaml
from .source import CameraSource, check_image_sizes, check_increasing, find_camera_yaml, ground_truth_at
from .trajectory import Trajectory, read_tum

logger = logging.getLogger(__name__)

TUM_DEPTH_FACTOR = 5000.0

# The TUM RGB-D benchmark's published calibration of its three Kinects (640x480): fx fy cx cy and
# the OpenCV distortion k1 k2 p1 p2 k3 (the freiburg3 images were undistorted at recording).
TUM_CAMERAS = {
    "fr1": CameraCalibration(
        517.3,
        516.5,
        318.6,
        255.3,
        640,
        480,
        (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
        source="TUM freiburg1 defaults",
        key="fr1",
    ),
    "fr2": CameraCalibration(
        520.9,
        521.0,
        325.1,
        249.7,
        640,
        480,
        (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
        source="TUM freiburg2 defaults",
        key="fr2",
    ),
    "fr3": CameraCalibration(535.4, 539.2, 320.1, 247.6, 640, 480, (), source="TUM freiburg3 defaults", key="fr3"),
}
TUM_INTRINSICS = {k: (c.fx, c.fy, c.cx, c.cy) for k, c in TUM_CAMERAS.items()}


def tum_camera_from_name(name: str) -> str | None:
    """``fr1``/``fr2``/``fr3`` from a folder name such as ``rgbd_dataset_freiburg1_rpy``, or None."""
    m = re.search(r"freiburg([123])", name.lower()) or re.search(r"(?:^|[^a-z0-9])fr([123])(?:[^0-9]|$)", name.lower())
    return f"fr{m.group(1)}" if m else None


def read_file_list(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """``timestamp filename`` lines -> (stamps (N,), filenames)."""
    stamps, names, _ = read_file_list_lines(path)
    return stamps, names


def read_file_list_lines(path: str | Path) -> tuple[np.ndarray, list[str], list[int]]:
    """``timestamp filename`` lines -> (stamps (N,), filenames, 1-based line numbers)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    stamps, names, lines = [], [], []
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
        lines.append(lineno)
    return np.array(stamps, dtype=np.float64), names, lines


def associate(
    stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.02, offset: float = 0.0
) -> list[tuple[int, int]]:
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


def _check_listed(folder: Path, list_path: Path, names: list[str], lines: list[int], what: str) -> list[Path]:
    """The files a TUM list names, each present (a missing folder is a layout mix-up)."""
    paths = []
    for name, line in zip(names, lines):
        p = folder / name
        if not p.is_file():
            sub = Path(name).parent
            if str(sub) not in ("", ".") and not (folder / sub).is_dir():
                raise InputError(
                    f"{list_path.name} lists {name} but there is no {sub}/ folder beside it: not a "
                    f"TUM RGB-D sequence folder, or one copied without its {what} images",
                    list_path,
                    line,
                )
            raise InputError(f"{what} image {name} listed here is missing", list_path, line)
        paths.append(p)
    return paths


class TumRgbdSequence(CameraSource):
    """A TUM RGB-D sequence: RGB frames (with an associated depth image where there is ``depth.txt``),
    undistorted, with sensor depth and ground truth at the frame times.

    Args:
        folder: the sequence folder (``rgb.txt`` ...).
        camera: a :class:`CameraCalibration`, a camera YAML path, ``fr1``/``fr2``/``fr3``, or None
            (``camera.yaml`` in the folder, else the Kinect the folder name says).
        max_diff: association tolerance (s), for rgb-depth pairs and ground truth.
        size: (height, width) to resize frames to (intrinsics scaled); None = 640x480 as stored.
        load_depth: attach the depth (metres) to each frame; ``depth(i)`` works either way.
    """

    layout = "tum"

    def __init__(
        self,
        folder: str | Path,
        camera: str | Path | CameraCalibration | None = None,
        max_diff: float = 0.02,
        size: tuple[int, int] | None = None,
        load_depth: bool = True,
    ):
        self.dir = Path(folder)
        if not self.dir.is_dir():
            raise InputError("TUM sequence folder not found", self.dir)
        self.name = self.dir.name
        self.max_diff = float(max_diff)
        self.size = size
        self.load_depth = bool(load_depth)
        rgb_list = self.dir / "rgb.txt"
        self.rgb_stamps, self.rgb_files, rgb_lines = read_file_list_lines(rgb_list)
        if len(self.rgb_stamps) == 0:
            raise InputError("no images listed", rgb_list)
        check_increasing(self.rgb_stamps, rgb_list, rgb_lines)
        rgb_paths = _check_listed(self.dir, rgb_list, self.rgb_files, rgb_lines, "rgb")
        depth_list = self.dir / "depth.txt"
        self.has_depth = depth_list.is_file()
        if self.has_depth:
            self.depth_stamps, self.depth_files, depth_lines = read_file_list_lines(depth_list)
            check_increasing(self.depth_stamps, depth_list, depth_lines)
            depth_paths = _check_listed(self.dir, depth_list, self.depth_files, depth_lines, "depth")
            self.pairs = associate(self.rgb_stamps, self.depth_stamps, max_diff)
            if not self.pairs:
                raise InputError(f"no rgb/depth timestamp pairs within {max_diff} s", depth_list)
        else:
            self.depth_stamps, self.depth_files, depth_paths = np.zeros(0), [], []
            self.pairs = [(i, -1) for i in range(len(self.rgb_stamps))]
        self.rgb_paths = [rgb_paths[i] for i, _ in self.pairs]
        self.depth_paths = [depth_paths[j] for _, j in self.pairs] if self.has_depth else []
        self.times = self.rgb_stamps[[i for i, _ in self.pairs]]
        w, h = check_image_sizes(self.rgb_paths, "rgb image")
        if self.has_depth:
            dw, dh = check_image_sizes(self.depth_paths, "depth image")
            if (dw, dh) != (w, h):
                raise InputError(
                    f"depth images are {dw}x{dh} but rgb images {w}x{h}: depth must be registered to the rgb image",
                    self.depth_paths[0],
                )
        calib = self._calibration(camera)
        self._init_camera(calib, w, h, self.rgb_paths[0])
        self.native_intrinsics = self.intrinsics
        gt_path = self.dir / "groundtruth.txt"
        self.groundtruth: Trajectory | None = None
        if gt_path.is_file():
            self.groundtruth = read_tum(gt_path, duplicates="first")  # refuses stamps out of order
            self.groundtruth.name = "groundtruth"
        self.ground_truth_raw = self.groundtruth
        self._gt = (
            None if self.groundtruth is None else ground_truth_at(self.times, self.groundtruth, max_diff, gt_path)
        )
        if self.groundtruth is not None and self._gt is None:
            logger.warning("%s: no ground-truth sample within %.3f s of any frame", gt_path, max_diff)

    def _calibration(self, camera) -> CameraCalibration:
        if isinstance(camera, CameraCalibration):
            return camera
        if isinstance(camera, str) and camera.lower() in TUM_CAMERAS:
            return TUM_CAMERAS[camera.lower()]
        if camera is not None:
            if isinstance(camera, str) and not Path(camera).suffix:
                raise InputError(f"unknown TUM camera {camera!r} (fr1, fr2, fr3 or a camera YAML file)", self.dir)
            return read_camera_yaml(camera)
        found = find_camera_yaml(self.dir)
        if found is not None:
            return read_camera_yaml(found)
        key = tum_camera_from_name(self.dir.name)
        if key is None:
            raise InputError(
                "no camera calibration: give --camera FILE, put camera.yaml in the folder, or keep the "
                "benchmark's folder name (…freiburg1/2/3…) for the Kinect defaults",
                self.dir,
            )
        logger.info("%s: camera %s (the TUM benchmark's calibration)", self.dir, key)
        return TUM_CAMERAS[key]

    def read_raw(self, i: int) -> np.ndarray:
        from .frames import read_image

        return read_image(self.rgb_paths[i])

    def frame_path(self, i: int) -> str:
        return str(self.rgb_paths[i])

    def read_depth_raw(self, i: int) -> np.ndarray | None:
        p = self.depth_paths[i]
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError("unreadable depth image", p)
        if d.dtype != np.uint16 or d.ndim != 2:
            raise InputError(f"TUM depth must be 16-bit single channel, found {d.dtype} with shape {d.shape}", p)
        return d.astype(np.float32) / TUM_DEPTH_FACTOR

    def groundtruth_at_frames(self, max_diff: float = 0.02) -> tuple[list[int], Trajectory]:
        """Ground-truth poses associated one-to-one with the frames (nearest sample within
        ``max_diff``, the benchmark's association): (frame indices, Trajectory at the frame times)."""
        if self.groundtruth is None:
            raise InputError("no groundtruth.txt", self.dir)
        assert self.groundtruth.timestamps is not None  # groundtruth.txt lines start with the time
        pairs = associate(self.times, self.groundtruth.timestamps, max_diff)
        idx = [i for i, _ in pairs]
        gt = Trajectory(self.groundtruth.poses[[j for _, j in pairs]], self.times[idx], name="groundtruth")
        return idx, gt
