"""DDP training on two CPU processes (``trainer=ddp_cpu``): both stages, then the test split.

``python train.py`` runs in a subprocess because Lightning's ``ddp`` starts rank 1 by re-running
the command line. A Python audit hook (``tests/io_trace``) records which process (LOCAL_RANK)
opened or renamed which file from Python, so the test sees the real reads of each rank. Writes
are checked on the file system as well: the hook cannot see a file that C++ opens
(``torch.save`` to a path), so rank 1 gets a run folder of its own, which must stay empty.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import lightning as L
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf
from test_pipeline import CONF, TINY

from buol.data.dataset_root import read_split
from buol.lit.frozen2d import model_spec
from buol.predict.model import load_stage3d

ROOT = Path(__file__).resolve().parents[1]
# 8 training frames at 2 per batch: 4 steps in one process, 2 per rank in two. 3 val / test
# frames do not split evenly over 2 ranks (Lightning's sampler would repeat one).
DATA = ["data.synthetic.train=8", "data.synthetic.val=3", "data.synthetic.test=3",
        "budget.stage2d.max_epochs=1", "budget.stage3d.max_epochs=1",
        "budget.stage2d.check_val_every_n_epoch=1",
        "budget.stage3d.check_val_every_n_epoch=1",
        # The pre-training data check (rank 0) reads every frame: not what this test observes.
        "data.check=false",
        # Ground-truth depth, occupancy and semantics (the 2D model still gives the centers):
        # two training steps then reconstruct something, so the 3D losses and PRQ compared
        # with one process are not all zero.
        "model.stage3d.oracle2d=[depth,occupancy2d,semantic2d]"]  # fmt: skip


def train(tmp: Path, name: str, *overrides: str, status: int = 0) -> tuple[Path, dict[str, list]]:
    """``python train.py`` into ``tmp/name`` (exit ``status`` expected, its own session, so a
    signal to its process group stays in it); returns the run folder and {rank: [(kind, path)]}.
    With the ``PER_RANK`` overrides, rank r's run folder is ``tmp/name_rank<r>``."""
    trace = tmp / f"trace_{name}"
    paths = os.pathsep.join([str(ROOT / "tests" / "io_trace"), str(ROOT / "tests")])
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=paths)
    env |= {"BUOL_IO_TRACE": str(trace), "BUOL_IO_TRACE_ROOT": str(tmp)}
    for key in ("LOCAL_RANK", "RANK", "WORLD_SIZE", "NODE_RANK"):
        env.pop(key, None)
    command = [sys.executable, "train.py", *TINY, *DATA, f"paths.root_dir={tmp}",
               f"data.root={tmp}/data", f"data.synthetic.default_root={tmp}/data",
               f"hydra.run.dir={tmp}/{name}", *overrides]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
                          start_new_session=True)  # fmt: skip
    assert done.returncode == status, done.stderr[-4000:]
    events = defaultdict(list)
    for file in trace.glob("*.tsv"):
        for line in file.read_text().splitlines():
            rank, kind, path = line.split("\t")
            events[int(rank)].append((kind, Path(path)))
    return tmp / name, events


