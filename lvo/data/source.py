"""One input layer: the sequence-source interface, the checks every source passes, and ``open_input``.

A *sequence source* is what the pipeline, training and the benchmarks read frames from
(:class:`SequenceSource`): ``len(src)``, ``src[i] -> Frame`` (RGB float32 in [0, 1], gray uint8,
pinhole intrinsics at the frame's resolution, index, timestamp, path, depth or None),
``src.times`` (float64 seconds, strictly increasing), ``src.ground_truth`` (a
:class:`~lvo.data.trajectory.Trajectory` of camera poses ``T_w_i`` at the frame times, or None),
``src.name`` and ``src.dir`` (the path that error messages name).  Sources with a depth sensor
add ``has_depth`` and ``depth(i)`` (:class:`DepthSource`).

:func:`open_input` detects the layout from the path and opens the matching reader:

===================  ==========================================================================
KITTI odometry       ``.../sequences/NN`` with ``calib.txt``, ``image_0..3/``, poses ``../../poses/NN.txt``
KITTI raw            ``YYYY_MM_DD_drive_NNNN_sync/`` beside ``calib_cam_to_cam.txt``; oxts ground truth
TUM RGB-D            ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``
EuRoC MAV            ``mav0/cam0/data.csv``, ``sensor.yaml``, ``state_groundtruth_estimate0/data.csv``
ROS 1 / ROS 2 bag    a ``.bag`` file, or a folder with ``metadata.yaml`` (``rosbags``)
video                ``.mp4 .avi .mov .mkv ...`` (OpenCV) with a camera YAML
image folder         ``*.png``/``*.jpg`` with ``camera.yaml`` (or ``--camera FILE``)
===================  ==========================================================================

Everything that can be checked without decoding frames is checked when a source opens,
before any frame is processed: the calibration (finite, positive focal lengths, principal
point inside the image, its size equal to the images'), every image's size (header reads),
strictly increasing timestamps, and the files a layout needs; each refusal is an
:class:`lvo.errors.InputError` naming the file (and line or key).

Ground truth of TUM RGB-D and EuRoC comes from a motion-capture stream at its own rate;
:func:`ground_truth_at` gives the pose at each frame time (interpolated on SE(3) between the
two neighbouring samples; frames with no sample within ``max_diff`` get none, and the
trajectory then covers only the frames listed in its ``meta["frames"]``).  The full stream is
kept as ``ground_truth_raw`` for evaluation by timestamp association (evo's ``sync``).
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import InputError
from ..geometry import se3
from .calibration import CameraCalibration, read_camera_yaml
from .frames import Frame, make_frame
from .trajectory import Trajectory, data_line_numbers, read_times

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv", ".flv")
BAG_EXTENSIONS = (".bag", ".db3", ".mcap")
CAMERA_YAML_NAMES = ("camera.yaml", "camera.yml")
DEFAULT_MAX_DIFF = 0.02


@runtime_checkable
class SequenceSource(Protocol):
    """What every reader offers (see the module docstring)."""

    dir: Path
    times: np.ndarray

    @property
    def name(self) -> str: ...  # read-only: KittiRawDrive derives it from the drive

    @property
    def ground_truth(self) -> Trajectory | None: ...

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Frame: ...


@runtime_checkable
class DepthSource(SequenceSource, Protocol):
    """A source whose frames have sensor depth (TUM RGB-D, a ``depth/`` folder)."""

    @property
    def has_depth(self) -> bool: ...

    def depth(self, i: int) -> np.ndarray | None:
        """Depth (H, W) in metres registered to frame ``i`` (0 = no value), undistorted like the image."""
        ...


# --------------------------------------------------------------------------- checks
def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from an image file's header (PIL reads no pixels); InputError if unreadable."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except FileNotFoundError:
        raise InputError("image not found", path) from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise InputError(f"unreadable image ({exc.__class__.__name__})", path) from None


def check_image_sizes(paths, what: str = "image", unreadable: str = "raise") -> tuple[int, int]:
    """Every image of ``paths`` has the first one's size (header reads); returns (width, height).

    A different size is refused naming that file: the calibration holds for one size only.
    ``unreadable="skip"`` leaves files whose header cannot be read to be refused when the frame
    is read (the first file must be readable either way).
    """
    paths = list(paths)
    if not paths:
        raise ValueError("no images")
    first = image_size(paths[0])
    for p in paths[1:]:
        try:
            size = image_size(p)
        except InputError as exc:
            if unreadable == "skip":
                logger.debug("%s: header unreadable (%s), refused when the frame is read", p, exc)
                continue
            raise
        if size != first:
            raise InputError(
                f"mixed {what} sizes: this {what} is {size[0]}x{size[1]} but {Path(paths[0]).name} "
                f"is {first[0]}x{first[1]} (one calibration holds for one size)",
                p,
            )
    return first


def read_frame_times(path: Path, n_frames: int, where: str) -> np.ndarray:
    """A ``times.txt`` of one timestamp per frame: as many as the ``n_frames`` images ``where``, strictly
    increasing; InputError naming the file (and line)."""
    times = read_times(path)
    if len(times) != n_frames:
        raise InputError(f"{len(times)} timestamps but {n_frames} images {where}", path)
    check_increasing(times, path, data_line_numbers(path))
    return times


def check_increasing(times, path, lines=None, what: str = "timestamps") -> np.ndarray:
    """Refuse non-finite or not strictly increasing timestamps, naming ``path`` and the line."""
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        k = int(bad[0])
        raise InputError(f"{what}: value {t[k]} is not finite", path, None if lines is None else lines[k])
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if bad.size:
        k = int(bad[0]) + 1
        raise InputError(
            f"{what} not strictly increasing: {t[k]!r} follows {t[k - 1]!r}", path, None if lines is None else lines[k]
        )
    return t


def check_calibration(calib: CameraCalibration, width: int, height: int, first_image) -> CameraCalibration:
    """The calibration for images of ``width`` x ``height`` (read from ``first_image``), checked:
    finite, positive focal lengths, principal point inside the image, a stated size that matches."""
    return calib.with_size(width, height, first_image).check()


def ground_truth_at(
    times: np.ndarray, ref: Trajectory, max_diff: float = DEFAULT_MAX_DIFF, where=None, name: str = "groundtruth"
) -> Trajectory | None:
    """Camera poses at ``times`` from a reference stream ``ref`` (timestamps, any rate).

    A frame gets a pose when a reference sample lies within ``max_diff`` seconds of it; the pose
    is interpolated on SE(3) (:func:`lvo.geometry.se3.interpolate`) between the samples before
    and after when both exist and are at most ``2 max_diff`` apart, else the nearest sample is
    taken.  Returns None when no frame has a pose; otherwise the trajectory's timestamps are the
    frame times and ``meta["frames"]`` the indices of the frames it covers.
    """
    if ref.timestamps is None:
        raise ValueError("reference without timestamps")
    tr = check_increasing(ref.timestamps, where or ref.name, what="ground-truth timestamps")
    times = np.asarray(times, dtype=np.float64)
    j = np.searchsorted(tr, times)
    prev = np.clip(j - 1, 0, len(tr) - 1)
    nxt = np.clip(j, 0, len(tr) - 1)
    d_prev = np.where(j > 0, np.abs(times - tr[prev]), np.inf)
    d_next = np.where(j < len(tr), np.abs(tr[nxt] - times), np.inf)
    keep = np.flatnonzero(np.minimum(d_prev, d_next) <= max_diff)
    if keep.size == 0:
        return None
    poses = np.empty((len(keep), 4, 4))
    for k, i in enumerate(keep):
        a, b = prev[i], nxt[i]
        if j[i] > 0 and j[i] < len(tr) and tr[b] - tr[a] <= 2 * max_diff:
            poses[k] = se3.interpolate(tr[[a, b]], ref.poses[[a, b]], times[[i]])[0]
        else:
            poses[k] = ref.poses[a if d_prev[i] <= d_next[i] else b]
    return Trajectory(
        poses, times[keep], name=name, meta={"frames": keep.astype(np.int64), "max_diff": float(max_diff)}
    )


def natural_key(path: Path):
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def list_images(folder: Path) -> list[Path]:
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS), key=natural_key
    )


# --------------------------------------------------------------------------- a reader with a lens
class CameraSource:
    """Shared part of the readers whose images may carry lens distortion.

    Subclasses set ``name``, ``dir``, ``times``, ``_gt`` and call :meth:`_init_camera` once the
    first image's size is known; they implement :meth:`read_raw` (the stored image, uint8 RGB
    or gray) and :meth:`frame_path`, and where there is depth :meth:`read_depth_raw` (metres at
    the stored resolution) with ``has_depth`` True.  Frames come out undistorted, with the
    undistorted pinhole :attr:`intrinsics`.
    """

    name: str  # set by the subclasses
    dir: Path
    times: np.ndarray
    layout = ""
    has_depth = False
    load_depth = False
    size: tuple[int, int] | None = None  # (height, width) to resize frames to; None = as stored
    _gt: Trajectory | None = None
    ground_truth_raw: Trajectory | None = None

    def _init_camera(self, calib: CameraCalibration, width: int, height: int, first_image) -> None:
        self.calibration = check_calibration(calib, width, height, first_image)
        self.undistorter = self.calibration.undistorter()  # maps computed once per source
        self.intrinsics = self.undistorter.intrinsics
        if self.calibration.distorted:
            logger.info(
                "%s: distortion removed with precomputed maps (%s, %s); pinhole fx %.2f fy %.2f cx %.2f cy %.2f",
                self.dir,
                self.calibration.model,
                list(self.calibration.distortion),
                self.intrinsics.fx,
                self.intrinsics.fy,
                self.intrinsics.cx,
                self.intrinsics.cy,
            )

    # subclasses
    def read_raw(self, i: int) -> np.ndarray:
        raise NotImplementedError

    def read_depth_raw(self, i: int) -> np.ndarray | None:
        return None

    def frame_path(self, i: int) -> str:
        return f"{self.dir}#{i}"

    # the interface
    @property
    def ground_truth(self) -> Trajectory | None:
        return self._gt

    def __len__(self) -> int:
        return len(self.times)

    def _index(self, i: int) -> int:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(i)
        return int(i)

    def depth(self, i: int) -> np.ndarray | None:
        if not self.has_depth:
            return None
        d = self.read_depth_raw(self._index(i))
        return None if d is None else self.undistorter.depth(d)

    def __getitem__(self, i: int) -> Frame:
        i = self._index(i)
        raw = self.read_raw(i)
        c = self.calibration
        if raw.shape[:2] != (c.height, c.width):
            raise InputError(
                f"frame {i} is {raw.shape[1]}x{raw.shape[0]} but the calibration and the first frame "
                f"are {c.width}x{c.height}",
                self.frame_path(i),
            )
        depth = self.depth(i) if self.load_depth else None
        return make_frame(
            i, self.times[i], self.undistorter.image(raw), self.intrinsics, self.size, self.frame_path(i), depth
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


# --------------------------------------------------------------------------- stride, start, end
def check_range(stride, start, end) -> tuple[int, int, int | None]:
    """Validate ``--stride`` (>= 1), ``--start`` (>= 0) and ``--end`` (> start, or None)."""

    def as_int(v, flag):
        try:
            ok = not isinstance(v, bool) and v == int(v)
        except (TypeError, ValueError, OverflowError):
            ok = False
        if not ok:
            raise InputError(f"must be an integer, got {v!r}", flag)
        return int(v)

    stride = as_int(stride, "--stride")
    start = as_int(start, "--start")
    end = None if end is None else as_int(end, "--end")
    if stride < 1:
        raise InputError(f"must be at least 1, got {stride}", "--stride")
    if start < 0:
        raise InputError(f"must be 0 or more, got {start}", "--start")
    if end is not None and end <= start:
        raise InputError(f"must be greater than --start ({start}), got {end}", "--end")
    return stride, start, end


class FrameSelection:
    """Frames ``start, start + stride, ...`` (before ``end``) of a source, re-indexed from 0.

    Frames, times, depth and ground truth follow the selection; other attributes (``intrinsics``,
    ``calibration``, ``layout``, ...) are the source's.  Where the source's ground truth starts at
    the identity (KITTI), the selection's does too.
    """

    def __init__(self, source, stride: int = 1, start: int = 0, end: int | None = None):
        stride, start, end = check_range(stride, start, end)
        n = len(source)
        if start >= n:
            raise InputError(f"--start {start} is past the last frame ({n} frames)", source.dir)
        stop = n if end is None else min(end, n)
        self.source = source
        self.indices = np.arange(start, stop, stride, dtype=np.int64)
        self.stride, self.start, self.end = stride, start, end
        self.name = source.name
        self.dir = source.dir
        self.times = np.asarray(source.times, dtype=np.float64)[self.indices]
        self._gt = self._select_gt(source.ground_truth)

    def _select_gt(self, gt: Trajectory | None) -> Trajectory | None:
        if gt is None:
            return None
        frames = gt.meta.get("frames")
        if frames is None:  # one pose per frame
            poses = gt.poses[self.indices]
            if getattr(self.source, "ground_truth_starts_at_identity", False):
                poses = np.linalg.inv(poses[0]) @ poses  # exact inverse: KITTI rotations are not quite orthonormal
            return Trajectory(poses, self.times.copy(), name=gt.name, meta=dict(gt.meta))
        pos = {int(f): k for k, f in enumerate(frames)}
        keep = [(k, pos[int(f)]) for k, f in enumerate(self.indices) if int(f) in pos]
        if not keep:
            return None
        sel = np.array([k for k, _ in keep], dtype=np.int64)
        rows = np.array([r for _, r in keep], dtype=np.int64)
        meta = dict(gt.meta)
        meta["frames"] = sel
        return Trajectory(gt.poses[rows], self.times[sel], name=gt.name, meta=meta)

    @property
    def ground_truth(self) -> Trajectory | None:
        return self._gt

    @property
    def has_depth(self) -> bool:
        return bool(getattr(self.source, "has_depth", False))

    def depth(self, k: int) -> np.ndarray | None:
        return self.source.depth(int(self.indices[k])) if self.has_depth else None

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> Frame:
        n = len(self)
        if k < 0:
            k += n
        if not 0 <= k < n:
            raise IndexError(k)
        f = self.source[int(self.indices[k])]
        return dataclasses.replace(f, index=int(k))

    def __iter__(self):
        for k in range(len(self)):
            yield self[k]

    def __getattr__(self, name):
        if name == "source":  # not yet set (during construction)
            raise AttributeError(name)
        return getattr(self.source, name)


# --------------------------------------------------------------------------- layout detection
LOOKED_FOR = (
    "a KITTI odometry sequence folder (calib.txt and image_0..image_3/; poses in ../../poses/NN.txt)",
    "a KITTI raw drive YYYY_MM_DD_drive_NNNN_sync/ (image_0N/data/, calib_cam_to_cam.txt beside it)",
    "a TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt)",
    "an EuRoC MAV folder (mav0/cam0/data.csv)",
    "a ROS 2 bag folder (metadata.yaml) or a ROS 1 .bag file",
    "a video file (" + " ".join(VIDEO_EXTENSIONS[:5]) + " ...) with a camera YAML",
    "a folder of images (" + " ".join(IMAGE_EXTENSIONS[:3]) + " ...) with camera.yaml or --camera FILE",
)

_DRIVE = re.compile(r"^\d{4}_\d{2}_\d{2}_drive_\d{4}_sync$")


def _layout_markers(p: Path) -> dict[str, str]:
    """Which layouts' marker files a folder holds: {layout: what was seen}."""
    found: dict[str, str] = {}
    if (p / "calib.txt").is_file():
        found["kitti_odometry"] = "calib.txt (KITTI odometry)"
    if (
        _DRIVE.match(p.name)
        or (p.parent / "calib_cam_to_cam.txt").is_file()
        and any((p / f"image_{c:02d}").is_dir() for c in range(4))
    ):
        found["kitti_raw"] = f"{p.name} (KITTI raw drive)"
    if (p / "rgb.txt").is_file():
        found["tum"] = "rgb.txt (TUM RGB-D)"
    if (p / "mav0").is_dir() or (p.name == "mav0" and (p / "cam0").is_dir()):
        found["euroc"] = "mav0/ (EuRoC MAV)"
    if (p / "metadata.yaml").is_file():
        found["rosbag"] = "metadata.yaml (ROS 2 bag)"
    return found


