"""Pinhole cameras: intrinsics, their scaling for resizes and pyramid levels, projection.

Pixel convention: pixel (u, v) = (column, row) with the centre of the top-left pixel at (0, 0),
the convention of KITTI's calibration and of OpenCV.  Scaling an image by (sx, sy) scales
fx, cx by sx and fy, cy by sy (the convention of SfMLearner and Monodepth2; pyramid level s
scales all four by 2^-s).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_inv(self) -> np.ndarray:
        return np.linalg.inv(self.K)

    def scaled(self, sx: float, sy: float | None = None) -> Intrinsics:
        """Intrinsics after resizing the image by factors (sx, sy)."""
        sy = sx if sy is None else sy
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            self.cx * sx,
            self.cy * sy,
            int(round(self.width * sx)),
            int(round(self.height * sy)),
        )

    def resized(self, width: int, height: int) -> Intrinsics:
        """Intrinsics for the image resized to ``width`` x ``height``."""
        out = self.scaled(width / self.width, height / self.height)
        return replace(out, width=int(width), height=int(height))

    def pyramid(self, level: int) -> Intrinsics:
        """Intrinsics at pyramid level ``level`` (resolution divided by 2^level)."""
        f = 2.0 ** (-level)
        return Intrinsics(
            self.fx * f,
            self.fy * f,
            self.cx * f,
            self.cy * f,
            max(1, self.width >> level),
            max(1, self.height >> level),
        )

    def cropped(self, x0: float, y0: float, width: int, height: int) -> Intrinsics:
        """Intrinsics of the crop whose top-left pixel is (x0, y0) of this image."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0, int(width), int(height))

    def flipped(self) -> Intrinsics:
        """Intrinsics of the horizontally mirrored image."""
        return replace(self, cx=(self.width - 1) - self.cx)


def pixel_grid(height: int, width: int) -> np.ndarray:
    """(H, W, 2) array of (u, v) pixel coordinates."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], -1)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth map (H, W) (z along the optical axis) -> camera points (H, W, 3)."""
    H, W = depth.shape
    uv = pixel_grid(H, W)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], -1)


def backproject_points(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) with depths (N,) -> camera points (N, 3)."""
    uv = np.asarray(uv, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], -1)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera points (..., 3) -> pixels (..., 2) and depth z (...); z <= 0 gives NaN pixels."""
    points = np.asarray(points, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 1e-9, z, np.nan)
        u = K[0, 0] * points[..., 0] / zs + K[0, 2]
        v = K[1, 1] * points[..., 1] / zs + K[1, 2]
    return np.stack([u, v], -1), z


# --------------------------------------------------------------------------- validation, lens distortion
def check_focal(fx, fy, cx, cy, where, key: str | None = None, line: int | None = None) -> None:
    """Refuse non-finite intrinsics and focal lengths that are not positive (the part of
    :func:`check_intrinsics` that needs no image size)."""
    from ..errors import InputError

    tag = f" ({key})" if key else ""
    for name, value in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
        try:
            finite = bool(np.isfinite(float(value)))
        except (TypeError, ValueError):
            finite = False
        if not finite:
            raise InputError(f"calibration{tag}: {name} = {value} is not a finite number", where, line)
    if not fx > 0 or not fy > 0:
        raise InputError(f"calibration{tag}: focal lengths must be positive, got fx = {fx:g}, fy = {fy:g}", where, line)


def check_intrinsics(intr: Intrinsics, where, key: str | None = None, line: int | None = None) -> Intrinsics:
    """Refuse a calibration that cannot describe a camera; return it unchanged otherwise.

    Focal lengths must be finite and positive, the image size positive integers, and the
    principal point finite and inside the image (``-0.5 <= cx <= width - 0.5``, the same for
    cy: pixel centres are integers).  A refusal is an :class:`lvo.errors.InputError` naming
    ``where`` (the calibration file), ``line`` and ``key`` where given.
    """
    from ..errors import InputError

    check_focal(intr.fx, intr.fy, intr.cx, intr.cy, where, key, line)
    tag = f" ({key})" if key else ""
    if not (int(intr.width) == intr.width and int(intr.height) == intr.height and intr.width > 0 and intr.height > 0):
        raise InputError(
            f"calibration{tag}: image size must be positive integers, got {intr.width}x{intr.height}", where, line
        )
    if not (-0.5 <= intr.cx <= intr.width - 0.5 and -0.5 <= intr.cy <= intr.height - 0.5):
        raise InputError(
            f"calibration{tag}: principal point ({intr.cx:g}, {intr.cy:g}) lies outside the "
            f"{intr.width}x{intr.height} image",
            where,
            line,
        )
    return intr


DISTORTION_MODELS = ("pinhole", "fisheye")


class Undistorter:
    """Removes lens distortion with maps computed once (``cv2.initUndistortRectifyMap``).

    ``model`` ``"pinhole"``: OpenCV's radial-tangential model, coefficients ``k1 k2 p1 p2 [k3
    [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]``; ``"fisheye"``: the equidistant model, ``k1 k2 k3 k4``
    (``cv2.fisheye``).  The output image has the input's size and the pinhole camera
    :attr:`intrinsics`, chosen so that every output pixel sees the scene (OpenCV's
    ``alpha = 0`` / ``balance = 0``: no black border, which feature detectors would track as
    structure).  With all coefficients zero the image passes through unchanged and the
    intrinsics are the input's.
    """

    def __init__(self, intr: Intrinsics, distortion, model: str = "pinhole"):
        import cv2

        if model not in DISTORTION_MODELS:
            raise ValueError(f"unknown distortion model {model!r}")
        self.source = intr
        self.model = model
        self.distortion = np.asarray(distortion if distortion is not None else [], dtype=np.float64).reshape(-1)
        self.identity = not np.any(self.distortion)
        self.map1 = self.map2 = None
        if self.identity:
            self.intrinsics = intr
            return
        size = (int(intr.width), int(intr.height))
        K = intr.K
        if model == "fisheye":
            D = np.zeros(4)
            D[: min(4, len(self.distortion))] = self.distortion[:4]
            newK = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D, size, np.eye(3), balance=0.0)
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), newK, size, cv2.CV_32FC1)
        else:
            D = self.distortion
            newK, _ = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0, size)
            m1, m2 = cv2.initUndistortRectifyMap(K, D, None, newK, size, cv2.CV_32FC1)
        self.map_x, self.map_y = m1, m2  # float maps: where each output pixel samples the input
        self.map1, self.map2 = cv2.convertMaps(m1, m2, cv2.CV_16SC2)  # fixed-point maps: faster remap
        self.intrinsics = Intrinsics.from_matrix(newK, intr.width, intr.height)

    def image(self, img: np.ndarray) -> np.ndarray:
        """Undistort an image (bilinear); the input must have the calibration's size."""
        if self.identity:
            return img
        import cv2

        assert self.map1 is not None  # set in __init__ whenever the distortion is not identity
        return cv2.remap(img, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Undistort a depth map registered to the image (nearest neighbour: no depth invented
        between surfaces; 0 outside the input)."""
        if self.identity:
            return depth
        import cv2

        return cv2.remap(
            depth, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
