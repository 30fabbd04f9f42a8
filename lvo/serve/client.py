"""The robot's side: stream a sequence (or a camera) to an ``lvo-serve`` server and collect the poses.

:func:`stream` opens a session with the source's pinhole calibration, sends every frame as a PNG
(lossless: the server sees the very frame the source gave) or JPEG with its timestamp, at the
source's own rate or as fast as the server takes them, and receives each frame's pose and the
earlier poses the graph moved.  After the last frame it asks for the run's result and returns a
:class:`StreamResult` whose :attr:`StreamResult.run` is a :class:`~lvo.pipeline.types.RunResult`
(optimized and raw trajectory, the source's ground truth, the server's statistics and the
stream's own figures), ready for :func:`lvo.outputs.write_outputs`.

Sending and receiving run concurrently (two asyncio tasks), so frames are in flight while
earlier ones are processed.  At rate ``max`` the client keeps at most the server's queue length
plus one frame unanswered (:attr:`StreamOptions.in_flight`): the server never waits for a frame and
no frame waits in socket buffers, so latency stays bounded.  At rate ``source`` frames go at their
own times, as from a camera, and the server's backpressure policy decides what happens when it
is slower (``block``: sends wait; ``drop-oldest``: the server drops frames and says which).
"""

from __future__ import annotations

import asyncio
import logging
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from ..errors import InputError
from . import protocol as P

logger = logging.getLogger(__name__)

__all__ = [
    "StreamOptions",
    "StreamResult",
    "StreamError",
    "CameraDevice",
    "session_url",
    "stream",
    "stream_async",
    "frame_reader",
]

RATES = ("source", "max")


class StreamError(Exception):
    """The server refused the session or ended it: ``code`` as in :mod:`lvo.serve.protocol`."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


@dataclass
class StreamOptions:
    server: str = "ws://127.0.0.1:8765"
    token: str | None = None
    rate: str = "source"  # "source": the source's own frame times; "max": as fast as possible
    speed: float = 1.0  # with rate "source": play faster (2.0) or slower (0.5)
    encoding: str = "png"
    jpeg_quality: int = 95
    name: str | None = None  # the session's name (default: the source's)
    max_frames: int | None = None
    in_flight: int | None = None  # with rate "max": frames sent ahead of the last answer (None: the
    # server's queue length + 1: one being processed, a full queue behind it)
    connect_timeout_s: float = 30.0
    result_timeout_s: float = 900.0  # after the last frame, for the result
    progress: bool = False


@dataclass
class StreamResult:
    """What a stream brought back (see the module docstring)."""

    run: Any  # lvo.pipeline.types.RunResult, or None when the server gave none
    session: str
    frames_sent: int
    poses: dict[int, np.ndarray]  # the latest pose each frame was given while streaming
    kinds: dict[int, str]
    latency_s: dict[int, float]  # send -> pose, per frame
    dropped: list[int]
    refused: list[dict]
    seconds: float
    shutdown: bool = False  # the server stopped during the stream
    errors: list[dict] = field(default_factory=list)

    @property
    def fps(self) -> float | None:
        n = len(self.latency_s)
        return n / self.seconds if self.seconds > 0 and n else None

    def latency_ms(self) -> tuple[float | None, float | None]:
        """(median, p95) of the per-frame latency in milliseconds."""
        v = np.asarray(list(self.latency_s.values()), dtype=np.float64) * 1000.0
        if v.size == 0:
            return None, None
        return float(statistics.median(v.tolist())), float(np.percentile(v, 95))


def session_url(server: str) -> str:
    """``ws://HOST:PORT`` (or ``http://``, ``https://``, ``wss://``; a bare ``HOST:PORT``) -> the
    session URL ``ws://HOST:PORT/session``."""
    s = server.strip()
    if "://" not in s:
        s = "ws://" + s
    parts = urlsplit(s)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme.lower())
    if scheme is None or not parts.netloc:
        raise InputError(f"not a server URL: {server!r} (ws://HOST:PORT)", "--server")
    path = parts.path if parts.path not in ("", "/") else P.SESSION_PATH
    return urlunsplit((scheme, parts.netloc, path, "", ""))


