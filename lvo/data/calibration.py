"""Camera calibrations: one type for every input layout, and readers of the YAML files people have.

A :class:`CameraCalibration` is a camera as it was calibrated: pinhole intrinsics of the
*stored* (distorted) image, OpenCV distortion coefficients and the lens model (``"pinhole"``:
OpenCV's radial-tangential ``k1 k2 p1 p2 [k3 ...]``; ``"fisheye"``: equidistant ``k1..k4``).
The image size may be unknown (ORB-SLAM2 settings carry none); the source fills it in from its
first image (:meth:`CameraCalibration.with_size`).  The pipeline never sees this: sources
undistort with :class:`lvo.geometry.camera.Undistorter` and hand out pinhole frames.

:func:`read_camera_yaml` reads, detected from the keys:

* lvo's own: ``fx fy cx cy width height`` and optional ``k1 k2 p1 p2 k3`` (``model: fisheye``
  for the equidistant model, then ``k1..k4``), optional ``fps``;
* ROS ``camera_info`` YAML (``camera_calibration`` / ``camera_info_manager``): ``image_width``,
  ``image_height``, ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``;
* ORB-SLAM settings (OpenCV ``%YAML:1.0`` storage, read with ``cv2.FileStorage``): ORB-SLAM2's
  ``Camera.fx ... Camera.k1 ...`` and ORB-SLAM3's ``Camera1.fx ... Camera1.k1 ...`` with
  ``Camera.type`` ``PinHole`` or ``KannalaBrandt8`` (fisheye);
* EuRoC / Kalibr ``sensor.yaml``: ``intrinsics: [fu, fv, cu, cv]``, ``resolution``,
  ``distortion_model`` and ``distortion_coefficients``.

Every problem is an :class:`lvo.errors.InputError` naming the file and the key.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.camera import Intrinsics, Undistorter, check_focal, check_intrinsics

logger = logging.getLogger(__name__)

CAMERA_YAML_FORMATS = (
    "lvo (fx fy cx cy width height [k1 k2 p1 p2 k3])",
    "ROS camera_info (camera_matrix, distortion_coefficients, image_width, image_height)",
    "ORB-SLAM settings (Camera.fx ... / Camera1.fx ...)",
    "EuRoC/Kalibr sensor.yaml (intrinsics, resolution, distortion_coefficients)",
)

_RADTAN_NAMES = {
    "plumb_bob",
    "radtan",
    "radial-tangential",
    "radial_tangential",
    "rational_polynomial",
    "pinhole",
    "opencv",
    "none",
    "",
}
_FISHEYE_NAMES = {"equidistant", "fisheye", "kannalabrandt8", "kannala_brandt", "kb4"}


@dataclass(frozen=True)
class CameraCalibration:
    """A calibrated camera: intrinsics of the stored image, distortion and lens model.

    ``width``/``height`` 0 mean "not stated": :meth:`with_size` fills them from the images.
    ``source`` is the file (or bag topic) it came from and ``key`` the entry, for messages.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0
    distortion: tuple[float, ...] = ()
    model: str = "pinhole"
    fps: float | None = None
    source: str = ""
    key: str | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(
            float(self.fx), float(self.fy), float(self.cx), float(self.cy), int(self.width), int(self.height)
        )

    @property
    def has_size(self) -> bool:
        return self.width > 0 and self.height > 0

    @property
    def distorted(self) -> bool:
        return bool(np.any(np.asarray(self.distortion, dtype=np.float64)))

    def with_size(self, width: int, height: int, image: str | Path) -> CameraCalibration:
        """This calibration for images of ``width`` x ``height`` (read from ``image``): fills a
        missing size in and refuses a stated size that differs."""
        if not self.has_size:
            return replace(self, width=int(width), height=int(height))
        if (self.width, self.height) != (width, height):
            raise InputError(
                f"the calibration is for {self.width}x{self.height} images but {image} is {width}x{height}",
                self.source or None,
            )
        return self

    def check(self) -> CameraCalibration:
        """Finite, positive focal lengths, principal point inside the image, finite distortion."""
        check_intrinsics(self.intrinsics, self.source or None, self.key)
        d = np.asarray(self.distortion, dtype=np.float64)
        if not np.all(np.isfinite(d)):
            raise InputError(
                f"calibration{f' ({self.key})' if self.key else ''}: distortion coefficients "
                f"{list(self.distortion)} are not all finite",
                self.source or None,
            )
        if self.model == "pinhole" and len(d) not in (0, 4, 5, 8, 12, 14):
            raise InputError(
                f"{len(d)} distortion coefficients: OpenCV's model takes 4, 5, 8, 12 or 14 "
                "(k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]])",
                self.source or None,
            )
        if self.model == "fisheye" and len(d) > 4:
            raise InputError(
                f"{len(d)} distortion coefficients: the fisheye (equidistant) model takes k1..k4", self.source or None
            )
        return self

    def undistorter(self) -> Undistorter:
        """The undistortion maps for this camera (compute once per source)."""
        return Undistorter(self.intrinsics, self.distortion, self.model)


