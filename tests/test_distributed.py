"""Data-parallel training: two CPU processes (gloo) keep identical parameters and match one process
on the same global batch."""
from __future__ import annotations

import os
import socket
from dataclasses import replace

import pytest
import torch
import torch.multiprocessing as mp

from lvo.data.synthetic import write_synthetic_dataset
from lvo.learn import trainer
from lvo.learn.config import Config
from lvo.nets import checkpoint as ckpt_mod


def _config() -> Config:
    cfg = Config()
    return replace(cfg, name="ddp", seed=2,
                   data=replace(cfg.data, sequences=["00"], height=32, width=96, cache=True, workers=0),
                   model=replace(cfg.model, n_frames=3, depth_width=0.125, pose_width=0.125),
                   optim=replace(cfg.optim, batch_size=4, max_steps=2, lr=1e-3),
                   train=replace(cfg.train, log_every=1, checkpoint_every=0, consistency_every=0, threads=1),
                   validation=replace(cfg.validation, every=0))


def _worker(rank: int, world: int, port: int, root: str, out: str) -> None:
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank)})
    _, nets = trainer.train(_config(), out, root, progress=False, return_networks=True)
    torch.save({k: v.detach().clone() for k, v in nets.state_dict().items()}, os.path.join(out, f"rank{rank}.pt"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_data_parallel_matches_one_process(tmp_path):
    root = tmp_path / "data"
    write_synthetic_dataset(root, [0], frames=8, height=32, width=96, seed=7, progress=False)
    ddp_out = tmp_path / "ddp"
    mp.spawn(_worker, args=(2, _free_port(), str(root), str(ddp_out)), nprocs=2, join=True)
    r0 = torch.load(ddp_out / "rank0.pt", weights_only=True)
    r1 = torch.load(ddp_out / "rank1.pt", weights_only=True)
    for k in r0:
        torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0)  # identical across ranks
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        assert k not in os.environ
    torch.set_num_threads(1)
    _, single = trainer.train(_config(), tmp_path / "single", root, progress=False, return_networks=True)
    ref = single.state_dict()
    for k in r0:
        torch.testing.assert_close(r0[k], ref[k], rtol=1e-4, atol=2e-5)
    # and training did move the parameters (the comparison is not vacuous)
    torch.manual_seed(_config().seed)
    d0, p0 = ckpt_mod.build_networks(ckpt_mod.architecture(_config().model))
    init = trainer.Networks(d0, p0, 0).state_dict()
    moved = max(float((r0[k] - init[k]).abs().max()) for k in r0 if r0[k].is_floating_point())
    assert moved > 1e-3
    ckpt = torch.load(ddp_out / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 2
    for k, v in ckpt["depth"].items():
        torch.testing.assert_close(v, r0["depth." + k], rtol=0, atol=0)
