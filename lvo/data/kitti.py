"""KITTI odometry and KITTI raw readers.

KITTI odometry layout::

    ROOT/sequences/<name>/image_0|image_2/000000.png ...   (gray left / colour left)
    ROOT/sequences/<name>/calib.txt   P0..P3 (3x4 each, 12 numbers), Tr optional
    ROOT/sequences/<name>/times.txt   one timestamp per frame
    ROOT/sequences/<name>/depth/*.png optional ground-truth depth (lvo's synthetic world)
    ROOT/poses/<name>.txt             ground-truth T_w_i, 12 numbers a line (optional)

KITTI raw layout::

    DATE/calib_cam_to_cam.txt, calib_imu_to_velo.txt, calib_velo_to_cam.txt
    DATE/DATE_drive_NNNN_sync/image_0X/data/*.png, image_0X/timestamps.txt
    DATE/DATE_drive_NNNN_sync/oxts/data/*.txt   (GPS/IMU: lat lon alt roll pitch yaw ...)

Raw drives get camera ground truth from the oxts: each GPS/IMU fix becomes an IMU pose (the
KITTI devkit's ``convertOxtsToPose``: a Mercator projection whose scale is that of the first
frame's latitude, rotation ``Rz(yaw) Ry(pitch) Rx(roll)``), and the IMU poses become camera
poses through ``calib_imu_to_velo.txt`` and ``calib_velo_to_cam.txt`` (and the rectification
``R_rect_00`` and the rectified camera's offset ``P_rect_0X``), the first camera pose the identity.

Frames are read lazily: a sequence object holds file names only.  Opening one checks what can
be checked without decoding frames: the camera matrix (finite, positive focal lengths,
principal point inside the image), every image's size (header reads) and the timestamps
(strictly increasing).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.camera import Intrinsics, check_intrinsics
from .frames import Frame, make_frame, read_depth_png, read_image
from .source import check_image_sizes, check_increasing, read_frame_times
from .trajectory import Trajectory, read_kitti

logger = logging.getLogger(__name__)

_IMG_EXT = (".png", ".jpg", ".jpeg")


class CalibEntries(dict[str, np.ndarray]):
    """{KEY: numbers} read from a calibration file, with ``lines[KEY]``, the 1-based line of each."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lines: dict[str, int] = {}


