"""The declared key table of the released 3D network: ``bb3d.*`` and ``bu3d.*``.

The released ``BUOL`` holds the 3D network as two MinkowskiEngine modules (``model/buol.py`` of
``chtsy/buol``): ``bb3d`` (``model3d/resnet_sparse.py``: the three stem ``BasicBlock``s
``conv_sem``, ``conv_occ``, ``conv_dep`` and the ResNet-18 ``layer1..4``) and ``bu3d``
(``model3d/bottom_up.py``: one Panoptic-DeepLab ``Predictor`` per branch, ``semantic``,
``instance``, ``geometry``). buol's ``Model3D(**PAPER_SCALE, center_head=True)`` sits under
``model.`` in ``buol.lit.Stage3D.state_dict()``; the official instance branch always holds the
``center3d`` head, so a model that loads the released file has ``center_head=True``.

MinkowskiEngine stores tensors in its own layouts (``relayout.LAYOUTS``): a convolution kernel
is ``(kernel_volume, in, out)`` (a 1^3 stride-1 one ``(in, out)``, a 1^3 stride-2 one
``(1, in, out)``), an instance norm's weight and bias and a convolution's bias are ``(1, C)``.
ME's instance norm keeps no running statistics, so neither side has buffers.
"""

from __future__ import annotations

from buol.official.table import Entry

PREFIX = "model."
# model/config of chtsy/buol (configs/front.yaml MODEL3D; matterport.yaml is the same)
STEM = {"conv_sem": ("main", 13), "conv_occ": ("occupancy", 1), "conv_dep": ("depth", 2)}
STEM_WIDTH = 16
LAYERS = (32, 64, 128, 256)
PROJECT = (64, 32, 16)  # LOW_LEVEL_CHANNELS_PROJECT over res4, res3, res2
LOW_LEVEL = (128, 64, 32)
BRANCHES = {  # ASPP = decoder = head channels, CLASS_KEY -> NUM_CLASSES
    "semantic": (64, {"semantic3d": 13}),
    "instance": (32, {"center3d": 1, "offset3d": 3}),
    "geometry": (32, {"occupancy3d": 1, "geometry": 1}),
}
ASPP_BRANCHES = 5  # 1^3, three dilated 3^3, image pooling

Row = tuple[Entry, tuple[int, ...]]


def _conv(
    official: str,
    buol: str,
    c_in: int,
    c_out: int,
    kernel: int,
    stride: int = 1,
    bias: bool = False,
) -> list[Row]:
    """A ``MinkowskiConvolution``: ``kernel`` (K^3, in, out), ``(in, out)`` for 1^3 stride 1."""
    shape = (c_in, c_out) if kernel == 1 and stride == 1 else (kernel**3, c_in, c_out)
    rows = [(Entry(f"{official}.kernel", f"{PREFIX}{buol}.weight", "me_kernel"), shape)]
    if bias:
        rows.append((Entry(f"{official}.bias", f"{PREFIX}{buol}.bias", "me_vector"), (1, c_out)))
    return rows


def _norm(official: str, buol: str, channels: int) -> list[Row]:
    """A ``MinkowskiInstanceNorm``: weight and bias (1, C)."""
    return [
        (Entry(f"{official}.{n}", f"{PREFIX}{buol}.{n}", "me_vector"), (1, channels))
        for n in ("weight", "bias")
    ]


def _conv_norm(
    official: tuple[str, str],
    buol: tuple[str, str],
    c_in: int,
    c_out: int,
    kernel: int,
    stride: int = 1,
    bias: bool = False,
) -> list[Row]:
    return _conv(official[0], buol[0], c_in, c_out, kernel, stride, bias) + _norm(
        official[1], buol[1], c_out
    )


def _basic_block(
    official: str, buol: str, c_in: int, c_out: int, stride: int, shortcut_bias: bool = False
) -> list[Row]:
    """``BasicBlock``: conv1 (3^3, stride) + norm1, conv2 + norm2, ``downsample`` when the
    width or the stride changes (buol's ``BasicBlock3d``: conv1.0/conv1.1, conv2, norm2,
    shortcut.0/shortcut.1)."""
    o, n = official, buol
    rows = _conv_norm(
        (f"{o}.conv1", f"{o}.norm1"), (f"{n}.conv1.0", f"{n}.conv1.1"), c_in, c_out, 3, stride
    )
    rows += _conv_norm((f"{o}.conv2", f"{o}.norm2"), (f"{n}.conv2", f"{n}.norm2"), c_out, c_out, 3)
    if stride != 1 or c_in != c_out:
        rows += _conv_norm((f"{o}.downsample.0", f"{o}.downsample.1"),
                           (f"{n}.shortcut.0", f"{n}.shortcut.1"), c_in, c_out, 1, stride,
                           bias=shortcut_bias)  # fmt: skip
    return rows


