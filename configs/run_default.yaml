# lvo-run settings: the built-in defaults, written by `lvo-run --print-config`.
# Pass another file with --config; every key is optional, unknown keys and out-of-range values are refused.
camera: null        # KITTI camera: 2 (colour), 0 (gray); null: 2 if present, else 0
batch_lm: false     # a batch Levenberg-Marquardt pass over the last graph segment at the end
prefetch: true      # prepare the next frame on a second core (lvo.pipeline.prefetch); false: the run keeps to one
prefetch_frames: 8  # frames lvo-run prepares ahead at most (it keeps on while the run replays the held frames)
frontend:  # ORB detection and matching (lvo.frontend.FrontendConfig)
  size: null                 # (height, width) of the front end; null: each frame's own
  n_features: 1000           # target keypoints per frame, spread over the grid
  grid: [4, 8]               # (rows, cols) of detection buckets
  fast_threshold: 20         # FAST threshold
  min_fast_threshold: 7      # FAST threshold of the refill of short buckets
  n_levels: 4                # ORB pyramid levels
  scale_factor: 1.2          # ORB pyramid scale step
  patch_size: 31             # ORB patch (and the keypoint-free border), px
  ratio: 0.8                 # Lowe ratio of global matching
  max_hamming: 64            # largest Hamming distance of global matching
  cross_check: true          # global matching keeps only mutual best matches
  guided_ratio: 0.9          # Lowe ratio of projection-guided matching
  guided_max_hamming: 80     # largest Hamming distance, guided
  guided_radius: 0.02        # guided search radius: px, or a fraction of the width if < 1
  guided_max_candidates: 32  # nearest keypoints examined per projected landmark
  ransac_seed: 0             # 0: OpenCV's fixed RANSAC sampling; k: matches shuffled with seed k first (run-to-run spread)
init:  # Algorithm 1 (lvo.frontend.InitConfig)
  min_matches: 100                   # the paper's M: verified matches an initialization needs
  min_ref_features: null             # keypoints of a reference frame (null: M)
  essential_threshold_px: 1.5        # essential-matrix RANSAC threshold, px
  reproj_threshold_px: 2.0           # largest reprojection error of a triangulated point, px
  pnp_threshold_px: 2.5              # PnP RANSAC inlier threshold, px
  min_parallax_deg: 1.0              # parallax the rank-th point must reach, deg
  parallax_rank: 50                  # rank of the parallax test
  min_triangulated: 50               # triangulated points at least (ORB-SLAM's 50)
  min_good_fraction: 0.9             # triangulated fraction of the matches at least
  triangulate_min_parallax_deg: 5.0  # depth-aided: triangulate instead of depth-seeding from this parallax, deg
  reset_reference: true              # replace the reference after an attempt with too few matches
  depth_edge_tolerance: 0.1          # depth sampling edge tolerance (null: off)
  pnp_iterations: 300                # PnP RANSAC iterations
  min_flow_px: 1.0                   # median match displacement below this is no motion, px
