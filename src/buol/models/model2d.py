"""The 2D model of BUOL: ResNet + Panoptic-DeepLab semantic / instance branches + Hu et al. depth.

Outputs live at the lifting resolution (h, w) = (H / 2, W / 2): the panoptic branches decode at
stride 4 and are upsampled x2 (offsets x2, since they are in pixels), the depth decoder ends at
2 x res2 directly, as in the official code.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from buol.classes import NUM_LOGITS
from buol.models.backbone2d import ResNetBackbone
from buol.models.depth2d import DepthDecoder
from buol.models.panoptic2d import PanopticBranch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# The official widths (ResNet-50, 320 x 240 input, 100 planes); ``Model2D(**PAPER_KWARGS)``.
PAPER_KWARGS: dict[str, object] = {
    "backbone": "resnet50",
    "image_size": (320, 240),
    "num_planes": 100,
    "aspp_rates": (3, 6, 9),
    "semantic_aspp": 256,
    "semantic_project": (128, 64, 32),
    "semantic_decoder": 256,
    "semantic_head": 256,
    "instance_aspp": 256,
    "instance_project": (64, 32, 16),
    "instance_decoder": 128,
    "instance_head": 32,
    "depth_decoder": (1024, 512, 256, 128, 64),
    "depth_mff": 16,
    "depth_head": 128,
    "depth_mff_project": None,
    "align_corners": True,
    "aspp_pooling_bias": False,
}


class Model2D(nn.Module):
    """2D priors: semantics, instance centers and offsets, depth, multi-plane occupancy.

    The defaults are the small CPU model (ResNet-18, 160 x 120 input); ``PAPER_KWARGS`` holds
    the official widths.

    Args:
        backbone: torchvision ResNet name (``resnet18``, ``resnet34``, ``resnet50``).
        pretrained: local path to a torchvision state dict for the backbone, "imagenet"
            (torchvision's V1 weights, downloaded once into the torch hub cache), or None.
        num_classes: semantic logits (13).
        num_planes: M, multi-plane occupancy logits (official 100).
        image_size: (W, H) of the input image, both divisible by 4.
        aspp_rates: dilation rates of both ASPPs.
        semantic_aspp, semantic_project, semantic_decoder, semantic_head: semantic branch
            widths: ASPP, the (res4, res3, res2) skip projections, decoder, head.
        instance_aspp, instance_project, instance_decoder, instance_head: the same for the
            instance branch (center and offset heads share its decoder).
        depth_decoder: widths of Hu et al.'s D (1x1 conv on res5, four up-projections).
        depth_mff: width of each of the four MFF up-projections.
        depth_head: width of the depth and occupancy R heads.
        depth_mff_project: 1x1 reduction of the backbone levels before MFF (None = official).
        channels_last: run the convolutions in NHWC layout (a training step is ~1.5x faster on
            CPU, ``benchmarks/model2d.py``); outputs are in the default layout either way.
        depth_bias_init: start value (metres) of the depth head's bias; None = PyTorch's.
        depth_log: the depth head predicts log metres and ``depth`` is its exponential (the
            bias then starts at log ``depth_bias_init``); False: metres, as Hu et al. and BUOL.
            In log space one wrong scale per frame is one additive offset over the frame.
        depth_global_scale: hidden width of a per-frame depth scale predicted from the globally
            pooled res5 (pool, linear, ReLU, linear to one log-scale, the last layer zero so that
            it starts as the identity; depth x exp(s), s clamped to +-2). None: off, as Hu et al.
            and BUOL. Aimed at the one wrong scale per frame that follows the view's depth.
        align_corners: every bilinear upsampling (decoders, up-projections, the outputs to the
            lifting resolution) maps corner to corner, as the official code (True, needed by its
            released weights); False: half-pixel centres (the CPU default).
        aspp_pooling_bias: the ASPP image-pooling conv of both branches has a bias (official
            False; the released weights have none).
    """

    def __init__(
        self,
        *,
        backbone: str = "resnet18",
        pretrained: str | Path | None = None,
        num_classes: int = NUM_LOGITS,
        num_planes: int = 100,
        image_size: tuple[int, int] = (160, 120),
        aspp_rates: tuple[int, int, int] = (3, 6, 9),
        semantic_aspp: int = 64,
        semantic_project: tuple[int, int, int] = (32, 16, 8),
        semantic_decoder: int = 64,
        semantic_head: int = 32,
        instance_aspp: int = 32,
        instance_project: tuple[int, int, int] = (16, 8, 4),
        instance_decoder: int = 32,
        instance_head: int = 16,
        depth_decoder: tuple[int, int, int, int, int] = (64, 32, 16, 8, 8),
        depth_mff: int = 4,
        depth_head: int = 8,
        depth_mff_project: int | None = 8,
        channels_last: bool = True,
        depth_bias_init: float | None = None,
        depth_log: bool = False,
        depth_global_scale: int | None = None,
        align_corners: bool = False,
        aspp_pooling_bias: bool = True,
    ) -> None:
        super().__init__()
        width, height = image_size
        if width % 4 or height % 4 or width <= 0 or height <= 0:
            raise ValueError(f"image_size (W, H) must be positive multiples of 4, got {image_size}")
        self.image_size = (int(width), int(height))
        self.backbone = ResNetBackbone(name=backbone, pretrained=pretrained)
        channels = self.backbone.channels
        self.semantic = PanopticBranch(
            in_channels=channels,
            outputs={"semantic2d": num_classes},
            aspp_channels=semantic_aspp,
            aspp_rates=tuple(aspp_rates),
            project_channels=tuple(semantic_project),
            decoder_channels=semantic_decoder,
            head_channels=semantic_head,
            align_corners=align_corners,
            aspp_pooling_bias=aspp_pooling_bias,
        )
        self.instance = PanopticBranch(
            in_channels=channels,
            outputs={"center2d": 1, "offset2d": 2},
            aspp_channels=instance_aspp,
            aspp_rates=tuple(aspp_rates),
            project_channels=tuple(instance_project),
            decoder_channels=instance_decoder,
            head_channels=instance_head,
            align_corners=align_corners,
            aspp_pooling_bias=aspp_pooling_bias,
        )
        self.depth = DepthDecoder(
            in_channels=channels,
            outputs={"depth": 1, "occupancy2d": num_planes},
            decoder_channels=tuple(depth_decoder),
            mff_channels=depth_mff,
            head_channels=depth_head,
            mff_project=depth_mff_project,
            align_corners=align_corners,
        )
        self.depth_log = bool(depth_log)
        self.align_corners = bool(align_corners)
        if depth_bias_init is not None:
            if depth_bias_init <= 0 and self.depth_log:
                raise ValueError(
                    f"depth_bias_init must be > 0 with depth_log, got {depth_bias_init}"
                )
            # The head starts at a typical depth instead of 0 m, so that the first steps learn
            # the scene rather than the offset (PyTorch's default initialisation otherwise).
            start = math.log(depth_bias_init) if self.depth_log else float(depth_bias_init)
            nn.init.constant_(self.depth.heads["depth"][-1].bias, start)
        self.depth_scale = None
        if depth_global_scale is not None:
            self.depth_scale = nn.Sequential(
                nn.AdaptiveAvgPool2d(1),
                nn.Flatten(),
                nn.Linear(channels[3], int(depth_global_scale)),
                nn.ReLU(inplace=True),
                nn.Linear(int(depth_global_scale), 1),
            )
            nn.init.zeros_(self.depth_scale[-1].weight)
            nn.init.zeros_(self.depth_scale[-1].bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)
        self.layout = torch.channels_last if channels_last else torch.contiguous_format
        self.to(memory_format=self.layout)

    @property
    def output_size(self) -> tuple[int, int]:
        """(h, w) of every output, the lifting resolution."""
        return self.image_size[1] // 2, self.image_size[0] // 2

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predict the 2D priors of a batch of images.

        Args:
            image: (B, 3, H, W) float RGB in [0, 1], (W, H) = ``image_size``.

        Returns:
            ``semantic2d`` (B, C, h, w) logits, ``center2d`` (B, 1, h, w) heatmap,
            ``offset2d`` (B, 2, h, w) (dy, dx) in pixels at (h, w), ``depth`` (B, 1, h, w)
            metres, ``occupancy2d`` (B, M, h, w) logits; (h, w) = (H / 2, W / 2).

        Raises:
            ValueError: wrong image shape or a non-float image.
        """
        width, height = self.image_size
        if image.dim() != 4 or tuple(image.shape[1:]) != (3, height, width):
            raise ValueError(
                f"image: expected shape (B, 3, {height}, {width}), got {tuple(image.shape)}"
            )
        if not image.is_floating_point():
            raise ValueError(f"image: expected a float tensor in [0, 1], got {image.dtype}")
        image = image.contiguous(memory_format=self.layout)
        features = self.backbone((image - self.mean) / self.std)
        size = self.output_size
        outputs = {**self.semantic(features), **self.instance(features)}
        for name, x in outputs.items():
            scale = size[0] / x.shape[-2]  # official: (120 - 1) // (60 - 1), also 2
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=self.align_corners)
            # Offsets are pixel displacements: they grow with the resolution.
            outputs[name] = x * scale if name == "offset2d" else x
        outputs |= self.depth(features, size)
        if self.depth_log:
            # Clamped so that an early wild step cannot overflow (e^6 = 403 m).
            outputs["depth"] = outputs["depth"].clamp(max=6.0).exp()
        if self.depth_scale is not None:
            log_scale = self.depth_scale(features[3]).clamp(-2.0, 2.0)  # (B, 1)
            outputs["depth"] = outputs["depth"] * log_scale.exp()[:, :, None, None]
        return {name: x.contiguous() for name, x in outputs.items()}
