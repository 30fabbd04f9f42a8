# lvo-run settings (the built-in defaults, written out; pass another file with --config).
# Sections frontend/init/tracker/graph take the fields of lvo.frontend.FrontendConfig,
# lvo.frontend.InitConfig, lvo.frontend.TrackerConfig and lvo.graph.GraphConfig.
camera: null               # KITTI camera: 2 (colour), 0 (gray); null = 2 if present, else 0
use_network_poses: true    # pose-network windows as between factors
use_depth_priors: true     # learned depth priors on landmarks
batch_lm: false            # a batch Levenberg-Marquardt pass over the whole graph at the end
geometry_rot_sigma: 0.01   # rad: PnP relative pose between consecutive tracked frames
geometry_trans_sigma: 0.05 # m (scaled to map units): geometry alone
geometry_trans_sigma_fused: 1.0  # m: beside the networks (the PnP translation carries the map's drifting scale)
feedback_landmarks: true   # optimized landmarks go back into the tracker's map
keyframe_pose_from_graph: false  # true: the next PnP relative pose starts from the optimized keyframe
network_scale_frames: 0    # >0: rescale network translations by |t_PnP|/|t_net| measured over N frames
nominal_depth: 15.0        # m: median landmark depth of a street scene (map unit = median depth / this)
segment_frames: 100        # close the graph every N frames, continue from its last poses (0: one graph)
max_new_landmarks: 60      # landmarks entering the graph per keyframe
max_projections: 150       # reprojection factors per keyframe
landmark_prior_ratio: 1.0  # weak prior on each landmark: sigma = ratio x its depth
landmark_prior_ratio_without_depth: 100.0  # the same without depth priors (geometry first/only, or
                                           # use_depth_priors false): a regularizer only
reinit_after_failures: 3   # tracking failures in a row before Algorithm 1 re-initializes
parallax_without_depth_deg: 0.3  # triangulation parallax threshold without depth seeding (geometry first/only;
                                 # replaces tracker.triangulate_min_parallax_deg there)
frontend:
  n_features: 1000
init:
  min_matches: 100         # the paper's threshold M
tracker:
  keyframe_baseline_ratio: 0.25
  keyframe_min_inliers: 80
  keyframe_max_interval: 8
  max_landmarks: 2000
graph:
  rot_sigma: 0.01          # rad, one adjacent network prediction (x sqrt(k) for k composed steps)
  trans_sigma: 0.05        # map units
  kernel: cauchy           # robust kernel of the network factors: cauchy, huber, tukey, gemanmcclure, none
  pixel_sigma: 1.0
  depth_sigma_a: 0.05      # depth prior sigma = a + b d^2 (inflated where the network disagrees)
  depth_sigma_b: 0.003
  factorization: QR        # iSAM2; Cholesky fails on long chains
weighting:
  window: 30
  domain_check_pairs: 6
  domain_rot_deg: 2.0
  domain_dir_deg: 30.0
  domain_depth_inlier_fraction: 0.65
  depth_check_gap: 2
  depth_check_pairs: 8