def detect_layout(path: str | Path) -> str:
    """The layout of ``path``: ``kitti_odometry``, ``kitti_raw``, ``tum``, ``euroc``, ``rosbag``,
    ``video`` or ``images``.  Folders holding the marker files of two layouts are refused (a
    mix-up), and a path that is none of them gets one message listing what was looked for."""
    p = Path(path)
    if not p.exists():
        raise InputError("input not found", p)
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix in VIDEO_EXTENSIONS:
            return "video"
        if suffix in BAG_EXTENSIONS:
            return "rosbag"
        if suffix in IMAGE_EXTENSIONS:
            raise InputError("a single image is not a sequence: give the folder that holds the images", p)
        if suffix in (".yaml", ".yml"):
            raise InputError(
                "this is a YAML file: give the images, video or dataset as the input and the camera file with --camera",
                p,
            )
        raise InputError("not a recognised input; looked for: " + "; ".join(LOOKED_FOR), p)
    markers = _layout_markers(p)
    if len(markers) > 1:
        raise InputError(
            "files of several layouts in one folder: "
            + ", ".join(markers.values())
            + "; give the folder of one dataset",
            p,
        )
    if markers:
        return next(iter(markers))
    if (p / "sequences").is_dir():
        names = sorted(q.name for q in (p / "sequences").iterdir() if q.is_dir())
        raise InputError(
            "this is a KITTI odometry root: give one sequence folder, e.g. "
            f"{p / 'sequences' / (names[0] if names else 'NN')} (or --root/--sequence)",
            p,
        )
    if any((p / f"image_{c}").is_dir() for c in range(4)):
        raise InputError("image_N/ folders but no calib.txt: a KITTI odometry sequence needs its calib.txt", p)
    if (p / "cam0" / "data.csv").is_file() or (p / "state_groundtruth_estimate0").is_dir():
        raise InputError("an EuRoC sensor folder: give the sequence folder that holds mav0/", p)
    if list_images(p):
        return "images"
    raise InputError("not a recognised input; looked for: " + "; ".join(LOOKED_FOR), p)


