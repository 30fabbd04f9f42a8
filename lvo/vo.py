"""The run-time pipeline: frames -> networks -> front end -> gtsam -> trajectories.

One pass over a sequence (:func:`run_sequence`):

1. **Networks.** The pose network sees a sliding window of the last n frames and predicts the
   n-1 adjacent poses ``T_i->i+1``; every window goes into the graph with its adjacent AND its
   composed non-adjacent poses (``KeyframeGraph.add_window``), so each relative pose is
   constrained n-1 times.  The depth network runs on demand (initialization, keyframes).
   The *raw* trajectory chains, for every pair (i, i+1), the prediction of the window that
   starts at frame i (the last window supplies the final pairs).
2. **Front end.** The depth-aided initializer (the paper's Algorithm 1,
   :class:`lvo.frontend.initializer.Initializer`) builds the first map; the tracker localizes
   each frame by PnP against it, selects keyframes and creates landmarks (seeded from the
   predicted depth or triangulated).  Lost tracking re-initializes through Algorithm 1.
3. **Graph.** Every frame is a node X(t).  Factors: the network windows; a geometry between
   factor for each pair of consecutively tracked frames (the PnP relative pose); on keyframes,
   ``GenericProjectionFactorCal3_S2`` reprojection factors of the tracked landmarks and, for
   each landmark created there, the learned depth prior (a ``CustomFactor`` on its depth in
   that keyframe).  iSAM2 (QR) runs every frame; an optional batch LM pass runs at the end.
   Frames that no factor reaches (lost before any initialization, say) are interpolated.

**One scale.** The map's unit is the depth network's: the depth-aided initializer seeds the
first landmarks with the predicted depth, and the depth priors measure ``z = d_net`` in that
same unit (depth priors exist only with a depth-aided initialization), so every keyframe pulls the map back to the depth network's unit and the tracker's scale drift is
corrected (optimized landmarks are fed back into the tracker's map).  The pose network is
trained jointly with the depth network through the photometric loss, so its translations are
in the same unit: by default they enter the graph as predicted.  For networks trained apart,
``network_scale_frames: N`` measures the ratio ``|t_PnP| / |t_network|`` over the first N
tracked frames after initialization (:class:`lvo.graph.scale.ScaleTracker`, a robust median),
freezes it and multiplies every network translation by it.  The measured ratio over the run is
reported either way (``network_scale_measured``).  On the synthetic 09/10 with the demo model,
applying an early estimate (0.95 and 0.79) tripled the ATE against trusting the joint unit.

**Weighting by agreement.** The network priors are weighted by how well they agree with the
feature geometry: the running median disagreement between the network's ``T_t-1->t`` and the
PnP relative pose (rotation angle, translation difference) over recent frames sets a sigma
multiplier ``max(1, rot_err / rot_sigma, trans_err / trans_sigma)`` for every new network
factor, and the running median of ``|log(z_map / d_net)|`` on re-observed landmarks
inflates the depth-prior sigmas likewise.  Out of the networks' domain (real images on a
synthetic-trained model) the multipliers grow, and the geometry dominates.  A domain check
at the start (the networks' rotations against the essential-matrix rotations of the first
frame pairs) switches to geometry-first mode (ORB-only initialization, triangulated
landmarks, no depth priors, no network factors: the raw network trajectory is still
reported) when the network is far off.

**Without depth** (geometry first or geometry only) new landmarks come from triangulation alone,
accepted down to ``parallax_without_depth_deg`` of parallax, and the landmarks' point priors only
regularize (``landmark_prior_ratio_without_depth``): anchored at the tracker's triangulations they
would otherwise hold the graph to the tracker's drifting scale.
"""
from __future__ import annotations

import dataclasses
import resource
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import gtsam
import numpy as np
from gtsam.symbol_shorthand import L

from .config import from_dict, load_config
from .data.kitti import KittiOdometrySequence
from .data.trajectory import Trajectory
from .errors import InputError
from .frontend.depth import sample_depth
from .frontend.features import FrontendConfig
from .frontend.geometry import essential_ransac, recover_pose
from .frontend.initializer import InitConfig, Initializer
from .frontend.tracker import Tracker, TrackerConfig
from .geometry import se3
from .graph.scale import ScaleTracker
from .graph.smoother import GraphConfig, KeyframeGraph


# --------------------------------------------------------------------------- configuration
@dataclass
class WeightingConfig:
    """How network priors are weighted against the feature geometry."""

    window: int = 30                 # frames in the running medians
    min_samples: int = 5             # before that, multiplier 1
    max_multiplier: float = 1000.0
    depth_min_samples: int = 20
    domain_check_pairs: int = 6      # frame pairs compared at the start (0 = no check)
    domain_rot_deg: float = 2.0      # median rotation disagreement that marks "out of domain"
    domain_dir_deg: float = 30.0     # median translation-direction disagreement, likewise
    domain_depth_inlier_fraction: float = 0.65  # PnP-consistent fraction of depth-seeded matches, at least
                                     # (demo model: 0.68-0.84 on synthetic, 0.56 on the real kitti_mini)
    depth_check_gap: int = 2         # frames between the two views of the depth check
    depth_check_pairs: int = 8       # view pairs of the depth check


