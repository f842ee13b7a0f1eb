"""End to end: every variant x valid assignment through both stages with fast_dev_run.

The synthetic benchmark is generated once per session at a tiny scale (64 x 48 images, 32^3
voxels); each run trains one batch of the 2D stage, one of the 3D stage, validates and tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from buol.lit.variants import check_variant, declared_variants
from buol.pipeline import run

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = [
    "data.synthetic.train=6",
    "data.synthetic.val=2",
    "data.synthetic.test=2",
    "data.image_size=[64,48]",
    "data.grid_size=32",
    "data.voxel_size=0.24",
    "data.num_planes=25",
    "data.batch_size=2",
    "data.num_workers=0",
    "logger=csv",
    "trainer.enable_progress_bar=false",
]


def tiny_config(tmp: Path, data_root: Path, *overrides: str) -> DictConfig:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose(
            "train",
            overrides=[
                *TINY,
                f"paths.root_dir={tmp}",
                f"paths.output_dir={tmp}/run",
                f"data.root={data_root}",
                f"data.synthetic.default_root={data_root}",  # generated on first use
                *overrides,
            ],
        )


def assert_3d_stage_learned(folder: Path) -> None:
    """The run's 3D model got gradients: Adam's first moment is non-zero somewhere. (A tiny BUOL
    run on a one-step 2D model lifts no voxel, so its 3D stage trains nothing: comparisons of
    such runs' weights would hold whatever the code did.)"""
    last = torch.load(
        folder / "checkpoints_3d" / "last.ckpt", map_location="cpu", weights_only=False
    )
    moments = [s["exp_avg"] for s in last["optimizer_states"][0]["state"].values()]
    assert moments and any(bool(m.abs().max() > 0) for m in moments), f"{folder}: no 3D gradient"


@pytest.fixture(scope="session")
def data_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("synthetic") / "tiny"


# What conf/model/*.yaml declare: a new variant file is tested without editing this list.
COMBINATIONS = [(m, a) for m, assignments in declared_variants([CONF]).items() for a in assignments]


@pytest.mark.parametrize(("model", "assignment"), COMBINATIONS)
def test_every_variant_runs_both_stages(tmp_path, data_root, model, assignment, capsys, request):
    """BUOL's 3D stage on a one-step 2D model lifts nothing (its room bound needs a predicted
    layout), so its row starts from conftest's ``lifting_2d`` and must predict segments."""
    from prq_checks import assert_consistent_metrics, predicted_segments

    lifting = [f"ckpt_2d={request.getfixturevalue('lifting_2d')}"] if model == "buol" else []
    cfg = tiny_config(
        tmp_path,
        data_root,
        f"model={model}",
        f"assignment={assignment}",
        "trainer.fast_dev_run=true",
        *lifting,
    )
    run(cfg)
    metrics = json.loads((tmp_path / "run" / "test_metrics.json").read_text())
    assert_consistent_metrics(metrics)
    assert not lifting or predicted_segments(metrics) > 0, metrics
    assert (tmp_path / "run" / "test_table.md").read_text().startswith("| PRQ")
    # The end of the run says what the user got and what to run next.
    printed = capsys.readouterr().out
    preview = tmp_path / "run" / "test_preview.png"
    assert preview.stat().st_size > 0 and f"preview: {preview}" in printed
    assert f"next: python predict.py ckpt_path={tmp_path / 'run' / 'model3d.ckpt'}" in printed
    # A fast_dev_run cannot be resumed: no resumable checkpoints (tens of MB each) are written.
    assert not list((tmp_path / "run").glob("checkpoints_*"))


def test_impossible_combination_fails_at_start_naming_the_valid_ones(tmp_path, data_root):
    cfg = tiny_config(tmp_path, data_root, "model=bu", "assignment=random")
    with pytest.raises(ValueError, match="model=bu cannot be combined with assignment=random"):
        run(cfg)
    cfg = tiny_config(tmp_path, data_root, "model=td_pd", "assignment=semantic")
    with pytest.raises(ValueError, match=r"model=td_pd assignment=random\|category"):
        check_variant(cfg.model)


def _train_2d(tmp: Path, data_root: Path, *overrides: str) -> Path:
    cfg = tiny_config(tmp, data_root, "stage=2d", "trainer.fast_dev_run=true", *overrides)
    run(cfg)
    return tmp / "run" / "model2d.ckpt"


def test_2d_checkpoint_of_another_configuration_is_rejected(tmp_path, data_root):
    ckpt = _train_2d(tmp_path / "a", data_root, "data.num_planes=20")
    cfg = tiny_config(tmp_path / "b", data_root, f"ckpt_2d={ckpt}", "trainer.fast_dev_run=true")
    # Hydra wraps constructor errors; the message still names the checkpoint and the mismatch.
    expected = r"model2d.ckpt is incompatible with this run: num_planes=20 \(this run expects 25\)"
    with pytest.raises(Exception, match=expected):
        run(cfg)


def test_missing_2d_checkpoint_is_a_clear_error(tmp_path, data_root):
    cfg = tiny_config(tmp_path, data_root, f"ckpt_2d={tmp_path}/nope.ckpt")
    with pytest.raises(FileNotFoundError, match="nope.ckpt does not exist"):
        run(cfg)


def test_nan_loss_stops_with_the_loss_named():
    from buol.lit.common import total_loss

    losses = {"loss_depth": torch.tensor(1.0), "loss_occupancy2d": torch.tensor(float("nan"))}
    with pytest.raises(FloatingPointError, match="loss_occupancy2d=nan"):
        total_loss(losses)
    assert total_loss({"a": torch.tensor(1.0), "b": torch.tensor(2.0)}).item() == 3.0


def test_2d_stage_is_reused_from_the_cache(tmp_path, data_root):
    """Two runs with the same 2D config: the second finds the cached 2D checkpoint."""
    common = [
        "trainer.limit_train_batches=1",
        "trainer.limit_val_batches=1",
        "trainer.limit_test_batches=1",
        "budget.stage2d.max_epochs=1",
        "budget.stage3d.max_epochs=1",
    ]
    first = tiny_config(
        tmp_path / "one", data_root, "stage=2d", *common, f"paths.cache_dir={tmp_path}/cache"
    )
    run(first)
    cached = list((tmp_path / "cache" / "stage2d").glob("*/model2d.ckpt"))
    assert len(cached) == 1
    mtime = cached[0].stat().st_mtime_ns
    second = tiny_config(
        tmp_path / "two", data_root, "stage=2d", *common, f"paths.cache_dir={tmp_path}/cache"
    )
    run(second)
    assert cached[0].stat().st_mtime_ns == mtime  # reused, not retrained
    assert not (tmp_path / "two" / "run" / "checkpoints_2d").exists()
    # Each run folder links the cached model instead of holding a second 50 MB copy.
    for run_dir in (tmp_path / "one" / "run", tmp_path / "two" / "run"):
        assert (run_dir / "model2d.ckpt").samefile(cached[0])


def test_ckpt_path_resumes_the_2d_stage(tmp_path, data_root):
    """last.ckpt keeps the optimizer state and resumes; model2d.ckpt (the frozen model) is
    weights only."""
    common = ["stage=2d", "cache_2d=false", "trainer.limit_train_batches=1",
              "trainer.limit_val_batches=1"]  # fmt: skip
    run(tiny_config(tmp_path / "one", data_root, *common, "budget.stage2d.max_epochs=1"))
    last = tmp_path / "one" / "run" / "checkpoints_2d" / "last.ckpt"
    ckpt = torch.load(last, map_location="cpu", weights_only=True)  # as Lightning resumes
    assert ckpt["global_step"] == 1 and ckpt["optimizer_states"]
    final = torch.load(
        tmp_path / "one" / "run" / "model2d.ckpt", map_location="cpu", weights_only=False
    )
    assert (
        "optimizer_states" not in final and final["state_dict"].keys() == ckpt["state_dict"].keys()
    )

    resumed = tiny_config(
        tmp_path / "two", data_root, *common, "budget.stage2d.max_epochs=2", f"ckpt_path={last}"
    )
    run(resumed)
    after = torch.load(tmp_path / "two" / "run" / "model2d.ckpt", weights_only=False)
    assert after["global_step"] == 2 and after["epoch"] == 2  # one more epoch, not two
    # One resumable file per stage, not another 155 MB copy per epoch.
    assert [p.name for p in (tmp_path / "two/run/checkpoints_2d").iterdir()] == ["last.ckpt"]


def test_oracle_2d_runs_the_3d_stage_on_ground_truth_2d(tmp_path, data_root):
    cfg = tiny_config(
        tmp_path, data_root, "model.stage3d.oracle2d=true", "trainer.fast_dev_run=true"
    )
    run(cfg)
    metrics = json.loads((tmp_path / "run" / "test_metrics.json").read_text())
    assert 0.0 <= metrics["test/prq"] <= 100.0


def test_ckpt_path_resumes_the_3d_stage(tmp_path, data_root):
    # The 3D budget's own limits (conf/train.yaml) win over trainer.* for that stage.
    common = ["cache_2d=false", "trainer.limit_train_batches=1", "trainer.limit_val_batches=1",
              "budget.stage3d.limit_train_batches=1", "budget.stage3d.limit_test_batches=1",
              "trainer.limit_test_batches=1", "budget.stage2d.max_epochs=1"]  # fmt: skip
    run(tiny_config(tmp_path / "one", data_root, *common, "budget.stage3d.max_epochs=1"))
    first = tmp_path / "one" / "run"
    resumed = tiny_config(
        tmp_path / "two", data_root, *common, "budget.stage3d.max_epochs=2",
        f"ckpt_path={first / 'checkpoints_3d' / 'last.ckpt'}",
    )  # fmt: skip
    run(resumed)
    second = tmp_path / "two" / "run"
    assert not (second / "model2d.ckpt").exists()  # the 3D checkpoint holds the 2D model
    last = torch.load(second / "checkpoints_3d/last.ckpt", weights_only=True)
    assert last["global_step"] == 2 and last["epoch"] == 2
    assert (second / "test_metrics.json").is_file()

    other = tiny_config(
        tmp_path / "three", data_root, *common, "data.num_planes=20",
        f"ckpt_path={first / 'checkpoints_3d' / 'last.ckpt'}",
    )  # fmt: skip
    with pytest.raises(Exception, match=r"Stage3D checkpoint is incompatible.*num_planes=25"):
        run(other)


def test_depth_error_scale_0_lifts_the_ground_truth_depth_and_1_the_model(tmp_path, data_root):
    """model.stage3d.depth_error_scale=0 trains the 3D stage of oracle2d=[depth] bit for bit (one
    cached 2D model; BU, whose lifting reads no depth where the ground truth is invalid); 0.5
    trains another."""
    common = ["model=bu", "trainer.limit_val_batches=1", "budget.stage2d.max_epochs=1",
              "trainer.limit_train_batches=1", "budget.stage3d.max_epochs=1",
              "budget.stage3d.limit_train_batches=2", "budget.stage3d.limit_test_batches=1",
              f"paths.cache_dir={tmp_path}/cache"]  # fmt: skip
    arms = {"oracle": "model.stage3d.oracle2d=[depth]", "zero": "model.stage3d.depth_error_scale=0",
            "half": "model.stage3d.depth_error_scale=0.5"}  # fmt: skip
    weights = {}
    for name, override in arms.items():
        run(tiny_config(tmp_path / name, data_root, *common, override))
        assert_3d_stage_learned(tmp_path / name / "run")
        state = torch.load(tmp_path / name / "run" / "model3d.ckpt", weights_only=False)
        weights[name] = {k: v for k, v in state["state_dict"].items() if k.startswith("model.")}
    assert weights["oracle"].keys() == weights["zero"].keys()
    for key, value in weights["oracle"].items():
        assert torch.equal(value, weights["zero"][key]), key
    assert any(not torch.equal(v, weights["half"][k]) for k, v in weights["oracle"].items())
