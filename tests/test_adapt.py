"""Test-time adaptation (lvo.adapt): the loss falls, determinism, guard rails, bounded window sampling,
the saved model, the raw chain against the pipeline's, online adaptation, and the usable-depth check."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lvo.adapt import OnlineAdapter, WindowBank, adapt, adaptation_record, raw_chain, sample_starts, save_adapted
from lvo.adapt import loop as loop_mod
from lvo.data.frames import make_frame
from lvo.data.source import open_input
from lvo.data.synthetic import write_synthetic_dataset
from lvo.errors import InputError
from lvo.geometry import se3_torch
from lvo.geometry.camera import Intrinsics
from lvo.learn.losses import LossOptions, window_loss
from lvo.nets import checkpoint as ckpt_mod
from lvo.nets.inference import NetworkPredictor, demo_checkpoint_path
from lvo.nets.usable import depth_is_usable

torch.set_num_threads(1)
TINY = {"n_frames": 3, "target": "centre", "depth_width": 0.125, "pose_width": 0.125, "direct": False,
        "min_depth": 0.1, "max_depth": 100.0}
FAST = {"batch_size": 2, "eval_windows": 4, "scale_max": 1.0, "flip": False}


@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt_synth")
    write_synthetic_dataset(root, [0], frames=12, height=64, width=208, seed=4, progress=False)
    return open_input(root / "sequences" / "00", depth=True)


def tiny_predictor(seed: int = 0) -> NetworkPredictor:
    torch.manual_seed(seed)
    d, p = ckpt_mod.build_networks(TINY)
    return NetworkPredictor(d, p, 64, 208, TINY, threads=0)


def states(pred) -> dict:
    return {f"{w}.{k}": v.detach().clone() for w, m in (("d", pred.depth_net), ("p", pred.pose_net))
            for k, v in m.state_dict().items()}


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def photometric_reference(pred, bank: WindowBank, count: int) -> float:
    """The mean photometric term over the bank's evaluation windows, computed here from the losses."""
    keys = bank.evaluation_keys(count)
    batch = bank.batch(keys, False, 1.0, False)
    with torch.no_grad():
        disps = pred.depth_net(batch["images"][:, pred.target])
        adj, _ = pred.pose_net(batch["images"])
        terms = window_loss(batch["images"], batch["K"], disps, se3_torch.vec_to_mat(adj), pred.target,
                            LossOptions(smooth_weight=0.01, normalize_smoothness=True))
    return float(terms["photo"])


# ----------------------------------------------------------------------------- offline
def test_adapt_lowers_the_photometric_loss_and_leaves_the_input_alone(synth_seq):
    pred = tiny_predictor()
    before_weights = states(pred)
    res = adapt(synth_seq, pred, steps=12, progress=False, config=FAST)
    rec = res.record
    assert rec["steps"] == 12 and rec["stopped"] is None
    bank = WindowBank.from_sequence(synth_seq, pred, 256, 0)
    assert rec["photometric_before"] == pytest.approx(photometric_reference(pred, bank, 4), rel=1e-5)
    assert rec["photometric_after"] == pytest.approx(photometric_reference(res.predictor, bank, 4), rel=1e-5)
    assert rec["photometric_after"] < rec["photometric_before"]
    assert same(states(pred), before_weights)                 # the given predictor is not touched
    assert not same(states(res.predictor), before_weights)
    assert rec["sequence"]["frames"] == 12 and rec["sequence"]["path"] == str(synth_seq.dir)
    assert rec["windows"] == rec["windows_total"] == 10 and rec["seed"] == 0


def test_adapt_is_deterministic_for_a_seed(synth_seq):
    cfg = {**FAST, "scale_max": 1.15, "flip": True}
    a = adapt(synth_seq, tiny_predictor(), steps=3, seed=5, progress=False, config=cfg)
    b = adapt(synth_seq, tiny_predictor(), steps=3, seed=5, progress=False, config=cfg)
    c = adapt(synth_seq, tiny_predictor(), steps=3, seed=6, progress=False, config=cfg)
    assert same(states(a.predictor), states(b.predictor))
    assert not same(states(a.predictor), states(c.predictor))
    assert a.record["photometric_after"] == b.record["photometric_after"]


def test_a_sequence_shorter_than_one_window_is_refused(synth_seq):
    from lvo.data.source import FrameSelection

    short = FrameSelection(synth_seq, 1, 0, 2)
    with pytest.raises(InputError, match="fewer than one 3-frame window") as exc:
        adapt(short, tiny_predictor(), steps=1, progress=False)
    assert str(synth_seq.dir) in str(exc.value)


