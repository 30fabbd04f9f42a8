"""A folder of images or a video file, each with a camera YAML.

Image folder::

    FOLDER/*.png|*.jpg|...     frames, in natural order (frame2 before frame10)
    FOLDER/camera.yaml         the camera (any format of lvo.data.calibration), unless given
    FOLDER/times.txt           optional: one timestamp (s) per frame
    FOLDER/depth/<same name>   optional: depth, 16-bit PNG, metres x 256 (lvo's depth format)

Without ``times.txt`` frames are ``1 / fps`` apart where the camera YAML states ``fps``, else a
nominal 0.1 s (logged: only relative times matter to the pipeline).

Video (``.mp4 .avi .mov .mkv ...``, decoded by OpenCV): the camera YAML is given, or
``<video>.yaml`` / ``camera.yaml`` beside the file.  Opening reads through the stream once
(``grab``, no colour conversion) to count the frames exactly and take each one's presentation
time; frames are then decoded sequentially (a backwards jump reopens the file).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .calibration import CameraCalibration, read_camera_yaml
from .frames import read_depth_png, read_image
from .source import CameraSource, check_image_sizes, find_camera_yaml, list_images, read_frame_times

logger = logging.getLogger(__name__)

NOMINAL_FRAME_INTERVAL = 0.1  # s, when neither times.txt nor an fps says otherwise (as for KITTI without times.txt)


class ImageFolderSequence(CameraSource):
    """Frames from a folder of images (see the module docstring), undistorted."""

    layout = "images"

    def __init__(
        self,
        folder: str | Path,
        calibration: CameraCalibration | str | Path | None = None,
        load_depth: bool = False,
        size: tuple[int, int] | None = None,
    ):
        self.dir = Path(folder)
        if not self.dir.is_dir():
            raise InputError("image folder not found", self.dir)
        self.name = self.dir.name
        self.size = size
        self.load_depth = bool(load_depth)
        self.image_paths = list_images(self.dir)
        if not self.image_paths:
            raise InputError("no images (png, jpg, ...) in folder", self.dir)
        if calibration is None:
            found = find_camera_yaml(self.dir)
            if found is None:
                hint = (
                    " (this looks like a KITTI odometry image folder: give its parent folder)"
                    if (self.dir.parent / "calib.txt").is_file()
                    else ""
                )
                raise InputError(
                    "no camera calibration for this image folder: give --camera FILE or put "
                    f"camera.yaml beside the images{hint}",
                    self.dir,
                )
            calibration = found
        calib = calibration if isinstance(calibration, CameraCalibration) else read_camera_yaml(calibration)
        w, h = check_image_sizes(self.image_paths)
        self._init_camera(calib, w, h, self.image_paths[0])
        times_path = self.dir / "times.txt"
        if times_path.is_file():
            self.times = read_frame_times(times_path, len(self.image_paths), "in the folder")
        else:
            fps = self.calibration.fps
            if fps is not None and not (np.isfinite(fps) and fps > 0):
                raise InputError(f"fps must be positive, got {fps}", self.calibration.source)
            dt = 1.0 / fps if fps else NOMINAL_FRAME_INTERVAL
            if not fps:
                logger.info("%s: no times.txt and no fps in the camera file: frames %.1f s apart", self.dir, dt)
            self.times = np.arange(len(self.image_paths)) * dt
        self.depth_dir = self.dir / "depth"
        self.has_depth = self.depth_dir.is_dir()
        if self.has_depth:
            present = [self.depth_dir / p.name for p in self.image_paths if (self.depth_dir / p.name).is_file()]
            if not present:
                raise InputError("a depth/ folder without a depth image named like any frame", self.depth_dir)
            dw, dh = check_image_sizes(present, "depth image")
            if (dw, dh) != (w, h):
                raise InputError(f"depth images are {dw}x{dh} but the images {w}x{h}", present[0])
        self._gt = None

    def read_raw(self, i: int) -> np.ndarray:
        return read_image(self.image_paths[i])

    def frame_path(self, i: int) -> str:
        return str(self.image_paths[i])

    def read_depth_raw(self, i: int) -> np.ndarray | None:
        p = self.depth_dir / self.image_paths[i].name
        return read_depth_png(p) if p.is_file() else None


class VideoSequence(CameraSource):
    """Frames of a video file (see the module docstring), undistorted."""

    layout = "video"

    def __init__(
        self, path: str | Path, calibration: CameraCalibration | str | Path, size: tuple[int, int] | None = None
    ):
        self.path = Path(path)
        self.dir = self.path
        self.name = self.path.stem
        self.size = size
        if not self.path.is_file():
            raise InputError("video file not found", self.path)
        calib = calibration if isinstance(calibration, CameraCalibration) else read_camera_yaml(calibration)
        cap = self._open()
        try:
            ok, first = cap.read()
            if not ok or first is None:
                raise InputError("no frame could be decoded from the video", self.path)
            stamps = [cap.get(cv2.CAP_PROP_POS_MSEC)]
            while cap.grab():
                stamps.append(cap.get(cv2.CAP_PROP_POS_MSEC))
            fps = cap.get(cv2.CAP_PROP_FPS)
        finally:
            cap.release()
        self.n_frames = len(stamps)
        h, w = first.shape[:2]
        self._init_camera(calib, w, h, self.path)
        t = np.asarray(stamps, dtype=np.float64) / 1000.0
        if np.all(np.isfinite(t)) and np.all(np.diff(t) > 0):
            self.times = t - t[0]
        else:
            rate = fps if fps and np.isfinite(fps) and fps > 0 else (self.calibration.fps or 0.0)
            if not rate > 0:
                raise InputError(
                    "the video's frame times are not increasing and it states no frame rate: give "
                    "fps in the camera YAML",
                    self.path,
                )
            logger.warning("%s: frame times from the container are not increasing; using %.3f fps", self.path, rate)
            self.times = np.arange(self.n_frames) / rate
        self._cap: cv2.VideoCapture | None = None
        self._next = 0
        self._gt = None

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise InputError("cannot open the video (OpenCV/FFmpeg cannot decode it)", self.path)
        return cap

    def read_raw(self, i: int) -> np.ndarray:
        if self._cap is None or i < self._next:
            if self._cap is not None:
                self._cap.release()
            self._cap, self._next = self._open(), 0
        while self._next < i:
            if not self._cap.grab():
                raise InputError(f"the video ended at frame {self._next} (frame {i} asked for)", self.path)
            self._next += 1
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            raise InputError(f"frame {i} could not be decoded", self.path)
        self._next += 1
        if bgr.ndim == 2:
            return bgr
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def frame_path(self, i: int) -> str:
        return f"{self.path}#{i}"

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass
