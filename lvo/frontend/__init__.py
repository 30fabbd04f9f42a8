"""Front end: ORB features, the depth-aided initializer (Algorithm 1), tracking against landmarks.

No torch and no gtsam here: depth enters through a plain callable (:data:`DepthFn`).
"""

import logging

from .depth import DepthFn, call_depth, sample_depth, sanitize_depth
from .features import (
    Features,
    FrameFeatures,
    FrontendConfig,
    FrontFrame,
    OrbDetector,
    guided_match,
    hamming,
    match_descriptors,
    prepare_frame,
)
from .geometry import (
    essential_ransac,
    pnp_ransac,
    pnp_refine,
    project_world,
    recover_pose,
    refine_relative_pose,
    sampson_errors,
    triangulate,
)
from .initializer import InitAttempt, InitConfig, Initializer, InitResult
from .tracker import LocalMap, NewLandmarks, Tracker, TrackerConfig, TrackResult

logger = logging.getLogger(__name__)

__all__ = [
    "DepthFn",
    "call_depth",
    "sample_depth",
    "sanitize_depth",
    "Features",
    "FrameFeatures",
    "FrontendConfig",
    "FrontFrame",
    "OrbDetector",
    "guided_match",
    "hamming",
    "match_descriptors",
    "prepare_frame",
    "essential_ransac",
    "pnp_ransac",
    "pnp_refine",
    "project_world",
    "recover_pose",
    "refine_relative_pose",
    "sampson_errors",
    "triangulate",
    "InitAttempt",
    "InitConfig",
    "InitResult",
    "Initializer",
    "LocalMap",
    "NewLandmarks",
    "TrackResult",
    "Tracker",
    "TrackerConfig",
]