def calibration_from_matrix(
    K, distortion=(), width: int = 0, height: int = 0, model: str = "pinhole", source: str = "", key: str | None = None
) -> CameraCalibration:
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    return CameraCalibration(
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        int(width),
        int(height),
        tuple(float(v) for v in np.asarray(distortion, dtype=np.float64).ravel()),
        model,
        None,
        source,
        key,
    )


def lens_model(name, where, key: str) -> str:
    """Map a distortion-model name of ROS, EuRoC/Kalibr, ORB-SLAM3 or lvo to ``pinhole`` / ``fisheye``."""
    s = str(name or "").strip().lower()
    if s in _RADTAN_NAMES:
        return "pinhole"
    if s in _FISHEYE_NAMES:
        return "fisheye"
    raise InputError(
        f"{key}: unsupported distortion model {name!r} (radial-tangential/plumb_bob/"
        "rational_polynomial or equidistant/fisheye/KannalaBrandt8)",
        where,
    )


# --------------------------------------------------------------------------- YAML reading
def _fs_node(node):
    """An OpenCV FileNode as plain Python (numbers, strings, lists, dicts, matrices as lists)."""
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    if node.isSeq():
        return [_fs_node(node.at(i)) for i in range(node.size())]
    if node.isMap():
        keys = list(node.keys())
        if {"rows", "cols", "dt", "data"} <= set(keys):  # an !!opencv-matrix
            mat = node.mat()
            return None if mat is None else np.asarray(mat, dtype=np.float64).tolist()
        return {k: _fs_node(node.getNode(k)) for k in keys}
    return None


def _load_yaml(path: Path) -> dict:
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        raise InputError("camera calibration file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read camera calibration ({exc.__class__.__name__})", path) from None
    if text.lstrip().startswith("%YAML:"):  # OpenCV FileStorage (ORB-SLAM settings)
        import cv2

        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:  # the binding wraps OpenCV's parse error in a SystemError
            text = f"{exc} {exc.__cause__ or ''}"
            m = re.search(r"\((\d+)\): ([^'\n]*)", text)
            raise InputError(
                f"not a readable OpenCV YAML file ({m.group(2).strip() if m else 'parse error'})",
                path,
                int(m.group(1)) if m else None,
            ) from None
        try:
            if not fs.isOpened():
                raise InputError("not a readable OpenCV YAML file", path)
            root = fs.root()
            try:
                return {k: _fs_node(root.getNode(k)) for k in root.keys()}
            except (cv2.error, SystemError):
                raise InputError("an entry OpenCV cannot read (a malformed !!opencv-matrix?)", path) from None
        finally:
            fs.release()
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        raise InputError(
            f"not valid YAML ({getattr(exc, 'problem', None) or exc.__class__.__name__})",
            path,
            None if line is None else line + 1,
        ) from None
    if not isinstance(data, dict):
        raise InputError("a camera calibration must be a YAML mapping", path)
    return data


def _number(d: dict, key: str, path: Path, default=None, required: bool = True) -> float:
    if key not in d or d[key] is None:
        if not required:
            return default
        raise InputError(f"missing key {key!r}", path)
    v = d[key]
    if isinstance(v, bool):
        raise InputError(f"key {key!r} must be a number, got {v!r}", path)
    try:
        return float(v)
    except (TypeError, ValueError):
        raise InputError(f"key {key!r} must be a number, got {v!r}", path) from None


