"""FrameDataset and BuolDataModule on a tiny dataset written to disk with ``write_frame``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from test_targets import G, H, M, W, box_scene, make_grid

from buol.data.datamodule import BuolDataModule
from buol.data.dataset import FrameDataset, FrameLoadError
from buol.data.readers import write_frame
from buol.data.targets import build_sample

CONF = Path(__file__).resolve().parents[1] / "conf"
SCALE = dict(image_size=(W, H), grid_size=G, voxel_size=7.68 / G, num_planes=M)
K = 32  # instance slots

# Keys, trailing shapes (without the batch) and dtypes of docs/design.md at this scale.
h, w = H // 2, W // 2
CONTRACT = {
    "image": ((3, H, W), torch.float32), "intrinsic": ((3, 3), torch.float32),
    "depth": ((h, w), torch.float32), "semantic2d": ((h, w), torch.int64),
    "semantic_weight2d": ((h, w), torch.float32), "instance2d": ((h, w), torch.int64),
    "center2d": ((1, h, w), torch.float32), "center_weight2d": ((h, w), torch.float32),
    "offset2d": ((2, h, w), torch.float32), "offset_weight2d": ((h, w), torch.float32),
    "occupancy2d": ((M, h, w), torch.float32), "occupancy2d_weight": ((M, h, w), torch.float32),
    "geometry": ((G, G, G), torch.float32), "occupancy3d": ((G, G, G), torch.bool),
    "semantic3d": ((G, G, G), torch.int64), "instance3d": ((G, G, G), torch.int64),
    "weighting3d": ((G, G, G), torch.float32), "offset3d": ((3, G, G, G), torch.float32),
    "offset3d_weight": ((G, G, G), torch.float32), "offset3d_voxel": ((3, G, G, G), torch.float32),
    "center3d": ((G, G, G), torch.float32), "instance_class": ((K,), torch.int64),
    "frustum_mask": ((G, G, G), torch.bool),
}


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """Three box scenes (the box shifted per frame): train 0001, 0002; val 0003; test 0001."""
    root = tmp_path_factory.mktemp("tiny")
    for n in (1, 2, 3):
        frame = box_scene()
        frame.frame = f"scene/{n:04d}"
        frame.rgb[..., 0] = 40 * n
        frame.semantic2d = np.roll(frame.semantic2d, 2 * n, axis=1)
        frame.instance2d = np.roll(frame.instance2d, 2 * n, axis=1)
        write_frame(root, frame)
    (root / "train_list.txt").write_text("scene/0001\nscene/0002\n")
    (root / "val_list.txt").write_text("scene/0003\n")
    (root / "test_list.txt").write_text("scene/0001\n")
    return root


def test_batches_follow_the_design_contract(root):
    dm = BuolDataModule(str(root), batch_size=2, **SCALE)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert set(batch) == set(CONTRACT) | {"frame"}
    for key, (shape, dtype) in CONTRACT.items():
        assert tuple(batch[key].shape) == (2, *shape) and batch[key].dtype == dtype, key
    assert sorted(batch["frame"]) == ["scene/0001", "scene/0002"]
    assert len(dm.val_dataloader().dataset) == 1 and len(dm.test_dataloader().dataset) == 1


def test_sample_equals_build_sample_of_the_written_frame(root):
    dataset = FrameDataset(root, "val", **SCALE)
    sample = dataset[0]
    frame = box_scene()
    frame.rgb[..., 0] = 120
    frame.semantic2d = np.roll(frame.semantic2d, 6, axis=1)
    frame.instance2d = np.roll(frame.instance2d, 6, axis=1)
    frame.frame = "scene/0003"
    expected = build_sample(frame, make_grid())
    for key, value in expected.items():
        if key == "frame":
            assert sample[key] == value
        else:
            torch.testing.assert_close(sample[key], value, msg=key)


def test_2d_stage_samples_are_the_2d_part_of_the_full_sample(root):
    full = FrameDataset(root, "val", **SCALE)[0]
    dm = BuolDataModule(str(root), **SCALE)
    dm.setup("fit")
    dm.volumes = False
    flat = next(iter(dm.val_dataloader()))
    assert "semantic3d" not in flat and "frustum_mask" not in flat
    assert set(flat) < set(full)
    for key in set(flat) - {"frame"}:
        torch.testing.assert_close(flat[key][0], full[key], msg=key)
    dm.volumes = True
    assert "semantic3d" in next(iter(dm.val_dataloader()))


def test_grid_property_and_class_table(root):
    dm = BuolDataModule(str(root), **SCALE)
    grid = dm.grid
    assert (grid.intrinsics.width, grid.intrinsics.height) == (w, h)
    np.testing.assert_allclose(grid.centre, make_grid().centre)
    assert grid.num_planes == M and dm.class_table.stuff == (10, 11)
    assert BuolDataModule(str(root), dataset="matterport", **SCALE).class_table.stuff[-1] == 12


def test_limit_frames_and_target_options(root):
    dm = BuolDataModule(
        str(root), limit_frames={"train": 1}, targets={"instance_rule": "dahnert"}, **SCALE
    )
    dm.setup("fit")
    assert dm.datasets["train"].frames == ["scene/0001"] and len(dm.datasets["val"]) == 1
    assert dm.datasets["train"].targets.instance_rule == "dahnert"
    with pytest.raises(TypeError, match="unexpected keyword"):
        BuolDataModule(str(root), targets={"sigma": 3})
    with pytest.raises(ValueError, match="unknown splits"):
        BuolDataModule(str(root), limit_frames={"training": 1})


def test_missing_file_names_frame_and_file(root, tmp_path):
    for item in root.iterdir():
        (tmp_path / item.name).symlink_to(item)
    (tmp_path / "train_list.txt").write_text("scene/0001\nscene/0009\n")
    dataset = FrameDataset(tmp_path, "train", **SCALE)
    with pytest.raises(FrameLoadError, match=r"frame scene/0009 .*rgb_0009\.png"):
        dataset[1]


def test_voxel_size_must_match_dataset_json(root, tmp_path):
    (tmp_path / "train_list.txt").write_text("scene/0001\n")
    (tmp_path / "dataset.json").write_text('{"voxel_size": 0.03}')
    with pytest.raises(ValueError, match=r"dataset\.json: voxel_size 0\.03"):
        FrameDataset(tmp_path, "train", **SCALE)


def test_prepare_data_generates_the_synthetic_benchmark(tmp_path):
    plain = BuolDataModule(str(tmp_path / "plain"), **SCALE)
    plain.prepare_data()
    assert not (tmp_path / "plain").exists()
    params = dict(train=2, val=1, test=1, image_size=(W, H), grid_size=G, voxel_size=7.68 / G,
                  default_root=str(tmp_path / "syn"))  # only the default root is generated
    dm = BuolDataModule(str(tmp_path / "syn"), synthetic=params, batch_size=2, **SCALE)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (2, 3, H, W) and len(dm.datasets["val"]) == 1
    assert (batch["instance_class"][:, 1] > 0).all()  # every generated frame shows a thing
    assert batch["offset3d_weight"].sum() > 0 and 0 < batch["occupancy2d"].mean() < 1


def test_workers_load_batches(root):
    dm = BuolDataModule(str(root), batch_size=1, num_workers=1, **SCALE)
    loader = dm.test_dataloader()
    assert loader.persistent_workers
    batch = next(iter(loader))
    assert batch["frame"] == ["scene/0001"] and batch["instance_class"][0, 1] == 3


@pytest.mark.parametrize("name", ["synthetic", "front3d", "matterport"])
def test_hydra_configs_instantiate(name, root):
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=[f"data={name}", f"data.root={root}"])
    dm = instantiate(cfg.data)
    assert isinstance(dm, BuolDataModule) and dm.root == root
    paper = name != "synthetic"
    assert dm.image_size == ((320, 240) if paper else (160, 120))
    grid = dm.grid
    assert grid.grid_size == (256 if paper else 64) and grid.num_planes == (100 if paper else 50)
    assert (grid.intrinsics.width, grid.intrinsics.height) == ((160, 120) if paper else (80, 60))
    assert (dm.synthetic is not None) == (name == "synthetic")