@dataclass
class RunConfig:
    """Settings of :func:`run_sequence` (YAML: ``configs/run_default.yaml``)."""

    frontend: dict = field(default_factory=dict)   # lvo.frontend.features.FrontendConfig fields
    init: dict = field(default_factory=dict)       # lvo.frontend.initializer.InitConfig fields
    tracker: dict = field(default_factory=dict)    # lvo.frontend.tracker.TrackerConfig fields
    graph: dict = field(default_factory=dict)      # lvo.graph.smoother.GraphConfig fields
    weighting: WeightingConfig = field(default_factory=WeightingConfig)
    camera: int | None = None         # KITTI camera (2 colour, 0 gray; None: 2, else 0)
    use_network_poses: bool = True
    use_depth_priors: bool = True
    geometry_rot_sigma: float = 0.01  # rad, PnP relative pose between consecutive frames
    geometry_trans_sigma: float = 0.05  # m (scaled to map units), geometry alone
    geometry_trans_sigma_fused: float = 1.0  # m, beside the networks: the PnP translation carries
                                      # the map's drifting scale, the depth priors and the network fix it
    feedback_landmarks: bool = True   # optimized landmarks go back into the tracker's map
    keyframe_pose_from_graph: bool = False  # the next geometry factor starts from the optimized keyframe pose
    network_scale_frames: int = 0     # frames after the first initialization over which the ratio
                                      # |t_PnP| / |t_net| ties the pose network's unit to the depth
                                      # network's (the map's); then frozen (0: trust the joint training)
    bridge_rot_sigma: float = 0.2     # rad, constant-velocity bridge over lost frames (no network)
    bridge_trans_sigma: float = 2.0
    reinit_after_failures: int = 3    # consecutive tracking failures before re-initializing
    parallax_without_depth_deg: float = 0.3  # the tracker's triangulation parallax threshold when no depth
                                      # seeds landmarks (geometry first / only), in place of
                                      # tracker.triangulate_min_parallax_deg, which applies with depth:
                                      # triangulation is then the only source of new landmarks, and the
                                      # graph's reprojection factors absorb low-parallax points
                                      # (kitti_mini: 0 frames lost instead of 38 at 1.0 deg)
    batch_lm: bool = False            # a batch Levenberg-Marquardt pass at the end (--batch-lm)
    segment_frames: int = 100         # the graph is closed every N frames and a new one continues from
                                      # its last poses (held by priors): memory and iSAM2 time stay
                                      # bounded on long sequences (0: one graph for the whole run)
    max_new_landmarks: int = 60       # landmarks entering the graph per keyframe
    max_projections: int = 150        # reprojection factors per keyframe
    landmark_prior_ratio: float = 1.0  # weak point prior: sigma = ratio x depth in the first keyframe
    landmark_prior_ratio_without_depth: float = 100.0  # the same without depth priors (geometry first /
                                      # only, or use_depth_priors false): there the point priors would tie
                                      # the graph to the tracker's
                                      # drifting scale, so they only regularize (synthetic 10, 400 frames:
                                      # geometry-only ATE 40.9 m instead of 85.4 m)
    nominal_depth: float = 15.0       # m: the median landmark depth of a street scene.  Monocular maps
                                      # have no metric unit: translation sigmas (given in metres) are
                                      # scaled by median initial landmark depth / nominal_depth


@dataclass
class Components:
    frontend: FrontendConfig
    init: InitConfig
    tracker: TrackerConfig
    graph: GraphConfig


# Run-time defaults of the front end where they differ from the library's (keyframes every few
# metres rather than every frame: the graph's cost grows with the keyframes).
TRACKER_DEFAULTS = {"keyframe_baseline_ratio": 0.25, "keyframe_min_inliers": 80, "keyframe_max_interval": 8,
                    "max_landmarks": 2000}
FRONTEND_DEFAULTS = {"n_features": 1000}
GRAPH_DEFAULTS = {"depth_sigma_b": 0.003}


def components(config: RunConfig, source: str = "config") -> Components:
    comps = Components(
        from_dict(FrontendConfig, {**FRONTEND_DEFAULTS, **config.frontend}, source, "frontend."),
        from_dict(InitConfig, config.init, source, "init."),
        from_dict(TrackerConfig, {**TRACKER_DEFAULTS, **config.tracker}, source, "tracker."),
        GraphConfig.from_dict({**GRAPH_DEFAULTS, **config.graph}, source),
    )
    if comps.frontend.guided_max_candidates < 1:
        raise InputError(f"frontend.guided_max_candidates must be at least 1, got "
                         f"{comps.frontend.guided_max_candidates}", source)
    return comps


def load_run_config(path: str | Path | None = None) -> RunConfig:
    """The run config from YAML (unknown keys and wrong types refused), or the defaults."""
    cfg = RunConfig() if path is None else load_config(path, RunConfig)
    components(cfg, str(path) if path else "defaults")  # validate every section now
    return cfg


# --------------------------------------------------------------------------- inputs
def open_sequence(root: str | Path, name: str, config: RunConfig | None = None) -> KittiOdometrySequence:
    """A KITTI-layout sequence at its native resolution (the front end picks its own size),
    without its ground-truth depth maps (a run never reads them)."""
    camera = None if config is None else config.camera
    return KittiOdometrySequence(root, name, camera=camera, load_depth=False)


def load_predictor(checkpoint: str | Path | None = None, threads: int = 1):
    """The networks (the shipped demo model when ``checkpoint`` is None).

    One intra-op thread by default: the networks see one small image (or window) at a time, where
    a second thread gains little, and OpenMP threads spin badly when another process shares
    the cores (measured: 7.5 ms with one thread against 600 ms with two for the slim depth
    network at 64x208 beside a training run)."""
    from .nets.inference import NetworkPredictor

    return NetworkPredictor.from_checkpoint(checkpoint, threads=threads)


DEMO_SEQUENCE = 9
DEMO_FRAMES = 200


def render_demo_sequence(out: Path, frames: int = DEMO_FRAMES, progress: bool = True) -> tuple[Path, list[str]]:
    """Render synthetic sequence 09 (held out from the demo model's training) for ``lvo-run --demo``."""
    from .data.synthetic import sequence_name, write_synthetic_dataset

    write_synthetic_dataset(out, [DEMO_SEQUENCE], frames=frames, height=128, width=416,
                            texture="normal", lighting="normal", seed=0, progress=progress)
    return out, [sequence_name(DEMO_SEQUENCE)]


# --------------------------------------------------------------------------- results
@dataclass
class RunResult:
    sequence: str
    raw: Trajectory | None          # chained network poses (None without a network)
    optimized: Trajectory
    ground_truth: Trajectory | None
    stats: dict


def peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _RunningMedian:
    def __init__(self, n: int):
        self.values: deque = deque(maxlen=n)

    def add(self, v: float) -> None:
        if np.isfinite(v):
            self.values.append(float(v))

    def median(self) -> float | None:
        return float(np.median(self.values)) if self.values else None

    def __len__(self) -> int:
        return len(self.values)


class _DepthCache:
    """The depth network as the front end's ``depth_fn``, remembering its last outputs by image."""

    def __init__(self, predictor, keep: int = 4):
        self.predictor = predictor
        self.cache: deque = deque(maxlen=keep)
        self.calls = 0
        self.seconds = 0.0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        for key, depth in self.cache:
            if key is image:
                return depth
        t0 = time.perf_counter()
        depth = self.predictor.predict_depth(np.asarray(image, np.float32)[None])[0]
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        self.cache.append((image, depth))
        return depth


def _rotation_deg(T: np.ndarray) -> float:
    return float(np.degrees(se3.rotation_angle(T)))


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-9 or nb < 1e-9:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def network_in_domain(seq, predictor, comps: Components, cfg: WeightingConfig, start: int = 0) -> dict:
    """Compare the networks with two-view geometry on the first frames, before any map exists.

    Poses: the pose network's rotation and translation direction (both scale-free) against the
    essential-matrix pose of each of the first frame pairs.  Depth: the features of a frame,
    back-projected with the predicted depth, localize the frame ``depth_check_gap`` later by
    PnP RANSAC (2 px); the median fraction of consistent matches measures how distorted the
    predicted depth is, whatever its scale (about 0.85 with true depth on the synthetic world).
    Returns ``{"in_domain", "rot_deg", "dir_deg", "depth_inlier_fraction", "pairs"}``.
    """
    from .frontend.depth import sanitize_depth
    from .frontend.features import OrbDetector, match_descriptors, prepare_frame
    from .geometry.camera import backproject_points

    n = predictor.n_frames
    gap = cfg.depth_check_gap
    k = min(cfg.domain_check_pairs, len(seq) - n + 1 - start)
    out = {"in_domain": True, "rot_deg": None, "dir_deg": None, "depth_inlier_fraction": None, "pairs": 0}
    if cfg.domain_check_pairs <= 0 or k <= 0:
        return out
    det = OrbDetector(comps.frontend)
    count = min(len(seq) - start, max(k + n - 1, cfg.depth_check_pairs * gap + 1))
    frames = [seq[start + i] for i in range(count)]
    ffs = [prepare_frame(f, comps.frontend, det) for f in frames]
    windows = np.stack([np.stack([frames[i + j].image for j in range(n)]) for i in range(k)])
    preds = predictor.predict_poses_batch(windows)

    def essential_inliers(a, b):
        """Matched pixels of a and b that pass the essential-matrix RANSAC, with E."""
        fc = comps.frontend
        pairs = match_descriptors(a.features.descriptors, b.features.descriptors, fc.ratio, fc.max_hamming,
                                  fc.cross_check)
        if len(pairs) < 30:
            return None
        uva, uvb = a.features.uv[pairs[:, 0]], b.features.uv[pairs[:, 1]]
        E, mask = essential_ransac(uva, uvb, a.intrinsics.K)
        if E is None:
            return None
        return E, mask, uva, uvb

    def two_view(a, b):
        res = essential_inliers(a, b)
        if res is None:
            return None
        E, mask, uva, uvb = res
        T = recover_pose(E, uva, uvb, a.intrinsics.K, mask)
        if T is None or not np.all(np.isfinite(T)):
            return None
        return T

    rot, dirs = [], []
    for i in range(k):
        res = two_view(ffs[i], ffs[i + 1])
        if res is None:
            continue
        T_geo, T_net = res, preds[i, 0]
        rot.append(_rotation_deg(se3.invert(T_net) @ T_geo))
        dirs.append(_angle_between(T_net[:3, 3], T_geo[:3, 3]))
    if rot:
        out["rot_deg"] = float(np.median(rot))
        d = np.asarray(dirs, float)
        out["dir_deg"] = float(np.nanmedian(d)) if np.any(np.isfinite(d)) else None
        out["pairs"] = len(rot)
    # depth: back-project frame i's features with the predicted depth and localize frame i+gap
    # against them (PnP RANSAC); distorted depth leaves few consistent matches, whatever its scale
    fractions = []
    for i in range(0, len(ffs) - gap, max(1, gap)):
        fa = ffs[i]
        res = essential_inliers(fa, ffs[i + gap])
        if res is None or res[1].sum() < 30:
            continue
        _, mask, uva, uvb = res
        uva, uvb = uva[mask], uvb[mask]
        depth = sanitize_depth(predictor.predict_depth(frames[i].image[None])[0])
        z, ok = sample_depth(depth, uva, fa.intrinsics.width, fa.intrinsics.height)
        if ok.sum() < 20:
            continue
        pts = backproject_points(uva[ok], z[ok], fa.intrinsics.K)
        found, _, _, inl = cv2.solvePnPRansac(pts, uvb[ok], fa.intrinsics.K, None, reprojectionError=2.0,
                                              iterationsCount=200, flags=cv2.SOLVEPNP_EPNP)
        fractions.append(0.0 if not found or inl is None else len(inl) / float(ok.sum()))
    if fractions:
        out["depth_inlier_fraction"] = float(np.median(fractions))
    bad_rot = out["rot_deg"] is not None and out["rot_deg"] > cfg.domain_rot_deg
    bad_dir = out["dir_deg"] is not None and out["dir_deg"] > cfg.domain_dir_deg
    frac = out.get("depth_inlier_fraction")
    bad_depth = frac is not None and frac < cfg.domain_depth_inlier_fraction
    out["in_domain"] = not (bad_rot or bad_dir or bad_depth)
    return out