def read_calib(path: str | Path) -> CalibEntries:
    """Parse a KITTI odometry ``calib.txt``: ``KEY: 12 numbers`` per line -> {KEY: (3, 4)}
    (a :class:`CalibEntries`, which also knows each key's line)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("calibration file not found", path)
    out = CalibEntries()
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
        out.lines[key.strip()] = lineno
    if not any(k.startswith("P") for k in out):
        raise InputError("no projection matrix (P0..P3) in calibration file", path)
    return out


def _list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError("image folder not found", folder)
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
        check_readable: refuse, when opening, an image whose header cannot be read (otherwise
            it is refused when its frame is read); image sizes are compared either way.
            :meth:`from_dir` (``open_input``) checks by default.
    """

    layout = "kitti_odometry"
    ground_truth_starts_at_identity = True

    def __init__(
        self,
        root: str | Path,
        name: str,
        camera: int | None = None,
        size: tuple[int, int] | None = None,
        load_depth: bool = True,
        check_readable: bool = False,
    ):
        self.root = Path(root)
        self.name = str(name)
        self.dir = self.root / "sequences" / self.name
        if not self.dir.is_dir():
            avail = available_sequences(self.root)
            hint = f" (available: {', '.join(avail[:20])})" if avail else " (no sequences/ folder there)"
            raise InputError(f"sequence {self.name!r} not found{hint}", self.dir)
        self._open(self.root / "poses" / f"{self.name}.txt", camera, size, load_depth, check_readable)

    @classmethod
    def from_dir(
        cls,
        folder: str | Path,
        camera: int | None = None,
        size: tuple[int, int] | None = None,
        load_depth: bool = True,
        check_readable: bool = True,
    ) -> KittiOdometrySequence:
        """The sequence in ``folder`` (``.../sequences/NN``; poses from ``../../poses/NN.txt`` where the
        folder sits in a ``sequences/`` folder)."""
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError("sequence folder not found", folder)
        self = cls.__new__(cls)
        self.dir = folder
        self.name = folder.name
        self.root = folder.parent.parent if folder.parent.name == "sequences" else folder.parent
        pose_path = self.root / "poses" / f"{self.name}.txt" if folder.parent.name == "sequences" else None
        self._open(pose_path, camera, size, load_depth, check_readable)
        return self

    def _open(self, pose_path: Path | None, camera, size, load_depth, check_readable) -> None:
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
        calib_path = self.dir / "calib.txt"
        calib = read_calib(calib_path)
        key = f"P{self.camera}"
        if key not in calib:
            raise InputError(f"calibration has no {key} for camera {self.camera}", calib_path)
        self.calib = calib
        # header reads: one size for all frames
        w, h = check_image_sizes(self.image_paths, unreadable="raise" if check_readable else "skip")
        self.native_intrinsics = Intrinsics.from_matrix(calib[key][:3, :3], w, h)
        check_intrinsics(self.native_intrinsics, calib_path, key, getattr(calib, "lines", {}).get(key))
        self.size = size
        self.intrinsics = self.native_intrinsics if size is None else self.native_intrinsics.resized(size[1], size[0])
        times_path = self.dir / "times.txt"
        if times_path.is_file():
            self.times = read_frame_times(times_path, len(self.image_paths), f"in {self.image_dir}")
        else:
            self.times = np.arange(len(self.image_paths)) * 0.1
        self.pose_path = pose_path
        self._gt: Trajectory | None = None
        if pose_path is not None and pose_path.is_file():
            gt = read_kitti(pose_path)
            if len(gt) != len(self.image_paths):
                raise InputError(f"{len(gt)} poses but {len(self.image_paths)} images in {self.image_dir}", pose_path)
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
        return make_frame(
            i, self.times[i], self.read_raw(i), self.native_intrinsics, self.size, str(self.image_paths[i]), depth
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


# --------------------------------------------------------------------------- KITTI raw
def read_calib_cam_to_cam(path: str | Path) -> CalibEntries:
    """Parse a KITTI raw calibration file (``KEY: numbers``; ``calib_time`` is skipped) -> a
    :class:`CalibEntries` {KEY: flat numbers} that also knows each key's line."""
    path = Path(path)
    if not path.is_file():
        raise InputError("calibration file not found", path)
    out = CalibEntries()
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        key, sep, rest = line.partition(":")
        if not sep or key.strip() == "calib_time":
            continue
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise InputError(f"not a number in calibration entry {key.strip()!r}", path, lineno) from None
        out.lines[key.strip()] = lineno
    return out


def read_rigid_calib(path: str | Path) -> np.ndarray:
    """A KITTI raw rigid transform (``calib_imu_to_velo.txt``, ``calib_velo_to_cam.txt``: ``R:`` 9
    numbers row-major, ``T:`` 3) -> 4x4 ``T_to_from`` (maps points of the first sensor into the
    second)."""
    path = Path(path)
    c = read_calib_cam_to_cam(path)
    for key, n in (("R", 9), ("T", 3)):
        if key not in c:
            raise InputError(f"missing entry {key!r}", path)
        if c[key].size != n or not np.all(np.isfinite(c[key])):
            raise InputError(f"entry {key!r} must hold {n} finite numbers", path, c.lines.get(key))
    R = c["R"].reshape(3, 3)
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0):
        raise InputError("entry 'R' is not a rotation matrix", path, c.lines.get("R"))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c["T"]
    return T


OXTS_EARTH_RADIUS = 6378137.0  # m, the KITTI devkit's (WGS-84 equatorial radius)