def _poison(monkeypatch, at_call: int, factor: float):
    """Make the training loss of the ``at_call``-th training step (1-based) NaN (factor nan) or larger."""
    calls = {"n": 0}
    real = loop_mod.window_loss

    def fake(images, K, disps, adjacent, target, opts, direct=None):
        out = real(images, K, disps, adjacent, target, opts, direct)
        if torch.is_grad_enabled():
            calls["n"] += 1
            if calls["n"] == at_call:
                out = {**out, "loss": out["loss"] * factor, "photo": out["photo"] * factor}
        return out

    monkeypatch.setattr(loop_mod, "window_loss", fake)


@pytest.mark.parametrize("factor, reason", [(float("nan"), "nan"), (1e3, "exploding")])
def test_a_bad_loss_stops_and_keeps_the_last_good_weights(synth_seq, monkeypatch, factor, reason):
    good = adapt(synth_seq, tiny_predictor(), steps=1, progress=False, config=FAST)
    _poison(monkeypatch, 3, factor)
    res = adapt(synth_seq, tiny_predictor(), steps=6, progress=False, config=FAST)
    st = res.record["stopped"]
    # the third step's loss is bad: the weights it was computed with (after step 2) are dropped too
    assert st["reason"] == reason and st["step"] == 3 and st["kept_step"] == 1
    assert "kept the weights after step 1" in st["message"]
    assert res.record["steps"] == 2
    # exactly the weights of an undisturbed one-step adaptation
    assert same(states(res.predictor), states(good.predictor))
    assert np.isfinite(res.record["photometric_after"])


def test_a_bad_first_loss_keeps_the_original_model(synth_seq, monkeypatch):
    pred = tiny_predictor()
    _poison(monkeypatch, 1, float("nan"))
    res = adapt(synth_seq, pred, steps=4, progress=False, config=FAST)
    assert res.record["stopped"]["kept_step"] == 0 and "original weights" in res.record["stopped"]["message"]
    assert same(states(res.predictor), states(pred))


def test_weights_broken_by_the_last_step_are_not_kept(synth_seq, monkeypatch):
    pred = tiny_predictor()
    real_step = torch.optim.Adam.step

    def breaking_step(self, closure=None):
        out = real_step(self, closure)
        with torch.no_grad():
            self.param_groups[0]["params"][0].fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", breaking_step)
    res = adapt(synth_seq, pred, steps=1, progress=False, config=FAST)
    assert res.record["stopped"]["reason"] == "nan" and res.record["stopped"]["kept_step"] == 0
    assert same(states(res.predictor), states(pred)) and np.isfinite(res.record["photometric_after"])


def test_a_time_budget_bounds_the_steps(synth_seq):
    pred = tiny_predictor()
    res = adapt(synth_seq, pred, seconds=1e-9, progress=False, config=FAST)
    assert res.record["steps"] == 0 and same(states(res.predictor), states(pred))
    res = adapt(synth_seq, pred, steps=2, seconds=3600, progress=False, config=FAST)
    assert res.record["steps"] == 2


def test_bad_settings_are_refused(synth_seq):
    with pytest.raises(InputError, match="unknown key lr_max"):
        adapt(synth_seq, tiny_predictor(), steps=1, progress=False, config={"lr_max": 1})
    with pytest.raises(InputError, match="steps"):
        adapt(synth_seq, tiny_predictor(), steps=0, progress=False)
    with pytest.raises(InputError, match="loss.num_scales"):
        adapt(synth_seq, tiny_predictor(), steps=1, progress=False, config={"loss": {"num_scales": 6}})


def test_saved_model_loads_with_checkpoint_and_keeps_its_record(synth_seq, tmp_path):
    res = adapt(synth_seq, tiny_predictor(), steps=2, progress=False, config=FAST)
    path = save_adapted(tmp_path / "adapted.pt", res)
    assert [p.name for p in tmp_path.iterdir()] == ["adapted.pt"]          # nothing half-written left
    loaded = NetworkPredictor.from_checkpoint(path)
    img = np.stack([synth_seq[i].image for i in range(3)])
    np.testing.assert_array_equal(loaded.predict_poses(img), res.predictor.predict_poses(img))
    np.testing.assert_array_equal(loaded.predict_depth(img[:1]), res.predictor.predict_depth(img[:1]))
    rec = adaptation_record(path)
    assert rec["steps"] == 2 and rec["sequence"]["name"] == synth_seq.name and rec["stopped"] is None
    assert torch.load(path, weights_only=True)["format"] == ckpt_mod.MODEL_FORMAT
    with pytest.raises(InputError, match="is a folder"):
        save_adapted(tmp_path, res)
    assert adaptation_record(demo_checkpoint_path()) is None          # the shipped model was never adapted


