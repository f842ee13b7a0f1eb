"""Panoptic-DeepLab decoders and heads of the 2D model (BUOL's three-stage variant).

One ``PanopticBranch`` is an ASPP on res5, three decoder stages over res4, res3 and res2
(project the skip feature, upsample, concatenate, fuse with a 5x5 depthwise-separable conv) and
one head per named output (5x5 depthwise-separable conv, then 1x1 conv). BUOL uses two branches:
semantic (13 logits) and instance (center heatmap 1 ch + offsets 2 ch). Output stride 4.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(
    in_channels: int, out_channels: int, kernel_size: int = 1, dilation: int = 1
) -> nn.Sequential:
    """``kernel_size`` conv (no bias, 'same' padding) + BatchNorm + ReLU."""
    return nn.Sequential(
        nn.Conv2d(
            in_channels,
            out_channels,
            kernel_size,
            padding=dilation * (kernel_size - 1) // 2,
            dilation=dilation,
            bias=False,
        ),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


def separable_conv(in_channels: int, out_channels: int, kernel_size: int = 5) -> nn.Sequential:
    """Depthwise ``kernel_size`` conv + BN + ReLU, then pointwise conv + BN + ReLU."""
    depthwise = nn.Sequential(
        nn.Conv2d(
            in_channels,
            in_channels,
            kernel_size,
            padding=kernel_size // 2,
            groups=in_channels,
            bias=False,
        ),
        nn.BatchNorm2d(in_channels),
        nn.ReLU(inplace=True),
    )
    return nn.Sequential(depthwise, conv_bn_relu(in_channels, out_channels))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1x1, three atrous 3x3 and image pooling, projected.

    Args:
        in_channels: input channels (res5).
        out_channels: channels of every branch and of the output.
        rates: dilation rates of the three 3x3 branches (official (3, 6, 9)).
        dropout: dropout after the projection (official 0.5).
        pooling_bias: the image-pooling branch's 1x1 conv has a bias (official False:
            ``model/model2d/aspp.py``; True, the CPU default, keeps older checkpoints loading).
    """

    def __init__(
        self,
        *,
        in_channels: int,
        out_channels: int,
        rates: tuple[int, int, int] = (3, 6, 9),
        dropout: float = 0.5,
        pooling_bias: bool = True,
    ) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            [conv_bn_relu(in_channels, out_channels)]
            + [conv_bn_relu(in_channels, out_channels, 3, rate) for rate in rates]
        )
        # No BN in the pooling branch: it sees one value per channel and image, which breaks BN
        # statistics at batch size 1.
        self.pooling = nn.Sequential(
            nn.AdaptiveAvgPool2d(1),
            nn.Conv2d(in_channels, out_channels, 1, bias=pooling_bias),
            nn.ReLU(inplace=True),
        )
        self.project = nn.Sequential(
            conv_bn_relu(out_channels * (len(rates) + 2), out_channels), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, h, w) -> (B, out_channels, h, w)."""
        pooled = self.pooling(x).expand(-1, -1, *x.shape[-2:])
        return self.project(torch.cat([branch(x) for branch in self.branches] + [pooled], dim=1))


class PanopticBranch(nn.Module):
    """ASPP + three-stage decoder + named heads, on backbone features at strides 4..32.

    Args:
        in_channels: backbone channels of (res2, res3, res4, res5).
        outputs: output name -> channels, e.g. ``{"center2d": 1, "offset2d": 2}``; one head each.
        aspp_channels: ASPP width (official 256).
        aspp_rates: ASPP dilation rates (official (3, 6, 9)).
        project_channels: widths of the skip projections of (res4, res3, res2).
        decoder_channels: width of the fused decoder features.
        head_channels: width of each head's separable conv.
        align_corners: the decoder's bilinear upsampling maps corner to corner (official True:
            ``model/model2d/predictor.py``); False: half-pixel centres.
        aspp_pooling_bias: ``ASPP.pooling_bias`` (official False).
    """

    def __init__(
        self,
        *,
        in_channels: tuple[int, int, int, int],
        outputs: dict[str, int],
        aspp_channels: int,
        aspp_rates: tuple[int, int, int],
        project_channels: tuple[int, int, int],
        decoder_channels: int,
        head_channels: int,
        align_corners: bool = False,
        aspp_pooling_bias: bool = True,
    ) -> None:
        super().__init__()
        self.align_corners = bool(align_corners)
        self.aspp = ASPP(
            in_channels=in_channels[3],
            out_channels=aspp_channels,
            rates=aspp_rates,
            pooling_bias=aspp_pooling_bias,
        )
        skips = in_channels[2::-1]  # res4, res3, res2
        self.project = nn.ModuleList(
            [conv_bn_relu(c, p) for c, p in zip(skips, project_channels, strict=True)]
        )
        fuse_in = [aspp_channels, decoder_channels, decoder_channels]
        self.fuse = nn.ModuleList(
            [separable_conv(c + p, decoder_channels) for c, p in zip(fuse_in, project_channels)]
        )
        self.heads = nn.ModuleDict(
            {
                name: nn.Sequential(
                    separable_conv(decoder_channels, head_channels),
                    nn.Conv2d(head_channels, channels, 1),
                )
                for name, channels in outputs.items()
            }
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Official initialisation: convs ~ N(0, 0.001^2), zero biases; BN weight 1, bias 0."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, std=0.001)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, features: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        """Decode backbone features.

        Args:
            features: [res2, res3, res4, res5], (B, in_channels[i], h_i, w_i).

        Returns:
            output name -> (B, channels, h_2, w_2) at the resolution of res2 (stride 4).
        """
        x = self.aspp(features[3])
        for skip, project, fuse in zip(features[2::-1], self.project, self.fuse):
            # Skip sizes like 15 -> 8 are not exact multiples; corners or half-pixel centres.
            x = F.interpolate(
                x, size=skip.shape[-2:], mode="bilinear", align_corners=self.align_corners
            )
            x = fuse(torch.cat([x, project(skip)], dim=1))
        return {name: head(x) for name, head in self.heads.items()}
