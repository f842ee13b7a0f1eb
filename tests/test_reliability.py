"""Nothing lost: concurrent runs kept apart, the 2D cache shared safely, crash-safe files.

The end-to-end tests launch ``train.py`` in subprocesses at the tiny scale of test_pipeline.py
(64 x 48 images, 32^3 voxels, one batch per stage).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf
from test_pipeline import CONF, TINY, tiny_config

from buol import stage2d_cache
from buol.atomic import LockTimeout, atomic_write, file_lock
from buol.checkpointing import AtomicCheckpointIO

REPO = CONF.parent
ONE_BATCH = ["trainer.limit_train_batches=1", "trainer.limit_val_batches=1",
             "trainer.limit_test_batches=1", "budget.stage2d.max_epochs=1"]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    """The tiny synthetic dataset of TINY, generated once for this module."""
    root = tmp_path_factory.mktemp("data") / "tiny"
    cfg = tiny_config(root.parent, root)
    instantiate(cfg.data).prepare_data()
    return root


def train_py(tmp: Path, *overrides: str, **popen) -> subprocess.Popen:
    """``python train.py`` with the tiny settings, output under ``tmp`` (a subprocess)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE",
           "PYTHONPATH": str(REPO / "tests")}  # fmt: skip
    env.pop("BUOL_ROOT", None)
    cmd = [sys.executable, str(REPO / "train.py"), *TINY, f"paths.root_dir={tmp}", *overrides]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **popen)  # fmt: skip


def test_run_folders_differ_within_one_second(tmp_path):
    """hydra.run.dir of two runs started in the same second: two folders (was ${now} to the
    second, so they wrote into each other's logs and checkpoints)."""

    def run_dir() -> tuple[str, str]:
        with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
            cfg = compose("train", return_hydra_config=True,
                          overrides=["hydra.job.num=0", "hydra.runtime.output_dir=x"])  # fmt: skip
        second = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
        return OmegaConf.to_container(cfg.hydra.run, resolve=True)["dir"], second

    for _ in range(20):
        (first, s1), (second, s2) = run_dir(), run_dir()
        if s1 == s2:
            break
    assert s1 == s2 and first != second
    assert Path(first).parent == Path(second).parent and s1 in first


def test_two_simultaneous_runs_get_two_folders_and_train_the_2d_stage_once(tmp_path, tiny_root):
    common = [f"data.root={tiny_root}", "stage=2d", *ONE_BATCH]
    procs = [train_py(tmp_path, *common) for _ in range(2)]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    for proc, out in zip(procs, outputs):
        assert proc.returncode == 0, out[-3000:]
    runs = sorted((tmp_path / "outputs" / "runs" / "buol").iterdir())
    assert len(runs) == 2
    cached = list((tmp_path / "cache" / "stage2d").glob("*/model2d.ckpt"))
    assert len(cached) == 1
    trained = [r for r in runs if (r / "checkpoints_2d").is_dir()]
    assert len(trained) == 1  # the other run waited on the cache lock, then reused the model
    assert sum("reusing cached 2D checkpoint" in out for out in outputs) == 1
    for run_dir in runs:
        assert (run_dir / "model2d.ckpt").samefile(cached[0])  # a hard link, not a 50 MB copy
        assert len(list((run_dir / "csv_2d").rglob("metrics.csv"))) <= 1


def test_a_corrupt_cached_2d_model_is_retrained(tmp_path, tiny_root):
    args = [f"paths.cache_dir={tmp_path}/cache", "stage=2d", *ONE_BATCH]
    from buol.pipeline import run

    run(tiny_config(tmp_path / "one", tiny_root, *args))
    (cached,) = (tmp_path / "cache" / "stage2d").glob("*/model2d.ckpt")
    size = cached.stat().st_size
    with open(cached, "r+b") as handle:
        handle.truncate(size // 2)
    assert "cannot be read" in stage2d_cache.problem(cached)
    (cached.parent / f".model2d.ckpt.tmp-{2**22 + 7}-dead").write_bytes(b"left by a crash")
    run(tiny_config(tmp_path / "two", tiny_root, *args))
    assert stage2d_cache.problem(cached) is None and cached.stat().st_size == size
    assert (tmp_path / "two" / "run" / "checkpoints_2d").is_dir()  # retrained
    assert not list(cached.parent.glob(".*.tmp-*"))  # the dead writer's leftover is gone


def test_atomic_write_keeps_the_previous_file_when_the_writer_fails(tmp_path):
    target = tmp_path / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"step": 1}, target)
    before = target.read_bytes()

    def crash(tmp: Path) -> None:
        tmp.write_bytes(b"half a checkpoint")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, crash)
    assert target.read_bytes() == before and torch.load(target)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]


