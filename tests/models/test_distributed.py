"""The trainer under DistributedDataParallel: two CPU processes (gloo) against one.

Two processes, each with half of every global batch, must end a few steps with the
parameters of one process trained on the whole global batch. BatchNorm is frozen
(``batchnorm="frozen"``): with batch statistics each process would normalise by its own
half, which no single-process run reproduces (``"sync"`` needs CUDA). Every term of the
objective is on, the equivariance warps and the flipped copies included, so the split of the
batch, of its warps and of its flipped half between the ranks is checked too. float64, so
that the only difference left is the order of the sums.
"""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from model_builders import keypoint_matrix, tiny_dataset, tiny_model

from ttp.models.objective import LossWeights
from ttp.models.train_config import TrainConfig
from ttp.models.trainer import Trainer

KP_FLIP = torch.tensor([1, 0, 2, 4, 3])
CONFIG = TrainConfig(
    steps=3,
    rigid_steps=1,
    batch_size=4,
    batchnorm="frozen",
    progress=False,
    log_every=1,
    checkpoint_every=3,
    weights=LossWeights(texture_ssim=0.1),
)


def _train(output_dir: str) -> Trainer:
    """Build the tiny model and data (the same in every process) and train."""
    torch.set_num_threads(1)
    model = tiny_model("ttp", dtype=torch.float64, seed=0)
    trainer = Trainer(
        model,
        tiny_dataset(8, 16, seed=0),
        CONFIG,
        output_dir=output_dir,
        keypoint_matrix=keypoint_matrix(dtype=torch.float64),
        keypoint_flip=KP_FLIP,
    )
    trainer.fit()
    return trainer


def _worker(rank: int, world_size: int, port: int, output_dir: str) -> None:
    """One process as ``torchrun`` starts it: the environment only; the trainer joins."""
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world_size),
    )
    trainer = _train(output_dir)
    try:
        assert trainer.owns_process_group and dist.get_backend() == "gloo"
        assert trainer.world_size == world_size and trainer.local_batch == 2
    finally:
        trainer.close()
    assert not dist.is_initialized()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="no gloo")
def test_two_processes_match_one(tmp_path) -> None:
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path / "ddp")), nprocs=2, join=True)
    single = _train(str(tmp_path / "single"))
    assert single.world_size == 1
    state = torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=True)
    assert state["world_size"] == 2 and state["step"] == 3
    for name, value in single.model.state_dict().items():
        torch.testing.assert_close(state["model"][name], value, rtol=1e-9, atol=1e-11, msg=name)
    import csv

    with open(tmp_path / "ddp" / "log.csv") as f:
        ddp_rows = list(csv.DictReader(f))
    with open(tmp_path / "single" / "log.csv") as f:
        single_rows = list(csv.DictReader(f))
    for a, b in zip(ddp_rows, single_rows, strict=True):
        assert float(a["total"]) == pytest.approx(float(b["total"]), rel=1e-9)
