"""``train.py init_3d=PATH``: the 3D stage starts from a released BUOL file (as the official
Matterport3D model starts from the 3D-Front one, 2D frozen).

The released file is random weights of the paper structure at small widths exported in the
official layout; the data is the synthetic benchmark at a tiny size (``test_pipeline.TINY``).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from test_predict_2d import SMALL_WIDTHS

from buol.official.build import build_stage3d
from buol.official.init import init_path
from buol.official.reader import OfficialWeightsError, official_table, to_official
from buol.pipeline import run

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = [
    "data=synthetic", "data.synthetic.train=4", "data.synthetic.val=2", "data.synthetic.test=2",
    "data.image_size=[64,48]", "data.grid_size=32", "data.voxel_size=0.24",
    "data.num_planes=25", "data.batch_size=2", "data.num_workers=0", "logger=csv",
    "trainer.enable_progress_bar=false", "trainer.fast_dev_run=true", "print_config=false",
    "budget.stage3d.batch_size=2",
]  # fmt: skip


def config(tmp: Path, data_root: Path, *overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("train", overrides=[
            "experiment=front3d_paper", *TINY, *SMALL_WIDTHS, f"paths.root_dir={tmp}",
            f"paths.output_dir={tmp}/run", f"data.root={data_root}",
            f"data.synthetic.default_root={data_root}", *overrides])  # fmt: skip


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    """(data root, the original state, its released file)."""
    tmp = tmp_path_factory.mktemp("init3d")
    torch.manual_seed(3)
    module = build_stage3d(config(tmp, tmp / "data"))
    with torch.no_grad():
        for t in module.state_dict().values():
            if t.is_floating_point() and t.dim() == 1:  # norms: not the fresh ones and zeros
                t.uniform_(0.5, 1.5)
    state = {k: v.clone() for k, v in module.state_dict().items()}
    path = tmp / "front3d.pth"
    torch.save({"start_iter": 1, "state_dict": to_official(state, official_table())}, path)
    return tmp / "data", state, path


def test_init_3d_freezes_the_files_2d_model_and_starts_3d_from_its_weights(released, tmp_path):
    data_root, state, path = released
    run(config(tmp_path, data_root, f"init_3d={path}"))
    folder = tmp_path / "run"
    assert not (folder / "model2d.ckpt").exists()  # no 2D stage ran, none was cached
    saved = torch.load(folder / "model3d.ckpt", weights_only=True)
    trained = saved["state_dict"]
    assert saved["global_step"] == 1 and trained.keys() == state.keys()  # one 3D step ran
    for key in (k for k in state if k.startswith("model2d.")):
        assert torch.equal(trained[key], state[key]), key  # frozen: the file's, bit for bit
    # One Adam step of lr 5e-4 moves a weight by at most ~5e-4 (here none: the random 2D
    # model lifts nothing, as in test_pipeline): the 3D network started from the file, where
    # a fresh initialisation differs by ~0.1.
    three = [k for k in state if k.startswith("model.") and state[k].is_floating_point()]
    assert len(three) > 100
    assert max(float((trained[k] - state[k]).abs().max()) for k in three) < 2e-3


def test_a_misshaped_released_key_stops_before_training_and_names_it(released, tmp_path):
    data_root, _, path = released
    broken = torch.load(path, weights_only=True)
    key = "bu3d.geometry.classifier.occupancy3d.1.kernel"
    assert key in broken["state_dict"]
    broken["state_dict"][key] = torch.zeros(3, 3)
    bad = tmp_path / "bad.pth"
    torch.save(broken, bad)
    with pytest.raises(
        OfficialWeightsError, match=rf"init_3d={bad}: key '{key}' has shape \(3, 3\)"
    ):
        run(config(tmp_path, data_root, f"init_3d={bad}"))
    assert not (tmp_path / "run" / "model3d.ckpt").exists()
    assert not (tmp_path / "run" / "checkpoints_3d").exists()


def test_init_3d_with_a_2d_stage_or_2d_checkpoint_is_refused(released, tmp_path):
    data_root, _, path = released
    with pytest.raises(ValueError, match="holds the frozen 2D model"):
        run(config(tmp_path, data_root, f"init_3d={path}", "stage=2d"))
    cfg = config(tmp_path, data_root, f"init_3d={path}", "ckpt_2d=model2d.ckpt")
    with pytest.raises(ValueError, match="drop stage=2d / ckpt_2d"):
        init_path(cfg)
    assert init_path(config(tmp_path, data_root, f"init_3d={path}")) == str(path)
    assert init_path(config(tmp_path, data_root, f"init_3d={path}", "ckpt_path=x")) is None
