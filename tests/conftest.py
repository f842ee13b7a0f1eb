"""Shared fixtures. Tests that read the real reference samples skip when ../shared is absent."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import pytest
import torch

REFERENCE_DATA = Path(
    os.environ.get(
        "BUOL_REFERENCE_DATA", Path(__file__).resolve().parents[2] / "shared" / "reference-data"
    )
)

# Two cores are shared by data loading and math in CI; one intra-op thread keeps tests predictable.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def reference_data() -> Path:
    """Folder with the real 3D-Front / Matterport3D samples; skips the test when absent."""
    if not (REFERENCE_DATA / "front3d-sample").is_dir():
        pytest.skip(f"reference samples not found at {REFERENCE_DATA} (set BUOL_REFERENCE_DATA)")
    return REFERENCE_DATA


# -------------------------------------------------------------- a 2D model that lifts
# The tiny benchmark of test_pipeline.TINY with 48 training frames. A one-step 2D model predicts
# no room layout, so BUOL's occupancy lifting (bounded by the room) lifts no voxel and its 3D
# stage trains nothing; 8 epochs here (192 steps, about 35 s on one idle core) lift voxels on 46
# of the 48 training frames (118-445 each) and on 5 of the 8 test frames (176-313 each).
LIFT_DATA = ("data.synthetic.train=48", "data.synthetic.val=2", "data.synthetic.test=8")
LIFT_2D = ("stage=2d", "cache_2d=false", "budget.stage2d.max_epochs=8",
           "trainer.limit_val_batches=1", "checkpoint.every_n_train_steps=null",
           "checkpoint.every_n_epochs=null", "logger=none")  # fmt: skip
STALE_S = 3600  # a cached model of other sources unused this long is deleted
SOURCES = Path(__file__).resolve().parents[1] / "src" / "buol"


def _sources_digest() -> str:
    """Hash of buol's sources and torch's version: a code change retrains the cached model."""
    digest = hashlib.sha1(torch.__version__.encode())
    for path in sorted(SOURCES.rglob("*.py")):
        digest.update(path.relative_to(SOURCES).as_posix().encode() + path.read_bytes())
    return digest.hexdigest()[:16]


@pytest.fixture(scope="session")
def lift_root(tmp_path_factory) -> Path:
    """The tiny benchmark with 48 training, 2 validation and 8 test frames (about 1 s)."""
    from hydra.utils import instantiate
    from test_pipeline import tiny_config

    root = tmp_path_factory.mktemp("lift") / "data"
    instantiate(tiny_config(root.parent, root, *LIFT_DATA).data).prepare_data()
    return root


@pytest.fixture(scope="session")
def lifting_2d(request, lift_root, tmp_path_factory) -> Path:
    """model2d.ckpt of a 2D model trained on ``lift_root`` until BUOL's lifting lifts voxels,
    for any TINY run (``ckpt_2d=...``). Trained once and kept in the pytest cache
    (.pytest_cache/d/buol-lifting-2d/<digest>/) until buol's sources change; the xdist workers
    share it through a lock."""
    from test_pipeline import tiny_config

    from buol.atomic import atomic_write, file_lock
    from buol.pipeline import run

    cache = Path(request.config.cache.mkdir("buol-lifting-2d"))
    key = hashlib.sha1(json.dumps([LIFT_DATA, LIFT_2D, _sources_digest()]).encode()).hexdigest()
    model = cache / key[:16] / "model2d.ckpt"
    with file_lock(cache / ".lock", timeout=1800, what="the tests' lifting 2D model"):
        if not model.is_file():
            tmp = tmp_path_factory.mktemp("lifting_2d")
            run(tiny_config(tmp, lift_root, *LIFT_DATA, *LIFT_2D))
            trained = (tmp / "run" / "model2d.ckpt").read_bytes()
            atomic_write(model, lambda path: path.write_bytes(trained))
        os.utime(model.parent)  # in use: a session on other sources keeps it for STALE_S
        stale = time.time() - STALE_S
        for old in cache.iterdir():  # 50 MB each: drop the other sources' models once unused
            if old.is_dir() and old != model.parent and old.stat().st_mtime < stale:
                shutil.rmtree(old, ignore_errors=True)
    return model
