"""The depth-aided map initializer (the paper's Algorithm 1) and its ORB-only baseline.

Frames are pushed one at a time (:meth:`Initializer.push`).  The first usable frame becomes the
reference; every later frame is the current frame of one attempt:

1. Match reference and current ORB features (ratio test + mutual check), verify the matches
   with an essential matrix (RANSAC).  ``n_2d`` = the surviving inliers.
2. Depth-aided mode only, if ``n_2d < M``: run ``depth_fn`` on the reference image (once per
   reference, cached), back-project the reference features with that depth and match them
   again as 3-D points against the current features: loose descriptor matching, PnP RANSAC
   (no parallax needed), then projection-guided search with the PnP pose and a final PnP.
   ``n_3d`` = the PnP inliers.
3. If still fewer than M: the attempt fails, the next frame is read.  As in ORB-SLAM, the
   reference is replaced by the current frame when there were too few matches, and kept when
   there were enough matches but the geometry was insufficient (parallax).
4. Otherwise the pose and the initial map:
   - ``orb_only``: essential matrix + ``cv2.recoverPose``, refined on the inliers (robust
     Sampson-distance least squares), triangulation of the inliers, and the
     ORB-SLAM acceptance test: at least ``max(min_triangulated, 0.9 * n_2d)`` points with low
     reprojection error in both views and in front of both cameras (points with
     parallax < 0.36 deg are exempt from the cheirality test, as ORB-SLAM does), and the
     ``parallax_rank``-th largest parallax >= ``min_parallax_deg``.  Scale: the initial
     translation has unit length (``|t_ref_cur| = 1``), landmarks are at that scale.
   - ``depth_aided``: PnP against the depth-seeded reference points (even when ``n_2d >= M``);
     landmarks are the PnP inliers at their depth-seeded positions, or triangulated where the
     parallax reaches ``triangulate_min_parallax_deg``.  Scale: the depth function's.
   If the depth is unusable (NaN everywhere, wrong shape), the depth-aided initializer falls
   back to the ORB-only test for that frame.

``frames_used`` (the paper's Table 6 metric): the number of frames pushed since the
initializer started (or was reset, or last succeeded), counting the first frame pushed and the
frame at which initialization succeeded, and every frame in between (unusable ones too).  Two
consecutive frames that initialize give ``frames_used = 2``.

Poses: ``T_ref_cur`` = T_ref->cur, frame cur expressed in frame ref (``p_ref = T_ref_cur p_cur``).
The map's world frame is the reference camera.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..config import Annotated, at_least, doc, fraction, positive
from ..errors import InputError
from ..geometry.camera import Intrinsics, backproject_points
from .depth import DepthFn, call_depth, sample_depth
from .features import (
    FrameFeatures,
    FrontendConfig,
    FrontFrame,
    OrbDetector,
    guided_match,
    match_descriptors,
    prepare_frame,
)
from .geometry import (
    essential_ransac,
    finite_pose,
    pnp_ransac,
    project_world,
    recover_pose,
    refine_relative_pose,
    sampson_errors,
    triangulate,
)

logger = logging.getLogger(__name__)

MODES = ("orb_only", "depth_aided")
LOW_PARALLAX_DEG = 0.36  # ORB-SLAM's cos(parallax) < 0.99998
_DEFAULT_FRONTEND = FrontendConfig()  # frozen: one shared default


@dataclass(frozen=True)
class InitConfig:
    """Initializer thresholds (pixels at the front-end resolution).

    Attributes:
        min_matches: M, the least number of verified matches (2-D inliers or PnP inliers).
        min_ref_features: keypoints a frame needs to become the reference (None = M).
        essential_threshold_px: RANSAC threshold of the essential matrix.
        reproj_threshold_px: largest reprojection error of a triangulated point.
        pnp_threshold_px: PnP RANSAC inlier threshold.
        min_parallax_deg, parallax_rank: ORB-SLAM's parallax test (the rank-th largest parallax
            of the triangulated points must reach min_parallax_deg).
        min_triangulated, min_good_fraction: ORB-SLAM's max(50, 0.9 N) triangulated points.
        triangulate_min_parallax_deg: depth-aided landmarks are triangulated instead of
            depth-seeded where their parallax reaches this.
        reset_reference: replace the reference when an attempt had too few matches (ORB-SLAM).
        depth_edge_tolerance: see :func:`lvo.frontend.depth.sample_depth`.
        pnp_iterations: RANSAC iterations of PnP.
        min_flow_px: a median displacement of the matches below this is "no motion" (the
            reference is kept, the attempt fails for lack of parallax in ORB-only mode).
    """

    min_matches: Annotated[int, at_least(8, "the paper's M: verified matches an initialization needs")] = 100
    min_ref_features: Annotated[int | None, at_least(8, "keypoints of a reference frame (null: M)")] = None
    essential_threshold_px: Annotated[float, positive("essential-matrix RANSAC threshold, px")] = 1.5
    reproj_threshold_px: Annotated[float, positive("largest reprojection error of a triangulated point, px")] = 2.0
    pnp_threshold_px: Annotated[float, positive("PnP RANSAC inlier threshold, px")] = 2.5
    min_parallax_deg: Annotated[float, at_least(0, "parallax the rank-th point must reach, deg")] = 1.0
    parallax_rank: Annotated[int, at_least(1, "rank of the parallax test")] = 50
    min_triangulated: Annotated[int, at_least(1, "triangulated points at least (ORB-SLAM's 50)")] = 50
    min_good_fraction: Annotated[float, fraction("triangulated fraction of the matches at least")] = 0.9
    triangulate_min_parallax_deg: Annotated[
        float, at_least(0, "depth-aided: triangulate instead of depth-seeding from this parallax, deg")
    ] = 5.0
    reset_reference: Annotated[bool, doc("replace the reference after an attempt with too few matches")] = True
    depth_edge_tolerance: Annotated[float | None, at_least(0, "depth sampling edge tolerance (null: off)")] = 0.1
    pnp_iterations: Annotated[int, at_least(1, "PnP RANSAC iterations")] = 300
    min_flow_px: Annotated[float, at_least(0, "median match displacement below this is no motion, px")] = 1.0


@dataclass
class InitAttempt:
    """What one push did (for logs and fault counting).

    ``stage``: "reference" (frame taken as reference), "skipped" (no usable features and no
    reference), "attempt" (an initialization attempt).  ``reason`` says why it did not succeed
    ("" on success).
    """

    frame_index: int
    ref_index: int | None
    stage: str
    success: bool = False
    reason: str = ""
    n_features: int = 0
    n_matches: int = 0
    n_inliers_2d: int = 0
    n_inliers_3d: int = 0
    n_triangulated: int = 0
    parallax_deg: float = 0.0
    depth_used: bool = False


@dataclass
class InitResult:
    """A successful initialization: the relative pose and the initial map.

    Attributes:
        ref_index, cur_index: the source frame indices (``Frame.index``) of the two views.
        frames_used: frames consumed (see the module docstring).
        T_ref_cur: (4, 4) T_ref->cur.
        method: "essential" (ORB-only) or "depth_pnp" (depth-aided).
        scale: "unit_baseline" (|t| = 1) or "depth" (the depth function's unit).
        points: (N, 3) landmarks in the reference camera frame (= the map's world frame).
        descriptors: (N, 32) uint8, taken from the current frame.
        uv_ref, uv_cur: (N, 2) pixel observations (front-end resolution).
        source: (N,) str, "depth" or "triangulated".
        ref_feature_idx, cur_feature_idx: (N,) indices into the frames' features.
        intrinsics: the front end's intrinsics.
        ref_frame, cur_frame: the two front-end frames (features included).
        ref_depth: sanitized depth map of the reference (depth-aided) or None.
        n_matches, n_inliers_2d, n_inliers_3d, parallax_deg: diagnostics.
    """

    ref_index: int
    cur_index: int
    frames_used: int
    T_ref_cur: np.ndarray
    method: str
    scale: str
    points: np.ndarray
    descriptors: np.ndarray
    uv_ref: np.ndarray
    uv_cur: np.ndarray
    source: np.ndarray
    ref_feature_idx: np.ndarray
    cur_feature_idx: np.ndarray
    intrinsics: Intrinsics
    ref_frame: FrontFrame = field(repr=False)
    cur_frame: FrontFrame = field(repr=False)
    ref_depth: np.ndarray | None = field(default=None, repr=False)
    n_matches: int = 0
    n_inliers_2d: int = 0
    n_inliers_3d: int = 0
    parallax_deg: float = 0.0

    def __len__(self) -> int:
        return len(self.points)


class Initializer:
    """Algorithm 1 with a threshold M on the matched features.

    Args:
        mode: "orb_only" or "depth_aided".
        depth_fn: RGB float32 (H, W, 3) in [0, 1] -> depth (H', W') up to scale; required for
            "depth_aided".  It is called on the reference frame's ``image``.
        config: :class:`InitConfig`.
        frontend: :class:`~lvo.frontend.features.FrontendConfig` (resolution, ORB, matching).
        features: a :class:`~lvo.frontend.features.FrameFeatures` of ``frontend`` shared with
            other stages (each frame detected once); default: detect with ``detector``.

    Use: ``res = init.push(frame)`` for each frame until it returns an :class:`InitResult`
    (None meanwhile; ``init.last_attempt`` says why).  After a success the initializer starts
    over, so the same object re-initializes after tracking is lost.
    """

    def __init__(
        self,
        mode: str = "depth_aided",
        depth_fn: DepthFn | None = None,
        config: InitConfig = InitConfig(),
        frontend: FrontendConfig = _DEFAULT_FRONTEND,
        detector: OrbDetector | None = None,
        features: FrameFeatures | None = None,
    ):
        if mode not in MODES:
            raise InputError(f"initializer mode must be one of {', '.join(MODES)}, got {mode!r}")
        if mode == "depth_aided" and depth_fn is None:
            raise InputError("the depth-aided initializer needs a depth function")
        self.mode = mode
        self.depth_fn = depth_fn
        self.config = config
        self.frontend = frontend
        self.rng = frontend.ransac_rng()
        self.detector = detector or (features.detector if features is not None else OrbDetector(frontend))
        if features is not None and features.config != frontend:
            raise ValueError("features must detect with the same FrontendConfig as frontend")
        self.features = features
        self.last_attempt: InitAttempt | None = None
        self.last_frame: FrontFrame | None = None  # the last frame pushed, as prepared
        self.n_reference_resets = 0
        self.reset()

    @property
    def M(self) -> int:
        return int(self.config.min_matches)

    def reset(self) -> None:
        """Forget the reference and restart the frame count."""
        self.frames_pushed = 0
        self._ref: FrontFrame | None = None
        self._ref_depth_cache: tuple | None = None

    @property
    def reference_index(self) -> int | None:
        return None if self._ref is None else self._ref.index

    # ------------------------------------------------------------------ main entry
    def push(self, frame) -> InitResult | None:
        """Feed the next frame (a :class:`lvo.data.frames.Frame`); never raises on bad image
        content (black, saturated, NaN depth): those pushes return None and count as used."""
        self.frames_pushed += 1
        cur = self.features(frame) if self.features is not None else prepare_frame(frame, self.frontend, self.detector)
        self.last_frame = cur
        min_ref = self.M if self.config.min_ref_features is None else int(self.config.min_ref_features)
        nfeat = len(cur.features)
        if self._ref is None:
            if nfeat >= min_ref:
                self._set_reference(cur)
                self.last_attempt = InitAttempt(cur.index, cur.index, "reference", n_features=nfeat)
            else:
                self.last_attempt = InitAttempt(
                    cur.index, None, "skipped", reason="too few features for a reference", n_features=nfeat
                )
            return None
        att = InitAttempt(cur.index, self._ref.index, "attempt", n_features=nfeat)
        self.last_attempt = att
        result = self._attempt(self._ref, cur, att)
        if result is not None:
            att.success = True
            att.reason = ""
            self.reset()
            return result
        too_few = max(att.n_inliers_2d, att.n_inliers_3d) < self.M
        if too_few and self.config.reset_reference:
            # ORB-SLAM: too few matches -> start over from the current frame
            self.n_reference_resets += 1
            if nfeat >= min_ref:
                self._set_reference(cur)
            else:
                self._ref = None
                self._ref_depth_cache = None
        return None

    def _set_reference(self, ff: FrontFrame) -> None:
        self._ref = ff
        self._ref_depth_cache = None

    # ------------------------------------------------------------------ one attempt
    def _attempt(self, ref: FrontFrame, cur: FrontFrame, att: InitAttempt) -> InitResult | None:
        c = self.config
        fc = self.frontend
        K = cur.intrinsics.K
        pairs = match_descriptors(
            ref.features.descriptors, cur.features.descriptors, fc.ratio, fc.max_hamming, fc.cross_check
        )
        att.n_matches = len(pairs)
        ua = ref.features.uv[pairs[:, 0]]
        ub = cur.features.uv[pairs[:, 1]]
        E, mask = essential_ransac(ua, ub, K, c.essential_threshold_px, rng=self.rng)
        flow = np.linalg.norm(ub - ua, axis=1)
        static = len(flow) >= 8 and float(np.median(flow)) < c.min_flow_px
        if static:  # no motion: the matches are right (identity) but carry no geometry
            mask = flow < c.min_flow_px + c.essential_threshold_px
        att.n_inliers_2d = int(mask.sum())
        if self.mode == "depth_aided":
            res = self._depth_pnp(ref, cur, pairs[mask] if (E is not None or static) else pairs[:0], att)
            if res is not None or att.depth_used:
                if res is None and not att.reason:
                    att.reason = "too few matches (2-D and 3-D-2-D)"
                return res
            # depth unusable for this reference: fall back to the geometric test below
        if att.n_inliers_2d < self.M:
            att.reason = att.reason or "too few matches"
            return None
        if static or E is None:
            att.reason = "no motion (insufficient parallax)" if static else "essential matrix failed"
            return None
        return self._essential_init(ref, cur, pairs, E, mask, att)

    def _essential_init(self, ref, cur, pairs, E, mask, att) -> InitResult | None:
        c = self.config
        K = cur.intrinsics.K
        ua_all = ref.features.uv[pairs[:, 0]]
        ub_all = cur.features.uv[pairs[:, 1]]
        T = recover_pose(E, ua_all[mask], ub_all[mask], K, np.ones(int(mask.sum()), bool)) if E is not None else None
        if T is None:
            att.reason = "pose recovery failed"
            return None
        # local optimization: refine on the inliers, re-select inliers among all matches, refine
        # again (makes the result independent of RANSAC's random samples)
        T = refine_relative_pose(T, ua_all[mask], ub_all[mask], K)
        for _ in range(2):
            m2 = np.abs(sampson_errors(T, ua_all, ub_all, K)) < c.essential_threshold_px
            if m2.sum() < 8:
                break
            mask = m2
            T = refine_relative_pose(T, ua_all[mask], ub_all[mask], K)
        inl_pairs = pairs[mask]
        ua, ub = ua_all[mask], ub_all[mask]
        tri = triangulate(ua, ub, K, T)
        fin = np.all(np.isfinite(tri.points_a), axis=1)
        low = tri.parallax_deg < LOW_PARALLAX_DEG
        with np.errstate(invalid="ignore"):
            front = (tri.depth_a > 0) & (tri.depth_b > 0)
        reproj_ok = (tri.err_a < c.reproj_threshold_px) & (tri.err_b < c.reproj_threshold_px)
        good = fin & reproj_ok & (front | low)
        landmark = good & front & ~low
        n_good = int(good.sum())
        att.n_triangulated = int(landmark.sum())
        par = np.sort(tri.parallax_deg[good])[::-1]
        att.parallax_deg = float(par[min(c.parallax_rank, len(par) - 1)]) if len(par) else 0.0
        need = max(int(c.min_triangulated), int(c.min_good_fraction * len(inl_pairs)))
        if n_good < need or att.n_triangulated < c.min_triangulated:
            att.reason = f"too few triangulated points ({n_good} good, {att.n_triangulated} usable, need {need})"
            return None
        if att.parallax_deg < c.min_parallax_deg:
            att.reason = f"insufficient parallax ({att.parallax_deg:.2f} deg)"
            return None
        sel = inl_pairs[landmark]
        return self._result(
            ref,
            cur,
            T,
            "essential",
            "unit_baseline",
            tri.points_a[landmark],
            sel,
            np.full(len(sel), "triangulated", dtype="<U12"),
            None,
            att,
        )

    def _reference_points(self, ref: FrontFrame):
        """Depth of the reference (cached): (depth map | None, valid feature idx, points (n,3))."""
        if self._ref_depth_cache is None or self._ref_depth_cache[0] is not ref:
            d = call_depth(self.depth_fn, ref.image)
            K = ref.intrinsics.K
            z, valid = sample_depth(
                d, ref.features.uv, ref.intrinsics.width, ref.intrinsics.height, self.config.depth_edge_tolerance
            )
            idx = np.nonzero(valid)[0]
            pts = backproject_points(ref.features.uv[idx], z[idx], K)
            self._ref_depth_cache = (ref, d, idx, pts)
        return self._ref_depth_cache[1:]

    def _depth_pnp(self, ref, cur, pairs_2d, att) -> InitResult | None:
        c = self.config
        fc = self.frontend
        K = cur.intrinsics.K
        depth, vidx, pts = self._reference_points(ref)
        if depth is None or len(vidx) < 6:
            att.reason = "depth unusable"
            return None
        att.depth_used = True
        pos = np.full(len(ref.features), -1, np.int64)
        pos[vidx] = np.arange(len(vidx))
        # putative 3-D-2-D matches: the verified 2-D matches plus looser descriptor matches
        loose = match_descriptors(
            ref.features.descriptors[vidx],
            cur.features.descriptors,
            fc.guided_ratio,
            fc.guided_max_hamming,
            fc.cross_check,
        )
        cands = [loose]
        if len(pairs_2d):
            p2 = pairs_2d[pos[pairs_2d[:, 0]] >= 0]
            cands.append(np.stack([pos[p2[:, 0]], p2[:, 1]], 1))
        cand = np.unique(np.concatenate(cands), axis=0)
        T, inl = pnp_ransac(
            pts[cand[:, 0]], cur.features.uv[cand[:, 1]], K, c.pnp_threshold_px, c.pnp_iterations, rng=self.rng
        )
        if T is None:
            att.reason = "PnP failed"
            return None
        best_T, best_pairs = T, cand[inl]
        radius = fc.guided_radius_px(cur.intrinsics.width)
        for r in (2.0 * radius, radius):  # guided search with the PnP pose, then refine
            pred, _ = project_world(pts, best_T, K)
            g = guided_match(
                pred,
                ref.features.descriptors[vidx],
                cur.features,
                r,
                fc.guided_max_hamming,
                fc.guided_ratio,
                max_candidates=fc.guided_max_candidates,
            )
            if len(g) < 6:
                break
            T2, inl2 = pnp_ransac(
                pts[g[:, 0]],
                cur.features.uv[g[:, 1]],
                K,
                c.pnp_threshold_px,
                c.pnp_iterations,
                T_w_guess=best_T,
                rng=self.rng,
            )
            if T2 is None or inl2.sum() < len(best_pairs):
                break
            best_T, best_pairs = T2, g[inl2]
        att.n_inliers_3d = int(len(best_pairs))
        if att.n_inliers_3d < self.M or not finite_pose(best_T):
            att.reason = f"too few PnP inliers ({att.n_inliers_3d})"
            return None
        P = pts[best_pairs[:, 0]].copy()
        ref_idx = vidx[best_pairs[:, 0]]
        sel = np.stack([ref_idx, best_pairs[:, 1]], 1)
        source = np.full(len(sel), "depth", dtype="<U12")
        tri = triangulate(ref.features.uv[sel[:, 0]], cur.features.uv[sel[:, 1]], K, best_T)
        att.parallax_deg = float(np.median(tri.parallax_deg)) if len(tri.parallax_deg) else 0.0
        use_tri = tri.good(c.reproj_threshold_px, c.triangulate_min_parallax_deg)
        P[use_tri] = tri.points_a[use_tri]
        source[use_tri] = "triangulated"
        att.n_triangulated = int(use_tri.sum())
        return self._result(ref, cur, best_T, "depth_pnp", "depth", P, sel, source, depth, att)

    def _result(self, ref, cur, T, method, scale, points, sel, source, depth, att) -> InitResult:
        ok = np.all(np.isfinite(points), axis=1)
        sel, points, source = sel[ok], points[ok], source[ok]
        return InitResult(
            ref_index=ref.index,
            cur_index=cur.index,
            frames_used=self.frames_pushed,
            T_ref_cur=np.asarray(T),
            method=method,
            scale=scale,
            points=np.asarray(points, np.float64),
            descriptors=cur.features.descriptors[sel[:, 1]].copy(),
            uv_ref=ref.features.uv[sel[:, 0]].copy(),
            uv_cur=cur.features.uv[sel[:, 1]].copy(),
            source=source,
            ref_feature_idx=sel[:, 0].copy(),
            cur_feature_idx=sel[:, 1].copy(),
            intrinsics=cur.intrinsics,
            ref_frame=ref,
            cur_frame=cur,
            ref_depth=depth,
            n_matches=att.n_matches,
            n_inliers_2d=att.n_inliers_2d,
            n_inliers_3d=att.n_inliers_3d,
            parallax_deg=att.parallax_deg,
        )
