"""2D model shapes, gradients, local pretrained weights, and Loss2D against naive loops."""

from __future__ import annotations

import math

import pytest
import torch
import torchvision
from torch import nn

from buol.models import Loss2D, Model2D
from buol.models.losses2d import depth_gradients
from buol.models.oracle2d import oracle_keys, oracle_outputs, scale_depth_error, with_ground_truth

TINY = {  # a still smaller model than the CPU default, for the gradient tests
    "semantic_aspp": 16,
    "semantic_project": (8, 8, 4),
    "semantic_decoder": 16,
    "semantic_head": 8,
    "instance_aspp": 8,
    "instance_project": (4, 4, 4),
    "instance_decoder": 8,
    "instance_head": 4,
    "depth_decoder": (16, 8, 8, 4, 4),
    "depth_mff": 2,
    "depth_head": 4,
    "depth_mff_project": 4,
}


@pytest.mark.parametrize("image_size", [(160, 120), (64, 48)])
def test_output_shapes_and_dtypes(image_size: tuple[int, int]) -> None:
    torch.manual_seed(0)
    model = Model2D(num_planes=20, image_size=image_size).eval()
    w, h = image_size
    with torch.no_grad():
        out = model(torch.rand(2, 3, h, w))
    expected = {
        "semantic2d": 13,
        "center2d": 1,
        "offset2d": 2,
        "depth": 1,
        "occupancy2d": 20,
    }
    assert set(out) == set(expected)
    for key, channels in expected.items():
        assert out[key].shape == (2, channels, h // 2, w // 2), key
        assert out[key].dtype == torch.float32, key
        assert torch.isfinite(out[key]).all(), key


def test_offsets_are_rescaled_to_the_output_resolution() -> None:
    torch.manual_seed(0)
    model = Model2D(image_size=(64, 48), **TINY).eval()
    image = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        out = model(image)
        raw = model.instance(model.backbone((image - model.mean) / model.std))["offset2d"]
    assert raw.shape[-2:] == (12, 16)
    up = torch.nn.functional.interpolate(raw, size=(24, 32), mode="bilinear")
    torch.testing.assert_close(out["offset2d"], 2 * up)


def _random_batch(b: int, h: int, w: int, m: int, classes: int = 13) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    depth = 0.5 + 3 * torch.rand(b, h, w, generator=g)
    depth[:, :2, :3] = 0  # invalid pixels
    return {
        "semantic2d": torch.randint(0, classes, (b, h, w), generator=g),
        "semantic_weight2d": 1 + 2 * (torch.rand(b, h, w, generator=g) > 0.7).float(),
        "center2d": torch.rand(b, 1, h, w, generator=g),
        "center_weight2d": (torch.rand(b, h, w, generator=g) > 0.2).float(),
        "offset2d": 5 * torch.randn(b, 2, h, w, generator=g),
        "offset_weight2d": (torch.rand(b, h, w, generator=g) > 0.5).float(),
        "depth": depth,
        "occupancy2d": (torch.rand(b, m, h, w, generator=g) > 0.5).float(),
        "occupancy2d_weight": (torch.rand(b, m, h, w, generator=g) > 0.3).float(),
    }


def test_gradients_reach_every_part() -> None:
    torch.manual_seed(0)
    model = Model2D(image_size=(64, 48), num_planes=8, **TINY).train()
    out = model(torch.rand(2, 3, 48, 64))
    losses = Loss2D()(out, _random_batch(2, 24, 32, 8))
    assert set(losses) == {
        "loss_semantic2d",
        "loss_center2d",
        "loss_offset2d",
        "loss_depth",
        "loss_gradient",
        "loss_normal",
        "loss_occupancy2d",
    }
    sum(losses.values()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    for part in ("backbone", "semantic", "instance", "depth"):
        grads = [p.grad.abs().sum() for p in getattr(model, part).parameters()]
        assert sum(grads) > 0, part


def test_pretrained_loads_a_local_state_dict(tmp_path) -> None:
    torch.manual_seed(3)
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    model = Model2D(pretrained=str(path), **TINY)
    torch.testing.assert_close(model.backbone.stem[0].weight, reference.conv1.weight)
    torch.testing.assert_close(
        model.backbone.layer4[1].bn2.running_var, reference.layer4[1].bn2.running_var
    )
    fresh = Model2D(**TINY)
    assert not torch.equal(fresh.backbone.stem[0].weight, reference.conv1.weight)


def test_pretrained_errors(tmp_path) -> None:
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        Model2D(pretrained=str(missing), **TINY)
    wrong = tmp_path / "resnet34.pth"
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), wrong)
    with pytest.raises(ValueError, match="resnet34.pth does not match torchvision resnet18"):
        Model2D(pretrained=str(wrong), **TINY)
    renamed = tmp_path / "renamed.pth"
    state = torchvision.models.resnet18(weights=None).state_dict()
    state["stem.weight"] = state.pop("conv1.weight")
    torch.save(state, renamed)
    with pytest.raises(ValueError, match=r"missing \['conv1.weight'\]"):
        Model2D(pretrained=str(renamed), **TINY)
    with pytest.raises(ValueError, match="unknown backbone 'vgg16'"):
        Model2D(backbone="vgg16")


def _hub(monkeypatch, tmp_path, fail: bool = True):
    """A temporary torch hub cache; any download attempt fails (tests never download)."""
    from urllib.error import URLError

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)  # get_dir() follows TORCH_HOME

    def offline(url, *args, **kwargs):
        raise URLError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    return tmp_path / "torch" / "hub" / "checkpoints"


def test_pretrained_imagenet_reads_the_hub_cache_of_the_v1_file(monkeypatch, tmp_path) -> None:
    from buol.models.backbone2d import IMAGENET_URLS

    cache = _hub(monkeypatch, tmp_path)
    assert IMAGENET_URLS["resnet50"].endswith("/resnet50-19c8e357.pth")  # the official file
    torch.manual_seed(4)
    reference = torchvision.models.resnet18(weights=None)
    cache.mkdir(parents=True)
    torch.save(reference.state_dict(), cache / "resnet18-5c106cde.pth")  # placed, not fetched
    model = Model2D(pretrained="imagenet", **TINY)
    torch.testing.assert_close(
        model.backbone.layer3[0].conv2.weight, reference.layer3[0].conv2.weight
    )
    assert not torch.equal(Model2D(**TINY).backbone.stem[0].weight, reference.conv1.weight)


def test_pretrained_imagenet_offline_is_one_line_naming_the_local_path(monkeypatch, tmp_path):
    from buol.models.backbone2d import ImageNetUnavailable

    cache = _hub(monkeypatch, tmp_path)
    with pytest.raises(ImageNetUnavailable) as err:
        Model2D(pretrained="imagenet", **TINY)
    text = str(err.value)
    assert "\n" not in text and "Temporary failure in name resolution" in text
    assert "model.stage2d.model.pretrained=/path/to/resnet18-5c106cde.pth" in text
    assert str(cache / "resnet18-5c106cde.pth") in text and not list(cache.glob("*.pth"))


@pytest.mark.parametrize("experiment", ["front3d_paper", "matterport_paper"])
def test_the_paper_experiments_start_from_imagenet_and_the_official_2d_options(experiment):
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(version_base="1.3", config_dir=str(conf)):
        cfg = compose("train", overrides=[f"experiment={experiment}"]).model.stage2d.model
    assert (cfg.backbone, cfg.pretrained) == ("resnet50", "imagenet")
    assert cfg.align_corners is True and cfg.aspp_pooling_bias is False


