"""Does a ground truth agree with its own images?  Epipolar residuals of its relative poses.

Every figure lvo reports is measured against a ground truth, so a ground truth that disagrees
with the images (a wrong camera's poses, a wrong calibration, frames out of step with the poses,
a GPS/INS fix that is off for a stretch) makes any method look worse than it is, and nothing else
says so.  For each frame pair ``(i, i + gap)``:

1. the pair's ORB matches (:mod:`lvo.frontend.features`) and the images' own two-view geometry:
   the essential-matrix RANSAC's inliers and its pose refined on them
   (:func:`lvo.frontend.geometry.refine_relative_pose`, 5 degrees of freedom);
2. the median absolute Sampson distance (px) of those inliers under the images' pose
   (``image_px``: what the matches' noise leaves) and under the ground truth's relative pose
   (``gt_px``); their ratio is about 1 where the ground truth explains the images as well as
   their own best fit, and grows with its error;
3. ``rot_deg``: the rotation error of the ground truth's relative pose, per camera axis (x pitch,
   y heading, z roll, and the angle): the rotation that, applied to the ground truth's, best
   explains the inliers (robust Sampson least squares) with the ground truth's translation
   direction held.  Holding it keeps the estimate well conditioned where the images' own pose is
   not (a short baseline at a low resolution trades rotation against direction by degrees while
   its residuals stay the same).

   ``rot_z``: that error's Mahalanobis length under the fit's own covariance (its standard errors
   from the Jacobian and the residuals' spread): about 1.5 where the ground truth's rotation is
   right and the matches' noise is white (2.5 on lvo's synthetic world with its exact poses).

The Sampson distance is nearly blind to a heading error under forward motion (it moves a point
along its epipolar line), so both figures are kept.  A pair is flagged when either stands out from
the sequence's own: above its median plus ``outlier_mads`` robust spreads (1.4826 MAD, at least
10 % of the median), so the test adapts to the camera, the resolution and the matcher instead of
holding a pixel threshold.  On the synthetic world's exact poses (gap 2, 400 frames) the default 4
spreads flag 1 of 398 pairs of 09 and 9 of 398 of 10 (a stretch with 31-50 inliers a pair); on
kitti_mini seq1 they flag 9 of the first 10 pairs and none after (docs/experiments.md,
2026-12-24).  A ground truth wrong everywhere (the wrong intrinsics, another camera's
poses, a rolling shutter the poses do not model) shows instead in the medians: a ratio well above 1
and a ``rot_z`` well above 2.5.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import least_squares

from ..geometry import se3

__all__ = ["ground_truth_consistency"]


def _frame_poses(gt) -> dict[int, np.ndarray]:
    """``{frame index: T_w_c}`` of a per-frame ground truth (``meta["frames"]`` where it covers
    only some frames, as :func:`lvo.data.source.ground_truth_at` writes)."""
    frames = gt.meta.get("frames") if isinstance(gt.meta, dict) else None
    idx = np.arange(len(gt.poses)) if frames is None else np.asarray(frames, np.int64)
    return {int(i): gt.poses[k] for k, i in enumerate(idx) if np.all(np.isfinite(gt.poses[k]))}


def _rotation_error(T_gt: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation vector r (rad) for which ``R_gt exp(r)`` with the ground truth's translation
    best explains the matches (Huber on the Sampson distances, 1 px), and its Mahalanobis length
    under the fit's own covariance (``sigma^2 (J^T J)^-1``, sigma the residuals' robust spread):
    about 1.5 (a chi with 3 degrees of freedom) where the ground truth's rotation is right."""
    from ..frontend.geometry import sampson_errors

    def fun(r):
        T = T_gt.copy()
        T[:3, :3] = T_gt[:3, :3] @ se3.so3_exp(r)
        return sampson_errors(T, uv_a, uv_b, K)

    sol = least_squares(fun, np.zeros(3), loss="huber", f_scale=1.0, max_nfev=50)
    sigma = 1.4826 * float(np.median(np.abs(sol.fun)))
    info = sol.jac.T @ sol.jac / max(sigma, 1e-9) ** 2
    return sol.x, float(np.sqrt(max(sol.x @ info @ sol.x, 0.0)))