def _size(d: dict, wkey: str, hkey: str, path: Path, required: bool) -> tuple[int, int]:
    if not required and (d.get(wkey) is None or d.get(hkey) is None):
        return 0, 0
    w, h = _number(d, wkey, path), _number(d, hkey, path)
    if not (math.isfinite(w) and math.isfinite(h) and w == int(w) and h == int(h) and w > 0 and h > 0):
        raise InputError(f"keys {wkey!r}/{hkey!r}: image size must be positive integers, got {w:g}x{h:g}", path)
    return int(w), int(h)


def _numbers(v, key: str, path: Path, count: int | None = None) -> list[float]:
    if isinstance(v, dict):  # ROS style {rows, cols, data}
        if "data" not in v:
            raise InputError(f"key {key!r} has no 'data' list", path)
        v = v["data"]
    if not isinstance(v, (list, tuple)):
        raise InputError(f"key {key!r} must be a list of numbers", path)
    try:
        out = [float(x) for x in np.asarray(v, dtype=np.float64).ravel()]
    except (TypeError, ValueError):
        raise InputError(f"key {key!r} must be a list of numbers", path) from None
    if count is not None and len(out) != count:
        raise InputError(f"key {key!r} has {len(out)} numbers, expected {count}", path)
    return out


def _from_lvo(d: dict, path: Path) -> CameraCalibration:
    model = lens_model(d.get("model", "pinhole"), path, "model")
    names = ("k1", "k2", "k3", "k4") if model == "fisheye" else ("k1", "k2", "p1", "p2", "k3")
    dist = [_number(d, k, path, 0.0, required=False) for k in names]
    while dist and dist[-1] == 0.0 and len(dist) > 4:
        dist.pop()
    if not any(dist):
        dist = []
    w, h = _size(d, "width", "height", path, required=True)
    fps = _number(d, "fps", path, None, required=False)
    return CameraCalibration(
        _number(d, "fx", path),
        _number(d, "fy", path),
        _number(d, "cx", path),
        _number(d, "cy", path),
        w,
        h,
        tuple(dist),
        model,
        fps,
        str(path),
        "fx/fy/cx/cy",
    )


def _from_ros(d: dict, path: Path) -> CameraCalibration:
    K = _numbers(d["camera_matrix"], "camera_matrix", path, 9)
    dist = (
        _numbers(d.get("distortion_coefficients", []), "distortion_coefficients", path)
        if d.get("distortion_coefficients") is not None
        else []
    )
    model = lens_model(d.get("distortion_model", "plumb_bob"), path, "distortion_model")
    w, h = _size(d, "image_width", "image_height", path, required=True)
    R = d.get("rectification_matrix")
    if R is not None and not np.allclose(
        np.reshape(_numbers(R, "rectification_matrix", path, 9), (3, 3)), np.eye(3), atol=1e-9
    ):
        logger.warning(
            "%s: rectification_matrix is not the identity; a single camera is undistorted "
            "without it (stereo rectification is not applied)",
            path,
        )
    return calibration_from_matrix(np.reshape(K, (3, 3)), dist, w, h, model, str(path), "camera_matrix")


def _from_orbslam(d: dict, path: Path) -> CameraCalibration:
    new = any(k.startswith("Camera1.") for k in d)
    p = "Camera1." if new else "Camera."
    ctype = str(d.get("Camera.type", "PinHole"))
    if ctype.lower() not in ("pinhole", "kannalabrandt8"):
        raise InputError(f"key 'Camera.type': unsupported camera type {ctype!r} (PinHole or KannalaBrandt8)", path)
    model = "fisheye" if ctype.lower() == "kannalabrandt8" else "pinhole"
    names = ("k1", "k2", "k3", "k4") if model == "fisheye" else ("k1", "k2", "p1", "p2", "k3")
    dist = [_number(d, p + k, path, 0.0, required=False) for k in names]
    if model == "pinhole" and dist[4] == 0.0:
        dist = dist[:4]
    if not any(dist):
        dist = []
    w, h = _size(d, "Camera.width", "Camera.height", path, required=False)
    fps = _number(d, "Camera.fps", path, None, required=False)
    return CameraCalibration(
        _number(d, p + "fx", path),
        _number(d, p + "fy", path),
        _number(d, p + "cx", path),
        _number(d, p + "cy", path),
        w,
        h,
        tuple(dist),
        model,
        fps,
        str(path),
        f"{p}fx/fy/cx/cy",
    )


