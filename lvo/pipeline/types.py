"""What the pipeline's stages hand each other, and what it needs of its inputs.

* :class:`Mode`: how the networks take part (decided once, at the start of a run).
* :class:`FrontendResult`: one frame through the front end (an initialization, a keyframe, a frame).
* :class:`PoseEstimate`: what :meth:`lvo.pipeline.Pipeline.push` returns for a frame.
* :class:`RunResult`: what :meth:`lvo.pipeline.Pipeline.finish` returns for a sequence.
* :class:`Predictor`: the protocol of the networks; a frame source is a
  :class:`lvo.data.source.SequenceSource` (``Sequence`` here).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..data.source import SequenceSource as Sequence
from ..data.trajectory import Trajectory
from ..frontend.tracker import NewLandmarks, TrackResult
from ..geometry.camera import Intrinsics

__all__ = ["Mode", "FrontendResult", "PoseEstimate", "RunResult", "Predictor", "Sequence"]


class Mode(enum.StrEnum):
    """How the networks take part in a run.

    Each network enters where its own start-up check passed.  FULL: the depth network is in its
    domain: depth-aided initialization, depth-seeded landmarks, depth priors; the pose network's
    factors too where its poses passed (``RunResult.stats["network_poses"]``).  GEOMETRY_FIRST: the
    depth network failed its check: ORB geometry alone (the pose network's raw trajectory is still
    reported).  GEOMETRY_ONLY: no network.  RGBD: the sensor's depth in the network's
    place (a metric map), the pose network's factors where its poses passed.
    """

    FULL = "full"
    GEOMETRY_FIRST = "geometry_first"
    GEOMETRY_ONLY = "geometry_only"
    RGBD = "rgbd"


class FrameKind(enum.StrEnum):
    INIT = "init"
    KEYFRAME = "keyframe"
    FRAME = "frame"


@dataclass
class FrontendResult:
    """One frame through the front end.

    ``kind``: an initialization (the map was (re)built and this frame is its current frame), a
    keyframe or a tracked frame.  ``T_w_c``: the front end's pose of the frame (map frame).
    ``new_landmarks``: landmarks created on this frame.  ``landmark_ids``, ``uv``, ``points_w``:
    what the frame observes (the tracked landmarks, or every initial landmark).  For an
    initialization also the reference frame, the relative pose ``T_ref->cur``, how many of the new
    landmarks were matched in both views (``n_two_view``) and, for the first one, the initial
    landmarks' depths in the reference camera (``init_depths``, which set the map's unit).
    """

    kind: FrameKind
    T_w_c: np.ndarray
    intrinsics: Intrinsics
    new_landmarks: NewLandmarks
    landmark_ids: np.ndarray
    uv: np.ndarray
    points_w: np.ndarray
    ref_index: int | None = None
    T_ref_cur: np.ndarray | None = None
    n_two_view: int = 0
    init_depths: np.ndarray | None = None
    static: bool = False  # the features did not move since the previous tracked frame

    @property
    def is_keyframe(self) -> bool:
        return self.kind in (FrameKind.INIT, FrameKind.KEYFRAME)

    @classmethod
    def from_track(cls, res: TrackResult) -> FrontendResult:
        return cls(
            FrameKind.KEYFRAME if res.is_keyframe else FrameKind.FRAME,
            res.T_w_c,
            res.intrinsics,
            res.new_landmarks,
            res.landmark_ids,
            res.uv,
            res.points_w,
        )


@dataclass
class PoseEstimate:
    """The pipeline's answer to one frame.

    ``T_w``: the frame's pose (4x4, camera -> world, the world being frame 0's camera as the graph
    holds it), the optimized estimate once the graph holds the frame, else the best guess;
    ``estimated``: False when nothing but a guess was available (no map yet, or tracking lost);
    ``kind``: "held" (the start-up check holds it), "pending" (before the first map; recovered
    once it exists), "init", "keyframe", "frame" or "lost"; ``updated``: earlier frames whose poses the
    graph changed since they were last reported, ``{frame: T_w}`` (filled when the pipeline was
    made with ``report_updates=True``).
    """

    index: int
    timestamp: float
    T_w: np.ndarray
    estimated: bool
    kind: str
    updated: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass
class RunResult:
    """A run's trajectories.  ``evaluation``: how they meet the ground truth: "frames" (one reference
    pose per frame, KITTI style) or "timestamps" (association within ``max_diff`` seconds, as the
    TUM RGB-D and EuRoC benchmarks do)."""

    sequence: str
    raw: Trajectory | None  # chained network poses (None without a network)
    optimized: Trajectory
    ground_truth: Trajectory | None
    stats: dict
    evaluation: str = "frames"
    max_diff: float = 0.02
    #: where each frame's pose came from: "init", "tracked", "recovered" (localized after the fact:
    #: against the first map once it was built, against a new map after a re-initialization, or
    #: against the map when tracking resumed), "network" (network factors only) or "unestimated"
    #: (bridged at constant velocity or interpolated: no measurement reached it)
    sources: list[str] | None = None


@runtime_checkable
class Predictor(Protocol):
    """The networks as the pipeline uses them (:class:`lvo.nets.inference.NetworkPredictor`)."""

    n_frames: int

    def predict_depth(self, images: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) RGB float32 in [0, 1] -> (B, H, W) depth."""

    def predict_poses_batch(self, windows: np.ndarray) -> np.ndarray:
        """(B, n, H, W, 3) windows -> (B, n-1, 4, 4) adjacent poses ``T_i->i+1``."""

    def prepare_images(self, images: np.ndarray) -> Any:
        """(B, H, W, 3) -> per-frame pose-network inputs (resized once per frame)."""

    def predict_poses_prepared(self, window: list) -> np.ndarray:
        """n prepared frames -> (n-1, 4, 4) adjacent poses."""
