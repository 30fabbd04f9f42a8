"""EuRoC MAV (ASL folder layout): one camera's images, its calibration and the ground truth in its frame.

Layout (the sequence folder, e.g. ``MH_01_easy/``, or its ``mav0/`` given directly)::

    mav0/cam0/data.csv        #timestamp [ns],filename
    mav0/cam0/data/<ns>.png
    mav0/cam0/sensor.yaml     intrinsics [fu fv cu cv], resolution, distortion_model/coefficients, T_BS
    mav0/state_groundtruth_estimate0/data.csv
                              #timestamp, p_RS_R_x, p_RS_R_y, p_RS_R_z, q_RS_w, q_RS_x, q_RS_y, q_RS_z, ...

``T_BS`` is the camera (sensor S) in the body frame B, whose poses the ground truth holds
(``T_w_body``); the camera's ground truth is ``T_w_cam = T_w_body @ T_BS``, at each frame time
(:func:`lvo.data.source.ground_truth_at`, default tolerance 0.02 s: the estimate runs at 200 Hz;
frames before its first sample, as at the start of most sequences, have none).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from .calibration import CameraCalibration, read_camera_yaml
from .frames import read_image
from .source import CameraSource, check_image_sizes, check_increasing, ground_truth_at
from .trajectory import Trajectory

logger = logging.getLogger(__name__)


def _csv_rows(path: Path, min_fields: int, what: str):
    """Data rows of an EuRoC csv (``#`` header skipped): yields (line number, fields)."""
    if not path.is_file():
        raise InputError(f"{what} not found", path)
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = [f.strip() for f in s.split(",")]
        if len(fields) < min_fields:
            raise InputError(
                f"expected at least {min_fields} comma-separated fields, found {len(fields)}", path, lineno
            )
        yield lineno, fields


def read_image_csv(path: Path) -> tuple[np.ndarray, list[str], list[int]]:
    """``cam0/data.csv`` -> (stamps in ns (N,) int64, file names, line numbers)."""
    stamps, names, lines = [], [], []
    for lineno, fields in _csv_rows(path, 2, "camera image list"):
        try:
            stamps.append(int(fields[0]))
        except ValueError:
            raise InputError(f"bad timestamp {fields[0]!r} (integer nanoseconds expected)", path, lineno) from None
        names.append(fields[1])
        lines.append(lineno)
    if not stamps:
        raise InputError("no images listed", path)
    return np.array(stamps, dtype=np.int64), names, lines


def read_groundtruth_csv(path: Path) -> tuple[Trajectory, list[int]]:
    """``state_groundtruth_estimate0/data.csv`` -> body poses T_w_body with timestamps (s), line numbers."""
    rows, lines = [], []
    for lineno, fields in _csv_rows(path, 8, "ground truth"):
        try:
            t = int(fields[0])
            vals = np.array([float(f) for f in fields[1:8]])
        except ValueError:
            raise InputError("not a number in a ground-truth line", path, lineno) from None
        if not np.all(np.isfinite(vals)):
            raise InputError("non-finite value in a ground-truth line", path, lineno)
        q = vals[3:7]
        if not np.isclose(np.linalg.norm(q), 1.0, atol=1e-3):
            raise InputError(f"quaternion is not unit length (norm {np.linalg.norm(q):.4f})", path, lineno)
        rows.append((t, vals))
        lines.append(lineno)
    if not rows:
        raise InputError("no poses in file", path)
    t_ns = np.array([r[0] for r in rows], dtype=np.int64)
    v = np.array([r[1] for r in rows])
    poses = np.tile(np.eye(4), (len(v), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(v[:, [4, 5, 6, 3]]).as_matrix()  # EuRoC w x y z -> scipy x y z w
    poses[:, :3, 3] = v[:, :3]
    return Trajectory(poses, t_ns / 1e9, name="groundtruth"), lines


def read_T_BS(path: Path) -> np.ndarray:
    """``T_BS`` of a ``sensor.yaml`` (the sensor in the body frame) as a checked 4x4 rigid transform."""
    import yaml

    try:
        d = yaml.safe_load(path.read_text(errors="replace"))
    except FileNotFoundError:
        raise InputError("sensor.yaml not found", path) from None
    except yaml.YAMLError:
        raise InputError("not valid YAML", path) from None
    node = d.get("T_BS") if isinstance(d, dict) else None
    if node is None:
        raise InputError("missing key 'T_BS'", path)
    data = node.get("data") if isinstance(node, dict) else node
    try:
        T = np.asarray(data, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise InputError("key 'T_BS' must hold 16 numbers", path) from None
    R = T[:3, :3]
    if not (
        np.all(np.isfinite(T))
        and np.allclose(T[3], [0, 0, 0, 1])
        and np.allclose(R @ R.T, np.eye(3), atol=1e-4)
        and np.linalg.det(R) > 0
    ):
        raise InputError("key 'T_BS' is not a rigid transform", path)
    return T


class EurocSequence(CameraSource):
    """One camera of an EuRoC MAV sequence, undistorted, with ground truth in the camera frame.

    Args:
        folder: the sequence folder (holding ``mav0/``) or ``mav0/`` itself.
        camera: ``cam0`` or ``cam1``.
        calibration: replaces the intrinsics and distortion of ``sensor.yaml`` (``T_BS`` is
            still read from it for the ground truth).
        max_diff: ground-truth tolerance (s).
        size: (height, width) to resize frames to; None = as stored.
    """

    layout = "euroc"

    def __init__(
        self,
        folder: str | Path,
        camera: str = "cam0",
        calibration: CameraCalibration | None = None,
        max_diff: float = 0.02,
        size: tuple[int, int] | None = None,
    ):
        folder = Path(folder)
        mav = folder / "mav0" if (folder / "mav0").is_dir() else folder
        self.dir = folder
        self.name = (mav.parent.name if mav.name == "mav0" and mav == folder else folder.name) or "euroc"
        self.size = size
        cam_dir = mav / str(camera)
        if not cam_dir.is_dir():
            avail = (
                sorted(p.name for p in mav.iterdir() if p.is_dir() and p.name.startswith("cam")) if mav.is_dir() else []
            )
            raise InputError(f"no camera folder {camera!r} (available: {', '.join(avail) or 'none'})", mav)
        self.camera = str(camera)
        data_csv = cam_dir / "data.csv"
        self.times_ns, files, lines = read_image_csv(data_csv)
        check_increasing(self.times_ns.astype(np.float64), data_csv, lines)
        if not (cam_dir / "data").is_dir():
            raise InputError(f"{data_csv.name} lists images but there is no data/ folder beside it", data_csv)
        self.image_paths = []
        for name, line in zip(files, lines):
            p = cam_dir / "data" / name
            if not p.is_file():
                raise InputError(f"image {name} listed here is missing from data/", data_csv, line)
            self.image_paths.append(p)
        self.times = self.times_ns / 1e9
        sensor = cam_dir / "sensor.yaml"
        calib = calibration if calibration is not None else read_camera_yaml(sensor)
        w, h = check_image_sizes(self.image_paths)
        self._init_camera(calib, w, h, self.image_paths[0])
        gt_path = mav / "state_groundtruth_estimate0" / "data.csv"
        self._gt = None
        self.ground_truth_raw = None
        if gt_path.is_file():
            body, gt_lines = read_groundtruth_csv(gt_path)
            check_increasing(body.timestamps, gt_path, gt_lines, "ground-truth timestamps")
            self.T_BS = read_T_BS(sensor)
            self.ground_truth_raw = Trajectory(body.poses @ self.T_BS, body.timestamps, name="groundtruth")
            self._gt = ground_truth_at(self.times, self.ground_truth_raw, max_diff, gt_path)
            if self._gt is None:
                logger.warning("%s: no ground-truth sample within %.3f s of any frame", gt_path, max_diff)

    def read_raw(self, i: int) -> np.ndarray:
        return read_image(self.image_paths[i])

    def frame_path(self, i: int) -> str:
        return str(self.image_paths[i])