# --------------------------------------------------------------------------- the pipeline
def _rescale_init(init, length: float):
    """An ORB-only (unit-baseline) initialization rescaled so its baseline is ``length``."""
    T = init.T_ref_cur.copy()
    n = np.linalg.norm(T[:3, 3])
    s = float(length) / n if n > 1e-12 and np.isfinite(length) and length > 0 else 1.0
    T[:3, 3] *= s
    return dataclasses.replace(init, T_ref_cur=T, points=init.points * s)


class Pipeline:
    """One run over one sequence; :func:`run_sequence` drives it frame by frame."""

    def __init__(self, predictor, config: RunConfig, comps: Components, full: bool):
        self.cfg = config
        self.comps = comps
        self.predictor = predictor
        self.full = full                      # networks in their domain: depth-aided, depth priors
        self.depth_priors = full and config.use_depth_priors
        # each frame is resized for the pose network once (predictors without that step get the window)
        self.prepared_frames = (hasattr(predictor, "prepare_images") and
                                hasattr(predictor, "predict_poses_prepared"))
        if not full:
            comps = dataclasses.replace(comps, tracker=dataclasses.replace(
                comps.tracker, triangulate_min_parallax_deg=float(config.parallax_without_depth_deg)))
            self.comps = comps
        # out of domain (geometry first) the network's poses give no factors at all
        self.use_net = predictor is not None and config.use_network_poses and full
        self.depth_fn = _DepthCache(predictor) if full else None
        self.initializer = Initializer("depth_aided" if full else "orb_only", self.depth_fn, comps.init,
                                       comps.frontend)
        self.tracker = Tracker(self.depth_fn, comps.tracker, comps.frontend, self.initializer.detector)
        self.initialized = False
        self.graph = KeyframeGraph(comps.graph)
        self.segment_start = 0
        self.closed: dict[int, np.ndarray] = {}   # frame -> pose from graph segments already closed
        self.closed_stats: list[dict] = []
        self.n_win = predictor.n_frames if predictor is not None else 0
        self.buffer: deque = deque(maxlen=max(self.n_win, 1))
        self.raw_adj: dict[int, np.ndarray] = {}
        self.scale_measured = ScaleTracker(window=50) if self.use_net else None
        n_scale = config.network_scale_frames
        self.scale = ScaleTracker(window=n_scale, min_pairs=min(3, n_scale)) if self.use_net and n_scale > 0 else None
        w = config.weighting
        self.rot_dis, self.trans_dis = _RunningMedian(w.window), _RunningMedian(w.window)
        self.depth_dis = _RunningMedian(w.window * 10)
        self.tracked: dict[int, np.ndarray] = {}   # frame -> PnP pose (graph frame)
        self.keyframes: list[int] = []
        self.init_frames: list[int] = []
        self.lost: list[int] = []
        self.net_failures = 0
        self.net_seconds = 0.0
        self.last_pose = np.eye(4)
        self.first_seen: dict[int, tuple] = {}     # landmark -> (keyframe, uv, network depth) until a 2nd view
        self.unit = 1.0                            # map units per metre (set at the first initialization)

    # ------------------------------------------------------------------ weights
    def net_scale(self) -> float:
        return 1.0 if self.scale is None else float(self.scale.scale)

    def net_multiplier(self) -> float:
        w = self.cfg.weighting
        if not self.full:
            return w.max_multiplier
        if len(self.rot_dis) < w.min_samples:
            return 1.0
        gc = self.comps.graph
        m = max(1.0, self.rot_dis.median() / gc.rot_sigma, self.trans_dis.median() / (gc.trans_sigma * self.unit))
        return float(min(m, w.max_multiplier))

    def depth_sigma(self, d: float) -> float:
        gc = self.comps.graph
        base = gc.depth_sigma_a * self.unit + gc.depth_sigma_b * d * d / self.unit
        if len(self.depth_dis) >= self.cfg.weighting.depth_min_samples:
            base = max(base, 1.5 * self.depth_dis.median() * d)
        return base

    def _sigmas(self, rot: float, trans: float) -> np.ndarray:
        """gtsam-order sigmas with the translation part in map units (metres x ``unit``)."""
        return np.array([rot] * 3 + [trans * self.unit] * 3)

    def _scaled_net(self, T_net: np.ndarray) -> np.ndarray:
        return se3.make(T_net[:3, :3], T_net[:3, 3] * self.net_scale())

    def pose_of(self, t: int) -> np.ndarray:
        if t in self.graph._nodes:
            return self.graph.pose(t)
        if t in self.closed:
            return self.closed[t]
        return self.tracked.get(t, self.last_pose)

    def maybe_close_segment(self, t: int) -> None:
        """Close the graph after ``segment_frames`` frames: keep its poses, start a new graph
        holding the last ``n`` frames (the pose window's reach) with tight priors at their
        estimates, so the next windows and keyframes attach to them."""
        seg = self.cfg.segment_frames
        if seg <= 0 or t - self.segment_start < seg:
            return
        g = self.graph
        ids = g.node_ids()
        committed = [i for i in ids if g.is_committed(i)]
        if len(committed) < 2 or not g.is_committed(t):
            return
        est = g.poses()
        for i, T in zip(ids, est):
            if g.is_committed(i):
                self.closed[i] = T
        self.closed_stats.append(g.stats())
        keep = [i for i in range(max(0, t - max(self.n_win, 2) + 1), t + 1) if i in self.closed]
        new = KeyframeGraph(self.comps.graph, calibration=g.calibration)
        for i in keep:
            new.add_node(i, self.closed[i], prior=True)
        self.graph = new
        self.segment_start = t
        kf_keep = set(keep)
        self.first_seen = {lid: v for lid, v in self.first_seen.items() if v[0] in kf_keep}

    # ------------------------------------------------------------------ stages
    def network_step(self, t: int, frame) -> np.ndarray | None:
        """Feed the pose network; the window's adjacent poses (n-1, 4, 4) once it is full."""
        if self.predictor is None:
            return None
        t0 = time.perf_counter()
        self.buffer.append(self.predictor.prepare_images(frame.image[None])[0] if self.prepared_frames
                           else frame.image)
        if len(self.buffer) < self.n_win:
            return None
        adj = (self.predictor.predict_poses_prepared(list(self.buffer)) if self.prepared_frames
               else self.predictor.predict_poses(np.stack(self.buffer)))
        self.net_seconds += time.perf_counter() - t0
        if not np.all(np.isfinite(adj)):
            self.net_failures += 1
            return None
        first = t - self.n_win + 1
        for k in range(self.n_win - 1):
            self.raw_adj.setdefault(first + k, adj[k])
        return adj

    def frontend_step(self, t: int, frame, adj: np.ndarray | None):
        """Initialize or track.  Returns ``(kind, new_landmarks, observations)`` or None where
        kind is "init" or "keyframe" or "frame"."""
        tr = self.tracker
        if not self.initialized or tr.consecutive_failures >= self.cfg.reinit_after_failures:
            init = self.initializer.push(frame)
            if init is None:
                if self.initialized:
                    self.lost.append(t)
                return None
            T_w_ref = self.pose_of(init.ref_index)
            if init.scale == "unit_baseline" and self.initialized:
                init = _rescale_init(init, self._recent_speed() * max(1, init.cur_index - init.ref_index))
            if not self.initialized:
                z = init.points[:, 2]
                z = z[np.isfinite(z) & (z > 0)]
                if len(z):
                    self.unit = float(np.median(z)) / self.cfg.nominal_depth
            created = tr.reinitialize(init, T_w_ref)
            self.initialized = True
            self.init_frames.append(int(init.frames_used))
            if self.graph.calibration is None:
                self.graph.calibration = KeyframeGraph._to_cal(init.intrinsics.K)
            self.tracked[init.ref_index] = T_w_ref
            self.tracked[t] = T_w_ref @ init.T_ref_cur
            self._n_init_matched = len(init)
            self._init_intrinsics = init.intrinsics
            self._init_pair = (init.ref_index, init.T_ref_cur)
            return ("init", created, None)
        guess = None
        if adj is not None and tr.pose is not None and self.full:
            guess = tr.pose @ self._scaled_net(adj[-1])
        res = tr.track(frame, guess)
        if not res.ok:
            self.lost.append(t)
            return None
        self.tracked[t] = res.T_w_c
        return ("keyframe" if res.is_keyframe else "frame", res.new_landmarks, res)

    def _recent_speed(self) -> float:
        ks = sorted(self.tracked)[-6:]
        d = [np.linalg.norm(self.tracked[b][:3, 3] - self.tracked[a][:3, 3]) / (b - a) for a, b in zip(ks, ks[1:])]
        return float(np.median(d)) if d else 1.0

    def graph_step(self, t: int, frame, adj: np.ndarray | None, front) -> None:
        g = self.graph
        kind = None if front is None else front[0]
        # node t with its initial guess
        if t in self.tracked:
            guess = self.tracked[t]
        elif adj is not None and (t - 1) in g._nodes and self.full:
            guess = g.pose(t - 1) @ self._scaled_net(adj[-1])
        else:
            guess = self.last_pose
        if not g.add_node(t, guess, prior=(t == 0)):
            g.add_node(t, self.last_pose, prior=(t == 0))
        both_tracked = t in self.tracked and (t - 1) in self.tracked and kind != "init"
        T_geo = se3.relative(self.tracked[t - 1], self.tracked[t]) if both_tracked else None
        # how well the network agrees with the geometry, and the scale between them
        if adj is not None and T_geo is not None:
            if self.scale is not None and len(self.scale) < self.cfg.network_scale_frames:
                self.scale.observe(adj[-1], T_geo)
            if self.scale_measured is not None:
                self.scale_measured.observe(adj[-1], T_geo)
            Tn = self._scaled_net(adj[-1])
            self.rot_dis.add(se3.rotation_angle(se3.invert(Tn) @ T_geo))
            self.trans_dis.add(np.linalg.norm(Tn[:3, 3] - T_geo[:3, 3]))
        # the network window: adjacent and composed between factors
        if adj is not None and self.use_net:
            ids = list(range(t - self.n_win + 1, t + 1))
            gc = self.comps.graph
            g.add_window(ids, adj, sigmas=self._sigmas(gc.rot_sigma, gc.trans_sigma),
                         sigma_scale=self.net_multiplier(), translation_scale=self.net_scale())
        # geometry between consecutive tracked frames
        if T_geo is not None:
            trans = self.cfg.geometry_trans_sigma if not self.use_net else self.cfg.geometry_trans_sigma_fused
            g.add_between(t - 1, t, T_geo, sigmas=self._sigmas(self.cfg.geometry_rot_sigma, trans),
                          source="geometry")
        elif not self.use_net and t > 0 and (t - 1) in g._nodes and t not in self.tracked:
            # no network: bridge an untracked frame with constant velocity, loosely
            g.add_between(t - 1, t, self._velocity(t), sigmas=self._sigmas(self.cfg.bridge_rot_sigma,
                                                                           self.cfg.bridge_trans_sigma),
                          source="bridge")
        if kind == "init":
            # the initialization's relative pose: with the first prior it fixes the map's gauge and scale
            ref, T_ref_cur = self._init_pair
            if ref in g._nodes and ref != t:
                g.add_between(ref, t, T_ref_cur, sigmas=self._sigmas(self.cfg.geometry_rot_sigma,
                                                                     self.cfg.geometry_trans_sigma),
                              source="geometry")
        if kind in ("init", "keyframe"):
            self._keyframe_factors(t, frame, front)
        # one iSAM2 step per frame: iSAM2 takes one Gauss-Newton step per update, so fewer updates
        # also means less convergence (measured: an update every 2 frames doubled the ATE of 4,541 frames)
        g.update()
        if g.is_committed(t):
            self.last_pose = g.pose(t)
            if kind in ("init", "keyframe"):
                # local mapping: the tracker continues from the optimized pose and landmarks
                self.tracker.set_pose(self.last_pose)
                if self.cfg.keyframe_pose_from_graph:
                    self.tracked[t] = self.last_pose
                if self.cfg.feedback_landmarks:
                    seen = front[2].landmark_ids if front[2] is not None else front[1].ids
                    ids, pts = g.landmark_estimates(seen)
                    if len(ids):
                        self.tracker.update_landmarks(ids, pts)
        else:
            self.last_pose = guess

    def _velocity(self, t: int) -> np.ndarray:
        if (t - 2) in self.graph._nodes and (t - 1) in self.graph._nodes:
            return se3.relative(self.graph.pose(t - 2), self.graph.pose(t - 1))
        return np.eye(4)

    def _keyframe_factors(self, t: int, frame, front) -> None:
        """Reprojection factors and depth priors of one keyframe.

        A landmark enters the graph once two keyframes have seen it (its first sighting is
        remembered until then): its world point, both projections, the learned depth prior at
        its first keyframe (the network's depth at that pixel) and a weak prior
        on the point (sigma ``landmark_prior_ratio`` x its depth, ``landmark_prior_ratio_without_depth``
        without depth priors) that keeps nearly degenerate
        points from making the system indeterminate.  Later keyframes add their projections.
        At most ``max_new_landmarks`` enter and ``max_projections`` projections are added per
        keyframe, best-spread first, so iSAM2's work per keyframe stays bounded.
        """
        from .frontend.depth import sanitize_depth

        g = self.graph
        kind, nl, res = front
        self.keyframes.append(t)
        depth_map = None
        if self.depth_priors and self.depth_fn is not None:
            depth_map = sanitize_depth(self.depth_fn(frame.image))
        if res is not None:
            intr, T_w_c = res.intrinsics, res.T_w_c
            ids, uvs, pts = res.landmark_ids, res.uv, res.points_w
        else:  # the initialization: the current frame sees every initial landmark
            intr, T_w_c = self._init_intrinsics, self.tracked[t]
            ids, uvs, pts = nl.ids, nl.uv, nl.points_w
        Tc = se3.invert(T_w_c)
        z_net, ok_net = (sample_depth(depth_map, uvs, intr.width, intr.height) if depth_map is not None
                         else (np.zeros(len(ids)), np.zeros(len(ids), bool)))
        order = _spread_order(uvs, intr.width, intr.height)
        n_proj = n_new = 0
        for j in order:
            lid = int(ids[j])
            if lid in g._landmarks:
                if n_proj < self.cfg.max_projections and g.add_projection(t, lid, uvs[j]) is not None:
                    n_proj += 1
                    if ok_net[j]:
                        z_map = (Tc[:3, :3] @ pts[j] + Tc[:3, 3])[2]
                        if z_map > 0:
                            self.depth_dis.add(abs(np.log(z_map / z_net[j])))
                continue
            first = self.first_seen.get(lid)
            if first is None:  # tracked but never in the graph (a new segment, or over the cap)
                self.first_seen[lid] = (t, uvs[j], float(z_net[j]) if ok_net[j] else None)
                continue
            if first[0] == t:
                continue
            if n_new >= self.cfg.max_new_landmarks:
                continue
            if self._add_landmark(lid, pts[j], [first[:2], (t, uvs[j])], first[2]):
                n_new += 1
                n_proj += 1
            self.first_seen.pop(lid, None)
        # landmarks created here: remember the first sighting (with the network's depth there)
        if len(nl):
            z_new, ok_new = (sample_depth(depth_map, nl.uv, intr.width, intr.height) if depth_map is not None
                             else (np.zeros(len(nl)), np.zeros(len(nl), bool)))
            prev = nl.prev_frame if nl.prev_frame in g._nodes else None
            n_both = self._n_init_matched if kind == "init" else 0
            for j, lid in enumerate(nl.ids):
                d = float(z_new[j]) if ok_new[j] else None
                two_view = prev is not None and prev != t and (j < n_both or nl.source[j] == "triangulated")
                if two_view and n_new < self.cfg.max_new_landmarks:
                    if self._add_landmark(int(lid), nl.points_w[j], [(prev, nl.prev_uv[j]), (t, nl.uv[j])], None,
                                          depth_at=(t, d)):
                        n_new += 1
                        continue
                self.first_seen[int(lid)] = (t, nl.uv[j], d)
        if kind == "init" and nl.prev_frame in g._nodes and nl.prev_frame not in self.keyframes:
            self.keyframes.append(nl.prev_frame)
        # forget first sightings that no later keyframe confirmed
        if len(self.first_seen) > 20000:
            old = sorted(self.first_seen.items(), key=lambda kv: kv[1][0])[: len(self.first_seen) - 10000]
            for lid, _ in old:
                self.first_seen.pop(lid, None)

    def _add_landmark(self, lid: int, p_w, observations, depth_first, depth_at=None) -> bool:
        g = self.graph
        if not g.add_landmark(lid, p_w):
            return False
        n_ok = sum(g.add_projection(node, lid, uv) is not None for node, uv in observations)
        if n_ok == 0:
            return False
        if self.depth_priors:
            node, d = (observations[0][0], depth_first) if depth_at is None else depth_at
            if d is not None and d > 0:
                g.add_depth_prior(node, lid, d, self.depth_sigma(d))
        T = self.pose_of(observations[0][0])
        z = (se3.invert(T)[:3, :3] @ np.asarray(p_w) + se3.invert(T)[:3, 3])[2]
        ratio = self.cfg.landmark_prior_ratio if self.depth_priors else self.cfg.landmark_prior_ratio_without_depth
        sigma = max(ratio * abs(z), 1e-3)
        g.add_custom_factor(gtsam.PriorFactorPoint3(L(lid), np.asarray(p_w, np.float64),
                                                    gtsam.noiseModel.Isotropic.Sigma(3, sigma)), source="landmark_prior")
        return True


