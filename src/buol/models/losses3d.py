"""3D losses of BUOL and its baselines (buol-official-code.md §9.2).

W = frustum_mask ∩ (lifted mask dilated by ``mask_kernel``) is the weight mask, O =
``occupancy3d`` the GT occupancy (TDF < truncation). The official W is the 5^3 dilation of all
sparse sites, padding sites (a 5^3 neighbourhood of the lifted voxels) included, about a 9^3
dilation of the lifted voxels at 3 cm; the configs give the same 0.12 m radius at every grid
(``conf/lengths``). Every term is normalised per frame
(sum over its voxels / its count) and averaged over the batch, which equals the official
batch-1-per-GPU training; a frame with no voxel in a term's region contributes 0, never NaN.

| key | loss | default weight | voxels |
| --- | --- | --- | --- |
| ``loss_occupancy3d`` | BCE(occupancy logit, O) | 10 | W |
| ``loss_semantic3d`` | CE x ``weighting3d`` | 1 | W ∩ O |
| ``loss_offset3d`` | L1 over 3 channels x ``offset3d_weight`` / sum of weights | 0.01 | W ∩ O |
| ``loss_geometry`` | L1(pred, TDF clipped to truncation) x ``weighting3d`` | 1 | W ∩ O |
| ``loss_center3d`` | MSE (only when ``center3d`` is predicted) | 200 | W |
| ``loss_instance3d`` | CE on instance channels (TD-PD), ``ignore_index`` skipped | 1 | W ∩ O |

The official offset region is "W ∩ O with a non-zero target"; here it is W ∩ O weighted by
``offset3d_weight`` (1 where the target is defined), which also keeps the voxels whose target is
exactly zero. The TD-PD instance weight is not given by the paper; 1 is an assumption.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from buol.models.ops3d import dilate, upsample_at


class Voxels:
    """The True voxels of a (B, G, G, G) bool mask: gathers there and per-frame means.

    The index is computed once per mask and reused for every tensor gathered at it.
    """

    def __init__(self, mask: Tensor) -> None:
        self.batch, self.grid = mask.shape[0], tuple(mask.shape[1:])
        self.index = mask.nonzero(as_tuple=True)
        self.counts = mask.flatten(1).sum(1)

    def take(self, x: Tensor) -> Tensor:
        """(B, G, G, G) -> (N,) or (B, c, G, G, G) -> (N, c), in row-major voxel order.

        A (B, c, g, g, g) volume of another size (the model's stride-2 outputs) is sampled as
        its trilinear upsampling to the mask's grid.
        """
        if x.dim() == 4:
            return x[self.index]
        if tuple(x.shape[2:]) != self.grid:
            return upsample_at(x, self.index, self.grid)
        return x.movedim(1, -1)[self.index]

    def sum(self, values: Tensor) -> Tensor:
        """(N,) per-voxel values -> (B,) per-frame sums."""
        return values.new_zeros(self.batch).index_add(0, self.index[0], values)

    def mean(self, values: Tensor, denominator: Tensor | None = None) -> Tensor:
        """Batch mean of per-frame sums of ``values`` (N,) over the frame's count or denominator.

        Args:
            values: (N,) per-voxel losses in ``take`` order.
            denominator: (B,) per-frame normaliser; the frame's voxel count when None.

        Returns:
            Scalar; frames with a zero denominator contribute 0.
        """
        sums = self.sum(values)
        denominator = self.counts.to(values.dtype) if denominator is None else denominator
        # Replace a zero denominator before dividing so that no 0/0 reaches the gradient.
        safe = torch.where(denominator > 0, denominator, torch.ones_like(denominator))
        return (sums / safe).mean()


class Loss3D(nn.Module):
    """Weighted 3D losses (module docstring).

    Args:
        occupancy_weight, semantic_weight, offset_weight, geometry_weight, center_weight,
            instance_weight: loss weights (official 10, 1, 0.01, 1, 200; TD-PD 1).
        mask_kernel: dilation of the lifted mask for W (about 9 in the official code at 3 cm,
            see the module docstring); use the model's ``region_kernel``.
        truncation: TDF truncation in voxels; the geometry target is clipped to [0, truncation].
        offset_key: offset target key, ``"offset3d"`` (BU / BUOL: 2D-center pixels + depth
            voxels) or ``"offset3d_voxel"`` (BU-3D: to the 3D instance mean).
        ignore_index: instance target value skipped by the TD-PD CE.
    """

    def __init__(
        self,
        *,
        occupancy_weight: float = 10.0,
        semantic_weight: float = 1.0,
        offset_weight: float = 0.01,
        geometry_weight: float = 1.0,
        center_weight: float = 200.0,
        instance_weight: float = 1.0,
        mask_kernel: int = 9,
        truncation: float = 3.0,
        offset_key: str = "offset3d",
        ignore_index: int = -100,
    ) -> None:
        super().__init__()
        if offset_key not in ("offset3d", "offset3d_voxel"):
            raise ValueError(
                f"offset_key must be 'offset3d' or 'offset3d_voxel', got {offset_key!r}"
            )
        if mask_kernel < 1 or mask_kernel % 2 != 1:
            raise ValueError(f"mask_kernel must be a positive odd int, got {mask_kernel}")
        self.weights = {
            "occupancy3d": occupancy_weight,
            "semantic3d": semantic_weight,
            "offset3d": offset_weight,
            "geometry": geometry_weight,
            "center3d": center_weight,
            "instance3d": instance_weight,
        }
        self.mask_kernel = mask_kernel
        self.truncation = truncation
        self.offset_key = offset_key
        self.ignore_index = ignore_index

    def forward(
        self, outputs: dict[str, Tensor], batch: dict[str, Tensor], lifted_mask: Tensor
    ) -> dict[str, Tensor]:
        """Compute the weighted losses.

        Args:
            outputs: ``Model3D`` outputs (B, c, G, G, G) float32.
            batch: collated targets of docs/design.md, (B, G, G, G) or (B, 3, G, G, G);
                TD-PD adds ``instance_target`` (B, G, G, G) int64 channel ids.
            lifted_mask: (B, G, G, G) bool, the lifting's ``mask``.

        Returns:
            ``loss_occupancy3d``, ``loss_semantic3d``, ``loss_offset3d``, ``loss_geometry`` and,
            when predicted, ``loss_center3d`` / ``loss_instance3d``: weighted scalars.
        """
        grid = self._grid(outputs, lifted_mask)
        t = _Targets(batch, grid)
        region_mask = t.get("frustum_mask", torch.bool) & dilate(lifted_mask, self.mask_kernel)
        occupied = t.get("occupancy3d", torch.bool)
        region, surface = Voxels(region_mask), Voxels(region_mask & occupied)
        weighting = surface.take(t.get("weighting3d", torch.float32))

        occupancy = F.binary_cross_entropy_with_logits(
            region.take(outputs["occupancy3d"])[:, 0],
            region.take(occupied).float(),
            reduction="none",
        )
        semantic = F.cross_entropy(
            surface.take(outputs["semantic3d"]),
            surface.take(t.get("semantic3d", torch.int64)),
            reduction="none",
        )
        tdf = surface.take(t.get("geometry", torch.float32)).clamp(0.0, self.truncation)
        geometry = (surface.take(outputs["geometry"])[:, 0] - tdf).abs()
        offset_weight = surface.take(t.get("offset3d_weight", torch.float32))
        offset_target = surface.take(t.get(self.offset_key, torch.float32, channels=3))
        offset = (surface.take(outputs["offset3d"]) - offset_target).abs().sum(1)
        losses = {
            "occupancy3d": region.mean(occupancy),
            "semantic3d": surface.mean(semantic * weighting),
            "offset3d": surface.mean(offset * offset_weight, surface.sum(offset_weight)),
            "geometry": surface.mean(geometry * weighting),
        }
        if "center3d" in outputs:
            center = region.take(t.get("center3d", torch.float32))
            losses["center3d"] = region.mean((region.take(outputs["center3d"])[:, 0] - center) ** 2)
        if "instance3d" in outputs:
            target = t.get("instance_target", torch.int64)
            labelled = Voxels(region_mask & occupied & (target != self.ignore_index))
            ce = F.cross_entropy(
                labelled.take(outputs["instance3d"]), labelled.take(target), reduction="none"
            )
            losses["instance3d"] = labelled.mean(ce)
        return {f"loss_{name}": self.weights[name] * loss for name, loss in losses.items()}

    @staticmethod
    def _grid(outputs: dict[str, Tensor], lifted_mask: Tensor) -> tuple[int, ...]:
        """Check outputs against the lifted mask; return (B, G, G, G)."""
        if lifted_mask.dim() != 4 or lifted_mask.dtype != torch.bool:
            raise ValueError(
                f"lifted_mask must be (B, G, G, G) bool, got {tuple(lifted_mask.shape)} "
                f"{lifted_mask.dtype}"
            )
        batch, *grid = lifted_mask.shape
        sizes = (tuple(grid), tuple((g + 1) // 2 for g in grid))  # full grid or stride 2
        for key, channels in _OUTPUT_CHANNELS.items():
            if key not in outputs:
                if key in ("center3d", "instance3d"):
                    continue
                raise ValueError(f"3D outputs lack key {key!r} (got {sorted(outputs)})")
            out = outputs[key]
            if (
                out.dim() != 5
                or out.shape[0] != batch
                or tuple(out.shape[2:]) not in sizes
                or (channels and out.shape[1] != channels)
            ):
                raise ValueError(
                    f"outputs[{key!r}] must be ({batch}, {channels or 'c'}, *grid) with grid "
                    f"{sizes[0]} (or stride-2 {sizes[1]}) of lifted_mask, got {tuple(out.shape)}"
                )
        return tuple(lifted_mask.shape)


# Channels of each output the loss reads (0: any, checked by the cross-entropy against targets).
_OUTPUT_CHANNELS = {
    "occupancy3d": 1,
    "semantic3d": 0,
    "offset3d": 3,
    "geometry": 1,
    "center3d": 1,
    "instance3d": 0,
}


class _Targets:
    """Checked access to batch targets: a wrong key, shape or dtype raises naming the key."""

    def __init__(self, batch: dict[str, Tensor], grid: tuple[int, ...]) -> None:
        self.batch, self.grid = batch, grid

    def get(self, key: str, dtype: torch.dtype, channels: int | None = None) -> Tensor:
        if key not in self.batch:
            raise ValueError(f"batch lacks 3D target {key!r} (got {sorted(self.batch)})")
        x = self.batch[key]
        shape = self.grid if channels is None else (self.grid[0], channels, *self.grid[1:])
        if tuple(x.shape) != shape or x.dtype != dtype:
            raise ValueError(
                f"batch[{key!r}] must be {dtype} {shape}, got {x.dtype} {tuple(x.shape)}"
            )
        return x
