"""3D model and 3D losses: shapes per variant, gradients, naive loss recomputation, bad input."""

from __future__ import annotations

import math
from itertools import product

import numpy as np
import pytest
import torch
from scipy import ndimage

from buol.models.losses3d import Loss3D
from buol.models.model3d import FUSION_KEYS, Model3D
from buol.models.ops3d import dilate, upsample, upsample_at

SMALL = {  # narrow widths keep the tests fast; the architecture is the same
    "stem_channels": 8,
    "encoder_channels": (8, 8, 16, 16),
    "decoder_channels": (8, 8, 8),
    "skip_channels": (8, 8, 8),
}
VARIANTS = {
    "hadamard": {"fusion": "hadamard"},
    "concat": {"fusion": "concat", "center_head": True},
    "instance": {"fusion": "instance", "instance_channels": 5},
}


def lifted_input(fusion: str, batch: int, grid: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(batch, grid, grid, grid, dtype=torch.bool)
    mask[:, grid // 4 : grid // 2, grid // 4 : 3 * grid // 4, grid // 3 :] = True
    channels = {"semantic": 13, "occupancy": 1, "depth_code": 2, "instance": 5}
    lifted = {
        key: torch.rand(batch, channels[key], grid, grid, grid, generator=g) * mask[:, None]
        for key in FUSION_KEYS[fusion]
    }
    return lifted | {"mask": mask}


def targets(batch: int, grid: int, seed: int = 1, instances: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shape = (batch, grid, grid, grid)
    occupied = torch.rand(shape, generator=g) < 0.4
    instance = torch.randint(0, instances, shape, generator=g)
    instance[torch.rand(shape, generator=g) < 0.2] = -100
    return {
        "geometry": torch.rand(shape, generator=g) * 4 - 0.5,  # outside [0, 3]: tests clipping
        "occupancy3d": occupied,
        "semantic3d": torch.randint(0, 13, shape, generator=g),
        "weighting3d": torch.rand(shape, generator=g) * 5,
        "offset3d": torch.randn(batch, 3, *shape[1:], generator=g),
        "offset3d_voxel": torch.randn(batch, 3, *shape[1:], generator=g),
        "offset3d_weight": (torch.rand(shape, generator=g) < 0.5).float() * occupied,
        "center3d": torch.rand(shape, generator=g),
        "frustum_mask": torch.rand(shape, generator=g) < 0.8,
        "instance_target": instance,
    }


def outputs(batch: int, size: int, seed: int = 2, instances: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    channels = {"occupancy3d": 1, "semantic3d": 13, "offset3d": 3, "geometry": 1}
    channels |= {"center3d": 1, "instance3d": instances}
    return {
        key: torch.randn(batch, c, size, size, size, generator=g) for key, c in channels.items()
    }


# ----------------------------------------------------------------------------- blocks
@pytest.mark.parametrize("kernel", [1, 3, 5])
def test_dilate_matches_scipy(kernel: int) -> None:
    mask = torch.rand(2, 9, 7, 8, generator=torch.Generator().manual_seed(kernel)) < 0.05
    expected = [ndimage.binary_dilation(m.numpy(), np.ones((kernel,) * 3)) for m in mask]
    assert torch.equal(dilate(mask, kernel), torch.from_numpy(np.stack(expected)))


@pytest.mark.parametrize("size", [(8, 8, 8), (9, 6, 7)])
def test_upsample_at_equals_dense_upsampling(size: tuple[int, int, int]) -> None:
    g = torch.Generator().manual_seed(0)
    coarse = torch.randn(2, 3, *((s + 1) // 2 for s in size), dtype=torch.float64, generator=g)
    index = (torch.rand(2, *size, generator=g) < 0.3).nonzero(as_tuple=True)
    weights = torch.randn(len(index[0]), 3, dtype=torch.float64, generator=g)
    results = []  # (values, gradient) of the dense path, then of upsample_at
    for fn in (
        lambda x: upsample(x, size).movedim(1, -1)[index],
        lambda x: upsample_at(x, index, size),
    ):
        x = coarse.clone().requires_grad_()
        values = fn(x)
        (values * weights).sum().backward()
        results.append((values.detach(), x.grad))
    torch.testing.assert_close(results[1], results[0], rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- model
@pytest.mark.parametrize("grid", [32, 64])
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_output_shapes(variant: str, grid: int) -> None:
    model = Model3D(**VARIANTS[variant], **SMALL).eval()
    with torch.no_grad():
        out = model(lifted_input(variant, 1, grid))
    expected = {"occupancy3d": 1, "geometry": 1, "semantic3d": 13, "offset3d": 3}
    expected |= {"concat": {"center3d": 1}, "instance": {"instance3d": 5}}.get(variant, {})
    assert {k: v.shape for k, v in out.items()} == {
        k: torch.Size([1, c, grid, grid, grid]) for k, c in expected.items()
    }
    assert all(v.dtype == torch.float32 and torch.isfinite(v).all() for v in out.values())


def test_default_widths_forward_at_64() -> None:
    model = Model3D().eval()
    with torch.no_grad():
        out = model(lifted_input("hadamard", 1, 64))
    assert out["semantic3d"].shape == (1, 13, 64, 64, 64)


def test_eval_fills_outside_region_and_upsamples_inside() -> None:
    """The official densification: stride-2 heads kept where region & frustum holds at their
    corner voxel, the empty values elsewhere, then trilinear with align_corners=True."""
    model = Model3D(**SMALL, region_kernel=3).eval()
    lifted = lifted_input("hadamard", 2, 16)
    lifted["frustum"] = torch.ones_like(lifted["mask"])
    lifted["frustum"][:, :, :, 12:] = False
    with torch.no_grad():
        dense, coarse = model(lifted), model(lifted, dense=False)
    region = dilate(lifted["mask"], 3) & lifted["frustum"]
    keep = region[:, None, ::2, ::2, ::2]
    assert 0 < keep.float().mean() < 1
    fills = {"occupancy3d": -1.0, "geometry": 3.0, "semantic3d": 0.0, "offset3d": 0.0}
    for key, fill in fills.items():
        assert coarse[key].shape[2:] == (8, 8, 8)
        off = ~keep.expand_as(coarse[key])
        assert (coarse[key][off] == fill).all() and (coarse[key][~off] != fill).any()
        ref = torch.nn.functional.interpolate(
            coarse[key], size=(16, 16, 16), mode="trilinear", align_corners=True
        )
        torch.testing.assert_close(dense[key], ref)
        # corner to corner: full-grid voxel 2k (k = 0, 7 -> 0, 15) reads stride-2 cell k exactly
        torch.testing.assert_close(dense[key][..., 0, 0, 15], coarse[key][..., 0, 0, 7])
    with pytest.raises(AssertionError):  # control: the align_corners=False resampling differs
        torch.testing.assert_close(
            dense["geometry"],
            torch.nn.functional.interpolate(
                coarse["geometry"], size=(16, 16, 16), mode="trilinear", align_corners=False
            ),
        )


def test_training_mode_returns_stride2_outputs_and_same_loss_as_dense() -> None:
    model = Model3D(**VARIANTS["concat"], **SMALL)
    lifted, batch = lifted_input("concat", 2, 16), targets(2, 16)
    assert model(lifted)["semantic3d"].shape == (2, 13, 8, 8, 8)
    model.eval()  # deterministic: dropout off, BN running statistics
    loss = Loss3D()
    with torch.no_grad():
        dense = loss(model(lifted, dense=True), batch, lifted["mask"])
        coarse = loss(model(lifted, dense=False), batch, lifted["mask"])
    names = ("occupancy3d", "semantic3d", "offset3d", "geometry", "center3d")
    assert dense.keys() == coarse.keys() == {f"loss_{name}" for name in names}
    for key in dense:
        torch.testing.assert_close(coarse[key], dense[key], rtol=1e-5, atol=1e-6)


def test_bf16_autocast_gives_float32_outputs_and_finite_loss() -> None:
    model = Model3D(**VARIANTS["instance"], **SMALL)
    lifted, batch = lifted_input("instance", 2, 16), targets(2, 16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(lifted)
        losses = Loss3D()(out, batch, lifted["mask"])
    assert all(v.dtype == torch.float32 for v in out.values())
    total = sum(losses.values())
    total.backward()
    assert torch.isfinite(total) and torch.isfinite(model.stem.main[0].weight.grad).all()


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_gradients_reach_every_stem_branch(variant: str) -> None:
    model = Model3D(**VARIANTS[variant], **SMALL)
    lifted, batch = lifted_input(variant, 2, 16), targets(2, 16)
    losses = Loss3D()(model(lifted), batch, lifted["mask"])
    sum(losses.values()).backward()
    branches = [model.stem.main, model.stem.depth]
    branches += [model.stem.occupancy] if variant == "hadamard" else []
    for branch in branches:
        grad = branch[0].weight.grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_hadamard_stem_is_gated_by_occupancy() -> None:
    stem = Model3D(**SMALL).stem.eval()
    lifted = lifted_input("hadamard", 1, 8)
    main, depth = stem.main(lifted["semantic"]), stem.depth(lifted["depth_code"])
    expected = torch.cat([main * stem.occupancy(lifted["occupancy"]), depth], dim=1)
    torch.testing.assert_close(stem(lifted), expected)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_missing_lifting_key_names_key_and_fusion(variant: str) -> None:
    model = Model3D(**VARIANTS[variant], **SMALL)
    for key in FUSION_KEYS[variant]:
        lifted = lifted_input(variant, 1, 8)
        del lifted[key]
        with pytest.raises(ValueError, match=rf"'{key}'.*fusion='{variant}'"):
            model(lifted)


def test_bad_lifting_shapes_raise() -> None:
    model = Model3D(**SMALL)
    lifted = lifted_input("hadamard", 1, 8)
    with pytest.raises(ValueError, match=r"lifted\['semantic'\] must be float \(B, 13"):
        model(lifted | {"semantic": lifted["semantic"][:, :12]})
    with pytest.raises(ValueError, match=r"lifted\['occupancy'\] has batch/grid"):
        model(lifted | {"occupancy": torch.zeros(1, 1, 8, 8, 4)})
    with pytest.raises(ValueError, match=r"lifted\['mask'\] must be bool"):
        model(lifted | {"mask": lifted["mask"].float()})
    with pytest.raises(ValueError, match="instance_channels"):
        Model3D(fusion="instance")
    with pytest.raises(ValueError, match="unknown fusion 'sum'"):
        Model3D(fusion="sum")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- losses
NAMES = ("occupancy3d", "semantic3d", "offset3d", "geometry", "center3d", "instance3d")


def _ce(logits: list[float], target: int) -> float:
    return math.log(sum(math.exp(v) for v in logits)) - logits[target]


def _near(mask: torch.Tensor, b: int, ijk: tuple[int, int, int], r: int) -> bool:
    """Naive cubic dilation at one voxel."""
    ranges = [range(max(0, c - r), min(n, c + r + 1)) for c, n in zip(ijk, mask.shape[1:])]
    return any(bool(mask[b, i, j, k]) for i, j, k in product(*ranges))


def _voxel_terms(out, batch, b, ijk, offset_key, ignore) -> dict[str, tuple[float, float]]:
    """(loss value, normaliser count) of every term at one voxel of W."""
    i, j, k = ijk

    def o(key: str, c: int = 0) -> float:
        return float(out[key][b, c, i, j, k])

    def t(key: str) -> float:
        return float(batch[key][b, i, j, k])

    occupied, x = t("occupancy3d"), o("occupancy3d")
    terms = {"occupancy3d": (max(x, 0) - x * occupied + math.log1p(math.exp(-abs(x))), 1.0)}
    if "center3d" in out:
        terms["center3d"] = ((o("center3d") - t("center3d")) ** 2, 1.0)
    if not occupied:
        return terms
    w = t("weighting3d")
    semantic = [o("semantic3d", c) for c in range(out["semantic3d"].shape[1])]
    terms["semantic3d"] = (w * _ce(semantic, int(t("semantic3d"))), 1.0)
    terms["geometry"] = (w * abs(o("geometry") - min(max(t("geometry"), 0.0), 3.0)), 1.0)
    target = [float(batch[offset_key][b, c, i, j, k]) for c in range(3)]
    l1 = sum(abs(o("offset3d", c) - target[c]) for c in range(3))
    terms["offset3d"] = (t("offset3d_weight") * l1, t("offset3d_weight"))
    channel = int(t("instance_target"))
    if "instance3d" in out and channel != ignore:
        logits = [o("instance3d", c) for c in range(out["instance3d"].shape[1])]
        terms["instance3d"] = (_ce(logits, channel), 1.0)
    return terms


def naive_losses(out, batch, lifted_mask, *, kernel, weights, offset_key, ignore=-100):
    """Python loops over frames and voxels of the definitions in buol-official-code.md §9.2."""
    frames, grid = lifted_mask.shape[0], lifted_mask.shape[1:]
    names = [name for name in NAMES if name in out]
    totals = dict.fromkeys(names, 0.0)
    for b in range(frames):
        sums, counts = dict.fromkeys(names, 0.0), dict.fromkeys(names, 0.0)
        for ijk in product(*(range(n) for n in grid)):
            if not (batch["frustum_mask"][b][ijk] and _near(lifted_mask, b, ijk, kernel // 2)):
                continue
            terms = _voxel_terms(out, batch, b, ijk, offset_key, ignore)
            for name, (value, count) in terms.items():
                sums[name] += value
                counts[name] += count
        for name in names:
            totals[name] += (sums[name] / counts[name] if counts[name] > 0 else 0.0) / frames
    return {f"loss_{name}": weights[name] * value for name, value in totals.items()}


WEIGHTS = {  # non-default weights: each must scale its own term
    "occupancy3d": 2.0,
    "semantic3d": 3.0,
    "offset3d": 0.5,
    "geometry": 1.5,
    "center3d": 7.0,
    "instance3d": 0.25,
}


def make_loss(**kwargs) -> Loss3D:
    weights = {f"{name.removesuffix('3d')}_weight": w for name, w in WEIGHTS.items()}
    return Loss3D(**weights, **kwargs)


@pytest.mark.parametrize("offset_key", ["offset3d", "offset3d_voxel"])
@pytest.mark.parametrize("kernel", [1, 3])
def test_loss_equals_naive_recomputation(kernel: int, offset_key: str) -> None:
    grid = 5
    batch, out = targets(2, grid), outputs(2, grid)
    lifted_mask = torch.rand(2, grid, grid, grid, generator=torch.Generator().manual_seed(3)) < 0.1
    got = make_loss(mask_kernel=kernel, offset_key=offset_key)(out, batch, lifted_mask)
    expected = naive_losses(
        out, batch, lifted_mask, kernel=kernel, weights=WEIGHTS, offset_key=offset_key
    )
    assert got.keys() == expected.keys() == {f"loss_{name}" for name in NAMES}
    for key, value in expected.items():
        assert value > 0, key
        assert got[key].item() == pytest.approx(value, rel=1e-5), key


def test_loss_of_the_targets_is_zero_and_of_wrong_predictions_positive() -> None:
    grid = 6
    batch = targets(2, grid)
    lifted_mask = torch.ones(2, grid, grid, grid, dtype=torch.bool)
    onehot = torch.nn.functional.one_hot(batch["semantic3d"], 13).movedim(-1, 1).float()
    instance = torch.nn.functional.one_hot(batch["instance_target"].clamp(min=0), 5)
    perfect = {
        "occupancy3d": (batch["occupancy3d"].float() * 2 - 1)[:, None] * 100,
        "semantic3d": onehot * 100,
        "offset3d": batch["offset3d"].clone(),
        "geometry": batch["geometry"].clamp(0, 3)[:, None],
        "center3d": batch["center3d"][:, None].clone(),
        "instance3d": instance.movedim(-1, 1).float() * 100,
    }
    for key, value in Loss3D()(perfect, batch, lifted_mask).items():
        assert value.item() == pytest.approx(0.0, abs=1e-6), key
    wrong = {key: v + 1.0 if key != "semantic3d" else -v for key, v in perfect.items()}
    wrong["occupancy3d"] = -perfect["occupancy3d"]
    wrong["instance3d"] = -perfect["instance3d"]
    for key, value in Loss3D()(wrong, batch, lifted_mask).items():
        assert value.item() > 0.01, key


def test_empty_masks_give_zero_losses_and_finite_gradients() -> None:
    grid = 6
    batch = targets(2, grid)
    empty = torch.zeros(2, grid, grid, grid, dtype=torch.bool)
    out = {k: v.requires_grad_() for k, v in outputs(2, grid).items()}
    losses = Loss3D()(out, batch, empty)
    assert all(v.item() == 0.0 for v in losses.values())
    sum(losses.values()).backward()
    assert all(torch.isfinite(v.grad).all() and not v.grad.any() for v in out.values())

    unoccupied = batch | {"occupancy3d": torch.zeros_like(batch["occupancy3d"])}
    losses = Loss3D()(outputs(2, grid), unoccupied, ~empty)
    assert losses["loss_occupancy3d"] > 0 and losses["loss_center3d"] > 0
    for key in ("loss_semantic3d", "loss_offset3d", "loss_geometry", "loss_instance3d"):
        assert losses[key].item() == 0.0 and not losses[key].isnan()


def test_loss_is_a_mean_over_frames_with_empty_frames_counting_zero() -> None:
    grid = 6
    batch, out = targets(2, grid), outputs(2, grid)
    lifted_mask = torch.ones(2, grid, grid, grid, dtype=torch.bool)
    lifted_mask[1] = False
    both = Loss3D()(out, batch, lifted_mask)
    first = Loss3D()(
        {k: v[:1] for k, v in out.items()}, {k: v[:1] for k, v in batch.items()}, lifted_mask[:1]
    )
    for key in both:
        torch.testing.assert_close(both[key], first[key] / 2)


def test_bad_loss_inputs_name_the_key() -> None:
    grid = 4
    batch, out = targets(1, grid), outputs(1, grid)
    mask = torch.ones(1, grid, grid, grid, dtype=torch.bool)
    loss = Loss3D()
    with pytest.raises(ValueError, match="batch lacks 3D target 'weighting3d'"):
        loss(out, {k: v for k, v in batch.items() if k != "weighting3d"}, mask)
    with pytest.raises(ValueError, match=r"batch\['occupancy3d'\] must be torch.bool"):
        loss(out, batch | {"occupancy3d": batch["occupancy3d"].float()}, mask)
    with pytest.raises(ValueError, match=r"batch\['offset3d'\] must be torch.float32 \(1, 3"):
        loss(out, batch | {"offset3d": batch["offset3d"][:, :2]}, mask)
    with pytest.raises(ValueError, match="batch lacks 3D target 'instance_target'"):
        loss(out, {k: v for k, v in batch.items() if k != "instance_target"}, mask)
    with pytest.raises(ValueError, match="3D outputs lack key 'geometry'"):
        loss({k: v for k, v in out.items() if k != "geometry"}, batch, mask)
    with pytest.raises(ValueError, match=r"outputs\['offset3d'\] must be \(1, 3"):
        loss(out | {"offset3d": out["offset3d"][:, :1]}, batch, mask)
    with pytest.raises(ValueError, match=r"outputs\['semantic3d'\] must be"):
        loss(out | {"semantic3d": torch.zeros(1, 13, 3, 3, 3)}, batch, mask)
    with pytest.raises(ValueError, match="lifted_mask must be"):
        loss(out, batch, mask.float())
    with pytest.raises(ValueError, match="offset_key"):
        Loss3D(offset_key="offset2d")
    with pytest.raises(ValueError, match="mask_kernel"):
        Loss3D(mask_kernel=4)


@pytest.mark.parametrize("checkpointing", ["encoder", "all"])
def test_activation_checkpointing_gives_the_same_loss_and_gradients(checkpointing: str) -> None:
    """Recomputation in backward replays dropout's RNG and instance norm: the step is unchanged."""
    lifted, batch = lifted_input("hadamard", 1, 32), targets(1, 32)  # res5 2^3 for instance norm
    results = []
    for mode in ("none", checkpointing):
        torch.manual_seed(0)
        model = Model3D(fusion="hadamard", **SMALL, norm="instance", checkpointing=mode)
        torch.manual_seed(1)  # the same dropout masks in both runs
        loss = sum(Loss3D()(model(lifted), batch, lifted["mask"]).values())
        loss.backward()
        results.append((loss.detach(), {n: p.grad for n, p in model.named_parameters()}))
    (loss, grads), (loss_ckpt, grads_ckpt) = results
    torch.testing.assert_close(loss_ckpt, loss, rtol=0, atol=0)
    assert grads.keys() == grads_ckpt.keys() and all(g is not None for g in grads.values())
    for name in grads:
        torch.testing.assert_close(grads_ckpt[name], grads[name], rtol=1e-5, atol=1e-7, msg=name)
    with pytest.raises(ValueError, match="checkpointing must be none, encoder or all"):
        Model3D(fusion="hadamard", **SMALL, checkpointing="decoder")


@pytest.mark.parametrize(("depth", "kernel"), [(2, 3), (3, 5), (8, 3)])
def test_bf16_conv_weight_gradient_is_right_on_a_short_depth(depth, kernel):
    """torch 2.14.1's CPU bfloat16 conv3d weight gradient reads uninitialised memory when the
    input depth is below the kernel's (res5 at 32^3, the oracle test's NaN after one step);
    ``Conv3d`` must give the float64 gradient there under bf16 autocast, every time."""
    from buol.models.blocks3d import Conv3d

    torch.manual_seed(0)
    conv = Conv3d(16, 8, kernel, padding=kernel // 2, bias=False)
    x = torch.randn(2, 16, depth, 4, 4)
    g = torch.randn(2, 8, depth, 4, 4)
    reference = torch.nn.grad.conv3d_weight(
        x.bfloat16().double(), conv.weight.shape, g.bfloat16().double(), padding=kernel // 2
    )
    for _ in range(10):
        torch.full((1 << 20,), float("nan")).sum()  # NaN left in freed memory
        conv.weight.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = conv(x)
        y.backward(g.to(y.dtype))
        assert torch.isfinite(conv.weight.grad).all()
        error = (conv.weight.grad.double() - reference).abs().max()
        assert error <= 0.02 * reference.abs().max()