def _backbone() -> list[Row]:
    rows = []
    for official, (buol, c_in) in STEM.items():  # the stem's 1^3 stride-2 shortcuts have a bias
        rows += _basic_block(f"bb3d.{official}", f"stem.{buol}", c_in, STEM_WIDTH, 2, True)
    width = 2 * STEM_WIDTH
    for layer, out in enumerate(LAYERS):
        for block in range(2):  # ResNet-18
            stride = 2 if layer > 0 and block == 0 else 1
            official, buol = f"bb3d.layer{layer + 1}.{block}", f"encoder.stages.{layer}.{block}"
            rows += _basic_block(official, buol, width, out, stride)
            width = out
    return rows


def _separable(official: str, buol: tuple[str, str], c_in: int, c_out: int) -> list[Row]:
    """The official ``depthwise_separable_conv`` (a full 5^3 C_in -> C_in: ME takes no groups):
    ``0.0`` 5^3 conv, ``0.1`` norm, ``1`` 1^3 C_in -> C_out, ``2`` norm; buol's two
    ``ConvNormReLU`` ``buol[0]`` (5^3) and ``buol[1]`` (1^3)."""
    o, (a, b) = official, buol
    return _conv_norm((f"{o}.0.0", f"{o}.0.1"), (f"{a}.0", f"{a}.1"), c_in, c_in, 5) + _conv_norm(
        (f"{o}.1", f"{o}.2"), (f"{b}.0", f"{b}.1"), c_in, c_out, 1
    )


def _predictor(name: str) -> list[Row]:
    width, heads = BRANCHES[name]
    o, n = f"bu3d.{name}", f"decoders.{name}"
    rows = []
    for i in range(ASPP_BRANCHES - 1):
        rows += _conv_norm((f"{o}.aspp.convs.{i}.0", f"{o}.aspp.convs.{i}.1"),
                           (f"{n}.aspp.branches.{i}.0", f"{n}.aspp.branches.{i}.1"),
                           LAYERS[3], width, 1 if i == 0 else 3)  # fmt: skip
    rows += _conv(f"{o}.aspp.convs.4.aspp_pooling.1", f"{n}.aspp.pooled.0", LAYERS[3], width, 1)
    rows += _conv_norm((f"{o}.aspp.project.0", f"{o}.aspp.project.1"),
                       (f"{n}.aspp.project.0.0", f"{n}.aspp.project.0.1"),
                       ASPP_BRANCHES * width, width, 1)  # fmt: skip
    for i, (c_skip, c_proj) in enumerate(zip(LOW_LEVEL, PROJECT, strict=True)):
        rows += _conv_norm(
            (f"{o}.project.{i}.0", f"{o}.project.{i}.1"),
            (f"{n}.projections.{i}.0", f"{n}.projections.{i}.1"),
            c_skip,
            c_proj,
            1,
        )
        rows += _separable(f"{o}.fuse.{i}.0", (f"{n}.fuse.{i}.0", f"{n}.fuse.{i}.1"),
                           width + c_proj, width)  # fmt: skip
        # MinkowskiConvolutionTranspose(k=4, s=2, bias=False): (64, in, out)
        rows.append((Entry(f"{o}.upsample.{i}.kernel", f"{PREFIX}{n}.upsample.{i}.weight",
                           "me_transposed"), (64, width, width)))  # fmt: skip
    h = f"heads.{name}"
    for head, channels in heads.items():
        c = f"{o}.classifier.{head}"
        rows += _separable(f"{c}.0.0", (f"{h}.hidden.{head}.0", f"{h}.hidden.{head}.1"),
                           width, width)  # fmt: skip
        rows += _conv(f"{c}.1", f"{h}.predict.{head}", width, channels, 1)  # ME's bias=False
    return rows


def rows3d() -> list[Row]:
    """Every released 3D tensor with its official shape (260 rows: 87 ``bb3d``, 173 ``bu3d``)."""
    return _backbone() + [row for name in BRANCHES for row in _predictor(name)]


def table3d() -> list[Entry]:
    """Every released 3D tensor (260 rows), in the order of ``rows3d``."""
    return [entry for entry, _ in rows3d()]


def shapes3d() -> dict[str, tuple[int, ...]]:
    """Official key -> its shape in the released file (MinkowskiEngine layout)."""
    return {entry.official: shape for entry, shape in rows3d()}
