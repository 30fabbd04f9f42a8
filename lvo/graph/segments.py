"""A run's graph as a sequence of segments: bounded memory and iSAM2 time on long sequences.

Every ``segment_frames`` frames (``GraphConfig.segment_frames``; 0: one graph for the whole run)
the live :class:`~lvo.graph.smoother.KeyframeGraph` is closed: the poses of its committed nodes
become final, and a new graph continues from its last ``overlap`` nodes (the pose window's reach),
held by tight priors at their estimates, so the next windows and keyframes attach to them.
"""

from __future__ import annotations

import logging

import numpy as np

from lvo.graph.smoother import GraphConfig, KeyframeGraph

logger = logging.getLogger(__name__)

__all__ = ["SegmentedGraph"]


class SegmentedGraph:
    """The live graph segment (:attr:`current`) and the final poses of the closed ones."""

    def __init__(self, config: GraphConfig, overlap: int):
        self.config = config
        self.overlap = max(int(overlap), 2)
        self.current = KeyframeGraph(config)
        self.start = 0  # first frame of the live segment
        self.closed: dict[int, np.ndarray] = {}  # frame -> pose from segments already closed
        self._closed_stats: list[dict] = []

    def pose_of(self, node_id: int) -> np.ndarray | None:
        """The latest estimate of a node: from the live graph, else from a closed segment, else None."""
        if self.current.has_node(node_id):
            return self.current.pose(node_id)
        return self.closed.get(node_id)

    def maybe_close(self, t: int) -> set[int] | None:
        """Close the live segment after ``segment_frames`` frames once frame ``t`` is committed.

        Returns the nodes carried into the new segment, or None when the segment stays open."""
        seg = self.config.segment_frames
        if seg <= 0 or t - self.start < seg:
            return None
        g = self.current
        ids = g.node_ids()
        committed = [i for i in ids if g.is_committed(i)]
        if len(committed) < 2 or not g.is_committed(t):
            return None
        for i, T in zip(ids, g.poses()):
            if g.is_committed(i):
                self.closed[i] = T
        self._closed_stats.append(g.stats())
        keep = [i for i in range(max(0, t - self.overlap + 1), t + 1) if i in self.closed]
        new = KeyframeGraph(self.config, calibration=g.calibration)
        for i in keep:
            new.add_node(i, self.closed[i], prior=True)
        self.current = new
        self.start = t
        logger.debug("graph: segment closed at frame %d (%d nodes final)", t, len(self.closed))
        return set(keep)

    def final_poses(self, batch_lm: bool = False) -> dict[int, np.ndarray]:
        """``{frame: T_w}`` of every committed node; ``batch_lm``: a Levenberg-Marquardt pass over
        the live segment first (the closed ones are final)."""
        g = self.current
        poses = g.optimize_batch() if batch_lm else g.poses()
        final = dict(self.closed)
        for i, T in zip(g.node_ids(), poses):
            if g.is_committed(i):
                final[i] = T
        return final

    def stats(self) -> dict:
        """Totals over all segments: landmarks, rejected factors, failed updates, segments."""
        seg = self._closed_stats + [self.current.stats()]
        return {
            "landmarks": sum(st["landmarks"] for st in seg),
            "rejected_total": sum(st["rejected_total"] for st in seg),
            "failed_updates": sum(st["failed_updates"] for st in seg),
            "qr_switches": sum(st["qr_switches"] for st in seg),
            "segments": len(seg),
        }
