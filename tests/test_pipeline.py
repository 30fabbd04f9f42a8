"""The run-time pipeline end to end on the synthetic world, with stand-in networks (tests/oracle.py)."""

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest

from lvo.data.kitti import KittiOdometrySequence
from lvo.errors import InputError
from lvo.pipeline import Mode, Pipeline, Predictor, RunConfig, Sequence, default_yaml, load_run_config, run_sequence
from lvo.pipeline.config import FusionConfig, TrackingConfig
from lvo.eval import ate
from oracle import OraclePredictor

N = 60


@pytest.fixture(scope="module")
def seq(synth_root):
    return KittiOdometrySequence(synth_root, "09")


def _ate(res, traj):
    return ate(res.ground_truth, traj, align="sim3")["rmse"]


def _check_trajectory(res, n):
    for traj in (res.optimized, res.raw):
        if traj is None:
            continue
        assert traj.poses.shape == (n, 4, 4)
        assert np.all(np.isfinite(traj.poses))
        assert np.allclose(traj.poses[0], np.eye(4), atol=1e-9)
        assert np.allclose(traj.timestamps, res.ground_truth.timestamps)


@pytest.fixture(scope="module")
def geometry_run(seq):
    return run_sequence(seq, None, RunConfig(), max_frames=N, progress=False)


@pytest.fixture(scope="module")
def full_run(seq):
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=1)
    return run_sequence(seq, pred, RunConfig(), max_frames=N, progress=False)


@pytest.mark.slow
def test_full_pipeline_beats_raw_network_and_geometry(full_run, geometry_run):
    _check_trajectory(full_run, N)
    _check_trajectory(geometry_run, N)
    st = full_run.stats
    assert st["mode"] == "full" and st["domain_check"]["in_domain"]
    assert st["initializations"] == 1 and st["init_frames"][0] >= 2
    assert 3 <= st["keyframes"] < N // 2
    assert st["frames_lost"] == 0 and st["failed_updates"] == 0
    raw, opt, geo = (
        _ate(full_run, full_run.raw),
        _ate(full_run, full_run.optimized),
        _ate(geometry_run, geometry_run.optimized),
    )
    assert opt < 0.7 * raw, (opt, raw)
    assert opt < geo, (opt, geo)
    # the path is ~60 m: the fused trajectory stays within about 1 % of it
    assert opt < 0.01 * full_run.ground_truth.path_lengths()[-1]


@pytest.mark.slow
def test_network_and_depth_scales_are_tied(seq):
    """Depth at half the metric scale and pose translations at twice that (networks trained
    apart): with ``network_scale_frames`` the pipeline measures the pose network's translation
    against the depth-scaled geometry and rescales it."""
    pred = OraclePredictor(seq, depth_scale=0.5, bias=2.0, trans_noise=0.01, rot_noise=0.002, seed=2)
    res = run_sequence(
        seq, pred, RunConfig(fusion=FusionConfig(network_scale_frames=20)), max_frames=40, progress=False
    )
    assert res.stats["network_scale"] == pytest.approx(0.5, rel=0.05)
    assert res.stats["network_scale_measured"] == pytest.approx(0.5, rel=0.05)
    # the optimized trajectory is in the map's (depth) unit: half of metric
    gt_len = res.ground_truth.path_lengths()[-1]
    assert res.optimized.path_lengths()[-1] == pytest.approx(0.5 * gt_len, rel=0.05)


@pytest.mark.slow
def test_out_of_domain_network_does_not_hurt(seq, geometry_run):
    """A confidently wrong pose network beside a right depth network: the pose network is kept out
    of the graph, the depth network keeps the map, and the result is no worse than the geometry alone."""
    pred = OraclePredictor(seq, depth_scale=0.5, seed=3)
    pred.corrupt = True
    res = run_sequence(seq, pred, RunConfig(), max_frames=N, progress=False)
    _check_trajectory(res, N)
    dom = res.stats["domain_check"]
    assert not dom["in_domain"] and not dom["pose_in_domain"] and dom["depth_in_domain"]
    assert res.stats["mode"] == "full" and not res.stats["network_poses"]
    assert res.sources.count("network") == 0
    assert _ate(res, res.optimized) <= 1.05 * _ate(geometry_run, geometry_run.optimized)


def test_the_start_up_check_shares_features_and_network_inputs(seq, monkeypatch):
    """The frames the domain check reads are detected and resized for the pose network once, and the
    run is the same as when every stage computes its own."""
    from lvo.frontend import FrameFeatures, OrbDetector, prepare_frame
    from lvo.pipeline.networks import NetInputs

    n = 24

    def run():
        pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=1)
        pipe = Pipeline(pred, RunConfig(), name="09")
        for t in range(n):
            pipe.push(seq[t])
        return pipe, pipe.finish()

    pipe, shared = run()
    held = shared.stats["domain_check"]["frames"]  # the frames the check read before it was settled
    assert 1 < held <= pipe._check_frames
    assert (pipe.features.misses, pipe.features.hits) == (n, held)
    assert pipe.net_inputs.calls == n
    monkeypatch.setattr(FrameFeatures, "__call__", lambda self, f: prepare_frame(f, self.config, OrbDetector(self.config)))
    monkeypatch.setattr(NetInputs, "__call__", lambda self, image: self.predictor.prepare_images(image[None])[0])
    _, alone = run()
    assert shared.stats["domain_check"] == alone.stats["domain_check"]
    assert shared.stats["keyframes_list"] == alone.stats["keyframes_list"]
    assert np.array_equal(shared.optimized.poses, alone.optimized.poses)
    assert np.array_equal(shared.raw.poses, alone.raw.poses)


@pytest.mark.parametrize("n", [10, 24])
def test_the_start_up_check_reads_the_held_frames_as_they_come(seq, n):
    """The pipeline compares each pair of the start-up check as its frames arrive; its figures are
    those of the check over the same frames at once, also when the sequence ends before the check has
    all the frames it reads (the decision is then taken at the end, over the frames there)."""
    from lvo.pipeline.domain import check_frames, network_in_domain

    cfg = RunConfig()
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.0, rot_noise=0.0)
    pipe = Pipeline(pred, cfg, name="09")
    assert pipe._check_frames == check_frames(cfg.domain, pred.n_frames) > 10
    for t in range(n):
        pipe.push(seq[t])
    res = pipe.finish()
    at_once = network_in_domain([seq[t] for t in range(n)], pred, cfg.frontend, cfg.domain)
    assert res.stats["domain_check"] == at_once
    assert at_once["pairs"] == min(cfg.domain.pairs, n - pred.n_frames + 1)
    assert at_once["depth_inlier_fraction"] is not None


@pytest.mark.parametrize("case", ["in_domain", "wrong_poses", "nan_poses", "no_depth", "half_depth"])
def test_the_start_up_check_stops_once_its_decision_is_settled(seq, case):
    """The check reads frames only until the remaining pairs can no longer move a median across its
    threshold: its decision is the one the check over every frame it could read takes, on networks
    in their domain, with confidently wrong poses, with depth that explains nothing, and with depth
    that is right on every other pair (a split that only the last pair settles)."""
    from lvo.pipeline.domain import DomainCheck, network_in_domain

    cfg = RunConfig()
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.01, rot_noise=0.002, seed=5)
    if case == "wrong_poses":
        pred.corrupt = True
    elif case == "nan_poses":  # no pose at all: out of domain (a NaN median used to pass the rotation check)
        exact_poses = pred.predict_poses

        def predict_poses(window):
            return np.full_like(exact_poses(window), np.nan)

        pred.predict_poses = predict_poses
    elif case == "no_depth":
        pred.predict_depth = lambda images: np.full((len(images),) + np.shape(images)[1:3], np.nan)
    elif case == "half_depth":  # the depth pairs start at frames 0, 2, 4, ...: every other one inverted
        exact = pred.predict_depth

        def predict_depth(images):
            d = exact(images)
            bad = [pred._find(im) % 4 == 2 for im in images]
            return np.where(np.asarray(bad)[:, None, None], 40.0 / d, d)

        pred.predict_depth = predict_depth
    early = network_in_domain(seq, pred, cfg.frontend, cfg.domain)
    full = DomainCheck(pred, cfg.frontend, cfg.domain)
    for t in range(full.frames_needed):
        full.add(seq[t])
    every = full.result()
    assert every["frames"] == full.frames_needed
    for key in ("in_domain", "pose_in_domain", "depth_in_domain"):
        assert early[key] == every[key], (key, early, every)
    assert early["frames"] <= every["frames"]
    assert early["pose_in_domain"] is (case not in ("wrong_poses", "nan_poses"))
    if case == "half_depth":
        assert early["frames"] == every["frames"], early
    else:  # clear-cut: settled well before the end
        assert early["frames"] < every["frames"], early


@pytest.mark.parametrize("ransac_seed", [0, 1, 2])
def test_the_start_up_check_measures_the_network_against_the_refined_two_view_pose(seq, ransac_seed):
    """With a pose network that predicts the exact relative poses, the check's rotation disagreement
    is the two-view estimate's own error.  The essential-matrix pose refined on its inliers is within
    0.25 deg of the truth on synthetic 09's first pairs (0.137-0.158 over these seeds); OpenCV's
    RANSAC hypothesis alone, which the check compared with before, reads 0.30-0.52 deg."""
    from lvo.pipeline.domain import network_in_domain

    cfg = RunConfig()
    frontend = dataclasses.replace(cfg.frontend, ransac_seed=ransac_seed)
    exact = OraclePredictor(seq, rot_noise=0.0, trans_noise=0.0)
    dom = network_in_domain(seq, exact, frontend, cfg.domain)
    assert dom["pairs"] == cfg.domain.pairs
    assert dom["rot_deg"] < 0.25, dom
    assert dom["pose_in_domain"] and dom["depth_in_domain"]


@pytest.mark.slow
def test_geometry_only_tracks_real_kitti(kitti_mini):
    """The real KITTI sample at full resolution, ORB features alone: low-parallax triangulation
    (``parallax_without_depth_deg``) keeps the map populated, so tracking holds through the 51
    frames (with the tracker's 1 degree it lost 38 of them) and the graph stays within 2 % of
    the path."""
    seq = KittiOdometrySequence(kitti_mini, "seq1", load_depth=False)
    res = run_sequence(seq, None, RunConfig(), progress=False)
    _check_trajectory(res, len(seq))
    assert res.stats["mode"] == "geometry_only"
    assert res.stats["initializations"] == 1 and res.stats["frames_lost"] <= 3
    assert _ate(res, res.optimized) < 0.02 * res.ground_truth.path_lengths()[-1]


@pytest.mark.slow
def test_optical_flow_holds_the_scale_of_a_monocular_map_on_real_kitti(kitti_mini):
    """Without depth the map's scale lives in its landmarks' tracks.  On the real KITTI sample
    descriptor matching re-finds a landmark in a median of one or two frames; followed by optical
    flow as well (``tracking.flow_without_depth``, the default) the tracks are longer, and over three
    RANSAC seeds the trajectory is closer to the ground truth on every seed (measured: Sim(3) ATE
    0.028-0.032 m against 0.091-0.220 m, over a path of 59.9 m)."""
    seq = KittiOdometrySequence(kitti_mini, "seq1", load_depth=False)
    path = seq.ground_truth.path_lengths()[-1]
    for seed in (0, 1, 2):
        runs = {}
        for flow in (True, False):
            cfg = RunConfig()
            cfg = dataclasses.replace(
                cfg,
                frontend=dataclasses.replace(cfg.frontend, ransac_seed=seed),
                tracking=dataclasses.replace(cfg.tracking, flow_without_depth=flow),
            )
            runs[flow] = run_sequence(seq, None, cfg, progress=False)
        on, off = runs[True], runs[False]
        assert on.stats["mode"] == off.stats["mode"] == "geometry_only"
        assert on.stats["frames_unestimated"] == 0
        assert on.stats["landmarks_followed"] > 0.2 and off.stats["landmarks_followed"] == 0
        assert _ate(on, on.optimized) < _ate(off, off.optimized), seed
        assert _ate(on, on.optimized) < 0.001 * path, (seed, _ate(on, on.optimized), path)


class _Faulty:
    """A sequence with black and saturated frames and a network that sometimes outputs NaN."""

    def __init__(self, seq, bad):
        self.seq, self.bad = seq, bad
        self.name, self.dir, self.times, self.ground_truth = seq.name, seq.dir, seq.times, seq.ground_truth

    def __len__(self):
        return len(self.seq)

    def __getitem__(self, i):
        f = self.seq[i]
        if i in self.bad:
            value = 0 if i % 2 else 255
            f = dataclasses.replace(f, image=np.full_like(f.image, value / 255.0), gray=np.full_like(f.gray, value))
        return f


class _NaNPredictor(OraclePredictor):
    def predict_poses(self, window):
        out = super().predict_poses(window)
        ids = [1_000_003 if i is None else i for i in map(self._find, window)]
        if np.random.default_rng([self.seed, 99, *ids]).random() < 0.2:  # a function of the window
            out[0, 0, 3] = np.nan
        return out

    def predict_depth(self, images):
        d = super().predict_depth(images)
        d[:, :10] = np.nan
        return d


@pytest.mark.slow
def test_faults_never_reach_gtsam(seq):
    bad = set(range(20, 26)) | {40}
    fs = _Faulty(seq, bad)
    pred = _NaNPredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=4)
    pred._index = {}
    res = run_sequence(fs, pred, RunConfig(), max_frames=N, progress=False)
    _check_trajectory(res, N)
    st = res.stats
    assert st["frames_lost"] >= len(bad) - 1
    assert set(st["lost_frames"]) >= bad - {20}
    assert st["network_failures"] > 0
    assert st["failed_updates"] == 0
    assert _ate(res, res.optimized) < 0.05 * res.ground_truth.path_lengths()[-1]


@pytest.mark.parametrize(
    "text, message",
    [
        ("tracker:\n  keyframe_every: 3\n", "run.yaml: unknown key tracker.keyframe_every"),
        ("landmarks:\n  max_projections: many\n", "run.yaml: landmarks.max_projections: expected an integer"),
        ("frontend:\n  n_features: lots\n", "run.yaml: frontend.n_features: expected an integer"),
        ("frontend:\n  n_features: -5\n", "run.yaml: frontend.n_features must be >= 50, got -5"),
        ("frontend:\n  guided_max_candidates: 0\n", "run.yaml: frontend.guided_max_candidates must be >= 1"),
        ("graph:\n  segment_frames: -3\n", "run.yaml: graph.segment_frames must be >= 0, got -3"),
        ("tracking:\n  nominal_depth: 0\n", "run.yaml: tracking.nominal_depth must be > 0, got 0"),
        ("graph:\n  depth_sigma_a: .nan\n", "run.yaml: graph.depth_sigma_a must be a finite number"),
        ("domain:\n  depth_inlier_fraction: 1.5\n", "run.yaml: domain.depth_inlier_fraction must be <= 1"),
        ("graph:\n  factorization: LU\n", "run.yaml: graph.factorization: 'LU' is not one of"),
        ("fusion: 3\n", "run.yaml: fusion: expected a mapping"),
    ],
)
def test_run_config_refuses_bad_keys(tmp_path, text, message):
    p = tmp_path / "run.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=message):
        load_run_config(p)


def test_config_built_in_code_is_checked_too():
    with pytest.raises(InputError, match="tracking.reinit_after_failures must be >= 1"):
        Pipeline(None, RunConfig(tracking=TrackingConfig(reinit_after_failures=0)))


def test_shipped_run_config_is_the_default():
    path = Path(__file__).resolve().parents[1] / "configs" / "run_default.yaml"
    assert load_run_config(path) == RunConfig() == load_run_config()
    # and the file is exactly what the defaults generate (regenerate: lvo-run --print-config)
    assert path.read_text() == default_yaml()


@pytest.mark.slow
def test_stream_gives_the_same_result_as_run_sequence(seq, full_run):
    """push() frame by frame (the first frames held for the start-up check) gives run_sequence's
    trajectories exactly, and reports every frame with the earlier poses the graph moved."""
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=1)
    pipe = Pipeline(pred, RunConfig(), name="09", report_updates=True)
    estimates = [pipe.push(seq[t]) for t in range(N)]
    res = pipe.finish(seq.ground_truth)
    assert res.stats["mode"] == "full" and pipe.mode is Mode.FULL
    np.testing.assert_array_equal(res.optimized.poses, full_run.optimized.poses)
    np.testing.assert_array_equal(res.raw.poses, full_run.raw.poses)
    held = [e for e in estimates if e.kind == "held"]
    assert len(held) == res.stats["domain_check"]["frames"] - 1 and not any(e.estimated for e in held)
    # the frame that ends the check brings the held frames' poses as updates
    first = estimates[len(held)]
    assert set(range(len(held))) <= set(first.updated)
    later = [e for e in estimates[len(held) + 1 :] if e.kind == "keyframe"]
    assert later and all(e.updated and max(e.updated) < e.index for e in later)
    for e in estimates:
        assert e.T_w.shape == (4, 4) and np.all(np.isfinite(e.T_w))


def test_protocols_hold_for_the_real_types(seq):
    from lvo.nets.inference import NetworkPredictor

    assert isinstance(NetworkPredictor.from_checkpoint(None), Predictor)
    assert isinstance(OraclePredictor(seq), Predictor)
    assert isinstance(seq, Sequence)


def test_ground_plane_height_from_exact_depth(seq):
    """The synthetic camera rides 1.65 m above the road: the plane fitted to its exact depth says so."""
    from lvo.geometry.ground import camera_height

    heights = []
    for i in (0, 20, 40):
        f = seq[i]
        plane = camera_height(f.depth, f.intrinsics.K)
        assert plane is not None and plane.normal[1] > 0.9 and plane.inliers > 0.5
        heights.append(plane.height)
    assert np.median(heights) == pytest.approx(1.65, rel=0.02)
    assert camera_height(np.full((128, 416), 10.0), seq[0].intrinsics.K) is None  # a wall, no ground


@pytest.mark.slow
def test_camera_height_makes_a_half_scale_map_metric(seq):
    """Depth at half the metric scale puts the map in half-metres; --camera-height brings it back."""
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=1)
    res = run_sequence(seq, pred, RunConfig(), max_frames=N, progress=False, camera_height=1.65)
    assert res.stats["metric_keyframes"] >= 3 and res.stats["metric_scale"] == pytest.approx(2.0, rel=0.1)
    gt_len = res.ground_truth.path_lengths()[-1]
    assert res.optimized.path_lengths()[-1] == pytest.approx(gt_len, rel=0.05)
    assert ate(res.ground_truth, res.optimized, align="se3")["rmse"] < 0.02 * gt_len


@pytest.mark.slow
def test_sensor_depth_gives_a_metric_rgbd_run(synth_root):
    """--depth-source sensor with the synthetic world's exact depth and no network: an RGB-D run whose
    motion is metric without any alignment scale (from the first initialization on: the frames before
    it are not estimated yet)."""
    from lvo.geometry import se3

    seq = KittiOdometrySequence(synth_root, "09", load_depth=True)
    res = run_sequence(seq, None, RunConfig(), max_frames=N, progress=False, depth_source="sensor")
    assert res.stats["mode"] == "rgbd" and res.stats["frames_lost"] == 0
    k0 = res.stats["init_frames"][0]  # the frames the first initialization consumed come first
    est, gt = res.optimized.poses, res.ground_truth.poses
    ratio = [
        np.linalg.norm(se3.relative(est[a], est[a + 1])[:3, 3]) / np.linalg.norm(se3.relative(gt[a], gt[a + 1])[:3, 3])
        for a in range(k0, N - 1)
    ]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.02) and np.percentile(ratio, 90) < 1.06


@pytest.mark.parametrize("kind", ["nan", "constant", "noise"])
def test_a_depth_network_without_usable_depth_is_out_of_domain(seq, kind):
    """A depth network that outputs NaN, one value everywhere, or noise at every pixel explains no
    two-view match: the start-up check says out of domain and the run goes geometry first (the first
    two used to pass as in domain; noise, whose every pixel fails the depth sampling's edge test,
    left the check without a depth pair and passed too)."""

    class NoDepth(OraclePredictor):
        def predict_depth(self, images):
            d = super().predict_depth(images)
            if kind == "noise":
                return np.random.default_rng(0).uniform(1.0, 50.0, d.shape)
            return np.full_like(d, np.nan) if kind == "nan" else np.full_like(d, 7.0)

    pred = NoDepth(seq, depth_scale=0.5, trans_noise=0.01, rot_noise=0.002, seed=5)
    pipe = Pipeline(pred, RunConfig(), name="09")
    for t in range(30):
        pipe.push(seq[t])
    dom = pipe.domain
    assert dom["depth_unusable"] > 0 and dom["depth_inlier_fraction"] == 0.0
    assert not dom["depth_in_domain"] and not dom["in_domain"] and pipe.mode is Mode.GEOMETRY_FIRST


def test_geometry_first_still_takes_the_detail_of_a_pose_network_that_passed(seq):
    """Depth out of domain, poses in: the run goes geometry first without network factors, and the
    final trajectory takes its translation detail with the network's (closer to the truth over
    5-frame snippets than the graph's alone)."""
    from lvo.data.trajectory import Trajectory
    from lvo.eval import snippet_ate

    class NoDepth(OraclePredictor):
        def predict_depth(self, images):
            return np.full_like(super().predict_depth(images), np.nan)

    results = {}
    for half in (32, 0):
        cfg = dataclasses.replace(RunConfig(), fusion=dataclasses.replace(FusionConfig(), network_detail_frames=half))
        pred = NoDepth(seq, depth_scale=0.5, trans_noise=0.01, rot_noise=0.002, seed=5)
        pipe = Pipeline(pred, cfg, name="09")
        for t in range(N):
            pipe.push(seq[t])
        results[half] = pipe.finish(seq.ground_truth)
    on, off = results[32], results[0]
    assert on.stats["mode"] == "geometry_first" and not on.stats["network_poses"]
    assert on.stats["domain_check"]["pose_in_domain"]
    assert on.stats["network_detail_frames"] == 32 and on.stats["network_detail_weights"]["halves"][-1] == 32
    assert off.stats["network_detail_weights"] is None
    gt = Trajectory(seq.ground_truth.poses[:N], name="gt")

    def snip(r):
        return snippet_ate(gt, Trajectory(r.optimized.poses, name="x"), fmt="kitti")["mean"]

    assert not np.allclose(on.optimized.poses, off.optimized.poses)
    assert snip(on) < snip(off), (snip(on), snip(off))


@pytest.mark.slow
@pytest.mark.parametrize("lose", [None, 13], ids=["tracked", "one_lost_backwards"])
def test_frames_before_the_first_map_are_recovered(kitti_mini, tmp_path, monkeypatch, lose):
    """A late first map on real KITTI (the initializer made to find no pair in the first 15 frames):
    the frames it passed over are tracked backwards into its map afterwards (a frame the backward
    tracker loses is localized against the map, and the backward tracker goes on from it), none is
    left unestimated or at the origin, and the trajectory is better for it; without recovery they
    are extrapolated and flagged."""
    from lvo.data.source import open_input
    from lvo.frontend.features import FrontFrame
    from lvo.frontend.initializer import Initializer
    from lvo.frontend.tracker import Tracker
    from lvo.outputs import write_frame_sources

    real_push, real_track = Initializer.push, Tracker.track

    def track(self, frame, T_w_guess=None):
        if isinstance(frame, FrontFrame) and frame.index == lose:  # only the backward tracker gets these
            self.last_frame = frame
            return self._fail(frame, self._guess(T_w_guess), "made to fail")
        return real_track(self, frame, T_w_guess)

    monkeypatch.setattr(Tracker, "track", track)

    def push(self, frame):
        if frame.index >= 15:
            return real_push(self, frame)
        self.frames_pushed += 1
        self.last_frame = self.features(frame)  # what a failed attempt leaves: the frame prepared
        self.last_attempt = None
        return None

    monkeypatch.setattr(Initializer, "push", push)
    seq = open_input(kitti_mini / "sequences" / "seq1")
    runs = {}
    for keep in (100, 0):
        cfg = RunConfig()
        cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, recover_frames=keep))
        runs[keep] = run_sequence(seq, None, cfg, progress=False)
    rec, off = runs[100], runs[0]
    first = rec.sources.index("init")  # the first map's reference frame
    assert first >= 15 and off.sources.index("init") == first
    assert rec.sources[:first] == ["recovered"] * first and rec.stats["frames_unestimated"] == 0
    assert off.sources[:first] == ["unestimated"] * first and off.stats["frames_recovered"] == 0
    for r in runs.values():
        assert len(r.sources) == len(seq)
        assert [i for i, s in enumerate(r.sources) if s == "unestimated"] == r.stats["unestimated_frames"]
        assert r.sources.count("recovered") == r.stats["frames_recovered"]
    # no frame but the first sits at the origin
    dist = np.linalg.norm(rec.optimized.poses[1:, :3, 3], axis=1)
    assert dist.min() > 1e-6
    assert _ate(rec, rec.optimized) < 0.5 * _ate(off, off.optimized)
    for r, name in ((rec, "recovered"), (off, "unestimated")):
        write_frame_sources(tmp_path / "f.csv", r)
        lines = (tmp_path / "f.csv").read_text().splitlines()
        assert lines[0] == "frame,timestamp,source" and len(lines) == len(seq) + 1
        assert all(line.endswith("," + name) for line in lines[1 : first + 1])


@pytest.mark.parametrize("n_fail", [4, 2], ids=["reinitialized", "resumed"])
def test_lost_frames_are_recovered(seq, monkeypatch, n_fail):
    """Tracking is made to fail from frame 30 on: four frames, so the map is rebuilt, or two, so
    tracking resumes on the same map.  The frames lost before the new map's reference (or before the
    frame tracking resumed on) are localized afterwards (flagged "recovered", not "unestimated"),
    close to their true poses, and their relative poses enter the graph; with ``recover_frames: 0``
    only the network's factors reach them."""
    from lvo.frontend.features import FrontFrame
    from lvo.frontend.tracker import Tracker
    from lvo.geometry import se3

    fail = set(range(30, 30 + n_fail))
    real_track = Tracker.track

    def track(self, frame, T_w_guess=None):
        if frame.index not in fail or isinstance(frame, FrontFrame):  # the recovery's tracker is not failed
            return real_track(self, frame, T_w_guess)
        ff = self.features(frame)  # what a real failure leaves: the frame prepared, no pose
        self.last_frame = ff
        return self._fail(ff, self._guess(T_w_guess), "made to fail")

    monkeypatch.setattr(Tracker, "track", track)
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=1)
    runs = {}
    for keep in (100, 0):
        cfg = RunConfig()
        cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, recover_frames=keep))
        runs[keep] = run_sequence(seq, pred, cfg, max_frames=N, progress=False)
    on, off = runs[100], runs[0]
    reinit = n_fail > 2  # the default re-initializes after three failures in a row
    assert on.stats["initializations"] == off.stats["initializations"] == 1 + reinit
    # the frame they were localized from: the lost frame the new map was built from, or the next one
    ref = 29 + n_fail if reinit else 30 + n_fail
    lost = [i for i in on.stats["lost_frames"] if i < ref]
    assert lost == list(range(30, ref)) and on.stats["lost_frames"] == off.stats["lost_frames"]
    assert [on.sources[i] for i in lost] == ["recovered"] * len(lost) and on.stats["frames_unestimated"] == 0
    assert all(off.sources[i] in ("network", "unestimated") for i in lost)  # no PnP pose without it
    # their poses relative to the reference's, against the ground truth's (the direction: up to scale)
    def errors(r):
        G, P = r.ground_truth.poses, r.optimized.poses
        rot, cos = [], []
        for i in lost:
            T, T_gt = se3.relative(P[i], P[ref]), se3.relative(G[i], G[ref])
            rot.append(np.degrees(se3.rotation_angle(se3.invert(T_gt) @ T)))
            cos.append(T[:3, 3] @ T_gt[:3, 3] / np.linalg.norm(T[:3, 3]) / np.linalg.norm(T_gt[:3, 3]))
        return np.array(rot), np.array(cos)

    rot_on, cos_on = errors(on)
    rot_off, _ = errors(off)
    assert np.all(rot_on < 1.0) and np.all(cos_on > 0.95), (rot_on, cos_on)
    if reinit:  # across a new map the bridge and the network alone place them worse
        assert rot_on.mean() < rot_off.mean(), (rot_on, rot_off)
    assert _ate(on, on.optimized) <= 1.05 * _ate(off, off.optimized)


def test_measured_noise_recovers_each_sources_noise():
    """Two independent noisy measurements of a smoothly varying relative motion: the noise of each
    is recovered from the two alone (no ground truth), per tangent component."""
    from lvo.geometry import se3
    from lvo.pipeline.weighting import MeasuredNoise

    rng = np.random.default_rng(3)
    sig_net = np.array([0.0005, 0.0008, 0.0005, 0.002, 0.001, 0.004])
    sig_geo = np.array([0.002, 0.003, 0.0015, 0.006, 0.004, 0.01])
    noise = MeasuredNoise(window=400, min_samples=20)
    for t in range(1, 401):
        # a car-like motion: forward, turning slowly
        yaw = 0.01 * np.sin(t / 30.0)
        true = np.array([0.0, yaw, 0.0, 0.02 * yaw, 0.0, 1.0 + 0.1 * np.sin(t / 50.0)])

        def pose(x):
            return se3.make(se3.so3_exp(x[:3]), x[3:])

        noise.observe(t, pose(true + rng.normal(0, sig_net)), pose(true + rng.normal(0, sig_geo)))
    assert noise.ready()
    np.testing.assert_allclose(noise.geo, sig_geo, rtol=0.25)
    # the network's is what the disagreement leaves over: coarser where it is the smaller noise, but
    # it tells the more precise source
    assert np.all(noise.net < noise.geo)
    assert np.all(noise.net > 0.8 * sig_net) and np.all(noise.net < 2.5 * sig_net)
    # a gap in the pairs is not differenced across
    noise.observe(1000, pose(true), pose(true))
    assert np.all(np.isfinite(noise.geo))


def test_network_detail_takes_the_smooth_network_locally_and_the_graph_at_large():
    """A graph trajectory right at large but jittery step to step, a network smooth but drifting:
    the detail stage beats both over 5-frame snippets and keeps the graph's accuracy at large."""
    from lvo.data.trajectory import Trajectory
    from lvo.eval import snippet_ate
    from lvo.geometry import se3
    from lvo.pipeline.detail import network_detail

    rng = np.random.default_rng(0)
    n = 300
    yaw = np.cumsum(0.01 * np.sin(np.arange(n) / 40.0))
    truth = np.array([se3.make(se3.so3_exp(np.array([0.0, y, 0.0])), np.zeros(3)) for y in yaw])
    steps = se3.relative(truth[:-1], truth[1:])
    steps[:, :3, 3] = np.array([0.0, 0.0, 1.0]) + 0.1 * np.sin(np.arange(n - 1) / 25.0)[:, None] * [0, 0, 1]
    truth = se3.chain(steps)
    graph = truth.copy()
    graph[1:, :3, 3] += rng.normal(0, 0.05, (n - 1, 3))  # right at large, jittery locally
    net_steps = steps.copy()
    net_steps[:, :3, 3] *= 0.5  # another unit
    drift = se3.make(se3.so3_exp(np.array([0.0, 0.004, 0.0])), np.zeros(3))
    net_steps = np.array([drift @ s for s in net_steps])  # a slow heading drift
    network = se3.chain(net_steps)
    t = np.arange(n, dtype=float)
    gt = Trajectory(truth, t, name="gt")

    def figs(P):
        tr = Trajectory(P, t, name="x")
        return _ate_traj(gt, tr), snippet_ate(gt, tr, fmt="kitti")["mean"]

    fused, w = network_detail(graph, net_steps, half=16)
    assert w["halves"] == [1, 2, 4, 8, 16]
    assert np.all(w["network"] >= w["graph"])  # the network is the smoother here, in every band
    (a_f, s_f), (a_g, s_g), (a_n, s_n) = figs(fused), figs(graph), figs(network)
    assert s_f < 0.2 * s_g and s_f < s_n
    assert a_f < a_g and a_f < 0.01 * a_n
    np.testing.assert_array_equal(network_detail(graph, net_steps, half=0)[0], graph)
    # steps the network did not predict keep the graph's
    valid = np.ones(n - 1, bool)
    valid[100:110] = False
    part = network_detail(graph, net_steps, half=16, valid=valid)[0]
    assert np.all(np.isfinite(part)) and figs(part)[1] < s_g


def _ate_traj(gt, est):
    return ate(gt, est, align="sim3")["rmse"]


def test_network_detail_on_a_sequence_shorter_than_its_window():
    from lvo.geometry import se3
    from lvo.pipeline.detail import _moving_average, network_detail

    x = np.arange(12.0).reshape(6, 2)
    avg = _moving_average(x, 10)  # wider than the sequence: the mean of all rows everywhere
    np.testing.assert_allclose(avg, np.tile(x.mean(0), (6, 1)))
    np.testing.assert_allclose(_moving_average(x, 1)[2], x[1:4].mean(0))
    steps = np.tile(se3.make(np.eye(3), np.array([0.0, 0.0, 1.0])), (5, 1, 1))
    P = se3.chain(steps)
    np.testing.assert_allclose(network_detail(P, steps, half=32)[0], P, atol=1e-12)


def test_network_detail_leaves_a_smooth_graph_to_a_jittery_network():
    from lvo.data.trajectory import Trajectory
    from lvo.eval import snippet_ate
    from lvo.geometry import se3
    from lvo.pipeline.detail import network_detail

    rng = np.random.default_rng(1)
    n = 300
    steps = np.tile(se3.make(se3.so3_exp(np.array([0.0, 0.003, 0.0])), np.array([0.0, 0.0, 1.0])), (n - 1, 1, 1))
    truth = se3.chain(steps)
    graph = truth.copy()
    graph[1:, :3, 3] += rng.normal(0, 0.005, (n - 1, 3))  # nearly exact
    net_steps = steps.copy()
    net_steps[:, :3, 3] += rng.normal(0, 0.1, (n - 1, 3))  # white jitter
    fused, w = network_detail(graph, net_steps, half=16)
    assert np.all(w["network"] < 0.2)
    t = np.arange(n, dtype=float)
    gt = Trajectory(truth, t, name="gt")
    s_f = snippet_ate(gt, Trajectory(fused, t, name="f"), fmt="kitti")["mean"]
    s_g = snippet_ate(gt, Trajectory(graph, t, name="g"), fmt="kitti")["mean"]
    assert s_f < 1.5 * s_g


def test_detail_bands_sum_to_the_steps():
    from lvo.pipeline.detail import band_halves, bands

    assert band_halves(32) == [1, 2, 4, 8, 16, 32] and band_halves(5) == [1, 2, 4, 5] and band_halves(0) == []
    x = np.random.default_rng(3).normal(size=(200, 3))
    parts, rest = bands(x, band_halves(32))
    np.testing.assert_allclose(sum(parts) + rest, x, atol=1e-12)


def test_detail_band_weights_are_the_least_squares_estimate_of_the_motion():
    """Two noisy measurements of one band: against the closed form from the true power and noises
    (S/N_g : S/N_n : 1), a band both see clearly is kept whole, a band of noise only is dropped."""
    from lvo.pipeline.detail import band_weights

    rng = np.random.default_rng(4)
    m = 20000
    d = rng.normal(0, 1.0, (m, 1))  # the motion's part, power 1
    g = d + rng.normal(0, 0.5, (m, 1))  # N_g = 0.25
    n = d + rng.normal(0, 1.0, (m, 1))  # N_n = 1
    a, b = band_weights(g, n)
    den = 1 + 1 / 0.25 + 1 / 1.0
    assert a[0] == pytest.approx(4 / den, abs=0.03) and b[0] == pytest.approx(1 / den, abs=0.03)
    # the estimate beats either measurement and the plain mean
    est = a * g + b * n
    mse = lambda x: float(np.mean((x - d) ** 2))  # noqa: E731
    assert mse(est) < min(mse(g), mse(n), mse((g + n) / 2))
    clear = d + rng.normal(0, 0.01, (m, 1))
    a, b = band_weights(clear, d + rng.normal(0, 0.01, (m, 1)))
    assert a[0] + b[0] > 0.99
    a, b = band_weights(rng.normal(size=(m, 1)), rng.normal(size=(m, 1)))
    assert a[0] + b[0] < 0.05
    a, b = band_weights(g[:5], n[:5])  # too few to tell: the graph's as it is
    assert (a[0], b[0]) == (1.0, 0.0)


def test_network_detail_keeps_real_motion_and_drops_shared_noise():
    """A weaving path (a real 12-step oscillation) seen by a graph and a network, each with white
    step noise: the fused steps are closer to the truth than either, over snippets and at large."""
    from lvo.data.trajectory import Trajectory
    from lvo.eval import snippet_ate
    from lvo.geometry import se3
    from lvo.pipeline.detail import network_detail

    rng = np.random.default_rng(5)
    n = 400
    k = np.arange(n - 1)
    steps = np.tile(np.eye(4), (n - 1, 1, 1))
    steps[:, :3, 3] = np.stack([0.3 * np.sin(2 * np.pi * k / 12), np.zeros(n - 1), np.ones(n - 1)], axis=1)
    truth = se3.chain(steps)
    noisy = []
    for sd in (0.05, 0.08):
        s = steps.copy()
        s[:, :3, 3] += rng.normal(0, sd, (n - 1, 3))
        noisy.append(se3.chain(s))
    graph, network = noisy
    fused, w = network_detail(graph, se3.relative(network[:-1], network[1:]), half=32)
    t = np.arange(n, dtype=float)
    gt = Trajectory(truth, t, name="gt")

    def snip(P):
        return snippet_ate(gt, Trajectory(P, t, name="x"), fmt="kitti")["mean"]

    assert snip(fused) < 0.8 * min(snip(graph), snip(network))
    assert _ate_traj(gt, Trajectory(fused, t, name="f")) < _ate_traj(gt, Trajectory(graph, t, name="g"))
    # the band of the weave is kept (the x weights of the 4- and 8-step bands sum to nearly 1), the
    # y axis (no motion, noise only) is dropped
    x = w["graph"][:, 0] + w["network"][:, 0]
    assert x[2] > 0.8 and x[3] > 0.8
    assert np.all(w["graph"][:, 1] + w["network"][:, 1] < 0.3)


def test_network_detail_keeps_the_graph_s_wide_bands_on_a_short_sequence():
    """51 frames of a slow S-bend seen by a good graph and a poor network (independent, drifting
    errors): the 8- to 32-step bands hold 1.5-6 independent samples each, too few to tell the bend
    from noise, and are kept as the graph has them instead of being shrunk with the real motion in
    them (which made kitti_mini seq1's ATE worse on 9 of 10 RANSAC seeds, and these paths' up to 26
    times the graph's)."""
    from lvo.data.trajectory import Trajectory
    from lvo.geometry import se3
    from lvo.pipeline.detail import MIN_BAND_SAMPLES, band_halves, network_detail

    n = 51
    k = np.arange(n - 1)
    steps = np.tile(np.eye(4), (n - 1, 1, 1))
    steps[:, :3, 3] = np.stack([0.25 * np.sin(2 * np.pi * k / 50), np.zeros(n - 1), np.ones(n - 1)], axis=1)
    t = np.arange(n, dtype=float)
    gt = Trajectory(se3.chain(steps), t, name="gt")
    halves = band_halves(32)
    wide = [i for i, h in enumerate(halves) if (n - 1) < MIN_BAND_SAMPLES * h]
    assert [halves[i] for i in wide] == [8, 16, 32]
    for seed in range(6):
        rng = np.random.default_rng(seed)
        g = steps.copy()
        g[:, :3, 3] += rng.normal(0, 0.01, (n - 1, 3))
        q = steps.copy()
        q[:, :3, 3] += rng.normal(0, 0.1, (n - 1, 3)) + np.cumsum(rng.normal(0, 0.05, (n - 1, 3)), axis=0)
        graph = se3.chain(g)
        fused, w = network_detail(graph, q, half=32)
        np.testing.assert_array_equal(w["graph"][wide], 1.0)
        np.testing.assert_array_equal(w["network"][wide], 0.0)
        ratio = _ate_traj(gt, Trajectory(fused, t, name="f")) / _ate_traj(gt, Trajectory(graph, t, name="g"))
        assert ratio < 1.5, (seed, ratio)


def test_a_pipeline_runs_blas_on_one_thread():
    """Constructing a pipeline puts numpy's (and scipy's) BLAS on one thread, whatever it was."""
    from threadpoolctl import threadpool_info, threadpool_limits

    import scipy.linalg  # noqa: F401  (scipy's own OpenBLAS loaded)

    threadpool_limits(limits=2, user_api="blas")
    Pipeline(None, RunConfig())
    blas = [i for i in threadpool_info() if i["user_api"] == "blas"]
    assert blas and all(i["num_threads"] == 1 for i in blas), blas


@pytest.mark.slow
def test_a_stream_reports_the_recovered_frames_once_the_map_exists(kitti_mini):
    """Pushed one by one, the frames before a late first map come back "pending" with no estimate,
    and their recovered poses arrive in ``updated`` when the map is built; the stream ends where
    run_sequence does."""
    from lvo.data.source import open_input

    seq = open_input(kitti_mini / "sequences" / "seq1")
    cfg = RunConfig()
    cfg = dataclasses.replace(cfg, init=dataclasses.replace(cfg.init, min_parallax_deg=1.5))
    pipe = Pipeline(None, cfg, name="seq1", report_updates=True)
    est = [pipe.push(seq[t]) for t in range(20)]
    pending = [e.index for e in est if e.kind == "pending"]
    assert pending and pending == list(range(len(pending))) and not any(est[i].estimated for i in pending)
    first = est[len(pending)]
    assert first.kind == "init" and set(pending) <= set(first.updated)
    res = pipe.finish(seq.ground_truth)
    ref = run_sequence(seq, None, cfg, max_frames=20, progress=False)
    np.testing.assert_array_equal(res.optimized.poses, ref.optimized.poses)
    assert res.sources == ref.sources


def test_the_bridge_over_lost_frames_is_weighted_by_its_measured_disagreement():
    """The constant-velocity bridge takes the configured sigmas until its predictions have been compared
    with PnP, then the network's base sigmas times its disagreement, as the network's factors do: the
    predictor that agreed better with the geometry carries the frames PnP lost."""
    from lvo.geometry import se3
    from lvo.graph import GraphConfig
    from lvo.pipeline.config import WeightingConfig
    from lvo.pipeline.weighting import Weighting

    gc = GraphConfig()
    w = Weighting(WeightingConfig(), gc, FusionConfig(), full=True, use_net=True)
    sig, measured = w.bridge_sigmas(0.2, 2.0)
    assert not measured and np.allclose(sig, [0.2] * 3 + [2.0] * 3)
    assert w.bridge_multiplier() is None

    def pose(yaw, z):
        return se3.make(se3.so3_exp(np.array([0.0, yaw, 0.0])), np.array([0.0, 0.0, z]))

    for k in range(WeightingConfig().min_samples):
        geo = pose(0.03, 1.0)
        w.observe_velocity(pose(0.03 + 0.05, 1.02), geo)  # 0.05 rad, 0.02 m off
        w.observe_pair(pose(0.03 + 0.2, 1.0), geo, t=k + 1)  # the network: 0.2 rad off
    sig, measured = w.bridge_sigmas(0.2, 2.0)
    # multiplier max(1, 0.05 / rot_sigma, 0.02 / trans_sigma) = 5 on the network's base sigmas
    assert measured and w.bridge_multiplier() == pytest.approx(0.05 / gc.rot_sigma)
    np.testing.assert_allclose(sig, [5 * gc.rot_sigma] * 3 + [5 * gc.trans_sigma] * 3)
    net, mult = w.network_sigmas(gc.rot_sigma, gc.trans_sigma)
    assert mult == pytest.approx(0.2 / gc.rot_sigma)
    assert np.all(sig < net * mult)  # the better predictor gets the tighter factor


def test_pnp_translation_is_loosened_beside_the_network_only_while_its_rotations_agree():
    """Beside the pose network's factors the PnP translation is loose so that the network carries the
    map's scale; a network whose rotations disagree with PnP beyond their nominal sigma (scale-free, so
    not the map's drift) loses that trust in proportion."""
    from lvo.geometry import se3
    from lvo.graph import GraphConfig
    from lvo.pipeline.config import WeightingConfig
    from lvo.pipeline.weighting import Weighting

    gc, fu = GraphConfig(), FusionConfig()

    def pose(yaw, z):
        return se3.make(se3.so3_exp(np.array([0.0, yaw, 0.0])), np.array([0.0, 0.0, z]))

    def weighting(rot_err):
        w = Weighting(WeightingConfig(), gc, fu, full=True, use_net=True)
        for k in range(WeightingConfig().min_samples):
            # translations 0.3 m apart: the translation disagreement (scale) does not enter this rule
            w.observe_pair(pose(0.02 + rot_err, 1.3), pose(0.02, 1.0), t=k + 1)
        return w

    alone, fused = fu.geometry_trans_sigma, fu.geometry_trans_sigma_fused
    fresh = Weighting(WeightingConfig(), gc, fu, full=True, use_net=True)
    assert fresh.fused_geometry_trans_sigma(alone, fused) == fused  # nothing measured yet
    assert weighting(0.5 * gc.rot_sigma).fused_geometry_trans_sigma(alone, fused) == pytest.approx(fused)
    w = weighting(4 * gc.rot_sigma)
    assert w.net_rotation_multiplier() == pytest.approx(4.0)
    assert w.fused_geometry_trans_sigma(alone, fused) == pytest.approx(fused / 4)
    assert weighting(50 * gc.rot_sigma).fused_geometry_trans_sigma(alone, fused) == alone


def _recording_pipeline(seq):
    """A pipeline whose pose-window predictions and rotation pairs record the thread that computed
    them: (pipe, predictor, its own window function, the windows' thread names, (t, thread) per pair)."""
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=1)
    pipe = Pipeline(pred, RunConfig(), name="09")
    predicted, paired = [], []
    window = pred.predict_poses_prepared
    pred.predict_poses_prepared = lambda w: predicted.append(threading.current_thread().name) or window(w)
    pairs = pipe.pair_rotations
    assert pairs is not None
    two_view = pairs._rotation
    pairs._rotation = lambda a, b, t: paired.append((t, threading.current_thread().name)) or two_view(a, b, t)
    return pipe, pred, window, predicted, paired


@pytest.mark.parametrize("behind", [False, True])
def test_the_threads_share_the_windows_and_the_pairs(seq, behind):
    """With the main thread never waiting for the worker, the worker predicts every window and
    measures every rotation pair; with it always waiting, the worker leaves both to the main thread.
    Either way each is computed once and the trajectories are the serial run's."""
    from lvo.pipeline.prefetch import Prefetch

    class Forced(Prefetch):
        behind = property(lambda self: self._forced, lambda self, value: None)

        _forced = False

    Forced._forced = behind
    pipe, pred, window, predicted, paired = _recording_pipeline(seq)
    pairs = pipe.pair_rotations
    for frame in Forced(seq, N, pipe, ahead=4).frames():
        pipe.push(frame)
    res = pipe.finish(seq.ground_truth)
    assert len(predicted) == N - pred.n_frames + 1
    assert sorted(t for t, _ in paired) == list(range(pairs.gap, N))
    names = set(predicted) | {name for _, name in paired}
    assert all(name.startswith("lvo-prefetch") != behind for name in names), names
    balance = res.stats["prefetch_balance"]
    assert balance["left_to_pipeline"] == (N if behind else 0) and balance["worker_s"] > 0
    pred.predict_poses_prepared = window
    serial = run_sequence(seq, pred, RunConfig(prefetch=False), max_frames=N, progress=False)
    np.testing.assert_array_equal(res.optimized.poses, serial.optimized.poses)
    np.testing.assert_array_equal(res.raw.poses, serial.raw.poses)


@pytest.mark.parametrize("ahead", [1, 8])
def test_frames_prepared_ahead_change_nothing(seq, full_run, ahead):
    """run_sequence prepares each next frame in a worker thread (its features, the pose network's
    input and the window it ends): the pipeline's own stages then compute none of them, every
    prepared window is used (the start-up check's too), each window and each of the rotation gain's
    two-view pairs is computed once in either thread, and the
    trajectories are those of the serial run (``prefetch: false``)."""
    from lvo.pipeline.prefetch import Prefetch

    pipe, pred, window, predicted, paired = _recording_pipeline(seq)
    pairs = pipe.pair_rotations
    for frame in Prefetch(seq, N, pipe, ahead=ahead).frames():
        pipe.push(frame)
    res = pipe.finish(seq.ground_truth)
    assert pipe.features.misses == 0 and pipe.features.hits >= N
    assert pipe.net_inputs.calls == 0
    assert not pipe._windows_ahead  # each window predicted ahead was taken by its frame
    # every window predicted once (the start-up check's are the run's), and each two-view pair measured
    # once, by whichever thread was free: the worker while it keeps ahead, the pipeline's otherwise
    assert len(predicted) == N - pred.n_frames + 1
    assert sorted(t for t, _ in paired) == list(range(pairs.gap, N))
    predicted.clear()
    serial = run_sequence(seq, pred, RunConfig(prefetch=False), max_frames=N, progress=False)
    assert predicted and not any(name.startswith("lvo-prefetch") for name in predicted)  # one thread, as configured
    assert (res.stats["frames_prepared_ahead"], serial.stats["frames_prepared_ahead"]) == (N, 0)
    assert serial.stats["prefetch_balance"] is None and res.stats["prefetch_balance"]["waited_s"] >= 0
    for r in (res, full_run):  # full_run: run_sequence's default, prepared ahead
        np.testing.assert_array_equal(r.optimized.poses, serial.optimized.poses)
        np.testing.assert_array_equal(r.raw.poses, serial.raw.poses)
        assert r.stats["keyframes_list"] == serial.stats["keyframes_list"]
        assert r.stats["rotation_gain"] == serial.stats["rotation_gain"]


def test_a_map_without_depth_measures_no_rotation_pairs(geometry_run, full_run):
    """The rotation gain is a depth-seeded map's: a run without depth seeding (no network here)
    measures no two-view pair for it and says why, while a depth-aided run measures them."""
    res = geometry_run
    assert res.stats["mode"] == "geometry_only"
    gain = res.stats["rotation_gain"]
    assert gain["pairs"] == 0 and not gain["applied"] and "depth" in gain["skipped"]
    assert full_run.stats["mode"] == "full" and full_run.stats["rotation_gain"]["pairs"] > 0
    assert "skipped" not in full_run.stats["rotation_gain"]


def test_overlapping_predictions_fuse_to_their_chordal_mean_and_spread():
    """fuse_predictions against scipy's rotation mean (the chordal L2 mean) and the spread's definition."""
    from scipy.spatial.transform import Rotation

    from lvo.geometry import se3
    from lvo.pipeline.networks import fuse_predictions

    rng = np.random.default_rng(3)
    base = se3.make(se3.so3_exp(np.array([0.01, 0.04, -0.02])), np.array([0.1, 0.0, 1.0]))
    preds = np.array([base @ se3.vec_to_mat(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3)]) for _ in range(4)])
    T, rot, trans = fuse_predictions(preds)
    ref = Rotation.from_matrix(preds[:, :3, :3]).mean().as_matrix()
    np.testing.assert_allclose(T[:3, :3], ref, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], preds[:, :3, 3].mean(0), atol=1e-12)
    angles = [np.linalg.norm(Rotation.from_matrix(ref.T @ P[:3, :3]).as_rotvec()) for P in preds]
    assert rot == pytest.approx(np.sqrt(np.mean(np.square(angles))), rel=1e-6)
    assert trans == pytest.approx(np.sqrt(np.mean(np.sum((preds[:, :3, 3] - T[:3, 3]) ** 2, 1))), rel=1e-9)
    # about one axis, +-a: the mean is the middle and the spread a
    a = 0.003
    two = [se3.make(se3.so3_exp(np.array([0.0, 0.02 + d, 0.0])), np.zeros(3)) for d in (-a, a)]
    T, rot, trans = fuse_predictions(two)
    np.testing.assert_allclose(se3.so3_log(T[:3, :3]), [0.0, 0.02, 0.0], atol=1e-12)
    assert rot == pytest.approx(a, rel=1e-6) and trans == 0.0
    T, rot, trans = fuse_predictions([base, base])
    np.testing.assert_allclose(T, base, atol=1e-12)
    assert rot < 1e-7 and trans == 0.0
    T, rot, trans = fuse_predictions([base])
    np.testing.assert_allclose(T, base, atol=1e-12)
    assert np.isnan(rot) and np.isnan(trans)


class _OneWindowChanged(OraclePredictor):
    """The oracle, but the window starting at frame ``start`` comes back as ``change(its poses)``."""

    def __init__(self, seq, start, change, **kw):
        super().__init__(seq, **kw)
        self.start, self.change = start, change

    def predict_poses(self, window):
        out = super().predict_poses(window)
        return self.change(out) if self._find(window[0]) == self.start else out


def _turned(poses):
    """Each pose turned by 0.05 rad more about the camera's y axis."""
    from lvo.geometry import se3

    return np.array([T @ se3.make(se3.so3_exp(np.array([0.0, 0.05, 0.0])), np.zeros(3)) for T in poses])


@pytest.mark.slow
def test_each_pair_s_rotation_enters_the_graph_once_weighted_by_the_windows_spread(seq):
    """Under ``fusion.network_rotations: pairs`` the window factors leave the rotations free, and each
    pair gets one rotation factor from the windows' fused predictions; where the windows holding a
    pair disagree, its sigma grows with their spread."""
    from lvo.pipeline.run import FREE_ROT_SIGMA

    off, n = 20, 40
    pred = _OneWindowChanged(seq, off, _turned, depth_scale=0.5, trans_noise=0.05, rot_noise=0.001, seed=1)
    pipe = Pipeline(pred, RunConfig(), name="09")
    for t in range(n):
        pipe.push(seq[t])
    res = pipe.finish(seq.ground_truth)
    assert res.stats["mode"] == "full"
    g = pipe.graph.current
    frame_of = {k: i for i, k in g._nodes.items()}
    net = [r for r in g._factors.values() if r.kind == "between" and r.source == "network"]
    windows = [r for r in net if r.sigmas[0] >= FREE_ROT_SIGMA]
    pairs = [r for r in net if r.sigmas[0] < FREE_ROT_SIGMA]
    # the window factors (adjacent and composed) constrain the translations alone
    assert windows and all(np.all(r.sigmas[3:] < r.sigmas[:3] / 100) for r in windows)
    per_pair = {}
    for r in pairs:
        i, j = (frame_of[k] for k in r.keys)
        assert j == i + 1
        per_pair[i] = per_pair.get(i, 0) + 1
        assert np.all(r.sigmas[3:] > 100 * r.sigmas[:3])  # translation free: the windows carry it
    assert set(per_pair.values()) == {1}, per_pair
    first = min(per_pair)
    assert set(per_pair) == set(range(first, n - 1))  # every pair from the first network factor on, the last ones too
    sigma = {frame_of[r.keys[0]]: r.sigmas[0] for r in pairs}
    # pairs off and off+1 (two 3-frame windows each, one of them 0.05 rad off: spread 0.025 rad)
    for i in (off, off + 1):
        assert sigma[i] == pytest.approx(2.0 * 0.025, rel=0.1), (i, sigma[i])
        assert sigma[i] > 5 * sigma[off + 10]


@pytest.mark.slow
def test_pair_rotations_go_in_once_also_past_a_failed_window(seq, monkeypatch):
    """Each pair's rotation factor goes in exactly once and no later than the last window holding it,
    also where a window fails (the pair then takes the windows that came) and across graph segments."""
    from lvo.graph.segments import SegmentedGraph
    from lvo.graph.smoother import KeyframeGraph
    from lvo.pipeline.run import FREE_ROT_SIGMA

    n, bad = 50, 24
    nan = lambda poses: np.full_like(poses, np.nan)  # noqa: E731
    pred = _OneWindowChanged(seq, bad, nan, depth_scale=0.5, trans_noise=0.05, rot_noise=0.001, seed=1)
    cfg = RunConfig()
    cfg = dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, segment_frames=15))
    pipe = Pipeline(pred, cfg, name="09")
    emitted: list[tuple[int, int]] = []  # (pair, frame it went in at)
    closes: list[int] = []
    frame = [0]
    add = KeyframeGraph.add_between

    def add_between(self, i, j, T, sigmas=None, **kw):
        if kw.get("source") == "network" and sigmas is not None and sigmas[0] < FREE_ROT_SIGMA:
            assert j == i + 1
            emitted.append((i, frame[0]))
        return add(self, i, j, T, sigmas, **kw)

    close = SegmentedGraph.maybe_close

    def maybe_close(self, t):
        kept = close(self, t)
        if kept is not None:
            closes.append(t)
        return kept

    step = pipe._graph_step

    def graph_step(f, *args):  # the frame the graph works on (the start-up check holds the first ones)
        frame[0] = f.index
        return step(f, *args)

    monkeypatch.setattr(KeyframeGraph, "add_between", add_between)
    monkeypatch.setattr(SegmentedGraph, "maybe_close", maybe_close)
    monkeypatch.setattr(pipe, "_graph_step", graph_step)
    for t in range(n):
        pipe.push(seq[t])
    frame[0] = n
    res = pipe.finish(seq.ground_truth)
    assert res.stats["mode"] == "full" and len(closes) >= 2
    pairs = [i for i, _ in emitted]
    assert len(pairs) == len(set(pairs)), sorted(pairs)
    assert set(pairs) == set(range(min(pairs), n - 1))
    assert {bad, bad + 1} <= set(pairs)  # held by the failed window, taken from the others
    w = pred.n_frames
    for i, at in emitted:
        assert at <= i + w - 1  # never later than the last window holding it
