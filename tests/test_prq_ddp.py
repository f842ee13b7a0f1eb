"""Two CPU processes (gloo) give the PRQ of one process over the same frames."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from prq_reference import assert_same

from buol.metrics import PanopticReconstructionQuality

SHAPE = (10, 9, 8)


def frames() -> list[dict[str, torch.Tensor]]:
    """Five frames: GT boxes of chairs / tables / stuff, predictions shifted and relabelled."""
    rng = np.random.default_rng(7)
    out = []
    for _ in range(5):
        sem = np.kron(rng.choice([0, 3, 3, 5, 10, 11], (5, 5, 4)), np.ones((2, 2, 2), int))[:, :9]
        ins = np.kron(rng.integers(1, 4, (5, 5, 4)), np.ones((2, 2, 2), int))[:, :9]
        pred_sem, pred_ins = np.roll(sem, 1, axis=0), np.roll(ins, 1, axis=1)
        pred_sem[rng.random(SHAPE) < 0.1] = 3
        out.append({"pred_semantic": pred_sem, "pred_instance": pred_ins, "gt_semantic": sem,
                    "gt_instance": ins, "gt_distance": rng.uniform(0, 2, SHAPE)})  # fmt: skip
    return [{k: torch.from_numpy(v) for k, v in f.items()} for f in out]


def _worker(rank: int, world_size: int, port: int, folder: str) -> None:
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size
    )
    try:
        torch.set_num_threads(1)
        metric = PanopticReconstructionQuality(protocol="buol")
        for frame in frames()[rank::world_size]:  # unequal shares: 3 and 2 frames
            metric.update(**frame)
        (Path(folder) / f"{rank}.json").write_text(json.dumps(metric.compute()))
    finally:
        dist.destroy_process_group()


def test_ddp_on_two_processes_equals_one_process(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_worker, args=(2, port, str(tmp_path)), nprocs=2, join=True)
    single = PanopticReconstructionQuality(protocol="buol")
    for frame in frames():
        single.update(**frame)
    expected = single.compute()
    assert expected["tp/chair"] > 0 and expected["fp/chair"] > 0
    alone = PanopticReconstructionQuality(protocol="buol")
    for frame in frames()[0::2]:
        alone.update(**frame)
    assert alone.compute()["prq"] != expected["prq"]  # rank 0 alone differs: the sync matters
    for rank in range(2):
        assert_same(json.loads((tmp_path / f"{rank}.json").read_text()), expected)
