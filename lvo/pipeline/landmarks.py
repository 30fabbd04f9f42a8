"""Landmark admission: the reprojection factors and depth priors of one keyframe.

A landmark enters the graph once two keyframes have seen it (its first sighting is remembered
until then): its world point, both projections, the learned depth prior at its first keyframe
(the network's depth at that pixel) and a weak prior on the point (sigma ``prior_ratio`` x its
depth, ``prior_ratio_without_depth`` without depth priors: anchored at the tracker's
triangulations the point priors would otherwise hold the graph to the tracker's drifting scale)
that keeps nearly degenerate points from making the system indeterminate.  Later keyframes add
their projections.  At most ``max_new`` landmarks enter and ``max_projections`` projections are
added per keyframe, best-spread first, so iSAM2's work per keyframe stays bounded.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from ..frontend.depth import sample_depth
from ..geometry import se3
from ..graph.smoother import KeyframeGraph
from .config import LandmarkConfig
from .types import FrameKind, FrontendResult
from .weighting import Weighting

logger = logging.getLogger(__name__)

__all__ = ["LandmarkAdmission", "spread_order"]


def spread_order(uv: np.ndarray, width: int, height: int, cells=(4, 8)) -> np.ndarray:
    """Indices of ``uv`` ordered so that consecutive picks cover the image grid (round robin)."""
    if len(uv) == 0:
        return np.zeros(0, np.int64)
    r = np.clip((uv[:, 1] / max(height, 1) * cells[0]).astype(int), 0, cells[0] - 1)
    c = np.clip((uv[:, 0] / max(width, 1) * cells[1]).astype(int), 0, cells[1] - 1)
    cell = r * cells[1] + c
    rank = np.zeros(len(uv), np.int64)
    for k in np.unique(cell):
        idx = np.flatnonzero(cell == k)
        rank[idx] = np.arange(len(idx))
    return np.lexsort((cell, rank))


class LandmarkAdmission:
    """Which of a keyframe's observations and new landmarks enter the graph, and with which priors."""

    def __init__(
        self, cfg: LandmarkConfig, weighting: Weighting, depth_priors: bool, pose_of: Callable[[int], np.ndarray]
    ):
        self.cfg, self.weighting, self.depth_priors, self.pose_of = cfg, weighting, depth_priors, pose_of
        self.first_seen: dict[int, tuple] = {}  # landmark -> (keyframe, uv, network depth) until a 2nd view
        self._world_to_cam: dict[int, np.ndarray] = {}

    def keep_first_seen_at(self, frames: set[int]) -> None:
        """A new graph segment holds only ``frames``: forget first sightings elsewhere."""
        self.first_seen = {lid: v for lid, v in self.first_seen.items() if v[0] in frames}

    def add_keyframe(self, g: KeyframeGraph, t: int, res: FrontendResult, depth_map: np.ndarray | None) -> None:
        """The factors of keyframe ``t`` (``depth_map``: the network's depth of its image, or None)."""
        nl = res.new_landmarks
        intr, T_w_c = res.intrinsics, res.T_w_c
        ids, uvs, pts = res.landmark_ids, res.uv, res.points_w
        Tc = se3.invert(T_w_c)
        z_net, ok_net = (
            sample_depth(depth_map, uvs, intr.width, intr.height)
            if depth_map is not None
            else (np.zeros(len(ids)), np.zeros(len(ids), bool))
        )
        order = spread_order(uvs, intr.width, intr.height)
        n_proj = n_new = 0
        self._world_to_cam = {}  # node -> T_c_w: no estimate moves before the next graph update
        for j in order:
            lid = int(ids[j])
            if g.has_landmark(lid):
                if n_proj < self.cfg.max_projections and g.add_projection(t, lid, uvs[j]) is not None:
                    n_proj += 1
                    if ok_net[j]:
                        z_map = (Tc[:3, :3] @ pts[j] + Tc[:3, 3])[2]
                        if z_map > 0:
                            self.weighting.observe_depth(z_map, z_net[j])
                continue
            first = self.first_seen.get(lid)
            if first is None:  # tracked but never in the graph (a new segment, or over the cap)
                self.first_seen[lid] = (t, uvs[j], float(z_net[j]) if ok_net[j] else None)
                continue
            if first[0] == t:
                continue
            if n_new >= self.cfg.max_new:
                continue
            if self._add_landmark(g, lid, pts[j], [first[:2], (t, uvs[j])], first[2]):
                n_new += 1
                n_proj += 1
            self.first_seen.pop(lid, None)
        # landmarks created here: remember the first sighting (with the network's depth there)
        if len(nl):
            z_new, ok_new = (
                sample_depth(depth_map, nl.uv, intr.width, intr.height)
                if depth_map is not None
                else (np.zeros(len(nl)), np.zeros(len(nl), bool))
            )
            in_graph = {f: g.has_node(f) for f in nl.other_views()}
            n_both = res.n_two_view if res.kind is FrameKind.INIT else 0
            prev_frames = nl.frames_before()
            for j, lid in enumerate(nl.ids):
                d = float(z_new[j]) if ok_new[j] else None
                prev = int(prev_frames[j])
                two_view = in_graph.get(prev, False) and prev != t and (j < n_both or nl.source[j] == "triangulated")
                if two_view and n_new < self.cfg.max_new:
                    if self._add_landmark(
                        g, int(lid), nl.points_w[j], [(prev, nl.prev_uv[j]), (t, nl.uv[j])], None, depth_at=(t, d)
                    ):
                        n_new += 1
                        continue
                self.first_seen[int(lid)] = (t, nl.uv[j], d)
        # forget first sightings that no later keyframe confirmed
        if len(self.first_seen) > 20000:
            old = sorted(self.first_seen.items(), key=lambda kv: kv[1][0])[: len(self.first_seen) - 10000]
            for lid, _ in old:
                self.first_seen.pop(lid, None)

    def _add_landmark(self, g: KeyframeGraph, lid: int, p_w, observations, depth_first, depth_at=None) -> bool:
        if not g.add_landmark(lid, p_w):
            return False
        n_ok = sum(g.add_projection(node, lid, uv) is not None for node, uv in observations)
        if n_ok == 0:
            return False
        if self.depth_priors:
            node, d = (observations[0][0], depth_first) if depth_at is None else depth_at
            if d is not None and d > 0:
                g.add_depth_prior(node, lid, d, self.weighting.depth_sigma(d))
        node = observations[0][0]
        T_c_w = self._world_to_cam.get(node)
        if T_c_w is None:
            T_c_w = self._world_to_cam[node] = se3.invert(self.pose_of(node))
        z = (T_c_w[:3, :3] @ np.asarray(p_w) + T_c_w[:3, 3])[2]
        ratio = self.cfg.prior_ratio if self.depth_priors else self.cfg.prior_ratio_without_depth
        g.add_point_prior(lid, p_w, max(ratio * abs(z), 1e-3))
        return True
