"""Trajectories and their files: KITTI (12 numbers a line, or 13 with a leading frame index), TUM
(``t tx ty tz qx qy qz qw``) and EuRoC ground truth (``state_groundtruth_estimate0/data.csv``).

A :class:`Trajectory` holds camera poses ``T_w_i`` (N, 4, 4), optional timestamps (N,) and, for
KITTI files written by learned-VO tools (``frame r00 r01 r02 tx r10 ... tz``, frames may be missing
at the start or anywhere), the frame indices (N,).  Without the index a KITTI file means one pose
per frame, frames 0..N-1.
Readers check every line and raise :class:`lvo.errors.InputError` naming the file and line.
Writers print numbers with ``repr`` precision (17 significant digits), so a write followed by
a read gives back the same float64 values; files are written atomically.  The formats are
those evo's ``file_interface`` reads: ``#`` lines are comments, fields separated by spaces.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..fileio import atomic_write_text

logger = logging.getLogger(__name__)


@dataclass
class Trajectory:
    poses: np.ndarray  # (N, 4, 4) T_w_i
    timestamps: np.ndarray | None = None  # (N,) seconds
    name: str = ""
    meta: dict = field(default_factory=dict)
    frame_ids: np.ndarray | None = None  # (N,) int64, strictly increasing; None = frames 0..N-1

    def __post_init__(self):
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if self.timestamps is not None:
            self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
            if len(self.timestamps) != len(self.poses):
                raise ValueError("timestamps and poses differ in length")
        if self.frame_ids is not None:
            ids = np.asarray(self.frame_ids).reshape(-1)
            if len(ids) != len(self.poses):
                raise ValueError("frame_ids and poses differ in length")
            if ids.size and (not np.issubdtype(ids.dtype, np.integer) or ids[0] < 0 or np.any(np.diff(ids) <= 0)):
                raise ValueError("frame_ids must be non-negative integers, strictly increasing")
            self.frame_ids = ids.astype(np.int64)

    @property
    def frames(self) -> np.ndarray:
        """The frame index of each pose (N,): ``frame_ids``, or 0..N-1 for a file without an index."""
        return np.arange(len(self.poses)) if self.frame_ids is None else self.frame_ids

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def path_lengths(self) -> np.ndarray:
        """Cumulative distance travelled at each pose (N,)."""
        d = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(d)])

    def to_evo(self):
        """An evo PoseTrajectory3D (with timestamps) or PosePath3D (without)."""
        from evo.core.trajectory import PosePath3D, PoseTrajectory3D

        if self.timestamps is None:
            return PosePath3D(poses_se3=list(self.poses))
        return PoseTrajectory3D(poses_se3=list(self.poses), timestamps=self.timestamps.copy())


def _numbers(path: Path, lineno: int, text: str, expected: tuple[int, ...], what: str) -> np.ndarray:
    fields = text.split()
    if len(fields) not in expected:
        want = " or ".join(str(e) for e in expected)
        raise InputError(f"expected {want} numbers per line for a {what} file, found {len(fields)}", path, lineno)
    try:
        vals = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        raise InputError(f"not a number in a {what} line: {text.strip()[:60]!r}", path, lineno) from None
    if not np.all(np.isfinite(vals)):
        raise InputError(f"non-finite value in a {what} line", path, lineno)
    return vals


def data_line_numbers(path: str | Path) -> list[int]:
    """The 1-based numbers of a text file's data lines (not blank, not ``#``)."""
    return [n for n, _ in _data_lines(Path(path))]


def _data_lines(path: Path):
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read file ({exc.__class__.__name__})", path) from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield lineno, s