def ground_truth_consistency(
    seq: Sequence,
    ground_truth=None,
    frontend=None,
    gap: int = 2,
    max_frames: int | None = None,
    min_inliers: int = 30,
    outlier_mads: float = 4.0,
    seed: int = 0,
) -> dict:
    """Check ``ground_truth`` (default ``seq.ground_truth``: one pose per frame) against the
    images of ``seq`` over the frame pairs ``(i, i + gap)``.

    Returns ``{"pairs": [{"frames", "inliers", "image_px", "gt_px", "ratio", "rot_deg", "rot_z"}, ...],
    "median_image_px", "median_gt_px", "median_ratio", "median_rot_deg", "median_rot_z", "flag_ratio",
    "flag_rot_z", "flagged": [[i, j], ...], "skipped": {reason: count}}`` (the medians and levels None
    where no pair could be compared).
    """
    from ..frontend.features import FrameFeatures, FrontendConfig, match_descriptors
    from ..frontend.geometry import essential_ransac, recover_pose, refine_relative_pose, sampson_errors

    if gap < 1:
        raise ValueError("gap must be at least 1")
    gt = getattr(seq, "ground_truth", None) if ground_truth is None else ground_truth
    if gt is None:
        raise ValueError("no ground truth to check")
    poses = _frame_poses(gt)
    fc = FrontendConfig() if frontend is None else frontend
    features = FrameFeatures(fc, keep=gap + 1)
    rng = np.random.default_rng(seed)
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    rows: list[dict] = []
    skipped = {"no_ground_truth": 0, "no_motion": 0, "too_few_inliers": 0}
    cache: dict = {}

    def _frame(k: int):  # each image read once: a frame is in up to two pairs
        if k not in cache:
            for old in [key for key in cache if key < k - gap]:
                del cache[old]
            cache[k] = seq[k]
        return cache[k]

    for i in range(n - gap):
        j = i + gap
        if i not in poses or j not in poses:
            skipped["no_ground_truth"] += 1
            continue
        T_gt = se3.relative(poses[i], poses[j])
        baseline = float(np.linalg.norm(T_gt[:3, 3]))
        if baseline < 1e-9:  # no translation: the epipolar geometry is undefined
            skipped["no_motion"] += 1
            continue
        T_gt = T_gt.copy()
        T_gt[:3, 3] /= baseline
        fa, fb = features(_frame(i)), features(_frame(j))
        K = fa.intrinsics.K
        m = match_descriptors(
            fa.features.descriptors, fb.features.descriptors, fc.ratio, fc.max_hamming, fc.cross_check
        )
        if len(m) < min_inliers:
            skipped["too_few_inliers"] += 1
            continue
        ua, ub = fa.features.uv[m[:, 0]], fb.features.uv[m[:, 1]]
        E, mask = essential_ransac(ua, ub, K, rng=rng)
        T_img = None if E is None or mask.sum() < min_inliers else recover_pose(E, ua, ub, K, mask)
        if T_img is None:
            skipped["too_few_inliers"] += 1
            continue
        ua, ub = ua[mask], ub[mask]
        T_img = refine_relative_pose(T_img, ua, ub, K)
        image_px = float(np.median(np.abs(sampson_errors(T_img, ua, ub, K))))
        gt_px = float(np.median(np.abs(sampson_errors(T_gt, ua, ub, K))))
        r_vec, rot_z = _rotation_error(T_gt, ua, ub, K)
        rot = np.degrees(r_vec)
        rows.append(
            {
                "frames": [i, j],
                "inliers": int(mask.sum()),
                "image_px": round(image_px, 4),
                "gt_px": round(gt_px, 4),
                "ratio": round(gt_px / max(image_px, 1e-6), 3),
                "rot_deg": {
                    "x": round(float(rot[0]), 4),
                    "y": round(float(rot[1]), 4),
                    "z": round(float(rot[2]), 4),
                    "angle": round(float(np.linalg.norm(rot)), 4),
                },
                "rot_z": round(rot_z, 3),
            }
        )
    out: dict = {"gap": gap, "pairs": rows, "skipped": skipped, "flagged": []}
    if not rows:
        out.update(
            {
                k: None
                for k in (
                    "median_image_px",
                    "median_gt_px",
                    "median_ratio",
                    "median_rot_deg",
                    "median_rot_z",
                    "flag_ratio",
                    "flag_rot_z",
                )
            }
        )
        return out
    ratio = np.array([r["ratio"] for r in rows])
    rot_zs = np.array([r["rot_z"] for r in rows])
    flag_ratio, flag_rot = _outlier_level(ratio, outlier_mads), _outlier_level(rot_zs, outlier_mads)
    out.update(
        median_image_px=round(float(np.median([r["image_px"] for r in rows])), 4),
        median_gt_px=round(float(np.median([r["gt_px"] for r in rows])), 4),
        median_ratio=round(float(np.median(ratio)), 3),
        median_rot_deg=round(float(np.median([r["rot_deg"]["angle"] for r in rows])), 4),
        median_rot_z=round(float(np.median(rot_zs)), 3),
        flag_ratio=round(flag_ratio, 3),
        flag_rot_z=round(flag_rot, 3),
        flagged=[r["frames"] for r in rows if r["ratio"] > flag_ratio or r["rot_z"] > flag_rot],
    )
    return out


def _outlier_level(x: np.ndarray, mads: float) -> float:
    """The median plus ``mads`` robust spreads (1.4826 MAD, at least 10 % of the median)."""
    med = float(np.median(x))
    return med + mads * max(1.4826 * float(np.median(np.abs(x - med))), 0.1 * abs(med))
