"""The 3D stage: lifting + 3D model trained on a frozen 2D model, evaluated with PRQ."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import lightning as L
import torch
from torch import Tensor, nn
from torchmetrics import MeanMetric

from buol.classes import NUM_LOGITS
from buol.classes import class_table as get_class_table
from buol.lit.common import (
    build_optimizers,
    follow_budget,
    log_training_loss,
    plain,
    total_loss,
)
from buol.lit.frozen2d import build_frozen, check_compatible, load_model2d
from buol.lit.memo2d import Outputs2DMemo
from buol.lit.stage2d import STAGE_KEY
from buol.lit.visual import front_view, log_category_chart, log_samples
from buol.models.grouping2d import panoptic2d
from buol.models.grouping3d import scaled_min_segment_voxels
from buol.models.grouping3d_merge import panoptic_from_outputs
from buol.models.instance_channels import instance_channel_targets
from buol.models.oracle2d import KEYS as ORACLE_KEYS
from buol.models.oracle2d import oracle_keys, scale_depth_error, with_ground_truth

Grouping = Literal["centers2d", "centers3d", "channels"]
GROUPINGS: tuple[str, ...] = ("centers2d", "centers3d", "channels")


class Stage3D(L.LightningModule):
    """LightningModule of the 3D stage.

    Args:
        lifting: ``buol.models.Lifting`` (mode and assignment define the variant).
        model: ``buol.models.Model3D``.
        loss: ``buol.models.Loss3D``.
        metric: partial ``PanopticReconstructionQuality``; one instance per evaluation stage.
        optimizer, scheduler: partial factories.
        model2d_checkpoint: Stage2D checkpoint of the frozen 2D model (None when restoring a
            Stage3D checkpoint, which carries the 2D weights and config itself).
        expected_model2d: the 2D config of this run, checked against the checkpoint's.
        grouping: ``"centers2d"`` (BU, BUOL), ``"centers3d"`` (BU-3D), ``"channels"`` (TD-PD).
        grouping_options: keyword arguments of ``buol.models.grouping3d.panoptic3d``.
        dataset: class table name (``"front3d"`` or ``"matterport"``).
        num_samples: sample predictions logged to wandb per evaluation.
        oracle2d: lift the ground-truth 2D targets instead of the 2D model's predictions
            (``buol.models.oracle2d``): the 3D stage's upper bound, a diagnostic. A list of
            2D outputs (e.g. ``["depth", "occupancy2d"]``) replaces only those.
        depth_error_scale: the share of the 2D model's depth error kept where the ground truth
            is valid (``buol.models.oracle2d.scale_depth_error``): 1 = the model (default), 0 =
            the ground-truth depth; a diagnostic of how good the trained depth has to be.
        model2d_config: filled in automatically; stored so the checkpoint is self-contained.
        trust_checkpoint: load ``model2d_checkpoint`` even when it needs more than
            weights-only unpickling (``buol.safe_load``); only for a file the user trusts.
        outputs2d_memory_gb: GiB of the frozen 2D model's outputs on the training frames kept
            for the later epochs (``buol.lit.memo2d``); 0 recomputes them every epoch.
    """

    def __init__(
        self,
        lifting: nn.Module,
        model: nn.Module,
        loss: nn.Module,
        metric: Callable[[], Any],
        optimizer: Callable[..., torch.optim.Optimizer],
        scheduler: Callable[..., Any] | None = None,
        model2d_checkpoint: str | None = None,
        expected_model2d: dict | None = None,
        grouping: Grouping = "centers2d",
        grouping_options: dict | None = None,
        dataset: str = "front3d",
        num_samples: int = 4,
        model2d_config: dict | None = None,
        oracle2d: bool | Sequence[str] = False,
        depth_error_scale: float = 1.0,
        trust_checkpoint: bool = False,
        outputs2d_memory_gb: float = 0.0,
        **_: Any,
    ) -> None:
        super().__init__()
        if grouping not in GROUPINGS:
            raise ValueError(f"grouping must be centers2d, centers3d or channels, got {grouping!r}")
        if model2d_checkpoint is not None:
            self.model2d, model2d_config = load_model2d(
                model2d_checkpoint, expected_model2d, trust=trust_checkpoint
            )
        elif model2d_config is not None:  # restored from a Stage3D checkpoint: weights follow
            check_compatible(model2d_config, expected_model2d, source="the Stage3D checkpoint")
            self.model2d = build_frozen(model2d_config, None, source="Stage3D checkpoint")
        else:
            raise ValueError("Stage3D needs model2d_checkpoint (a Stage2D checkpoint)")
        self.save_hyperparameters(
            {
                "model2d_config": plain(model2d_config),
                "grouping": grouping,
                "dataset": dataset,
                "grouping_options": plain(grouping_options) or {},
            }
        )
        self.lifting, self.model, self.loss = lifting, model, loss
        self.optimizer_factory, self.scheduler_factory = optimizer, scheduler
        self.grouping, self.grouping_options = grouping, dict(grouping_options or {})
        self.classes = get_class_table(dataset)
        self.val_prq, self.test_prq = metric(), metric()
        self.val_loss, self.test_loss = MeanMetric(), MeanMetric()
        self.num_samples = num_samples
        self.oracle2d = oracle_keys(oracle2d)  # () for none, ORACLE_KEYS for all
        if not 0.0 <= depth_error_scale <= 1.0:
            raise ValueError(f"depth_error_scale must be in [0, 1], got {depth_error_scale}")
        self.depth_error_scale = float(depth_error_scale)
        self._samples: list = []
        self.memo2d = Outputs2DMemo(int(outputs2d_memory_gb * 2**30))
        # (G, 3G, 3) uint8 input | predicted | GT front views of the first test frame, and its name
        self.test_preview: tuple | None = None

    # ------------------------------------------------------------------ forward
    def train(self, mode: bool = True) -> Stage3D:
        super().train(mode)
        self.model2d.eval()  # frozen: BatchNorm statistics must not move
        return self

    @property
    def reads_ground_truth(self) -> bool:
        """Whether the lifted 2D outputs use the batch's ground truth (the diagnostics)."""
        return bool(self.oracle2d) or self.depth_error_scale != 1.0

    @property
    def needs_panoptic2d(self) -> bool:
        return self.grouping in ("centers2d", "channels")

    def _panoptic2d(self, out2d: dict[str, Tensor]) -> list:
        return [
            panoptic2d(
                out2d["semantic2d"][b],
                out2d["center2d"][b],
                out2d["offset2d"][b],
                thing_ids=self.classes.things,
            )
            for b in range(out2d["semantic2d"].shape[0])
        ]

    def _instance_inputs(self, pan2d: list) -> tuple[Tensor, Tensor]:
        instance2d = torch.stack([p.instance for p in pan2d])
        size = int(instance2d.max()) + 1 if instance2d.numel() else 1
        classes = torch.zeros(len(pan2d), size, dtype=torch.int64, device=instance2d.device)
        for b, p in enumerate(pan2d):
            classes[b, 1 : len(p.classes) + 1] = p.classes
        return instance2d, classes

    def outputs2d(
        self, image: Tensor, batch: dict | None, frames: Sequence[str] | None = None
    ) -> dict[str, Tensor]:
        """The frozen 2D model's outputs on (B, 3, H, W) ``image``, with those that
        ``oracle2d`` names taken from ``batch``'s ground truth instead. With the B training
        ``frames`` named, the model's outputs come from (and go to) ``self.memo2d``."""
        if not self.reads_ground_truth:
            return self.memo2d.outputs(frames, image, self.model2d)
        if batch is None:
            raise ValueError("oracle2d and depth_error_scale read ground-truth 2D: they need "
                             "the dataset batch")  # fmt: skip
        full = set(self.oracle2d) == set(ORACLE_KEYS)
        predicted = None if full else self.memo2d.outputs(frames, image, self.model2d)
        if predicted is not None and self.depth_error_scale != 1.0:
            depth = scale_depth_error(predicted["depth"], batch["depth"], self.depth_error_scale)
            predicted = {**predicted, "depth": depth}
        if not self.oracle2d:
            return predicted
        return with_ground_truth(predicted, batch, self.oracle2d, num_classes=NUM_LOGITS)

    def model_step(
        self, batch: dict, memo: bool = False
    ) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """Named losses and outputs of ``batch``; ``memo``: a training batch, whose 2D outputs
        may come from ``self.memo2d`` (only the training split: names are unique per split)."""
        frames = batch.get("frame") if memo else None
        with torch.no_grad():
            out2d = self.outputs2d(batch["image"], batch, frames)
        pan2d = self._panoptic2d(out2d) if self.needs_panoptic2d else None
        extra = {}
        if self.lifting.mode == "instance":
            extra["instance2d"], extra["instance_class"] = self._instance_inputs(pan2d)
        lifted = self.lifting(
            depth=out2d["depth"],
            intrinsic=batch["intrinsic"],
            semantic2d=out2d["semantic2d"],
            occupancy2d=out2d.get("occupancy2d"),
            **extra,
        )
        out3d = self.model(lifted)
        targets = batch
        if self.lifting.mode == "instance":
            targets = dict(batch)
            targets["instance_target"] = instance_channel_targets(
                batch["instance3d"],
                batch["instance2d"],
                extra["instance2d"],
                lifted["instance_channel"],
            )
        losses = self.loss(out3d, targets, lifted["mask"])
        return losses, {"out2d": out2d, "pan2d": pan2d, "lifted": lifted, "out3d": out3d}

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        losses = self.model_step(batch, memo=True)[0]
        return log_training_loss(self, losses, batch["image"].shape[0])

    # ------------------------------------------------------------------ evaluation
    def predict_panoptic(self, batch: dict, outputs: dict) -> list[dict[str, Tensor]]:
        """Per frame: ``semantic`` / ``instance`` (G, G, G) int64 and ``geometry`` float32."""
        out3d, pan2d = outputs["out3d"], outputs["pan2d"]
        h, w = outputs["out2d"]["depth"].shape[-2:]
        options = dict(self.grouping_options)
        options.setdefault(
            "min_segment_voxels", scaled_min_segment_voxels(self.lifting.grid_kwargs["voxel_size"])
        )
        frames = []
        for b in range(batch["image"].shape[0]):
            extra = {}
            if self.grouping == "centers2d":
                extra = {
                    "grid": self.lifting.grid(batch["intrinsic"][b], w, h),
                    "centers": pan2d[b].centers,
                    "center_classes": pan2d[b].classes,
                }
            frames.append(
                panoptic_from_outputs(
                    {k: v[b] for k, v in out3d.items()},
                    grouping=self.grouping,
                    things=self.classes.things,
                    **extra,
                    **options,
                )
            )
        return frames

    def _eval_step(self, batch: dict, metric) -> None:
        losses, outputs = self.model_step(batch)
        frames = self.predict_panoptic(batch, outputs)
        # Outside autocast: under bf16-mixed the metric's float32 overlap matmul ran in
        # bfloat16 and miscounted voxels above 256 (test PRQ 69.82 instead of 70.05, measured).
        with torch.autocast(self.device.type, enabled=False):
            metric.update(
                torch.stack([f["semantic"] for f in frames]),
                torch.stack([f["instance"] for f in frames]),
                batch["semantic3d"],
                batch["instance3d"],
                pred_distance=torch.stack([f["geometry"] for f in frames]),
                gt_distance=batch["geometry"],
                frustum_mask=batch["frustum_mask"],
            )
        stage = "val" if metric is self.val_prq else "test"
        # Every term is a per-frame mean averaged over the batch, so the batch-size weighted
        # mean over every rank's frames is the loss of one process on the same weights. A
        # metric, which syncs over the ranks: Lightning's own sync_dist mean divides the
        # integer frame count by the number of ranks in integers (3 frames / 2 ranks = 1).
        size = batch["image"].shape[0]
        loss_metric = self.val_loss if stage == "val" else self.test_loss
        loss_metric.update(total_loss(losses).detach(), weight=size)
        self.log(f"{stage}/loss", loss_metric, batch_size=size)
        self._keep_samples(batch, outputs, frames)

    def _keep_samples(self, batch: dict, outputs: dict, frames: list) -> None:
        for b, frame in enumerate(frames):
            if len(self._samples) >= self.num_samples:
                return
            image = (batch["image"][b].permute(1, 2, 0).clamp(0, 1) * 255).byte().cpu().numpy()
            self._samples.append(
                (
                    image,
                    front_view(frame["semantic"]),
                    front_view(batch["semantic3d"][b]),
                    batch.get("frame", [""] * len(frames))[b],
                )
            )

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, self.val_prq)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, self.test_prq)

    def _log_prq(self, metric, prefix: str) -> None:
        values = {f"{prefix}{k}": v for k, v in metric.compute().items()}
        self.log_dict({k: float(v) for k, v in values.items()}, sync_dist=False)
        log_category_chart(self.loggers, values, prefix)
        panels = [(s[0], s[1], s[2]) for s in self._samples]
        if panels and prefix == "test/":  # the run folder's preview (buol.pipeline)
            self.test_preview = (_side_by_side(*panels[0]), self._samples[0][3])
        log_samples(
            self.loggers,
            [_side_by_side(*p) for p in panels],
            [s[3] for s in self._samples],
            f"{prefix}samples",
        )
        self._samples = []
        metric.reset()

    def on_validation_epoch_end(self) -> None:
        self._log_prq(self.val_prq, "val/")

    def on_test_epoch_end(self) -> None:
        self._log_prq(self.test_prq, "test/")

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[STAGE_KEY] = "3d"

    def on_train_start(self) -> None:
        follow_budget(self.trainer)

    def configure_optimizers(self) -> dict:
        params = [p for n, p in self.named_parameters() if not n.startswith("model2d.")]
        return build_optimizers(
            params,
            self.optimizer_factory,
            self.scheduler_factory,
            self.trainer.estimated_stepping_batches,
        )


def _side_by_side(image, pred, gt):
    """Input image resized to the volume's front view next to prediction and GT, (G, 3G, 3)."""
    import numpy as np

    g = pred.shape[0]
    rows = (np.arange(g) * image.shape[0] / g).astype(int)
    cols = (np.arange(g) * image.shape[1] / g).astype(int)
    return np.concatenate([image[rows][:, cols], pred, gt], axis=1)
