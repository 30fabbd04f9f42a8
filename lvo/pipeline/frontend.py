"""The front end's stage: initialize (the paper's Algorithm 1) or track, one frame at a time.

Until a map exists, and after ``reinit_after_failures`` tracking failures in a row, frames go to
the initializer (depth-aided with the depth network in its domain, ORB-only otherwise); a new map
is anchored at the current estimate of its reference frame, and an ORB-only re-initialization
(unit baseline) is rescaled to the recent speed.  The frames before the first initialization are
kept (``tracking.recover_frames`` of them) and, once the first map exists, placed in it: those
before its reference tracked backwards, newest first, by a tracker that starts from the map and
adds landmarks of its own at its keyframes (:meth:`Tracker.backwards`; the two views of a first
map share little with frames a few metres back; a frame it loses is localized against the map
itself, around the nearest later pose, and it goes on from there), those between the reference
and the current frame localized by PnP around the interpolated pose (:meth:`Tracking._recover`).  Otherwise the
tracker localizes the frame by PnP against the map, guided by the pose network's motion when the
networks are in their domain.  The frames lost on the way are kept too and placed the same way
once a frame is placed again: in the new map after a re-initialization, or against the map
around the interpolated pose when tracking resumes (:attr:`Tracking.recoveries`, which the
pipeline takes into the graph).
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
from collections.abc import Callable

import numpy as np

from ..frontend.depth import DepthFn
from ..frontend.features import FrameFeatures, FrontendConfig
from ..frontend.initializer import InitConfig, Initializer, InitResult
from ..frontend.tracker import Tracker, TrackerConfig
from ..geometry import se3
from .config import TrackingConfig
from .types import FrameKind, FrontendResult

logger = logging.getLogger(__name__)

__all__ = ["Tracking"]


#: stand-ins for the images of frames kept only for their features or index
NO_GRAY = np.zeros((0, 0), np.uint8)
NO_IMAGE = np.zeros((0, 0, 3), np.float32)


def _rescale_init(init: InitResult, length: float) -> InitResult:
    """An ORB-only (unit-baseline) initialization rescaled so its baseline is ``length``."""
    T = init.T_ref_cur.copy()
    n = np.linalg.norm(T[:3, 3])
    s = float(length) / n if n > 1e-12 and np.isfinite(length) and length > 0 else 1.0
    T[:3, 3] *= s
    return dataclasses.replace(init, T_ref_cur=T, points=init.points * s)


class Tracking:
    """Initializer and tracker; remembers the front end's pose of every tracked frame.

    ``features``: the frames' ORB features, shared with the start-up check (each frame detected once)."""

    def __init__(
        self,
        cfg: TrackingConfig,
        frontend: FrontendConfig,
        init: InitConfig,
        tracker: TrackerConfig,
        depth_fn: DepthFn | None,
        depth_aided: bool,
        guided: bool,
        features: FrameFeatures | None = None,
    ):
        self.cfg, self.guided = cfg, guided
        mode = "depth_aided" if depth_aided else "orb_only"
        self.initializer = Initializer(mode, depth_fn, init, frontend, features=features)
        self.tracker = Tracker(depth_fn, tracker, frontend, self.initializer.detector, features=features)
        self.initialized = False
        self.tracked: dict[int, np.ndarray] = {}  # frame -> front-end (PnP) pose, map frame
        self.init_frames: list[int] = []  # frames each initialization consumed
        self.init_indices: list[int] = []  # the reference and current frame of each initialization
        self.lost: list[int] = []  # frames lost after the first initialization
        self.min_flow_px = init.min_flow_px  # "no motion": the initializer's own criterion
        self.static_frames: list[int] = []  # tracked frames whose features did not move
        self.init_attempts = 0
        self.observations = 0  # landmark observations of the tracked frames
        self.followed = 0  # of them followed by optical flow (tracker.flow)
        self.init_no_motion = 0  # initialization attempts that found no motion
        self._last_uv: dict[int, np.ndarray] = {}  # landmark -> pixel in the previous tracked frame
        self._before: deque = deque(maxlen=cfg.recover_frames or None)  # frames before the first map
        self.recovered: list[int] = []  # frames localized against a map after it was built
        self.unrecovered: list[int] = []  # frames kept for a new map that could not be localized against it
        # the frames lost since the last tracked one (features only), localized against the next map
        self._since_lost: deque = deque(maxlen=cfg.recover_frames or None)
        # lost frames localized after the fact, per event: (the frame before them, the frame that
        # localized them, the frames); the pipeline takes them into the graph
        self.recoveries: list[tuple[int, int, list[int]]] = []

    def step(
        self, t: int, frame, motion: np.ndarray | None, pose_of: Callable[[int], np.ndarray]
    ) -> FrontendResult | None:
        """Frame ``t`` through the front end: a :class:`FrontendResult`, or None when it gave no pose.

        ``motion``: the network's ``T_t-1->t`` in map units (a tracking guess where ``guided``), or None.
        ``pose_of``: the current estimate of an earlier frame (anchors a new map at its reference)."""
        tr = self.tracker
        if not self.initialized or tr.consecutive_failures >= self.cfg.reinit_after_failures:
            return self._initialize(t, frame, pose_of)
        guess = None
        if motion is not None and tr.pose is not None and self.guided:
            guess = tr.pose @ motion
        res = tr.track(frame, guess)
        if not res.ok:
            self.lost.append(t)
            self._keep_lost(tr.last_frame)
            logger.debug("frame %d: tracking lost (%s)", t, res.reason)
            return None
        self.tracked[t] = res.T_w_c
        self.observations += len(res.landmark_ids)
        self.followed += res.n_followed
        if self._since_lost:
            # tracking resumed on the same map: the frames lost in between, around the poses interpolated
            # between the last tracked frame before them and this one (a better guess than the motion
            # model had)
            first = min(f.index for f in self._since_lost)
            before = max((i for i in self.tracked if i < first), default=None)
            if before is not None:
                done = self._recover(self._since_lost, before, t)
                if done:
                    self.recoveries.append((before, t, done))
                    logger.debug("frame %d: %d of the lost frames since %d localized", t, len(done), before)
            self._since_lost.clear()
        out = FrontendResult.from_track(res)
        out.static = self._no_motion(out)
        if out.static:
            self.static_frames.append(t)
        return out

    def _no_motion(self, res: FrontendResult) -> bool:
        """Whether the tracked features stayed put since the previous tracked frame: the median
        displacement of at least 20 of them below the initializer's ``min_flow_px``."""
        prev, self._last_uv = self._last_uv, {int(i): uv for i, uv in zip(res.landmark_ids, res.uv)}
        d = [np.linalg.norm(uv - prev[int(i)]) for i, uv in zip(res.landmark_ids, res.uv) if int(i) in prev]
        return len(d) >= 20 and float(np.median(d)) < self.min_flow_px

    def _initialize(self, t: int, frame, pose_of: Callable[[int], np.ndarray]) -> FrontendResult | None:
        init = self.initializer.push(frame)
        ff = self.initializer.last_frame
        if not self.initialized and self.cfg.recover_frames > 0 and ff is not None:
            # its features only: the images of a long start would fill the memory
            self._before.append(dataclasses.replace(ff, gray=NO_GRAY, image=NO_IMAGE))
        att = self.initializer.last_attempt
        if att is not None and att.stage == "attempt":
            self.init_attempts += 1
            self.init_no_motion += att.reason.startswith("no motion")
        if init is None:
            if self.initialized:
                self.lost.append(t)
                self._keep_lost(ff)
            return None
        T_w_ref = pose_of(init.ref_index)
        if init.scale == "unit_baseline" and self.initialized:
            init = _rescale_init(init, self._recent_speed() * max(1, init.cur_index - init.ref_index))
        first = not self.initialized
        created = self.tracker.reinitialize(init, T_w_ref)
        self.initialized = True
        self.init_frames.append(int(init.frames_used))
        self.init_indices += [int(init.ref_index), int(t)]
        self.tracked[init.ref_index] = T_w_ref
        self.tracked[t] = T_w_ref @ init.T_ref_cur
        self._last_uv = {int(i): uv for i, uv in zip(created.ids, created.uv)}
        if first:
            self._recover(self._before, init.ref_index, t, init)
            self._before.clear()
            logger.info(
                "frames before the first map: %d localized against it, %d not",
                len(self.recovered),
                len(self.unrecovered),
            )
        elif self._since_lost:
            # the frames lost since the last tracked one: the new map is anchored at the reference's
            # estimate, so their poses against it join the graph's frame there
            n = len(self._since_lost)
            done = self._recover(self._since_lost, init.ref_index, t, init)
            self._since_lost.clear()
            if done:
                self.recoveries.append((init.ref_index, t, done))
            logger.info("frame %d: %d of the %d frames lost before the new map localized against it", t, len(done), n)
        logger.info(
            "frame %d: map initialized from frames %d-%d (%d landmarks, %s)",
            t,
            init.ref_index,
            init.cur_index,
            len(created),
            init.scale,
        )
        return FrontendResult(
            FrameKind.INIT,
            self.tracked[t],
            init.intrinsics,
            created,
            created.ids,
            created.uv,
            created.points_w,
            ref_index=init.ref_index,
            T_ref_cur=init.T_ref_cur,
            n_two_view=len(init),
            init_depths=init.points[:, 2] if first else None,
        )

    def _recover(self, kept, ref: int, cur: int, init: InitResult | None = None) -> list[int]:
        """Localize ``kept`` frames (features only) against the map just built from ``ref`` and ``cur``:
        between them around the pose interpolated between theirs; before ``ref`` tracked backwards,
        newest first, by a tracker of their own that starts from ``init``'s map and adds landmarks at
        its keyframes, and where it loses one (or without ``init``) localized against the map around
        the nearest later pose.  The frames localized, in that order."""
        frames = {f.index: f for f in kept if f.index not in (ref, cur)}
        T_ref, T_cur = self.tracked[ref], self.tracked[cur]
        done = []
        between = [i for i in sorted(frames) if ref < i < cur]
        if between:
            guesses = se3.interpolate(np.array([ref, cur], float), np.array([T_ref, T_cur]), np.array(between, float))
            for i, guess in zip(between, guesses):
                found = self.tracker.localize(frames[i], guess)
                if self._recover_one(frames[i], None if found is None else found[0]):
                    done.append(i)
        earlier = sorted((i for i in frames if i < ref), reverse=True)
        back = self.tracker.backwards(init) if earlier and init is not None else None
        guess = T_ref
        for i in earlier:
            T = None
            if back is not None:
                res = back.track(frames[i])
                T = res.T_w_c if res.ok else None
            if T is None:
                # the backward tracker lost it (or there is none): the map itself, around the nearest
                # later pose, where the backward map has culled what the camera turns back to; the
                # backward tracker goes on from there
                found = self.tracker.localize(frames[i], guess)
                if found is not None:
                    T = found[0]
                    if back is not None:
                        back.set_pose(T)
            if self._recover_one(frames[i], T):
                guess = T
                done.append(i)
        return done

    def _keep_lost(self, ff) -> None:
        if ff is not None and self.cfg.recover_frames > 0:
            self._since_lost.append(dataclasses.replace(ff, gray=NO_GRAY, image=NO_IMAGE))

    def _recover_one(self, frame, T: np.ndarray | None) -> bool:
        """Book ``frame`` as recovered at pose ``T`` or, with None, as not recovered."""
        if T is None:
            self.unrecovered.append(frame.index)
            return False
        self.tracked[frame.index] = T
        self.recovered.append(frame.index)
        return True

    def _recent_speed(self) -> float:
        ks = sorted(self.tracked)[-6:]
        d = [np.linalg.norm(self.tracked[b][:3, 3] - self.tracked[a][:3, 3]) / (b - a) for a, b in zip(ks, ks[1:])]
        return float(np.median(d)) if d else 1.0
