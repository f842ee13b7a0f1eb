"""3D building blocks: a ResNet-18 converted to 3D, an ASPP decoder, prediction heads.

The official BUOL code runs these layers as sparse MinkowskiEngine convolutions. Here each block
takes either a dense float32 ``(B, C, D, H, W)`` volume (ordinary ``Conv3d`` layers over the whole
grid) or a ``fields.Field`` (the official site semantics, sparse or masked dense); the layers and
their parameters are the same, so one state dict serves every backend. Strides are relative to
the block input. With the official widths (``model3d.PAPER_SCALE``) the blocks are the official
``model/model3d`` modules layer for layer (``buol.official.table3d`` maps every parameter); the
CPU default differs only in config values (widths, kernels, batch norm, linear heads).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from buol.models.fields import (
    Field,
    add,
    apply,
    broadcast,
    cat,
    embed,
    frame_mean,
    relu,
    transposed,
)
from buol.models.ops3d import bf16_short_depth, conv_transpose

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


class ASPP3d(nn.Module):
    """Atrous spatial pyramid pooling in 3D (DeepLab / Panoptic-DeepLab).

    A 1^3 branch, one dilated 3^3 branch per rate and a global-average branch, concatenated and
    projected by 1^3 conv + norm + ReLU + dropout (element-wise, ``MinkowskiDropout`` is
    ``nn.Dropout`` on the features). The pooled branch is a 1^3 conv without bias and without
    norm (official ``aspp.py``; at batch 1 a (1, C, 1, 1, 1) tensor has a single value per
    channel, which both norms reject in training).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        rates: tuple[int, ...],
        norm: Norm = "batch",
        dropout: float = 0.5,
    ) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            [ConvNormReLU(in_channels, out_channels, kernel_size=1, norm=norm)]
            + [ConvNormReLU(in_channels, out_channels, dilation=r, norm=norm) for r in rates]
        )
        self.pooled = nn.Sequential(
            nn.Conv3d(in_channels, out_channels, 1, bias=False), nn.ReLU(inplace=True)
        )
        self.project = nn.Sequential(
            ConvNormReLU(out_channels * (len(rates) + 2), out_channels, kernel_size=1, norm=norm),
            nn.Dropout(dropout),
        )

    def forward(self, x: Tensor | Field) -> Tensor | Field:
        # per-frame mean over the voxels (dense) or over the sites (official sparse pooling);
        # the 1^3 conv on (B, C, 1, 1, 1) as a matrix product (oneDNN took ~30 ms for it)
        conv = self.pooled[0]
        mean = frame_mean(x)[:, :, 0, 0, 0]
        pooled = F.relu(F.linear(mean, conv.weight.flatten(1)))
        pooled = broadcast(pooled[:, :, None, None, None], x)
        return apply(self.project, cat([b(x) for b in self.branches] + [pooled]))


class Decoder3d(nn.Module):
    """Panoptic-DeepLab decoder in 3D: ASPP on res5, then three upsample + skip + fuse stages.

    Each stage upsamples by a learned ``TransposedConv3d`` (k4 stride 2, no bias, no norm after
    it), concatenates a 1^3 projection of the skip (upsampled channels first) and fuses with a
    ``kernel_size``^3 conv that keeps the concatenated width C_in -> C_in, then a 1^3
    C_in -> ``channels`` conv, each with norm and ReLU: the official
    ``depthwise_separable_conv``, which is a full convolution because MinkowskiEngine takes no
    ``groups`` (``conv_module.py``).

    Args:
        in_channels: channels of res5.
        skip_in_channels: channels of (res4, res3, res2).
        skip_channels: widths of their projections.
        channels: ASPP and decoder width.
        rates: ASPP dilation rates.
        kernel_size: fuse conv kernel (odd).
        norm: normalisation.
        dropout: ASPP dropout probability.
    """

    def __init__(
        self,
        in_channels: int,
        *,
        skip_in_channels: tuple[int, int, int],
        skip_channels: tuple[int, int, int],
        channels: int,
        rates: tuple[int, ...],
        kernel_size: int = 3,
        norm: Norm = "batch",
        dropout: float = 0.5,
    ) -> None:
        super().__init__()
        self.aspp = ASPP3d(in_channels, channels, rates=rates, norm=norm, dropout=dropout)
        self.projections = nn.ModuleList(
            ConvNormReLU(c_in, c, kernel_size=1, norm=norm)
            for c_in, c in zip(skip_in_channels, skip_channels, strict=True)
        )
        self.upsample = nn.ModuleList(TransposedConv3d(channels, channels) for _ in skip_channels)
        self.fuse = nn.ModuleList(
            nn.Sequential(
                ConvNormReLU(channels + c, channels + c, kernel_size=kernel_size, norm=norm),
                ConvNormReLU(channels + c, channels, kernel_size=1, norm=norm),
            )
            for c in skip_channels
        )

    def forward(self, features: list[Tensor | Field]) -> Tensor | Field:
        """features: ``[res2, res3, res4, res5]``; returns (B, channels) at res2's resolution
        (on fields: on the stride-2 decoder level)."""
        x = self.aspp(features[3])
        stages = zip(features[2::-1], self.projections, self.upsample, self.fuse, strict=True)
        for skip, project, upsample, fuse in stages:
            up = upsample(x, skip)
            x = fuse(cat([up, embed(project(skip), up)]))
        return x