tracker:  # tracking and keyframes (lvo.frontend.TrackerConfig)
  min_inliers: 30                    # PnP inliers of a tracked frame at least
  pnp_threshold_px: 2.5              # PnP inlier threshold, px
  pnp_iterations: 200                # PnP RANSAC iterations
  keyframe_min_tracked_ratio: 0.6    # keyframe when fewer of the last keyframe's landmarks are tracked
  keyframe_min_inliers: 80           # keyframe below this many tracked inliers
  keyframe_baseline_ratio: 0.25      # keyframe when the baseline reaches this fraction of the median landmark depth
  keyframe_rotation_deg: 10.0        # keyframe after this much rotation, deg
  keyframe_max_interval: 8           # frames between keyframes at most
  new_landmarks: auto                # new landmarks: auto (both with depth, else triangulate), depth, triangulate, both
  triangulate_keyframes: 1           # earlier keyframes a new keyframe's unmatched features are triangulated against
  triangulate_min_parallax_deg: 1.0  # parallax a triangulated landmark needs, deg (beside depth)
  reproj_threshold_px: 2.0           # largest reprojection error of a new landmark, px
  epipolar_threshold_px: 2.0         # epipolar gate of new-landmark matches, px
  depth_scale_min_samples: 10        # samples before the map-to-depth scale is used
  metric_depth: false                # the depth is the map's unit (sensor depth): depth-seeded landmarks are not rescaled
  depth_edge_tolerance: 0.1          # depth sampling edge tolerance (null: off)
  max_landmarks: 2000                # landmarks kept in the tracker's map
  cull_after_frames: 30              # frames before an unproductive landmark is culled
  cull_min_found_ratio: 0.25         # found/visible ratio a landmark keeps at least
  refresh_descriptors: true          # a tracked landmark takes the descriptor of its latest inlier match
  flow: false                        # landmarks the descriptor matching missed followed from the previous frame by optical flow
  flow_fb_px: 0.5                    # forward-backward disagreement a followed landmark keeps under, px
  keyframe_counts_followed: false    # the keyframe policy counts the landmarks followed by flow as tracked (fewer keyframes: faster, rougher); false: only those matched to a keypoint
graph:  # the keyframe graph (lvo.graph.GraphConfig)
  rot_sigma: 0.01                  # rad, one adjacent network prediction (x sqrt(k) over k steps)
  trans_sigma: 0.05                # m, one adjacent network prediction
  sigma_growth: sqrt               # sigma of a pose composed over k steps: x sqrt(k), x k, or constant
  kernel: cauchy                   # robust kernel of the network between factors
  kernel_param: null               # its parameter (null: lvo.graph.noise's default)
  prior_rot_sigma: 0.0001          # rad, prior on the first node
  prior_trans_sigma: 0.0001        # m, prior on the first node
  pixel_sigma: 1.0                 # px, reprojection factors
  projection_kernel: huber         # robust kernel of the reprojection factors
  projection_kernel_param: null    # its parameter (null: default)
  depth_sigma_a: 0.05              # m, depth prior sigma = a + b d^2
  depth_sigma_b: 0.003             # 1/m, depth prior sigma = a + b d^2
  depth_kernel: huber              # robust kernel of the depth priors
  depth_kernel_param: null         # its parameter (null: default)
  relinearize_threshold: 0.1       # iSAM2 relinearization threshold (landmarks, pose translations; map units)
  relinearize_rot_threshold: null  # rad: a pose whose rotation moved more than this is relinearized (null: rot_sigma, so the robust weights of the between factors are taken within a sigma of the estimate)
  relinearize_skip: 10             # iSAM2 relinearizes every N updates
  factorization: auto              # iSAM2 factorization; auto: Cholesky, QR from the first indeterminate system on
  batch_max_iterations: 100        # Levenberg-Marquardt iterations of --batch-lm
  batch_ordering: COLAMD           # Levenberg-Marquardt ordering
  orthonormal_tol: 1.0e-06         # |R^T R - I| above this: re-orthonormalized
  orthonormal_reject: 0.01         # |R^T R - I| above this: rejected
  min_pose_projections: 3          # projections to known landmarks that determine a pose
  min_landmark_projections: 2      # projections that determine a landmark
  segment_frames: 100              # close the graph every N frames and continue from its last poses (0: one graph)
tracking:  # the pipeline's use of the front end
  reinit_after_failures: 3         # tracking failures in a row before Algorithm 1 re-initializes
  nominal_depth: 15.0              # m: median landmark depth of a street scene; translation sigmas are scaled by median initial depth / this (the map unit)
  parallax_without_depth_deg: 0.3  # triangulation parallax without depth seeding (geometry first/only), replacing tracker.triangulate_min_parallax_deg
  flow_without_depth: true         # without depth seeding (geometry first/only) the landmarks descriptor matching misses are followed by optical flow (tracker.flow; with depth, tracker.flow as configured)
  recover_frames: 100              # frames before the first initialization kept to be localized against its map (every frame gets a pose; older ones are bridged and flagged); 0: off
