# The paper's setting with a 5-frame window, for pose: KITTI odometry sequences 00-08 (never 09/10,
# which are the test sequences; raw drives 2011_09_30_drive_0033/0034 are the same data).
# Train:  lvo-train --config configs/kitti_5frame.yaml --data ODOMETRY_ROOT   (sequences/, poses/)
name: kitti_5frame
seed: 8964
data:
  kind: kitti_odometry
  sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08"]
  camera: 2
  height: 128
  width: 416
  holdout_fraction: 0.05   # the last 5 % of each sequence: validation (snippet ATE against its poses)
  scale_max: 1.15
  flip: true
  cache: false
  workers: 4
model:
  n_frames: 5
  target: first
  depth_width: 1.0
  pose_width: 1.0
  direct: false
loss:
  smooth_weight: 0.5
  smooth_scale_decay: 1.0
  num_scales: 4
  ssim: false
  min_reprojection: false
  automask: false
  edge_aware_smoothness: false
optim:
  lr: 2.0e-4
  beta1: 0.9
  batch_size: 4
  max_steps: 200000
train:
  log_every: 50
  checkpoint_every: 2000
  consistency_every: 1000
validation:
  every: 5000
  snippets: 200
  loss_windows: 64
