"""Tracking against a local map of landmarks after initialization.

Each frame: ORB features, projection-guided matching of the map's landmarks (pose guess: the
caller's ``T_w_guess``, else a constant-velocity prediction; when the caller's guess explains
too few matches the constant-velocity one is tried, then global descriptor matching), PnP
RANSAC (OpenCV returns camera_T_world; inverted here to T_w_c), a second guided search with the
PnP pose and a RANSAC-free refinement on its matches.  The inlier observations (landmark id,
pixel) are what the pipeline turns into reprojection factors.  A tracked landmark takes the
descriptor of its latest match (``refresh_descriptors``): driving towards a point changes its
scale in the image faster than keyframes are made at speed.

Optical flow (``flow``): the landmarks observed in the last frame that descriptor matching did not
find are followed by Lucas-Kanade flow, forward-backward checked, and kept where the pose refined on
both kinds explains them (``TrackResult.n_followed``; the pipeline turns it on in maps without depth,
``tracking.flow_without_depth``).

Keyframes: a frame becomes a keyframe when it tracks fewer than ``keyframe_min_tracked_ratio``
of the inliers of the last keyframe, fewer than ``keyframe_min_inliers`` inliers (the keypoint
matches; with ``keyframe_counts_followed`` the followed landmarks too), moved more than
``keyframe_baseline_ratio`` of the median landmark depth or turned more than
``keyframe_rotation_deg`` since the last keyframe, or is ``keyframe_max_interval`` frames after
it.  On a keyframe, unmatched features get new landmarks: triangulated against the previous
``triangulate_keyframes`` keyframes (newest first; an older one has the longer baseline, so the
features the previous keyframe saw too little parallax for, or did not see, can still get a
point, as ORB-SLAM's local mapping does) where the parallax allows, and seeded from
``depth_fn`` otherwise.

Scale: the map's unit is fixed at initialization (the depth function's unit for the depth-aided
initializer, the unit initial baseline for ORB-only).  Depth-seeded landmarks added later are
rescaled into the map's unit by the median ratio of tracked-landmark depth to predicted depth at
the same pixels (at least ``depth_scale_min_samples`` of them), so an up-to-scale depth network
whose scale wanders from frame to frame cannot change the map's scale; with ``metric_depth``
(sensor depth) the depth is the map's unit and is taken as it is.

Memory: landmarks not matched for ``cull_after_frames`` frames, or found in fewer than
``cull_min_found_ratio`` of the frames they were predicted visible in (after 5 such frames), are
dropped; the map never exceeds ``max_landmarks`` (least recently seen go first).

Faults (black / saturated frames, too few matches, NaN depth) give ``TrackResult(ok=False)``
with a reason, never an exception or a NaN; ``n_lost`` counts them, ``consecutive_failures``
says when the pipeline should re-initialize (through the same :class:`Initializer`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..config import Annotated, at_least, doc, fraction, positive
from ..geometry import se3
from ..geometry.camera import Intrinsics, backproject_points
from .depth import DepthFn, call_depth, sample_depth
from .features import (
    FrameFeatures,
    FrontendConfig,
    FrontFrame,
    OrbDetector,
    _unique_by_distance,
    guided_match,
    hamming,
    lexsort_int,
    match_descriptors,
    prepare_frame,
)
from .geometry import finite_pose, pnp_ransac, pnp_refine, project_world, triangulate
from .initializer import InitResult

logger = logging.getLogger(__name__)

_DEFAULT_FRONTEND = FrontendConfig()  # frozen: one shared default


@dataclass(frozen=True)
class TrackerConfig:
    """Tracking thresholds (pixels at the front-end resolution); see the module docstring."""

    min_inliers: Annotated[int, at_least(6, "PnP inliers of a tracked frame at least")] = 30
    pnp_threshold_px: Annotated[float, positive("PnP inlier threshold, px")] = 2.5
    pnp_iterations: Annotated[int, at_least(1, "PnP RANSAC iterations")] = 200
    keyframe_min_tracked_ratio: Annotated[
        float, fraction("keyframe when fewer of the last keyframe's landmarks are tracked")
    ] = 0.6
    keyframe_min_inliers: Annotated[int, at_least(0, "keyframe below this many tracked inliers")] = 80
    keyframe_baseline_ratio: Annotated[
        float, positive("keyframe when the baseline reaches this fraction of the median landmark depth")
    ] = 0.25
    keyframe_rotation_deg: Annotated[float, positive("keyframe after this much rotation, deg")] = 10.0
    keyframe_max_interval: Annotated[int, at_least(1, "frames between keyframes at most")] = 8
    new_landmarks: Annotated[
        Literal["auto", "depth", "triangulate", "both"],
        doc("new landmarks: auto (both with depth, else triangulate), depth, triangulate, both"),
    ] = "auto"
    triangulate_keyframes: Annotated[
        int, at_least(1, "earlier keyframes a new keyframe's unmatched features are triangulated against")
    ] = 1
    triangulate_min_parallax_deg: Annotated[
        float, at_least(0, "parallax a triangulated landmark needs, deg (beside depth)")
    ] = 1.0
    reproj_threshold_px: Annotated[float, positive("largest reprojection error of a new landmark, px")] = 2.0
    epipolar_threshold_px: Annotated[float, positive("epipolar gate of new-landmark matches, px")] = 2.0
    depth_scale_min_samples: Annotated[int, at_least(1, "samples before the map-to-depth scale is used")] = 10
    metric_depth: Annotated[
        bool, doc("the depth is the map's unit (sensor depth): depth-seeded landmarks are not rescaled")
    ] = False
    depth_edge_tolerance: Annotated[float | None, at_least(0, "depth sampling edge tolerance (null: off)")] = 0.1
    max_landmarks: Annotated[int, at_least(1, "landmarks kept in the tracker's map")] = 2000
    cull_after_frames: Annotated[int, at_least(1, "frames before an unproductive landmark is culled")] = 30
    cull_min_found_ratio: Annotated[float, fraction("found/visible ratio a landmark keeps at least")] = 0.25
    refresh_descriptors: Annotated[bool, doc("a tracked landmark takes the descriptor of its latest inlier match")] = (
        True
    )
    flow: Annotated[
        bool, doc("landmarks the descriptor matching missed followed from the previous frame by optical flow")
    ] = False
    flow_fb_px: Annotated[float, positive("forward-backward disagreement a followed landmark keeps under, px")] = 0.5
    keyframe_counts_followed: Annotated[
        bool,
        doc(
            "the keyframe policy counts the landmarks followed by flow as tracked (fewer keyframes: "
            "faster, rougher); false: only those matched to a keypoint"
        ),
    ] = False


@dataclass
class NewLandmarks:
    """Landmarks created on a keyframe.

    Attributes:
        ids: (K,) int64; points_w: (K, 3) world positions; uv: (K, 2) pixels in this keyframe;
        depth: (K,) z in this keyframe's camera (map units; for depth-seeded ones the rescaled
        predicted depth, usable as a depth prior); source: (K,) "depth" | "triangulated".
        prev_frame: (K,) int64 index of each landmark's other view (the earlier keyframe it was
        triangulated against, the initialization's reference frame) or -1 (depth-seeded);
        prev_uv: (K, 2) pixels there (a copy of ``uv`` where ``prev_frame`` is -1).
    """

    ids: np.ndarray
    points_w: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    source: np.ndarray
    prev_frame: np.ndarray | int = -1
    prev_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self):
        k = len(self.ids)
        self.prev_frame = np.broadcast_to(np.asarray(self.prev_frame, np.int64), (k,)).copy()
        self.prev_uv = np.asarray(self.prev_uv, np.float64).reshape(-1, 2)
        if len(self.prev_uv) != k:
            self.prev_uv = np.asarray(self.uv, np.float64).reshape(-1, 2).copy()

    @classmethod
    def empty(cls) -> NewLandmarks:
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, "<U12"))

    def __len__(self) -> int:
        return len(self.ids)

    def frames_before(self) -> np.ndarray:
        """``prev_frame`` as a (K,) array."""
        return np.asarray(self.prev_frame, np.int64)

    def other_views(self) -> list[int]:
        """The earlier frames these landmarks were triangulated against (sorted, without -1)."""
        return sorted({int(f) for f in self.frames_before() if f >= 0})


@dataclass
class TrackResult:
    """The outcome of :meth:`Tracker.track` for one frame.

    Attributes:
        frame_index: ``Frame.index``.
        ok: False when tracking failed (``reason`` says why; ``T_w_c`` is then the guess used,
            finite, but not a measurement).
        T_w_c: (4, 4) camera pose in the map's world frame.
        landmark_ids: (K,) int64 ids of the inlier landmarks; uv: (K, 2) their pixels
            (front-end resolution); points_w: (K, 3) their current world positions.
        n_matches: guided/global matches before PnP (where the pose came from the followed
            landmarks: the guided matches around it and the flow's RANSAC inliers); n_inliers: PnP
            inliers (= K).
        n_followed: how many of the K (the last ones) were followed by optical flow rather than
            matched to a keypoint (``TrackerConfig.flow``).
        is_keyframe / keyframe_reason: keyframe decision ("" if not a keyframe).
        new_landmarks: landmarks created on this keyframe.
        intrinsics: the front end's intrinsics (for the reprojection factors).
    """

    frame_index: int
    ok: bool
    T_w_c: np.ndarray
    landmark_ids: np.ndarray
    uv: np.ndarray
    points_w: np.ndarray
    n_matches: int
    n_inliers: int
    is_keyframe: bool
    keyframe_reason: str
    new_landmarks: NewLandmarks
    intrinsics: Intrinsics
    reason: str = ""
    n_followed: int = 0


class LocalMap:
    """Landmarks: world points (N, 3), descriptors (N, 32) uint8, ids (N,) and bookkeeping."""

    def __init__(self):
        self.points = np.zeros((0, 3))
        self.descriptors = np.zeros((0, 32), np.uint8)
        self.ids = np.zeros(0, np.int64)
        self.source = np.zeros(0, "<U12")
        self.last_seen = np.zeros(0, np.int64)
        self.n_found = np.zeros(0, np.int64)
        self.n_visible = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, ids, points, descriptors, source, frame_no: int) -> None:
        k = len(ids)
        self.points = np.concatenate([self.points, np.asarray(points, np.float64).reshape(-1, 3)])
        self.descriptors = np.concatenate([self.descriptors, np.asarray(descriptors, np.uint8).reshape(-1, 32)])
        self.ids = np.concatenate([self.ids, np.asarray(ids, np.int64)])
        self.source = np.concatenate([self.source, np.asarray(source, "<U12")])
        self.last_seen = np.concatenate([self.last_seen, np.full(k, frame_no, np.int64)])
        self.n_found = np.concatenate([self.n_found, np.ones(k, np.int64)])
        self.n_visible = np.concatenate([self.n_visible, np.ones(k, np.int64)])

    _FIELDS = ("points", "descriptors", "ids", "source", "last_seen", "n_found", "n_visible")

    def keep(self, mask: np.ndarray) -> None:
        for name in self._FIELDS:
            setattr(self, name, getattr(self, name)[mask])

    def copy(self) -> LocalMap:
        out = LocalMap()
        for name in self._FIELDS:
            setattr(out, name, getattr(self, name).copy())
        return out

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """Row of each id (-1 where the id is not in the map)."""
        ids = np.asarray(ids, np.int64)
        if len(self.ids) == 0:
            return np.full(len(ids), -1, np.int64)
        order = np.argsort(self.ids)
        pos = np.searchsorted(self.ids[order], ids)
        pos = np.clip(pos, 0, len(order) - 1)
        rows = order[pos]
        return np.where(self.ids[rows] == ids, rows, -1)


class Tracker:
    """PnP tracking against a local map, keyframes, new landmarks and culling.

    Args:
        depth_fn: RGB float32 (H, W, 3) in [0, 1] -> depth (up to scale), or None.
        config: :class:`TrackerConfig`; frontend: :class:`FrontendConfig` (use the
            initializer's, so features and intrinsics agree); features: a shared
            :class:`~lvo.frontend.features.FrameFeatures` of ``frontend`` (each frame detected once).

    Build one with :meth:`from_init`; after tracking is lost, re-initialize with the same
    :class:`Initializer` and call :meth:`reinitialize` (landmark ids keep growing, so they
    stay unique over the whole run).
    """

    def __init__(
        self,
        depth_fn: DepthFn | None = None,
        config: TrackerConfig = TrackerConfig(),
        frontend: FrontendConfig = _DEFAULT_FRONTEND,
        detector: OrbDetector | None = None,
        features: FrameFeatures | None = None,
    ):
        if config.new_landmarks not in ("auto", "depth", "triangulate", "both"):
            raise ValueError(f"new_landmarks must be auto, depth, triangulate or both, got {config.new_landmarks!r}")
        self.depth_fn = depth_fn
        self.config = config
        self.frontend = frontend
        self.rng = frontend.ransac_rng()
        self.detector = detector or (features.detector if features is not None else OrbDetector(frontend))
        if features is not None and features.config != frontend:
            raise ValueError("features must detect with the same FrontendConfig as frontend")
        self.features = features
        self.map = LocalMap()
        self.next_id = 0
        self.n_frames = 0
        self.n_lost = 0
        self.consecutive_failures = 0
        self.n_keyframes = 0
        self._kf: FrontFrame | None = None
        self._kf_assoc = np.zeros(0, np.int64)
        self._T_w_kf = np.eye(4)
        self._kf_inliers = 0
        self._kf_frame_no = 0
        self._older_kfs: list[_Keyframe] = []  # the keyframes before the last one, newest first
        self._T_prev: np.ndarray | None = None
        self._T_last: np.ndarray | None = None
        self.last_frame: FrontFrame | None = None  # the last frame track() prepared, tracked or not
        self._flow_from: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (gray, ids, pixels) last frame

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_init(
        cls,
        init: InitResult,
        depth_fn: DepthFn | None = None,
        config: TrackerConfig = TrackerConfig(),
        frontend: FrontendConfig = _DEFAULT_FRONTEND,
        T_w_ref: np.ndarray | None = None,
        detector: OrbDetector | None = None,
        features: FrameFeatures | None = None,
    ) -> Tracker:
        """A tracker whose map is ``init``'s landmarks (world = ``T_w_ref`` @ reference camera)."""
        tr = cls(depth_fn, config, frontend, detector, features)
        tr.reinitialize(init, T_w_ref)
        return tr

    def reinitialize(self, init: InitResult, T_w_ref: np.ndarray | None = None) -> NewLandmarks:
        """Replace the map by ``init``'s landmarks, the current frame of ``init`` being the first
        keyframe; returns the landmarks as created (ids, world points, pixels in the current
        frame, depth there).  ``T_w_ref`` (default identity) places the reference camera."""
        T_w_ref = np.eye(4) if T_w_ref is None or not finite_pose(T_w_ref) else np.asarray(T_w_ref, np.float64)
        T_w_cur = T_w_ref @ init.T_ref_cur
        self.map = LocalMap()
        n = len(init)
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        pts_w = init.points @ T_w_ref[:3, :3].T + T_w_ref[:3, 3]
        self.n_frames += 1
        self.map.add(ids, pts_w, init.descriptors, init.source, self.n_frames)
        cur = init.cur_frame
        self._older_kfs = []
        self._kf = cur
        self._kf_assoc = np.full(len(cur.features), -1, np.int64)
        self._kf_assoc[init.cur_feature_idx] = ids
        self._T_w_kf = T_w_cur
        self._kf_inliers = n
        self._kf_frame_no = self.n_frames
        self._T_prev, self._T_last = T_w_ref, T_w_cur
        self.consecutive_failures = 0
        self.n_keyframes += 1
        z_cur = (pts_w @ se3.invert(T_w_cur)[:3, :3].T + se3.invert(T_w_cur)[:3, 3])[:, 2]
        created = NewLandmarks(
            ids, pts_w, init.uv_cur.copy(), z_cur, init.source.copy(), init.ref_index, init.uv_ref.copy()
        )
        mode = self._landmark_mode()
        if mode in ("depth", "both"):  # seed the first keyframe's unmatched features from depth
            inl_rows = self.map.rows(ids)
            extra = self._seed_from_depth(cur, T_w_cur, init.cur_feature_idx, inl_rows, self._kf_assoc)
            if len(extra):
                created = _concat_new(created, extra)
        if self.config.flow:  # every landmark of the new map is followed from its current frame
            self._flow_from = (cur.gray, created.ids.copy(), np.asarray(created.uv, np.float32).reshape(-1, 2))
        return created

    def backwards(self, init: InitResult) -> Tracker:
        """A tracker for the frames before ``init``'s reference, fed newest first; call it right after
        :meth:`reinitialize` with ``init``.  It starts from a copy of this tracker's map (``init``'s
        landmarks and those seeded from depth beside them), the reference as its last keyframe (with
        ``triangulate_keyframes`` of 2 or more, the current frame as the one before it), its motion
        model one frame of the current-to-reference motion, so on backwards.  Its keyframes
        triangulate landmarks of their own, so the map reaches the frames the two views of ``init``
        barely share; their ids lie in a range of their own, 2**40 past this tracker's, so they never
        meet the ids this tracker hands out.  Same configuration, detector and feature cache as this
        one, no depth function (the frames it is fed may be features only); this tracker is left as
        it was."""
        if (
            self._kf is not init.cur_frame
            or self.n_frames != self._kf_frame_no  # a frame tracked since: poses and map moved on
            or self._T_prev is None
            or self._T_last is None
        ):
            raise ValueError("backwards() follows reinitialize() with the same initialization")
        T_ref, T_cur = self._T_prev, self._T_last
        back = Tracker(None, self.config, self.frontend, self.detector, self.features)
        back.map = self.map.copy()
        back.next_id, back.n_frames = self.next_id + (1 << 40), self.n_frames
        cur = _Keyframe(init.cur_frame, self._kf_assoc.copy(), self._T_w_kf.copy())
        ref_assoc = np.full(len(init.ref_frame.features), -1, np.int64)
        ref_assoc[init.ref_feature_idx] = self.map.ids[: len(init)]  # reinitialize adds them first
        back._kf, back._kf_assoc, back._T_w_kf = init.ref_frame, ref_assoc, T_ref.copy()
        back._kf_inliers, back._kf_frame_no = len(init), self.n_frames
        back._older_kfs = [cur][: max(0, self.config.triangulate_keyframes - 1)]
        # the motion model: the pose one frame after the reference on the way to the current frame
        gap = max(1, int(init.cur_index) - int(init.ref_index))
        ahead = T_cur.copy()
        if gap > 1:
            ahead = se3.interpolate(np.array([0.0, gap]), np.array([T_ref, T_cur]), np.ones(1))[0]
        back._T_prev, back._T_last = ahead, T_ref.copy()
        back._flow_from = None
        return back

    @property
    def pose(self) -> np.ndarray | None:
        """The last successfully tracked pose T_w_c."""
        return None if self._T_last is None else self._T_last.copy()

    def set_pose(self, T_w_c: np.ndarray) -> None:
        """Overwrite the last pose (after the back end optimized it)."""
        if finite_pose(T_w_c):
            self._T_last = np.asarray(T_w_c, np.float64).copy()

    def update_landmarks(self, ids: np.ndarray, points_w: np.ndarray) -> None:
        """Overwrite landmark positions (after optimization); unknown ids or non-finite rows are ignored."""
        rows = self.map.rows(ids)
        pts = np.asarray(points_w, np.float64).reshape(-1, 3)
        ok = (rows >= 0) & np.all(np.isfinite(pts), axis=1)
        self.map.points[rows[ok]] = pts[ok]

    def _landmark_mode(self) -> str:
        m = self.config.new_landmarks
        if m == "auto":
            return "both" if self.depth_fn is not None else "triangulate"
        if m in ("depth", "both") and self.depth_fn is None:
            return "triangulate"
        return m

    # ------------------------------------------------------------------ tracking
    def _guess(self, T_w_guess) -> np.ndarray:
        if T_w_guess is not None and finite_pose(T_w_guess):
            return np.asarray(T_w_guess, np.float64)
        if self._T_last is None:
            return np.eye(4)
        if self._T_prev is None:
            return self._T_last
        vel = se3.invert(self._T_prev) @ self._T_last
        return self._T_last @ vel

    def _fail(self, ff: FrontFrame, guess: np.ndarray, reason: str, n_matches: int = 0) -> TrackResult:
        self.n_lost += 1
        self._flow_from = None
        self.consecutive_failures += 1
        return TrackResult(
            ff.index,
            False,
            guess.copy(),
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
            np.zeros((0, 3)),
            n_matches,
            0,
            False,
            "",
            NewLandmarks.empty(),
            ff.intrinsics,
            reason,
        )

    def track(self, frame, T_w_guess: np.ndarray | None = None) -> TrackResult:
        """Track one :class:`lvo.data.frames.Frame` (or a prepared :class:`FrontFrame`) against the map.

        Args:
            T_w_guess: optional pose prior T_w_c (e.g. the last pose composed with the pose
                network's T_last->cur); default a constant-velocity prediction.
        """
        c = self.config
        fc = self.frontend
        self.n_frames += 1
        if isinstance(frame, FrontFrame):
            ff = frame
        else:
            ff = self.features(frame) if self.features is not None else prepare_frame(frame, fc, self.detector)
        self.last_frame = ff
        guess = self._guess(T_w_guess)
        if not finite_pose(guess):
            guess = np.eye(4) if self._T_last is None else self._T_last
        if len(self.map) == 0:
            return self._fail(ff, guess, "empty map")
        if len(ff.features) < c.min_inliers:
            return self._fail(ff, guess, f"too few features ({len(ff.features)})")
        found = self._solve(ff, guess, T_w_guess)
        if not isinstance(found, str) and len(found[1]) >= c.min_inliers:
            # the landmarks descriptor matching missed, followed from the last frame around the pose found
            found = self._combine(ff, found, np.zeros((0, 2), np.int64), *self._follow(ff, found[0], found[1][:, 0]))
        elif c.flow:  # descriptor matching found too little: the pose from the followed landmarks
            found = self._pose_from_flow(ff, guess) or found
        if isinstance(found, str):
            return self._fail(ff, guess, found)
        best_T, best, visible, n_matches, *followed = found
        flow_rows, flow_uv = followed or (np.zeros(0, np.int64), np.zeros((0, 2), np.float32))
        if len(best) + len(flow_rows) < c.min_inliers or not finite_pose(best_T):
            return self._fail(ff, guess, f"too few inliers ({len(best) + len(flow_rows)})", n_matches)
        # map bookkeeping
        rows_all = np.concatenate([best[:, 0], flow_rows])
        self.map.n_visible[visible] += 1
        self.map.n_found[rows_all] += 1
        self.map.last_seen[rows_all] = self.n_frames
        if c.refresh_descriptors:  # the latest appearance: a landmark seen ever closer changes scale
            self.map.descriptors[best[:, 0]] = ff.features.descriptors[best[:, 1]]
        self._T_prev, self._T_last = self._T_last, best_T
        self.consecutive_failures = 0
        ids = self.map.ids[rows_all].copy()
        uv_obs = np.concatenate([ff.features.uv[best[:, 1]], flow_uv.astype(np.float64)])
        res = TrackResult(
            ff.index,
            True,
            best_T.copy(),
            ids,
            uv_obs,
            self.map.points[rows_all].copy(),
            n_matches,
            len(rows_all),
            False,
            "",
            NewLandmarks.empty(),
            ff.intrinsics,
            n_followed=len(flow_rows),
        )
        if c.flow:
            self._flow_from = (ff.gray, ids.copy(), uv_obs.astype(np.float32))
        kf_rows = rows_all if c.keyframe_counts_followed else best[:, 0]
        reason = self._keyframe_reason(best_T, len(kf_rows), kf_rows)
        if reason:
            res.is_keyframe = True
            res.keyframe_reason = reason
            near = self._near(ff, flow_rows, flow_uv, taken=best[:, 1])
            res.new_landmarks = self._make_keyframe(ff, best_T, np.concatenate([best, near]))
            self._kf_inliers = len(kf_rows)  # what the keyframe policy counts
            if c.flow and self._flow_from is not None:  # the keyframe's new landmarks are followed from here too
                nl = res.new_landmarks
                g, i0, u0 = self._flow_from
                self._flow_from = (g, np.concatenate([i0, nl.ids]), np.concatenate([u0, np.asarray(nl.uv, np.float32)]))
        self._cull()
        return res

    def _pose_from_flow(self, ff: FrontFrame, guess: np.ndarray) -> tuple | None:
        """The pose from the landmarks followed from the last frame (PnP RANSAC around ``guess``), the
        guided matches around it and both combined (as :meth:`_combine` gives them), or None."""
        c = self.config
        flow_rows, flow_uv = self._follow(ff, guess, np.zeros(0, np.int64))
        if len(flow_rows) < c.min_inliers:
            return None
        K = ff.intrinsics.K
        T, inl = pnp_ransac(
            self.map.points[flow_rows],
            flow_uv.astype(np.float64),
            K,
            c.pnp_threshold_px,
            c.pnp_iterations,
            T_w_guess=guess,
            rng=self.rng,
        )
        if T is None or inl is None or inl.sum() < c.min_inliers:
            return None
        g, vis = self._guided(ff, T, self.frontend.guided_radius_px(ff.intrinsics.width))
        found = (T, np.zeros((0, 2), np.int64), vis, len(g) + int(inl.sum()))
        return self._combine(ff, found, g, flow_rows, flow_uv)

    def _combine(self, ff: FrontFrame, found: tuple, more: np.ndarray, flow_rows: np.ndarray, flow_uv: np.ndarray):
        """``found`` (pose, descriptor inlier pairs, visible, matches) with the descriptor pairs ``more``
        and the followed landmarks not matched by descriptor: the pose refined on all of them, each kind's
        inliers kept; ``(pose, pairs, visible, matches, flow rows, flow pixels)``."""
        c = self.config
        best_T, best, visible, n_matches = found
        pairs = np.concatenate([best, more]) if len(more) else best
        if len(pairs):
            _, first = np.unique(pairs[:, 0], return_index=True)
            pairs = pairs[np.sort(first)]
        sel = ~np.isin(flow_rows, pairs[:, 0])
        flow_rows, flow_uv = flow_rows[sel], flow_uv[sel]
        if len(flow_rows) == 0 and len(more) == 0:
            return best_T, best, visible, n_matches, flow_rows, flow_uv
        pts = np.concatenate([self.map.points[pairs[:, 0]], self.map.points[flow_rows]])
        uv_all = np.concatenate([ff.features.uv[pairs[:, 1]], flow_uv.astype(np.float64)])
        # the pose is already refined on the descriptor matches: one round at the inlier threshold
        T2, inl2 = pnp_refine(pts, uv_all, ff.intrinsics.K, best_T, c.pnp_threshold_px, c.min_inliers, schedule=(1.0,))
        if T2 is None or inl2.sum() < len(best):
            return best_T, best, visible, n_matches, flow_rows[:0], flow_uv[:0]
        k = len(pairs)
        return T2, pairs[inl2[:k]], visible, n_matches, flow_rows[inl2[k:]], flow_uv[inl2[k:]]

    def _follow(self, ff: FrontFrame, T_w_guess: np.ndarray, found: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The landmarks observed in the previous frame followed here by pyramidal Lucas-Kanade flow
        (started at their projection with ``T_w_guess``), kept where the flow back lands within
        ``flow_fb_px`` of where it started: (map rows, pixels)."""
        c = self.config
        none = (np.zeros(0, np.int64), np.zeros((0, 2), np.float32))
        if not c.flow or self._flow_from is None:
            return none
        g0, ids0, uv0 = self._flow_from
        if g0.shape != ff.gray.shape or g0.size == 0:  # frames kept as features only have no image
            return none
        rows0 = self.map.rows(ids0)
        sel = (rows0 >= 0) & ~np.isin(rows0, found)
        if not sel.any():
            return none
        rows0, p0 = rows0[sel], uv0[sel].reshape(-1, 2).astype(np.float32)
        pred, z = project_world(self.map.points[rows0], T_w_guess, ff.intrinsics.K)
        w, h = ff.intrinsics.width, ff.intrinsics.height
        start = np.where(np.isfinite(pred) & (z[:, None] > 0), pred, p0).astype(np.float32)
        p1, st1, _ = _lucas_kanade(g0, ff.gray, p0, start)
        back, st2, _ = _lucas_kanade(ff.gray, g0, p1.reshape(-1, 2), p0)
        p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
        fb = np.linalg.norm(back - p0, axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < c.flow_fb_px) & _in_image(p1.astype(np.float64), w, h)
        return rows0[ok], p1[ok]

    def _near(
        self, ff: FrontFrame, rows: np.ndarray, uv: np.ndarray, taken: np.ndarray, radius: float = 2.0
    ) -> np.ndarray:
        """(map row, feature) pairs of the followed landmarks with a free keypoint within ``radius`` px
        (so a keyframe does not make a second landmark of it)."""
        if len(rows) == 0 or len(ff.features) == 0:
            return np.zeros((0, 2), np.int64)
        free = np.ones(len(ff.features), bool)
        free[taken] = False
        cand = np.flatnonzero(free)
        if len(cand) == 0:
            return np.zeros((0, 2), np.int64)
        dist, k = cKDTree(ff.features.uv[cand]).query(np.asarray(uv, np.float64), k=1)
        ok = dist < radius
        j = cand[np.minimum(k, len(cand) - 1)]
        pairs = np.stack([rows[ok], j[ok]], 1).astype(np.int64)
        _, first = np.unique(pairs[:, 1], return_index=True)
        return pairs[np.sort(first)]

    def _solve(self, ff: FrontFrame, guess: np.ndarray, T_w_guess: np.ndarray | None):
        """The pose of a prepared frame against the map: ``(T_w_c, inlier pairs (map row, feature),
        landmarks predicted in view, matches)``, or the reason there is none.  Guided matching
        around ``guess``, then around the constant-velocity prediction when ``T_w_guess`` was
        given and poor, then global descriptor matching, then guided matching around the last pose;
        PnP RANSAC and a guided refinement."""
        c = self.config
        fc = self.frontend
        K = ff.intrinsics.K
        radius = fc.guided_radius_px(ff.intrinsics.width)
        pairs, T, inl = self._localize(ff, guess, 3.0 * radius)
        if (T is None or inl.sum() < c.min_inliers) and T_w_guess is not None and finite_pose(T_w_guess):
            # the given guess was poor: the constant-velocity prediction
            cv = self._guess(None)
            if finite_pose(cv):
                pairs_cv, T_cv, inl_cv = self._localize(ff, cv, 3.0 * radius)
                if T_cv is not None and (T is None or inl_cv.sum() > inl.sum()):
                    pairs, T, inl = pairs_cv, T_cv, inl_cv
        if T is None or inl.sum() < c.min_inliers:
            # no prediction explains the matches: the motion changed (a shake, a stop) or the map was
            # passed by; global descriptor matching, and where that fails too, guided matching around
            # the last pose itself (as ORB-SLAM searches around the last frame's), the one with more
            # inliers kept
            pairs_g = match_descriptors(
                self.map.descriptors, ff.features.descriptors, fc.ratio, fc.max_hamming, fc.cross_check
            )
            T_g, inl_g = (
                pnp_ransac(
                    self.map.points[pairs_g[:, 0]],
                    ff.features.uv[pairs_g[:, 1]],
                    K,
                    c.pnp_threshold_px,
                    c.pnp_iterations,
                    rng=self.rng,
                )
                if len(pairs_g) >= 6
                else (None, None)
            )
            pairs, T, inl = pairs_g, T_g, inl_g
            if (T is None or inl is None or inl.sum() < c.min_inliers) and (
                self._T_last is not None and finite_pose(self._T_last)
            ):
                pairs_0, T_0, inl_0 = self._localize(ff, self._T_last, 3.0 * radius)
                if T_0 is not None and (T is None or inl is None or inl_0.sum() > inl.sum()):
                    pairs, T, inl = pairs_0, T_0, inl_0
        if T is None:
            return "PnP failed"
        best_T, best = T, pairs[inl]
        g, visible = self._guided(ff, best_T, radius)
        if len(g) >= c.min_inliers:
            T2, inl2 = pnp_refine(
                self.map.points[g[:, 0]], ff.features.uv[g[:, 1]], K, best_T, c.pnp_threshold_px, c.min_inliers
            )
            if T2 is not None and inl2.sum() >= len(best):
                best_T, best = T2, g[inl2]
        return best_T, best, visible, max(len(pairs), len(g))

    def localize(self, frame, T_w_guess: np.ndarray) -> tuple[np.ndarray, int] | None:
        """The pose ``T_w_c`` of a frame against the map and its PnP inliers, or None, leaving the
        tracker as it was (no map bookkeeping, no motion model): recovers the frames the
        initialization passed over.  ``frame``: a :class:`~lvo.data.frames.Frame` or a prepared
        :class:`FrontFrame`."""
        c = self.config
        ff = frame if isinstance(frame, FrontFrame) else prepare_frame(frame, self.frontend, self.detector)
        if len(self.map) == 0 or len(ff.features) < c.min_inliers or not finite_pose(T_w_guess):
            return None
        found = self._solve(ff, np.asarray(T_w_guess, np.float64), None)
        if isinstance(found, str):
            return None
        T, best = found[0], found[1]
        if len(best) < c.min_inliers or not finite_pose(T):
            return None
        return T, len(best)

    def _guided(self, ff: FrontFrame, T_w_c: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Map landmarks projected with ``T_w_c`` and matched within ``radius``: (pairs (K, 2)
        of (map row, feature), the mask of landmarks predicted in view)."""
        fc = self.frontend
        intr = ff.intrinsics
        pred, z = project_world(self.map.points, T_w_c, intr.K)
        visible = _in_image(pred, intr.width, intr.height) & (z > 0)
        pairs = guided_match(
            pred,
            self.map.descriptors,
            ff.features,
            radius,
            fc.guided_max_hamming,
            fc.guided_ratio,
            visible,
            fc.guided_max_candidates,
        )
        return pairs, visible

    def _localize(self, ff: FrontFrame, T_w_guess: np.ndarray, radius: float):
        """Guided matching around a pose guess, then PnP RANSAC: (pairs, T_w_c or None, inlier mask or None)."""
        c = self.config
        pairs, _ = self._guided(ff, T_w_guess, radius)
        if len(pairs) < c.min_inliers:
            return pairs, None, None
        T, inl = pnp_ransac(
            self.map.points[pairs[:, 0]],
            ff.features.uv[pairs[:, 1]],
            ff.intrinsics.K,
            c.pnp_threshold_px,
            c.pnp_iterations,
            T_w_guess=T_w_guess,
            rng=self.rng,
        )
        return pairs, T, inl

    def _keyframe_reason(self, T_w_c: np.ndarray, n_inl: int, rows: np.ndarray) -> str:
        c = self.config
        if n_inl < c.keyframe_min_tracked_ratio * self._kf_inliers:
            return "tracked_ratio"
        if n_inl < c.keyframe_min_inliers:
            return "few_tracked"
        T_kf_c = se3.invert(self._T_w_kf) @ T_w_c
        if np.degrees(float(se3.rotation_angle(T_kf_c))) > c.keyframe_rotation_deg:
            return "rotation"
        pc = self.map.points[rows] @ se3.invert(T_w_c)[:3, :3].T + se3.invert(T_w_c)[:3, 3]
        med = float(np.median(pc[:, 2])) if len(pc) else 0.0
        if med > 0 and np.linalg.norm(T_kf_c[:3, 3]) > c.keyframe_baseline_ratio * med:
            return "baseline"
        if self.n_frames - self._kf_frame_no >= c.keyframe_max_interval:
            return "interval"
        return ""

    # ------------------------------------------------------------------ keyframes and landmarks
    def _make_keyframe(self, ff: FrontFrame, T_w_c: np.ndarray, best: np.ndarray) -> NewLandmarks:
        assoc = np.full(len(ff.features), -1, np.int64)
        assoc[best[:, 1]] = self.map.ids[best[:, 0]]
        mode = self._landmark_mode()
        out = NewLandmarks.empty()
        n_views = self.config.triangulate_keyframes
        views = [] if self._kf is None else [_Keyframe(self._kf, self._kf_assoc, self._T_w_kf)] + self._older_kfs
        if mode in ("triangulate", "both"):
            for kf in views[:n_views]:
                out = _concat_new(out, self._triangulate_new(ff, T_w_c, assoc, kf))
        if mode in ("depth", "both"):
            out = _concat_new(out, self._seed_from_depth(ff, T_w_c, best[:, 1], best[:, 0], assoc))
        self._older_kfs = views[: n_views - 1]  # the last keyframe joins them
        self._kf = ff
        self._kf_assoc = assoc
        self._T_w_kf = T_w_c.copy()
        self._kf_inliers = len(best)
        self._kf_frame_no = self.n_frames
        self.n_keyframes += 1
        return out

    def _new_ids(self, k: int) -> np.ndarray:
        ids = np.arange(self.next_id, self.next_id + k, dtype=np.int64)
        self.next_id += k
        return ids

    def _triangulate_new(self, ff: FrontFrame, T_w_c: np.ndarray, assoc: np.ndarray, view: _Keyframe) -> NewLandmarks:
        """Landmarks from the features free in both this frame (``assoc`` < 0) and the earlier
        keyframe ``view``; both associations are marked with the new ids."""
        c = self.config
        fc = self.frontend
        kf = view.frame
        K = ff.intrinsics.K
        free_kf = np.nonzero(view.assoc < 0)[0]
        free_cur = np.nonzero(assoc < 0)[0]
        if len(free_kf) < 2 or len(free_cur) < 2:
            return NewLandmarks.empty()
        T_kf_c = se3.invert(view.T_w) @ T_w_c
        if np.linalg.norm(T_kf_c[:3, 3]) < 1e-9:
            return NewLandmarks.empty()
        # epipolar-guided search (ORB-SLAM's SearchForTriangulation): a free keyframe feature is
        # matched to the best free current feature within epipolar_threshold_px of its epipolar line
        T_c_kf = se3.invert(T_kf_c)
        Kinv = np.linalg.inv(K)
        Fm = Kinv.T @ se3.skew(T_c_kf[:3, 3]) @ T_c_kf[:3, :3] @ Kinv
        ua_all = kf.features.uv[free_kf]
        ub_all = ff.features.uv[free_cur]
        lines = np.hstack([ua_all, np.ones((len(ua_all), 1))]) @ Fm.T  # (Na, 3)
        hb = np.hstack([ub_all, np.ones((len(ub_all), 1))])
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = np.abs(lines @ hb.T) / np.hypot(lines[:, 0], lines[:, 1])[:, None]
        qa, qb = np.nonzero(np.isfinite(dist) & (dist < c.epipolar_threshold_px))
        if len(qa) == 0:
            return NewLandmarks.empty()
        d = hamming(kf.features.descriptors[free_kf[qa]], ff.features.descriptors[free_cur[qb]])
        pairs = _best_with_ratio(qa, qb, d, fc.ratio, fc.max_hamming)
        if len(pairs) == 0:
            return NewLandmarks.empty()
        ia, ib = free_kf[pairs[:, 0]], free_cur[pairs[:, 1]]
        ua, ub = kf.features.uv[ia], ff.features.uv[ib]
        tri = triangulate(ua, ub, K, T_kf_c)
        good = tri.good(c.reproj_threshold_px, c.triangulate_min_parallax_deg)
        if not np.any(good):
            return NewLandmarks.empty()
        ia, ib = ia[good], ib[good]
        pts_w = tri.points_a[good] @ view.T_w[:3, :3].T + view.T_w[:3, 3]
        ids = self._new_ids(len(ib))
        self.map.add(ids, pts_w, ff.features.descriptors[ib], np.full(len(ib), "triangulated"), self.n_frames)
        assoc[ib] = ids
        view.assoc[ia] = ids
        return NewLandmarks(
            ids,
            pts_w,
            ff.features.uv[ib].copy(),
            tri.depth_b[good].copy(),
            np.full(len(ib), "triangulated", dtype="<U12"),
            kf.index,
            kf.features.uv[ia].copy(),
        )

    def _seed_from_depth(
        self, ff: FrontFrame, T_w_c: np.ndarray, inl_feat: np.ndarray, inl_rows: np.ndarray, assoc: np.ndarray
    ) -> NewLandmarks:
        c = self.config
        depth = call_depth(self.depth_fn, ff.image)
        if depth is None:
            return NewLandmarks.empty()
        w, h = ff.intrinsics.width, ff.intrinsics.height
        z, valid = sample_depth(depth, ff.features.uv, w, h, c.depth_edge_tolerance)
        # scale of the depth function relative to the map, from the tracked landmarks
        T_c_w = se3.invert(T_w_c)
        ok_rows = inl_rows >= 0
        inl_feat, inl_rows = np.asarray(inl_feat)[ok_rows], np.asarray(inl_rows)[ok_rows]
        z_map = (self.map.points[inl_rows] @ T_c_w[:3, :3].T + T_c_w[:3, 3])[:, 2]
        sel = valid[inl_feat] & (z_map > 0)
        if sel.sum() < c.depth_scale_min_samples:
            return NewLandmarks.empty()
        s = 1.0 if c.metric_depth else float(np.median(z_map[sel] / z[inl_feat][sel]))
        if not np.isfinite(s) or s <= 0:
            return NewLandmarks.empty()
        free = np.nonzero((assoc < 0) & valid)[0]
        if len(free) == 0:
            return NewLandmarks.empty()
        zz = s * z[free]
        pc = backproject_points(ff.features.uv[free], zz, ff.intrinsics.K)
        pts_w = pc @ T_w_c[:3, :3].T + T_w_c[:3, 3]
        ok = np.all(np.isfinite(pts_w), axis=1)
        free, zz, pts_w = free[ok], zz[ok], pts_w[ok]
        ids = self._new_ids(len(free))
        self.map.add(ids, pts_w, ff.features.descriptors[free], np.full(len(free), "depth"), self.n_frames)
        assoc[free] = ids
        uv = ff.features.uv[free].copy()
        return NewLandmarks(ids, pts_w, uv, zz, np.full(len(free), "depth", dtype="<U12"), -1, uv.copy())

    def _cull(self) -> None:
        c = self.config
        m = self.map
        if len(m) == 0:
            return
        keep = (self.n_frames - m.last_seen) <= c.cull_after_frames
        keep &= ~((m.n_visible >= 5) & (m.n_found < c.cull_min_found_ratio * m.n_visible))
        if keep.sum() > c.max_landmarks:
            order = np.argsort(-m.last_seen[keep], kind="stable")
            idx = np.nonzero(keep)[0][order[: c.max_landmarks]]
            keep = np.zeros(len(m), bool)
            keep[idx] = True
        if not keep.all():
            m.keep(keep)
            # keyframe associations to culled landmarks are dropped
            for assoc in [self._kf_assoc] + [kf.assoc for kf in self._older_kfs]:
                if len(assoc):
                    gone = (assoc >= 0) & (m.rows(np.maximum(assoc, 0)) < 0)
                    assoc[gone] = -1


def _lucas_kanade(a: np.ndarray, b: np.ndarray, pts: np.ndarray, start: np.ndarray):
    """Pyramidal Lucas-Kanade flow of ``pts`` (N, 2) from gray image ``a`` to ``b``, started at
    ``start``: (pixels, status, error) as cv2.calcOpticalFlowPyrLK gives them.  Small windows: the
    start is a projection with a predicted pose, a few pixels from the answer."""
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(start, np.float32).reshape(-1, 1, 2).copy()
    return cv2.calcOpticalFlowPyrLK(
        a, b, p0, p1, winSize=(11, 11), maxLevel=3, criteria=criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW
    )


def _in_image(uv: np.ndarray, w: int, h: int) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)


@dataclass
class _Keyframe:
    """A keyframe kept for triangulation: its features, their landmark ids (-1: none; updated as
    later keyframes triangulate against it) and its pose T_w_c."""

    frame: FrontFrame
    assoc: np.ndarray
    T_w: np.ndarray


def _concat_new(a: NewLandmarks, b: NewLandmarks) -> NewLandmarks:
    if not len(b):
        return a
    if not len(a):
        return b
    return NewLandmarks(
        np.concatenate([a.ids, b.ids]),
        np.concatenate([a.points_w, b.points_w]),
        np.concatenate([a.uv, b.uv]),
        np.concatenate([a.depth, b.depth]),
        np.concatenate([a.source, b.source]),
        np.concatenate([a.frames_before(), b.frames_before()]),
        np.concatenate([a.prev_uv, b.prev_uv]),
    )


def _best_with_ratio(qa: np.ndarray, qb: np.ndarray, d: np.ndarray, ratio: float, max_hamming: int) -> np.ndarray:
    """Candidate pairs (qa, qb) with distances d -> one-to-one pairs passing the ratio test per qa."""
    order = lexsort_int(d, qa)
    qa, qb, d = qa[order], qb[order], d[order]
    first = np.ones(len(qa), bool)
    first[1:] = qa[1:] != qa[:-1]
    starts = np.nonzero(first)[0]
    nxt = starts + 1
    second = np.full(len(starts), np.inf)
    has = np.zeros(len(starts), bool)
    inb = nxt < len(qa)
    has[inb] = qa[nxt[inb]] == qa[starts[inb]]
    second[has] = d[nxt[has]]
    keep = (d[starts] <= max_hamming) & (d[starts] < ratio * second)
    pairs = np.stack([qa[starts][keep], qb[starts][keep]], 1)
    return _unique_by_distance(pairs, d[starts][keep])
