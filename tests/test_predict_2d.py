"""The released layout end to end: a random paper-structure model exported as ``front3d.pth``,
read back by ``predict.py``'s loader, equal at every stage; ``save_2d=true``; ``fit=official``.

The structure is the paper's (ResNet-50 2D network, the official 3D network) at smaller widths
and a 64^3 grid, so that two shared CPU cores run it in seconds; the layout at paper scale is
``tests/test_official.py``'s.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from buol.geometry import FRONT3D_INTRINSICS
from buol.official.__main__ import main as official_main
from buol.official.build import build_stage3d, compose_experiment
from buol.official.reader import OfficialWeightsError, official_table, to_official
from buol.predict.images import fit_to_model
from buol.predict.model import load_stage3d
from buol.predict.outputs2d import CLASS_NAMES
from buol.predict.run import predict, resolve_precision

# The paper structure at small widths (also test_official_init's).
SMALL_WIDTHS = [
    "model.stage2d.model.pretrained=null",
    "model.stage2d.model.semantic_aspp=16", "model.stage2d.model.semantic_project=[8,8,8]",
    "model.stage2d.model.semantic_decoder=16", "model.stage2d.model.semantic_head=16",
    "model.stage2d.model.instance_aspp=16", "model.stage2d.model.instance_project=[8,8,8]",
    "model.stage2d.model.instance_decoder=16", "model.stage2d.model.instance_head=8",
    "model.stage2d.model.depth_decoder=[64,32,16,16,8]", "model.stage2d.model.depth_mff=4",
    "model.stage2d.model.depth_head=8",
    "model.stage3d.model.stem_channels=8", "model.stage3d.model.encoder_channels=[8,8,16,16]",
    "model.stage3d.model.decoder_channels=[16,8,8]", "model.stage3d.model.skip_channels=[8,8,8]",
]  # fmt: skip
SMALL = [
    "data.image_size=[160,120]", "data.grid_size=64", "data.voxel_size=0.12",
    "data.num_planes=20", *SMALL_WIDTHS,
    "meshes=false", "preview=false", "batch_size=1",
    # The random 2D semantic logits are the same at every pixel (one class wins everywhere),
    # so a thing class leaves no room layout; lifting to the frustum still lifts something.
    "+model.stage3d.lifting.far_bound=frustum",
]  # fmt: skip


def randomise(module: torch.nn.Module) -> None:
    """Random norm weights, biases and statistics, so that a swapped tensor shows."""
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, t in module.state_dict().items():
            if t.is_floating_point() and (t.dim() == 1 or name.endswith("bias")):
                noise = torch.rand(t.shape, generator=gen) * 0.5
                t.copy_(noise + 0.75 if name.endswith(("weight", "running_var")) else noise - 0.25)


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    """(cfg, original Stage3D, path of its weights in the released layout, wrapped as main.py
    saves them)."""
    tmp = tmp_path_factory.mktemp("official")
    cfg = compose_experiment("front3d", [*SMALL, f"out={tmp}/pred", f"paths.output_dir={tmp}"])
    torch.manual_seed(0)
    module = build_stage3d(cfg)
    randomise(module)
    heads = module.model.heads.geometry.predict  # occupied, on the surface: a panoptic result
    with torch.no_grad():
        heads.occupancy3d.weight.abs_()
        heads.geometry.weight.mul_(0.01)
        module.model2d.depth.heads["depth"][-1].bias.fill_(3.0)  # metres: in the frustum
        module.model2d.depth.heads["occupancy2d"][-1].bias.fill_(2.0)  # occupied planes
        module.model2d.semantic.heads["semantic2d"][-1].bias[3] += 2.0  # 2D: thing 3 wins
        module.model2d.instance.heads["center2d"][-1].bias += 0.5  # above threshold 0.1
        semantic3d = module.model.heads.semantic.predict.semantic3d.weight
        semantic3d[[3, 11]] = semantic3d[[11, 3]].clone()  # 3D: thing 3 where floor won
    path = tmp / "front3d.pth"
    state = to_official(module.state_dict(), official_table())
    torch.save({"start_iter": 40000, "state_dict": state, "optimizer": {}}, path)
    return cfg, module.eval(), path


def stages(module, image: torch.Tensor, intrinsic: torch.Tensor) -> dict:
    """Every stage of the inference chain (``buol.predict.model.infer``), flattened."""
    with torch.no_grad():
        out2d = module.outputs2d(image, None)
        pan2d = module._panoptic2d(out2d)
        lifted = module.lifting(depth=out2d["depth"], intrinsic=intrinsic,
                                semantic2d=out2d["semantic2d"],
                                occupancy2d=out2d.get("occupancy2d"))  # fmt: skip
        out3d = module.model(lifted)
        outputs = {"out2d": out2d, "pan2d": pan2d, "lifted": lifted, "out3d": out3d}
        frames = module.predict_panoptic({"image": image, "intrinsic": intrinsic}, outputs)
    flat = {f"2d/{k}": v for k, v in out2d.items()}
    flat |= {f"lifted/{k}": v for k, v in lifted.items() if torch.is_tensor(v)}
    flat |= {f"3d/{k}": v for k, v in out3d.items()}
    flat |= {f"panoptic/{k}": v for k, v in frames[0].items()}
    return flat


def inputs(cfg) -> tuple[torch.Tensor, torch.Tensor]:
    image = torch.rand(1, 3, 120, 160, generator=torch.Generator().manual_seed(2))
    k = torch.from_numpy(FRONT3D_INTRINSICS.rescale(80, 60).matrix()).float()[None]
    return image, k


def test_every_stage_of_the_round_trip_is_equal_and_a_swap_is_not(released):
    cfg, original, path = released
    image, k = inputs(cfg)
    want = stages(original, image, k)
    assert {"3d/geometry", "lifted/mask", "panoptic/instance"} <= want.keys()
    converted = path.with_name("front3d.ckpt")  # python -m buol.official convert, too
    assert official_main(["convert", str(path), "--dataset", "front3d", "--out", str(converted),
                          *SMALL]) == 0  # fmt: skip
    for source in (path, converted):
        module = load_stage3d(source, cfg)
        assert module.official_weights and not module.training
        got = stages(module, image, k)
        assert want.keys() == got.keys()
        for key, value in want.items():
            assert torch.equal(got[key], value), (source.name, key)
    # Something to compare: thing instances grouped by the 2D centres, and stuff.
    semantic, instance = want["panoptic/semantic"], want["panoptic/instance"]
    assert int(instance.max()) > 10 and int((semantic == 3).sum()) > 1000
    assert int((semantic > 9).sum()) > 100 and bool((instance[semantic > 9] == 0).all())
    # Control: two same-shaped released 3D kernels swapped change the 3D heads.
    state = torch.load(path, weights_only=True)["state_dict"]
    a, b = "bu3d.geometry.project.1.0.kernel", "bu3d.geometry.project.2.0.kernel"
    assert state[a].shape == state[b].shape
    state[a], state[b] = state[b], state[a]
    swapped = path.with_name("swapped.pth")
    torch.save(state, swapped)
    wrong = stages(load_stage3d(swapped, cfg), image, k)
    assert torch.equal(wrong["2d/depth"], want["2d/depth"])
    assert not torch.equal(wrong["3d/geometry"], want["3d/geometry"])


def test_predict_from_the_released_file_writes_the_2d_heads_as_the_model_computes_them(
    released, tmp_path
):
    cfg, original, path = released
    photo = tmp_path / "room.png"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (90, 200, 3), dtype=np.uint8)).save(photo)
    run = cfg.copy()
    run.input, run.ckpt_path, run.intrinsics, run.save_2d = str(photo), str(path), "front3d", True
    run.out = str(tmp_path / "pred")
    assert predict(run) == []
    saved = np.load(tmp_path / "pred" / "room_2d.npz")
    meta = json.loads((tmp_path / "pred" / "room.json").read_text())
    assert meta["fit"] == "official"  # released weights: demo.py's pre-processing by default
    rgb = np.asarray(Image.open(photo).convert("RGB"))
    camera = FRONT3D_INTRINSICS.rescale(200, 90)
    prepared = fit_to_model(rgb, camera, (160, 120), fit="official")
    assert np.array_equal(prepared.image, np.asarray(Image.fromarray(rgb).resize((160, 120))))
    image = torch.from_numpy(prepared.image).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        out2d = original.model2d(image)
    expect = {"depth": out2d["depth"][0, 0], "center": out2d["center2d"][0, 0],
              "offset": out2d["offset2d"][0], "occupancy_logits": out2d["occupancy2d"][0],
              "semantic_logits": out2d["semantic2d"][0]}  # fmt: skip
    for key, value in expect.items():
        assert saved[key].dtype == np.float32 and saved[key].shape == tuple(value.shape), key
        np.testing.assert_allclose(saved[key], value.numpy(), rtol=1e-5, atol=1e-5, err_msg=key)
    assert saved["offset"].shape == (2, 60, 80) and saved["occupancy_logits"].shape[0] == 20
    assert np.array_equal(saved["semantic"], saved["semantic_logits"].argmax(0))
    assert list(saved["class_names"]) == list(CLASS_NAMES) and CLASS_NAMES[10] == "wall"


def test_fit_official_is_pil_default_resize_and_differs_from_bilinear():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (240, 300, 3), dtype=np.uint8)
    camera = FRONT3D_INTRINSICS.rescale(300, 240)
    official = fit_to_model(rgb, camera, (320, 240), fit="official")
    resized = fit_to_model(rgb, camera, (320, 240), fit="resize")
    assert np.array_equal(official.image, np.asarray(Image.fromarray(rgb).resize((320, 240))))
    assert not np.array_equal(official.image, resized.image)
    assert official.camera == resized.camera and official.crop == (0, 0, 300, 240)


def test_released_weights_run_in_float32_unless_a_precision_is_given(released):
    """The official network computes in float32: with released (or converted) weights the
    machine's default precision (bf16-mixed on a CPU with native bfloat16) becomes 32-true;
    an explicit trainer.precision is kept, and buol's own checkpoints keep the default."""
    cfg, original, _ = released
    official, own = SimpleNamespace(official_weights=True), SimpleNamespace()
    assert resolve_precision(cfg, official) == "32-true"
    assert resolve_precision(cfg, own) == str(cfg.trainer.precision)
    explicit = cfg.copy()
    explicit.trainer.precision = "bf16-mixed"
    assert resolve_precision(explicit, official) == "bf16-mixed"


def test_predict_refuses_a_released_file_missing_a_3d_key_and_writes_nothing(released, tmp_path):
    cfg, _, path = released
    contents = torch.load(path, weights_only=True)
    key = "bu3d.semantic.classifier.semantic3d.1.kernel"
    del contents["state_dict"][key]
    broken = tmp_path / "front3d.pth"
    torch.save(contents, broken)
    photo = tmp_path / "room.png"
    Image.fromarray(np.zeros((120, 160, 3), dtype=np.uint8)).save(photo)
    run = cfg.copy()
    run.input, run.ckpt_path, run.intrinsics = str(photo), str(broken), "front3d"
    run.out = str(tmp_path / "pred")
    with pytest.raises(OfficialWeightsError) as err:
        predict(run)
    text = str(err.value)
    assert f"ckpt_path={broken}: missing key '{key}'" in text and "\n" not in text
    assert "experiment=front3d_paper" in text  # the hint
    assert not (tmp_path / "pred").exists()
