"""The declared key table of the released 2D network: ``bb2d.*``, ``bu2d.*``, ``depth.*``.

The released ``BUOL`` holds the 2D network as three modules (``model/buol.py`` of
``chtsy/buol``): ``bb2d`` (torchvision ResNet-50 without ``fc``), ``bu2d`` (two Panoptic-DeepLab
branches, ``semantic`` and ``instance``) and ``depth`` (Hu et al.'s D, MFF and one R head per
output, ``C.0`` the 100 occupancy planes, ``C.1`` the depth). buol's ``Model2D`` sits under
``model2d.`` in ``buol.lit.Stage3D.state_dict()``. Every 2D tensor has the same shape in both
(plain ``nn.Conv2d`` / ``nn.BatchNorm2d``), so every row's layout is ``"same"``; the one tensor
buol does not hold, the fixed Sobel kernel of the depth loss, is checked against its definition.
"""

from __future__ import annotations

import torch

from buol.official.table import Entry

BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
SOBEL_KEY = "depth.get_gradient.edge_conv.weight"
PREFIX = "model2d."


def sobel_kernel() -> torch.Tensor:
    """(2, 1, 3, 3) float32: the x and y Sobel filters of the depth loss (Hu et al.)."""
    kx = torch.tensor([[1.0, 0.0, -1.0], [2.0, 0.0, -2.0], [1.0, 0.0, -1.0]])
    return torch.stack([kx, kx.T]).unsqueeze(1)


def _conv(official: str, buol: str, bias: bool = False) -> list[Entry]:
    names = ("weight", "bias") if bias else ("weight",)
    return [Entry(f"{official}.{n}", f"{PREFIX}{buol}.{n}") for n in names]


def _bn(official: str, buol: str) -> list[Entry]:
    return [Entry(f"{official}.{n}", f"{PREFIX}{buol}.{n}") for n in BN]


def _conv_bn(official: tuple[str, str], buol: tuple[str, str]) -> list[Entry]:
    return _conv(official[0], buol[0]) + _bn(official[1], buol[1])


def _backbone() -> list[Entry]:
    rows = _conv_bn(("bb2d.conv1", "bb2d.bn1"), ("backbone.stem.0", "backbone.stem.1"))
    for layer, blocks in zip(range(1, 5), (3, 4, 6, 3)):  # ResNet-50
        for b in range(blocks):
            o, n = f"bb2d.layer{layer}.{b}", f"backbone.layer{layer}.{b}"
            for i in (1, 2, 3):
                rows += _conv_bn((f"{o}.conv{i}", f"{o}.bn{i}"), (f"{n}.conv{i}", f"{n}.bn{i}"))
            if b == 0:  # the projection shortcut of each stage's first block
                rows += _conv_bn((f"{o}.downsample.0", f"{o}.downsample.1"),
                                 (f"{n}.downsample.0", f"{n}.downsample.1"))  # fmt: skip
    return rows


def _separable(official: str, buol: str) -> list[Entry]:
    """The official ``depthwise_separable_conv`` (``0.0`` depthwise, ``0.1`` BN, ``1`` 1x1,
    ``2`` BN) against buol's ``separable_conv`` (``0.0``, ``0.1``, ``1.0``, ``1.1``)."""
    return _conv_bn((f"{official}.0.0", f"{official}.0.1"), (f"{buol}.0.0", f"{buol}.0.1")) + (
        _conv_bn((f"{official}.1", f"{official}.2"), (f"{buol}.1.0", f"{buol}.1.1"))
    )


def _branch(name: str, heads: tuple[str, ...]) -> list[Entry]:
    o, n = f"bu2d.{name}", name
    rows = []
    for i in range(4):  # 1x1 and the three atrous branches
        rows += _conv_bn((f"{o}.aspp.convs.{i}.0", f"{o}.aspp.convs.{i}.1"),
                         (f"{n}.aspp.branches.{i}.0", f"{n}.aspp.branches.{i}.1"))  # fmt: skip
    rows += _conv(f"{o}.aspp.convs.4.aspp_pooling.1", f"{n}.aspp.pooling.1")  # no bias, no BN
    rows += _conv_bn((f"{o}.aspp.project.0", f"{o}.aspp.project.1"),
                     (f"{n}.aspp.project.0.0", f"{n}.aspp.project.0.1"))  # fmt: skip
    for i in range(3):  # decoder stages over res4, res3, res2
        rows += _conv_bn((f"{o}.project.{i}.0", f"{o}.project.{i}.1"),
                         (f"{n}.project.{i}.0", f"{n}.project.{i}.1"))  # fmt: skip
        rows += _separable(f"{o}.fuse.{i}.0", f"{n}.fuse.{i}")
    for head in heads:
        rows += _separable(f"{o}.classifier.{head}.0.0", f"{n}.heads.{head}.0")
        rows += _conv(f"{o}.classifier.{head}.1", f"{n}.heads.{head}.1", bias=True)
    return rows


def _up_projection(official: str, buol: str) -> list[Entry]:
    return (
        _conv_bn((f"{official}.conv1", f"{official}.bn1"), (f"{buol}.main.0.0", f"{buol}.main.0.1"))
        + _conv_bn(
            (f"{official}.conv1_2", f"{official}.bn1_2"), (f"{buol}.main.1", f"{buol}.main.2")
        )  # fmt: skip
        + _conv_bn(
            (f"{official}.conv2", f"{official}.bn2"), (f"{buol}.shortcut.0", f"{buol}.shortcut.1")
        )  # fmt: skip
    )


def _depth() -> list[Entry]:
    rows = [Entry(SOBEL_KEY, None)]
    rows += _conv_bn(("depth.D.conv", "depth.D.bn"), ("depth.reduce.0", "depth.reduce.1"))
    for i in range(4):
        rows += _up_projection(f"depth.D.up{i + 1}", f"depth.up.{i}")
    for i in range(4):  # MFF.up1..up4 take res2..res5, as buol's mff_up
        rows += _up_projection(f"depth.MFF.up{i + 1}", f"depth.mff_up.{i}")
    rows += _conv_bn(("depth.MFF.conv", "depth.MFF.bn"), ("depth.mff_fuse.0", "depth.mff_fuse.1"))
    # CLASS_KEY ["occupancy2d", "depth"] of configs/*.yaml: C.0 is the occupancy head.
    for index, head in enumerate(("occupancy2d", "depth")):
        o, n = f"depth.C.{index}", f"depth.heads.{head}"
        rows += _conv_bn((f"{o}.conv0", f"{o}.bn0"), (f"{n}.0.0", f"{n}.0.1"))
        rows += _conv_bn((f"{o}.conv1", f"{o}.bn1"), (f"{n}.1.0", f"{n}.1.1"))
        rows += _conv(f"{o}.conv2", f"{n}.2", bias=True)
    return rows


def table2d() -> list[Entry]:
    """Every released 2D tensor (715 rows: 318 ``bb2d``, 212 ``bu2d``, 185 ``depth``)."""
    return (
        _backbone()
        + _branch("semantic", ("semantic2d",))
        + _branch("instance", ("center2d", "offset2d"))
        + _depth()
    )