def find_camera_yaml(*folders: Path) -> Path | None:
    for folder in folders:
        for name in CAMERA_YAML_NAMES:
            if (folder / name).is_file():
                return folder / name
    return None


def _camera(camera) -> CameraCalibration | None:
    if camera is None or isinstance(camera, CameraCalibration):
        return camera
    return read_camera_yaml(camera)


def open_input(
    path: str | Path,
    *,
    camera: str | Path | CameraCalibration | None = None,
    topic: str | None = None,
    stride: int = 1,
    start: int = 0,
    end: int | None = None,
    depth: bool = False,
    camera_name: str | None = None,
    max_diff: float = DEFAULT_MAX_DIFF,
):
    """Open any supported input as a :class:`SequenceSource` (see the module docstring).

    Args:
        path: the dataset folder, bag, video or image folder.
        camera: a camera YAML (any format of :func:`lvo.data.calibration.read_camera_yaml`) or a
            :class:`CameraCalibration`; replaces the layout's own calibration (TUM defaults, EuRoC
            ``sensor.yaml``, a bag's ``camera_info``, ``camera.yaml`` beside images or a video).
            KITTI layouts carry rectified calibrations and refuse one.
        topic: the image topic of a bag (needed when it has several).
        stride, start, end: keep frames ``start, start + stride, ...`` before ``end`` (exclusive).
        depth: attach sensor depth to every frame (``Frame.depth``, metres); refused where the
            layout has none.  ``depth(i)`` works either way where there is depth.
        camera_name: which camera of the layout: KITTI ``0``..``3``, EuRoC ``cam0``/``cam1``, TUM
            ``fr1``/``fr2``/``fr3`` (otherwise read from the folder name).
        max_diff: TUM/EuRoC association tolerance in seconds (rgb-depth pairs and ground truth).
    """
    check_range(stride, start, end)
    if isinstance(max_diff, bool) or not (
        isinstance(max_diff, (int, float)) and np.isfinite(max_diff) and max_diff >= 0
    ):
        raise InputError(f"must be a non-negative number of seconds, got {max_diff!r}", "--max-diff")
    p = Path(path)
    layout = detect_layout(p)
    if topic is not None and layout != "rosbag":
        raise InputError("--topic applies to ROS bags only", p)
    calib = _camera(camera)
    src: SequenceSource
    if layout in ("kitti_odometry", "kitti_raw"):
        if calib is not None:
            raise InputError(
                "KITTI images are rectified and calibrated by their calib files; --camera does not apply",
                camera if not isinstance(camera, CameraCalibration) else p,
            )
        cam = _kitti_camera_index(camera_name, p)
        if layout == "kitti_odometry":
            from .kitti import KittiOdometrySequence

            src = KittiOdometrySequence.from_dir(p, camera=cam, load_depth=depth)
        else:
            from .kitti import KittiRawDrive

            cams = [cam] if cam is not None else [c for c in (2, 0, 3, 1) if (p / f"image_{c:02d}").is_dir()][:1]
            if not cams:
                raise InputError("no image_00..image_03 folder in the drive", p)
            src = KittiRawDrive(p.parent, p.name, camera=cams[0], check_readable=True)
            _ = src.ground_truth  # read and check the oxts now, before any frame
    elif layout == "tum":
        from .tum import TumRgbdSequence

        src = TumRgbdSequence(
            p, camera=calib if calib is not None else camera_name, max_diff=max_diff, load_depth=depth
        )
    elif layout == "euroc":
        from .euroc import EurocSequence

        src = EurocSequence(p, camera=camera_name or "cam0", calibration=calib, max_diff=max_diff)
    elif layout == "rosbag":
        from .rosbag import BagSequence

        src = BagSequence(p, topic=topic, calibration=calib)
    elif layout == "video":
        from .folder import VideoSequence

        src = VideoSequence(p, calib if calib is not None else _beside(p))
    else:
        from .folder import ImageFolderSequence

        src = ImageFolderSequence(p, calib, load_depth=depth)
    if depth and not getattr(src, "has_depth", False):
        raise InputError(
            f"no sensor depth in this {layout.replace('_', ' ')} input (TUM RGB-D depth.txt or a "
            "depth/ folder beside the images)",
            p,
        )
    if (stride, start, end) != (1, 0, None):
        src = FrameSelection(src, stride, start, end)
    if len(src) == 0:
        raise InputError("no frames selected", p)
    logger.info(
        "input %s: %s, %d frames, %s",
        p,
        layout,
        len(src),
        "ground truth" if src.ground_truth is not None else "no ground truth",
    )
    return src


