"""The frozen 2D outputs kept across the 3D epochs: the same outputs, fewer 2D forwards."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from test_pipeline import assert_3d_stage_learned, data_root, tiny_config  # noqa: F401 - data_root: a fixture

from buol.lit.memo2d import Outputs2DMemo
from buol.pipeline import run


class CountingModel:
    """A 2D-model stand-in with per-frame outputs, counting its forwards."""

    def __init__(self) -> None:
        self.calls = 0
        self.weight = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))

    def __call__(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        self.calls += 1
        x = torch.einsum("oc,bchw->bohw", self.weight, image)
        return {"semantic2d": x, "depth": x[:, :1].exp()}


FRAMES = [f"frame{i:03d}" for i in range(6)]
IMAGES = torch.rand(6, 3, 4, 5, generator=torch.Generator().manual_seed(1))
FRAME_BYTES = (5 + 1) * 4 * 5 * 4  # float32 channels x pixels x bytes


def test_kept_frames_give_each_frame_its_own_outputs_in_any_batch_order():
    model, memo = CountingModel(), Outputs2DMemo(max_bytes=2**20)
    for start in (0, 3):  # the first epoch, two batches of 3
        memo.outputs(FRAMES[start : start + 3], IMAGES[start : start + 3], model)
    assert model.calls == 2 and len(memo) == 6 and memo.bytes == 6 * FRAME_BYTES
    order = [4, 0, 5]  # a later epoch's shuffled batch: stacked from the memo, no forward
    out = memo.outputs([FRAMES[i] for i in order], IMAGES[order], model)
    assert model.calls == 2
    for b, i in enumerate(order):  # naive reference: the frame alone through the model
        alone = CountingModel.__call__(model, IMAGES[i : i + 1])
        for key in ("semantic2d", "depth"):
            torch.testing.assert_close(out[key][b], alone[key][0])  # a batch of 1 rounds apart


def test_budget_keeps_only_the_frames_that_fit():
    model, memo = CountingModel(), Outputs2DMemo(max_bytes=4 * FRAME_BYTES)
    memo.outputs(FRAMES[:3], IMAGES[:3], model)
    memo.outputs(FRAMES[3:], IMAGES[3:], model)
    assert len(memo) == 4 and memo.bytes == 4 * FRAME_BYTES
    memo.outputs(FRAMES[:3], IMAGES[:3], model)
    assert model.calls == 2  # all three kept
    memo.outputs(FRAMES[2:5], IMAGES[2:5], model)  # frame 4 was not kept: the batch runs
    assert model.calls == 3 and len(memo) == 4


def test_no_budget_or_no_frame_names_always_runs_the_model():
    model = CountingModel()
    off = Outputs2DMemo(max_bytes=0)
    for _ in range(2):
        off.outputs(FRAMES[:2], IMAGES[:2], model)
    Outputs2DMemo(max_bytes=2**20).outputs(None, IMAGES[:2], model)
    assert model.calls == 3 and len(off) == 0


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="memory budget must be >= 0 bytes, got -1"):
        Outputs2DMemo(max_bytes=-1)
    with pytest.raises(ValueError, match="2 frame names for a batch of 3 images"):
        Outputs2DMemo(max_bytes=2**20).outputs(FRAMES[:2], IMAGES[:3], CountingModel())


def count_3d_training_forwards(monkeypatch) -> dict[int, list[int]]:
    """Patch the frozen 2D model (``Model2D.forward``) to count its forwards during the 3D
    stage's training steps: {3D epoch: [batch size of each forward]}. The 2D stage's own
    training and the 3D validation / test forwards are not counted."""
    from buol.lit.stage3d import Stage3D
    from buol.models.model2d import Model2D

    forwards: dict[int, list[int]] = {}
    epoch: list[int] = []  # the 3D epoch while a Stage3D training step runs, else empty
    forward, training_step = Model2D.forward, Stage3D.training_step

    def counted_forward(self, image):
        if epoch:
            forwards.setdefault(epoch[0], []).append(image.shape[0])
        return forward(self, image)

    def marked_training_step(self, batch, batch_idx):
        epoch.append(self.current_epoch)
        try:
            return training_step(self, batch, batch_idx)
        finally:
            epoch.pop()

    monkeypatch.setattr(Model2D, "forward", counted_forward)
    monkeypatch.setattr(Stage3D, "training_step", marked_training_step)
    return forwards


def test_two_3d_epochs_train_the_same_model_with_or_without_the_memo(
    tmp_path,
    data_root,  # noqa: F811
    monkeypatch,
):
    """End to end on the tiny benchmark, two 3D epochs of 3 shuffled batches: a run that trains
    the 2D model and recomputes its outputs, then one that takes the same model from the cache
    and keeps its outputs, end with the same 3D weights and test metrics (BU: a tiny BUOL run on
    a one-step 2D model lifts nothing, so its weights would not move). Counted, the memo run's
    second epoch makes no 2D forward; without the memo it makes one per batch."""
    common = ["model=bu", "trainer.limit_val_batches=1", "budget.stage2d.max_epochs=1",
              "trainer.limit_train_batches=1", "budget.stage3d.max_epochs=2",
              "budget.stage3d.limit_test_batches=1",
              f"paths.cache_dir={tmp_path}/cache"]  # fmt: skip
    results = {}
    for gb in (0, 1):
        cfg = tiny_config(
            tmp_path / str(gb), data_root, *common, f"model.stage3d.outputs2d_memory_gb={gb}"
        )
        with monkeypatch.context() as patch:
            forwards = count_3d_training_forwards(patch)
            run(cfg)
        # 6 training frames in batches of 2: 3 forwards in the first epoch; in the second,
        # 3 again without the memo, none with it (every frame's outputs are kept)
        assert forwards == ({0: [2, 2, 2], 1: [2, 2, 2]} if gb == 0 else {0: [2, 2, 2]}), gb
        folder = tmp_path / str(gb) / "run"
        assert_3d_stage_learned(folder)
        state = torch.load(folder / "model3d.ckpt", map_location="cpu", weights_only=False)
        results[gb] = (json.loads((folder / "test_metrics.json").read_text()), state)
        # the EpochTimer callback (conf/callbacks/default.yaml): one wall time per 3D epoch
        with next(folder.glob("csv_3d/*/metrics.csv")).open() as f:
            times = [float(r["time/train_epoch_s"]) for r in csv.DictReader(f)
                     if r.get("time/train_epoch_s")]  # fmt: skip
        assert len(times) == 2 and all(t > 0 for t in times)
    assert results[0][0] == results[1][0]
    weights = [results[gb][1]["state_dict"] for gb in (0, 1)]
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key
