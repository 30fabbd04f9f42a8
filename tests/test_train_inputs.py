"""lvo-train on any input layout (``data.inputs``), ``--init`` fine-tuning, ``--set`` and ``--sequences``."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from lvo.cli import train as train_cli
from lvo.data.synthetic import write_synthetic_dataset
from lvo.errors import InputError
from lvo.learn import trainer
from lvo.learn.config import (
    Config,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_train_config,
    parse_sequence_list,
)
from lvo.nets import checkpoint as ckpt_mod

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_inputs")
    write_synthetic_dataset(root, [0, 1], frames=10, height=32, width=96, seed=3, progress=False)
    return root


@pytest.fixture(scope="module")
def image_folder(synth_root, tmp_path_factory):
    """Sequence 00's frames as a plain image folder with a camera YAML (its KITTI calibration)."""
    from lvo.data.kitti import KittiOdometrySequence

    seq = KittiOdometrySequence(synth_root, "00")
    folder = tmp_path_factory.mktemp("folder") / "frames"
    folder.mkdir()
    for i, p in enumerate(seq.image_paths):
        shutil.copyfile(p, folder / f"frame{i}.png")
    K = seq.native_intrinsics
    (folder / "camera.yaml").write_text(yaml.safe_dump({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                                                        "width": K.width, "height": K.height}))
    return folder


def tiny(**over) -> Config:
    cfg = Config()
    cfg = replace(cfg, name="tiny", seed=2,
                  data=replace(cfg.data, sequences=["00", "01"], height=32, width=96, holdout_fraction=0.0,
                               scale_max=1.0, flip=False, workers=0),
                  model=replace(cfg.model, n_frames=3, depth_width=0.125, pose_width=0.125),
                  optim=replace(cfg.optim, batch_size=2, max_steps=1, lr=1e-3),
                  train=replace(cfg.train, log_every=1, checkpoint_every=1, consistency_every=0, threads=1),
                  validation=replace(cfg.validation, every=0, loss_windows=0))
    for section, values in over.items():
        cfg = replace(cfg, **{section: replace(getattr(cfg, section), **values)})
    return cfg


def write_cfg(path: Path, cfg: Config) -> Path:
    path.write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    return path


# ----------------------------------------------------------------------------- data.inputs
def test_a_list_of_inputs_of_different_layouts_feeds_the_same_frames(synth_root, image_folder):
    seq00 = synth_root / "sequences" / "00"
    cfg = tiny(data={"inputs": [str(seq00), {"path": str(image_folder)}, {"path": str(seq00), "stride": 2}]})
    cfg = config_from_dict(config_to_dict(cfg), "test")   # typed and checked as a file is
    assert cfg.data.kind == "inputs"                                       # a non-empty list sets the kind
    ds, _, _, trajs = trainer.build_datasets(cfg, None)
    n = cfg.model.n_frames
    assert [len(s) for s in ds.sources] == [10, 10, 5]
    assert len(ds) == (10 - n + 1) + (10 - n + 1) + (5 - n + 1)
    # the image folder is a copy of the KITTI sequence: the same windows, pixel for pixel, the same K
    a = ds[(0, 0)]
    b = ds[(10 - n + 1, 0)]
    assert b["source"] == 1 and b["start"] == 0
    assert torch.equal(a["images"], b["images"]) and torch.allclose(a["K"], b["K"])
    # stride 2 keeps frames 0, 2, 4, ...: the first strided window is frames 0, 2, 4 of the sequence
    c = ds[(2 * (10 - n + 1), 0)]
    assert torch.equal(c["images"][1], ds[(2, 0)]["images"][0])
    assert torch.equal(c["images"][2], ds[(4, 0)]["images"][0])
    # ground truth of the KITTI-layout inputs (one pose per frame) for the mean-odometry baseline
    assert len(trajs) == 2 and trajs[0].shape == (10, 4, 4)


def test_training_on_inputs_runs_and_relative_paths_follow_the_root(synth_root, image_folder, tmp_path):
    cfg = tiny(data={"inputs": ["sequences/00", "sequences/01"], "holdout_fraction": 0.5},
               validation={"every": 1})
    summary = trainer.train(cfg, tmp_path / "run", synth_root, progress=False)
    assert summary["step"] == 1 and np.isfinite(summary["loss"])
    assert np.isfinite(summary["validation"]["snippet_ate"])          # held-out frames of the inputs
    saved = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert saved["data"]["kind"] == "inputs" and saved["data"]["inputs"] == ["sequences/00", "sequences/01"]


