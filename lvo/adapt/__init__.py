"""Test-time adaptation: the depth and pose networks learn the user's camera and scene from the
very video being processed (self-supervised: no labels).

* :func:`adapt` / :func:`save_adapted` (:mod:`lvo.adapt.offline`): a pre-pass over the sequence.
* :class:`OnlineAdapter` (:mod:`lvo.adapt.online`): keeps adapting on a rolling buffer of recent
  windows while the run goes on, swapping the weights the run's predictor uses.
* :func:`raw_chain` (:mod:`lvo.adapt.raw`): the pose network's raw trajectory over a sequence,
  chained as the pipeline chains it, for before/after figures.
"""

import logging

from .bank import WindowBank, sample_starts
from .config import DEFAULT_STEPS, AdaptConfig, AdaptLoss, adapt_config, load_adapt_config
from .offline import RECORD_KEY, AdaptResult, adapt, adaptation_record, save_adapted
from .online import OnlineAdapter
from .raw import raw_chain

logger = logging.getLogger(__name__)

__all__ = [
    "AdaptConfig",
    "AdaptLoss",
    "AdaptResult",
    "DEFAULT_STEPS",
    "OnlineAdapter",
    "RECORD_KEY",
    "WindowBank",
    "adapt",
    "adapt_config",
    "adaptation_record",
    "load_adapt_config",
    "raw_chain",
    "sample_starts",
    "save_adapted",
]
