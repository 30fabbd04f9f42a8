# Slim networks on lvo's synthetic street world, sized for a 2-core CPU (the shipped demo model).
# Data: synthetic sequences 00-08 in KITTI odometry layout, e.g.
#   lvo-synth DATA --sequences 00-08 --frames 600 --height 128 --width 416 --seed 0
#   lvo-train --config configs/synthetic_cpu.yaml --data DATA
# or all of it (render, train, evaluate on 09/10, ship lvo/models/demo.pt): python tools/make_demo_model.py
name: synthetic_cpu
seed: 0
data:
  kind: kitti_odometry
  sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08"]
  height: 64               # the networks' input; frames are rendered at 128x416 and resized
  width: 208
  holdout_fraction: 0.1    # the last 10 % of each sequence: validation frames (depth metrics, snippet ATE)
  scale_max: 1.15
  flip: true
  cache: true              # frames are small: keep them in memory
  workers: 2
model:
  n_frames: 5
  target: centre           # the paper warps into the first frame; the centre loses fewer pixels out of view
  depth_width: 0.25
  pose_width: 0.25
  direct: false
loss:
  # The paper's lambda = 0.5 on the raw disparity keeps the slim nets' depth flat for thousands of
  # steps (measured); on the mean-normalised disparity a weight of 0.01 learns depth quickly.
  smooth_weight: 0.01
  normalize_smoothness: true
  smooth_scale_decay: 1.0
  num_scales: 4
  ssim: false
  min_reprojection: false
  automask: false
  edge_aware_smoothness: false
optim:
  lr: 1.0e-3
  beta1: 0.9
  batch_size: 4
  max_steps: 10000
  lr_decay_steps: [8000]
  lr_decay_factor: 0.2
train:
  log_every: 25
  checkpoint_every: 250
  consistency_every: 250
  threads: 1               # the machine is shared: one thread per process beats two contending ones
validation:
  every: 1000
  depth_frames: 36
  snippets: 36
  loss_windows: 0
