"""Data: KITTI odometry and raw readers, TUM RGB-D, the synthetic world, trajectory files."""
