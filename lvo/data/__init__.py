"""Data: one input layer over every camera layout, the synthetic world, windows, trajectory files.

:func:`lvo.data.source.open_input` opens KITTI odometry and raw, TUM RGB-D, EuRoC MAV, ROS 1/2
bags, image folders and video files as one :class:`lvo.data.source.SequenceSource`; camera
files are read by :mod:`lvo.data.calibration`.
"""

import logging

logger = logging.getLogger(__name__)
