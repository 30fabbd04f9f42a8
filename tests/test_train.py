"""Trainer: a short run on the synthetic world (loss falls, outputs, validation, gtsam check), resume
equivalence, NaN handling, bad input, window data and augmentation, the KITTI raw list tool."""
from __future__ import annotations

import importlib.util
import json
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from lvo.data.synthetic import write_synthetic_dataset
from lvo.data.windows import WindowBatchSampler, WindowDataset, augment_window, odometry_sources
from lvo.errors import InputError
from lvo.geometry import se3, se3_torch
from lvo.geometry.camera import Intrinsics
from lvo.learn import consistency, trainer
from lvo.learn.config import Config, load_train_config
from lvo.nets import checkpoint as ckpt_mod

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_synthetic_dataset(root, [0, 1], frames=14, height=32, width=96, seed=5, progress=False)
    return root


def tiny_config(**over) -> Config:
    cfg = Config()
    cfg = replace(cfg, name="tiny", seed=1,
                  data=replace(cfg.data, sequences=["00", "01"], height=32, width=96, holdout_fraction=0.4,
                               cache=True, workers=0),
                  model=replace(cfg.model, n_frames=3, depth_width=0.125, pose_width=0.125),
                  optim=replace(cfg.optim, batch_size=2, max_steps=3, lr=1e-3),
                  train=replace(cfg.train, log_every=1, checkpoint_every=2, consistency_every=0, threads=1),
                  validation=replace(cfg.validation, every=0, depth_frames=4, snippets=2, loss_windows=4))
    for section, values in over.items():
        cfg = replace(cfg, **{section: replace(getattr(cfg, section), **values)})
    return cfg


def test_short_run_lowers_the_loss_and_writes_everything(synth_root, tmp_path):
    cfg = tiny_config(optim={"max_steps": 14}, model={"direct": True, "target": "centre"},
                      data={"scale_max": 1.0, "flip": False},
                      train={"consistency_every": 7, "checkpoint_every": 7},
                      validation={"every": 14})
    out = tmp_path / "run"
    summary, nets = trainer.train(cfg, out, synth_root, progress=False, return_networks=True)
    assert summary["step"] == 14
    # the held-out validation loss is lower than that of the same networks before training
    torch.manual_seed(cfg.seed)
    d0, p0 = ckpt_mod.build_networks(ckpt_mod.architecture(cfg.model))
    _, val_ds, val, trajs = trainer.build_datasets(cfg, synth_root)
    before = trainer.validation_loss(trainer.Networks(d0, p0, cfg.target_index), cfg, val_ds, torch.device("cpu"))
    after = summary["validation"]
    assert after["val_loss"] < before["val_loss"]
    for key in ("depth_abs_rel", "depth_a1", "snippet_ate", "snippet_ate_mean_odometry"):
        assert np.isfinite(after[key])
    log = [json.loads(s) for s in (out / "log.jsonl").read_text().splitlines()]
    train_rows = [r for r in log if r["event"] == "train"]
    assert [r["step"] for r in train_rows] == list(range(1, 15))
    assert {"loss", "photo", "smooth", "photo_0", "smooth_3", "direct", "valid", "steps_per_s"} <= set(train_rows[0])
    checks = [r for r in log if r["event"] == "consistency"]
    assert len(checks) == 2 and all(r["max_abs_diff"] < 1e-5 for r in checks)
    assert all(np.isfinite(r["direct_rot_deg"]) and np.isfinite(r["direct_trans_frac"]) for r in checks)
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 14 and ck["config"]["model"]["direct"] is True and "optimizer" in ck and "rng" in ck
    assert ck["version"]
    model = torch.load(out / "model.pt", weights_only=True)
    assert set(model) == {"format", "version", "architecture", "input", "depth", "pose"}
    assert (out / "config.yaml").is_file()


