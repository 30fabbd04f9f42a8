"""The run config: one typed schema for every section, defaults defined once, ranges checked in one place.

``RunConfig`` nests the front end's, the initializer's, the tracker's and the graph's own configs
beside the pipeline's sections; every field carries its type, default, range and meaning
(:mod:`lvo.config`).  ``configs/run_default.yaml`` is generated from these defaults
(``lvo-run --print-config > configs/run_default.yaml``) and a test checks that it still is.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..config import Annotated, Check, at_least, doc, fraction, load_config, positive, to_yaml, validate
from ..frontend.features import FrontendConfig
from ..frontend.initializer import InitConfig
from ..frontend.tracker import TrackerConfig
from ..graph.smoother import GraphConfig

logger = logging.getLogger(__name__)

__all__ = [
    "TrackingConfig",
    "FusionConfig",
    "LandmarkConfig",
    "WeightingConfig",
    "DomainConfig",
    "RunConfig",
    "load_run_config",
    "config_yaml",
    "default_yaml",
]


@dataclass(frozen=True)
class TrackingConfig:
    """How the pipeline drives the front end (:mod:`lvo.pipeline.frontend`)."""

    reinit_after_failures: Annotated[
        int, at_least(1, "tracking failures in a row before Algorithm 1 re-initializes")
    ] = 3
    nominal_depth: Annotated[
        float,
        positive(
            "m: median landmark depth of a street scene; translation sigmas "
            "are scaled by median initial depth / this (the map unit)"
        ),
    ] = 15.0
    parallax_without_depth_deg: Annotated[
        float,
        at_least(
            0,
            "triangulation parallax without depth seeding "
            "(geometry first/only), replacing "
            "tracker.triangulate_min_parallax_deg",
        ),
    ] = 0.3
    flow_without_depth: Annotated[
        bool,
        doc(
            "without depth seeding (geometry first/only) the landmarks descriptor matching misses are "
            "followed by optical flow (tracker.flow; with depth, tracker.flow as configured)"
        ),
    ] = True
    recover_frames: Annotated[
        int,
        at_least(
            0,
            "frames before the first initialization kept to be localized against its map "
            "(every frame gets a pose; older ones are bridged and flagged); 0: off",
        ),
    ] = 100


@dataclass(frozen=True)
class FusionConfig:
    """What goes into the graph beside the networks (:mod:`lvo.pipeline.run`)."""

    use_network_poses: Annotated[bool, doc("pose-network windows as between factors")] = True
    use_depth_priors: Annotated[bool, doc("learned depth priors on landmarks")] = True
    network_scale_frames: Annotated[
        int,
        at_least(
            0,
            ">0: rescale network translations by |t_PnP|/|t_net| measured over N frames (0: trust the joint training)",
        ),
    ] = 0
    feedback_landmarks: Annotated[bool, doc("optimized landmarks go back into the tracker's map")] = True
    rotation_gain: Annotated[
        bool,
        doc(
            "the final trajectory's rotation gain measured against the two-view rotations of frame pairs "
            "rotation_gain_gap apart and taken out where significant (lvo.pipeline.rotation_gain)"
        ),
    ] = True
    rotation_gain_gap: Annotated[int, at_least(1, "frames between the two views of the rotation-gain pairs")] = 2
    network_detail_frames: Annotated[
        int,
        at_least(
            0,
            "where the pose network passed its check: the optimized translations keep their moving average "
            "over 2N+1 frames, their detail fused with the network's band by band (lvo.pipeline.detail); "
            "0: the graph's as they are",
        ),
    ] = 32
    network_rotations: Annotated[
        Literal["pairs", "windows"],
        doc(
            "pairs: each frame pair's rotation enters the graph once, the chordal mean of the overlapping "
            "windows' predictions of it with a sigma grown by their spread (network_spread_gain), the "
            "window factors carrying the network's translations only; windows: every window's adjacent and "
            "composed factors carry its rotations too (each pair's rotation then counted up to n-1 times over)"
        ),
    ] = "pairs"
    network_spread_gain: Annotated[
        float,
        at_least(
            0.0,
            "pairs: a pair's rotation sigma is sqrt(floor^2 + (gain x spread)^2), the spread the rms angle of "
            "the overlapping predictions about their mean, the floor the network's measured rotation noise",
        ),
    ] = 2.0
    keyframe_pose_from_graph: Annotated[bool, doc("the next PnP relative pose starts from the optimized keyframe")] = (
        False
    )
    geometry_rot_sigma: Annotated[float, positive("rad: PnP relative pose between consecutive tracked frames")] = 0.01
    geometry_trans_sigma: Annotated[float, positive("m (map units): the same, geometry alone")] = 0.05
    geometry_trans_sigma_fused: Annotated[
        float,
        positive(
            "m: the same beside the networks (the PnP translation carries the map's drifting scale), divided "
            "by the network's rotation disagreement beyond graph.rot_sigma, at least geometry_trans_sigma"
        ),
    ] = 1.0
    bridge_rot_sigma: Annotated[
        float,
        positive(
            "rad: constant-velocity bridge over lost frames until its disagreement with PnP is measured "
            "(then the network's base sigmas times that disagreement, as the network's own)"
        ),
    ] = 0.2
    bridge_trans_sigma: Annotated[float, positive("m: the same")] = 2.0


@dataclass(frozen=True)
class LandmarkConfig:
    """Which landmarks and projections enter the graph at a keyframe (:mod:`lvo.pipeline.landmarks`)."""

    max_new: Annotated[int, at_least(0, "landmarks entering the graph per keyframe")] = 60
    max_projections: Annotated[int, at_least(0, "reprojection factors per keyframe")] = 150
    prior_ratio: Annotated[float, positive("weak point prior on each landmark: sigma = ratio x its depth")] = 1.0
    prior_ratio_without_depth: Annotated[float, positive("the same without depth priors: a regularizer only")] = 100.0


@dataclass(frozen=True)
class WeightingConfig:
    """Network priors weighted by their agreement with the geometry (:mod:`lvo.pipeline.weighting`)."""

    window: Annotated[int, at_least(1, "frames in the running medians of disagreement")] = 30
    min_samples: Annotated[int, at_least(1, "disagreements before the multiplier departs from 1")] = 5
    max_multiplier: Annotated[float, Check(ge=1, doc="largest sigma multiplier")] = 1000.0
    depth_min_samples: Annotated[int, at_least(1, "depth disagreements before depth sigmas are inflated")] = 20
    noise: Annotated[
        Literal["measured", "agreement"],
        doc(
            "agreement: configured sigmas, the network's loosened by its disagreement with PnP; "
            "measured: each source's measured noise as its sigmas (see docs/experiments.md)"
        ),
    ] = "agreement"
    noise_window: Annotated[int, at_least(3, "frame pairs the measured noise is taken over")] = 60


@dataclass(frozen=True)
class DomainConfig:
    """The start-up check of the networks against two-view geometry (:mod:`lvo.pipeline.domain`)."""

    pairs: Annotated[int, at_least(0, "frame pairs whose network pose is compared (0: no check)")] = 6
    rot_deg: Annotated[float, positive("median rotation disagreement above this: out of domain, deg")] = 2.0
    dir_deg: Annotated[float, positive("median translation-direction disagreement above this, deg")] = 30.0
    depth_inlier_fraction: Annotated[
        float, fraction("PnP-consistent fraction of depth-seeded matches below this: out of domain")
    ] = 0.65
    depth_gap: Annotated[int, at_least(1, "frames between the two views of the depth check")] = 2
    depth_pairs: Annotated[int, at_least(0, "view pairs of the depth check (0: no depth check)")] = 8
    min_matches: Annotated[int, at_least(8, "matches a view pair needs to be compared")] = 30
    min_depth_points: Annotated[int, at_least(6, "depth-seeded points a depth pair needs")] = 20
    pnp_threshold_px: Annotated[float, positive("PnP inlier threshold of the depth check, px")] = 2.0
    pnp_iterations: Annotated[int, at_least(1, "PnP RANSAC iterations of the depth check")] = 200


@dataclass(frozen=True)
class RunConfig:
    """Settings of a run (YAML: ``configs/run_default.yaml``; every section optional)."""

    camera: Annotated[
        int | None, Check(ge=0, le=3, doc="KITTI camera: 2 (colour), 0 (gray); null: 2 if present, else 0")
    ] = None
    batch_lm: Annotated[bool, doc("a batch Levenberg-Marquardt pass over the last graph segment at the end")] = False
    prefetch: Annotated[
        bool, doc("prepare the next frame on a second core (lvo.pipeline.prefetch); false: the run keeps to one")
    ] = True
    prefetch_frames: Annotated[
        int,
        at_least(1, "frames lvo-run prepares ahead at most (it keeps on while the run replays the held frames)"),
    ] = 8
    frontend: Annotated[FrontendConfig, doc("ORB detection and matching (lvo.frontend.FrontendConfig)")] = field(
        default_factory=FrontendConfig
    )
    init: Annotated[InitConfig, doc("Algorithm 1 (lvo.frontend.InitConfig)")] = field(default_factory=InitConfig)
    tracker: Annotated[TrackerConfig, doc("tracking and keyframes (lvo.frontend.TrackerConfig)")] = field(
        default_factory=TrackerConfig
    )
    graph: Annotated[GraphConfig, doc("the keyframe graph (lvo.graph.GraphConfig)")] = field(
        default_factory=GraphConfig
    )
    tracking: Annotated[TrackingConfig, doc("the pipeline's use of the front end")] = field(
        default_factory=TrackingConfig
    )
    fusion: Annotated[FusionConfig, doc("the factors beside the networks")] = field(default_factory=FusionConfig)
    landmarks: Annotated[LandmarkConfig, doc("landmark admission per keyframe")] = field(default_factory=LandmarkConfig)
    weighting: Annotated[WeightingConfig, doc("weighting by agreement")] = field(default_factory=WeightingConfig)
    domain: Annotated[DomainConfig, doc("the start-up domain check")] = field(default_factory=DomainConfig)


HEADER = """lvo-run settings: the built-in defaults, written by `lvo-run --print-config`.
Pass another file with --config; every key is optional, unknown keys and out-of-range values are refused."""


def load_run_config(path: str | Path | None = None) -> RunConfig:
    """The run config from YAML (unknown keys, wrong types and out-of-range values refused), or the defaults."""
    if path is None:
        cfg = RunConfig()
        validate(cfg, "defaults")
        return cfg
    return load_config(path, RunConfig)


def config_yaml(cfg: RunConfig) -> str:
    """A run config as YAML, each field's meaning as a comment."""
    return to_yaml(cfg, HEADER)


def default_yaml() -> str:
    """The text of ``configs/run_default.yaml``."""
    return config_yaml(RunConfig())