def read_kitti(path: str | Path, timestamps: np.ndarray | None = None) -> Trajectory:
    """Read a KITTI pose file: 3x4 row-major ``T_w_i`` per line (12 numbers), or a frame index and
    then the 12 numbers (13 a line, as learned-VO tools and the kitti-odom-eval toolbox write).

    All lines must have the same layout.  Frame indices must be non-negative integers, strictly
    increasing; they are kept in ``frame_ids``.  ``timestamps`` are per frame of the sequence: one
    per pose without an index, indexed by frame with one.  Bad lines -> InputError(file, line).
    """
    path = Path(path)
    rows, ids = [], []
    layout = None  # (number of fields, first line with that layout)
    last = None  # (frame index, line)
    for n, s in _data_lines(path):
        vals = _numbers(path, n, s, (12, 13), "KITTI pose")
        if layout is None:
            layout = (len(vals), n)
        elif len(vals) != layout[0]:
            raise InputError(
                f"{len(vals)} numbers on this line but {layout[0]} on line {layout[1]}: a KITTI "
                "pose file has a frame index on every line or on none",
                path,
                n,
            )
        if len(vals) == 13:
            idx = vals[0]
            if not (idx >= 0 and float(idx).is_integer()):
                raise InputError(f"frame index must be a non-negative integer, found {s.split()[0]!r}", path, n)
            idx = int(idx)
            if last is not None and idx == last[0]:
                raise InputError(f"duplicate frame index {idx} (also on line {last[1]})", path, n)
            if last is not None and idx < last[0]:
                raise InputError(
                    f"frame index {idx} after {last[0]} (line {last[1]}): frame indices must increase", path, n
                )
            last = (idx, n)
            ids.append(idx)
            vals = vals[1:]
        rows.append(vals)
    if not rows:
        raise InputError("no poses in file", path)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = np.array(rows).reshape(-1, 3, 4)
    check_rotations(poses[:, :3, :3], path, [n for n, _ in _data_lines(path)])
    frame_ids = np.array(ids, dtype=np.int64) if ids else None
    if timestamps is not None:
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if frame_ids is None and len(timestamps) != len(poses):
            raise InputError(f"{len(poses)} poses but {len(timestamps)} timestamps", path)
        if frame_ids is not None:
            if frame_ids[-1] >= len(timestamps):
                raise InputError(f"frame index {frame_ids[-1]} but only {len(timestamps)} timestamps", path)
            timestamps = timestamps[frame_ids]
    return Trajectory(poses, timestamps, name=path.name, frame_ids=frame_ids)


#: largest |R^T R - I| (Frobenius) of a rotation read from a file (files carry 6-9 digits)
ROTATION_TOL = 1e-3


