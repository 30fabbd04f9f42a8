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

The check stops reading frames as soon as its decision is settled: once more than half of the
pairs it can still compare lie on one side of a threshold, that median's side cannot change,
whatever the remaining pairs give or whether they are compared at all (:attr:`DomainCheck.decided`).
The decision is then the one the check over all its frames takes; its figures are the medians of
the pairs compared.  A pose window the network returns without a finite pose counts as infinitely
far from the geometry; a depth pair where most matches fall on depth that cannot be sampled, as
explaining none of them.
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

__all__ = ["DomainCheck", "check_frames", "network_in_domain"]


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


def _settled(above: int, below: int, remaining: int) -> bool:
    """A median's side of a threshold cannot change: ``above`` and ``below`` values on either side,
    ``remaining`` still to come (each may also be missing).  More than half of any final set on one
    side puts both middle values there."""
    return remaining <= 0 or above > below + remaining or below > above + remaining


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
    settle: bool = True,
) -> dict:
    """Compare the networks with two-view geometry on the first frames of ``seq`` (from ``start``):
    :class:`DomainCheck` over the frames it reads, until its decision is settled (``settle=False``:
    every frame it can read, so two networks' figures cover the same pairs).  Returns
    :meth:`DomainCheck.result`."""
    check = DomainCheck(predictor, frontend, cfg, depth_of=depth_of, features=features, net_inputs=net_inputs)
    for i in range(min(len(seq) - start, check.frames_needed)):
        check.add(seq[start + i])
        if settle and check.decided:
            break
    return check.result()


def check_frames(cfg: DomainConfig, n_frames: int) -> int:
    """The frames the start-up check reads at most with pose windows of ``n_frames`` (0: it is off)."""
    return 0 if cfg.pairs <= 0 else max(cfg.pairs + n_frames - 1, cfg.depth_pairs * cfg.depth_gap + 1)


