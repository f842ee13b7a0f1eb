"""The 3D model: a fusion stem, a 3D ResNet-18 encoder and three ASPP decoders with heads.

Input is the lifting output of docs/design.md, output the "3D model" dict of the same page.
Variants (paper §4.4): ``fusion="hadamard"`` is BUOL (eq. 3: Conv(semantic) ⊙ Conv(occupancy),
concatenated with Conv(depth code)); ``"concat"`` is BU / BU-3D (Conv(semantic) ‖ Conv(depth
code)); ``"instance"`` is TD-PD (Conv(instance channels) ‖ Conv(depth code)). BU-3D adds
``center_head=True``, TD-PD sets ``instance_channels`` = K + 1 for its instance logits.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from buol.classes import NUM_LOGITS
from buol.models.blocks3d import Norm, ResNet3d
from buol.models.decoder3d import Decoder3d, Heads3d
from buol.models.fields import field_of
from buol.models.ops3d import dilate, upsample
from buol.models.prior3d import log_prior
from buol.models.sites3d import Sites, build_sites
from buol.models.stem3d import FUSION_KEYS, Fusion, Stem3d

Backend = Literal["dense", "masked", "sparse"]

# Widths of the official code (buol-official-code.md §8; sparse there, dense here). Too slow for
# the CPU run; the benchmark reports its parameter count.
PAPER_SCALE: dict[str, Any] = {
    "stem_channels": 32,
    "encoder_channels": (32, 64, 128, 256),
    "decoder_channels": (64, 32, 32),
    "skip_channels": (64, 32, 16),
    "aspp_rates": (3, 6, 9),
    "decoder_kernel": 5,
    "head_kernel": 5,
    "norm": "instance",
    "stem_block": "residual",
}


class Model3D(nn.Module):
    """Dense 3D encoder-decoder of BUOL and its baselines.

    The stem halves the grid, the encoder reaches stride 16, the three decoders (semantic,
    instance, geometry) come back to stride 2. The official densification (``bottom_up.py``)
    then keeps the stride-2 heads where ``mask = region & frustum`` holds at their corner voxel
    (region: the lifted voxels dilated by ``region_kernel``, the official ``mask3d``) and fills
    the rest with the empty values (occupancy logit -1, geometry = truncation, everything else
    0), so untrained voxels never read as surface; the full grid is their trilinear upsampling
    with ``align_corners=True`` (``ops3d``). In training mode ``forward`` returns the filled
    stride-2 heads by default, which ``Loss3D`` samples where it needs them; in eval mode the
    full grid. The loss region of ``Loss3D`` must use the same kernel. Outputs are float32
    under autocast too. With ``PAPER_SCALE`` (and ``center_head=True``, the official instance
    branch's ``center3d``) this is the official 3D network layer for layer
    (``buol.official.table3d``); the CPU default changes only config values.

    Args:
        fusion: stem variant (module docstring).
        num_classes: semantic logits C (13).
        instance_channels: K + 1 instance channels of TD-PD (input of the ``"instance"`` stem and
            width of the ``instance3d`` head); None for the bottom-up variants.
        center_head: add the ``center3d`` head (BU-3D).
        stem_channels: stem output width (even).
        stem_block: ``"conv"`` or ``"residual"`` (official) branches, see ``Stem3d``.
        encoder_channels: res2..res5 widths.
        decoder_channels: widths of the semantic, instance and geometry decoders and heads.
        skip_channels: projection widths of the res4, res3, res2 skips.
        aspp_rates: ASPP dilations at stride 16 (official (3, 6, 9) at 256^3 -> 16^3).
        decoder_kernel: decoder fuse conv kernel (official 5).
        head_kernel: None for linear 1^3 heads, else the hidden conv kernel of each head.
        norm: ``"batch"`` or ``"instance"`` (official).
        dropout: ASPP dropout.
        region_kernel: dilation of ``lifted["mask"]`` bounding the outputs (about 9 in the
            official code at 3 cm, see ``losses3d``; the configs convert the 0.12 m radius of
            ``conf/lengths``); None keeps every voxel.
        truncation: TDF truncation in voxels, the geometry value outside the region (the
            configs pass ``data.truncation``).
        semantic_prior: add log of the lifted 2D semantics (average-pooled to the decoder's
            stride) to the semantic logits, so the network learns a correction of the lifted
            semantics instead of having to learn to copy them. Not in the paper: the short CPU
            schedules need it (without it the 3D stage predicted no thing voxel after one
            epoch, measured); off at paper scale. Ignored when nothing semantic is lifted.
        prior_region: where the prior reads the lifted semantics: ``"band"`` (default) only
            within the visible band of the predicted depth (``lifted["band"]``, the same
            physical band for every variant), so BUOL's occupancy-aware region does not paint
            the visible 2D class onto the occluded voxels behind it; ``"lifted"`` the whole
            lifted region (the earlier behaviour, for the A/B measurement in docs/results.md).
        channels_last: run the convolutions in NDHWC layout (a training step is ~1.2x faster
            on CPU, ``benchmarks/model3d.py``); outputs are in the default layout either way.
        checkpointing: activation checkpointing in training (``torch.utils.checkpoint``):
            keep only the inputs and outputs of each segment and recompute its inside during
            backward. ``"encoder"``: the four encoder stages; ``"all"``: also the stem and each
            decoder and head group, which hold most of the activations (paper widths, bf16:
            27 % less memory per sample at 96^3, ``benchmarks/model3d_memory.py``). Costs about
            one more forward. Exact with instance norm and dropout (the RNG state is
            replayed); with ``norm="batch"`` the recomputation updates the running statistics
            a second time.
        backend: ``"dense"`` (every voxel of the grid), ``"sparse"`` (the official sparse
            network: activations and norm statistics only on the site sets of ``sites3d``,
            computed by gather-GEMM) or ``"masked"`` (the same semantics as dense volumes zeroed
            off the sites: the exact reference of ``"sparse"``, as slow as dense). All three
            share the parameters, and the densification above.
        padding_kernel: edge of the dilation that adds zero-feature padding sites around the
            lifted voxels (official 5 at 3 cm: ``conf/lengths`` ``sparse_padding``).
        prune_kernels: edges of the dilations of ``region & frustum`` that bound the decoder
            sites at strides 2, 4 and 8 (official 3, 5, 9 at 3 cm: ``decoder_prune``).
    """

    def __init__(
        self,
        *,
        fusion: Fusion = "hadamard",
        num_classes: int = NUM_LOGITS,
        instance_channels: int | None = None,
        center_head: bool = False,
        stem_channels: int = 16,
        stem_block: Literal["conv", "residual"] = "conv",
        encoder_channels: tuple[int, int, int, int] = (16, 32, 48, 64),
        decoder_channels: tuple[int, int, int] = (16, 16, 16),
        skip_channels: tuple[int, int, int] = (16, 16, 16),
        aspp_rates: tuple[int, ...] = (1, 2, 3),
        decoder_kernel: int = 3,
        head_kernel: int | None = None,
        norm: Norm = "batch",
        dropout: float = 0.5,
        region_kernel: int | None = 9,
        truncation: float = 3.0,
        semantic_prior: bool = False,
        prior_region: Literal["band", "lifted"] = "band",
        channels_last: bool = True,
        checkpointing: Literal["none", "encoder", "all"] = "none",
        backend: Backend = "dense",
        padding_kernel: int = 3,
        prune_kernels: tuple[int, int, int] = (3, 3, 3),
    ) -> None:
        super().__init__()
        if prior_region not in ("band", "lifted"):
            raise ValueError(f"prior_region must be 'band' or 'lifted', got {prior_region!r}")
        self.semantic_prior, self.prior_region = semantic_prior, prior_region
        if fusion == "instance" and not instance_channels:
            raise ValueError("fusion='instance' (TD-PD) needs instance_channels = K + 1")
        self.fusion = fusion
        self.num_classes = num_classes
        self.instance_channels = instance_channels
        self.region_kernel = region_kernel
        if norm not in ("batch", "instance"):
            raise ValueError(f"norm must be 'batch' or 'instance', got {norm!r}")
        main_channels = instance_channels if fusion == "instance" else num_classes
        self.stem = Stem3d(
            fusion=fusion,
            main_channels=main_channels,
            channels=stem_channels,
            norm=norm,
            block=stem_block,
        )
        self.encoder = ResNet3d(stem_channels, channels=encoder_channels, norm=norm)
        skip_in = (encoder_channels[2], encoder_channels[1], encoder_channels[0])
        self.decoders = nn.ModuleDict(
            {
                name: Decoder3d(
                    encoder_channels[3],
                    skip_in_channels=skip_in,
                    skip_channels=skip_channels,
                    channels=width,
                    rates=aspp_rates,
                    kernel_size=decoder_kernel,
                    norm=norm,
                    dropout=dropout,
                )
                for name, width in zip(("semantic", "instance", "geometry"), decoder_channels)
            }
        )
        heads = {
            "semantic": {"semantic3d": num_classes},
            "instance": {"offset3d": 3}
            | ({"center3d": 1} if center_head else {})
            | ({"instance3d": instance_channels} if instance_channels else {}),
            "geometry": {"occupancy3d": 1, "geometry": 1},
        }
        self.heads = nn.ModuleDict(
            {
                name: Heads3d(width, heads[name], kernel_size=head_kernel, norm=norm)
                for name, width in zip(("semantic", "instance", "geometry"), decoder_channels)
            }
        )
        outputs = [name for group in heads.values() for name in group]
        self.empty = {name: 0.0 for name in outputs} | {
            "occupancy3d": -1.0,
            "geometry": truncation,
        }
        self.layout = torch.channels_last_3d if channels_last else torch.contiguous_format
        self.to(memory_format=self.layout)
        if checkpointing not in ("none", "encoder", "all"):
            raise ValueError(f"checkpointing must be none, encoder or all, got {checkpointing!r}")
        self.checkpointing = checkpointing
        if backend not in ("dense", "masked", "sparse"):
            raise ValueError(f"backend must be dense, masked or sparse, got {backend!r}")
        self.backend, self.padding_kernel = backend, padding_kernel
        self.prune_kernels = tuple(prune_kernels)

    def forward(self, lifted: dict[str, Tensor], *, dense: bool | None = None) -> dict[str, Tensor]:
        """Predict the 3D outputs from the lifted features.

        Args:
            lifted: the lifting output of docs/design.md: float32 (B, c, G, G, G) volumes under
                ``FUSION_KEYS[fusion]`` and ``mask`` (B, G, G, G) bool.
            dense: True upsamples to the full grid (and, in eval mode, fills the empty values
                outside the region); False returns the stride-2 head outputs
                (B, c, ceil(G / 2), ...), which ``Loss3D`` samples at its voxels exactly as the
                dense upsampling would, without building full-grid volumes (training on CPU
                spends a third of its time on them otherwise). None (default): False in
                training mode, True in eval mode.

        Returns:
            ``occupancy3d`` (B, 1, G, G, G) logits, ``geometry`` (B, 1, G, G, G) TDF in voxels,
            ``semantic3d`` (B, C, G, G, G) logits, ``offset3d`` (B, 3, G, G, G) in the target
            units; with ``center_head`` ``center3d`` (B, 1, G, G, G); with
            ``instance_channels`` ``instance3d`` (B, K + 1, G, G, G) logits. All float32.
        """
        size = self._check(lifted)
        output = self.output_region(lifted)
        if self.backend == "dense":
            inputs = {
                key: x.contiguous(memory_format=self.layout) if x.dim() == 5 else x
                for key, x in lifted.items()
            }
        else:
            sites = self.sites(lifted, output)
            sparse = self.backend == "sparse"
            inputs = {
                key: field_of(lifted[key], sites, sparse=sparse) for key in FUSION_KEYS[self.fusion]
            }
        ckpt = self.training and torch.is_grad_enabled() and self.checkpointing != "none"
        every = ckpt and self.checkpointing == "all"
        features = [_segment(every, self.stem, inputs)]
        for stage in self.encoder.stages:
            features.append(_segment(ckpt, stage, features[-1]))
        coarse = {}
        # the official densification: the stride-2 heads where `output` holds at their corner
        keep = output[:, None, ::2, ::2, ::2]
        for name, decoder in self.decoders.items():
            heads = _segment(every, self.heads[name], _segment(every, decoder, features[1:]))
            for key, x in heads.items():
                x = x.to_dense(self.empty[key]) if self.backend != "dense" else x
                # float32 (bf16 under autocast) in the default layout for losses and grouping
                x = x.float().contiguous()
                coarse[key] = torch.where(keep, x, x.new_tensor(self.empty[key]))
        if self.semantic_prior and "semantic" in lifted:
            where = lifted["mask"]
            if self.prior_region == "band":
                if "band" not in lifted:
                    raise ValueError("prior_region='band' needs lifted['band'] (Lifting output)")
                where = lifted["band"]
            coarse["semantic3d"] = coarse["semantic3d"] + log_prior(
                lifted["semantic"], where, coarse["semantic3d"].shape[2:]
            )
        if not (dense if dense is not None else not self.training):
            return coarse
        return {name: upsample(x, size) for name, x in coarse.items()}

    def output_region(self, lifted: dict[str, Tensor]) -> Tensor:
        """(B, G, G, G) bool: the official ``mask = mask3d & frustum``, the lifted voxels
        dilated by ``region_kernel`` (every voxel when None) within ``lifted["frustum"]``
        (when given)."""
        if self.region_kernel is None:
            x = lifted[FUSION_KEYS[self.fusion][0]]
            region = torch.ones((x.shape[0], *x.shape[2:]), dtype=torch.bool, device=x.device)
        else:
            region = dilate(lifted["mask"], self.region_kernel)
        frustum = lifted.get("frustum")
        return region if frustum is None else region & frustum

    def sites(self, lifted: dict[str, Tensor], output: Tensor | None = None) -> Sites:
        """The site sets of the sparse and masked backends for one lifted batch
        (``output``: ``output_region(lifted)`` when already computed)."""
        output = self.output_region(lifted) if output is None else output
        return build_sites(
            lifted["mask"],
            frustum=lifted.get("frustum"),
            region=output,
            padding_kernel=self.padding_kernel,
            prune_kernels=self.prune_kernels,
        )

    def _check(self, lifted: dict[str, Tensor]) -> torch.Size:
        """Raise a ValueError naming the key at fault; return the grid size (G, G, G)."""
        expected = {
            "semantic": self.num_classes,
            "occupancy": 1,
            "depth_code": 2,
            "instance": self.instance_channels,
        }
        keys = FUSION_KEYS[self.fusion]
        shape = None
        for key in keys:
            if key not in lifted:
                raise ValueError(
                    f"lifting output lacks key {key!r} needed by fusion={self.fusion!r} "
                    f"(needs {list(keys)}, got {sorted(lifted)})"
                )
            x = lifted[key]
            if x.dim() != 5 or x.shape[1] != expected[key] or not x.is_floating_point():
                raise ValueError(
                    f"lifted[{key!r}] must be float (B, {expected[key]}, G, G, G), "
                    f"got {tuple(x.shape)} {x.dtype}"
                )
            if shape is not None and (x.shape[0], *x.shape[2:]) != shape:
                raise ValueError(
                    f"lifted[{key!r}] has batch/grid {(x.shape[0], *x.shape[2:])}, "
                    f"but lifted[{keys[0]!r}] has {shape}"
                )
            shape = (x.shape[0], *x.shape[2:])
        if self.region_kernel is not None or self.backend != "dense":
            mask = lifted.get("mask")
            if mask is None or mask.dtype != torch.bool or tuple(mask.shape) != shape:
                got = "missing" if mask is None else f"{tuple(mask.shape)} {mask.dtype}"
                raise ValueError(f"lifted['mask'] must be bool {shape}, got {got}")
        return lifted[keys[0]].shape[2:]


def _segment(enabled: bool, fn, *args):
    """``fn(*args)``, under activation checkpointing when ``enabled``."""
    return checkpoint(fn, *args, use_reentrant=False) if enabled else fn(*args)
