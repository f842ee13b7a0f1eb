"""The 3D model's stem: the lifted volumes of one variant fused into features at half the grid.

The fusion is what tells the variants apart (paper §4.4): ``"hadamard"`` is BUOL (eq. 3:
Conv(semantic) ⊙ Conv(occupancy), concatenated with Conv(depth code)); ``"concat"`` is BU /
BU-3D (Conv(semantic) ‖ Conv(depth code)); ``"instance"`` is TD-PD (Conv(instance channels) ‖
Conv(depth code)).
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor, nn

from buol.models.blocks3d import BasicBlock3d, ConvNormReLU, Norm
from buol.models.fields import Field, cat, mul

Fusion = Literal["hadamard", "concat", "instance"]

# Lifting keys each stem reads (besides `mask`, which bounds the outputs).
FUSION_KEYS: dict[str, tuple[str, ...]] = {
    "hadamard": ("semantic", "occupancy", "depth_code"),
    "concat": ("semantic", "depth_code"),
    "instance": ("instance", "depth_code"),
}


class Stem3d(nn.Module):
    """Stride-2 branches fused into ``channels`` features at half the grid.

    Args:
        fusion: ``"hadamard"``, ``"concat"`` or ``"instance"`` (module docstring).
        main_channels: channels of the main input (13 semantic or K + 1 instance channels).
        channels: output width (even); each branch has ``channels // 2``.
        norm: normalisation.
        block: ``"conv"``, one Conv-norm-ReLU per branch (the paper's "Conv"), or
            ``"residual"``, one stride-2 ``BasicBlock3d`` per branch whose shortcut conv has a
            bias (the official code's stem, 16 + 16 channels with instance norm at
            ``stem_channels=32``).
    """

    def __init__(
        self,
        *,
        fusion: Fusion,
        main_channels: int,
        channels: int,
        norm: Norm,
        block: Literal["conv", "residual"] = "conv",
    ) -> None:
        super().__init__()
        if fusion not in FUSION_KEYS:
            raise ValueError(f"unknown fusion {fusion!r}; expected one of {sorted(FUSION_KEYS)}")
        if channels % 2:
            raise ValueError(f"stem_channels must be even (two branches), got {channels}")
        if block not in ("conv", "residual"):
            raise ValueError(f"stem_block must be 'conv' or 'residual', got {block!r}")
        half = channels // 2
        self.fusion = fusion

        def layer(c_in: int) -> nn.Module:
            if block == "conv":
                return ConvNormReLU(c_in, half, stride=2, norm=norm)
            # the official stem's 1^3 stride-2 shortcuts have a bias (resnet_sparse.py)
            return BasicBlock3d(c_in, half, stride=2, norm=norm, shortcut_bias=True)

        self.main = layer(main_channels)
        self.depth = layer(2)
        self.occupancy = layer(1) if fusion == "hadamard" else None

    def forward(self, lifted: dict[str, Tensor | Field]) -> Tensor | Field:
        """lifted: the dict of docs/design.md (validated by ``Model3D``), volumes or stride-1
        fields; returns (B, channels) at stride 2."""
        main = self.main(lifted["instance" if self.fusion == "instance" else "semantic"])
        if self.occupancy is not None:
            main = mul(main, self.occupancy(lifted["occupancy"]))
        return cat([main, self.depth(lifted["depth_code"])])
