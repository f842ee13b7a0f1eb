"""The 3D decoders: ASPP, the Panoptic-DeepLab decoder with learned k4 upsampling, the heads.

Like ``blocks3d``, every module takes a dense float32 ``(B, C, D, H, W)`` volume or a
``fields.Field`` with the same parameters; at ``model3d.PAPER_SCALE`` they are the official
``predictor.py`` / ``aspp.py`` modules layer for layer (``buol.official.table3d``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from buol.models.blocks3d import ConvNormReLU, Norm
from buol.models.fields import Field, apply, broadcast, cat, embed, frame_mean, transposed
from buol.models.ops3d import conv_transpose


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