def _from_kalibr(d: dict, path: Path) -> CameraCalibration:
    model_name = str(d.get("camera_model", "pinhole")).lower()
    if model_name not in ("pinhole",):
        raise InputError(f"key 'camera_model': unsupported projection {d.get('camera_model')!r} (pinhole)", path)
    fu, fv, cu, cv = _numbers(d["intrinsics"], "intrinsics", path, 4)
    dist = _numbers(d.get("distortion_coefficients", []), "distortion_coefficients", path)
    model = lens_model(d.get("distortion_model", "radial-tangential"), path, "distortion_model")
    res = _numbers(d.get("resolution", []), "resolution", path) if d.get("resolution") is not None else []
    if res and (len(res) != 2 or not all(r == int(r) and r > 0 for r in res)):
        raise InputError(f"key 'resolution' must be [width, height], got {res}", path)
    w, h = (int(res[0]), int(res[1])) if res else (0, 0)
    fps = _number(d, "rate_hz", path, None, required=False)
    return CameraCalibration(fu, fv, cu, cv, w, h, tuple(dist), model, fps, str(path), "intrinsics")


def read_camera_yaml(path: str | Path) -> CameraCalibration:
    """Read a camera calibration in any of the :data:`CAMERA_YAML_FORMATS` and check it
    (finite, positive focal lengths, principal point inside the image when the size is known)."""
    path = Path(path)
    if path.is_dir():
        raise InputError("expected a camera calibration file, found a folder", path)
    d = _load_yaml(path)
    if "camera_matrix" in d:
        calib = _from_ros(d, path)
    elif any(str(k).startswith(("Camera.", "Camera1.")) for k in d):
        calib = _from_orbslam(d, path)
    elif "intrinsics" in d:
        calib = _from_kalibr(d, path)
    elif "fx" in d:
        calib = _from_lvo(d, path)
    else:
        raise InputError("not a camera calibration: expected one of " + "; ".join(CAMERA_YAML_FORMATS), path)
    if calib.has_size:
        calib.check()
    else:
        _check_focal_only(calib)
    logger.debug("camera %s: %s", path, calib)
    return calib


def _check_focal_only(calib: CameraCalibration) -> None:
    """What can be checked before the image size is known (the rest in :meth:`CameraCalibration.check`)."""
    check_focal(calib.fx, calib.fy, calib.cx, calib.cy, calib.source or None, calib.key)
    d = np.asarray(calib.distortion, dtype=np.float64)
    if not np.all(np.isfinite(d)):
        raise InputError(f"distortion coefficients {list(calib.distortion)} are not all finite", calib.source or None)


def write_camera_yaml(path: str | Path, calib: CameraCalibration) -> None:
    """Write a calibration in lvo's own format (atomically)."""
    from ..fileio import atomic_write_text

    lines = [
        f"fx: {float(calib.fx)!r}",
        f"fy: {float(calib.fy)!r}",
        f"cx: {float(calib.cx)!r}",
        f"cy: {float(calib.cy)!r}",
        f"width: {int(calib.width)}",
        f"height: {int(calib.height)}",
    ]
    if calib.model != "pinhole":
        lines.append(f"model: {calib.model}")
    names = ("k1", "k2", "k3", "k4") if calib.model == "fisheye" else ("k1", "k2", "p1", "p2", "k3")
    if len(calib.distortion) > len(names):
        raise ValueError("lvo's camera YAML holds at most k1 k2 p1 p2 k3 (fisheye: k1..k4)")
    lines += [f"{n}: {float(v)!r}" for n, v in zip(names, calib.distortion)]
    if calib.fps:
        lines.append(f"fps: {float(calib.fps)!r}")
    atomic_write_text(path, "\n".join(lines) + "\n")
