"""Networks: architecture (parameter counts, shapes, bounded depth, pose layout), checkpoints and the
run-time inference API."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lvo.errors import InputError
from lvo.geometry import se3_torch
from lvo.nets import checkpoint as ckpt_mod
from lvo.nets.depth import DispNet, count_parameters
from lvo.nets.inference import NetworkPredictor, demo_checkpoint_path
from lvo.nets.pose import PoseNet

torch.set_num_threads(1)

ARCH = {"n_frames": 3, "target": "first", "depth_width": 0.25, "pose_width": 0.25, "direct": True,
        "min_depth": 0.1, "max_depth": 100.0}


def test_dispnet_parameter_counts():
    full = count_parameters(DispNet(1.0))
    assert abs(full - 31.6e6) / 31.6e6 < 0.01  # the paper's DispNet, about 31.6 M
    slim = count_parameters(DispNet(0.25))
    assert 1.5e6 < slim < 2.5e6  # channels / 4 -> parameters / ~16
    # pose nets: SfMLearner's pose trunk without explainability, about 1.6 M
    assert abs(count_parameters(PoseNet(5, 1.0)) - 1.598e6) / 1.598e6 < 0.01
    assert abs(count_parameters(PoseNet(3, 1.0)) - 1.591e6) / 1.591e6 < 0.01


def test_dispnet_scales_and_bounded_depth():
    net = DispNet(0.25, min_depth=0.1, max_depth=100.0)
    torch.nn.init.constant_(net.heads["0"].bias, 50.0)  # drive the sigmoid into saturation
    for H, W in ((64, 208), (37, 61)):
        with torch.no_grad():
            disps = net(torch.rand(2, 3, H, W))
        assert len(disps) == 4
        for s, d in enumerate(disps):
            assert d.shape == (2, 1, -(-H // 2 ** s), -(-W // 2 ** s))
            depth = 1.0 / d
            assert float(depth.min()) >= 0.1 - 1e-6 and float(depth.max()) <= 100.0 + 1e-3
    with torch.no_grad():
        assert torch.allclose(1.0 / net(torch.rand(1, 3, 32, 32))[0], torch.full((1, 1, 32, 32), 0.1), atol=1e-5)


def test_posenet_layout_and_small_unactivated_output():
    net = PoseNet(5, 0.25, direct=True).requires_grad_(False)
    adjacent, direct = net(torch.rand(3, 5, 3, 64, 96))
    assert adjacent.shape == (3, 4, 6) and direct.shape == (3, 3, 6)
    assert float(adjacent.abs().max()) < 0.1  # x 0.01 output scaling
    # no activation on the last layer: a bias can push an output to any sign and size
    with torch.no_grad():
        net.head.bias.fill_(-300.0)
    adjacent, _ = net(torch.rand(1, 5, 3, 64, 96))
    assert torch.allclose(adjacent, torch.full_like(adjacent, -3.0), atol=0.5)
    assert PoseNet(3, 0.25, direct=False)(torch.rand(1, 3, 3, 32, 32))[1] is None
    with pytest.raises(ValueError):
        net(torch.rand(1, 3, 3, 64, 96))


def _save_model(tmp_path, arch=ARCH, size=(32, 96), seed=0):
    torch.manual_seed(seed)
    depth, pose = ckpt_mod.build_networks(arch)
    path = tmp_path / "model.pt"
    ckpt_mod.save(path, ckpt_mod.model_payload(arch, size, depth, pose))
    return path, depth, pose


def test_predictor_round_trip_and_shapes(tmp_path):
    path, depth, pose = _save_model(tmp_path)
    pred = NetworkPredictor.from_checkpoint(path)
    assert (pred.height, pred.width, pred.n_frames) == (32, 96, 3)
    rng = np.random.default_rng(0)
    imgs = rng.random((2, 50, 150, 3), dtype=np.float32)
    d = pred.predict_depth(imgs)
    assert d.shape == (2, 50, 150) and d.dtype == np.float32 and np.all(d >= 0.1 - 1e-6) and np.all(d <= 100.0)
    # at the network resolution, exactly the depth net's finest output
    small = rng.random((1, 32, 96, 3), dtype=np.float32)
    with torch.no_grad():
        ref = (1.0 / depth.eval()(torch.from_numpy(small).permute(0, 3, 1, 2))[0])[0, 0].numpy()
    np.testing.assert_allclose(pred.predict_depth(small)[0], ref, rtol=1e-5)
    window = rng.random((3, 40, 120, 3), dtype=np.float32)
    T = pred.predict_poses(window)
    assert T.shape == (2, 4, 4) and T.dtype == np.float64
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-6)
    np.testing.assert_allclose(T[:, 3], np.broadcast_to([0, 0, 0, 1.0], (2, 4)))
    # matches the pose net on the resized window, in lvo's [t, axis-angle] layout
    x = torch.nn.functional.interpolate(torch.from_numpy(window).permute(0, 3, 1, 2), size=(32, 96), mode="area")
    with torch.no_grad():
        vec, _ = pose.eval()(x[None])
    np.testing.assert_allclose(T, se3_torch.vec_to_mat(vec.double())[0].numpy(), atol=1e-6)
    batch = pred.predict_poses_batch(np.stack([window, window[::-1]]))
    assert batch.shape == (2, 2, 4, 4)
    np.testing.assert_allclose(batch[0], T, atol=1e-6)
    assert pred.predict_direct_batch(window[None]).shape == (1, 1, 4, 4)
    # frames prepared once (as a run does) give the same poses as the whole window
    prepared = [pred.prepare_images(window[i:i + 1])[0] for i in range(3)]
    np.testing.assert_allclose(pred.predict_poses_prepared(prepared), T, atol=1e-6)
    with pytest.raises(ValueError):
        pred.predict_poses_prepared(prepared[:2])


def test_bad_checkpoints_raise_input_error_naming_the_file(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a checkpoint")
    with pytest.raises(InputError) as exc:
        NetworkPredictor.from_checkpoint(junk)
    assert str(junk) in str(exc.value)
    with pytest.raises(InputError):
        NetworkPredictor.from_checkpoint(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(InputError, match="not an lvo checkpoint"):
        NetworkPredictor.from_checkpoint(other)
    # weights of another width under this architecture: refused, naming the file
    path, _, _ = _save_model(tmp_path)
    ck = torch.load(path, weights_only=True)
    wide, _ = ckpt_mod.build_networks({**ARCH, "depth_width": 0.5})
    ck["depth"] = wide.state_dict()
    bad = tmp_path / "mismatch.pt"
    ckpt_mod.save(bad, ck)
    with pytest.raises(InputError, match="does not match") as exc:
        NetworkPredictor.from_checkpoint(bad)
    assert str(bad) in str(exc.value)


def test_checkpoints_hold_only_plain_data(tmp_path):
    path, _, _ = _save_model(tmp_path)
    ck = torch.load(path, weights_only=True)  # must load without running pickled code
    assert ck["format"] == ckpt_mod.MODEL_FORMAT and ck["architecture"] == ARCH
    ckpt_mod.check_architecture(ck["architecture"], ARCH, path)
    with pytest.raises(InputError, match="depth_width"):
        ckpt_mod.check_architecture(ck["architecture"], {**ARCH, "depth_width": 1.0}, path)


def test_rng_state_round_trip():
    import random

    state = ckpt_mod.rng_state()
    a = (torch.rand(3), np.random.rand(3), random.random())
    ckpt_mod.set_rng_state(state)
    b = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


@pytest.mark.skipif(not demo_checkpoint_path().is_file(), reason="demo model not built yet (tools/make_demo_model.py)")
def test_shipped_demo_model():
    assert demo_checkpoint_path().stat().st_size <= 10 * 2 ** 20
    pred = NetworkPredictor.from_checkpoint()
    assert pred.architecture["depth_width"] == 0.25
    img = np.full((1, 128, 416, 3), 0.5, np.float32)
    assert pred.predict_depth(img).shape == (1, 128, 416)
    assert pred.predict_poses(np.repeat(img, pred.n_frames, 0)).shape == (pred.n_frames - 1, 4, 4)
