"""End to end runs that mean something: BUOL's 3D stage, on a 2D model that lifts (the cached
``lifting_2d`` fixture of conftest.py), learns from the lifted predictions.

A run with the 3D stage trained 3 epochs (72 steps of 2 frames) is compared with the same run
whose 3D stage is not trained (``budget.stage3d.max_epochs=0``: same data, same 2D model, same
3D initialisation, same test frames). Margins are relative to that control, so a change of the
3D network's structure moves both arms.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from conftest import LIFT_DATA
from hydra.utils import instantiate
from prq_checks import assert_consistent_metrics, predicted_segments
from test_pipeline import tiny_config

from buol.classes import class_table
from buol.lit.frozen2d import load_model2d
from buol.metrics.functional import _prq_compute
from buol.pipeline import run

# Measured over seeds 0-4 (8 test frames; 2 cores shared with another job): untrained PRQ 0-3.2,
# test loss 22.6-26.4; trained 3 epochs PRQ 4.0-9.0, i.e. 4.0-8.0 points above the untrained run
# of the same seed; test loss 0.75-0.82 of the untrained one; mean training loss of the last
# epoch 0.80-0.83 of the first. A 3D stage that learns nothing gives ratios of 1 and no gain.
EPOCHS = 3
PRQ_GAIN = 2.0  # PRQ points the trained 3D stage scores above the untrained one, at least
LOSS_RATIO = 0.9  # trained / untrained test loss, and last / first epoch training loss, at most
# Voxels lifted per test frame by the cached 2D model: measured 176-313 on 5 of the 8 frames; the
# other 3 have no predicted room layout left after the erosion, so the room bound lifts nothing.
MIN_LIFTED, MIN_FRAMES = 100, 4


def _buol(tmp: Path, root: Path, model2d: Path, epochs: int) -> Path:
    cfg = tiny_config(tmp, root, *LIFT_DATA, "model=buol", f"ckpt_2d={model2d}",
                      f"budget.stage3d.max_epochs={epochs}", "trainer.limit_val_batches=1",
                      "checkpoint.every_n_epochs=null", "checkpoint.every_n_train_steps=null",
                      "trainer.log_every_n_steps=1")  # fmt: skip
    run(cfg)
    return tmp / "run"


def lifted_per_frame(root: Path, model2d: Path, split: str = "test") -> list[int]:
    """Voxels BUOL's lifting (``lifted["mask"]``) takes from ``model2d`` on each frame of
    ``split``."""
    cfg = tiny_config(root.parent, root, *LIFT_DATA, "model=buol")
    model, _ = load_model2d(model2d)
    lifting = instantiate(cfg.model.stage3d.lifting)
    data = instantiate(cfg.data)
    data.setup("fit" if split == "train" else split)
    counts = []
    with torch.no_grad():
        for batch in getattr(data, f"{split}_dataloader")():
            out = model(batch["image"])
            heads = {k: out[k] for k in ("depth", "semantic2d", "occupancy2d")}
            lifted = lifting(intrinsic=batch["intrinsic"], **heads)
            counts += lifted["mask"].flatten(1).sum(1).tolist()
    return counts


def _epoch_losses(folder: Path) -> dict[int, list[float]]:
    with next(folder.glob("csv_3d/*/metrics.csv")).open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/loss")]
    losses: dict[int, list[float]] = {}
    for row in rows:
        losses.setdefault(int(row["epoch"]), []).append(float(row["train/loss"]))
    return losses


def test_the_cached_2d_model_lifts_voxels_on_most_test_frames(lift_root, lifting_2d):
    counts = lifted_per_frame(lift_root, lifting_2d)
    assert len(counts) == 8 and sum(c >= MIN_LIFTED for c in counts) >= MIN_FRAMES, counts


def test_buol_3d_stage_learns_on_a_2d_model_that_lifts(tmp_path, lift_root, lifting_2d):
    untrained = _buol(tmp_path / "untrained", lift_root, lifting_2d, epochs=0)
    trained = _buol(tmp_path / "trained", lift_root, lifting_2d, epochs=EPOCHS)
    scores = {name: json.loads((folder / "test_metrics.json").read_text())
              for name, folder in (("untrained", untrained), ("trained", trained))}  # fmt: skip
    for name, values in scores.items():
        assert_consistent_metrics(values)
        assert name == "untrained" or predicted_segments(values) > 5, values
    # The control: an untrained 3D stage on the same lifted inputs scores little.
    assert scores["trained"]["test/prq"] >= scores["untrained"]["test/prq"] + PRQ_GAIN, scores
    assert scores["trained"]["test/loss"] <= LOSS_RATIO * scores["untrained"]["test/loss"], scores
    losses = _epoch_losses(trained)
    assert sorted(losses) == list(range(EPOCHS)) and all(len(v) == 24 for v in losses.values())
    first, last = (sum(losses[e]) / len(losses[e]) for e in (0, EPOCHS - 1))
    assert last <= LOSS_RATIO * first, (first, last)


def test_the_metric_checks_catch_an_inconsistent_table():
    """prq_checks accepts what _prq_compute returns for random counts and refuses the table
    with one value changed."""
    gen = torch.Generator().manual_seed(0)
    tp, fp, fn = (torch.randint(0, 6, (13,), generator=gen).double() for _ in range(3))
    tp[[2, 11]] = 0  # a thing and a stuff category without a true positive
    iou = tp * torch.rand(13, generator=gen).double()
    n = tp + fn
    classes = class_table("front3d")
    computed = _prq_compute(iou, tp, fp, fn, n, class_table=classes)
    table = {f"test/{k}": v for k, v in computed.items()}
    assert_consistent_metrics(table)
    assert predicted_segments(table) == sum(int(tp[c] + fp[c]) for c in classes.categories)
    name = next(k for k in table if k.startswith("test/prq/"))[len("test/prq/") :]
    changes = {f"test/prq/{name}": table[f"test/prq/{name}"] + 0.5, f"test/rrq/{name}": 100.0,
               "test/prq": table["test/prq"] * 1.01, f"test/tp/{name}": 0.0}  # fmt: skip
    for key, value in changes.items():
        with pytest.raises(AssertionError):
            assert_consistent_metrics({**table, key: value})