# --------------------------------------------------------------------------- frame sources
class CameraDevice:
    """Live frames from a camera (``cv2.VideoCapture(index)``), undistorted with its calibration.

    Timestamps are seconds since the first frame (the host's monotonic clock)."""

    def __init__(self, index: int, calibration, max_frames: int | None = None):
        import cv2

        from ..data.calibration import read_camera_yaml

        where = f"camera {index}"
        self.cap = cv2.VideoCapture(int(index))
        if not self.cap.isOpened():
            raise InputError(f"camera device {index} could not be opened", where)
        ok, first = self.cap.read()
        if not ok or first is None:
            self.cap.release()
            raise InputError(f"camera device {index} gave no frame", where)
        if calibration is None:
            self.cap.release()
            raise InputError("a camera needs its calibration: give --camera FILE", where)
        calib = calibration if not isinstance(calibration, (str, Path)) else read_camera_yaml(calibration)
        h, w = first.shape[:2]
        self.calibration = calib.with_size(w, h, where).check()
        self.undistorter = self.calibration.undistorter()
        self.intrinsics = self.undistorter.intrinsics
        self.name = f"camera{index}"
        self.dir = Path(where)
        self.ground_truth = None
        self.max_frames = max_frames
        self._first: np.ndarray | None = first
        self._t0: float | None = None

    def read(self, i: int):
        """Frame ``i`` (in order) or None at the end (``max_frames``, or the device gave none)."""
        from ..data.frames import decoded_to_rgb, make_frame

        if self.max_frames is not None and i >= self.max_frames:
            return None
        if i == 0 and self._first is not None:
            img, self._first = self._first, None
        else:
            ok, img = self.cap.read()
            if not ok or img is None:
                return None
        now = time.monotonic()
        self._t0 = now if self._t0 is None else self._t0
        raw = decoded_to_rgb(img)
        return make_frame(i, now - self._t0, self.undistorter.image(raw), self.intrinsics, None, f"{self.dir}#{i}")

    def close(self) -> None:
        self.cap.release()


def frame_reader(source, max_frames: int | None = None) -> tuple[Callable[[int], Any], int | None]:
    """(read(i) -> Frame or None at the end, number of frames or None when unknown) for a
    sequence source or a :class:`CameraDevice`."""
    if isinstance(source, CameraDevice):
        return source.read, source.max_frames
    n = len(source) if max_frames is None else min(len(source), int(max_frames))

    def read(i: int):
        return source[i] if i < n else None

    return read, n


# --------------------------------------------------------------------------- the stream
class _Stream:
    """The state shared by the sending and the receiving task."""

    def __init__(self, progress: bool, total: int | None):
        self.sent_at: dict[int, float] = {}
        self.latency: dict[int, float] = {}
        self.poses: dict[int, np.ndarray] = {}
        self.kinds: dict[int, str] = {}
        self.dropped: list[int] = []
        self.refused: list[dict] = []
        self.errors: list[dict] = []
        self.result: dict | None = None
        self.fatal: dict | None = None
        self.shutdown = False
        self.closed = asyncio.Event()
        self.got_result = asyncio.Event()
        self.answered = 0
        self.answer_event = asyncio.Event()
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="lvo-stream", unit="frame", dynamic_ncols=True)

    def answer(self) -> None:
        self.answered += 1
        self.answer_event.set()
        if self.bar is not None:
            self.bar.update(1)


async def _receive(ws, st: _Stream) -> None:
    import aiohttp

    try:
        async for msg in ws:
            if msg.type != aiohttp.WSMsgType.TEXT:
                if msg.type == aiohttp.WSMsgType.ERROR:
                    st.errors.append({"type": "error", "code": "connection", "message": str(ws.exception())})
                break
            m = P.loads(msg.data)
            kind = m["type"]
            if kind == "pose":
                i = int(m["index"])
                t_sent = st.sent_at.get(i)
                if t_sent is not None:
                    st.latency[i] = time.perf_counter() - t_sent
                st.poses[i] = P.pose_from_wire(m["T_w"])
                st.kinds[i] = m["kind"]
                for j, T in m.get("updated", {}).items():
                    st.poses[int(j)] = P.pose_from_wire(T)
                st.answer()
            elif kind == "dropped":
                st.dropped.append(int(m["index"]))
                st.answer()
            elif kind == "result":
                st.result = m
                st.got_result.set()
            elif kind == "error":
                st.errors.append(m)
                if m.get("code") == P.E_SHUTDOWN:
                    st.shutdown = True
                if m.get("fatal"):
                    st.fatal = m
                elif "index" in m:
                    st.refused.append(m)
                    st.answer()
                logger.warning("server: %s: %s", m.get("code"), m.get("message"))
    finally:
        st.closed.set()
        st.answer_event.set()
        st.got_result.set()  # nothing more will come


