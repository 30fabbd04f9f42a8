"""Trajectories and their files: KITTI (12 numbers a line) and TUM (``t tx ty tz qx qy qz qw``).

A :class:`Trajectory` holds camera poses ``T_w_i`` (N, 4, 4) and optional timestamps (N,).
Readers check every line and raise :class:`lvo.errors.InputError` naming the file and line.
Writers print numbers with ``repr`` precision (17 significant digits), so a write followed by
a read gives back the same float64 values; files are written atomically.  The formats are
those evo's ``file_interface`` reads: ``#`` lines are comments, fields separated by spaces.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..fileio import atomic_write_text


@dataclass
class Trajectory:
    poses: np.ndarray  # (N, 4, 4) T_w_i
    timestamps: np.ndarray | None = None  # (N,) seconds
    name: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if self.timestamps is not None:
            self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
            if len(self.timestamps) != len(self.poses):
                raise ValueError("timestamps and poses differ in length")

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
    """Read a KITTI pose file (3x4 row-major ``T_w_i`` per line)."""
    path = Path(path)
    rows = [_numbers(path, n, s, (12,), "KITTI pose") for n, s in _data_lines(path)]
    if not rows:
        raise InputError("no poses in file", path)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = np.array(rows).reshape(-1, 3, 4)
    if timestamps is not None and len(timestamps) != len(poses):
        raise InputError(f"{len(poses)} poses but {len(timestamps)} timestamps", path)
    return Trajectory(poses, timestamps, name=path.name)


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw`` per line)."""
    path = Path(path)
    rows = []
    for n, s in _data_lines(path):
        vals = _numbers(path, n, s, (8,), "TUM trajectory")
        q = vals[4:8]
        if not np.isclose(np.linalg.norm(q), 1.0, atol=1e-3):
            raise InputError(f"quaternion is not unit length (norm {np.linalg.norm(q):.4f})", path, n)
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
    return "".join(" ".join(_fmt(v) for v in T[:3, :4].ravel()) + "\n" for T in traj.poses)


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


def read_trajectory(path: str | Path, fmt: str, timestamps: np.ndarray | None = None) -> Trajectory:
    if fmt == "kitti":
        return read_kitti(path, timestamps)
    if fmt == "tum":
        return read_tum(path)
    raise InputError(f"unknown trajectory format {fmt!r} (kitti or tum)", path)
