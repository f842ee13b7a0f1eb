"""Official-code options of the 3D model: the residual stem and BUOL's trained 3D center head."""

from __future__ import annotations

import pytest
import torch

from buol.models.blocks3d import BasicBlock3d, ConvNormReLU
from buol.models.losses3d import Loss3D
from buol.models.model3d import PAPER_SCALE, Model3D
from tests.test_model3d import SMALL, lifted_input, targets


@pytest.mark.parametrize("fusion", ["hadamard", "concat"])
def test_residual_stem_is_one_basic_block_per_branch(fusion):
    conv = Model3D(fusion=fusion, **SMALL)
    residual = Model3D(fusion=fusion, stem_block="residual", **SMALL)
    branches = [b for b in (residual.stem.main, residual.stem.depth, residual.stem.occupancy)
                if b is not None]
    assert len(branches) == (3 if fusion == "hadamard" else 2)
    assert all(isinstance(b, BasicBlock3d) for b in branches)
    assert isinstance(conv.stem.main, ConvNormReLU)
    lifted = lifted_input(fusion, batch=2, grid=16)
    out = residual.eval()(lifted)
    assert out["semantic3d"].shape == (2, 13, 16, 16, 16) and torch.isfinite(out["geometry"]).all()
    assert PAPER_SCALE["stem_block"] == "residual" and PAPER_SCALE["stem_channels"] == 32
    with pytest.raises(ValueError, match="stem_block"):
        Model3D(stem_block="sparse", **SMALL)  # type: ignore[arg-type]


def test_buol_center_head_is_trained_with_weight_200():
    """The official BUOL trains center3d (MSE x 200) although its grouping ignores it."""
    torch.manual_seed(0)
    model = Model3D(fusion="hadamard", center_head=True, **SMALL)
    lifted = lifted_input("hadamard", batch=2, grid=16)
    batch = targets(2, 16)
    out = model(lifted)
    losses = Loss3D(mask_kernel=9)(out, batch, lifted["mask"])
    assert "loss_center3d" in losses and losses["loss_center3d"] > 0
    unit = Loss3D(mask_kernel=9, center_weight=1.0)(out, batch, lifted["mask"])
    torch.testing.assert_close(losses["loss_center3d"], 200 * unit["loss_center3d"])
    head = model.heads["instance"].predict
    params = [head.weight, head.bias]
    g200 = torch.autograd.grad(losses["loss_center3d"], params, retain_graph=True)
    g1 = torch.autograd.grad(unit["loss_center3d"], params)
    for a, b in zip(g200, g1):
        torch.testing.assert_close(a, 200 * b)
    assert (g1[1][:3] == 0).all() and g1[1][3] != 0  # only the center3d output channel
    # the gradient is the loss's: a central finite difference on that channel's bias
    eps, loss = 1e-2, Loss3D(mask_kernel=9, center_weight=1.0)
    with torch.no_grad():
        sides = []
        for step in (eps, -2 * eps):
            head.bias[3] += step
            sides.append(loss(model(lifted), batch, lifted["mask"])["loss_center3d"])
        head.bias[3] += eps
    torch.testing.assert_close((sides[0] - sides[1]) / (2 * eps), g1[1][3], rtol=1e-2, atol=1e-6)


def test_paper_experiment_uses_the_official_stem():
    from hydra import compose, initialize_config_dir

    from tests.test_lengths import CONF

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", overrides=["paths.output_dir=/tmp/buol-cfg",
                                          "experiment=front3d_paper", "data.root=/nonexistent"])
    assert cfg.model.stage3d.model.stem_block == "residual"
    assert cfg.model.stage3d.model.stem_channels == 32
