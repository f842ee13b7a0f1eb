"""Depth decoder of Hu et al. 2019 with a depth head and BUOL's multi-plane occupancy head.

D (decoder): 1x1 conv on res5, then four up-projections to the sizes of res4, res3, res2 and the
output (2 x res2). MFF (multi-scale feature fusion): res2..res5 each up-projected to the output
size, concatenated, fused by a 5x5 conv. R (refinement), one per output: two 5x5 conv + BN +
ReLU and a 5x5 conv with bias to the output channels, applied to concat(D, MFF).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from buol.models.panoptic2d import conv_bn_relu


class UpProjection(nn.Module):
    """Up-projection block (Laina et al., as used by Hu et al.): upsample, then a residual pair.

    ``relu(bn(conv5(x')) -> bn(conv3(.)) + bn(conv5(x')))`` with x' the bilinearly upsampled
    input.
    """

    def __init__(self, in_channels: int, out_channels: int, align_corners: bool = False) -> None:
        super().__init__()
        self.align_corners = bool(align_corners)  # official True (model/model2d/depth.py)
        self.main = nn.Sequential(
            conv_bn_relu(in_channels, out_channels, 5),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
        )
        self.shortcut = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 5, padding=2, bias=False),
            nn.BatchNorm2d(out_channels),
        )

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """(B, in, h, w) -> (B, out, *size)."""
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=self.align_corners)
        return F.relu(self.main(x) + self.shortcut(x))


class DepthDecoder(nn.Module):
    """Hu et al.'s D + MFF + R with one R head per named output.

    Args:
        in_channels: backbone channels of (res2, res3, res4, res5).
        outputs: output name -> channels, e.g. ``{"depth": 1, "occupancy2d": 100}``.
        decoder_channels: widths of D: the 1x1 conv on res5, then the four up-projections
            (official (1024, 512, 256, 128, 64)).
        mff_channels: channels of each of the four MFF up-projections (official 16).
        head_channels: width of the R heads (official 128).
        mff_project: if set, a 1x1 conv + BN + ReLU first reduces every backbone level to this
            many channels at its own resolution. Official None: the MFF up-projections then run
            their 5x5 convs on all backbone channels at the output size, the decoder's main cost.
        align_corners: bilinear upsampling of the up-projections maps corner to corner
            (official True); False: half-pixel centres.
    """

    def __init__(
        self,
        *,
        in_channels: tuple[int, int, int, int],
        outputs: dict[str, int],
        decoder_channels: tuple[int, int, int, int, int] = (1024, 512, 256, 128, 64),
        mff_channels: int = 16,
        head_channels: int = 128,
        mff_project: int | None = None,
        align_corners: bool = False,
    ) -> None:
        super().__init__()
        if len(decoder_channels) != 5:
            raise ValueError(f"decoder_channels needs 5 widths, got {decoder_channels}")
        d = decoder_channels
        self.reduce = conv_bn_relu(in_channels[3], d[0])
        self.up = nn.ModuleList([UpProjection(d[i], d[i + 1], align_corners) for i in range(4)])
        if mff_project is None:
            self.mff_project = nn.ModuleList([nn.Identity() for _ in in_channels])
        else:
            self.mff_project = nn.ModuleList([conv_bn_relu(c, mff_project) for c in in_channels])
        mff_in = in_channels if mff_project is None else (mff_project,) * 4
        self.mff_up = nn.ModuleList([UpProjection(c, mff_channels, align_corners) for c in mff_in])
        self.mff_fuse = conv_bn_relu(4 * mff_channels, 4 * mff_channels, 5)
        fused = d[4] + 4 * mff_channels
        self.heads = nn.ModuleDict(
            {
                name: nn.Sequential(
                    conv_bn_relu(fused, head_channels, 5),
                    conv_bn_relu(head_channels, head_channels, 5),
                    nn.Conv2d(head_channels, channels, 5, padding=2),
                )
                for name, channels in outputs.items()
            }
        )

    def forward(
        self, features: list[torch.Tensor], size: tuple[int, int]
    ) -> dict[str, torch.Tensor]:
        """Decode backbone features to the output size.

        Args:
            features: [res2, res3, res4, res5], (B, in_channels[i], h_i, w_i).
            size: (h, w) of the outputs (official: 2 x the res2 size).

        Returns:
            output name -> (B, channels, h, w), raw head outputs (depth in metres, logits).
        """
        x = self.reduce(features[3])
        sizes = [f.shape[-2:] for f in features[2::-1]] + [size]  # res4, res3, res2, output
        for up, s in zip(self.up, sizes):
            x = up(x, s)
        mff = [up(p(f), size) for up, p, f in zip(self.mff_up, self.mff_project, features)]
        x = torch.cat([x, self.mff_fuse(torch.cat(mff, dim=1))], dim=1)
        return {name: head(x) for name, head in self.heads.items()}