def _spread_order(uv: np.ndarray, width: int, height: int, cells=(4, 8)) -> np.ndarray:
    """Indices of ``uv`` ordered so that consecutive picks cover the image grid (round robin)."""
    if len(uv) == 0:
        return np.zeros(0, np.int64)
    r = np.clip((uv[:, 1] / max(height, 1) * cells[0]).astype(int), 0, cells[0] - 1)
    c = np.clip((uv[:, 0] / max(width, 1) * cells[1]).astype(int), 0, cells[1] - 1)
    cell = r * cells[1] + c
    rank = np.zeros(len(uv), np.int64)
    for k in np.unique(cell):
        idx = np.flatnonzero(cell == k)
        rank[idx] = np.arange(len(idx))
    return np.lexsort((cell, rank))


def _chain_raw(raw_adj: dict[int, np.ndarray], n: int) -> np.ndarray | None:
    if not raw_adj:
        return None
    rel = [raw_adj.get(i, np.eye(4)) for i in range(n - 1)]
    return se3.chain(np.array(rel))


def run_sequence(seq, predictor, config: RunConfig | None = None, max_frames: int | None = None,
                 progress: bool = True) -> RunResult:
    """Run the pipeline over a sequence (``len``, ``[i] -> Frame``, ``name``, ``times``,
    ``ground_truth``).  ``predictor`` None: the geometry-only pipeline (ORB initialization,
    PnP, reprojection factors; no network factors, no depth priors)."""
    config = config or RunConfig()
    comps = components(config)
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    if n < 2:
        raise InputError("a sequence needs at least 2 frames", getattr(seq, "dir", "sequence"))
    if predictor is not None and n < predictor.n_frames:
        raise InputError(f"the pose network needs {predictor.n_frames} frames, the sequence has {n}",
                         getattr(seq, "dir", "sequence"))
    t0 = time.perf_counter()
    domain = {"in_domain": predictor is not None, "rot_deg": None, "dir_deg": None, "pairs": 0}
    if predictor is not None:
        domain = network_in_domain(seq, predictor, comps, config.weighting)
    full = predictor is not None and domain["in_domain"]
    pipe = Pipeline(predictor, config, comps, full)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"lvo-run {getattr(seq, 'name', '')}", unit="frame", dynamic_ncols=True)
    for t in range(n):
        frame = seq[t]
        adj = pipe.network_step(t, frame)
        front = pipe.frontend_step(t, frame, adj)
        pipe.graph_step(t, frame, adj, front)
        pipe.maybe_close_segment(t)
        if bar is not None:
            bar.update(1)
            if t % 10 == 0:
                bar.set_postfix(kf=len(pipe.keyframes), lost=len(pipe.lost))
    if bar is not None:
        bar.close()
    seconds_online = time.perf_counter() - t0
    g = pipe.graph
    poses = g.optimize_batch() if config.batch_lm else g.poses()
    final = dict(pipe.closed)
    for i, T in zip(g.node_ids(), poses):
        if g.is_committed(i):
            final[i] = T
    times = np.asarray(seq.times[:n], dtype=np.float64)
    known = np.array(sorted(final), dtype=np.int64)
    if len(known) == 0:
        est = np.tile(np.eye(4), (n, 1, 1))
    else:
        est = se3.interpolate(times[known], np.array([final[i] for i in known]), times)
    # first pose is the identity (KITTI convention)
    est = se3.invert(est[0]) @ est
    seconds = time.perf_counter() - t0
    name = str(getattr(seq, "name", "seq"))
    optimized = Trajectory(est, times, name=f"{name}_optimized")
    raw_poses = _chain_raw(pipe.raw_adj, n) if predictor is not None else None
    raw = None if raw_poses is None else Trajectory(raw_poses, times, name=f"{name}_raw")
    gt = getattr(seq, "ground_truth", None)
    if gt is not None and len(gt) != n:
        gt = Trajectory(gt.poses[:n], gt.timestamps[:n] if gt.timestamps is not None else times, name=gt.name)
    seg_stats = pipe.closed_stats + [g.stats()]
    gstats = {"landmarks": sum(st["landmarks"] for st in seg_stats),
              "rejected_total": sum(st["rejected_total"] for st in seg_stats),
              "failed_updates": sum(st["failed_updates"] for st in seg_stats)}
    stats = {
        "mode": "full" if full else ("geometry_only" if predictor is None else "geometry_first"),
        "frames": n,
        "seconds": seconds,
        "fps": n / seconds if seconds > 0 else None,
        "fps_online": n / seconds_online if seconds_online > 0 else None,
        "keyframes": len(set(pipe.keyframes)),
        "frames_lost": len(pipe.lost),
        "lost_frames": pipe.lost[:200],
        "frames_interpolated": int(n - len(known)),
        "init_frames": pipe.init_frames,
        "initializations": len(pipe.init_frames),
        "network_failures": pipe.net_failures,
        "network_scale": pipe.net_scale(),
        "network_scale_measured": None if pipe.scale_measured is None or len(pipe.scale_measured) < 3
        else float(pipe.scale_measured.scale),
        "network_sigma_multiplier": pipe.net_multiplier() if predictor is not None else None,
        "domain_check": domain,
        "depth_calls": pipe.depth_fn.calls if pipe.depth_fn is not None else 0,
        "landmarks": gstats.get("landmarks"),
        "rejected_factors": gstats.get("rejected_total"),
        "graph_segments": len(seg_stats),
        "failed_updates": gstats.get("failed_updates", 0),
        "peak_mb": peak_memory_mb(),
    }
    return RunResult(name, raw, optimized, gt, stats)
