"""The run-time pipeline, one module per job.

* :mod:`~lvo.pipeline.run`: :class:`Pipeline` (``push(frame) -> PoseEstimate``, ``finish() ->
  RunResult``), :func:`run_sequence` (a loop over it) and the inputs of ``lvo-run``;
* :mod:`~lvo.pipeline.config`: :class:`RunConfig`, the one typed run config;
* :mod:`~lvo.pipeline.types`: the typed results the stages hand on, and the protocols of the
  networks and of a frame source;
* the stages: :mod:`~lvo.pipeline.networks`, :mod:`~lvo.pipeline.domain` (the start-up check),
  :mod:`~lvo.pipeline.frontend`, :mod:`~lvo.pipeline.weighting`, :mod:`~lvo.pipeline.landmarks`.
"""

from .config import RunConfig, config_yaml, default_yaml, load_run_config
from .run import (
    DEMO_FRAMES,
    DEMO_SEQUENCE,
    Pipeline,
    load_predictor,
    open_sequence,
    peak_memory_mb,
    render_demo_sequence,
    run_sequence,
)
from .types import FrontendResult, Mode, PoseEstimate, Predictor, RunResult, Sequence

__all__ = [
    "RunConfig",
    "config_yaml",
    "default_yaml",
    "load_run_config",
    "DEMO_FRAMES",
    "DEMO_SEQUENCE",
    "Pipeline",
    "load_predictor",
    "open_sequence",
    "peak_memory_mb",
    "render_demo_sequence",
    "run_sequence",
    "FrontendResult",
    "Mode",
    "PoseEstimate",
    "Predictor",
    "RunResult",
    "Sequence",
]