class DomainCheck:
    """The start-up check a frame at a time: each pair is compared as soon as its frames are in (a
    pose pair once the network's window starting there is complete, a depth pair with its later
    frame), so a pipeline holding the first frames does the check while it waits for them rather
    than in one burst after the last.  The figures are those of the whole check at once.

    ``depth_of``: where the depth comes from (default: the depth network; the sensor's in RGB-D mode).
    ``features`` (a :class:`~lvo.frontend.features.FrameFeatures` of ``frontend``) and ``net_inputs``
    (image -> the pose network's input, :class:`lvo.pipeline.networks.NetInputs`): shared with the
    run, so the frames checked here are not detected and resized again (default: computed here);
    ``windows`` (last frame -> the adjacent poses of the pose network's window ending there, as
    :mod:`lvo.pipeline.prefetch` predicts them ahead): windows not predicted again, and those
    predicted here go in for the run.
    The pose and the depth pairs draw their RANSAC orders from two generators of the run's seed.
    """

    def __init__(
        self,
        predictor: Predictor,
        frontend: FrontendConfig,
        cfg: DomainConfig,
        depth_of: Callable[[Frame], np.ndarray] | None = None,
        features: FrameFeatures | None = None,
        net_inputs: Callable[[np.ndarray], Any] | None = None,
        windows: dict[int, np.ndarray] | None = None,
    ):
        self.windows = windows if windows is not None else {}
        self.predictor, self.frontend, self.cfg, self.depth_of = predictor, frontend, cfg, depth_of
        self.n = predictor.n_frames
        self.gap = cfg.depth_gap
        #: the frames the check reads at most (none when it is off)
        self.frames_needed = check_frames(cfg, self.n)
        if features is None:
            features = FrameFeatures(frontend, keep=max(1, self.frames_needed))
        elif features.config != frontend:
            raise ValueError("features must detect with the same FrontendConfig as frontend")
        self.features = features
        # each frame resized for the pose network once (not once per window holding it)
        self.prepare = (
            net_inputs if net_inputs is not None else (lambda image: predictor.prepare_images(image[None])[0])
        )
        self.frames: list[Frame] = []
        self.ffs: list[FrontFrame] = []
        self.inputs: list[Any] = []
        self.rng_pose = frontend.ransac_rng()
        self.rng_depth = frontend.ransac_rng(1)
        self.rot: list[float] = []
        self.dirs: list[float] = []
        self.fractions: list[float] = []
        self.unusable = 0
        self.pose_tried = 0  # pose pairs compared or skipped (too few matches, no pose)
        self.depth_tried = 0

    @property
    def decided(self) -> bool:
        """The decision can no longer change (every frame read, or the remaining pairs cannot move a
        median to the other side of its threshold): the check needs no more frames."""
        cfg = self.cfg
        if cfg.pairs <= 0 or len(self.frames) >= self.frames_needed:
            return True
        if len(self.frames) < self.n:  # not one pose window yet: result() would call it no check at all
            return False
        left = cfg.pairs - self.pose_tried
        rot = np.asarray(self.rot, float)
        a, b = int(np.sum(rot > cfg.rot_deg)), int(np.sum(rot <= cfg.rot_deg))
        d = np.asarray(self.dirs, float)
        da, db = int(np.sum(d > cfg.dir_deg)), int(np.sum(d <= cfg.dir_deg))  # NaN on neither side
        bad_pose = a > b + left or da > db + left
        pose = bad_pose or (_settled(a, b, left) and _settled(da, db, left))
        f = np.asarray(self.fractions, float)
        fa, fb = int(np.sum(f < cfg.depth_inlier_fraction)), int(np.sum(f >= cfg.depth_inlier_fraction))
        return pose and _settled(fa, fb, cfg.depth_pairs - self.depth_tried)

    def add(self, frame: Frame) -> None:
        """The next frame (past :attr:`frames_needed`, nothing is read)."""
        i = len(self.frames)
        if i >= self.frames_needed:
            return
        self.frames.append(frame)
        self.ffs.append(self.features(frame))
        if i < self.cfg.pairs + self.n - 1:
            self.inputs.append(self.prepare(frame.image))
        j = i - self.n + 1  # the pose pair whose window ends here
        if 0 <= j < self.cfg.pairs:
            self.pose_tried += 1
            self._pose_pair(j)
        if i >= self.gap and (i - self.gap) % max(1, self.gap) == 0 and self.depth_tried < self.cfg.depth_pairs:
            self.depth_tried += 1
            self._depth_pair(i - self.gap)

    def _pose_pair(self, i: int) -> None:
        """The network's pose of frames i, i+1 against their essential-matrix pose."""
        last = i + self.n - 1
        window = self.windows.get(last)
        if window is None:  # predicted here, and kept for the run's own window ending there
            window = self.windows[last] = self.predictor.predict_poses_prepared(self.inputs[i : i + self.n])
        T_net = window[0]
        if not np.all(np.isfinite(T_net)):  # no pose at all: as far from the geometry as it gets
            self.rot.append(float("inf"))
            self.dirs.append(float("nan"))
            return
        res = essential_inliers(self.ffs[i], self.ffs[i + 1], self.frontend, self.cfg.min_matches, self.rng_pose)
        if res is None:
            return
        E, mask, uva, uvb = res
        K = self.ffs[i].intrinsics.K
        T_geo = recover_pose(E, uva, uvb, K, mask)
        if T_geo is None or not np.all(np.isfinite(T_geo)):
            return
        # the RANSAC hypothesis refined on its inliers (OpenCV's RANSAC does no local optimization): the
        # check then reads the network's error, not the hypothesis's (docs/experiments.md, 2026-12-24)
        T_geo = refine_relative_pose(T_geo, uva[mask], uvb[mask], K)
        self.rot.append(float(np.degrees(se3.rotation_angle(se3.invert(T_net) @ T_geo))))
        self.dirs.append(_angle_between(T_net[:3, 3], T_geo[:3, 3]))

    def _depth_pair(self, i: int) -> None:
        """Frame i's features back-projected with the predicted depth localize frame i+gap; distorted
        depth leaves few consistent matches, whatever its scale."""
        cfg, fa = self.cfg, self.ffs[i]
        res = essential_inliers(fa, self.ffs[i + self.gap], self.frontend, cfg.min_matches, self.rng_depth)
        if res is None or res[1].sum() < cfg.min_matches:
            return
        _, mask, uva, uvb = res
        uva, uvb = uva[mask], uvb[mask]
        frame = self.frames[i]
        depth = sanitize_depth(
            self.predictor.predict_depth(frame.image[None])[0] if self.depth_of is None else self.depth_of(frame)
        )
        if not _usable(depth):  # NaN, non-positive or constant: no depth at all, which explains nothing
            self.unusable += 1
            self.fractions.append(0.0)
            return
        z, ok = sample_depth(depth, uva, fa.intrinsics.width, fa.intrinsics.height)
        if ok.sum() < cfg.min_depth_points:
            if 2 * ok.sum() < len(ok):
                # the matches are there but the depth is not: most of them fall where the map cannot
                # be sampled (per-pixel noise fails the edge test almost everywhere; a sensor's holes
                # and occlusion edges leave most corners sampled), which explains no match either
                self.unusable += 1
                self.fractions.append(0.0)
            return
        pts = backproject_points(uva[ok], z[ok], fa.intrinsics.K)
        T, inliers = pnp_ransac(
            pts,
            uvb[ok],
            fa.intrinsics.K,
            threshold_px=cfg.pnp_threshold_px,
            iterations=cfg.pnp_iterations,
            rng=self.rng_depth,
        )
        self.fractions.append(0.0 if T is None else float(inliers.sum()) / float(ok.sum()))

    def result(self) -> dict:
        """The figures and the decision over the frames added: ``{"in_domain", "pose_in_domain",
        "depth_in_domain", "rot_deg", "dir_deg", "depth_inlier_fraction", "pairs", "frames",
        "depth_unusable"}`` (``frames``: the frames read)
        (with fewer frames than one pose window, no check: in domain)."""
        cfg = self.cfg
        out: dict[str, Any] = {
            "in_domain": True,
            "pose_in_domain": True,
            "depth_in_domain": True,
            "rot_deg": None,
            "dir_deg": None,
            "depth_inlier_fraction": None,
            "pairs": 0,
            "frames": len(self.frames),
        }
        if cfg.pairs <= 0 or len(self.frames) < self.n:
            return out
        if self.rot:
            out["rot_deg"] = float(np.median(self.rot))
            d = np.asarray(self.dirs, float)
            out["dir_deg"] = float(np.nanmedian(d)) if np.any(np.isfinite(d)) else None
            out["pairs"] = len(self.rot)
        if self.fractions:
            out["depth_inlier_fraction"] = float(np.median(self.fractions))
        out["depth_unusable"] = self.unusable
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
