"""One client's stream on the server: its pipeline, its frame queue, its state for the live view.

A :class:`Session` owns a :class:`~lvo.pipeline.Pipeline` (``report_updates=True``) and a
one-thread executor that runs it, so the session's frames are decoded and pushed in order on one
thread while the event loop goes on reading and answering.  Frames wait in a :class:`FrameQueue`
of bounded length; when it is full the backpressure policy decides: ``block`` stops reading the
socket until a frame is done (the client's sends then wait), ``drop-oldest`` drops the oldest
waiting frame and tells the client (``dropped``).

The pipeline numbers frames by their position in its stream; the client's own frame numbers are
kept beside it (:attr:`Session.indices`), and every message speaks the client's.

The frame waiting at the head of the queue (while the pipeline runs the one before it, or as soon
as it arrives) is decoded, its ORB features detected and its network input built on a second thread
(the run config's ``prefetch``, as :mod:`lvo.pipeline.prefetch` does for ``lvo-run``); the results
enter the pipeline's caches when that frame is pushed, so the poses are the same as without it.  A
frame dropped meanwhile (``drop-oldest``) takes its prepared results with it, and the new head is
prepared instead.  The pose network's window is not predicted ahead here: which frames precede a
queued one is known only once the drops are settled.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import statistics
import time
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import protocol as P

if TYPE_CHECKING:
    from ..frontend.features import OrbDetector

logger = logging.getLogger(__name__)

__all__ = ["Backpressure", "Limits", "FrameQueue", "Session"]

BACKPRESSURE = ("block", "drop-oldest")
Backpressure = str


@dataclass(frozen=True)
class Limits:
    """What the server accepts (``lvo-serve --help`` describes each)."""

    max_sessions: int = 4
    queue: int = 8
    max_frame_bytes: int = 8 << 20
    max_message_bytes: int = 16 << 20
    max_control_bytes: int = 64 << 10
    max_side: int = 8192
    max_frames: int = 200_000
    idle_timeout_s: float = 120.0

    def to_wire(self) -> dict:
        return {
            "max_sessions": self.max_sessions,
            "queue": self.queue,
            "max_frame_bytes": self.max_frame_bytes,
            "max_message_bytes": self.max_message_bytes,
            "max_control_bytes": self.max_control_bytes,
            "max_side": self.max_side,
            "max_frames": self.max_frames,
            "idle_timeout_s": self.idle_timeout_s,
        }


_FINISH = object()


class FrameQueue:
    """Frames waiting for the session's pipeline, at most ``limit`` of them, and control markers
    (which never wait and are never dropped)."""

    def __init__(self, limit: int):
        self.limit = max(1, int(limit))
        self.items: deque = deque()
        self.cond = asyncio.Condition()
        self.accepting = True
        self.max_seen = 0

    def frames_waiting(self) -> int:
        return sum(1 for it in self.items if it is not _FINISH)

    async def put_frame(self, item: Any, policy: str) -> tuple[bool, list]:
        """Queue a frame: (queued?, frames dropped to make room).  ``block`` waits for room;
        a frame offered after :meth:`stop_frames` is not queued."""
        dropped: list = []
        async with self.cond:
            if policy == "block":
                await self.cond.wait_for(lambda: not self.accepting or self.frames_waiting() < self.limit)
            else:
                while self.accepting and self.frames_waiting() >= self.limit:
                    k = next(i for i, it in enumerate(self.items) if it is not _FINISH)
                    dropped.append(self.items[k])
                    del self.items[k]
            if not self.accepting:
                return False, dropped
            self.items.append(item)
            self.max_seen = max(self.max_seen, self.frames_waiting())
            self.cond.notify_all()
            return True, dropped

    async def put_finish(self) -> None:
        async with self.cond:
            self.accepting = False
            self.items.append(_FINISH)
            self.cond.notify_all()

    async def stop_frames(self) -> None:
        """Queue no more frames (a waiting ``put_frame`` returns without queueing)."""
        async with self.cond:
            self.accepting = False
            self.cond.notify_all()

    async def get(self) -> Any:
        async with self.cond:
            await self.cond.wait_for(lambda: bool(self.items))
            item = self.items.popleft()
            self.cond.notify_all()
            return item

    def clear(self) -> int:
        n = self.frames_waiting()
        self.items.clear()
        return n


def _percentile(values, q: float) -> float | None:
    if not values:
        return None
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


class Session:
    """One session (see the module docstring).  ``send``: an async callable that sends one
    message (a dict, or its JSON text) to the client, and does nothing once the connection is gone."""

    def __init__(
        self,
        sid: str,
        name: str,
        intrinsics,
        predictor,
        config,
        limits: Limits,
        backpressure: str,
        send,
        remote: str = "",
        close=None,
    ):
        from ..pipeline import Pipeline

        if backpressure not in BACKPRESSURE:
            raise ValueError(f"backpressure must be one of {BACKPRESSURE}, got {backpressure!r}")
        self.id, self.name, self.intrinsics = sid, name, intrinsics
        self.limits, self.backpressure, self.remote = limits, backpressure, remote
        self._send = send
        self._close = close  # async callable: end the connection (after a fatal error)
        self.pipe = Pipeline(predictor, config, name=name, report_updates=True)
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"lvo-session-{sid}")
        # the next waiting frame, decoded and detected on a thread of its own (see the module docstring)
        self._prep = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"lvo-session-{sid}-ahead")
            if self.pipe.config.prefetch
            else None
        )
        self._detector: OrbDetector | None = None  # the prepare thread's own (OpenCV objects are not shared)
        self._ahead: tuple[Any, Future] | None = None  # (message, its preparation)
        self.queue = FrameQueue(limits.queue)
        self.indices: list[int] = []  # pipeline index -> client index
        self.last_index = -1  # of the last frame accepted
        self.last_timestamp = -np.inf
        self.state = "open"  # open, finishing, finished, disconnected, failed, closed
        self.frames_received = 0
        self.dropped = 0
        self.refused = 0
        self.kinds: Counter = Counter()
        self.positions: dict[int, np.ndarray] = {}  # client index -> camera position (world)
        self.latencies_ms: deque = deque(maxlen=200)
        self.decode_s = 0.0  # seconds spent decoding frames, and in the pipeline
        self.push_s = 0.0
        self.waited_for_frames = 0  # times the pipeline found no frame waiting
        self.started = time.time()
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.latest_gray: np.ndarray | None = None
        self.latest_index: int | None = None
        self._frame_jpeg: tuple[int, bytes] | None = None
        self.final_stats: dict | None = None
        self.client_figures: dict | None = None
        self.result_sent = asyncio.Event()
        self.worker: asyncio.Task | None = None

    # ------------------------------------------------------------------ receiving
    def start(self) -> None:
        self.worker = asyncio.get_running_loop().create_task(self._work(), name=f"lvo-session-{self.id}")

    async def send(self, msg: dict | str) -> None:
        await self._send(msg)

    async def _fail(self, message: str) -> None:
        self.state = "failed"
        await self.queue.stop_frames()  # a receive loop waiting for room goes on (and sees the close)
        await self.send(P.ProtocolError(P.E_RUN_FAILED, message, fatal=True).to_message())
        if self._close is not None:
            await self._close()

    async def offer_frame(self, msg: P.FrameMessage) -> None:
        """A frame from the client: checked, then queued under the backpressure policy."""
        self.frames_received += 1
        if self.state != "open" or not self.queue.accepting:
            code = P.E_SHUTDOWN if self.state == "finishing" and not self.result_sent.is_set() else P.E_FINISHED
            raise P.ProtocolError(code, "the session takes no more frames", index=msg.index)
        if len(msg.data) > self.limits.max_frame_bytes:
            raise P.ProtocolError(
                P.E_FRAME_TOO_LARGE,
                f"frame of {len(msg.data)} bytes; at most {self.limits.max_frame_bytes} are accepted",
                index=msg.index,
            )
        if len(self.indices) + self.queue.frames_waiting() >= self.limits.max_frames:
            raise P.ProtocolError(
                P.E_TOO_MANY_FRAMES, f"a session takes at most {self.limits.max_frames} frames", index=msg.index
            )
        if msg.index <= self.last_index:
            raise P.ProtocolError(
                P.E_BAD_FRAME, f"frame index {msg.index} does not follow {self.last_index}", index=msg.index
            )
        if not msg.timestamp > self.last_timestamp:
            raise P.ProtocolError(
                P.E_BAD_FRAME, f"timestamp {msg.timestamp!r} does not follow {self.last_timestamp!r}", index=msg.index
            )
        msg_t = (msg, time.perf_counter())
        queued, dropped = await self.queue.put_frame(msg_t, self.backpressure)
        for old, _ in dropped:
            self.dropped += 1
            await self.send({"type": "dropped", "index": old.index, "dropped": self.dropped})
        if not queued:
            raise P.ProtocolError(P.E_SHUTDOWN, "the session takes no more frames", index=msg.index)
        self.last_index, self.last_timestamp = msg.index, msg.timestamp
        self._prepare_next()  # the new head, after a drop or into an empty queue

    async def finish(self) -> None:
        """The client has no more frames: the result follows once the queue is done."""
        if self.state != "open":
            raise P.ProtocolError(P.E_FINISHED, "the session is already finishing")
        self.state = "finishing"
        await self.queue.put_finish()

    async def shutdown(self) -> None:
        """The server is stopping: take no more frames, finish with those received."""
        if self.state == "open":
            await self.send(
                P.ProtocolError(
                    P.E_SHUTDOWN, "the server is stopping: the session is finished with the frames received so far"
                ).to_message()
            )
            await self.finish()

    # ------------------------------------------------------------------ the worker
    def _decode(self, msg: P.FrameMessage, index: int):
        """Check and decode one frame message into a pipeline frame at stream position ``index``."""
        import cv2

        from ..data.frames import decoded_to_rgb, make_frame

        w, h = self.intrinsics.width, self.intrinsics.height
        size = P.image_header_size(msg.data)
        if size is None:
            raise P.ProtocolError(P.E_BAD_FRAME, "not a PNG or JPEG image", index=msg.index)
        if size != (w, h):
            raise P.ProtocolError(
                P.E_BAD_FRAME, f"frame is {size[0]}x{size[1]} but the session's camera is {w}x{h}", index=msg.index
            )
        img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.shape[:2] != (h, w):
            raise P.ProtocolError(P.E_BAD_FRAME, "the image could not be decoded", index=msg.index)
        return make_frame(index, msg.timestamp, decoded_to_rgb(img), self.intrinsics, None, f"{self.name}#{msg.index}")

    def _prepare(self, msg: P.FrameMessage):
        """On the prepare thread: the frame decoded (or the refusal it meets), its features and its
        network input, as the pipeline's stages would compute them (its index is set when pushed)."""
        from ..frontend.features import OrbDetector
        from ..pipeline.prefetch import prepare

        t0 = time.perf_counter()
        try:
            frame = self._decode(msg, -1)
        except P.ProtocolError as exc:
            return exc, time.perf_counter() - t0
        decode_s = time.perf_counter() - t0  # the session's decode time (the rest is the pipeline's work)
        pipe = self.pipe
        if pipe is None:
            return None, 0.0
        self._detector = self._detector or OrbDetector(pipe.config.frontend)
        return prepare(frame, pipe, self._detector), decode_s

    def _prepare_next(self) -> None:
        """Start preparing the frame at the head of the queue, unless it already is (called when a
        frame is taken, and when one arrives or the oldest was dropped to make room for it)."""
        head = next((it for it in self.queue.items if it is not _FINISH), None)
        if self._prep is None or head is None or self.pipe is None:
            return
        msg = head[0]
        if self._ahead is None or self._ahead[0] is not msg:
            if self._ahead is not None:
                self._ahead[1].cancel()  # its frame was dropped (a no-op if it is being prepared)
            self._ahead = (msg, self._prep.submit(self._prepare, msg))

    def _decode_and_push(self, msg: P.FrameMessage, ahead: Future | None = None):
        """On the session's thread: decode, check and push one frame (its decoding, features and
        network input taken from ``ahead`` where they were prepared on the other thread)."""
        pipe = self.pipe
        if pipe is None:
            raise P.ProtocolError(P.E_FINISHED, "the session is closed", index=msg.index)
        t = len(self.indices)
        prepared, decoded_s = ahead.result() if ahead is not None else (None, 0.0)
        t0 = time.perf_counter()  # a wait for the prepared frame is neither decoding nor the pipeline's
        if isinstance(prepared, P.ProtocolError):
            raise prepared
        if prepared is not None:
            # the stream position is known now: the frame keeps its image object (the caches' key)
            prepared.frame = dataclasses.replace(prepared.frame, index=t)
            prepared.features.index = t
            frame = prepared.frame
            pipe.accept(prepared)
        else:
            frame = self._decode(msg, t)
        self.indices.append(msg.index)
        t1 = time.perf_counter()
        est = pipe.push(frame)
        t2 = time.perf_counter()
        self.decode_s += t1 - t0 + decoded_s
        self.push_s += t2 - t1
        return est, frame.gray

    def _finish_run(self):
        pipe = self.pipe
        if pipe is None:
            raise RuntimeError("the session is closed")
        return pipe.finish(None)

    async def _work(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if not self.queue.items:
                self.waited_for_frames += 1
            item = await self.queue.get()
            if item is _FINISH:
                await self._send_result(loop)
                return
            msg, t_in = item
            ahead = self._ahead[1] if self._ahead is not None and self._ahead[0] is msg else None
            if self._ahead is not None and ahead is None:
                self._ahead[1].cancel()  # a frame dropped since (a no-op if it is being prepared)
            self._ahead = None
            self._prepare_next()
            try:
                est, gray = await loop.run_in_executor(self.executor, self._decode_and_push, msg, ahead)
            except P.ProtocolError as exc:
                self.refused += 1
                await self.send(exc.to_message())
                continue
            except Exception as exc:  # a failure inside the pipeline ends this session only
                logger.exception("session %s: frame %d failed", self.id, msg.index)
                await self._fail(f"the run failed on frame {msg.index}: {type(exc).__name__}: {exc}")
                return
            self._record(est, gray, msg.index)
            ms = (time.perf_counter() - t_in) * 1000.0
            self.latencies_ms.append(ms)
            await self.send(
                {
                    "type": "pose",
                    "index": msg.index,
                    "timestamp": est.timestamp,
                    "T_w": P.pose_to_wire(est.T_w),
                    "estimated": bool(est.estimated),
                    "kind": est.kind,
                    "updated": {str(self.indices[i]): P.pose_to_wire(T) for i, T in est.updated.items()},
                    "server_ms": ms,
                }
            )

    def _record(self, est, gray: np.ndarray, index: int) -> None:
        now = time.perf_counter()
        self.t_first = now if self.t_first is None else self.t_first
        self.t_last = now
        self.kinds[est.kind] += 1
        if est.kind not in ("held", "pending"):
            self.positions[index] = np.asarray(est.T_w)[:3, 3].copy()
        for i, T in est.updated.items():
            self.positions[self.indices[i]] = np.asarray(T)[:3, 3].copy()
        self.latest_gray, self.latest_index = gray, index

    async def _send_result(self, loop) -> None:
        try:
            await self._result(loop)
        finally:
            self.result_sent.set()  # also when it failed: nothing more will come

    async def _result(self, loop) -> None:
        from ..errors import InputError

        try:
            res = await loop.run_in_executor(self.executor, self._finish_run)
        except InputError as exc:
            await self._fail(exc.message)
            return
        except Exception as exc:
            logger.exception("session %s: finish failed", self.id)
            await self._fail(f"{type(exc).__name__}: {exc}")
            return
        self.final_stats = dict(res.stats)
        self.positions = {self.indices[k]: T[:3, 3].copy() for k, T in enumerate(res.optimized.poses)}
        msg = {
            "type": "result",
            "session": self.id,
            "name": self.name,
            "frames": list(self.indices),
            "timestamps": [float(t) for t in res.optimized.timestamps],
            "optimized": [P.pose_to_wire(T) for T in res.optimized.poses],
            "raw": None if res.raw is None else [P.pose_to_wire(T) for T in res.raw.poses],
            "stats": res.stats,
            "dropped": self.dropped,
            "refused": self.refused,
        }
        await self._send(await loop.run_in_executor(None, P.dumps, msg))  # a long text: encoded off the loop
        self.state = "finished"
        logger.info(
            "session %s (%s): finished, %d frames, %d dropped", self.id, self.name, len(self.indices), self.dropped
        )

    # ------------------------------------------------------------------ closing
    def close(self, state: str | None = None) -> None:
        """Free the session: stop the worker, forget waiting frames, release the thread and pipeline."""
        if state is not None and self.state not in ("finished", "failed"):
            self.state = state
        if self.worker is not None and not self.worker.done():
            self.worker.cancel()
        self.queue.clear()
        self.executor.shutdown(wait=False, cancel_futures=True)
        if self._prep is not None:
            self._prep.shutdown(wait=False, cancel_futures=True)
        self._ahead = None
        self.pipe = None  # type: ignore[assignment]   # the graph and map go with it

    # ------------------------------------------------------------------ the live view
    def view(self, max_points: int = 2000) -> dict:
        idx = sorted(self.positions)
        if len(idx) > max_points:
            keep = np.unique(np.linspace(0, len(idx) - 1, max_points).round().astype(int))
            idx = [idx[k] for k in keep]
        track = [[round(float(self.positions[i][0]), 4), round(float(self.positions[i][2]), 4)] for i in idx]
        lat = list(self.latencies_ms)
        n = len(self.indices)
        fps = None
        if self.t_first is not None and self.t_last is not None and n > 1 and self.t_last > self.t_first:
            fps = (n - 1) / (self.t_last - self.t_first)
        mode = None
        if self.final_stats is not None:
            mode = self.final_stats.get("mode")
        elif self.pipe is not None and self.pipe.mode is not None:
            mode = str(self.pipe.mode.value)
        stats = None
        if self.final_stats is not None:
            stats = {
                k: self.final_stats.get(k)
                for k in (
                    "frames",
                    "fps",
                    "keyframes",
                    "frames_lost",
                    "initializations",
                    "frames_interpolated",
                    "frames_unestimated",
                    "mode",
                )
            }
        return {
            "id": self.id,
            "name": self.name,
            "state": self.state,
            "remote": self.remote,
            "camera": {"width": self.intrinsics.width, "height": self.intrinsics.height},
            "frames_received": self.frames_received,
            "frames_processed": n,
            "dropped": self.dropped,
            "refused": self.refused,
            "mode": mode,
            "kinds": {k: int(self.kinds.get(k, 0)) for k in ("held", "pending", "init", "keyframe", "frame", "lost")},
            "fps": fps,
            "latency_ms": {"median": statistics.median(lat) if lat else None, "p95": _percentile(lat, 95)},
            "decode_s": self.decode_s,
            "pipeline_s": self.push_s,
            "waited_for_frames": self.waited_for_frames,
            "queue_max": self.queue.max_seen,
            "frame_index": self.latest_index,
            "track": track,
            "stats": stats,
            "figures": self.client_figures,
            "started": self.started,
        }

    def frame_jpeg(self) -> bytes | None:
        """The latest frame with its keypoints (rendered once per frame, on demand)."""
        from .view import render_frame

        gray, index = self.latest_gray, self.latest_index
        if gray is None or index is None:
            return None
        cached = self._frame_jpeg
        if cached is not None and cached[0] == index:
            return cached[1]
        data = render_frame(gray)
        self._frame_jpeg = (index, data)
        return data
