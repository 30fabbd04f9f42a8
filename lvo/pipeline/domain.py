"""The start-up check: are the networks in their domain on this sequence?

Before any map exists, the networks are compared with two-view geometry on the first frames:

* Poses: the pose network's rotation and translation direction (both scale-free) against the
  essential-matrix pose of each of the first ``pairs`` frame pairs, refined on its inliers
  (:func:`lvo.frontend.geometry.refine_relative_pose`).
* Depth: the features of a frame, back-projected with the predicted depth, localize the frame
  ``depth_gap`` later by PnP RANSAC (:func:`lvo.frontend.geometry.pnp_ransac`); the median
  fraction of consistent matches measures how distorted the predicted depth is, whatever its
  scale.

Out of domain (any median past its threshold), the run goes geometry first (:class:`Mode`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..data.frames import Frame
from ..frontend.depth import sample_depth, sanitize_depth
from ..frontend.features import FrameFeatures, FrontendConfig, FrontFrame, match_descriptors
from ..frontend.geometry import essential_ransac, pnp_ransac, recover_pose, refine_relative_pose
from ..geometry import se3
from ..geometry.camera import backproject_points
from .config import DomainConfig
from .types import Predictor

logger = logging.getLogger(__name__)

__all__ = ["network_in_domain"]


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-9 or nb < 1e-9:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def _usable(depth: np.ndarray | None) -> bool:
    """A depth map with positive finite values that are not all the same."""
    if depth is None:
        return False
    valid = depth[depth > 0]
    return bool(valid.size) and float(valid.max() - valid.min()) > 1e-6 * float(valid.max())


def essential_inliers(a: FrontFrame, b: FrontFrame, fc: FrontendConfig, min_matches: int, rng=None):
    """Matched pixels of a and b with the essential-matrix RANSAC's E and inlier mask, or None."""
    pairs = match_descriptors(a.features.descriptors, b.features.descriptors, fc.ratio, fc.max_hamming, fc.cross_check)
    if len(pairs) < min_matches:
        return None
    uva, uvb = a.features.uv[pairs[:, 0]], b.features.uv[pairs[:, 1]]
    E, mask = essential_ransac(uva, uvb, a.intrinsics.K, rng=rng)
    if E is None:
        return None
    return E, mask, uva, uvb


