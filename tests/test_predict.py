"""predict.py / eval.py: photos of any kind, bad inputs, and the round trip through the metric.

One fast_dev_run training (tiny synthetic benchmark, ground-truth 2D so that one step of the 3D
stage already reconstructs something to score) gives the checkpoint every test uses.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from PIL import Image

from buol.data.readers import read_frame
from buol.evaluate import evaluate
from buol.geometry import FRONT3D_INTRINSICS, Intrinsics
from buol.pipeline import run
from buol.predict.images import InputError, fit_to_model, load_image, parse_intrinsics
from buol.predict.model import CheckpointError
from buol.predict.run import evaluate_checkpoint, predict

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = [
    "data.synthetic.train=4", "data.synthetic.val=1", "data.synthetic.test=4",
    "data.image_size=[64,48]", "data.grid_size=32", "data.voxel_size=0.24",
    "data.num_planes=25", "data.batch_size=2", "data.num_workers=0", "logger=csv",
    "trainer.enable_progress_bar=false", "model.stage3d.oracle2d=true",
]  # fmt: skip


def config(name: str, tmp: Path, *overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose(name, overrides=[*TINY, f"paths.root_dir={tmp}",
                                        f"paths.output_dir={tmp}/run", *overrides])  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """Folder of a fast_dev_run training (model3d.ckpt, model2d.ckpt, test_metrics.json)."""
    tmp = tmp_path_factory.mktemp("predict")
    run(config("train", tmp, "trainer.fast_dev_run=2"))  # data under paths.root_dir
    return tmp


def files_under(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_round_trip_predict_then_evaluate_gives_the_test_prq(trained, tmp_path):
    """fast_dev_run -> predict.py on its test split -> buol.evaluate on the .npz files = the
    run's test_metrics.json, every metric (Lightning logs float32, so compare in float32)."""
    logged = json.loads((trained / "run" / "test_metrics.json").read_text())
    cfg = config("predict", trained, "input=data",
                 f"ckpt={trained}/run/model3d.ckpt", f"out={tmp_path}/pred")  # fmt: skip
    assert predict(cfg) == []
    assert len(list((tmp_path / "pred").glob("*/*.npz"))) == 4
    assert logged["test/prq"] > 10 and logged["test/tp/wall"] > 0  # something to compare
    root = trained / "data" / "synthetic"
    scored, frames = evaluate(root, "test", tmp_path / "pred", gt="training")
    assert frames == 4
    compared = [k for k in scored if f"test/{k}" in logged]
    assert len(compared) >= 30
    for key in compared:
        assert abs(np.float32(scored[key]) - logged[f"test/{key}"]) <= 1e-6, key
    # eval.py: the same numbers without the files, from the checkpoint alone.
    again = evaluate_checkpoint(config("eval", trained,
                                       f"ckpt_path={trained}/run/model3d.ckpt",
                                       f"out={tmp_path}/eval"))  # fmt: skip
    assert set(logged) - set(again) == {"test/loss"}  # eval.py computes no loss
    for key, value in again.items():
        assert abs(np.float32(value) - logged[key]) <= 1e-6, key
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text()) == again


def _photo(path: Path, mode: str, size=(100, 70)) -> Path:
    rng = np.random.default_rng(0)
    if mode == "I;16":
        Image.fromarray(rng.integers(0, 65535, size[::-1], dtype=np.uint16)).save(path)
    else:
        rgba = rng.integers(0, 255, (size[1], size[0], 4), dtype=np.uint8)
        Image.fromarray(rgba, "RGBA").convert(mode).save(path)
    return path


def test_images_of_any_kind_are_converted(tmp_path):
    grey = load_image(_photo(tmp_path / "grey.png", "L"))
    assert grey.shape == (70, 100, 3) and grey.dtype == np.uint8
    assert np.array_equal(grey[..., 0], grey[..., 2])
    deep = load_image(_photo(tmp_path / "deep.png", "I;16"))
    raw = np.asarray(Image.open(tmp_path / "deep.png"), dtype=np.float64)
    assert np.array_equal(deep[..., 0], np.rint(raw * 255 / 65535).astype(np.uint8))
    Image.fromarray(np.zeros((4, 4, 4), np.uint8), "RGBA").save(tmp_path / "clear.png")
    assert (load_image(tmp_path / "clear.png") == 255).all()  # transparent = white
    assert load_image(_photo(tmp_path / "p.png", "P")).shape == (70, 100, 3)
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(InputError, match="broken.png: cannot read the image"):
        load_image(tmp_path / "broken.png")
    with pytest.raises(InputError, match="missing.jpg: image file not found"):
        load_image(tmp_path / "missing.jpg")