def test_adapting_from_a_checkpoint_path(synth_seq, tmp_path):
    pred = tiny_predictor()
    path = tmp_path / "tiny.pt"
    ckpt_mod.save(path, ckpt_mod.model_payload(TINY, (64, 208), pred.depth_net, pred.pose_net))
    a = adapt(synth_seq, path, steps=2, progress=False, config=FAST)
    b = adapt(synth_seq, pred, steps=2, progress=False, config=FAST)
    assert same(states(a.predictor), states(b.predictor)) and a.record["source"] == str(path)


# ----------------------------------------------------------------------------- windows of a long drive
class FakeDrive:
    """A long sequence that makes frames on demand and counts the reads."""

    def __init__(self, n: int):
        self.n = n
        self.reads: list[int] = []
        self.name, self.dir = "drive", Path("drive")
        self.intr = Intrinsics(100.0, 100.0, 104.0, 32.0, 208, 64)

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        self.reads.append(i)
        rng = np.random.default_rng(i)
        return make_frame(i, 0.1 * i, rng.integers(0, 255, (64, 208, 3), dtype=np.uint8), self.intr, None)


def test_a_long_drive_is_sampled_across_its_length_in_bounded_memory():
    starts = sample_starts(4541, 5, 256, seed=0)
    assert len(starts) == 256 and starts == sorted(set(starts))
    assert 0 <= starts[0] and starts[-1] <= 4541 - 5
    # one start in each of 256 equal strata: the whole drive is covered
    strata = np.floor(np.array(starts) / ((4541 - 5 + 1) / 256)).astype(int)
    assert sorted(strata.tolist()) == list(range(256))
    assert sample_starts(4541, 5, 256, seed=0) == starts and sample_starts(4541, 5, 256, seed=1) != starts
    assert sample_starts(30, 5, 256, seed=0) == list(range(26))
    drive = FakeDrive(4541)
    pred = NetworkPredictor(*ckpt_mod.build_networks({**TINY, "n_frames": 5}), 64, 208, {**TINY, "n_frames": 5},
                            threads=0)
    bank = WindowBank.from_sequence(drive, pred, 32, seed=0)
    assert len(bank) == 32
    needed = {s + k for s in bank.starts for k in range(5)}
    assert sorted(drive.reads) == sorted(needed) and len(drive.reads) <= 32 * 5   # each needed frame read once
    assert bank.nbytes == len(needed) * 64 * 208 * 3


# ----------------------------------------------------------------------------- the raw chain
def test_raw_chain_is_the_pipelines(synth_seq):
    from lvo.pipeline.networks import PoseWindows

    pred = tiny_predictor(3)
    pw = PoseWindows(pred)
    for t in range(len(synth_seq)):
        pw.push(t, synth_seq[t].image)
    np.testing.assert_allclose(raw_chain(pred, synth_seq), pw.raw_chain(len(synth_seq)), atol=1e-12)


# ----------------------------------------------------------------------------- online
def test_online_adapter_swaps_the_runs_weights_between_frames(synth_seq):
    pred = tiny_predictor()
    original = states(pred)
    ad = OnlineAdapter(pred, FAST, buffer_windows=4, min_windows=2, seed=1)
    taken = []
    for t in range(len(synth_seq)):
        ad.observe(synth_seq[t])
        taken.append(ad.step_budget(steps=1))
        assert ad.windows == min(4, max(0, t - 1))                  # the rolling buffer stays bounded
        assert len(ad.bank.frames) <= 4 + 2
    assert taken == [0, 0, 0] + [1] * (len(synth_seq) - 3)          # no step before 2 windows
    rec = ad.record
    assert rec["steps"] == len(synth_seq) - 3 and rec["frames"] == len(synth_seq) and rec["stopped"] is None
    # the run's predictor now holds exactly the adapter's weights
    now = states(pred)
    assert not same(now, original)
    assert same(now, {f"{w}.{k}": v for w, m in (("d", ad.adaptation.depth), ("p", ad.adaptation.pose))
                      for k, v in m.state_dict().items()})
    # the same calls with the same seed give the same weights
    pred2 = tiny_predictor()
    ad2 = OnlineAdapter(pred2, FAST, buffer_windows=4, min_windows=2, seed=1)
    for t in range(len(synth_seq)):
        ad2.observe(synth_seq[t])
        ad2.step_budget(steps=1)
    assert same(states(pred2), now)
    res = ad.result()
    assert res.payload["adaptation"]["mode"] == "online" and res.predictor is pred


