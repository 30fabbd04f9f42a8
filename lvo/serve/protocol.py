"""The messages of an lvo session, over one WebSocket (``ws://HOST:PORT/session``).

A session is one camera's stream.  Control messages are JSON text messages with a ``type``; frames
are binary messages.  Version :data:`PROTOCOL`.

Client -> server:

* ``{"type": "open", "protocol": 1, "name": str, "camera": {"fx", "fy", "cx", "cy", "width",
  "height"}}``: the first message; the pinhole calibration of the frames that follow (undistorted
  images).  The server answers ``ready``.
* a **frame**: a binary message ``b"LVOF"``, a 4-byte big-endian header length, a JSON header
  ``{"index": int, "timestamp": float}`` (the client's frame number, strictly increasing, and
  seconds, strictly increasing), then the encoded image (PNG or JPEG, 8-bit gray or colour, the
  calibration's size).  The server answers ``pose`` (or ``dropped``, or ``error`` for that frame).
* ``{"type": "finish"}``: no more frames; the server answers ``result`` once every queued frame
  is processed.
* ``{"type": "figures", "figures": {...}}`` (optional, after ``result``): the client's report
  figures (ATE, ...), shown in the live view.

Server -> client:

* ``{"type": "ready", "session": id, "protocol": 1, "limits": {...}, "backpressure": str}``
* ``{"type": "pose", "index", "timestamp", "T_w": 12 numbers, "estimated": bool, "kind": str,
  "updated": {index: 12 numbers}, "server_ms": float}``: ``T_w`` is the 3x4 top of the 4x4
  camera-to-world pose, row-major (a KITTI pose line); ``kind`` is ``held`` while the start-up
  domain check holds the first frames and ``pending`` before the first map (their poses come
  later in ``updated``), else ``init``, ``keyframe``, ``frame`` or ``lost``; ``updated`` holds
  earlier frames the graph moved.
* ``{"type": "dropped", "index", "dropped": total}``: a queued frame dropped by the
  ``drop-oldest`` policy (it is not part of the run).
* ``{"type": "result", "frames": [index...], "timestamps": [...], "optimized": [12 numbers...],
  "raw": [...] or null, "stats": {...}, "dropped": n, "refused": n}``: the run's final
  trajectories (one pose per processed frame, the first the identity) and statistics.
* ``{"type": "error", "code": str, "message": str, "fatal": bool, "index"?: int}``: a refused
  message; ``fatal`` errors close the session (code :data:`CLOSE_POLICY` and friends), others
  refuse only that message.

Floats travel as JSON numbers written with Python's shortest round-trip ``repr``, so a pose
arrives bit-identical.
"""

from __future__ import annotations

import json
import logging
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

PROTOCOL = 1
FRAME_MAGIC = b"LVOF"
_HEADER_LEN = struct.Struct(">I")
MAX_FRAME_HEADER = 4096  # bytes of a frame's JSON header
SESSION_PATH = "/session"

# WebSocket close codes (RFC 6455 section 7.4.1)
CLOSE_NORMAL = 1000
CLOSE_GOING_AWAY = 1001
CLOSE_PROTOCOL = 1002
CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009
CLOSE_TRY_AGAIN = 1013

# error codes
E_MALFORMED = "malformed"  # not JSON, no type, bad field
E_UNKNOWN_TYPE = "unknown_type"
E_NOT_OPEN = "not_open"  # a frame or finish before open
E_ALREADY_OPEN = "already_open"
E_BAD_CAMERA = "bad_camera"
E_FRAME_TOO_LARGE = "frame_too_large"
E_BAD_FRAME = "bad_frame"  # undecodable image, wrong size, index or time not increasing
E_TOO_MANY_FRAMES = "too_many_frames"
E_FINISHED = "finished"  # a frame after finish
E_SERVER_FULL = "server_full"
E_UNAUTHORIZED = "unauthorized"
E_SHUTDOWN = "shutdown"
E_RUN_FAILED = "run_failed"
E_VERSION = "protocol_version"


class ProtocolError(Exception):
    """A message the server (or client) refuses: ``code`` (one of the ``E_*`` names), ``message``,
    ``fatal`` (the session ends), and the frame ``index`` it concerns, if any."""

    def __init__(self, code: str, message: str, fatal: bool = False, index: int | None = None):
        super().__init__(message)
        self.code, self.message, self.fatal, self.index = code, message, fatal, index

    def to_message(self) -> dict:
        out: dict[str, Any] = {"type": "error", "code": self.code, "message": self.message, "fatal": self.fatal}
        if self.index is not None:
            out["index"] = self.index
        return out