async def _send(ws, read, n: int | None, opts: StreamOptions, st: _Stream, first, window: int) -> int:
    loop = asyncio.get_running_loop()

    def prepare(i: int):
        frame = first if i == 0 else read(i)
        if frame is None:
            return None
        return frame.timestamp, P.encode_image(P.frame_pixels(frame), opts.encoding, opts.jpeg_quality)

    sent = 0
    t0 = ts0 = None
    nxt: asyncio.Future | None = loop.run_in_executor(None, prepare, 0)
    i = 0
    while nxt is not None and not st.closed.is_set() and not st.shutdown:
        item = await nxt
        if item is None:
            break
        ts, data = item
        nxt = loop.run_in_executor(None, prepare, i + 1) if n is None or i + 1 < n else None
        if opts.rate == "max":  # as fast as the server takes them, at most ``window`` unanswered
            while sent - st.answered >= window and not st.closed.is_set():
                st.answer_event.clear()
                await st.answer_event.wait()
        elif opts.rate == "source":
            if t0 is None:
                t0, ts0 = time.perf_counter(), ts
            delay = t0 + (ts - ts0) / opts.speed - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
        st.sent_at[i] = time.perf_counter()
        try:
            await ws.send_bytes(P.pack_frame(i, ts, data))
        except (ConnectionError, RuntimeError):
            break
        sent += 1
        i += 1
        if nxt is None:
            break
    if nxt is not None:
        nxt.cancel()
    if not st.closed.is_set() and not st.shutdown:
        try:
            await ws.send_str(P.dumps({"type": "finish"}))
        except (ConnectionError, RuntimeError):
            pass
    return sent


async def stream_async(source, opts: StreamOptions, report: Callable[[Any], dict | None] | None = None) -> StreamResult:
    """Stream ``source`` (a sequence source or a :class:`CameraDevice`) to the server.

    ``report``: called (in a thread) with the :class:`~lvo.pipeline.types.RunResult` before the
    session closes; the figures it returns are sent to the server for the live view.
    Raises :class:`~lvo.errors.InputError` when the server cannot be reached or refuses the
    token, :class:`StreamError` when it refuses or ends the session without a result."""
    import aiohttp

    if opts.rate not in RATES:
        raise InputError(f"must be one of {', '.join(RATES)}, got {opts.rate!r}", "--rate")
    if not (opts.speed > 0 and np.isfinite(opts.speed)):
        raise InputError(f"must be a positive number, got {opts.speed!r}", "--speed")
    url = session_url(opts.server)
    read, n = frame_reader(source, opts.max_frames)
    first = read(0)
    if first is None:
        raise InputError("no frames to stream", getattr(source, "dir", None))
    name = opts.name or str(getattr(source, "name", "stream"))
    headers = {"Authorization": f"Bearer {opts.token}"} if opts.token else {}
    timeout = aiohttp.ClientTimeout(total=None, connect=opts.connect_timeout_s, sock_connect=opts.connect_timeout_s)
    async with aiohttp.ClientSession(timeout=timeout) as http:
        try:
            ws = await http.ws_connect(
                url, headers=headers, max_msg_size=1 << 30, autoping=True, heartbeat=None, compress=0
            )
        except aiohttp.WSServerHandshakeError as exc:
            what = {
                401: "the server refused the token (give the server's --token-file)",
                403: "the server refused the session",
                503: "the server is full or stopping",
            }
            raise InputError(
                f"{what.get(exc.status, 'the server refused the connection')} (HTTP {exc.status})", url
            ) from None
        except (TimeoutError, aiohttp.ClientConnectionError, OSError) as exc:
            raise InputError(f"cannot reach the server ({exc.__class__.__name__}: {exc})", url) from None
        async with ws:
            await ws.send_str(
                P.dumps(
                    {"type": "open", "protocol": P.PROTOCOL, "name": name, "camera": P.camera_to_wire(first.intrinsics)}
                )
            )
            ready = await _first_reply(ws, opts.connect_timeout_s)
            sid = ready["session"]
            st = _Stream(opts.progress, n)
            t_start = time.perf_counter()
            receiver = asyncio.ensure_future(_receive(ws, st))
            try:
                queue = int((ready.get("limits") or {}).get("queue", 8))
                window = int(opts.in_flight) if opts.in_flight else queue + 1
                sent = await _send(ws, read, n, opts, st, first, max(1, window))
                try:
                    await asyncio.wait_for(st.got_result.wait(), opts.result_timeout_s)
                except TimeoutError:
                    raise StreamError("timeout", f"no result within {opts.result_timeout_s:g} s") from None
                seconds = time.perf_counter() - t_start
                out = StreamResult(
                    None,
                    sid,
                    sent,
                    st.poses,
                    st.kinds,
                    st.latency,
                    st.dropped,
                    st.refused,
                    seconds,
                    st.shutdown,
                    st.errors,
                )
                if st.result is None:
                    f = st.fatal or (
                        st.errors[-1]
                        if st.errors
                        else {
                            "code": "closed",
                            "message": f"the server closed the session (WebSocket code {ws.close_code})",
                        }
                    )
                    raise StreamError(str(f.get("code")), str(f.get("message")))
                out.run = result_to_run(st.result, source, out, url)
                if report is not None:
                    figures = await asyncio.get_running_loop().run_in_executor(None, report, out.run)
                    if figures and not ws.closed:
                        try:
                            await ws.send_str(P.dumps({"type": "figures", "figures": figures}))
                        except (ConnectionError, RuntimeError):
                            pass  # the server has closed the session (it is stopping)
                return out
            finally:
                if st.bar is not None:
                    st.bar.close()
                if not ws.closed:
                    await ws.close()
                receiver.cancel()