def test_bad_images_and_sizes() -> None:
    model = Model2D(image_size=(64, 48), **TINY)
    with pytest.raises(ValueError, match=r"expected shape \(B, 3, 48, 64\), got \(1, 3, 48, 60\)"):
        model(torch.rand(1, 3, 48, 60))
    with pytest.raises(ValueError, match=r"got \(1, 1, 48, 64\)"):
        model(torch.rand(1, 1, 48, 64))
    with pytest.raises(ValueError, match=r"got \(3, 48, 64\)"):
        model(torch.rand(3, 48, 64))
    with pytest.raises(ValueError, match="float"):
        model(torch.zeros(1, 3, 48, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="multiples of 4"):
        Model2D(image_size=(66, 48))


# ------------------------------------------------------------------------------ losses


def _perfect_outputs(batch: dict[str, torch.Tensor], classes: int) -> dict[str, torch.Tensor]:
    onehot = torch.nn.functional.one_hot(batch["semantic2d"], classes).permute(0, 3, 1, 2)
    return {
        "semantic2d": 60.0 * onehot.float(),
        "center2d": batch["center2d"].clone(),
        "offset2d": batch["offset2d"].clone(),
        # Invalid pixels (depth 0) may hold anything.
        "depth": torch.where(batch["depth"] > 0, batch["depth"], 7.0).unsqueeze(1),
        "occupancy2d": 40.0 * (2 * batch["occupancy2d"] - 1),
    }


def test_losses_vanish_for_perfect_predictions_only() -> None:
    batch = _random_batch(2, 9, 11, 4, classes=5)
    loss = Loss2D()
    perfect = loss(_perfect_outputs(batch, 5), batch)
    assert len(perfect) == 7
    for key, value in perfect.items():
        assert value.abs() < 1e-5, (key, value)
    wrong = {
        "semantic2d": lambda x: x.roll(1, dims=1),  # every pixel votes for another class
        "center2d": lambda x: x + 0.2 * torch.randn_like(x),
        "offset2d": lambda x: x + torch.randn_like(x),
        "depth": lambda x: x + 0.3 * torch.randn_like(x),
        "occupancy2d": lambda x: -x,
    }
    for key, spoil in wrong.items():
        outputs = _perfect_outputs(batch, 5)
        outputs[key] = spoil(outputs[key])
        worse = loss(outputs, batch)
        name = f"loss_{key}"
        assert worse[name] > 1e-3, name
        if key == "depth":  # a noisy depth also has wrong gradients and normals
            assert worse["loss_gradient"] > 1e-3 and worse["loss_normal"] > 1e-3


def _sobel_naive(d: list[list[float]], y: int, x: int) -> tuple[float, float]:
    h, w = len(d), len(d[0])

    def at(yy: int, xx: int) -> float:
        return d[min(max(yy, 0), h - 1)][min(max(xx, 0), w - 1)]

    dx = sum(k * (at(y + dy, x + 1) - at(y + dy, x - 1)) for dy, k in ((-1, 1), (0, 2), (1, 1)))
    dy = sum(k * (at(y + 1, x + dx) - at(y - 1, x + dx)) for dx, k in ((-1, 1), (0, 2), (1, 1)))
    return dx, dy


def _naive_losses(out: dict, batch: dict) -> dict[str, float]:
    b, c, h, w = out["semantic2d"].shape
    m = out["occupancy2d"].shape[1]
    sums = {k: [0.0, 0.0] for k in ("sem", "ctr", "off", "dep", "grad", "nrm", "occ")}
    for i in range(b):
        pred_d = out["depth"][i, 0].tolist()
        gt_d = batch["depth"][i].tolist()
        for y in range(h):
            for x in range(w):
                logits = out["semantic2d"][i, :, y, x].tolist()
                lse = math.log(sum(math.exp(v) for v in logits))
                sw = float(batch["semantic_weight2d"][i, y, x])
                sums["sem"][0] += sw * (lse - logits[int(batch["semantic2d"][i, y, x])])
                sums["sem"][1] += sw
                cw = float(batch["center_weight2d"][i, y, x])
                err = float(out["center2d"][i, 0, y, x] - batch["center2d"][i, 0, y, x])
                sums["ctr"][0] += cw * err**2
                sums["ctr"][1] += cw
                ow = float(batch["offset_weight2d"][i, y, x])
                for ch in range(2):
                    err = float(out["offset2d"][i, ch, y, x] - batch["offset2d"][i, ch, y, x])
                    sums["off"][0] += ow * abs(err)
                sums["off"][1] += ow
                # The occupancy mask is summed wherever it is set, over the valid-depth count.
                for z in range(m):
                    mw = float(batch["occupancy2d_weight"][i, z, y, x])
                    p = 1 / (1 + math.exp(-float(out["occupancy2d"][i, z, y, x])))
                    t = float(batch["occupancy2d"][i, z, y, x])
                    sums["occ"][0] += -mw * (t * math.log(p) + (1 - t) * math.log(1 - p))
                if gt_d[y][x] <= 0:
                    continue
                sums["occ"][1] += 1
                sums["dep"][0] += math.log(abs(pred_d[y][x] - gt_d[y][x]) + 0.5) + math.log(2)
                sums["dep"][1] += 1
                window = [(y + a, x + e) for a in (-1, 0, 1) for e in (-1, 0, 1)]
                inside = [(yy, xx) for yy, xx in window if 0 <= yy < h and 0 <= xx < w]
                if any(gt_d[yy][xx] <= 0 for yy, xx in inside):
                    continue
                (px, py), (gx, gy) = _sobel_naive(pred_d, y, x), _sobel_naive(gt_d, y, x)
                sums["grad"][0] += math.log(abs(px - gx) + 0.5) + math.log(abs(py - gy) + 0.5)
                sums["grad"][0] += 2 * math.log(2)
                sums["grad"][1] += 1
                dot = px * gx + py * gy + 1
                cos = dot / math.sqrt((px * px + py * py + 1) * (gx * gx + gy * gy + 1))
                sums["nrm"][0] += abs(1 - cos)
                sums["nrm"][1] += 1
    return {k: s / d for k, (s, d) in sums.items()}


def test_losses_match_a_naive_loop() -> None:
    torch.manual_seed(5)
    b, c, h, w, m = 2, 4, 5, 6, 3
    batch = _random_batch(b, h, w, m, classes=c)
    out = {
        "semantic2d": torch.randn(b, c, h, w),
        "center2d": torch.rand(b, 1, h, w),
        "offset2d": 5 * torch.randn(b, 2, h, w),
        "depth": (batch["depth"] + 0.3 * torch.randn(b, h, w)).unsqueeze(1),
        "occupancy2d": 2 * torch.randn(b, m, h, w),
    }
    got = Loss2D()(out, batch)
    ref = _naive_losses(out, batch)
    expected = {
        "loss_semantic2d": 1.0 * ref["sem"],
        "loss_center2d": 200.0 * ref["ctr"],
        "loss_offset2d": 0.01 * ref["off"],
        "loss_depth": 10.0 * ref["dep"],
        "loss_gradient": 10.0 * ref["grad"],
        "loss_normal": 10.0 * ref["nrm"],
        "loss_occupancy2d": 0.1 * ref["occ"],
    }
    for key, value in expected.items():
        assert got[key].item() == pytest.approx(value, rel=1e-4, abs=1e-6), key


def test_sobel_of_a_plane_is_its_slope() -> None:
    ys, xs = torch.meshgrid(torch.arange(6.0), torch.arange(7.0), indexing="ij")
    dx, dy = depth_gradients((0.5 * xs - 0.25 * ys)[None, None])
    # Sobel gain 8; the replicated border halves the central difference there.
    torch.testing.assert_close(dx[0, 0, :, 1:-1], torch.full((6, 5), 4.0))
    torch.testing.assert_close(dy[0, 0, 1:-1, :], torch.full((4, 7), -2.0))


def test_loss_weights_ignore_and_bad_input() -> None:
    batch = _random_batch(1, 4, 5, 2, classes=3)
    out = _perfect_outputs(batch, 3)
    out["semantic2d"] = torch.randn(1, 3, 4, 5)
    only = Loss2D(center=0, offset=0, depth=0, gradient=0, normal=0, occupancy=0)(out, batch)
    assert set(only) == {"loss_semantic2d"}
    ignored = dict(batch, semantic2d=torch.full((1, 4, 5), 255))
    assert Loss2D()(out, ignored)["loss_semantic2d"] == 0
    with pytest.raises(KeyError, match="'offset_weight2d'"):
        Loss2D()(out, {k: v for k, v in batch.items() if k != "offset_weight2d"})
    with pytest.raises(ValueError, match=r"batch\['depth'\] has shape \(1, 1, 4, 5\)"):
        Loss2D()(out, dict(batch, depth=batch["depth"][:, None]))
    bad = dict(out, occupancy2d=torch.zeros(1, 3, 4, 5))
    with pytest.raises(ValueError, match=r"batch\['occupancy2d'\] has shape \(1, 2, 4, 5\)"):
        Loss2D()(bad, batch)
    with pytest.raises(ValueError, match=">= 0"):
        Loss2D(center=-1.0)


def test_semantic_top_k_is_the_mean_of_the_hardest_weighted_pixels() -> None:
    torch.manual_seed(6)
    b, c, h, w = 2, 4, 5, 6
    batch = _random_batch(b, h, w, 3, classes=c)
    batch["semantic2d"][0, 0, :3] = 255  # ignored pixels never count as hard
    logits = torch.randn(b, c, h, w)
    loss = Loss2D(
        semantic_top_k=0.25, center=0, offset=0, depth=0, gradient=0, normal=0, occupancy=0
    )
    got = loss({"semantic2d": logits}, batch)["loss_semantic2d"].item()
    values = []  # naive: every pixel's weighted CE, sorted, the top quarter averaged
    for i in range(b):
        for y in range(h):
            for x in range(w):
                t = int(batch["semantic2d"][i, y, x])
                if t == 255:
                    values.append(0.0)
                    continue
                ce = -torch.log_softmax(logits[i, :, y, x], 0)[t].item()
                values.append(ce * batch["semantic_weight2d"][i, y, x].item())
    k = int(0.25 * len(values))
    assert got == pytest.approx(sum(sorted(values)[-k:]) / k, rel=1e-5)
    with pytest.raises(ValueError, match="semantic_top_k"):
        Loss2D(semantic_top_k=0.0)


def test_oracle_outputs_reproduce_the_targets_and_have_near_zero_loss() -> None:
    batch = _random_batch(2, 6, 7, 4)
    batch["semantic2d"][0, 0, 0] = 255
    out = oracle_outputs(batch, num_classes=13)
    expected = batch["semantic2d"].masked_fill(batch["semantic2d"] == 255, 0)
    assert torch.equal(out["semantic2d"].argmax(1), expected)
    assert torch.equal(out["occupancy2d"] > 0, batch["occupancy2d"] > 0.5)
    assert torch.equal(out["depth"][:, 0], batch["depth"])
    losses = Loss2D(depth=0, gradient=0, normal=0)(out, batch)
    assert losses["loss_semantic2d"] < 1e-6 and losses["loss_center2d"] == 0
    assert losses["loss_offset2d"] == 0 and losses["loss_occupancy2d"] < 1e-3
    with pytest.raises(ValueError, match="num_classes=4"):
        oracle_outputs(batch, num_classes=4)


def test_a_partial_oracle_replaces_only_the_named_outputs() -> None:
    """oracle2d=[depth,occupancy2d]: geometry from ground truth, semantics from the model."""
    batch = _random_batch(2, 6, 7, 4)
    truth = oracle_outputs(batch, num_classes=13)
    predicted = {k: torch.full_like(v, 0.5) for k, v in truth.items()}
    keys = oracle_keys(["depth", "occupancy2d", "depth"])
    assert keys == ("depth", "occupancy2d")
    mixed = with_ground_truth(predicted, batch, keys, num_classes=13)
    assert torch.equal(mixed["depth"][:, 0], batch["depth"])
    assert torch.equal(mixed["occupancy2d"] > 0, batch["occupancy2d"] > 0.5)
    for kept in ("semantic2d", "center2d", "offset2d"):
        assert mixed[kept] is predicted[kept]
    full = with_ground_truth(None, batch, oracle_keys(True), num_classes=13)
    assert torch.equal(full["semantic2d"], truth["semantic2d"])
    assert oracle_keys(False) == () and oracle_keys(None) == ()
    with pytest.raises(ValueError, match=r"unknown 2D outputs \['depht'\]"):
        oracle_keys(["depht"])
    with pytest.raises(ValueError, match="oracle2d='depth'"):
        oracle_keys("depth")
    with pytest.raises(ValueError, match="replaces only some 2D outputs"):
        with_ground_truth(None, batch, keys, num_classes=13)


def test_scale_depth_error_matches_a_naive_loop_and_keeps_invalid_pixels() -> None:
    """d* + s (d - d*) where the ground truth is valid, the prediction elsewhere."""
    gen = torch.Generator().manual_seed(0)
    predicted = 0.5 + 4 * torch.rand(2, 1, 3, 4, generator=gen)
    target = 0.5 + 4 * torch.rand(2, 3, 4, generator=gen)
    target[0, 1, 2] = target[1, 0, 0] = 0.0  # invalid
    for scale in (0.0, 0.3, 1.0):
        out = scale_depth_error(predicted, target, scale)
        assert out.shape == predicted.shape
        for b, y, x in torch.cartesian_prod(torch.arange(2), torch.arange(3), torch.arange(4)):
            d, t = float(predicted[b, 0, y, x]), float(target[b, y, x])
            expected = d if t == 0 else t + scale * (d - t)
            assert float(out[b, 0, y, x]) == pytest.approx(expected, abs=1e-6)
    assert torch.equal(scale_depth_error(predicted, target, 1.0), predicted)
    valid = target.unsqueeze(1) > 0
    error = (scale_depth_error(predicted, target, 0.3) - target.unsqueeze(1))[valid].abs()
    torch.testing.assert_close(error, 0.3 * (predicted - target.unsqueeze(1))[valid].abs())
    # A bfloat16 prediction (bf16 autocast): float32 out, the exact ground truth at scale 0
    # (as oracle2d=[depth] lifts it), not the ground truth rounded to bfloat16.
    exact = scale_depth_error(predicted.bfloat16(), target, 0.0)
    assert exact.dtype == torch.float32
    assert torch.equal(exact[valid], target.unsqueeze(1)[valid])
    with pytest.raises(ValueError, match=r"in \[0, 1\], got 1.5"):
        scale_depth_error(predicted, target, 1.5)
    with pytest.raises(ValueError, match=r"predicted depth \(2, 1, 3, 4\) does not match"):
        scale_depth_error(predicted, target[:, :2], 0.5)


def _frame_log_ratios(pred: torch.Tensor, gt: torch.Tensor, i: int) -> list[float]:
    """Naive: log(pred / gt) over frame i's valid pixels; pred (B, 1, h, w), gt (B, h, w)."""
    _, h, w = gt.shape
    return [
        math.log(pred[i, 0, y, x].item() / gt[i, y, x].item())
        for y in range(h)
        for x in range(w)
        if gt[i, y, x] > 0
    ]


def test_depth_scale_is_the_squared_mean_log_ratio_per_frame() -> None:
    b, h, w = 2, 4, 5
    batch = _random_batch(b, h, w, 3)
    loss = Loss2D(
        semantic=0, center=0, offset=0, depth=0, gradient=0, normal=0, occupancy=0, depth_scale=3.0
    )
    pred = batch["depth"].unsqueeze(1).clamp_min(0.5) * torch.tensor([1.2, 0.7]).view(2, 1, 1, 1)
    got = loss({"depth": pred}, batch)
    assert set(got) == {"loss_depth_scale"}
    frames = []  # naive: per frame, the mean of log(pred / gt) over the valid pixels, squared
    for i in range(b):
        logs = _frame_log_ratios(pred, batch["depth"], i)
        frames.append((sum(logs) / len(logs)) ** 2)
    assert got["loss_depth_scale"].item() == pytest.approx(3.0 * sum(frames) / b, rel=1e-5)
    # The exact depth costs nothing.
    exact = batch["depth"].unsqueeze(1).clone()
    assert loss({"depth": exact}, batch)["loss_depth_scale"].item() == pytest.approx(0, abs=1e-9)


def test_depth_bias_init_sets_the_start_depth() -> None:
    model = Model2D(image_size=(32, 24), num_planes=4, depth_bias_init=2.6)
    bias = model.depth.heads["depth"][-1].bias
    assert torch.all(bias == 2.6)
    default = Model2D(image_size=(32, 24), num_planes=4).depth.heads["depth"][-1].bias
    assert not torch.allclose(default, torch.full_like(default, 2.6))


def test_depth_log_predicts_the_exponential_of_the_head_and_starts_at_the_bias() -> None:
    torch.manual_seed(0)
    model = Model2D(image_size=(32, 24), num_planes=4, depth_bias_init=2.6, depth_log=True)
    assert torch.allclose(model.depth.heads["depth"][-1].bias, torch.tensor(math.log(2.6)))
    image = torch.rand(2, 3, 24, 32)
    model.eval()
    with torch.no_grad():
        got = model(image)["depth"]
        x = image.contiguous(memory_format=model.layout)
        raw = model.depth(model.backbone((x - model.mean) / model.std), model.output_size)
    assert torch.allclose(got, raw["depth"].clamp(max=6.0).exp())
    assert bool((got > 0).all())
    with pytest.raises(ValueError, match="depth_bias_init"):
        Model2D(image_size=(32, 24), num_planes=4, depth_bias_init=0.0, depth_log=True)


def test_depth_si_is_the_per_frame_variance_of_the_log_ratio_and_ignores_a_frame_scale() -> None:
    b, h, w = 2, 4, 5
    batch = _random_batch(b, h, w, 3)
    zero = dict(semantic=0, center=0, offset=0, depth=0, gradient=0, normal=0, occupancy=0)
    loss = Loss2D(**zero, depth_si=2.0)
    gt = batch["depth"].unsqueeze(1)
    pred = gt.clamp_min(0.5) * (1 + 0.3 * torch.rand(b, 1, h, w))
    got = loss({"depth": pred}, batch)
    assert set(got) == {"loss_depth_si"}
    frames = []  # naive: per frame, mean of squared logs minus the squared mean log
    for i in range(b):
        logs = _frame_log_ratios(pred, batch["depth"], i)
        mean = sum(logs) / len(logs)
        frames.append(sum(v * v for v in logs) / len(logs) - mean * mean)
    assert got["loss_depth_si"].item() == pytest.approx(2.0 * sum(frames) / b, rel=1e-4)
    # One scale per frame costs nothing: the term leaves it free.
    scaled = gt.clamp_min(0.01) * torch.tensor([1.5, 0.6]).view(2, 1, 1, 1)
    assert loss({"depth": scaled}, batch)["loss_depth_si"].item() == pytest.approx(0, abs=1e-6)


def test_depth_global_scale_starts_as_the_identity_and_scales_each_frame_by_its_factor() -> None:
    torch.manual_seed(0)
    kwargs = dict(image_size=(32, 24), num_planes=4, depth_bias_init=2.6)
    plain = Model2D(**kwargs).eval()
    torch.manual_seed(0)
    scaled = Model2D(**kwargs, depth_global_scale=8).eval()
    scaled.load_state_dict(plain.state_dict(), strict=False)
    image = torch.rand(3, 3, 24, 32)
    with torch.no_grad():
        assert torch.equal(scaled(image)["depth"], plain(image)["depth"])  # last layer zero
        nn.init.normal_(scaled.depth_scale[-1].weight)
        got = scaled(image)["depth"]
        x = image.contiguous(memory_format=scaled.layout)
        res5 = scaled.backbone((x - scaled.mean) / scaled.std)[3]
        for i in range(3):  # naive: one factor per frame from that frame's mean res5
            hidden = torch.relu(scaled.depth_scale[2](res5[i].mean(dim=(1, 2))))
            factor = scaled.depth_scale[4](hidden).clamp(-2, 2).exp()
            assert torch.allclose(got[i], plain(image[i : i + 1])["depth"][0] * factor, rtol=1e-5)
    loss = scaled(image)["depth"].mean()
    loss.backward()
    assert scaled.depth_scale[-1].weight.grad.abs().sum() > 0


def test_depth_robust_false_is_the_plain_l1_and_its_gradient_does_not_fade() -> None:
    b, h, w = 2, 4, 5
    batch = _random_batch(b, h, w, 3)
    pred = batch["depth"].unsqueeze(1) + torch.linspace(-2, 2, h * w).view(1, 1, h, w)
    pred.requires_grad_(True)
    kwargs = dict(semantic=0, center=0, offset=0, gradient=0, normal=0, occupancy=0, depth=1.0)
    plain = Loss2D(depth_robust=False, **kwargs)({"depth": pred}, batch)["loss_depth"]
    robust = Loss2D(**kwargs)({"depth": pred}, batch)["loss_depth"]
    errors = [  # naive: |pred - gt| over the valid pixels
        abs(pred[i, 0, y, x].item() - batch["depth"][i, y, x].item())
        for i in range(b)
        for y in range(h)
        for x in range(w)
        if batch["depth"][i, y, x] > 0
    ]
    assert plain.item() == pytest.approx(sum(errors) / len(errors), rel=1e-5)
    logs = [math.log(e + 0.5) + math.log(2.0) for e in errors]
    assert robust.item() == pytest.approx(sum(logs) / len(logs), rel=1e-5)
    # Per pixel, the plain L1's gradient is the same for a 2 m error as for a 0.1 m one; the
    # robust one's falls as 1 / (|e| + 0.5).
    (grad,) = torch.autograd.grad(plain, pred)
    valid = batch["depth"].unsqueeze(1) > 0
    magnitudes = grad.abs()[valid & ((pred - batch["depth"].unsqueeze(1)).abs() > 1e-3)]
    assert torch.allclose(magnitudes, magnitudes[0].expand_as(magnitudes))


def test_depth_robust_false_makes_the_gradient_term_a_plain_l1_of_the_sobel_derivatives() -> None:
    b, h, w = 1, 5, 6
    batch = _random_batch(b, h, w, 3)
    pred = batch["depth"].unsqueeze(1) * 1.3 + 0.2
    kwargs = dict(semantic=0, center=0, offset=0, depth=0, normal=0, occupancy=0, gradient=1.0)
    got = Loss2D(depth_robust=False, **kwargs)({"depth": pred}, batch)["loss_gradient"].item()
    gt = batch["depth"][0]
    sobel = [[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]]

    def at(img, y, x):  # replicate padding
        return img[min(max(y, 0), h - 1), min(max(x, 0), w - 1)].item()

    def derivatives(img, y, x):
        dx = sum(sobel[i][j] * at(img, y + i - 1, x + j - 1) for i in range(3) for j in range(3))
        dy = sum(sobel[j][i] * at(img, y + i - 1, x + j - 1) for i in range(3) for j in range(3))
        return dx, dy

    errors = []  # naive: pixels whose whole 3x3 window has valid depth
    for y in range(h):
        for x in range(w):
            if all(at(gt, y + i, x + j) > 0 for i in (-1, 0, 1) for j in (-1, 0, 1)):
                (px, py), (gx, gy) = derivatives(pred[0, 0], y, x), derivatives(gt, y, x)
                errors.append(abs(px - gx) + abs(py - gy))
    assert errors, "the random batch needs some fully valid 3x3 windows"
    assert got == pytest.approx(sum(errors) / len(errors), rel=1e-4)