def test_inputs_are_refused_clearly(synth_root, tmp_path):
    with pytest.raises(InputError, match="data.inputs is empty"):
        config_from_dict(config_to_dict(tiny(data={"kind": "inputs"})), "t")
    with pytest.raises(InputError, match="test sequence 09"):
        config_from_dict(config_to_dict(tiny(data={"inputs": ["/d/sequences/09"]})), "t")
    with pytest.raises(InputError, match="give one"):
        config_from_dict(config_to_dict(tiny(data={"kind": "kitti_raw", "train_list": "x",
                                                                   "inputs": ["a"]})), "t")
    cfg = tiny(data={"inputs": [str(tmp_path / "nothing_here")]})
    with pytest.raises(InputError, match="input not found"):
        trainer.train(cfg, tmp_path / "run", None, progress=False)
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- --init
@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A model checkpoint of the tiny architecture, with random weights (seed 11)."""
    cfg = tiny()
    torch.manual_seed(11)
    d, p = ckpt_mod.build_networks(ckpt_mod.architecture(cfg.model))
    path = tmp_path_factory.mktemp("init") / "model.pt"
    ckpt_mod.save(path, ckpt_mod.model_payload(ckpt_mod.architecture(cfg.model), (32, 96), d, p))
    return path


def test_init_starts_from_the_weights_with_a_fresh_optimizer_at_step_0(synth_root, model_file, tmp_path):
    cfg = tiny(optim={"lr": 1e-4})
    summary = trainer.train(cfg, tmp_path / "run", synth_root, progress=False, init=model_file)
    assert summary["init"] == str(model_file) and summary["init_format"] == ckpt_mod.MODEL_FORMAT
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    ref = torch.load(model_file, weights_only=True)
    assert ck["step"] == 1 and ck["config"]["train"]["init"] == str(model_file)
    # a fresh Adam's first step moves every weight by at most lr (|m/sqrt(v)| = 1 on step 1): the run
    # started from the file's weights, not from a random initialization, and not from old moments
    moved = 0.0
    for net in ("depth", "pose"):
        for k, w0 in ref[net].items():
            if not w0.is_floating_point():
                continue
            diff = (ck[net][k] - w0).abs().max().item()
            assert diff <= 1e-4 * (1 + 1e-3), (net, k, diff)
            moved = max(moved, diff)
    assert moved > 0.5e-4
    states = ck["optimizer"]["state"]
    assert states and all(int(s["step"]) == 1 for s in states.values())


def test_init_from_a_training_checkpoint_and_the_same_as_train_init(synth_root, model_file, tmp_path):
    cfg = tiny()
    trainer.train(cfg, tmp_path / "a", synth_root, progress=False, init=model_file)
    # a training checkpoint works as --init too, and train.init in the config is the same as the flag
    cfg2 = tiny(train={"init": str(tmp_path / "a" / "checkpoint.pt")}, optim={"max_steps": 1})
    s = trainer.train(cfg2, tmp_path / "b", synth_root, progress=False)
    assert s["init_format"] == ckpt_mod.TRAIN_FORMAT and s["init_step"] == 1
    ck = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 1


def test_init_refusals(synth_root, model_file, tmp_path, capsys):
    other = tiny(model={"n_frames": 5})
    with pytest.raises(InputError, match="n_frames: checkpoint 3, config 5") as exc:
        trainer.train(other, tmp_path / "run", synth_root, progress=False, init=model_file)
    assert str(model_file) in str(exc.value)
    assert not (tmp_path / "run").exists()
    with pytest.raises(InputError, match="give one"):
        trainer.train(tiny(), tmp_path / "run", synth_root, progress=False, init=model_file, resume=True)
    cfg_path = write_cfg(tmp_path / "c.yaml", tiny())
    with pytest.raises(SystemExit) as exc:
        train_cli.main(["--config", str(cfg_path), "--data", str(synth_root), "--out", str(tmp_path / "o"),
                        "--init", str(tmp_path / "missing.pt"), "--no-progress"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "missing.pt: checkpoint not found" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as exc:
        train_cli.main(["--config", str(cfg_path), "--data", str(synth_root), "--out", str(tmp_path / "o"),
                        "--init", str(model_file), "--resume"])
    assert exc.value.code == 2 and "give one" in capsys.readouterr().err


# ----------------------------------------------------------------------------- --set, --sequences
def test_set_types_each_value_by_its_field():
    cfg = apply_overrides(Config(), ["optim.lr=1e-3", "data.flip=false", "data.sequences=[00, 01]",
                                     "optim.grad_clip=null", "optim.lr_decay_steps=[10,20]", "train.device=cpu",
                                     "data.root=/some/where", "name=fine tune"])
    assert cfg.optim.lr == 1e-3 and isinstance(cfg.optim.lr, float)
    assert cfg.data.flip is False and cfg.data.sequences == ["00", "01"]    # strings stay strings
    assert cfg.optim.grad_clip is None and cfg.optim.lr_decay_steps == [10, 20]
    assert cfg.train.device == "cpu" and cfg.data.root == "/some/where" and cfg.name == "fine tune"
    # the later --set wins
    assert apply_overrides(Config(), ["seed=1", "seed=4"]).seed == 4


@pytest.mark.parametrize("item, message", [
    ("data.heigth=3", "unknown key data.heigth (known in data: "),
    ("nope.x=1", "unknown key nope.x (known: name, seed, data"),
    ("optim.lr=fast", "optim.lr: expected a number"),
    ("data.height=12.5", "data.height: expected an integer"),
    ("train.device=tpu", "train.device: 'tpu' is not one of"),
    ("data=3", "data is a section"),
    ("optim.lr.x=1", "optim.lr is a value, not a section"),
    ("optim.lr", "expected section.key=value"),
    ("model.n_frames=1", "model.n_frames: a window needs"),
    ("data.sequences=[00, 09]", "09 are KITTI odometry test sequences"),
])
def test_set_refuses_naming_the_dotted_key(item, message):
    with pytest.raises(InputError, match=None) as exc:
        apply_overrides(Config(), [item])
    assert message in str(exc.value) and str(exc.value).startswith(f"--set {item}: ")


def test_sequences_names_and_ranges(synth_root, tmp_path, capsys):
    assert parse_sequence_list(["00-03"]) == ["00", "01", "02", "03"]
    assert parse_sequence_list(["00,02", "seq1", "005-006", "02"]) == ["00", "02", "seq1", "005", "006"]
    with pytest.raises(InputError, match="end is before the start"):
        parse_sequence_list(["05-01"])
    cfg = apply_overrides(Config(), [], ["00-01"])
    assert cfg.data.sequences == ["00", "01"]
    with pytest.raises(InputError, match="08, 09|09"):
        apply_overrides(Config(), [], ["08-09"])
    with pytest.raises(InputError, match="data.kind is inputs"):
        apply_overrides(Config(), ["data.inputs=[a]"], ["00"])
    # through the CLI: --sequences and --set reach the run's config
    cfg_path = write_cfg(tmp_path / "c.yaml", tiny(data={"sequences": ["00", "01"]}))
    rc = train_cli.main(["--config", str(cfg_path), "--data", str(synth_root), "--out", str(tmp_path / "o"),
                         "--sequences", "01", "--set", "optim.lr=5e-4", "--no-progress"])
    assert rc == 0
    saved = yaml.safe_load((tmp_path / "o" / "config.yaml").read_text())
    assert saved["data"]["sequences"] == ["01"] and saved["optim"]["lr"] == 5e-4
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 1
    with pytest.raises(SystemExit) as exc:
        train_cli.main(["--config", str(cfg_path), "--out", str(tmp_path / "p"), "--set", "loss.ssim=maybe"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--set loss.ssim=maybe: loss.ssim: expected true/false" in err


def test_input_flag_trains_on_any_layout(synth_root, image_folder, tmp_path, capsys):
    cfg_path = write_cfg(tmp_path / "c.yaml", tiny())
    rc = train_cli.main(["--config", str(cfg_path), "--input", str(image_folder), "--out", str(tmp_path / "o"),
                         "--no-progress"])
    assert rc == 0
    saved = yaml.safe_load((tmp_path / "o" / "config.yaml").read_text())
    assert saved["data"]["kind"] == "inputs" and saved["data"]["inputs"] == [str(image_folder.resolve())]


def test_shipped_configs_still_load_and_take_overrides():
    for path in sorted((REPO / "configs").glob("*.yaml")):
        if path.name.startswith(("run_", "adapt_")):   # run and adaptation settings, not training
            continue
        cfg = load_train_config(path)
        assert apply_overrides(cfg, ["seed=3"]).seed == 3