async def _first_reply(ws, timeout: float) -> dict:
    import aiohttp

    try:
        msg = await ws.receive(timeout=timeout)
    except TimeoutError:
        raise StreamError("timeout", f"no answer to 'open' within {timeout:g} s") from None
    if msg.type != aiohttp.WSMsgType.TEXT:
        raise StreamError("closed", f"the server closed the session ({ws.close_code})")
    m = P.loads(msg.data)
    if m["type"] == "error":
        raise StreamError(str(m.get("code")), str(m.get("message")))
    if m["type"] != "ready":
        raise StreamError(P.E_MALFORMED, f"expected 'ready', got {m['type']!r}")
    return m


def stream(source, opts: StreamOptions, report: Callable[[Any], dict | None] | None = None) -> StreamResult:
    """:func:`stream_async` in its own event loop."""
    return asyncio.run(stream_async(source, opts, report))


# --------------------------------------------------------------------------- the result
def _ground_truth(source, frames: np.ndarray, times: np.ndarray, contiguous: bool):
    from ..data.trajectory import Trajectory

    gt = getattr(source, "ground_truth", None)
    if gt is None:
        return None
    n = len(frames)
    if contiguous:  # as the pipeline's finish() cuts it, so the report equals lvo-run's
        if len(gt) != n:
            gt = Trajectory(gt.poses[:n], gt.timestamps[:n] if gt.timestamps is not None else times, name=gt.name)
        return gt
    # frames were dropped or refused: the estimates carry frame indices, the reference too
    ids = gt.meta.get("frames")
    ids = np.arange(len(gt)) if ids is None else np.asarray(ids, dtype=np.int64)
    return Trajectory(gt.poses, gt.timestamps, name=gt.name, meta=dict(gt.meta), frame_ids=ids)


def result_to_run(msg: dict, source, streamed: StreamResult, url: str = ""):
    """The server's ``result`` message -> a :class:`~lvo.pipeline.types.RunResult` with the
    source's ground truth and the stream's figures in ``stats``."""
    from ..data.trajectory import Trajectory
    from ..pipeline.types import RunResult

    name = str(getattr(source, "name", msg.get("name", "stream")))
    frames = np.asarray(msg["frames"], dtype=np.int64)
    times = np.asarray(msg["timestamps"], dtype=np.float64)
    contiguous = bool(np.array_equal(frames, np.arange(len(frames))))
    ids = None if contiguous else frames

    def traj(poses, suffix):
        if poses is None:
            return None
        T = np.stack([P.pose_from_wire(p) for p in poses]) if poses else np.zeros((0, 4, 4))
        return Trajectory(T, times.copy(), name=f"{name}_{suffix}", frame_ids=ids)

    stats = dict(msg.get("stats") or {})
    med, p95 = streamed.latency_ms()
    stats.update(
        {
            "server": url,
            "session": streamed.session,
            "frames_sent": streamed.frames_sent,
            "frames_dropped": len(streamed.dropped),
            "frames_refused": len(streamed.refused),
            "stream_fps": streamed.fps,
            "latency_median_ms": med,
            "latency_p95_ms": p95,
            "stopped_by_server": streamed.shutdown,
        }
    )
    return RunResult(
        name,
        traj(msg.get("raw"), "raw"),
        traj(msg["optimized"], "optimized"),
        _ground_truth(source, frames, times, contiguous),
        stats,
    )