# --------------------------------------------------------------------------- JSON
def _clean(o: Any) -> Any:
    """numpy values to Python ones, non-finite floats to None, keys to strings."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, (str, int, bool)) or o is None:
        return o
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, np.generic):
        return _clean(o.item())
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def dumps(msg: dict) -> str:
    """A message as strict JSON (numpy values converted, non-finite floats as null)."""
    try:  # the common case, plain and finite, without the walk through the message
        return json.dumps(msg, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError):
        return json.dumps(_clean(msg), allow_nan=False, separators=(",", ":"))


def loads(text: str | bytes) -> dict:
    """A control message: a JSON object with a string ``type``; else :class:`ProtocolError`."""
    try:
        msg = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ProtocolError(E_MALFORMED, f"not JSON: {exc}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise ProtocolError(E_MALFORMED, "a control message is a JSON object with a string 'type'")
    return msg


# --------------------------------------------------------------------------- poses
def pose_to_wire(T: np.ndarray) -> list[float]:
    """4x4 pose -> its 3x4 top, row-major (12 floats, a KITTI pose line)."""
    return [float(x) for x in np.asarray(T, dtype=np.float64)[:3, :4].reshape(-1)]


def pose_from_wire(v: Any, what: str = "pose") -> np.ndarray:
    """12 numbers -> 4x4 pose; ProtocolError if it is not 12 finite numbers."""
    try:
        a = np.asarray(v, dtype=np.float64).reshape(3, 4)
    except (TypeError, ValueError):
        raise ProtocolError(E_MALFORMED, f"{what}: 12 numbers expected") from None
    if not np.all(np.isfinite(a)):
        raise ProtocolError(E_MALFORMED, f"{what}: not finite")
    T = np.eye(4)
    T[:3, :4] = a
    return T


# --------------------------------------------------------------------------- camera
def camera_to_wire(intr) -> dict:
    return {
        "fx": float(intr.fx),
        "fy": float(intr.fy),
        "cx": float(intr.cx),
        "cy": float(intr.cy),
        "width": int(intr.width),
        "height": int(intr.height),
    }


def camera_from_wire(d: Any, max_side: int):
    """The ``camera`` of an ``open`` message -> :class:`~lvo.geometry.camera.Intrinsics`, checked
    (finite positive focal lengths, principal point inside the image, sides 8..``max_side``)."""
    from ..errors import InputError
    from ..geometry.camera import Intrinsics, check_intrinsics

    if not isinstance(d, dict):
        raise ProtocolError(E_BAD_CAMERA, "camera: an object {fx, fy, cx, cy, width, height} expected", fatal=True)
    vals = {}
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        v = d.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ProtocolError(E_BAD_CAMERA, f"camera.{key}: a finite number expected, got {v!r}", fatal=True)
        vals[key] = v
    for key in ("width", "height"):
        if vals[key] != int(vals[key]) or not 8 <= vals[key] <= max_side:
            raise ProtocolError(
                E_BAD_CAMERA, f"camera.{key}: an integer from 8 to {max_side} expected, got {vals[key]!r}", fatal=True
            )
    intr = Intrinsics(
        float(vals["fx"]),
        float(vals["fy"]),
        float(vals["cx"]),
        float(vals["cy"]),
        int(vals["width"]),
        int(vals["height"]),
    )
    try:
        check_intrinsics(intr, "camera")
    except InputError as exc:
        raise ProtocolError(E_BAD_CAMERA, exc.message, fatal=True) from None
    return intr


# --------------------------------------------------------------------------- frames
@dataclass
class FrameMessage:
    """A frame as it travels: the client's index, the timestamp and the encoded image."""

    index: int
    timestamp: float
    data: bytes


def pack_frame(index: int, timestamp: float, data: bytes) -> bytes:
    """A binary frame message (see the module docstring)."""
    header = json.dumps({"index": int(index), "timestamp": float(timestamp)}).encode()
    return FRAME_MAGIC + _HEADER_LEN.pack(len(header)) + header + bytes(data)


def unpack_frame(payload: bytes) -> FrameMessage:
    """A binary frame message -> :class:`FrameMessage`; :class:`ProtocolError` if malformed."""
    if len(payload) < 8 or payload[:4] != FRAME_MAGIC:
        raise ProtocolError(E_MALFORMED, "a binary message is a frame: b'LVOF', header length, JSON header, image")
    (n,) = _HEADER_LEN.unpack_from(payload, 4)
    if n > MAX_FRAME_HEADER or 8 + n > len(payload):
        raise ProtocolError(E_MALFORMED, f"frame header length {n} is out of range")
    try:
        header = json.loads(payload[8 : 8 + n])
    except (ValueError, UnicodeDecodeError):
        raise ProtocolError(E_MALFORMED, "frame header is not JSON") from None
    if not isinstance(header, dict):
        raise ProtocolError(E_MALFORMED, "frame header is not a JSON object")
    index, ts = header.get("index"), header.get("timestamp")
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ProtocolError(E_MALFORMED, f"frame index: a non-negative integer expected, got {index!r}")
    if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts):
        raise ProtocolError(E_MALFORMED, f"frame timestamp: a finite number expected, got {ts!r}", index=index)
    return FrameMessage(index, float(ts), payload[8 + n :])


# --------------------------------------------------------------------------- images
def encode_image(image: np.ndarray, encoding: str = "png", jpeg_quality: int = 95) -> bytes:
    """uint8 RGB (H, W, 3) or gray (H, W) -> PNG or JPEG bytes (OpenCV)."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if encoding == "png":
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    elif encoding in ("jpeg", "jpg"):
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"unknown encoding {encoding!r}")
    if not ok:
        raise ValueError("image encoding failed")
    return buf.tobytes()


def frame_pixels(frame) -> np.ndarray:
    """A pipeline :class:`~lvo.data.frames.Frame` back to the uint8 image it was made from: gray
    (H, W) when its three channels are the gray image (a grayscale source), else RGB (H, W, 3).
    Exact: frames hold uint8 / 255 in float32."""
    rgb = np.rint(np.asarray(frame.image, dtype=np.float32) * 255.0).astype(np.uint8)
    g = frame.gray
    if (
        g is not None
        and np.array_equal(rgb[..., 0], g)
        and np.array_equal(rgb[..., 1], g)
        and np.array_equal(rgb[..., 2], g)
    ):
        return np.ascontiguousarray(g)
    return rgb


def image_header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding pixels (PIL), or None."""
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format not in ("PNG", "JPEG"):
                return None
            return int(im.size[0]), int(im.size[1])
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError, SyntaxError):
        return None
