"""Nothing lost: concurrent runs kept apart, the 2D cache shared safely, crash-safe files.

The end-to-end tests launch ``train.py`` in subprocesses at the tiny scale of test_pipeline.py
(64 x 48 images, 32^3 voxels, one batch per stage).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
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


def make_tiny_root(tmp_path_factory) -> Path:
    """The tiny synthetic dataset of TINY in a new temporary folder."""
    root = tmp_path_factory.mktemp("data") / "tiny"
    cfg = tiny_config(root.parent, root)
    instantiate(cfg.data).prepare_data()
    return root


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    return make_tiny_root(tmp_path_factory)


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

    import copy

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", return_hydra_config=True,
                      overrides=["hydra.job.num=0", "hydra.runtime.output_dir=x"])  # fmt: skip

    def run_dir() -> str:  # as each run resolves it: ${now:...} once per config
        return OmegaConf.to_container(copy.deepcopy(cfg).hydra.run, resolve=True)["dir"]

    for _ in range(20):
        first, second = run_dir(), run_dir()
        same_second = Path(first).name[:19] == Path(second).name[:19]  # YYYY-mm-dd_HH-MM-SS
        if same_second:
            break
    assert same_second and first != second
    assert Path(first).parent == Path(second).parent


def test_two_simultaneous_runs_get_two_folders_and_train_the_2d_stage_once(tmp_path, tiny_root):
    common = [f"data.root={tiny_root}", "stage=2d", *ONE_BATCH]
    procs = [train_py(tmp_path, *common) for _ in range(2)]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    for proc, out in zip(procs, outputs):
        assert proc.returncode == 0, out[-3000:]
    runs = sorted((tmp_path / "outputs" / "train" / "runs" / "buol").iterdir())  # task_name
    assert len(runs) == 2
    cached = list((tmp_path / "cache" / "stage2d").glob("*/model2d.ckpt"))
    assert len(cached) == 1
    trained = [r for r in runs if (r / "checkpoints_2d").is_dir()]
    assert len(trained) == 1  # the other run waited on the cache lock, then reused the model
    assert sum("reusing cached 2D checkpoint" in out for out in outputs) == 1
    for run_dir in runs:
        assert (run_dir / "model2d.ckpt").samefile(cached[0])  # a hard link, not a 50 MB copy
        # the 2D model's last validation scores travel with it (JSON, val/... keys only)
        scores = run_dir / "val_metrics_2d.json"
        assert scores.samefile(cached[0].parent / "val_metrics_2d.json")
        assert all(k.startswith("val/") for k in json.loads(scores.read_text()))
        assert len(list((run_dir / "csv_2d").rglob("metrics.csv"))) <= 1


def test_the_2d_cache_key_names_the_data_root_however_it_is_spelled(tmp_path, monkeypatch):
    """A sweep run with BUOL_ROOT=/abs/root and one run from /abs/root without it read the same
    dataset (data.root /abs/root/data/x against ./data/x): one 2D model, not two."""
    monkeypatch.chdir(tmp_path)
    relative = stage2d_cache.stage2d_key(tiny_config(tmp_path, Path("data") / "x"))
    absolute = stage2d_cache.stage2d_key(tiny_config(tmp_path, tmp_path / "data" / "x"))
    other = stage2d_cache.stage2d_key(tiny_config(tmp_path, tmp_path / "elsewhere" / "x"))
    assert relative == absolute != other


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


# ------------------------------------------------------------------------- the data root
def _snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def test_a_users_16_4_4_root_is_refused_and_left_byte_identical(tmp_path):
    """README flow: generate at one's own counts, then train with data.root=DIR. The config's
    counts differ, so the run refuses, says what differs and how to use it (it used to delete
    DIR and generate the config's dataset there)."""
    from buol.data.synthetic.cli import main
    from buol.data.synthetic.root import DatasetMismatch
    from buol.pipeline import run

    mine = tmp_path / "mine"
    main(
        [
            "--root",
            str(mine),
            "--train",
            "16",
            "--val",
            "4",
            "--test",
            "4",
            "--image-size",
            "64",
            "48",
            "--grid-size",
            "32",
            "--voxel-size",
            "0.24",
            "--workers",
            "1",
            "--quiet",
        ]
    )
    before = _snapshot(mine)
    cfg = tiny_config(tmp_path / "out", mine, "trainer.fast_dev_run=true")
    cfg.data.synthetic.default_root = str(mine)  # even the default root is never replaced
    expected = r"train: 16 there, 6 in the config; val: 4 there, 2 in the config.*left as it is"
    with pytest.raises(DatasetMismatch, match=expected) as err:
        run(cfg)
    assert "data.synthetic.train=16 data.synthetic.val=4 data.synthetic.test=4" in str(err.value)
    assert "data.synthetic.regenerate=true" in str(err.value)
    assert _snapshot(mine) == before

    # The overrides of the message train on it as it is.
    counts = ["data.synthetic.train=16", "data.synthetic.val=4", "data.synthetic.test=4"]
    run(tiny_config(tmp_path / "use", mine, "trainer.fast_dev_run=true", *counts))
    assert _snapshot(mine) == before

    # Replaced only on request.
    cfg = tiny_config(tmp_path / "new", mine, "stage=2d", "trainer.fast_dev_run=true",
                      "data.synthetic.regenerate=true")  # fmt: skip
    run(cfg)
    assert len((mine / "train_list.txt").read_text().split()) == 6


def test_a_mistyped_root_is_an_error_and_creates_nothing(tmp_path, tiny_root):
    from buol.pipeline import run

    typo = tmp_path / "tinny"
    cfg = tiny_config(tmp_path, typo, "trainer.fast_dev_run=true")
    cfg.data.synthetic.default_root = str(tiny_root)
    with pytest.raises(FileNotFoundError, match=rf"data.root={typo} does not exist"):
        run(cfg)
    assert not typo.exists()


def test_truncated_dataset_json_is_reported_once_by_name(tmp_path, tiny_root):
    import shutil

    from buol.data.io import DataError
    from buol.pipeline import run

    copy = tmp_path / "copy"
    shutil.copytree(tiny_root, copy)
    text = (copy / "dataset.json").read_text()
    (copy / "dataset.json").write_text(text[: len(text) // 2])
    before = _snapshot(copy)
    with pytest.raises(DataError, match=r"copy/dataset.json: cannot be read .*truncated") as err:
        run(tiny_config(tmp_path, copy, "trainer.fast_dev_run=true"))
    assert str(err.value).count("dataset.json") == 1 and "not a buol" not in str(err.value)
    assert _snapshot(copy) == before


def test_partial_leftovers_are_removed_when_the_dataset_is_reused(tmp_path, tiny_root):
    dead = f".{tiny_root.name}.partial-{2**22 + 7}-abc"
    (tiny_root.parent / dead / "room_00000").mkdir(parents=True)
    instantiate(tiny_config(tmp_path, tiny_root).data).prepare_data()
    assert not (tiny_root.parent / dead).exists()


# ------------------------------------------------------------------------- the data check
def _corrupt_copy(tiny_root: Path, tmp: Path, split: str = "test") -> tuple[Path, Path]:
    """A copy of the tiny root with one frame's geometry truncated; (root, bad file)."""
    import shutil

    from buol.data.dataset_root import read_split
    from buol.data.readers import frame_paths

    copy = tmp / "copy"
    shutil.copytree(tiny_root, copy)
    bad = frame_paths(copy, read_split(copy, split)[-1])["geometry"]
    bad.write_bytes(bad.read_bytes()[:1000])
    return copy, bad


def test_a_corrupt_test_frame_fails_before_the_first_training_step(tmp_path, tiny_root):
    """It surfaced only when the test loader reached it, after the 2D and 3D stages."""
    copy, bad = _corrupt_copy(tiny_root, tmp_path)
    proc = train_py(tmp_path, f"data.root={copy}", *ONE_BATCH, f"hydra.run.dir={tmp_path}/run")
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 1, out[-3000:]
    assert "the data check found 1 problem(s)" in out and f"{bad}: corrupt or truncated" in out
    assert "Traceback" not in out
    # Nothing trained: no checkpoint, no metrics (only Hydra's files, the printed config tree
    # and the run lock).
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        ".hydra", ".run.lock", "config_tree.log", "train.log"]


def test_loader_worker_errors_reach_the_user_as_one_line(tmp_path, tiny_root, capsys):
    from torch.utils.data import DataLoader

    from buol.data.dataset import FrameDataset, FrameLoadError
    from buol.evaluate import main

    copy, bad = _corrupt_copy(tiny_root, tmp_path)
    args = ["--data-root", str(copy), "--split", "test", "--predictions", str(tmp_path),
            "--missing", "empty", "--workers", "1"]  # fmt: skip
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {bad}: ") and err.count("\n") == 1, err

    dataset = FrameDataset(copy, "test", image_size=(64, 48), grid_size=32, voxel_size=0.24,
                           num_planes=25)  # fmt: skip
    loader = DataLoader(dataset, batch_size=None, num_workers=1)
    with pytest.raises(FrameLoadError) as caught:
        list(loader)
    assert "\n" not in str(caught.value) and str(bad) in str(caught.value)


def test_prune_deletes_unused_cache_entries_and_keeps_busy_ones(tmp_path, capsys):
    old = time.time() - 40 * 86400
    for key in ("old", "recent", "busy"):
        entry = tmp_path / "cache" / "stage2d" / key
        entry.mkdir(parents=True)
        (entry / "model2d.ckpt").write_bytes(b"x" * 1000)
        if key != "recent":
            os.utime(entry / "model2d.ckpt", (old, old))
    with file_lock(tmp_path / "cache/stage2d/busy/.lock", 0):  # a run is training this one
        deleted = stage2d_cache.prune(tmp_path / "cache", older_than_days=30)
    assert [p.name for p in deleted] == ["old"]
    assert sorted(p.name for p in (tmp_path / "cache/stage2d").iterdir()) == ["busy", "recent"]
    assert stage2d_cache.main(["--cache-dir", str(tmp_path / "cache"), "--older-than", "0"]) == 0
    assert "deleted 2 2D cache entries" in capsys.readouterr().out
    assert not list((tmp_path / "cache/stage2d").iterdir())


@pytest.mark.parametrize("var", ["RANK", "LOCAL_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK"])
def test_every_launchers_rank_variable_marks_a_non_zero_rank(monkeypatch, var):
    # SLURM tasks set only SLURM_PROCID: read as rank 0 they would all take the cache lock and
    # deadlock against their real rank 0 (found in a review).
    for name in ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK"):
        monkeypatch.delenv(name, raising=False)
    assert stage2d_cache.is_rank_zero()
    monkeypatch.setenv(var, "0")
    assert stage2d_cache.is_rank_zero()
    monkeypatch.setenv(var, "3")
    assert not stage2d_cache.is_rank_zero()