def test_crop_and_resize_rescale_the_camera_by_the_geometry_rule():
    camera = FRONT3D_INTRINSICS.rescale(640, 360)  # a 16:9 photo of the 3D-Front camera
    rgb = np.zeros((360, 640, 3), np.uint8)
    cropped = fit_to_model(rgb, camera, (160, 120), fit="crop")
    assert cropped.crop == (80, 0, 480, 360) and cropped.image.shape == (120, 160, 3)
    expected = Intrinsics(camera.fx, camera.fy, camera.cx - 80, camera.cy, 480, 360)
    assert cropped.camera == expected.rescale(160, 120)
    stretched = fit_to_model(rgb, camera, (160, 120), fit="resize")
    assert stretched.camera == camera.rescale(160, 120)
    # The centre crop of the 320 x 240 3D-Front camera is the camera itself, rescaled.
    same = fit_to_model(np.zeros((240, 320, 3), np.uint8), FRONT3D_INTRINSICS, (160, 120))
    assert same.camera == FRONT3D_INTRINSICS.rescale(160, 120)


def test_intrinsics_options():
    assert parse_intrinsics("front3d", 320, 240) == FRONT3D_INTRINSICS
    k = parse_intrinsics("500, 510, 300.5, 200", 640, 400)
    assert (k.fx, k.fy, k.cx, k.cy, k.width) == (500, 510, 300.5, 200, 640)
    options = "'intrinsics=\"fx,fy,cx,cy\"' .*intrinsics=front3d .*intrinsics=matterport"
    for bad in (None, "", "1,2,3"):
        with pytest.raises(InputError, match=options):
            parse_intrinsics(bad, 640, 480)