def test_lock_timeout_names_the_lock_and_its_holder(tmp_path):
    lock = tmp_path / ".lock"
    code = (
        f"from buol.atomic import file_lock\nimport time\n"
        f"with file_lock({str(lock)!r}, 0):\n    print('held', flush=True); time.sleep(30)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        start = time.monotonic()
        with pytest.raises(LockTimeout, match=rf"{lock}: .* held by pid {holder.pid}"):
            with file_lock(lock, 1.0, what="the test lock"):
                pass
        assert time.monotonic() - start >= 1.0
    finally:
        holder.kill()
        holder.wait()
    with file_lock(lock, 0):  # released by the kernel when its holder died
        pass


def test_a_run_folder_held_by_a_live_run_is_refused(tmp_path, tiny_root):
    from buol.pipeline import run

    cfg = tiny_config(tmp_path, tiny_root, "trainer.fast_dev_run=true")
    with file_lock(tmp_path / "run" / ".run.lock", 0):  # as another live run holds it
        with pytest.raises(LockTimeout, match=r"the run folder .*run is held by pid"):
            run(cfg)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".run.lock"]


# -------------------------------------------------------------- interrupted and resumed runs
# 2D stage only: 6 training frames in batches of 2, 3 epochs = 9 optimizer steps; the 2D model
# has no dropout, so a faithful resume (data order, optimizer, scheduler) is bit-identical.
STAGE = ["stage=2d", "cache_2d=false", "budget.stage2d.max_epochs=3",
         "trainer.limit_val_batches=1", "checkpoint.every_n_train_steps=2",
         "checkpoint.every_n_epochs=null"]  # fmt: skip


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def _signal_at(step: int, signum: str, group: bool = False) -> list[str]:
    return ["+callbacks.stop._target_=stop_at.SignalAt", f"+callbacks.stop.step={step}",
            f"+callbacks.stop.signum={signum}", f"+callbacks.stop.group={group}"]  # fmt: skip


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, tiny_root) -> Path:
    """model2d.ckpt of the stage run without interruption."""
    from buol.pipeline import run

    tmp = tmp_path_factory.mktemp("uninterrupted")
    run(tiny_config(tmp, tiny_root, *STAGE))
    return tmp / "run" / "model2d.ckpt"


def test_sigkill_mid_stage_resumes_from_the_last_periodic_checkpoint(
    tmp_path, tiny_root, uninterrupted
):
    from buol.pipeline import run

    proc = train_py(tmp_path, f"data.root={tiny_root}", *STAGE, *_signal_at(5, "SIGKILL"),
                    f"hydra.run.dir={tmp_path}/killed")  # fmt: skip
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == -9, out[-3000:]
    last = tmp_path / "killed" / "checkpoints_2d" / "last.ckpt"
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    assert (ckpt["global_step"], ckpt["epoch"]) == (4, 1)  # the periodic save before the kill

    run(tiny_config(tmp_path / "resumed", tiny_root, *STAGE, f"ckpt_path={last}"))
    final = tmp_path / "resumed" / "run" / "model2d.ckpt"
    resumed, reference = torch.load(final, weights_only=True), torch.load(uninterrupted)
    assert (resumed["epoch"], resumed["global_step"]) == (reference["epoch"], 9) == (3, 9)
    # Same batches in the same order, same optimizer and scheduler state: same weights.
    for name, value in _weights(uninterrupted).items():
        assert torch.equal(resumed["state_dict"][name], value), name


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGINT"])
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
