"""BatchNorm statistics re-estimated after training: against a naive loop, and in the 2D stage."""

from __future__ import annotations

import torch
from test_pipeline import data_root, tiny_config  # noqa: F401 - data_root: a fixture
from torch import nn

from buol.lit.frozen2d import load_model2d
from buol.models.bn_recalibration import batchnorm_layers, recalibrate_batchnorm
from buol.pipeline import run


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Dropout2d(0.5),
        nn.Conv2d(4, 2, 1), nn.BatchNorm2d(2),
    )  # fmt: skip


def test_statistics_are_the_average_of_the_batch_statistics():
    net, batches = _net(), [torch.randn(3, 3, 6, 5) for _ in range(4)]
    net.eval()
    rng = torch.get_rng_state()
    assert recalibrate_batchnorm(net, batches) == 4
    assert torch.equal(torch.get_rng_state(), rng)  # dropout stayed off: nothing drawn
    assert not any(m.training for m in net.modules())
    assert all(m.momentum == 0.1 for m in batchnorm_layers(net))
    # Naive reference: each layer's input per batch in eval mode (dropout off).
    inputs = {i: [] for i in (1, 5)}
    reference = _net()
    reference.load_state_dict(net.state_dict())
    reference.eval()
    hooks = [reference[i].register_forward_pre_hook(lambda m, a, i=i: inputs[i].append(a[0]))
             for i in inputs]  # fmt: skip
    for m in batchnorm_layers(reference):  # the inputs of each batch's statistics, as in training
        m.train()
    with torch.no_grad():
        for x in batches:
            reference(x)
    for h in hooks:
        h.remove()
    for i, seen in inputs.items():
        means = torch.stack([x.mean(dim=(0, 2, 3)) for x in seen])
        variances = torch.stack([x.var(dim=(0, 2, 3), unbiased=True) for x in seen])
        torch.testing.assert_close(net[i].running_mean, means.mean(0))
        torch.testing.assert_close(net[i].running_var, variances.mean(0))
        assert int(net[i].num_batches_tracked) == len(batches)


def test_no_batch_keeps_the_statistics():
    net = _net()
    net[1].running_mean.fill_(3.0)
    assert recalibrate_batchnorm(net, []) == 0
    assert torch.equal(net[1].running_mean, torch.full((4,), 3.0))
    assert net[1].momentum == 0.1


def test_the_2d_stage_ends_with_statistics_of_its_final_weights(tmp_path, data_root):  # noqa: F811
    """bn_recalibration_batches=2: the saved 2D model's statistics are those that recalibrating
    its own weights on the 2 batches of fixed frames gives; 0 keeps the training statistics."""
    common = ["stage=2d", "cache_2d=false", "trainer.limit_train_batches=2",
              "trainer.limit_val_batches=1", "budget.stage2d.max_epochs=1"]  # fmt: skip
    run(tiny_config(tmp_path / "on", data_root, *common,
                    "model.stage2d.bn_recalibration_batches=2"))  # fmt: skip
    run(tiny_config(tmp_path / "off", data_root, *common))
    on, _ = load_model2d(tmp_path / "on" / "run" / "model2d.ckpt")
    off, _ = load_model2d(tmp_path / "off" / "run" / "model2d.ckpt")
    # Same training (the recalibration draws nothing and runs after the last step) ...
    weights = [k for k, v in on.state_dict().items() if "running" not in k and "tracked" not in k]
    for key in weights:
        torch.testing.assert_close(on.state_dict()[key], off.state_dict()[key], rtol=0, atol=0)
    # ... different statistics: those of the final weights on frames 0-3 of the fixed order.
    from buol.data.dataset import FrameDataset

    cfg = tiny_config(tmp_path / "on", data_root, *common)
    dataset = FrameDataset(
        cfg.data.root, "train", image_size=tuple(cfg.data.image_size),
        grid_size=cfg.data.grid_size, voxel_size=cfg.data.voxel_size,
        depth_min=cfg.data.depth_min, depth_max=cfg.data.depth_max,
        num_planes=cfg.data.num_planes, plane_depth=cfg.data.plane_depth,
        truncation=cfg.data.truncation, volumes=False,
    )  # fmt: skip
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0))
    size = cfg.data.batch_size
    batches = [torch.stack([dataset[int(i)]["image"] for i in order[s : s + size]])
               for s in (0, size)]  # fmt: skip
    # Under the run's precision, as the 2D stage recalibrates inside the precision plugin's
    # forward context (bf16-mixed on a CPU with native bfloat16: buol.precision).
    precision = str(cfg.trainer.precision)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16-mixed")
    with autocast:
        assert recalibrate_batchnorm(off, batches) == 2
    layer = batchnorm_layers(on)[0]
    assert not torch.equal(layer.running_mean, batchnorm_layers(load_model2d(
        tmp_path / "off" / "run" / "model2d.ckpt")[0])[0].running_mean)  # fmt: skip
    for a, b in zip(batchnorm_layers(on), batchnorm_layers(off)):
        torch.testing.assert_close(a.running_mean, b.running_mean, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(a.running_var, b.running_var, rtol=1e-4, atol=1e-5)