def _beside(video: Path) -> CameraCalibration:
    for cand in (video.with_suffix(".yaml"), video.with_suffix(".yml"), *(video.parent / n for n in CAMERA_YAML_NAMES)):
        if cand.is_file():
            return read_camera_yaml(cand)
    raise InputError(
        f"no camera calibration for the video: give --camera FILE or put {video.stem}.yaml or camera.yaml beside it",
        video,
    )


def _kitti_camera_index(camera_name, where) -> int | None:
    if camera_name is None:
        return None
    s = str(camera_name).removeprefix("image_").lstrip("0") or "0"
    if s not in ("0", "1", "2", "3"):
        raise InputError(f"KITTI camera must be 0, 1, 2 or 3, got {camera_name!r}", where)
    return int(s)


#: layouts whose ground truth is a motion-capture stream, evaluated by timestamp association
TIMESTAMPED_LAYOUTS = ("tum", "euroc")


def evaluation_reference(seq) -> tuple[Trajectory | None, str, float]:
    """How a run over ``seq`` meets its ground truth: ``(reference, "frames" | "timestamps", max_diff)``.

    KITTI-style layouts give one pose per frame; TUM RGB-D and EuRoC give the motion-capture stream
    itself (``ground_truth_raw``), associated with the estimate by timestamp within the source's
    ``max_diff``, as their benchmarks do.  Readers without those extras are frame-indexed."""
    if getattr(seq, "layout", "") in TIMESTAMPED_LAYOUTS:
        raw = getattr(seq, "ground_truth_raw", None)
        return (raw if raw is not None else seq.ground_truth), "timestamps", float(getattr(seq, "max_diff", 0.02))
    return seq.ground_truth, "frames", 0.02
