"""Kill lvo's writing commands at random points and check that no output folder is left corrupt.

Each command in :data:`COMMANDS` runs as a real subprocess (this checkout's ``lvo``) and is killed
with SIGKILL (its whole process group) after a random delay (seeded), until it has been killed N
times (runs that finish before their delay count as ``finished_before_kill``).  After every kill
the command's output folder is classified by the command's checker:

* ``complete``: the whole output, consistent (see each checker);
* ``resumable``: an unfinished training whose checkpoint loads and whose log parses (a truncated
  last line allowed: ``--resume`` repairs it); at the end every resumable folder is resumed,
  unkilled, and must then be complete (``resumed_complete``), or it counts as corrupt;
* ``absent``: no output folder (an interrupted fresh write leaves nothing, or only a hidden
  staging folder beside it, which the next writer removes; counted as ``staging_left``);
* ``corrupt``: anything else (named in ``corrupt_details``).

Kill delays are drawn uniformly between 0.8x the time the command took to write its first file
and 1.05x its whole run, both measured by one unkilled calibration run per command (whose output
must itself check complete) or, where a command's trials differ in length, by its own reference
runs (:meth:`Command.kill_window`), so most kills land while the command is writing.

Prints one JSON object: ``{"seed", "kills", COMMAND: {"runs", "kills", "kills_while_writing"
(after the calibration run's first file), "finished_before_kill",
"complete", "resumable", "absent", "corrupt", "resumable_at_end", "resumed_complete", "staging_left",
"corrupt_details", "kill_window_s"}}``.

    python tools/fault_inject.py --kills 20 [--commands lvo-train lvo-synth] [--seed 0] [--work DIR]

Adding a command (e.g. ``lvo-run``): write a :class:`Command` subclass with ``prepare`` (shared
inputs, made once, never killed), ``trial`` (the argv and output folder of trial k, e.g. a fresh
folder or ``--overwrite`` of an earlier one), ``check`` (the verdict for an output folder) and,
if it can continue interrupted work, ``finish``; then add it to :data:`COMMANDS`.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # check this checkout, not an installed lvo

logger = logging.getLogger(__name__)
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}

COMPLETE, RESUMABLE, ABSENT, CORRUPT = "complete", "resumable", "absent", "corrupt"


@dataclass
class Trial:
    """One run of a command: its argv (after ``python -m``), its output folder, and what a
    complete output must equal (checker-specific)."""
    argv: list[str]
    out: Path
    expect: dict = field(default_factory=dict)


@dataclass
class Verdict:
    kind: str          # COMPLETE | RESUMABLE | ABSENT | CORRUPT
    why: str = ""


class Command:
    """A command under test; see the module docstring."""

    name = ""

    def prepare(self, work: Path) -> None:
        """Make the shared inputs in ``work`` (not killed)."""

    def trial(self, k: int, rng: random.Random, history: list[tuple[Trial, Verdict]]) -> Trial:
        raise NotImplementedError

    def check(self, trial: Trial) -> Verdict:
        raise NotImplementedError

    def finish(self, trial: Trial) -> Trial | None:
        """The trial that completes a RESUMABLE output (None: the command cannot resume)."""
        return None

    def kill_window(self, trial: Trial) -> tuple[float, float] | None:
        """(earliest, latest) kill delay in seconds for ``trial``; None: the calibration run's."""
        return None