def test_resume_continues_exactly(synth_root, tmp_path):
    cfg = tiny_config(optim={"max_steps": 4})
    full = trainer.train(cfg, tmp_path / "full", synth_root, progress=False)
    part = tmp_path / "part"
    trainer.train(cfg, part, synth_root, max_steps=2, progress=False)
    assert torch.load(part / "checkpoint.pt", weights_only=True)["step"] == 2
    # the continuation uses loader workers: batches depend on the step only
    cfg2 = replace(cfg, data=replace(cfg.data, workers=2))
    resumed = trainer.train(cfg2, part, synth_root, resume=True, progress=False)
    assert resumed["step"] == full["step"] == 4
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    b = torch.load(part / "checkpoint.pt", weights_only=True)
    for net in ("depth", "pose"):
        for k in a[net]:
            torch.testing.assert_close(a[net][k], b[net][k], rtol=0, atol=1e-6)
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for k in sa:
        assert int(sa[k]["step"]) == int(sb[k]["step"]) == 4
        torch.testing.assert_close(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"], rtol=1e-5, atol=1e-12)
    la = [json.loads(s)["loss"] for s in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    lb = [json.loads(s)["loss"] for s in (part / "log.jsonl").read_text().splitlines()]
    np.testing.assert_allclose(la, lb, rtol=1e-5)


def test_nan_loss_stops_naming_the_step_and_keeps_the_last_good_checkpoint(synth_root, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = trainer.window_loss

    def poisoned(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 3:
            out["loss"] = out["loss"] * float("nan")
        return out

    monkeypatch.setattr(trainer, "window_loss", poisoned)
    cfg = tiny_config(optim={"max_steps": 5}, train={"checkpoint_every": 1})
    with pytest.raises(trainer.TrainingDiverged, match="step 3") as exc:
        trainer.train(cfg, tmp_path / "nan", synth_root, progress=False)
    assert exc.value.step == 3
    ck = torch.load(tmp_path / "nan" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 2
    assert all(torch.isfinite(v).all() for v in ck["depth"].values() if v.is_floating_point())
    assert not (tmp_path / "nan" / "model.pt").exists()


def _write_yaml(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_bad_input_is_refused_clearly(synth_root, tmp_path, capsys):
    from lvo.cli.train import main

    bad_key = _write_yaml(tmp_path / "k.yaml", "model:\n  n_frame: 3\n")
    with pytest.raises(InputError, match="model.n_frame"):
        load_train_config(bad_key)
    bad_type = _write_yaml(tmp_path / "t.yaml", "optim:\n  lr: fast\n")
    with pytest.raises(InputError, match="optim.lr"):
        load_train_config(bad_type)
    leak = _write_yaml(tmp_path / "l.yaml", "data:\n  sequences: ['00', '09']\n")
    with pytest.raises(InputError, match="09"):
        load_train_config(leak)
    with pytest.raises(SystemExit) as exc:
        main(["--config", str(bad_key), "--data", str(synth_root), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "k.yaml" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no usable sequences"):
        trainer.train(tiny_config(), tmp_path / "o1", empty, progress=False)
    with pytest.raises(InputError, match="longer than sequence"):
        trainer.train(tiny_config(model={"n_frames": 12}), tmp_path / "o2", synth_root, progress=False)
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()
    # resume: nothing to resume from; then an architecture that does not match the checkpoint
    with pytest.raises(InputError, match="no checkpoint"):
        trainer.train(tiny_config(), tmp_path / "o3", synth_root, resume=True, progress=False)
    trainer.train(tiny_config(optim={"max_steps": 1}), tmp_path / "o4", synth_root, progress=False)
    with pytest.raises(InputError, match="already holds a checkpoint"):
        trainer.train(tiny_config(optim={"max_steps": 2}), tmp_path / "o4", synth_root, progress=False)
    with pytest.raises(InputError, match="architecture does not match") as exc:
        trainer.train(tiny_config(optim={"max_steps": 2}, model={"depth_width": 0.25}), tmp_path / "o4",
                      synth_root, resume=True, progress=False)
    assert "checkpoint.pt" in str(exc.value)


def test_consistency_check_agrees_with_gtsam_and_catches_a_wrong_composition(monkeypatch):
    rng = np.random.default_rng(4)
    A = torch.from_numpy(se3.vec_to_mat(rng.normal(0, 0.2, (3, 4, 6)))).float()
    direct = se3_torch.compose_window(A)[:, 1:] @ se3_torch.vec_to_mat(torch.tensor([0.0, 0, 0.05, 0, 0.01, 0]))
    for target in (0, 2):
        out = consistency.window_check(A, target, direct)
        assert out["max_abs_diff"] < 1e-5 and out["graph_error"] < 1e-9
        assert out["direct_rot_deg"] > 0.1 and out["direct_trans_frac"] > 0
    # a composition in the wrong order (right to left) is caught
    monkeypatch.setattr(consistency, "poses_to_target",
                        lambda adj, t: torch.cat([torch.eye(4).expand(adj.shape[0], 1, 4, 4),
                                                  torch.stack([adj[:, 0], adj[:, 1] @ adj[:, 0],
                                                               adj[:, 2] @ adj[:, 1] @ adj[:, 0],
                                                               adj[:, 3] @ adj[:, 2] @ adj[:, 1] @ adj[:, 0]], 1)], 1))
    with pytest.raises(consistency.ConsistencyError):
        consistency.window_check(A, 0)


def test_window_dataset_and_augmentation(synth_root):
    src = odometry_sources(synth_root, ["00"])
    ds = WindowDataset(src, 3, 32, 96, augment=False, cache=False)
    item = ds[(0, 0)]
    assert item["images"].shape == (3, 3, 32, 96) and item["K"].shape == (3, 3)
    assert len(ds) == 14 - 2
    np.testing.assert_allclose(item["K"].numpy(), src[0].intrinsics.resized(96, 32).K, rtol=1e-6)
    # augmented intrinsics follow the image: a dot seen along ray r lands at K_aug r (x mirrored on a flip)
    H, W = 40, 120
    K = Intrinsics(100.0, 95.0, 61.0, 18.0, W, H)
    frames = np.zeros((2, H, W, 3), np.uint8)
    u, v = 80, 25
    cv2.circle(frames[0], (u, v), 1, (255, 255, 255), -1)
    frames[1] = frames[0]
    ray = np.linalg.inv(K.K) @ np.array([u, v, 1.0])
    flips = set()
    for seed in range(12):
        rng = np.random.default_rng(seed)
        out, Ka = augment_window(frames, K, rng, scale_max=1.15, flip=True)
        assert out.shape == frames.shape and np.array_equal(out[0], out[1])
        ys, xs = np.nonzero(out[0, ..., 0] > 100)
        found = np.array([xs.mean(), ys.mean()])
        for sign in (1, -1):
            r = ray * np.array([sign, 1, 1])
            p = Ka.K @ r
            if np.linalg.norm(p[:2] - found) < 1.5:
                flips.add(sign)
                break
        else:
            pytest.fail(f"dot at {found}, not where the augmented intrinsics put it")
    assert flips == {1, -1}  # both flipped and unflipped windows occurred


def test_batch_sampler_is_a_function_of_the_step():
    a = WindowBatchSampler(50, 4, seed=3)
    b = WindowBatchSampler(50, 4, seed=3, start_step=7)
    it = iter(b)
    assert next(it) == a.batch(7)
    ranks = [WindowBatchSampler(50, 4, seed=3, rank=r, world_size=2).batch(5) for r in range(2)]
    assert sorted(ranks[0] + ranks[1]) == sorted(a.batch(5))
    epoch = [k[0] for s in range(0, 50 // 2) for k in WindowBatchSampler(50, 2, seed=1).batch(s)]
    assert sorted(epoch) == list(range(50))  # one epoch visits every window once


def test_configs_in_the_repo_load():
    for name in ("kitti_3frame", "kitti_5frame", "synthetic_cpu"):
        cfg = load_train_config(REPO / "configs" / f"{name}.yaml")
        assert cfg.optim.batch_size >= 1
    paper = load_train_config(REPO / "configs" / "kitti_3frame.yaml")
    assert (paper.optim.lr, paper.optim.beta1, paper.optim.batch_size) == (2e-4, 0.9, 4)
    assert (paper.data.height, paper.data.width, paper.model.target) == (128, 416, "first")
    assert not (paper.loss.ssim or paper.loss.min_reprojection or paper.loss.automask or paper.loss.edge_aware_smoothness)
    assert paper.loss.smooth_weight == 0.5 and paper.model.depth_width == 1.0
    assert load_train_config(REPO / "configs" / "kitti_5frame.yaml").model.n_frames == 5
    assert load_train_config(REPO / "configs" / "synthetic_cpu.yaml").model.depth_width == 0.25


# ----------------------------------------------------------------------------- KITTI raw lists
def _load_tool():
    spec = importlib.util.spec_from_file_location("prepare_kitti_raw", REPO / "tools" / "prepare_kitti_raw.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["prepare_kitti_raw"] = mod
    spec.loader.exec_module(mod)
    return mod


def _fake_drive(date_dir: Path, drive: str, n: int, static: set[int], oxts: bool):
    rng = np.random.default_rng(abs(hash(drive)) % 2 ** 32)
    noise = cv2.GaussianBlur(rng.random((60, 400)).astype(np.float32), (0, 0), 2)
    base = cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    x = 0
    for cam in (2, 3):
        (date_dir / drive / f"image_{cam:02d}" / "data").mkdir(parents=True, exist_ok=True)
    if oxts:
        (date_dir / drive / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        if i > 0 and i not in static:
            x += 6
        img = np.ascontiguousarray(base[:, x:x + 200])
        for cam in (2, 3):
            cv2.imwrite(str(date_dir / drive / f"image_{cam:02d}" / "data" / f"{i:010d}.png"), img)
        if oxts:
            speed = 0.0 if (i in static or i + 1 in static) else 8.0  # stands still from frame min(static) - 1
            vals = [49.0, 8.4, 110.0, 0, 0, 0, 0, 0, speed, 0.1 * (speed > 0)] + [0.0] * 20
            (date_dir / drive / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(map(str, vals)))


def test_prepare_kitti_raw_on_a_fake_tree(tmp_path):
    tool = _load_tool()
    root = tmp_path / "raw"
    calib = "P_rect_02: 700 0 100 0 0 700 30 0 0 0 1 0\nP_rect_03: 700 0 100 -380 0 700 30 0 0 0 1 0\n"
    for date in ("2011_09_26", "2011_09_30"):
        (root / date).mkdir(parents=True)
        (root / date / "calib_cam_to_cam.txt").write_text("calib_time: x\n" + calib)
    # frames 3..5 of drive 0001 stand still (detected by optical flow: no oxts)
    _fake_drive(root / "2011_09_26", "2011_09_26_drive_0001_sync", 10, {3, 4, 5}, oxts=False)
    _fake_drive(root / "2011_09_26", "2011_09_26_drive_0005_sync", 8, {6, 7}, oxts=True)
    _fake_drive(root / "2011_09_26", "2011_09_26_drive_0002_sync", 6, set(), oxts=False)   # Eigen test scene
    _fake_drive(root / "2011_09_30", "2011_09_30_drive_0033_sync", 6, set(), oxts=True)    # odometry 09
    res = tool.build_lists(root, purpose="depth", val_fraction=0.0)
    s = res["summary"]
    assert s["excluded_eigen_test_scenes"] == ["2011_09_26_drive_0002"]
    assert s["per_drive"]["2011_09_26/2011_09_26_drive_0001_sync"]["detector"] == "flow"
    assert s["per_drive"]["2011_09_26/2011_09_26_drive_0005_sync"]["detector"] == "oxts"
    kept_0001 = [int(l.split()[2]) for l in res["train"] if "drive_0001" in l and l.split()[1] == "2"]
    assert kept_0001 == [0, 1, 2, 6, 7, 8, 9]
    kept_0005 = [int(l.split()[2]) for l in res["train"] if "drive_0005" in l and l.split()[1] == "3"]
    assert kept_0005 == [0, 1, 2, 3, 4, 5]
    assert any("drive_0033" in l for l in res["train"])  # fine for depth
    assert not any("drive_0002" in l for l in res["train"] + res["val"])
    pose = tool.build_lists(root, purpose="pose", val_fraction=0.5)
    assert pose["summary"]["excluded_odometry_test_drives"] == ["2011_09_30_drive_0033"]
    assert not any("drive_0033" in l for l in pose["train"] + pose["val"])
    train_drives = {l.split()[0] for l in pose["train"]}
    val_drives = {l.split()[0] for l in pose["val"]}
    assert len(val_drives) == 1 and not train_drives & val_drives
    # the CLI writes lists the trainer reads
    assert tool.main([str(root), "--val-fraction", "0"]) == 0
    lines = (root / "lvo_lists" / "train.txt").read_text().splitlines()
    assert lines == res["train"]
    cfg = tiny_config(data={"kind": "kitti_raw", "train_list": "lvo_lists/train.txt", "height": 32, "width": 96,
                            "holdout_fraction": 0.0})
    ds, _, _, _ = trainer.build_datasets(cfg, root)
    assert len(ds) == sum(max(0, len(v) - 2) for v in [[0, 1, 2, 6, 7, 8, 9]] * 2 + [[0, 1, 2, 3, 4, 5]] * 2
                          + [[0, 1, 2, 3, 4, 5]] * 2)
    # and the list excludes the Eigen test scenes of the shipped list (28 scenes)
    assert len(tool.read_scene_list(tool.LISTS / "test_scenes_eigen.txt")) == 28