fusion:  # the factors beside the networks
  use_network_poses: true          # pose-network windows as between factors
  use_depth_priors: true           # learned depth priors on landmarks
  network_scale_frames: 0          # >0: rescale network translations by |t_PnP|/|t_net| measured over N frames (0: trust the joint training)
  feedback_landmarks: true         # optimized landmarks go back into the tracker's map
  rotation_gain: true              # the final trajectory's rotation gain measured against the two-view rotations of frame pairs rotation_gain_gap apart and taken out where significant (lvo.pipeline.rotation_gain)
  rotation_gain_gap: 2             # frames between the two views of the rotation-gain pairs
  network_detail_frames: 32        # where the pose network passed its check: the optimized translations keep their moving average over 2N+1 frames, their detail fused with the network's band by band (lvo.pipeline.detail); 0: the graph's as they are
  network_rotations: pairs         # pairs: each frame pair's rotation enters the graph once, the chordal mean of the overlapping windows' predictions of it with a sigma grown by their spread (network_spread_gain), the window factors carrying the network's translations only; windows: every window's adjacent and composed factors carry its rotations too (each pair's rotation then counted up to n-1 times over)
  network_spread_gain: 2.0         # pairs: a pair's rotation sigma is sqrt(floor^2 + (gain x spread)^2), the spread the rms angle of the overlapping predictions about their mean, the floor the network's measured rotation noise
  keyframe_pose_from_graph: false  # the next PnP relative pose starts from the optimized keyframe
  geometry_rot_sigma: 0.01         # rad: PnP relative pose between consecutive tracked frames
  geometry_trans_sigma: 0.05       # m (map units): the same, geometry alone
  geometry_trans_sigma_fused: 1.0  # m: the same beside the networks (the PnP translation carries the map's drifting scale), divided by the network's rotation disagreement beyond graph.rot_sigma, at least geometry_trans_sigma
  bridge_rot_sigma: 0.2            # rad: constant-velocity bridge over lost frames until its disagreement with PnP is measured (then the network's base sigmas times that disagreement, as the network's own)
  bridge_trans_sigma: 2.0          # m: the same
landmarks:  # landmark admission per keyframe
  max_new: 60                       # landmarks entering the graph per keyframe
  max_projections: 150              # reprojection factors per keyframe
  prior_ratio: 1.0                  # weak point prior on each landmark: sigma = ratio x its depth
  prior_ratio_without_depth: 100.0  # the same without depth priors: a regularizer only
weighting:  # weighting by agreement
  window: 30              # frames in the running medians of disagreement
  min_samples: 5          # disagreements before the multiplier departs from 1
  max_multiplier: 1000.0  # largest sigma multiplier
  depth_min_samples: 20   # depth disagreements before depth sigmas are inflated
  noise: agreement        # agreement: configured sigmas, the network's loosened by its disagreement with PnP; measured: each source's measured noise as its sigmas (see docs/experiments.md)
  noise_window: 60        # frame pairs the measured noise is taken over
domain:  # the start-up domain check
  pairs: 6                     # frame pairs whose network pose is compared (0: no check)
  rot_deg: 2.0                 # median rotation disagreement above this: out of domain, deg
  dir_deg: 30.0                # median translation-direction disagreement above this, deg
  depth_inlier_fraction: 0.65  # PnP-consistent fraction of depth-seeded matches below this: out of domain
  depth_gap: 2                 # frames between the two views of the depth check
  depth_pairs: 8               # view pairs of the depth check (0: no depth check)
  min_matches: 30              # matches a view pair needs to be compared
  min_depth_points: 20         # depth-seeded points a depth pair needs
  pnp_threshold_px: 2.0        # PnP inlier threshold of the depth check, px
  pnp_iterations: 200          # PnP RANSAC iterations of the depth check