def tree_digest(root: Path) -> str:
    """sha256 over every file's relative path and bytes (hidden temporaries included)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


# ----------------------------------------------------------------------------- lvo-synth
class SynthCommand(Command):
    """``lvo-synth``: fresh datasets and ``--overwrite`` of earlier ones, with two parameter sets.

    Complete = byte-identical to a reference dataset of the same parameters written unkilled by
    the same command (rendering is deterministic); with ``--overwrite`` the old or the new
    reference.  The reference runs also time each parameter set for its kill window.
    """

    name = "lvo-synth"
    PARAMS = {"a": ["--sequences", "0-1", "--frames", "16"], "b": ["--sequences", "1", "--frames", "10"]}
    SIZE = ["--height", "64", "--width", "208", "--no-progress"]

    def prepare(self, work: Path) -> None:
        work.mkdir(parents=True, exist_ok=True)
        self.work = work
        self.reference, self.windows = {}, {}
        for key, args in self.PARAMS.items():
            ref = work / f"reference_{key}"
            proc = start(Trial(["lvo.cli.synth", str(ref), *args, *self.SIZE], ref), work, 1000 + len(self.reference))
            t_first, t_all = first_output_time(proc, ref)
            if proc.returncode != 0:
                raise RuntimeError(f"reference dataset {key} failed (exit {proc.returncode}), see {work}")
            self.reference[key] = tree_digest(ref)
            self.windows[key] = (0.8 * t_first, 1.05 * t_all)

    def kill_window(self, trial):
        return self.windows[trial.expect["new"]]

    def trial(self, k, rng, history):
        key = rng.choice(sorted(self.PARAMS))
        done = [t for t, v in history if v.kind == COMPLETE and t.out.exists()]
        if done and rng.random() < 0.5:
            old = rng.choice(done)
            old_key = old.expect["now"]
            return Trial(["lvo.cli.synth", str(old.out), *self.PARAMS[key], *self.SIZE, "--overwrite"], old.out,
                         {"keys": {old_key, key}, "new": key, "old": old_key})
        out = self.work / f"synth_{k:03d}"
        return Trial(["lvo.cli.synth", str(out), *self.PARAMS[key], *self.SIZE], out, {"keys": {key}, "new": key})

    def check(self, trial):
        if not trial.out.exists():
            if "old" in trial.expect:
                return Verdict(CORRUPT, "the dataset being overwritten is gone")
            return Verdict(ABSENT)
        digest = tree_digest(trial.out)
        for key in trial.expect["keys"]:
            if digest == self.reference[key]:
                trial.expect["now"] = key
                return Verdict(COMPLETE, key)
        return Verdict(CORRUPT, f"{trial.out} equals neither reference dataset {sorted(trial.expect['keys'])}")


# ----------------------------------------------------------------------------- lvo-train
TRAIN_YAML = """name: fault
seed: 3
data: {sequences: ["00", "01"], height: 32, width: 96, holdout_fraction: 0.0, cache: true, workers: 0}
model: {n_frames: 3, depth_width: 0.125, pose_width: 0.125}
optim: {batch_size: 2, max_steps: 40, lr: 1.0e-3}
train: {log_every: 1, checkpoint_every: 4, consistency_every: 0, threads: 1}
validation: {every: 0}
"""


class TrainCommand(Command):
    """``lvo-train``: fresh runs, ``--resume`` of interrupted ones and ``--overwrite`` of earlier
    ones, on a small synthetic dataset (64x208, 2 sequences of 10 frames).

    A run folder is complete when ``checkpoint.pt`` loads at the final step, ``model.pt`` loads
    as the run-time predictor does with the same weights as the unkilled calibration run (training
    is deterministic, so kills and resumes must not change a bit beyond float noise, 1e-6), and
    the log holds train steps 1..final exactly; resumable
    when the checkpoint loads below the final step (or at it without ``model.pt``) and the log's
    train steps are 1..n with n at least the checkpoint's step (a truncated last line allowed).
    ``checkpoint.prev.pt``, where present, must load at an earlier step.
    """

    name = "lvo-train"

    def prepare(self, work: Path) -> None:
        from lvo.data.synthetic import write_synthetic_dataset

        work.mkdir(parents=True, exist_ok=True)
        self.work = work
        self.data = work / "train_data"
        write_synthetic_dataset(self.data, [0, 1], frames=10, height=64, width=208, seed=2, progress=False)
        self.config = work / "fault.yaml"
        self.config.write_text(TRAIN_YAML)
        self.reference_model = None  # the calibration run's model.pt

    def _same_as_reference(self, model: Path) -> str:
        import torch

        ck = torch.load(model, weights_only=True)
        if self.reference_model is None:
            self.reference_model = ck
            return ""
        for net in ("depth", "pose"):
            for k, v in self.reference_model[net].items():
                if k not in ck[net] or not torch.allclose(ck[net][k], v, rtol=0, atol=1e-6):
                    return f"model.pt differs from the unkilled run's at {net}.{k}"
        return ""

    def _argv(self, out: Path, *extra: str) -> list[str]:
        return ["lvo.cli.train", "--config", str(self.config), "--data", str(self.data), "--out", str(out),
                "--no-progress", *extra]

    def trial(self, k, rng, history):
        resumable = [t for t, v in history if v.kind == RESUMABLE and t.out.exists()]
        complete = [t for t, v in history if v.kind == COMPLETE and t.out.exists()]
        r = rng.random()
        if resumable and r < 0.4:
            old = rng.choice(resumable)
            return Trial(self._argv(old.out, "--resume"), old.out, {"resume": True})
        if complete and r < 0.6:
            old = rng.choice(complete)
            return Trial(self._argv(old.out, "--overwrite"), old.out, {"overwrite": True})
        out = self.work / f"train_{k:03d}"
        return Trial(self._argv(out), out, {})

    def finish(self, trial):
        return Trial(self._argv(trial.out, "--resume"), trial.out, {"resume": True})

    def check(self, trial):
        from lvo.errors import InputError
        from lvo.learn.trainer import CHECKPOINT_NAME, LOG_NAME, MODEL_NAME, PREV_CHECKPOINT_NAME, read_log
        from lvo.nets import checkpoint as ckpt_mod
        from lvo.nets.inference import NetworkPredictor

        out = trial.out
        if not out.exists():
            if trial.expect.get("resume") or trial.expect.get("overwrite"):
                return Verdict(CORRUPT, "the run being resumed or overwritten is gone")
            return Verdict(ABSENT)
        try:
            ckpt = ckpt_mod.load(out / CHECKPOINT_NAME)
            if ckpt["format"] != ckpt_mod.TRAIN_FORMAT:
                return Verdict(CORRUPT, "checkpoint.pt is not a training checkpoint")
            ckpt_mod.checkpoint_architecture(ckpt, out / CHECKPOINT_NAME)
            step = int(ckpt["step"])
            total = int(ckpt["config"]["optim"]["max_steps"])
            if (out / PREV_CHECKPOINT_NAME).exists():
                prev = ckpt_mod.load(out / PREV_CHECKPOINT_NAME)
                if not int(prev["step"]) <= step:
                    return Verdict(CORRUPT, f"checkpoint.prev.pt at step {prev['step']}, checkpoint.pt at {step}")
            records, truncated = read_log(out / LOG_NAME)
        except (InputError, KeyError, TypeError, ValueError, OSError) as exc:
            return Verdict(CORRUPT, f"{exc.__class__.__name__}: {exc}")
        steps = [int(r["step"]) for r in records if r.get("event") == "train"]
        if steps != list(range(1, len(steps) + 1)) or len(steps) < step:
            return Verdict(CORRUPT, f"log train steps {steps[:3]}..{steps[-3:]} do not run 1..n with n >= {step}")
        if step == total and (out / MODEL_NAME).exists():
            try:
                NetworkPredictor.from_checkpoint(out / MODEL_NAME)
            except InputError as exc:
                return Verdict(CORRUPT, str(exc))
            if truncated or steps[-1] != total:
                return Verdict(CORRUPT, "a complete run whose log does not end at its last step")
            differs = self._same_as_reference(out / MODEL_NAME)
            return Verdict(CORRUPT, differs) if differs else Verdict(COMPLETE)
        if (out / MODEL_NAME).exists():
            return Verdict(CORRUPT, f"model.pt beside a checkpoint at step {step} of {total}")
        return Verdict(RESUMABLE, f"step {step} of {total}")


# ----------------------------------------------------------------------------- lvo-run
class RunCommand(Command):
    """``lvo-run``: fresh runs and ``--overwrite`` of earlier ones on a small synthetic sequence, with two
    settings (geometry only, and the demo model's networks).

    Complete = the same set of files as the unkilled reference run of the same setting, with
    byte-identical trajectories (runs are deterministic) and a report.json that parses; with
    ``--overwrite``, the old setting's or the new one's.  Anything else in the folder is corrupt.
    """

    name = "lvo-run"
    PARAMS = {"geometry": ["--geometry-only"], "network": []}
    TRAJ = ("00_optimized.txt", "00_optimized.tum", "00_raw.txt", "00_raw.tum")

    def prepare(self, work: Path) -> None:
        from lvo.data.synthetic import write_synthetic_dataset

        work.mkdir(parents=True, exist_ok=True)
        self.work = work
        self.data = work / "run_data"
        write_synthetic_dataset(self.data, [0], frames=30, height=128, width=416, seed=4, progress=False)
        self.reference, self.windows = {}, {}
        for key in self.PARAMS:
            ref = work / f"reference_run_{key}"
            proc = start(Trial(self._argv(ref, key), ref), work, 2000 + len(self.reference))
            t_first, t_all = first_output_time(proc, ref)
            if proc.returncode != 0:
                raise RuntimeError(f"reference run {key} failed (exit {proc.returncode}), see {work}")
            self.reference[key] = self._digest(ref)
            self.windows[key] = (0.3 * t_all, 1.05 * t_all)

    def _argv(self, out: Path, key: str, *extra: str) -> list[str]:
        return ["lvo.cli.run", "--root", str(self.data), "--sequence", "00", "--out", str(out), "--no-progress",
                *self.PARAMS[key], *extra]

    def _digest(self, out: Path) -> tuple:
        files = tuple(sorted(p.name for p in out.iterdir()))
        trajs = tuple(hashlib.sha256((out / n).read_bytes()).hexdigest() for n in self.TRAJ if (out / n).exists())
        return files, trajs

    def kill_window(self, trial):
        return self.windows[trial.expect["new"]]

    def trial(self, k, rng, history):
        key = rng.choice(sorted(self.PARAMS))
        done = [t for t, v in history if v.kind == COMPLETE and t.out.exists()]
        if done and rng.random() < 0.5:
            old = rng.choice(done)
            return Trial(self._argv(old.out, key, "--overwrite"), old.out,
                         {"keys": {old.expect["now"], key}, "new": key, "old": old.expect["now"]})
        out = self.work / f"run_{k:03d}"
        return Trial(self._argv(out, key), out, {"keys": {key}, "new": key})

    def check(self, trial):
        out = trial.out
        if not out.exists():
            return Verdict(CORRUPT, "the run being overwritten is gone") if "old" in trial.expect else Verdict(ABSENT)
        try:
            json.loads((out / "report.json").read_text())
        except (OSError, ValueError) as exc:
            return Verdict(CORRUPT, f"report.json: {exc.__class__.__name__}: {exc}")
        digest = self._digest(out)
        for key in trial.expect["keys"]:
            if digest == self.reference[key]:
                trial.expect["now"] = key
                return Verdict(COMPLETE, key)
        return Verdict(CORRUPT, f"{out} matches neither reference run {sorted(trial.expect['keys'])}")


COMMANDS: dict[str, type[Command]] = {"lvo-train": TrainCommand, "lvo-synth": SynthCommand, "lvo-run": RunCommand}


# ----------------------------------------------------------------------------- the loop
def first_output_time(proc: subprocess.Popen, out: Path) -> tuple[float, float]:
    """Run to the end, watching for the first file in ``out`` or its staging folder:
    (seconds to the first file, seconds in all)."""
    from lvo.outdir import staging_folders

    t0 = time.monotonic()
    first = None
    while proc.poll() is None:
        if first is None:
            places = [out] + staging_folders(out)
            if any(p.is_dir() and any(p.iterdir()) for p in places):
                first = time.monotonic() - t0
        time.sleep(0.02)
    total = time.monotonic() - t0
    return (first if first is not None else 0.5 * total), total


def start(trial: Trial, log_dir: Path, k: int) -> subprocess.Popen:
    with open(log_dir / f"{k:03d}.log", "w") as fh:
        fh.write(" ".join(trial.argv) + "\n")
    err = open(log_dir / f"{k:03d}.log", "a")
    return subprocess.Popen([sys.executable, "-m", *trial.argv], env=ENV, stdout=err, stderr=err,
                            start_new_session=True, cwd=REPO)


def kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def inject(command: Command, kills: int, rng: random.Random, work: Path) -> dict:
    from lvo.outdir import staging_folders

    cwork = work / command.name
    cwork.mkdir(parents=True)
    logs = cwork / "logs"
    logs.mkdir()
    command.prepare(cwork)
    counts = {"runs": 0, "kills": 0, "kills_while_writing": 0, "finished_before_kill": 0, COMPLETE: 0, RESUMABLE: 0, ABSENT: 0, CORRUPT: 0,
              "resumable_at_end": 0, "resumed_complete": 0, "staging_left": 0, "corrupt_details": []}
    history: list[tuple[Trial, Verdict]] = []

    # calibration: one unkilled run, which must check complete
    cal = command.trial(0, rng, history)
    proc = start(cal, logs, 0)
    t_first, t_all = first_output_time(proc, cal.out)
    verdict = command.check(cal)
    counts["runs"] += 1
    counts[verdict.kind] += 1
    if verdict.kind != COMPLETE or proc.returncode != 0:
        counts["corrupt_details"].append(f"calibration run exit {proc.returncode}: {verdict.kind} {verdict.why}")
    history.append((cal, verdict))
    lo, hi = 0.8 * t_first, 1.05 * t_all
    counts["kill_window_s"] = [round(lo, 2), round(hi, 2)]  # the calibration run's

    k = 0
    while counts["kills"] < kills and k < 4 * kills:  # until `kills` runs were really killed
        k += 1
        trial = command.trial(k, rng, history)
        proc = start(trial, logs, k)
        t_lo, t_hi = command.kill_window(trial) or (lo, hi)
        delay = rng.uniform(t_lo, t_hi)
        try:
            proc.wait(timeout=delay)
            counts["finished_before_kill"] += 1
        except subprocess.TimeoutExpired:
            kill_group(proc)
            counts["kills"] += 1
            counts["kills_while_writing"] += int(delay >= t_lo / 0.8)
        verdict = command.check(trial)
        counts["runs"] += 1
        counts[verdict.kind] += 1
        if verdict.kind == CORRUPT:
            counts["corrupt_details"].append(f"trial {k} ({' '.join(trial.argv[1:])}): {verdict.why}")
        history = [(t, v) for t, v in history if t.out != trial.out] + [(trial, verdict)]

    # every folder that claims to be resumable must finish when resumed
    for trial, verdict in list(history):
        if verdict.kind != RESUMABLE:
            continue
        counts["resumable_at_end"] += 1
        fin = command.finish(trial)
        if fin is None:
            continue
        proc = start(fin, logs, 900 + counts["resumed_complete"])
        proc.wait()
        v = command.check(fin)
        if v.kind == COMPLETE and proc.returncode == 0:
            counts["resumed_complete"] += 1
        else:
            counts[CORRUPT] += 1
            counts["corrupt_details"].append(f"resume of {fin.out} (exit {proc.returncode}): {v.kind} {v.why}")
    counts["staging_left"] = len({s for t, _ in history for s in staging_folders(t.out)})
    return counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20, help="SIGKILLs per command (default 20)")
    ap.add_argument("--commands", nargs="+", default=list(COMMANDS), choices=list(COMMANDS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, help="work folder (default: a temporary one, removed afterwards)")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    work = a.work if a.work is not None else Path(tempfile.mkdtemp(prefix="lvo_fault_"))
    work.mkdir(parents=True, exist_ok=True)
    result: dict = {"seed": a.seed, "kills": a.kills}
    t0 = time.perf_counter()
    try:
        for name in a.commands:
            result[name] = inject(COMMANDS[name](), a.kills, rng, work)
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result, default=sorted))
    return 1 if any(result[n][CORRUPT] for n in a.commands) else 0


if __name__ == "__main__":
    sys.exit(main())
