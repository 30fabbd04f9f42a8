"""lvo: gtsam factor-graph visual odometry with self-supervised learned depth and pose priors."""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("lvo")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"
