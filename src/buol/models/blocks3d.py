"""3D building blocks: norms, convolutions and the ResNet-18 encoder converted to 3D.

The official BUOL code runs these layers as sparse MinkowskiEngine convolutions. Here each block
takes either a dense float32 ``(B, C, D, H, W)`` volume (ordinary ``Conv3d`` layers over the whole
grid) or a ``fields.Field`` (the official site semantics, sparse or masked dense); the layers and
their parameters are the same, so one state dict serves every backend. Strides are relative to
the block input. With the official widths (``model3d.PAPER_SCALE``) the blocks are the official
``model/model3d`` modules layer for layer (``buol.official.table3d`` maps every parameter); the
CPU default differs only in config values (widths, kernels, batch norm, linear heads). The
decoders and heads built from these blocks are in ``decoder3d``.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from buol.models.fields import Field, add, apply, relu
from buol.models.ops3d import bf16_short_depth

Norm = Literal["batch", "instance"]
# MinkowskiInstanceNorm's epsilon (torch's default is 1e-5)
INSTANCE_EPS = 1e-8


def norm3d(kind: Norm, channels: int) -> nn.Module:
    """A 3D norm layer: ``"batch"`` (BatchNorm3d) or ``"instance"`` (affine InstanceNorm3d).

    The official code uses instance norm everywhere (``MinkowskiInstanceNorm``, eps 1e-8); on a
    dense grid its statistics include the empty voxels that the sparse version never sees.
    """
    if kind == "batch":
        return nn.BatchNorm3d(channels)
    if kind == "instance":
        return nn.InstanceNorm3d(channels, affine=True, eps=INSTANCE_EPS)
    raise ValueError(f"unknown norm {kind!r}; expected 'batch' or 'instance'")


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` that computes in float32 where torch's CPU bfloat16 kernel is wrong.

    With torch 2.14.1 (oneDNN 3.12) the CPU bfloat16 weight gradient of a 3D convolution whose
    input depth is shorter than the kernel's depth extent (3^3 on depth 2, 5^3 on depths 2..4:
    res5 and its ASPP at 32^3 and 64^3) reads uninitialised memory: garbage in whole input-channel
    blocks, sometimes NaN, changing from run to run (measured against a float64 reference; the
    forward and the input gradient are right). Under ``bf16-mixed`` that garbage reached Adam and
    turned weights into NaN after one step (the intermittent NaN of the oracle-2D test).
    Such volumes are tiny, so float32 there costs nothing; other inputs keep the bfloat16 path.
    """

    def _conv_forward(self, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        extent = self.dilation[0] * (self.kernel_size[0] - 1) + 1
        if not bf16_short_depth(input, weight, extent):
            return super()._conv_forward(input, weight, bias)
        with torch.autocast("cpu", enabled=False):
            out = super()._conv_forward(
                input.float(), weight.float(), None if bias is None else bias.float()
            )
        # bf16-true (a bfloat16 module, no autocast): hand back the dtype the layer had.
        return out if weight.dtype == torch.float32 else out.to(weight.dtype)


class ConvNormReLU(nn.Sequential):
    """Conv3d (no bias) -> norm -> ReLU with 'same' padding for odd kernels."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        kernel_size: int = 3,
        stride: int = 1,
        dilation: int = 1,
        norm: Norm = "batch",
    ) -> None:
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        padding = dilation * (kernel_size // 2)
        super().__init__(
            Conv3d(in_channels, out_channels, kernel_size, stride, padding, dilation, bias=False),
            norm3d(norm, out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: Tensor | Field) -> Tensor | Field:
        for layer in self:
            x = apply(layer, x)
        return x


class BasicBlock3d(nn.Module):
    """ResNet BasicBlock in 3D: two 3^3 convs with a (projected when needed) identity path.

    ``shortcut_bias``: the projection's 1^3 conv has a bias (the official stem's branches).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        stride: int,
        norm: Norm,
        shortcut_bias: bool = False,
    ) -> None:
        super().__init__()
        self.conv1 = ConvNormReLU(in_channels, out_channels, stride=stride, norm=norm)
        self.conv2 = Conv3d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm2 = norm3d(norm, out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv3d(in_channels, out_channels, 1, stride, bias=shortcut_bias),
                norm3d(norm, out_channels),
            )

    def forward(self, x: Tensor | Field) -> Tensor | Field:
        main = apply(self.norm2, apply(self.conv2, self.conv1(x)))
        return relu(add(main, apply(self.shortcut, x)))


class ResNet3d(nn.Module):
    """The four residual stages of a 3D ResNet-18 (BasicBlock [2, 2, 2, 2]); the stem is separate.

    Args:
        in_channels: channels of the stem output.
        channels: widths of the four stages (res2..res5).
        strides: stride of each stage; the default (1, 2, 2, 2) after a stride-2 stem gives
            res2..res5 at strides 2, 4, 8, 16 of the grid.
        norm: normalisation of every block.
    """

    def __init__(
        self,
        in_channels: int,
        *,
        channels: tuple[int, int, int, int],
        strides: tuple[int, int, int, int] = (1, 2, 2, 2),
        norm: Norm = "batch",
    ) -> None:
        super().__init__()
        stages, width = [], in_channels
        for out, stride in zip(channels, strides, strict=True):
            stages.append(
                nn.Sequential(
                    BasicBlock3d(width, out, stride=stride, norm=norm),
                    BasicBlock3d(out, out, stride=1, norm=norm),
                )
            )
            width = out
        self.stages = nn.ModuleList(stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        """Returns ``[res2, res3, res4, res5]``, each (B, channels[i], D_i, H_i, W_i)."""
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return features
