"""Issue 13, training / checkpoint / synthetic-writer parts: no silent success, no lost output.

Each test is one case of the issue, checked against an independent reference: torch's own
error message (computed here), an uninterrupted training run (bit-for-bit weights and losses),
a freshly written dataset (file lists and bytes), the exact bounds the checkpoint module
documents.  Every refusal must be one line naming the file (and key or line), exit status 2,
and no traceback.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lvo.cli.synth import main as synth_main
from lvo.cli.train import main as train_main
from lvo.data import synthetic
from lvo.data.synthetic import write_synthetic_dataset
from lvo.errors import InputError
from lvo.learn import trainer
from lvo.learn.config import Config, load_train_config
from lvo.nets import checkpoint as ckpt_mod
from lvo.nets.inference import NetworkPredictor
from lvo.outdir import StagedFolder, staging_folders

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


# ----------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "data"
    write_synthetic_dataset(root, [0, 1], frames=14, height=32, width=96, seed=5, progress=False)
    return root


def tiny_config(**over) -> Config:
    cfg = Config()
    cfg = replace(cfg, name="tiny", seed=1,
                  data=replace(cfg.data, sequences=["00", "01"], height=32, width=96, holdout_fraction=0.0,
                               cache=True, workers=0),
                  model=replace(cfg.model, n_frames=3, depth_width=0.125, pose_width=0.125),
                  optim=replace(cfg.optim, batch_size=2, max_steps=4, lr=1e-3),
                  train=replace(cfg.train, log_every=1, checkpoint_every=2, consistency_every=0, threads=1),
                  validation=replace(cfg.validation, every=0))
    for section, values in over.items():
        cfg = replace(cfg, **{section: replace(getattr(cfg, section), **values)})
    return cfg


TINY_YAML = """name: tiny
seed: 1
data: {{sequences: ["00", "01"], height: 32, width: 96, holdout_fraction: 0.0, cache: true, workers: 0}}
model: {{n_frames: 3, depth_width: 0.125, pose_width: 0.125}}
optim: {{batch_size: 2, max_steps: {max_steps}, lr: 1.0e-3}}
train: {{log_every: 1, checkpoint_every: {checkpoint_every}, consistency_every: 0, threads: 1}}
validation: {{every: 0}}
"""


def tiny_yaml(path: Path, max_steps: int = 4, checkpoint_every: int = 2) -> Path:
    path.write_text(TINY_YAML.format(max_steps=max_steps, checkpoint_every=checkpoint_every))
    return path


def assert_refused(exc_info, capsys, *words) -> str:
    """A CLI refusal: exit 2, one line on stderr starting 'error: ', naming every word, no traceback."""
    assert exc_info.value.code == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    return lines[0]


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def torch_message(path: Path) -> list[str]:
    """torch's own message for a file that weights_only loading refuses: its non-empty lines."""
    with pytest.raises(Exception) as exc:
        torch.load(path, weights_only=True)
    return [ln.strip() for ln in str(exc.value).splitlines() if ln.strip()]


def log_steps(path: Path) -> list[int]:
    return [json.loads(ln)["step"] for ln in path.read_text().splitlines()]


def log_losses(path: Path) -> list[float]:
    return [json.loads(ln)["loss"] for ln in path.read_text().splitlines()]


