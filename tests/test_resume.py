"""Interrupted runs resume: periodic atomic checkpoints, SIGKILL / SIGTERM / SIGINT, a larger
budget. ``train.py`` runs in subprocesses at the tiny scale of test_pipeline.py."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
import torch
from test_pipeline import tiny_config
from test_reliability import make_tiny_root, train_py

# -------------------------------------------------------------- interrupted and resumed runs
# 2D stage only: 6 training frames in batches of 2, 3 epochs = 9 optimizer steps; the 2D model
# has no dropout, so a faithful resume (data order, optimizer, scheduler) is bit-identical.
# Validation after every epoch (make train's budget validates after the last only): the
# signal-during-validation test stops in the one after epoch 2.
STAGE = ["stage=2d", "cache_2d=false", "budget.stage2d.max_epochs=3",
         "budget.stage2d.check_val_every_n_epoch=1",
         "trainer.limit_val_batches=1", "checkpoint.every_n_train_steps=2",
         "checkpoint.every_n_epochs=null"]  # fmt: skip


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def _signal_at(step: int, signum: str, group: bool = False, during: str = "train") -> list[str]:
    return ["+callbacks.stop._target_=stop_at.SignalAt", f"+callbacks.stop.step={step}",
            f"+callbacks.stop.signum={signum}", f"+callbacks.stop.group={group}",
            f"+callbacks.stop.during={during}"]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    return make_tiny_root(tmp_path_factory)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, tiny_root) -> Path:
    """model2d.ckpt of the stage run without interruption."""
    import shutil

    from buol.pipeline import run

    tmp = tmp_path_factory.mktemp("uninterrupted")
    run(tiny_config(tmp, tiny_root, *STAGE))
    shutil.rmtree(tmp / "run" / "checkpoints_2d")  # 155 MB that no test reads
    return tmp / "run" / "model2d.ckpt"


def test_sigkill_mid_stage_resumes_from_the_last_periodic_checkpoint(
    tmp_path, tiny_root, uninterrupted, monkeypatch
):
    from buol.pipeline import run

    proc = train_py(tmp_path, f"data.root={tiny_root}", *STAGE, *_signal_at(5, "SIGKILL"),
                    f"hydra.run.dir={tmp_path}/killed")  # fmt: skip
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == -9, out[-3000:]
    last = tmp_path / "killed" / "checkpoints_2d" / "last.ckpt"
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    assert (ckpt["global_step"], ckpt["epoch"]) == (4, 1)  # the periodic save before the kill

    loads, load = [], torch.load

    def spy(*args, **kwargs):  # every read of the resume: buol's check and Lightning's restore
        loads.append(kwargs.get("weights_only"))
        return load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", spy)
    run(tiny_config(tmp_path / "resumed", tiny_root, *STAGE, f"ckpt_path={last}"))
    monkeypatch.undo()
    assert len(loads) >= 2 and all(w is True for w in loads), loads  # never unpickles code
    final = tmp_path / "resumed" / "run" / "model2d.ckpt"
    resumed, reference = torch.load(final, weights_only=True), torch.load(uninterrupted)
    assert (resumed["epoch"], resumed["global_step"]) == (reference["epoch"], 9) == (3, 9)
    # Same batches in the same order, same optimizer and scheduler state: same weights.
    for name, value in _weights(uninterrupted).items():
        assert torch.equal(resumed["state_dict"][name], value), name


@pytest.mark.parametrize("signum", ["SIGTERM", pytest.param("SIGINT", marks=pytest.mark.slow)])
def test_sigterm_and_sigint_save_a_checkpoint_then_the_run_folder_resumes(
    tmp_path, tiny_root, uninterrupted, signum
):
    """The signal goes to the process group, DataLoader worker included (as from SLURM or a
    terminal); the run finishes its batch, saves, exits 128 + signal; rerun in the same folder
    (a requeued job) it resumes by itself and ends as the uninterrupted run."""
    no_periodic = ["checkpoint.every_n_train_steps=null", "data.num_workers=1"]
    args = [f"data.root={tiny_root}", *STAGE, *no_periodic, f"hydra.run.dir={tmp_path}/run"]
    proc = train_py(tmp_path, *args, *_signal_at(4, signum, group=True), start_new_session=True)
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 128 + getattr(signal, signum), out[-3000:]
    assert f"received {signum}" in out
    ckpt = torch.load(tmp_path / "run/checkpoints_2d/last.ckpt", weights_only=True)
    # Saved right after the batch during which the signal came (Lightning stops there on
    # SIGTERM), or after the next one (SIGINT: at the end of our on_train_batch_end).
    assert ckpt["global_step"] == {"SIGTERM": 4, "SIGINT": 5}[signum]

    again = train_py(tmp_path, *args)
    out = again.communicate(timeout=600)[0]
    assert again.returncode == 0, out[-3000:]
    assert "resuming the 2D stage from this run folder" in out
    final = torch.load(tmp_path / "run" / "model2d.ckpt", weights_only=True)
    assert final["global_step"] == 9
    for name, value in _weights(uninterrupted).items():
        assert torch.equal(final["state_dict"][name], value), name


def test_sigterm_during_validation_leaves_a_checkpoint_that_resumes(
    tmp_path, tiny_root, uninterrupted
):
    """SIGTERM while the validation after epoch 2 (steps 5-6) runs: the run saves and exits
    143; the run folder resumes from that checkpoint and ends as the uninterrupted run."""
    args = [f"data.root={tiny_root}", *STAGE, "checkpoint.every_n_train_steps=null",
            f"hydra.run.dir={tmp_path}/run"]  # fmt: skip
    proc = train_py(tmp_path, *args, *_signal_at(5, "SIGTERM", during="validation"))
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 128 + signal.SIGTERM, out[-3000:]
    assert "received SIGTERM" in out
    ckpt = torch.load(tmp_path / "run/checkpoints_2d/last.ckpt", weights_only=True)
    assert (ckpt["global_step"], ckpt["epoch"]) == (6, 1)  # the epoch whose validation it was

    again = train_py(tmp_path, *args)
    out = again.communicate(timeout=600)[0]
    assert again.returncode == 0, out[-3000:]
    final = torch.load(tmp_path / "run" / "model2d.ckpt", weights_only=True)
    assert final["global_step"] == 9
    for name, value in _weights(uninterrupted).items():
        assert torch.equal(final["state_dict"][name], value), name


def test_resuming_a_finished_stage_with_a_larger_budget_trains(tmp_path, tiny_root):
    """PolynomialLR reached lr = 0 at the end of the first budget; resumed with more epochs it
    must follow the new budget (it kept lr = 0 and left the weights unchanged)."""
    from buol.pipeline import run

    common = ["stage=2d", "cache_2d=false", "trainer.limit_train_batches=2",
              "trainer.limit_val_batches=1"]  # fmt: skip
    run(tiny_config(tmp_path / "one", tiny_root, *common, "budget.stage2d.max_epochs=1"))
    last = tmp_path / "one" / "run" / "checkpoints_2d" / "last.ckpt"
    before = torch.load(last, weights_only=True)
    assert before["lr_schedulers"][0]["_last_lr"][0] == 0.0  # the first budget is used up
    run(tiny_config(tmp_path / "two", tiny_root, *common, "budget.stage2d.max_epochs=2",
                    f"ckpt_path={last}"))  # fmt: skip
    after = torch.load(tmp_path / "two/run/checkpoints_2d/last.ckpt", weights_only=True)
    assert after["global_step"] == 4 and after["lr_schedulers"][0]["total_iters"] == 4
    trained = [n for n, p in before["state_dict"].items()
               if p.is_floating_point() and not torch.equal(p, after["state_dict"][n])]  # fmt: skip
    weights = [n for n in trained if n.endswith(".weight")]
    assert len(weights) > 10, trained


def test_ddp_shards_deal_one_epoch_permutation_and_resume_per_rank():
    """With DDP each rank takes every 2nd index of the (seed, epoch) permutation (padded to a
    multiple of the ranks as Lightning pads); resumed, it skips what it trained on."""
    from buol.data.sampler import EpochPermutation

    whole = EpochPermutation(7, seed=3)
    whole.set_epoch(2)
    order = list(whole)
    shards = [EpochPermutation(7, seed=3, num_replicas=2, rank=r) for r in (0, 1)]
    for shard in shards:
        shard.set_epoch(2)
    assert [list(s) for s in shards] == [order[0::2], order[1::2] + [order[0]]]
    assert [len(s) for s in shards] == [4, 4]
    shards[1].resume(2, 2)  # two samples of epoch 2 done by each rank
    assert list(shards[1]) == order[5::2] + [order[0]]  # the rest of its shard
    assert list(shards[1]) == order[1::2] + [order[0]]  # once: a new pass is whole
