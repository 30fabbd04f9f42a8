# The paper's setting (Geng et al., Section 3) with a 3-frame window on KITTI raw.
# Frame lists: python tools/prepare_kitti_raw.py RAW_ROOT  (writes RAW_ROOT/lvo_lists/{train,val}.txt,
# excluding the 28 Eigen test scenes and static frames).  Train:  lvo-train --config configs/kitti_3frame.yaml --data RAW_ROOT
name: kitti_3frame
seed: 8964
data:
  kind: kitti_raw
  train_list: lvo_lists/train.txt
  val_list: lvo_lists/val.txt
  height: 128
  width: 416
  scale_max: 1.15
  flip: true
  cache: false
  workers: 4
model:
  n_frames: 3
  target: first          # the paper; "centre" is SfMLearner's choice
  depth_width: 1.0       # DispNet, 31.6 M parameters
  pose_width: 1.0
  direct: false
loss:
  smooth_weight: 0.5     # lambda
  smooth_scale_decay: 1.0
  num_scales: 4
  ssim: false            # monodepth2 refinements, all off in the paper's configs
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
  loss_windows: 64