def read_oxts(folder: str | Path, count: int | None = None) -> np.ndarray:
    """The ``oxts/data/*.txt`` packets of a drive -> (N, K) array (lat, lon, alt, roll, pitch, yaw, ...)."""
    folder = Path(folder)
    files = sorted(folder.glob("*.txt")) if folder.is_dir() else []
    if not files:
        raise InputError("no oxts packets (*.txt)", folder)
    if count is not None and len(files) != count:
        raise InputError(f"{len(files)} oxts packets but {count} images", folder)
    rows = []
    for f in files:
        fields = f.read_text(errors="replace").split()
        try:
            vals = np.array([float(v) for v in fields])
        except ValueError:
            raise InputError("not a number in an oxts packet", f, 1) from None
        if len(vals) < 6 or not np.all(np.isfinite(vals[:6])):
            raise InputError("an oxts packet needs finite lat lon alt roll pitch yaw first", f, 1)
        rows.append(vals[:6])
    return np.array(rows)


def oxts_to_imu_poses(oxts: np.ndarray) -> np.ndarray:
    """GPS/IMU fixes (N, >= 6: lat, lon [deg], alt [m], roll, pitch, yaw [rad]) -> IMU poses
    T_w_imu (N, 4, 4), the first the identity.

    The KITTI devkit's ``convertOxtsToPose``: positions from a Mercator projection with the scale
    ``cos(lat_0)`` of the first fix (x east, y north, z up), rotation ``Rz(yaw) Ry(pitch) Rx(roll)``.
    """
    oxts = np.asarray(oxts, dtype=np.float64)
    lat, lon, alt, roll, pitch, yaw = (oxts[:, k] for k in range(6))
    scale = np.cos(np.deg2rad(lat[0]))
    er = OXTS_EARTH_RADIUS
    t = np.stack([scale * er * np.deg2rad(lon), scale * er * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0)), alt], -1)
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    n = len(oxts)
    Rx = np.tile(np.eye(3), (n, 1, 1))
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = cr, -sr, sr, cr
    Ry = np.tile(np.eye(3), (n, 1, 1))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 2, 0], Ry[:, 2, 2] = cp, sp, -sp, cp
    Rz = np.tile(np.eye(3), (n, 1, 1))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = cy, -sy, sy, cy
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rz @ Ry @ Rx
    T[:, :3, 3] = t
    return np.linalg.inv(T[0]) @ T


def parse_raw_timestamps(path: str | Path) -> np.ndarray:
    """KITTI raw ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff``) -> seconds from the first."""
    return _raw_timestamps(path)[0]


def _raw_timestamps(path: str | Path) -> tuple[np.ndarray, list[int]]:
    path = Path(path)
    from datetime import UTC, datetime

    stamps, lines = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        m = re.match(r"(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})(?:\.(\d+))?$", s)
        if not m:
            raise InputError("not a KITTI raw timestamp", path, lineno)
        base = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").replace(tzinfo=UTC).timestamp()
        frac = float("0." + m.group(2)) if m.group(2) else 0.0
        stamps.append(base + frac)
        lines.append(lineno)
    t = np.array(stamps)
    return (t - t[0] if len(t) else t), lines