class Heads3d(nn.Module):
    """The prediction heads on one decoder's features.

    Args:
        in_channels: decoder width.
        outputs: output name -> channels, e.g. ``{"occupancy3d": 1, "geometry": 1}``.
        kernel_size: None for linear heads (one 1^3 conv with bias computes all outputs at
            once); an odd int for the official heads (per output a ``kernel_size``^3 C -> C
            Conv-norm-ReLU, a 1^3 C -> C Conv-norm-ReLU, then a 1^3 conv without bias:
            ``predictor.py``'s classifier, ME's convolutions default to ``bias=False``).
        norm: normalisation of the hidden layers.
    """

    def __init__(
        self,
        in_channels: int,
        outputs: dict[str, int],
        *,
        kernel_size: int | None = None,
        norm: Norm = "batch",
    ) -> None:
        super().__init__()
        self.outputs = dict(outputs)
        self.hidden = None
        if kernel_size is not None:
            c = in_channels
            self.hidden = nn.ModuleDict(
                {
                    name: nn.Sequential(
                        ConvNormReLU(c, c, kernel_size=kernel_size, norm=norm),
                        ConvNormReLU(c, c, kernel_size=1, norm=norm),
                    )
                    for name in outputs
                }
            )
            self.predict = nn.ModuleDict(
                {name: nn.Conv3d(c, ch, 1, bias=False) for name, ch in outputs.items()}
            )
        else:
            self.predict = nn.Conv3d(in_channels, sum(outputs.values()), 1)

    def forward(self, x: Tensor | Field) -> dict[str, Tensor | Field]:
        """x: (B, in_channels, d, h, w) -> {name: (B, channels, d, h, w)} (or fields)."""
        if self.hidden is None:
            out = apply(self.predict, x)
            sizes = list(self.outputs.values())
            parts = (
                out.split(sizes, dim=1)
                if not isinstance(out, Field)
                else [out.like(d) for d in out.data.split(sizes, dim=1)]
            )
            return dict(zip(self.outputs, parts, strict=True))
        return {
            name: apply(self.predict[name], apply(self.hidden[name], x)) for name in self.outputs
        }


class TransposedConv3d(nn.Module):
    """The official decoder upsampling, ``MinkowskiConvolutionTranspose(k=4, s=2, bias=False,
    expand_coordinates=True)``.

    MinkowskiEngine numbers an even kernel's offsets 0..3 (not centred) in units of the fine
    stride, so coarse cell I writes fine cells 2I .. 2I+3 per axis through ``weight[:, :, a]``
    for a = fine - 2I, and each fine cell reads two coarse cells per axis. On a dense volume that
    is ``F.conv_transpose3d(stride=2, padding=0)`` cropped to the fine grid (ME prunes the cells
    outside it); on fields, ``fields.transposed`` computes it on the decoder sites.

    Args:
        in_channels, out_channels: widths (the official code keeps the width).

    Attributes:
        weight: (in_channels, out_channels, 4, 4, 4) float, ``nn.ConvTranspose3d``'s layout;
            ``weight[:, :, a0, a1, a2]`` is ME's kernel ``a0 + 4 a1 + 16 a2``.
    """

    kernel_size = 4

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        k = self.kernel_size
        self.weight = nn.Parameter(torch.empty(in_channels, out_channels, k, k, k))
        # nn.ConvTranspose3d's default initialisation (fan-in over the weight's dim 1)
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)

    def forward(self, x: Tensor | Field, like: Tensor | Field) -> Tensor | Field:
        """x: (B, C_in, d, h, w) (or a field of a coarse level); like: the skip at the finer
        stride, whose grid (or decoder level) the output takes."""
        if isinstance(x, Field):
            return transposed(self.weight, x, x.sites.decoder[like.level.stride])
        return conv_transpose(x, self.weight, like.shape[2:])