def test_a_folder_of_photos_skips_the_bad_ones_and_writes_nothing_for_them(trained, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for mode in ("RGB", "L", "RGBA", "I;16"):
        _photo(photos / f"{mode.replace(';', '')}.png", mode, size=(90, 60))
    (photos / "broken.png").write_bytes(b"not an image")
    out = tmp_path / "out"
    cfg = config("predict", trained, f"ckpt={trained}/run/model3d.ckpt", f"input={photos}",
                 "intrinsics=front3d", f"out={out}", "model.stage3d.oracle2d=false")  # fmt: skip
    failures = predict(cfg)
    assert [Path(f).name for f, _ in failures] == ["broken.png"]
    assert "cannot read the image" in failures[0][1]
    names = files_under(out)
    assert not [n for n in names if n.startswith("broken")]
    for stem in ("RGB", "L", "RGBA", "I16"):
        assert {f"{stem}{s}" for s in (".npz", ".json", ".png", "_semantic.ply",
                                       "_instances.ply")} <= set(names)  # fmt: skip
    record = json.loads((out / "L.json").read_text())
    assert record["crop_left_top_width_height"] == [5, 0, 80, 60]  # 90 x 60 cut to 4:3
    with Image.open(out / "RGB.png") as preview:
        assert preview.width >= 640
    volumes = np.load(out / "RGB.npz")
    assert volumes["semantic"].shape == (32, 32, 32) and volumes["geometry"].dtype == np.float32


def test_bad_inputs_fail_clearly_before_writing(trained, tmp_path):
    photo = _photo(tmp_path / "photo.png", "RGB")
    out = tmp_path / "out"
    common = [f"out={out}", "model.stage3d.oracle2d=false"]
    ckpt = f"ckpt={trained}/run/model3d.ckpt"
    with pytest.raises(InputError, match="no camera intrinsics given; pass 'intrinsics=\"fx,fy"):
        predict(config("predict", trained, ckpt, f"input={photo}", *common))
    with pytest.raises(CheckpointError, match="model2d.ckpt is a 2D-stage checkpoint"):
        predict(config("predict", trained, f"ckpt={trained}/run/model2d.ckpt",
                       f"input={photo}", "intrinsics=front3d", *common))  # fmt: skip
    torch.save({"state_dict": {}}, tmp_path / "other.ckpt")
    with pytest.raises(CheckpointError, match="other.ckpt was not written by buol's Stage3D"):
        predict(config("predict", trained, f"ckpt={tmp_path}/other.ckpt", f"input={photo}",
                       "intrinsics=front3d", *common))  # fmt: skip
    with pytest.raises(CheckpointError, match="trained with grouping='centers2d'"):
        predict(config("predict", trained, ckpt, f"input={photo}", "intrinsics=front3d",
                       "model=bu_3d", *common))  # fmt: skip
    with pytest.raises(CheckpointError, match="oracle2d or depth_error_scale.*input=data"):
        predict(config("predict", trained, ckpt, f"input={photo}", "intrinsics=front3d",
                       f"out={out}"))  # fmt: skip
    with pytest.raises(InputError, match="nope: no such file or folder"):
        predict(config("predict", trained, ckpt, f"input={tmp_path}/nope", *common))
    assert not out.exists() or not files_under(out)


# ------------------------------------------------------------------ a photo = its dataset frame
# A BUOL model whose 2D stage lifts (conftest's ``lifting_2d``) with one 3D step: what it
# predicts depends on the image through every 2D head and the lifting.
LIFTING = ("model=buol", "model.stage3d.oracle2d=false", "data.image_size=[64,48]",
           "data.synthetic.train=48", "data.synthetic.val=2", "data.synthetic.test=8")  # fmt: skip
VOLUMES = ("semantic", "instance", "geometry")


@pytest.fixture(scope="module")
def lifting_buol(lift_root, lifting_2d, tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("lifting_buol")
    run(config("train", tmp, *LIFTING, f"data.root={lift_root}", f"ckpt_2d={lifting_2d}",
               "trainer.fast_dev_run=1"))  # fmt: skip
    return tmp / "run" / "model3d.ckpt"


def _frame_photos(cfg, folder: Path, channels: slice = slice(None)) -> tuple[list[str], str]:
    """The test frames' rgb files copied to ``folder`` (named so that the sorted order is the
    split's), their channels reordered by ``channels``, and the frames' common camera as
    ``intrinsics=`` text (at the rgb size)."""
    from hydra.utils import instantiate

    data = instantiate(cfg.data)
    data.setup("test")
    dataset = data.datasets["test"]
    folder.mkdir()
    cameras = set()
    for index, name in enumerate(dataset.frames):
        scene, frame = name.split("/")
        rgb = np.asarray(Image.open(Path(dataset.root) / scene / f"rgb_{frame}.png"))
        Image.fromarray(np.ascontiguousarray(rgb[..., channels])).save(folder / f"{index}.png")
        k = read_frame(Path(dataset.root), name, "front3d", volumes=False).intrinsics
        cameras.add((k.fx, k.fy, k.cx, k.cy, k.width, k.height))
    assert len(cameras) == 1, cameras
    return list(dataset.frames), ",".join(repr(v) for v in next(iter(cameras))[:4])


def _outputs(folder: Path, name: str) -> dict[str, np.ndarray]:
    """The 3D volumes (G, G, G) and 2D heads (lifting resolution) written for ``name``."""
    with np.load(folder / f"{name}.npz") as volumes, np.load(folder / f"{name}_2d.npz") as heads:
        return {**{k: volumes[k] for k in VOLUMES},
                **{f"2d/{k}": heads[k] for k in heads.files if k != "class_names"}}  # fmt: skip


def test_a_test_frame_predicted_as_a_photo_equals_its_input_data_prediction(
    lift_root, lifting_buol, tmp_path
):
    """The rgb file of each test frame, given as a photo with its camera, is predicted exactly
    as ``input=data`` predicts the frame: the rgb is at the model's size (64 x 48, 4:3) so
    ``fit=crop`` neither cuts nor resamples, both divide the same uint8 values by 255 and
    rescale the same camera, and the batches are the same (batch_size=2, split order); so every
    volume and 2D head is compared bit for bit. Control: the same files in BGR order differ."""
    common = (*LIFTING, f"data.root={lift_root}", f"ckpt={lifting_buol}", "batch_size=2",
              "save_2d=true", "meshes=false", "preview=false")  # fmt: skip
    data_cfg = config("predict", tmp_path, *common, "input=data", f"out={tmp_path}/data")
    assert predict(data_cfg) == []
    names, camera = _frame_photos(data_cfg, tmp_path / "rgb")
    _frame_photos(data_cfg, tmp_path / "bgr", slice(None, None, -1))
    for kind in ("rgb", "bgr"):
        photos = (f"input={tmp_path / kind}", f'intrinsics="{camera}"', f"out={tmp_path}/{kind}_")
        assert predict(config("predict", tmp_path, *common, *photos)) == []
    seen = changed = 0
    for index, name in enumerate(names):
        want = _outputs(tmp_path / "data", name)
        got, bgr = (_outputs(tmp_path / f"{kind}_", str(index)) for kind in ("rgb", "bgr"))
        assert set(got) == set(want) and len(want) > 5
        for key, value in want.items():
            np.testing.assert_array_equal(got[key], value, err_msg=f"{name} {key}")
        assert np.abs(bgr["2d/depth"] - want["2d/depth"]).max() > 0.05, name  # measured >= 0.12 m
        seen += int((want["semantic"] > 0).sum())
        changed += int((bgr["semantic"] != want["semantic"]).sum())
    # Something to compare: measured 1153 labelled voxels (5 of the 8 frames lift; the others
    # predict no room layout), 764 of them with another label from the BGR files.
    assert seen > 500 and changed > 200, (seen, changed)