@dataclass
class KittiRawDrive:
    """One KITTI raw drive and camera: ``<date>/<date>_drive_<id>_sync/image_0X/data/*.png``.

    ``ground_truth`` (read on first use; :func:`lvo.data.source.open_input` reads it when
    opening) holds the camera poses from the drive's oxts, the first the identity; None when
    the drive has no ``oxts/`` folder.  ``check_readable`` refuses unreadable image headers
    when opening (otherwise when the frame is read).
    """

    date_dir: Path
    drive: str
    camera: int = 2
    size: tuple[int, int] | None = None
    check_readable: bool = False

    layout = "kitti_raw"
    ground_truth_starts_at_identity = True
    has_depth = False

    def __post_init__(self) -> None:
        self.date_dir = Path(self.date_dir)
        self.dir = self.date_dir / self.drive
        self.image_dir = self.dir / f"image_{self.camera:02d}" / "data"
        if not self.image_dir.is_dir():
            raise InputError("image folder not found", self.image_dir)
        self.image_paths = _list_images(self.image_dir)
        if not self.image_paths:
            raise InputError("no images in folder", self.image_dir)
        calib_path = self.date_dir / "calib_cam_to_cam.txt"
        calib = read_calib_cam_to_cam(calib_path)
        key = f"P_rect_{self.camera:02d}"
        if key not in calib or calib[key].size != 12:
            raise InputError(f"no 12-number {key} entry", calib_path)
        self.calib = calib
        w, h = check_image_sizes(self.image_paths, unreadable="raise" if self.check_readable else "skip")
        self.native_intrinsics = Intrinsics.from_matrix(calib[key].reshape(3, 4)[:3, :3], w, h)
        check_intrinsics(self.native_intrinsics, calib_path, key, calib.lines.get(key))
        self.intrinsics = (
            self.native_intrinsics if self.size is None else self.native_intrinsics.resized(self.size[1], self.size[0])
        )
        ts = self.dir / f"image_{self.camera:02d}" / "timestamps.txt"
        if ts.is_file():
            self.times, lines = _raw_timestamps(ts)
            if len(self.times) != len(self.image_paths):
                raise InputError(f"{len(self.times)} timestamps but {len(self.image_paths)} images", ts)
            check_increasing(self.times, ts, lines)
        else:
            self.times = np.arange(len(self.image_paths)) * 0.1
        self._gt: Trajectory | None = None
        self._gt_read = False

    @property
    def name(self) -> str:
        """``<drive>_image_0X``: usable as a file-name stem (output files are named after it)."""
        return f"{self.drive}_image_{self.camera:02d}"

    def camera_from_imu(self) -> np.ndarray:
        """T_cam_imu: IMU coordinates -> this rectified camera's (``calib_imu_to_velo.txt``,
        ``calib_velo_to_cam.txt``, ``R_rect_00`` and the offset in ``P_rect_0X``)."""
        T_velo_imu = read_rigid_calib(self.date_dir / "calib_imu_to_velo.txt")
        T_cam0_velo = read_rigid_calib(self.date_dir / "calib_velo_to_cam.txt")
        calib_path = self.date_dir / "calib_cam_to_cam.txt"
        if "R_rect_00" not in self.calib or self.calib["R_rect_00"].size != 9:
            raise InputError("no 9-number R_rect_00 entry", calib_path)
        R_rect = np.eye(4)
        R_rect[:3, :3] = self.calib["R_rect_00"].reshape(3, 3)
        P = self.calib[f"P_rect_{self.camera:02d}"].reshape(3, 4)
        offset = np.eye(4)
        offset[:3, 3] = np.linalg.solve(P[:3, :3], P[:, 3])  # P = K [I | t]
        return offset @ R_rect @ T_cam0_velo @ T_velo_imu

    @property
    def ground_truth(self) -> Trajectory | None:
        """Camera poses T_w_cam from the oxts (first the identity), or None without ``oxts/``."""
        if not self._gt_read:
            self._gt_read = True
            oxts_dir = self.dir / "oxts" / "data"
            if oxts_dir.is_dir():
                T_w_imu = oxts_to_imu_poses(read_oxts(oxts_dir, len(self.image_paths)))
                T_imu_cam = np.linalg.inv(self.camera_from_imu())
                T_w_cam = T_w_imu @ T_imu_cam
                self._gt = Trajectory(np.linalg.inv(T_w_cam[0]) @ T_w_cam, self.times.copy(), name=f"{self.drive}_oxts")
        return self._gt

    def depth(self, i: int) -> None:
        return None

    def __len__(self) -> int:
        return len(self.image_paths)

    def __getitem__(self, i: int) -> Frame:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return make_frame(
            i,
            self.times[i],
            read_image(self.image_paths[i]),
            self.native_intrinsics,
            self.size,
            str(self.image_paths[i]),
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def find_raw_drives(root: str | Path) -> list[tuple[Path, str]]:
    """All (date_dir, drive_name) pairs under a KITTI raw root."""
    root = Path(root)
    out = []
    for date_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        for drive in sorted(p for p in date_dir.iterdir() if p.is_dir() and p.name.endswith("_sync")):
            out.append((date_dir, drive.name))
    return out
