"""ROS 1 and ROS 2 bags (read with ``rosbags``): one image topic with its ``camera_info``.

The input is a ROS 1 ``.bag`` file or a ROS 2 bag folder (``metadata.yaml`` with ``.db3`` or
``.mcap`` storage; a ``.db3``/``.mcap`` file stands for its folder).  The image topic is
``sensor_msgs/Image`` (``mono8``, ``mono16``, ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``,
``bayer_*8``) or ``sensor_msgs/CompressedImage`` (anything OpenCV decodes: JPEG, PNG); it is
``topic``, or the only image topic of the bag.  The camera is a camera YAML when given, else the
``sensor_msgs/CameraInfo`` of the same namespace (``/cam/image_raw`` -> ``/cam/camera_info``) or
the bag's only camera-info topic.

Opening reads the topic once (deserializing, not decoding, raw images; compressed images'
sizes from their headers) to collect each frame's header stamp (the bag's record time where the
stamp is zero) and size, so that timestamps (strictly increasing) and sizes (all equal, equal
to the camera's) are checked before any frame is processed.  A frame is then read by its record
time (an indexed look-up in the bag).
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import InputError
from .calibration import CameraCalibration, calibration_from_matrix, lens_model
from .frames import decoded_to_rgb
from .source import CameraSource

logger = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"

_ENCODINGS = {  # encoding -> (channels, dtype)
    "mono8": (1, np.uint8),
    "8uc1": (1, np.uint8),
    "rgb8": (3, np.uint8),
    "bgr8": (3, np.uint8),
    "8uc3": (3, np.uint8),
    "rgba8": (4, np.uint8),
    "bgra8": (4, np.uint8),
    "8uc4": (4, np.uint8),
    "mono16": (1, np.uint16),
    "16uc1": (1, np.uint16),
    "bayer_rggb8": (1, np.uint8),
    "bayer_bggr8": (1, np.uint8),
    "bayer_gbrg8": (1, np.uint8),
    "bayer_grbg8": (1, np.uint8),
}
# ROS Bayer names give the first row's pattern, OpenCV's the second's (as cv_bridge maps them).
_BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}


def decode_raw_image(msg, where) -> np.ndarray:
    """A ``sensor_msgs/Image`` -> uint8 RGB (H, W, 3) or gray (H, W)."""
    enc = str(msg.encoding).lower()
    if enc not in _ENCODINGS:
        raise InputError(f"unsupported image encoding {msg.encoding!r} (" + ", ".join(_ENCODINGS) + ")", where)
    ch, dtype = _ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if step < w * ch * item or data.size < h * step:
        raise InputError(
            f"image message of {data.size} bytes does not hold {h} rows of {step} bytes ({w}x{h} {msg.encoding})", where
        )
    rows = data[: h * step].reshape(h, step)[:, : w * ch * item]
    dt = np.dtype(dtype).newbyteorder(">" if getattr(msg, "is_bigendian", 0) else "<")
    img = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch).astype(dtype)
    if enc in _BAYER:
        return cv2.cvtColor(img[..., 0], _BAYER[enc])
    if enc in ("rgb8", "rgba8"):
        img = img[..., :3]
        return np.ascontiguousarray(img)
    if ch == 1:
        img = img[..., 0]
    return decoded_to_rgb(img)  # bgr(a) and 16-bit as OpenCV would have them


def decode_compressed_image(msg, where) -> np.ndarray:
    fmt = str(getattr(msg, "format", ""))
    if "compresseddepth" in fmt.lower():
        raise InputError(f"compressedDepth images ({fmt!r}) are not supported: choose a colour or gray topic", where)
    img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"compressed image ({fmt!r}) could not be decoded", where)
    return decoded_to_rgb(img)


def _compressed_size(msg, where) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(bytes(msg.data))) as im:
            return int(im.size[0]), int(im.size[1])
    except (UnidentifiedImageError, OSError, ValueError):
        img = decode_compressed_image(msg, where)
        return int(img.shape[1]), int(img.shape[0])


def _field(msg, *names):
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(names[0])


def calibration_from_camera_info(msg, where: str) -> CameraCalibration:
    """A ``sensor_msgs/CameraInfo`` (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d``) as a calibration."""
    K = np.asarray(_field(msg, "k", "K"), dtype=np.float64)
    D = np.asarray(_field(msg, "d", "D"), dtype=np.float64)
    if K.size != 9 or not np.any(K):
        raise InputError("camera_info has no camera matrix K (all zero: the camera is not calibrated)", where)
    model = lens_model(getattr(msg, "distortion_model", "plumb_bob"), where, "distortion_model")
    bx, by = int(getattr(msg, "binning_x", 0) or 1), int(getattr(msg, "binning_y", 0) or 1)
    K = K.reshape(3, 3).copy()
    if (bx, by) != (1, 1):  # binned images: scale the full-resolution calibration
        K[0] /= bx
        K[1] /= by
    return calibration_from_matrix(K, D, int(msg.width) // bx, int(msg.height) // by, model, where, "K")


def _bag_path(path: Path) -> Path:
    if path.is_file() and path.suffix.lower() in (".db3", ".mcap"):
        return path.parent
    return path


class BagSequence(CameraSource):
    """Frames of one image topic of a ROS bag (see the module docstring), undistorted."""

    layout = "rosbag"

    def __init__(
        self,
        path: str | Path,
        topic: str | None = None,
        calibration: CameraCalibration | None = None,
        size: tuple[int, int] | None = None,
    ):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.dir = _bag_path(Path(path))
        self.size = size
        self._reader: AnyReader | None = None
        try:
            reader = AnyReader([self.dir], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except Exception as exc:  # rosbags raises its own errors for unreadable bags
            raise InputError(f"not a readable ROS bag ({exc.__class__.__name__}: {str(exc)[:160]})", self.dir) from None
        self._reader = reader
        images = sorted({c.topic: c.msgtype for c in reader.connections if c.msgtype in IMAGE_TYPES}.items())
        if not images:
            raise InputError("no sensor_msgs/Image or CompressedImage topic in the bag", self.dir)
        if topic is None:
            if len(images) > 1:
                raise InputError(
                    "several image topics: choose one with --topic ("
                    + ", ".join(f"{t} [{m.rsplit('/', 1)[-1]}]" for t, m in images)
                    + ")",
                    self.dir,
                )
            topic = images[0][0]
        elif topic not in dict(images):
            raise InputError(
                f"no image topic {topic!r} in the bag (image topics: " + ", ".join(t for t, _ in images) + ")", self.dir
            )
        self.topic = topic
        self.msgtype = dict(images)[topic]
        self.name = topic.strip("/").replace("/", "_") or "bag"
        self._conns = [c for c in reader.connections if c.topic == topic]
        where = f"{self.dir} [{topic}]"
        record, stamps, sizes = [], [], []
        for conn, t, raw in reader.messages(connections=self._conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)  # a generated sensor_msgs class
            st = msg.header.stamp
            stamp = int(st.sec) * 1_000_000_000 + int(st.nanosec)
            record.append(int(t))
            stamps.append(stamp if stamp > 0 else int(t))
            if self.msgtype.endswith("/CompressedImage"):
                sizes.append(_compressed_size(msg, f"{where} message {len(record) - 1}"))
            else:
                sizes.append((int(msg.width), int(msg.height)))
        if not record:
            raise InputError(f"topic {topic} has no messages", self.dir)
        self.record_ns = np.array(record, dtype=np.int64)
        # a frame is looked up by record time; equal record times are told apart by their order
        self._dup = np.zeros(len(record), dtype=np.int64)
        for k in range(1, len(record)):
            if record[k] == record[k - 1]:
                self._dup[k] = self._dup[k - 1] + 1
        self.stamps_ns = np.array(stamps, dtype=np.int64)
        bad = np.flatnonzero(np.diff(self.stamps_ns) <= 0)
        if bad.size:
            k = int(bad[0]) + 1
            raise InputError(
                f"image timestamps not strictly increasing on {topic}: message {k} has stamp "
                f"{self.stamps_ns[k] / 1e9:.9f} s after {self.stamps_ns[k - 1] / 1e9:.9f} s",
                self.dir,
            )
        for k, s in enumerate(sizes):
            if s != sizes[0]:
                raise InputError(
                    f"mixed image sizes on {topic}: message {k} is {s[0]}x{s[1]}, message 0 is "
                    f"{sizes[0][0]}x{sizes[0][1]}",
                    self.dir,
                )
        self.times = self.stamps_ns / 1e9
        if calibration is None:
            calibration = self._camera_info(reader, topic, where)
        self._init_camera(calibration, sizes[0][0], sizes[0][1], f"{where} message 0")
        self._gt = None

    def _camera_info(self, reader, topic: str, where: str) -> CameraCalibration:
        infos = sorted({c.topic for c in reader.connections if c.msgtype == CAMERA_INFO_TYPE})
        base = topic.removesuffix("/compressed")
        ns = base.rsplit("/", 1)[0]
        match = [t for t in infos if t == f"{ns}/camera_info"]
        if not match and len(infos) == 1:
            match = infos
        if not match:
            found = f" (camera-info topics: {', '.join(infos)})" if infos else ""
            raise InputError(f"no camera_info for {topic}{found}: give --camera FILE", self.dir)
        info_topic = match[0]
        conns = [c for c in reader.connections if c.topic == info_topic]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            logger.info("%s: camera from %s", self.dir, info_topic)
            return calibration_from_camera_info(msg, f"{self.dir} [{info_topic}]")
        raise InputError(f"camera-info topic {info_topic} has no messages: give --camera FILE", self.dir)

    def _message(self, i: int):
        t = int(self.record_ns[i])
        if self._reader is None:  # as a closed file does
            raise ValueError(f"{self.dir}: read from a closed bag")
        same_time = self._reader.messages(connections=self._conns, start=t, stop=t + 1)
        for k, (conn, _, raw) in enumerate(same_time):
            if k == self._dup[i]:
                return self._reader.deserialize(raw, conn.msgtype)
        raise InputError(f"message {i} of {self.topic} could not be read back", self.dir)

    def read_raw(self, i: int) -> np.ndarray:
        msg = self._message(i)
        where = self.frame_path(i)
        if self.msgtype.endswith("/CompressedImage"):
            return decode_compressed_image(msg, where)
        return decode_raw_image(msg, where)

    def frame_path(self, i: int) -> str:
        return f"{self.dir} [{self.topic}] message {i}"

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass
