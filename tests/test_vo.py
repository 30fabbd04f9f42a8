"""The run-time pipeline end to end on the synthetic world, with stand-in networks (tests/oracle.py)."""
import dataclasses

import numpy as np
import pytest

from lvo import vo
from lvo.data.kitti import KittiOdometrySequence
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
    return vo.run_sequence(seq, None, vo.RunConfig(), max_frames=N, progress=False)


@pytest.fixture(scope="module")
def full_run(seq):
    pred = OraclePredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=1)
    return vo.run_sequence(seq, pred, vo.RunConfig(), max_frames=N, progress=False)


def test_full_pipeline_beats_raw_network_and_geometry(full_run, geometry_run):
    _check_trajectory(full_run, N)
    _check_trajectory(geometry_run, N)
    st = full_run.stats
    assert st["mode"] == "full" and st["domain_check"]["in_domain"]
    assert st["initializations"] == 1 and st["init_frames"][0] >= 2
    assert 3 <= st["keyframes"] < N // 2
    assert st["frames_lost"] == 0 and st["failed_updates"] == 0
    raw, opt, geo = _ate(full_run, full_run.raw), _ate(full_run, full_run.optimized), \
        _ate(geometry_run, geometry_run.optimized)
    assert opt < 0.7 * raw, (opt, raw)
    assert opt < geo, (opt, geo)
    # the path is ~60 m: the fused trajectory stays within about 1 % of it
    assert opt < 0.01 * full_run.ground_truth.path_lengths()[-1]


def test_network_and_depth_scales_are_tied(seq):
    """Depth at half the metric scale and pose translations at twice that (networks trained
    apart): with ``network_scale_frames`` the pipeline measures the pose network's translation
    against the depth-scaled geometry and rescales it."""
    pred = OraclePredictor(seq, depth_scale=0.5, bias=2.0, trans_noise=0.01, rot_noise=0.002, seed=2)
    res = vo.run_sequence(seq, pred, vo.RunConfig(network_scale_frames=20), max_frames=40, progress=False)
    assert res.stats["network_scale"] == pytest.approx(0.5, rel=0.05)
    assert res.stats["network_scale_measured"] == pytest.approx(0.5, rel=0.05)
    # the optimized trajectory is in the map's (depth) unit: half of metric
    gt_len = res.ground_truth.path_lengths()[-1]
    assert res.optimized.path_lengths()[-1] == pytest.approx(0.5 * gt_len, rel=0.05)


def test_out_of_domain_network_does_not_hurt(seq, geometry_run):
    """A confidently wrong pose network: the geometry must dominate and the result be no worse
    than the geometry alone."""
    pred = OraclePredictor(seq, depth_scale=0.5, seed=3)
    pred.corrupt = True
    res = vo.run_sequence(seq, pred, vo.RunConfig(), max_frames=N, progress=False)
    _check_trajectory(res, N)
    assert not res.stats["domain_check"]["in_domain"]
    assert res.stats["mode"] == "geometry_first"
    assert _ate(res, res.optimized) <= 1.05 * _ate(geometry_run, geometry_run.optimized)


def test_geometry_only_tracks_real_kitti(kitti_mini):
    """The real KITTI sample at full resolution, ORB features alone: low-parallax triangulation
    (``parallax_without_depth_deg``) keeps the map populated, so tracking holds through the 51
    frames (with the tracker's 1 degree it lost 38 of them) and the graph stays within 2 % of
    the path."""
    seq = KittiOdometrySequence(kitti_mini, "seq1", load_depth=False)
    res = vo.run_sequence(seq, None, vo.RunConfig(), progress=False)
    _check_trajectory(res, len(seq))
    assert res.stats["mode"] == "geometry_only"
    assert res.stats["initializations"] == 1 and res.stats["frames_lost"] <= 3
    assert _ate(res, res.optimized) < 0.02 * res.ground_truth.path_lengths()[-1]


class _Faulty:
    """A sequence with black and saturated frames and a network that sometimes outputs NaN."""

    def __init__(self, seq, bad):
        self.seq, self.bad = seq, bad
        self.name, self.times, self.ground_truth = seq.name, seq.times, seq.ground_truth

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
        if self.rng.random() < 0.2:
            out[0, 0, 3] = np.nan
        return out

    def predict_depth(self, images):
        d = super().predict_depth(images)
        d[:, :10] = np.nan
        return d


def test_faults_never_reach_gtsam(seq):
    bad = set(range(20, 26)) | {40}
    fs = _Faulty(seq, bad)
    pred = _NaNPredictor(seq, depth_scale=0.5, trans_noise=0.05, rot_noise=0.01, seed=4)
    pred._index = {}
    res = vo.run_sequence(fs, pred, vo.RunConfig(), max_frames=N, progress=False)
    _check_trajectory(res, N)
    st = res.stats
    assert st["frames_lost"] >= len(bad) - 1
    assert set(st["lost_frames"]) >= bad - {20}
    assert st["network_failures"] > 0
    assert st["failed_updates"] == 0
    assert _ate(res, res.optimized) < 0.05 * res.ground_truth.path_lengths()[-1]


@pytest.mark.parametrize("text, message", [
    ("tracker:\n  keyframe_every: 3\n", "keyframe_every"),
    ("max_projections: many\n", "max_projections"),
    ("frontend:\n  n_features: lots\n", "run.yaml: frontend.n_features: expected an integer"),
    ("frontend:\n  guided_max_candidates: 0\n", "guided_max_candidates must be at least 1"),
])
def test_run_config_refuses_bad_keys(tmp_path, text, message):
    from lvo.errors import InputError

    p = tmp_path / "run.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=message):
        vo.load_run_config(p)


def test_shipped_run_config_is_the_default():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "configs" / "run_default.yaml"
    shipped, builtin = vo.load_run_config(path), vo.load_run_config()
    assert vo.components(shipped) == vo.components(builtin)
    for f in ("batch_lm", "use_network_poses", "use_depth_priors", "geometry_rot_sigma", "geometry_trans_sigma",
              "geometry_trans_sigma_fused", "feedback_landmarks", "keyframe_pose_from_graph", "network_scale_frames", "nominal_depth", "segment_frames", "max_new_landmarks",
              "max_projections", "landmark_prior_ratio", "landmark_prior_ratio_without_depth", "reinit_after_failures", "parallax_without_depth_deg", "weighting"):
        assert getattr(shipped, f) == getattr(builtin, f), f
