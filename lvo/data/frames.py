"""Frames and image reading shared by every dataset reader."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.camera import Intrinsics

logger = logging.getLogger(__name__)


@dataclass
class Frame:
    """One camera frame as the pipeline sees it.

    ``image`` is RGB float32 in [0, 1], shape (H, W, 3) (a grayscale source is replicated to
    three channels); ``gray`` is uint8 (H, W); ``intrinsics`` match this resolution.
    ``depth`` is the ground-truth depth (H, W) in metres (0 = none) where the dataset has it.
    """

    index: int
    timestamp: float
    image: np.ndarray
    gray: np.ndarray
    intrinsics: Intrinsics
    path: str = ""
    depth: np.ndarray | None = None


def read_image(path: str | Path) -> np.ndarray:
    """Read a PNG/JPEG as uint8 RGB (H, W, 3) or gray (H, W); unreadable files raise InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError("image not found", path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError("unreadable image", path)
    return decoded_to_rgb(img)


def decoded_to_rgb(img: np.ndarray) -> np.ndarray:
    """An image as OpenCV decodes it (BGR/BGRA/gray, 8 or 16 bit) -> uint8 RGB (H, W, 3) or gray (H, W)."""
    if img.dtype != np.uint8:
        img = (img / 257.0).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[..., :3]
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def read_depth_png(path: str | Path) -> np.ndarray:
    """KITTI-format depth: 16-bit PNG, metres x 256, 0 = no value -> float32 metres."""
    path = Path(path)
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise InputError("unreadable depth PNG", path)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise InputError(f"depth PNG must be 16-bit single channel, found {d.dtype} with shape {d.shape}", path)
    return d.astype(np.float32) / 256.0


def encode_depth_png(depth: np.ndarray) -> np.ndarray:
    """Metres (float) -> uint16 metres x 256 (0 where depth is 0, NaN or out of range)."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0)
    d = np.where(d > 0, np.round(d * 256.0), 0)
    return np.clip(d, 0, 65535).astype(np.uint16)


def resize_image(img: np.ndarray, width: int, height: int) -> np.ndarray:
    h, w = img.shape[:2]
    if (w, h) == (width, height):
        return img
    interp = cv2.INTER_AREA if width < w and height < h else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def resize_depth(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize, so no depth is invented between surfaces."""
    h, w = depth.shape[:2]
    if (w, h) == (width, height):
        return depth
    return cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)


def make_frame(
    index: int,
    timestamp: float,
    raw: np.ndarray,
    intr: Intrinsics,
    size: tuple[int, int] | None,
    path: str = "",
    depth: np.ndarray | None = None,
) -> Frame:
    """Build a Frame from a raw uint8 image, resizing to ``size`` = (height, width) if given."""
    if size is not None:
        height, width = size
        raw = resize_image(raw, width, height)
        if depth is not None:
            depth = resize_depth(depth, width, height)
        intr = intr.resized(width, height)
    if raw.ndim == 2:
        gray = raw
        rgb = np.repeat(raw[..., None], 3, axis=2)
    else:
        rgb = raw
        gray = cv2.cvtColor(raw, cv2.COLOR_RGB2GRAY)
    return Frame(index, float(timestamp), rgb.astype(np.float32) / 255.0, gray, intr, path, depth)


def check_size(height, width, where: str = "--height/--width") -> tuple[int, int]:
    """Validate a resolution: both positive integers."""
    try:
        h, w = int(height), int(width)
        if h != float(height) or w != float(width):
            raise ValueError
    except (TypeError, ValueError):
        raise InputError(f"resolution must be positive integers, got {height}x{width}", where) from None
    if h <= 0 or w <= 0:
        raise InputError(f"resolution must be positive integers, got {height}x{width}", where)
    return h, w
