"""The 2D stage: trains the 2D model (semantics, centers, offsets, depth, multi-plane occupancy)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn
from torchmetrics import MeanMetric
from torchmetrics.classification import MulticlassJaccardIndex

from buol.classes import NUM_LOGITS
from buol.classes import class_table as get_class_table
from buol.lit.common import (
    build_optimizers,
    follow_budget,
    log_training_loss,
    plain,
    total_loss,
)
from buol.models.bn_recalibration import recalibrate_batchnorm

STAGE_KEY = "buol_stage"


def _final_step(trainer) -> bool:
    """Whether the batch that just ended is the fit's last (max_steps or the last epoch's)."""
    if trainer.max_steps is not None and trainer.max_steps > 0:
        if trainer.global_step >= trainer.max_steps:
            return True
    last_epoch = trainer.max_epochs is not None and trainer.current_epoch + 1 >= trainer.max_epochs
    return bool(trainer.is_last_batch and last_epoch)


def _frame(values: dict, b: int) -> dict:
    """Frame ``b`` of a batch (tensors sliced to a batch of one; other entries as they are)."""
    return {k: v[b : b + 1] if isinstance(v, Tensor) else v for k, v in values.items()}


class Stage2D(L.LightningModule):
    """LightningModule of the 2D stage.

    Args:
        model: the 2D model (``buol.models.Model2D``).
        loss: its loss (``buol.models.Loss2D``), returning named, weighted terms.
        optimizer: partial optimizer factory.
        scheduler: partial LR scheduler factory, stepped every iteration, or None.
        model_config: the spec the 2D model was built from (``buol.lit.frozen2d.model_spec``);
            stored in the checkpoint so the 3D stage can rebuild the frozen 2D model from the
            checkpoint alone.
        dataset: class table of the per-category IoUs (``val/iou/<name>``, ``val/miou`` over
            the table's categories, ``val/miou_th`` over its things).
        bn_recalibration_batches: after the last training step (before its validation),
            re-estimate every BatchNorm's statistics on this many training batches with the
            final weights (``buol.models.bn_recalibration``); the same fixed frames on every
            rank. 0 = off (the official training).
    """

    def __init__(
        self,
        model: nn.Module,
        loss: nn.Module,
        optimizer: Callable[..., torch.optim.Optimizer],
        scheduler: Callable[..., Any] | None = None,
        model_config: dict | None = None,
        dataset: str = "front3d",
        bn_recalibration_batches: int = 0,
    ) -> None:
        super().__init__()
        if bn_recalibration_batches < 0:
            raise ValueError(
                f"bn_recalibration_batches must be >= 0, got {bn_recalibration_batches}"
            )
        self.bn_recalibration_batches = int(bn_recalibration_batches)
        self.save_hyperparameters({"model_config": plain(model_config), "dataset": dataset})
        self.model, self.loss = model, loss
        self.optimizer_factory, self.scheduler_factory = optimizer, scheduler
        self.val_loss, self.test_loss = MeanMetric(), MeanMetric()
        self.val_depth_abs, self.val_semantic_acc = MeanMetric(), MeanMetric()
        self.classes = get_class_table(dataset)
        self.val_iou = MulticlassJaccardIndex(NUM_LOGITS, average="none", ignore_index=255)

    def forward(self, image: Tensor) -> dict[str, Tensor]:
        return self.model(image)

    def model_step(self, batch: dict) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        outputs = self.model(batch["image"])
        return self.loss(outputs, batch), outputs

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        return log_training_loss(self, self.model_step(batch)[0], batch["image"].shape[0])

    def on_train_batch_end(self, outputs: Any, batch: dict, batch_idx: int) -> None:
        if self.bn_recalibration_batches and _final_step(self.trainer):
            with self.trainer.precision_plugin.forward_context():
                count = recalibrate_batchnorm(self.model, self._recalibration_images(batch))
            self.print(f"BatchNorm statistics re-estimated on {count} training batches")

    def _recalibration_images(self, batch: dict):
        """(B, 3, H, W) image batches of fixed training frames (a permutation seeded by 0,
        so every rank and every run of a config use the same), B = the training batch size."""
        loader = self.trainer.train_dataloader
        dataset = getattr(loader, "dataset", None)
        if dataset is None:
            raise RuntimeError("bn_recalibration_batches: the training loader has no dataset")
        # the loader's batch size: the epoch's last batch may be smaller
        size = getattr(loader, "batch_size", None) or batch["image"].shape[0]
        order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0))
        for start in range(0, min(len(dataset), size * self.bn_recalibration_batches), size):
            frames = [dataset[int(i)]["image"] for i in order[start : start + size]]
            if len(frames) > 1:  # a batch of one has no batch statistics
                yield torch.stack(frames).to(self.device)

    def _eval_step(self, batch: dict, prefix: str, loss_metric: MeanMetric) -> None:
        outputs = self.model(batch["image"])
        # The loss of each frame alone: the 2D terms pool pixels over a batch, so a batch's loss
        # depends on which frames share it (and DDP splits the frames over ranks differently);
        # the mean over frames, synced by the metric, is that of one process on any batching.
        frames = [total_loss(self.loss(_frame(outputs, b), _frame(batch, b))).detach()
                  for b in range(batch["image"].shape[0])]  # fmt: skip
        loss_metric.update(torch.stack(frames))
        depth, gt = outputs["depth"][:, 0], batch["depth"]
        valid = gt > 0
        if valid.any():
            self.val_depth_abs.update((depth - gt).abs()[valid].mean())
        pred = outputs["semantic2d"].argmax(1)
        labelled = batch["semantic2d"] > 0
        if labelled.any():
            self.val_semantic_acc.update((pred == batch["semantic2d"])[labelled].float().mean())
        self.val_iou.update(pred, batch["semantic2d"])
        self.log(f"{prefix}/loss", loss_metric, prog_bar=True, batch_size=gt.shape[0])

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "val", self.val_loss)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "test", self.test_loss)

    def _log_quality(self, prefix: str) -> None:
        # Depth error (metres) and pixel accuracy on labelled pixels: 2D-stage health, not PRQ.
        if self.val_depth_abs.update_count:
            self.log(f"{prefix}/depth_abs_m", self.val_depth_abs.compute())
        if self.val_semantic_acc.update_count:
            self.log(f"{prefix}/semantic_acc", self.val_semantic_acc.compute())
        if self.val_iou.update_count:
            iou = 100 * self.val_iou.compute()
            per_class = {c: iou[c] for c in self.classes.categories}
            self.log_dict({f"{prefix}/iou/{self.classes.name(c)}": v for c, v in per_class.items()})
            self.log(f"{prefix}/miou", torch.stack(list(per_class.values())).mean())
            self.log(f"{prefix}/miou_th", iou[list(self.classes.things)].mean(), prog_bar=True)
        self.val_depth_abs.reset()
        self.val_semantic_acc.reset()
        self.val_iou.reset()

    def on_validation_epoch_end(self) -> None:
        self._log_quality("val")

    def on_test_epoch_end(self) -> None:
        self._log_quality("test")

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[STAGE_KEY] = "2d"

    def on_train_start(self) -> None:
        follow_budget(self.trainer)

    def configure_optimizers(self) -> dict:
        return build_optimizers(
            self.parameters(),
            self.optimizer_factory,
            self.scheduler_factory,
            self.trainer.estimated_stepping_batches,
        )