# paths.output_dir per process: a launched rank re-runs this command line with its LOCAL_RANK
# set (rank 0 resolves it unset or "0"), so each rank's run files go to a folder of its own.
PER_RANK = "paths.output_dir=${hydra:run.dir}_rank${oc.env:LOCAL_RANK,0}"


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``folder`` (none if absent): {relative path: (bytes, mtime in ns)}."""
    files = (p for p in folder.rglob("*") if p.is_file()) if folder.exists() else ()
    return {p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in files}  # fmt: skip


def frames_read(events: list, data: Path, split: str) -> set[str]:
    """Names of the frames of ``split`` whose image this process read."""
    read = {f"{p.parent.name}/{p.stem[4:]}" for kind, p in events if kind == "read"
            and p.name.startswith("rgb_")}  # fmt: skip
    return read & set(read_split(data, split))


def writers(events: dict[int, list], path: Path) -> list[int]:
    """Ranks that wrote (opened for writing or renamed onto) ``path``, once per write."""
    return sorted(r for r, ev in events.items() for kind, p in ev if p == path and kind != "read")


def test_ddp_trains_both_stages_on_two_processes(tmp_path):
    rank1 = tmp_path / "ddp_rank1"
    before = snapshot(rank1)
    _, events = train(tmp_path, "ddp", "trainer=ddp_cpu", PER_RANK)
    run = tmp_path / "ddp_rank0"
    assert sorted(events) == [0, 1]  # two processes did the work
    data = tmp_path / "data"

    # Each rank trains on its own shard; the test split is scored on every frame exactly once.
    for split in ("train", "val", "test"):
        shards = [frames_read(events[r], data, split) for r in (0, 1)]
        assert shards[0] and shards[1] and not shards[0] & shards[1], split
        assert shards[0] | shards[1] == set(read_split(data, split)), split
    last = torch.load(run / "checkpoints_3d" / "last.ckpt", map_location="cpu", weights_only=True)
    assert last["global_step"] == 2  # 8 frames / (2 ranks x batch 2), not 4

    # The 2D cache entry and every run file are written by rank 0 only, the cache entry once.
    cached = list((tmp_path / "cache" / "stage2d").glob("*/model2d.ckpt"))
    assert len(cached) == 1
    assert writers(events, cached[0]).count(0) == 1 and 1 not in writers(events, cached[0])
    assert any(p == cached[0] for kind, p in events[1] if kind == "read")  # rank 1 loads it
    # Rank 1 made its run folder (run() does on every rank) and wrote nothing into it, from
    # Python or C++; rank 0's holds the run's files, those torch.save wrote included.
    assert rank1.is_dir() and snapshot(rank1) == before == {}, snapshot(rank1)
    written = snapshot(run)
    expected = ["checkpoints_3d/last.ckpt", "model3d.ckpt", "test_metrics.json", "test_table.md"]
    assert all(written.get(name, (0,))[0] > 0 for name in expected), sorted(written)
    assert [p.name for p in (run / "checkpoints_3d").iterdir()] == ["last.ckpt"]
    assert not list(run.glob("csv_3d/version_1"))

    # The PRQ of the two-process run is that of one process on the same weights.
    ddp = json.loads((run / "test_metrics.json").read_text())
    one, _ = train(tmp_path, "one", f"ckpt_path={run / 'checkpoints_3d' / 'last.ckpt'}")
    single = json.loads((one / "test_metrics.json").read_text())
    # The per-category counts say how many GT segments were scored: a frame counted twice or
    # left out would show in them.
    assert sum(v for k, v in ddp.items() if k.startswith("test/fn/")) > 0
    # test/loss is synced over the ranks: one process's, up to the order of the sums.
    ddp_loss, single_loss = ddp.pop("test/loss"), single.pop("test/loss")
    assert ddp_loss > 0 and math.isclose(ddp_loss, single_loss, rel_tol=1e-5)
    assert ddp == single

    # val/loss of both stages, synced likewise: one process validating the same weights.
    cfg = _config(tmp_path)
    for stage, weights in (("2d", cached[0]), ("3d", run / "checkpoints_3d" / "last.ckpt")):
        logged = _last(run, stage, "val/loss")
        assert logged > 0 and math.isclose(logged, _validate(cfg, stage, weights), rel_tol=1e-5)

    # Killed after the first of the epoch's two steps (saved at each step), then resumed in its
    # folder: each rank continues its shard of the epoch's order, and the 2D model is the one
    # the uninterrupted run above trained (Lightning's restart of the epoch retrained step 1's
    # batches at step 2).
    stage = ["trainer=ddp_cpu", "stage=2d", "cache_2d=false", "checkpoint.every_n_train_steps=1"]
    kill = ["+callbacks.stop._target_=stop_at.SignalAt", "+callbacks.stop.step=1",
            "+callbacks.stop.signum=SIGKILL", "+callbacks.stop.group=true"]  # fmt: skip
    killed, _ = train(tmp_path, "killed", *stage, *kill, status=-9)
    assert torch.load(killed / "checkpoints_2d/last.ckpt", weights_only=True)["global_step"] == 1
    train(tmp_path, "killed", *stage)
    resumed = torch.load(killed / "model2d.ckpt", weights_only=True)["state_dict"]
    reference = torch.load(cached[0], weights_only=True)["state_dict"]
    assert resumed.keys() == reference.keys()
    for name, value in reference.items():
        assert torch.equal(resumed[name], value), name


def _last(run: Path, stage: str, key: str) -> float:
    """The last value of ``key`` in the stage's CSV log (written by rank 0)."""
    (log,) = (run / f"csv_{stage}").rglob("metrics.csv")
    return [float(r[key]) for r in csv.DictReader(log.open()) if r.get(key)][-1]


def _config(tmp: Path):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("train", overrides=[*TINY, *DATA, f"paths.root_dir={tmp}",
                                           f"data.root={tmp}/data",
                                           f"data.synthetic.default_root={tmp}/data"])  # fmt: skip


def _validate(cfg, stage: str, weights: Path) -> float:
    """val/loss of one process (batches of the run's size) on the weights of ``weights``."""
    torch.set_flush_denormal(True)  # as train.py
    datamodule = instantiate(cfg.data)
    if stage == "2d":
        spec = model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True))
        module = instantiate(cfg.model.stage2d, model_config=spec)
        module.load_state_dict(torch.load(weights, weights_only=True)["state_dict"])
        datamodule.volumes = False
    else:
        module = load_stage3d(weights, cfg)
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        precision=cfg.trainer.precision,
    )  # the run's: bf16-mixed on native bf16
    trainer.validate(module, datamodule=datamodule, verbose=False)
    return float(trainer.callback_metrics["val/loss"])
