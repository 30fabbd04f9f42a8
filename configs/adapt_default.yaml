# Test-time adaptation settings (lvo.adapt): the defaults, every key optional.
# lvo-run --adapt uses them unless told otherwise; see lvo/adapt/config.py.
steps: null          # optimizer steps (None: 500 unless seconds is set)
seconds: null        # time budget of the optimizer steps, seconds
lr: 0.002            # Adam learning rate (at the start)
lr_decay: linear     # linear: the rate falls to 0 over the step or time budget
beta1: 0.9           # Adam beta1
beta2: 0.999         # Adam beta2
batch_size: 4        # windows per step
max_windows: 256     # windows sampled across the sequence (bounds memory and reading)
eval_windows: 32     # evenly spaced windows for the photometric loss before/after
scale_max: 1.15      # scale-crop augmentation factor U(1, scale_max)
flip: true           # random horizontal flips
grad_clip: null      # gradient norm clip (None: off)
explode_factor: 5.0  # a batch's photometric loss above this multiple of the reference stops adapting
threads: null        # torch threads while adapting (None: leave as set)
height: null         # network input height to adapt (and run) at; None: the model's
width: null          # network input width, with height
loss:
  smooth_weight: 0.01           # disparity smoothness weight
  normalize_smoothness: true    # smoothness on the mean-normalised disparity
  smooth_scale_decay: 1.0       # smoothness weight factor per scale
  num_scales: 4                 # pyramid scales in the loss (1..4)
  ssim: false                   # SSIM + L1 photometric error instead of L1
  min_reprojection: false       # per-pixel minimum over the source frames
  automask: false               # leave out pixels the unwarped sources explain (static)
  edge_aware_smoothness: false  # first-order edge-aware smoothness