def network_in_domain(
    seq: Sequence[Frame],
    predictor: Predictor,
    frontend: FrontendConfig,
    cfg: DomainConfig,
    start: int = 0,
    depth_of: Callable[[Frame], np.ndarray] | None = None,
    features: FrameFeatures | None = None,
    net_inputs: Callable[[np.ndarray], Any] | None = None,
) -> dict:
    """Compare the networks with two-view geometry on the first frames of ``seq``.

    ``depth_of``: where the depth comes from (default: the depth network; the sensor's in RGB-D mode).
    ``features`` (a :class:`~lvo.frontend.features.FrameFeatures` of ``frontend``) and ``net_inputs``
    (image -> the pose network's input, :class:`lvo.pipeline.networks.NetInputs`): shared with the
    run, so the frames checked here are not detected and resized again (default: computed here).
    Returns ``{"in_domain", "pose_in_domain", "depth_in_domain", "rot_deg", "dir_deg",
    "depth_inlier_fraction", "pairs"}``.
    """
    n = predictor.n_frames
    gap = cfg.depth_gap
    k = min(cfg.pairs, len(seq) - n + 1 - start)
    out: dict[str, Any] = {
        "in_domain": True,
        "pose_in_domain": True,
        "depth_in_domain": True,
        "rot_deg": None,
        "dir_deg": None,
        "depth_inlier_fraction": None,
        "pairs": 0,
    }
    if cfg.pairs <= 0 or k <= 0:
        return out
    count = min(len(seq) - start, max(k + n - 1, cfg.depth_pairs * gap + 1))
    if features is None:
        features = FrameFeatures(frontend, keep=count)
    elif features.config != frontend:
        raise ValueError("features must detect with the same FrontendConfig as frontend")
    frames = [seq[start + i] for i in range(count)]
    ffs = [features(f) for f in frames]
    # each frame resized for the pose network once (not once per window holding it)
    prepare = net_inputs if net_inputs is not None else (lambda image: predictor.prepare_images(image[None])[0])
    inputs = [prepare(frames[i].image) for i in range(k + n - 1)]
    preds = [predictor.predict_poses_prepared(inputs[i : i + n]) for i in range(k)]
    rng = frontend.ransac_rng()

    rot, dirs = [], []
    for i in range(k):
        res = essential_inliers(ffs[i], ffs[i + 1], frontend, cfg.min_matches, rng)
        if res is None:
            continue
        E, mask, uva, uvb = res
        K = ffs[i].intrinsics.K
        T_geo = recover_pose(E, uva, uvb, K, mask)
        if T_geo is None or not np.all(np.isfinite(T_geo)):
            continue
        # the RANSAC hypothesis refined on its inliers (OpenCV's RANSAC does no local optimization): the
        # check then reads the network's error, not the hypothesis's (docs/experiments.md, 2026-12-24)
        T_geo = refine_relative_pose(T_geo, uva[mask], uvb[mask], K)
        T_net = preds[i][0]
        rot.append(float(np.degrees(se3.rotation_angle(se3.invert(T_net) @ T_geo))))
        dirs.append(_angle_between(T_net[:3, 3], T_geo[:3, 3]))
    if rot:
        out["rot_deg"] = float(np.median(rot))
        d = np.asarray(dirs, float)
        out["dir_deg"] = float(np.nanmedian(d)) if np.any(np.isfinite(d)) else None
        out["pairs"] = len(rot)
    # depth: back-project frame i's features with the predicted depth and localize frame i+gap
    # against them; distorted depth leaves few consistent matches, whatever its scale
    fractions, unusable = [], 0
    for i in range(0, len(ffs) - gap, max(1, gap)):
        fa = ffs[i]
        res = essential_inliers(fa, ffs[i + gap], frontend, cfg.min_matches, rng)
        if res is None or res[1].sum() < cfg.min_matches:
            continue
        _, mask, uva, uvb = res
        uva, uvb = uva[mask], uvb[mask]
        depth = sanitize_depth(
            predictor.predict_depth(frames[i].image[None])[0] if depth_of is None else depth_of(frames[i])
        )
        if not _usable(depth):  # NaN, non-positive or constant: no depth at all, which explains nothing
            unusable += 1
            fractions.append(0.0)
            continue
        z, ok = sample_depth(depth, uva, fa.intrinsics.width, fa.intrinsics.height)
        if ok.sum() < cfg.min_depth_points:
            continue
        pts = backproject_points(uva[ok], z[ok], fa.intrinsics.K)
        T, inliers = pnp_ransac(
            pts, uvb[ok], fa.intrinsics.K, threshold_px=cfg.pnp_threshold_px, iterations=cfg.pnp_iterations, rng=rng
        )
        fractions.append(0.0 if T is None else float(inliers.sum()) / float(ok.sum()))
    if fractions:
        out["depth_inlier_fraction"] = float(np.median(fractions))
    out["depth_unusable"] = unusable
    bad_rot = out["rot_deg"] is not None and out["rot_deg"] > cfg.rot_deg
    bad_dir = out["dir_deg"] is not None and out["dir_deg"] > cfg.dir_deg
    frac = out["depth_inlier_fraction"]
    bad_depth = frac is not None and frac < cfg.depth_inlier_fraction
    out["pose_in_domain"] = not (bad_rot or bad_dir)
    out["depth_in_domain"] = not bad_depth
    out["in_domain"] = not (bad_rot or bad_dir or bad_depth)
    logger.info(
        "domain check: rotation %s deg, direction %s deg, depth inliers %s over %d pairs: %s",
        out["rot_deg"],
        out["dir_deg"],
        frac,
        out["pairs"],
        "in domain" if out["in_domain"] else "out of domain",
    )
    return out