def check_rotations(R: np.ndarray, path: Path, lines: list[int]) -> None:
    """Refuse rotations that are not rotations: not orthonormal within :data:`ROTATION_TOL`, or a reflection."""
    R = np.asarray(R, dtype=np.float64)
    err = np.linalg.norm(np.swapaxes(R, 1, 2) @ R - np.eye(3), axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero(~(err <= ROTATION_TOL) | ~(det > 0))
    if len(bad):
        k = int(bad[0])
        why = (
            f"determinant {det[k]:.4f} (a reflection, not a rotation)"
            if det[k] <= 0
            else f"|R^T R - I| = {err[k]:.2e} (not orthonormal within {ROTATION_TOL:g})"
        )
        raise InputError(f"rotation is not a rotation: {why}", path, lines[k] if k < len(lines) else None)


def read_tum(path: str | Path, duplicates: str = "refuse") -> Trajectory:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw`` per line).

    Timestamps must not decrease: a file out of time order would pair the wrong poses in the
    relative metrics, so it is refused, naming both lines.  A repeated timestamp is refused too
    (``duplicates="refuse"``: an estimate would count the frame twice), or, for a reference
    (``"first"``), the later line is dropped with a warning: motion-capture files of the benchmark
    itself repeat a millisecond stamp now and then (fr2/desk once)."""
    if duplicates not in ("refuse", "first"):
        raise ValueError(f"duplicates must be refuse or first, got {duplicates!r}")
    path = Path(path)
    rows = []
    last = None  # (stamp, line)
    for n, s in _data_lines(path):
        vals = _numbers(path, n, s, (8,), "TUM trajectory")
        q = vals[4:8]
        if not np.isclose(np.linalg.norm(q), 1.0, atol=1e-3):
            raise InputError(f"quaternion is not unit length (norm {np.linalg.norm(q):.4f})", path, n)
        if last is not None and vals[0] < last[0]:
            raise InputError(
                f"timestamp out of order: {float(vals[0])!r} after {float(last[0])!r} on line {last[1]} "
                "(TUM files must be sorted by time)",
                path,
                n,
            )
        if last is not None and vals[0] == last[0]:
            if duplicates == "refuse":
                raise InputError(f"duplicate timestamp {float(vals[0])!r} (also on line {last[1]})", path, n)
            logger.warning(
                "%s:%d: duplicate timestamp %r (also on line %d): this line is left out",
                path,
                n,
                float(vals[0]),
                last[1],
            )
            continue
        last = (vals[0], n)
        rows.append(vals)
    if not rows:
        raise InputError("no poses in file", path)
    arr = np.array(rows)
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(arr[:, 4:8]).as_matrix()  # scipy: x, y, z, w
    poses[:, :3, 3] = arr[:, 1:4]
    return Trajectory(poses, arr[:, 0], name=path.name)


def read_times(path: str | Path) -> np.ndarray:
    """KITTI ``times.txt``: one timestamp (s) per line."""
    path = Path(path)
    vals = [_numbers(path, n, s, (1,), "times")[0] for n, s in _data_lines(path)]
    return np.array(vals, dtype=np.float64)


def _fmt(x: float) -> str:
    return repr(float(x))


def format_kitti(traj: Trajectory) -> str:
    """KITTI lines; with ``frame_ids`` each line starts with the frame index (13 numbers)."""
    if traj.frame_ids is None:
        return "".join(" ".join(_fmt(v) for v in T[:3, :4].ravel()) + "\n" for T in traj.poses)
    return "".join(
        f"{int(i)} " + " ".join(_fmt(v) for v in T[:3, :4].ravel()) + "\n" for i, T in zip(traj.frame_ids, traj.poses)
    )


def format_tum(traj: Trajectory) -> str:
    if traj.timestamps is None:
        raise ValueError("a TUM file needs timestamps")
    q = Rotation.from_matrix(traj.poses[:, :3, :3]).as_quat()  # x, y, z, w
    lines = []
    for t, T, qq in zip(traj.timestamps, traj.poses, q):
        lines.append(" ".join(_fmt(v) for v in (t, *T[:3, 3], *qq)) + "\n")
    return "".join(lines)


def write_kitti(path: str | Path, traj: Trajectory) -> None:
    atomic_write_text(path, format_kitti(traj))


def write_tum(path: str | Path, traj: Trajectory) -> None:
    atomic_write_text(path, format_tum(traj))


# --- EuRoC ground truth ---------------------------------------------------------------------------


def read_euroc_groundtruth(path: str | Path) -> Trajectory:
    """EuRoC MAV ground truth (``mav0/state_groundtruth_estimate0/data.csv``): the BODY (IMU) frame
    ``T_W_B`` at 200 Hz.  Lines ``timestamp [ns], p_x, p_y, p_z [m], q_w, q_x, q_y, q_z, ...`` (the
    velocity and bias columns after the quaternion are ignored), ``#`` lines are comments.

    Returns body poses with timestamps in seconds (``ns * 1e-9``); :func:`camera_trajectory` turns
    them into camera poses with the camera's ``T_BS``.  Bad lines -> InputError(file, line).
    """
    path = Path(path)
    stamps, rows = [], []
    prev = None
    for n, s in _data_lines(path):
        fields = [f.strip() for f in s.split(",")]
        if len(fields) < 8:
            raise InputError(
                f"expected at least 8 comma-separated values (timestamp, position, quaternion w x y z) "
                f"in a EuRoC ground-truth line, found {len(fields)}",
                path,
                n,
            )
        try:
            ns = int(fields[0])
            vals = np.array([float(f) for f in fields[1:8]], dtype=np.float64)
        except ValueError:
            raise InputError(f"not a number in a EuRoC ground-truth line: {s[:60]!r}", path, n) from None
        if not np.all(np.isfinite(vals)):
            raise InputError("non-finite value in a EuRoC ground-truth line", path, n)
        if not np.isclose(np.linalg.norm(vals[3:7]), 1.0, atol=1e-3):
            raise InputError(f"quaternion is not unit length (norm {np.linalg.norm(vals[3:7]):.4f})", path, n)
        if prev is not None and ns <= prev[0]:
            raise InputError(f"timestamp {ns} does not increase (line {prev[1]} has {prev[0]})", path, n)
        prev = (ns, n)
        stamps.append(ns)
        rows.append(vals)
    if not rows:
        raise InputError("no poses in file", path)
    arr = np.array(rows)
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(arr[:, [4, 5, 6, 3]]).as_matrix()  # w x y z -> scipy x y z w
    poses[:, :3, 3] = arr[:, 0:3]
    return Trajectory(poses, np.array(stamps, dtype=np.int64) * 1e-9, name=path.name)


def read_sensor_extrinsics(path: str | Path, key: str = "T_BS") -> np.ndarray:
    """The 4x4 sensor-to-body transform ``T_BS`` of a EuRoC ``sensor.yaml`` (``cam0/sensor.yaml``):
    ``T_BS: {rows: 4, cols: 4, data: [16 numbers, row-major]}``; it maps sensor (camera)
    coordinates into the body frame.  Missing or malformed -> InputError naming the file and key.
    """
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"cannot read sensor YAML ({exc.__class__.__name__})", path) from None
    node = doc.get(key) if isinstance(doc, dict) else None
    if node is None:
        raise InputError(f"no {key} in the sensor YAML", path)
    data = node.get("data") if isinstance(node, dict) else node
    try:
        T = np.array(data, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise InputError(f"{key}.data must hold 16 numbers (a 4x4 matrix, row-major)", path) from None
    if isinstance(node, dict) and (node.get("rows", 4) != 4 or node.get("cols", 4) != 4):
        raise InputError(f"{key} must be 4x4, found rows {node.get('rows')} cols {node.get('cols')}", path)
    R = T[:3, :3]
    if (
        not np.all(np.isfinite(T))
        or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9)
        or not np.allclose(R @ R.T, np.eye(3), atol=1e-5)
        or np.linalg.det(R) < 0
    ):
        raise InputError(f"{key} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)", path)
    return T


def camera_trajectory(body: Trajectory, T_BS: np.ndarray, name: str | None = None) -> Trajectory:
    """Camera poses ``T_W_C = T_W_B T_BS`` from body poses and the camera-to-body transform."""
    return Trajectory(
        body.poses @ np.asarray(T_BS, dtype=np.float64),
        None if body.timestamps is None else body.timestamps.copy(),
        name=body.name if name is None else name,
        meta=dict(body.meta),
    )


FORMATS = ("kitti", "tum", "euroc")


def read_trajectory(
    path: str | Path, fmt: str, timestamps: np.ndarray | None = None, reference: bool = False
) -> Trajectory:
    """Read a trajectory file: ``kitti`` (with or without a frame index), ``tum`` or ``euroc``
    (EuRoC ground truth, body frame: see :func:`read_euroc_groundtruth`).  ``reference``: a ground
    truth, whose repeated TUM timestamps are dropped (:func:`read_tum`) rather than refused."""
    if fmt == "kitti":
        return read_kitti(path, timestamps)
    if fmt == "tum":
        return read_tum(path, duplicates="first" if reference else "refuse")
    if fmt == "euroc":
        return read_euroc_groundtruth(path)
    raise InputError(f"unknown trajectory format {fmt!r} (kitti, tum or euroc)", path)