def test_online_adapter_in_a_thread_and_its_guard_rails(synth_seq, monkeypatch):
    pred = tiny_predictor()
    ad = OnlineAdapter(pred, FAST, buffer_windows=8, seed=0)
    for t in range(4):
        ad.observe(synth_seq[t])
    ad.start()
    deadline = 400
    while ad.record["steps"] < 2 and deadline:
        time.sleep(0.05)
        deadline -= 1
    ad.stop()
    assert ad.record["steps"] >= 2 and ad.swaps >= 1
    assert same(states(pred), {f"{w}.{k}": v for w, m in (("d", ad.adaptation.depth), ("p", ad.adaptation.pose))
                               for k, v in m.state_dict().items()})
    # between frames: a NaN loss stops online adaptation and the run gets the last good weights back
    # (those before the step whose loss came out NaN)
    snapshots = []
    for _ in range(2):
        assert ad.step_budget(steps=1) == 1
        snapshots.append(states(pred))
    _poison(monkeypatch, 1, float("nan"))
    assert ad.step_budget(steps=3) == 0
    assert ad.stopped["reason"] == "nan" and same(states(pred), snapshots[0])
    assert ad.step_budget(steps=3) == 0 and not ad.ready


# ----------------------------------------------------------------------------- usable depth
def test_depth_that_is_nan_or_constant_is_not_usable(synth_seq):
    gt = [synth_seq.depth(i) for i in range(3)]
    real = depth_is_usable([np.where(g > 0, g, 50.0) for g in gt])     # the renderer's depth: a street
    assert real and real.log_spread > 1.0 and real.valid_fraction == 1.0
    predicted = depth_is_usable(tiny_predictor().predict_depth(np.stack([synth_seq[i].image for i in range(3)])))
    assert predicted.usable                                   # even an untrained network's depth varies
    nan = depth_is_usable(np.full((3, 64, 208), np.nan))
    assert not nan and "100% of the predicted depth is NaN" in nan.reason
    assert not depth_is_usable(np.full((64, 208), np.inf))
    assert not depth_is_usable(-np.ones((2, 64, 208)))
    flat = depth_is_usable(np.full((2, 64, 208), 7.0))
    assert not flat and "constant" in flat.reason and flat.log_spread == 0.0
    # a sliver of noise on a constant map is still constant
    rng = np.random.default_rng(0)
    assert not depth_is_usable(7.0 * (1 + 1e-4 * rng.standard_normal((64, 208))))
    # a few NaN pixels in a real map are tolerated; half of them are not
    d = np.where(gt[0] > 0, gt[0], 50.0).astype(np.float64)
    some = d.copy()
    some[:2] = np.nan
    assert depth_is_usable(some)
    half = d.copy()
    half[: d.shape[0] // 2] = np.nan
    res = depth_is_usable(half)
    assert not res and res.valid_fraction == pytest.approx(0.5)
    assert res.as_dict()["depth_usable"] is False and res.as_dict()["depth_unusable_reason"]


# ----------------------------------------------------------------------------- real data
def test_adapting_on_the_real_kitti_sample_lowers_its_photometric_loss(kitti_mini):
    seq = open_input(kitti_mini / "sequences" / "seq1", end=16)
    pred = NetworkPredictor.from_checkpoint(None, threads=0)
    res = adapt(seq, pred, steps=6, progress=False, config={"batch_size": 2, "eval_windows": 4})
    assert res.record["photometric_after"] < res.record["photometric_before"]
    assert res.record["windows"] == 12 and res.record["sequence"]["frames"] == 16


def test_settings_file_and_another_input_size(synth_seq, tmp_path):
    from lvo.adapt import AdaptConfig, load_adapt_config

    repo = Path(__file__).resolve().parent.parent
    assert load_adapt_config(repo / "configs" / "adapt_default.yaml") == AdaptConfig()
    bad = tmp_path / "a.yaml"
    bad.write_text("lr: 1.0e-3\nloss:\n  smoth_weight: 1\n")
    with pytest.raises(InputError, match="unknown key loss.smoth_weight") as exc:
        load_adapt_config(bad)
    assert str(bad) in str(exc.value)
    with pytest.raises(InputError, match="height and width go together"):
        adapt(synth_seq, tiny_predictor(), steps=1, progress=False, config={"height": 32})
    pred = tiny_predictor()
    res = adapt(synth_seq, pred, steps=1, progress=False, config={**FAST, "height": 32, "width": 104})
    assert (res.predictor.height, res.predictor.width) == (32, 104) and (pred.height, pred.width) == (64, 208)
    assert res.payload["input"] == {"height": 32, "width": 104}
    save_adapted(tmp_path / "m.pt", res)
    assert NetworkPredictor.from_checkpoint(tmp_path / "m.pt").height == 32
