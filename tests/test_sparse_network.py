"""The sparse 3D network equals its masked dense reference (the official semantics computed
densely): outputs, every parameter gradient and the norm statistics, from one state dict."""

from __future__ import annotations

import pytest
import torch

from buol.models.losses3d import Loss3D
from buol.models.model3d import Model3D

G = 16
SMALL = dict(
    stem_channels=8,
    encoder_channels=(8, 8, 16, 16),
    decoder_channels=(8, 8, 8),
    skip_channels=(8, 8, 8),
    aspp_rates=(1, 2),
)


def _lifted(instance_channels: int | None = None) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(3, G, G, G, dtype=torch.bool)
    mask[0, 3:12, 4:10, 6:8] = True
    mask[1, 2:5, 2:14, 9:14] = True  # frame 2 is empty: one dummy site
    frustum = torch.ones_like(mask)
    frustum[:, :, :, 14:] = False
    out = {
        "semantic": torch.rand(3, 13, G, G, G, generator=g).softmax(1),
        "occupancy": torch.rand(3, 1, G, G, G, generator=g),
        "depth_code": torch.randn(3, 2, G, G, G, generator=g),
        "mask": mask,
        "band": mask,
        "frustum": frustum,
    }
    if instance_channels:
        out["instance"] = torch.rand(3, instance_channels, G, G, G, generator=g)
    return {k: v * mask[:, None] if v.dim() == 5 else v for k, v in out.items()}


def _run(model: Model3D, lifted: dict, train: bool) -> tuple[dict, dict]:
    model.train(train)
    torch.manual_seed(7)  # the same dropout draws in both backends
    out = model({k: v.double() if v.is_floating_point() else v for k, v in lifted.items()})
    if not train:
        return out, {}
    g = torch.Generator().manual_seed(3)
    loss = sum((v * torch.randn(v.shape, generator=g, dtype=v.dtype)).sum() for v in out.values())
    loss.backward()
    return out, {n: p.grad for n, p in model.named_parameters()}


CASES = {
    "buol-batch": dict(fusion="hadamard"),
    "bu-instance-heads": dict(
        fusion="concat", norm="instance", head_kernel=3, stem_block="residual", decoder_kernel=5
    ),
    "bu3d": dict(fusion="concat", center_head=True),
    "tdpd": dict(fusion="instance", instance_channels=5),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_sparse_equals_masked_dense(case):
    kwargs = SMALL | CASES[case] | dict(region_kernel=3, truncation=2.0)
    lifted = _lifted(kwargs.get("instance_channels"))
    masked = Model3D(backend="masked", **kwargs).double()
    sparse = Model3D(backend="sparse", **kwargs).double()
    sparse.load_state_dict(masked.state_dict())
    for train in (True, False):
        out_m, grads_m = _run(masked, lifted, train)
        out_s, grads_s = _run(sparse, lifted, train)
        assert out_m.keys() == out_s.keys()
        for key in out_m:
            torch.testing.assert_close(out_s[key], out_m[key], rtol=1e-10, atol=1e-10)
        for name, grad in grads_m.items():
            assert grad is not None and grads_s[name] is not None, name
            # relative to the tensor's scale: batch-norm backward amplifies rounding in
            # elements far below it (measured worst 5e-12 of the largest element)
            # (the stem shortcut bias before instance norm has a zero gradient, rounding only,
            # amplified by eps 1e-8 on the one-site frame)
            error = (grads_s[name] - grad).abs().max() / grad.abs().max().clamp_min(1e-3)
            assert error < 1e-9, (name, float(error))
    for (name, a), b in zip(masked.named_buffers(), sparse.buffers(), strict=True):
        torch.testing.assert_close(b, a, msg=name)  # BatchNorm running statistics


def test_backends_share_one_state_dict_and_differ_only_in_semantics():
    dense = Model3D(**SMALL, region_kernel=3)
    state = dense.state_dict()
    for backend in ("masked", "sparse"):
        other = Model3D(backend=backend, **SMALL, region_kernel=3)
        other.load_state_dict(state)  # strict: same names and shapes
    lifted = _lifted()
    dense.eval()
    other.eval()
    with torch.no_grad():
        a, b = dense(lifted), other(lifted)
    assert a.keys() == b.keys()
    output = dense.output_region(lifted)  # (region & frustum): the stride-2 heads' bound
    with torch.no_grad():
        coarse_a, coarse_b = dense(lifted, dense=False), other(lifted, dense=False)
    off = ~output[:, None, ::2, ::2, ::2]
    assert off.any() and (coarse_a["geometry"][off] == 3.0).all()
    assert (coarse_b["geometry"][off] == 3.0).all()
    # on the full grid, away from the bound, both read only filled stride-2 cells
    far = ~(torch.nn.functional.max_pool3d(output[:, None].float(), 7, 1, 3) > 0)
    assert far.any() and torch.equal(a["geometry"][far], b["geometry"][far])
    assert not torch.allclose(a["semantic3d"], b["semantic3d"])  # inside: norms, bleeding


def test_sparse_backend_trains_with_the_losses_under_bf16():
    lifted = _lifted()
    model = Model3D(backend="sparse", **SMALL, region_kernel=3, truncation=2.0)
    g = torch.Generator().manual_seed(1)
    targets = {
        "geometry": torch.rand(3, G, G, G, generator=g) * 2,
        "occupancy3d": torch.rand(3, G, G, G, generator=g) > 0.5,
        "semantic3d": torch.randint(0, 13, (3, G, G, G), generator=g),
        "weighting3d": torch.ones(3, G, G, G),
        "offset3d": torch.randn(3, 3, G, G, G, generator=g),
        "offset3d_weight": torch.ones(3, G, G, G),
        "frustum_mask": lifted["frustum"],
    }
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = Loss3D(mask_kernel=3, truncation=2.0)(model(lifted), targets, lifted["mask"])
    total = sum(losses.values())
    total.backward()
    assert torch.isfinite(total)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