def assert_same_weights(a: Path, b: Path) -> None:
    ca, cb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    assert ca["step"] == cb["step"]
    for net in ("depth", "pose"):
        assert ca[net].keys() == cb[net].keys()
        for k in ca[net]:
            torch.testing.assert_close(ca[net][k], cb[net][k], rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A small, valid model checkpoint (the reference the tampered ones are made from)."""
    arch = {"n_frames": 3, "target": "first", "depth_width": 0.125, "pose_width": 0.125, "direct": False,
            "min_depth": 0.1, "max_depth": 100.0}
    depth, pose = ckpt_mod.build_networks(arch)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    ckpt_mod.save(path, ckpt_mod.model_payload(arch, (32, 96), depth, pose))
    return path


# ----------------------------------------------------------------------------- item 8
LOAD_AND_PREDICT = """
import resource, sys
import numpy as np
limit = 3 << 30
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from lvo.errors import cli_entry
from lvo.nets.inference import NetworkPredictor

@cli_entry
def main():
    pred = NetworkPredictor.from_checkpoint(sys.argv[1])
    pred.predict_depth(np.zeros((1, 16, 16, 3), np.float32))
    print("loaded", pred.height, pred.width)

main()
"""


@pytest.mark.parametrize("section, key, value, named", [
    ("architecture", "depth_width", 64, "architecture.depth_width"),      # 4.8 GB of weights
    ("architecture", "pose_width", 1e9, "architecture.pose_width"),
    ("architecture", "n_frames", 10 ** 7, "architecture.n_frames"),       # a 30-million-channel conv
    ("architecture", "n_frames", 1, "architecture.n_frames"),
    ("architecture", "min_depth", float("nan"), "architecture.min_depth"),
    ("input", None, (100000, 100000), "input.height"),                    # 3.6 TB of activations
    ("input", None, (0, -5), "input.height"),
    ("input", None, (64, "wide"), "input.width"),
])
def test_sizes_in_a_checkpoint_are_bounded_before_anything_is_allocated(model_file, tmp_path, section, key,
                                                                        value, named):
    ck = torch.load(model_file, weights_only=True)
    if section == "input":
        ck["input"] = {"height": value[0], "width": value[1]}
    else:
        ck[section][key] = value
    bad = tmp_path / "tampered.pt"
    torch.save(ck, bad)
    # the real loading path (lvo-run's), in a process whose address space is capped at 3 GB
    res = subprocess.run([sys.executable, "-c", LOAD_AND_PREDICT, str(bad)], capture_output=True, text=True,
                         env=ENV, timeout=120)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    line = res.stderr.strip()
    assert len(line.splitlines()) == 1 and str(bad) in line and named in line, line


def test_honest_bounds_still_load(model_file):
    pred = NetworkPredictor.from_checkpoint(model_file)
    assert (pred.height, pred.width) == (32, 96)
    depth = pred.predict_depth(np.full((1, 20, 30, 3), 0.5, np.float32))
    assert depth.shape == (1, 20, 30) and np.isfinite(depth).all()


@pytest.mark.parametrize("args, named", [
    (["--height", "100000"], "--height"),
    (["--width", "5000"], "--width"),
    (["--frames", "1000000000"], "--frames"),
])
def test_synth_sizes_are_refused_at_once(tmp_path, capsys, monkeypatch, args, named):
    def no_rendering(*a, **k):
        raise AssertionError("rendering started for sizes that should have been refused")

    monkeypatch.setattr(synthetic, "SyntheticSequence", no_rendering)
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exc:
        synth_main([str(out), "--sequences", "0", "--frames", "2", "--no-progress", *args])
    assert_refused(exc, capsys, named)
    assert not out.exists() and not staging_folders(out)


# ----------------------------------------------------------------------------- item 9
def test_an_empty_checkpoint_is_refused_by_name(tmp_path, synth_root, capsys):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty") as exc:
        NetworkPredictor.from_checkpoint(empty)
    assert str(empty) in str(exc.value)
    # lvo-train --resume on a 0-byte checkpoint.pt with nothing to fall back to
    cfg = tiny_yaml(tmp_path / "tiny.yaml")
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(SystemExit) as exc:
        train_main(["--config", str(cfg), "--data", str(synth_root), "--out", str(run), "--resume", "--no-progress"])
    assert_refused(exc, capsys, run / "checkpoint.pt", "empty")


def test_truncated_and_code_holding_checkpoints_keep_torchs_whole_message(model_file, tmp_path):
    truncated = tmp_path / "truncated.pt"
    data = model_file.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    marker = tmp_path / "code-ran"

    class RunsCode:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": ckpt_mod.MODEL_FORMAT, "payload": RunsCode()}, evil)
    for path in (truncated, evil):
        expected = torch_message(path)
        with pytest.raises(InputError) as exc:
            NetworkPredictor.from_checkpoint(path)
        text = str(exc.value)
        assert str(path) in text and "\n" not in text
        for line in expected:  # nothing of torch's explanation is cut
            assert line in text, (line, text)
    assert not marker.exists()
    assert "arbitrary code" in str(exc.value)  # torch's warning about loading without weights_only


@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_resume_falls_back_to_the_previous_checkpoint(synth_root, tmp_path, damage):
    cfg = tiny_config(optim={"max_steps": 6})
    full = tmp_path / "full"
    trainer.train(cfg, full, synth_root, progress=False)
    part = tmp_path / "part"
    trainer.train(cfg, part, synth_root, max_steps=4, progress=False)
    assert torch.load(part / "checkpoint.pt", weights_only=True)["step"] == 4
    assert torch.load(part / "checkpoint.prev.pt", weights_only=True)["step"] == 2
    newest = part / "checkpoint.pt"
    newest.write_bytes(b"" if damage == "empty" else newest.read_bytes()[:4096])
    summary = trainer.train(cfg, part, synth_root, resume=True, progress=False)
    assert summary["step"] == 6
    assert_same_weights(full / "checkpoint.pt", part / "checkpoint.pt")
    assert log_steps(part / "log.jsonl") == list(range(1, 7))
    np.testing.assert_allclose(log_losses(part / "log.jsonl"), log_losses(full / "log.jsonl"), rtol=1e-5)
    assert (part / "checkpoint.bad.pt").stat().st_size == (0 if damage == "empty" else 4096)


def test_a_truncated_last_log_line_is_repaired_on_resume(synth_root, tmp_path):
    cfg = tiny_config(optim={"max_steps": 4}, train={"checkpoint_every": 2})
    full = tmp_path / "full"
    trainer.train(cfg, full, synth_root, progress=False)
    part = tmp_path / "part"
    trainer.train(cfg, part, synth_root, max_steps=2, progress=False)
    # a kill while writing step 3's line: the first half of that line, no newline
    line3 = (full / "log.jsonl").read_text().splitlines()[2]
    with open(part / "log.jsonl", "a") as fh:
        fh.write(line3[: len(line3) // 2])
    with pytest.raises(json.JSONDecodeError):
        [json.loads(s) for s in (part / "log.jsonl").read_text().splitlines()]
    trainer.train(cfg, part, synth_root, resume=True, progress=False)
    assert log_steps(part / "log.jsonl") == [1, 2, 3, 4]
    np.testing.assert_allclose(log_losses(part / "log.jsonl"), log_losses(full / "log.jsonl"), rtol=1e-5)
    assert_same_weights(full / "checkpoint.pt", part / "checkpoint.pt")


def test_a_damaged_log_line_before_the_last_is_refused_naming_the_line(synth_root, tmp_path, capsys):
    run = tmp_path / "run"
    trainer.train(tiny_config(optim={"max_steps": 2}), run, synth_root, progress=False)
    lines = (run / "log.jsonl").read_text().splitlines()
    lines[0] = lines[0][:10]
    (run / "log.jsonl").write_text("\n".join(lines) + "\n")
    cfg = tiny_yaml(tmp_path / "tiny.yaml")
    with pytest.raises(SystemExit) as exc:
        train_main(["--config", str(cfg), "--data", str(synth_root), "--out", str(run), "--resume", "--no-progress"])
    assert_refused(exc, capsys, f"{run / 'log.jsonl'}:1")


# ----------------------------------------------------------------------------- item 11
def test_zero_steps_are_refused(synth_root, tmp_path, capsys):
    cfg = tiny_yaml(tmp_path / "tiny.yaml")
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        train_main(["--config", str(cfg), "--data", str(synth_root), "--out", str(out), "--max-steps", "0",
                    "--no-progress"])
    assert_refused(exc, capsys, "--max-steps")
    assert not out.exists() and not staging_folders(out)
    zero = tmp_path / "zero.yaml"
    zero.write_text("optim:\n  max_steps: 0\n")
    with pytest.raises(InputError, match="optim.max_steps") as exc2:
        load_train_config(zero)
    assert str(zero) in str(exc2.value)


def _wait_for_log_lines(root: Path, n: int, proc: subprocess.Popen, timeout: float = 240.0) -> None:
    """Until some log.jsonl under ``root`` (the run folder or its staging folder) has n lines."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        for log in root.glob("*/log.jsonl"):
            if len(log.read_text().splitlines()) >= n:
                return
        time.sleep(0.1)
    raise AssertionError("training never logged")


def test_sigint_during_training_writes_a_checkpoint_then_exits_130(synth_root, tmp_path):
    cfg = tiny_yaml(tmp_path / "tiny.yaml", max_steps=100000, checkpoint_every=100000)
    work = tmp_path / "work"
    work.mkdir()
    out = work / "run"
    proc = subprocess.Popen([sys.executable, "-m", "lvo.cli.train", "--config", str(cfg), "--data", str(synth_root),
                             "--out", str(out), "--no-progress"], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        _wait_for_log_lines(work, 3, proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    steps = log_steps(out / "log.jsonl")
    assert ck["step"] >= 3 and steps == list(range(1, ck["step"] + 1))
    assert not (out / "model.pt").exists() and not staging_folders(out)
    # and the run continues from there
    summary = trainer.train(load_train_config(cfg), out, synth_root, max_steps=ck["step"] + 2, resume=True,
                            progress=False)
    assert summary["step"] == ck["step"] + 2 and log_steps(out / "log.jsonl") == list(range(1, ck["step"] + 3))


# ----------------------------------------------------------------------------- item 4 (lvo-synth)
SYNTH = ["--sequences", "0", "--height", "32", "--width", "96", "--no-progress"]


def test_synth_refuses_a_non_empty_folder_and_overwrite_replaces_it_whole(tmp_path, capsys, monkeypatch):
    old = tmp_path / "old"
    assert synth_main([str(old), "--frames", "6", *SYNTH]) == 0
    before = tree_digest(old)
    with pytest.raises(SystemExit) as exc:
        synth_main([str(old), "--frames", "3", *SYNTH])
    assert_refused(exc, capsys, old, "--overwrite")
    assert tree_digest(old) == before
    assert synth_main([str(old), "--frames", "3", "--overwrite", *SYNTH]) == 0
    fresh = tmp_path / "fresh"
    assert synth_main([str(fresh), "--frames", "3", *SYNTH]) == 0
    assert tree_digest(old) == tree_digest(fresh)  # nothing of the 6-frame dataset is left
    assert not staging_folders(old) and not staging_folders(fresh)
    # --overwrite replaces only a dataset: not a folder holding other things, nor the current one
    (fresh / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit) as exc:
        synth_main([str(fresh), "--frames", "3", "--overwrite", *SYNTH])
    assert_refused(exc, capsys, fresh, "notes.txt")
    kept = tree_digest(old)
    monkeypatch.chdir(old / "sequences")
    with pytest.raises(SystemExit) as exc:
        synth_main([str(old), "--frames", "3", "--overwrite", *SYNTH])
    assert_refused(exc, capsys, old, "current directory")
    assert (fresh / "notes.txt").read_text() == "mine" and tree_digest(old) == kept


@pytest.mark.parametrize("existing", [False, True])
def test_synth_failing_midway_leaves_no_partial_or_mixed_dataset(tmp_path, capsys, monkeypatch, existing):
    out = tmp_path / "data"
    if existing:
        write_synthetic_dataset(out, [0], frames=4, height=32, width=96, progress=False)
    before = tree_digest(out) if existing else None
    real, calls = synthetic.encode_depth_png, {"n": 0}

    def disk_full_at_frame_3(depth):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(28, "No space left on device")
        return real(depth)

    monkeypatch.setattr(synthetic, "encode_depth_png", disk_full_at_frame_3)
    argv = [str(out), "--frames", "6", *SYNTH] + (["--overwrite"] if existing else [])
    with pytest.raises(SystemExit) as exc:
        synth_main(argv)
    assert_refused(exc, capsys, out, "No space left")
    if existing:
        assert tree_digest(out) == before
    else:
        assert not out.exists()
    assert not staging_folders(out)


def test_the_staging_folder_of_a_killed_writer_is_removed_by_the_next(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "data"
        stale = tmp_path / f".data.partial-{dead_pid}-x1"
        busy = tmp_path / f".data.partial-{alive.pid}-x2"
        for d in (stale, busy):
            (d / "sequences").mkdir(parents=True)
        write_synthetic_dataset(out, [0], frames=2, height=32, width=96, progress=False)
        assert not stale.exists() and busy.exists()  # only the dead writer's folder goes
        assert len(list((out / "sequences" / "00" / "image_2").iterdir())) == 2
    finally:
        alive.kill()
        alive.wait()


def test_staged_folder_replaces_only_when_complete(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(InputError, match="--overwrite"):
        StagedFolder(target)
    with pytest.raises(RuntimeError):
        with StagedFolder(target, overwrite=True) as tmp:
            (tmp / "new.txt").write_text("new")
            assert (target / "old.txt").read_text() == "old"
            raise RuntimeError("cut short")
    assert sorted(p.name for p in target.iterdir()) == ["old.txt"] and not staging_folders(target)
    with StagedFolder(target, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
        assert (target / "old.txt").exists()  # the old folder stays whole until the new one is
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"] and not staging_folders(target)


# ----------------------------------------------------------------------------- lvo-train --out
def test_fresh_training_refuses_a_non_empty_folder_unless_overwrite(synth_root, tmp_path, capsys):
    cfg = tiny_yaml(tmp_path / "tiny.yaml")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    args = ["--config", str(cfg), "--data", str(synth_root), "--no-progress", "--out"]
    with pytest.raises(SystemExit) as exc:
        train_main(args + [str(mine)])
    assert_refused(exc, capsys, mine, "--overwrite")
    # --overwrite replaces only an earlier run folder, never a folder holding anything else
    with pytest.raises(SystemExit) as exc:
        train_main(args + [str(mine), "--overwrite"])
    assert_refused(exc, capsys, mine, "notes.txt")
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"] and not staging_folders(mine)
    run = tmp_path / "run"
    trainer.train(tiny_config(optim={"max_steps": 1}), run, synth_root, progress=False)
    with pytest.raises(SystemExit) as exc:
        train_main(args + [str(run), "--resume", "--overwrite"])
    assert_refused(exc, capsys, run)
    assert train_main(args + [str(run), "--overwrite"]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.prev.pt", "checkpoint.pt", "config.yaml",
                                                     "log.jsonl", "model.pt"]
    assert log_steps(run / "log.jsonl") == [1, 2, 3, 4]
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4


def test_overwrite_keeps_the_old_run_until_the_new_one_has_a_checkpoint(synth_root, tmp_path, monkeypatch):
    out = tmp_path / "run"
    trainer.train(tiny_config(optim={"max_steps": 2}), out, synth_root, progress=False)
    before = tree_digest(out)
    with pytest.raises(InputError, match="already holds a checkpoint"):
        trainer.train(tiny_config(), out, synth_root, progress=False)
    real = trainer.window_loss

    def diverges(*args, **kwargs):
        terms = real(*args, **kwargs)
        terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(trainer, "window_loss", diverges)
    with pytest.raises(trainer.TrainingDiverged, match="no checkpoint was written"):
        trainer.train(tiny_config(), out, synth_root, progress=False, overwrite=True)
    assert tree_digest(out) == before and not staging_folders(out)


@pytest.mark.parametrize("where", ["file", "below_file"])
def test_an_output_that_cannot_be_a_folder_is_refused_before_training(synth_root, tmp_path, capsys, where):
    cfg = tiny_yaml(tmp_path / "tiny.yaml")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    out = a_file if where == "file" else a_file / "run"
    with pytest.raises(SystemExit) as exc:
        train_main(["--config", str(cfg), "--data", str(synth_root), "--out", str(out), "--no-progress"])
    assert_refused(exc, capsys, out)
    assert a_file.read_text() == "x"


# ----------------------------------------------------------------------------- tools/fault_inject.py
def _fault_inject():
    import importlib.util

    spec = importlib.util.spec_from_file_location("fault_inject", REPO / "tools" / "fault_inject.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fault_inject"] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_fault_inject_checkers_tell_corrupt_from_complete(tmp_path):
    import shutil

    fi = _fault_inject()
    synth = fi.SynthCommand()
    synth.prepare(tmp_path / "s")
    ref_a, ref_b = tmp_path / "s" / "reference_a", tmp_path / "s" / "reference_b"
    out = tmp_path / "s" / "x"
    trial = fi.Trial([], out, {"keys": {"a"}, "new": "a"})
    assert synth.check(trial).kind == fi.ABSENT
    shutil.copytree(ref_a, out)
    assert synth.check(trial).kind == fi.COMPLETE
    next((out / "sequences" / "01" / "depth").iterdir()).unlink()  # one frame missing
    assert synth.check(trial).kind == fi.CORRUPT
    shutil.rmtree(out)
    shutil.copytree(ref_a, out)
    shutil.copytree(ref_b, out, dirs_exist_ok=True)  # b written over a: mixed
    assert synth.check(fi.Trial([], out, {"keys": {"a", "b"}, "new": "b", "old": "a"})).kind == fi.CORRUPT

    train = fi.TrainCommand()
    train.prepare(tmp_path / "t")
    run = tmp_path / "t" / "run"
    trainer.train(load_train_config(train.config), run, train.data, progress=False)
    assert train.check(fi.Trial([], run)).kind == fi.COMPLETE
    damaged = {}
    for what in ("truncated_checkpoint", "no_model", "log_gap", "prev_newer"):
        d = tmp_path / "t" / what
        shutil.copytree(run, d)
        damaged[what] = d
    ck = damaged["truncated_checkpoint"] / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[:5000])
    (damaged["no_model"] / "model.pt").unlink()
    log = damaged["log_gap"] / "log.jsonl"
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:5] + lines[6:]) + "\n")
    shutil.copyfile(run / "checkpoint.pt", damaged["prev_newer"] / "checkpoint.prev.pt")
    ckpt_mod.save(damaged["prev_newer"] / "checkpoint.pt",
                  {**torch.load(run / "checkpoint.prev.pt", weights_only=True)})
    assert train.check(fi.Trial([], damaged["truncated_checkpoint"])).kind == fi.CORRUPT
    assert train.check(fi.Trial([], damaged["no_model"])).kind == fi.RESUMABLE
    assert train.check(fi.Trial([], damaged["log_gap"])).kind == fi.CORRUPT
    assert train.check(fi.Trial([], damaged["prev_newer"])).kind == fi.CORRUPT
