"""Every shipped config composes and its components instantiate (no data, no training)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from buol.lit.variants import declared_variants

CONF = Path(__file__).resolve().parents[1] / "conf"
ABLATION_CONF = Path(__file__).resolve().parents[1] / "ablations" / "conf"


def _compose(*overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("train", overrides=["paths.output_dir=/tmp/buol-cfg", *overrides])


@pytest.mark.parametrize("model", sorted(declared_variants([CONF])))
def test_variant_components_instantiate(model):
    cfg = _compose(f"model={model}")
    stage3d = cfg.model.stage3d
    lifting = instantiate(stage3d.lifting)
    net = instantiate(stage3d.model)
    instantiate(stage3d.loss)
    instantiate(stage3d.metric)()
    assert lifting.grid_kwargs["grid_size"] == cfg.data.grid_size == 64
    assert lifting.assignment == cfg.model.assignments[0]  # the declared default
    assert (stage3d.grouping == "centers3d") == ("center3d" in net.empty)


def test_paper_experiment_sets_the_paper_scale():
    cfg = _compose("experiment=front3d_paper", "data.root=/nonexistent")
    assert cfg.data.grid_size == 256 and list(cfg.data.image_size) == [320, 240]
    assert cfg.model.stage2d.model.backbone == "resnet50"
    # The CPU default starts the depth head at 2.6 m; the paper scale keeps PyTorch's init.
    assert cfg.model.stage2d.model.depth_bias_init is None
    assert _compose("data.root=/nonexistent").model.stage2d.model.depth_bias_init == 2.6
    assert cfg.budget.stage2d.max_steps == 50000 and cfg.budget.stage2d.batch_size == 32
    assert list(cfg.model.stage3d.scheduler.milestones) == [32000, 38000]
    model2d = instantiate(cfg.model.stage2d.model, pretrained=None)  # tests never download
    assert model2d.output_size == (120, 160)
    # Iteration schedules: validation every 5000 global steps, not inherited epoch counting.
    for stage in ("stage2d", "stage3d"):
        budget = OmegaConf.to_container(cfg.budget[stage])
        budget.pop("batch_size")
        trainer = instantiate(cfg.trainer, **budget, logger=False, enable_checkpointing=False)
        assert trainer.check_val_every_n_epoch is None and trainer.val_check_interval == 5000


def test_ablation_sweep_config_covers_both_tables():
    search = f"hydra.searchpath=[file://{ABLATION_CONF}]"
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose(
            "train",
            overrides=[
                search,
                "+sweep=ablation",
                "+row=td_pd_category",
                "paths.output_dir=/tmp/buol-cfg",
            ],
            return_hydra_config=True,
        )
    assert cfg.model.name == "td_pd" and cfg.row_name == "td_pd_category"
    assert cfg.model.stage3d.lifting.assignment == "category"
    params = cfg.hydra.sweeper.params
    assert params.seed == "0,1,2"
    # the budget is the sweep's own, so a change of the default does not move it
    assert OmegaConf.to_container(cfg.budget.stage2d) == {"max_epochs": 14,
                                                           "check_val_every_n_epoch": 1}
    assert cfg.model.stage2d.loss.depth_si == 5.0  # model/stage2d=wide_depth_si
    assert cfg.budget.stage3d.max_epochs == 2 and cfg.budget.stage3d.limit_train_batches is None
    assert cfg.model.stage3d.model.backend == "sparse"
    assert set(params["+row"].split(",")) == {
        "td_pd_random",
        "td_pd_category",
        "bu_3d",
        "bu",
        "buol",
    }


def test_paper_experiment_keeps_the_effective_batch_of_8_with_the_memory_recipe():
    """3D: batch 8 on one GPU on the sparse backend (1.17 GiB of activations per 256^3 sample,
    docs/sparse3d.md); the optimizer takes the paper's 40k steps of 8 samples, with the official
    3D model."""
    from buol.models.model3d import PAPER_SCALE, Model3D

    cfg = _compose("experiment=front3d_paper", "data.root=/nonexistent", "trainer=gpu")
    budget = OmegaConf.to_container(cfg.budget.stage3d)
    assert budget.pop("batch_size") * budget["accumulate_grad_batches"] == 8
    assert budget["max_steps"] == 40000 and cfg.trainer.precision == "bf16-mixed"
    trainer = instantiate(cfg.trainer, **budget, accelerator="cpu", devices=1, logger=False,
                          enable_checkpointing=False)  # fmt: skip
    assert trainer.accumulate_grad_batches == 1 and trainer.max_steps == 40000
    net = instantiate(cfg.model.stage3d.model)
    assert net.backend == "sparse"
    paper = Model3D(fusion="hadamard", **PAPER_SCALE, center_head=True)  # official center3d
    assert sum(p.numel() for p in net.parameters()) == sum(p.numel() for p in paper.parameters())
    assert net.checkpointing == "none"
    ddp = _compose("experiment=front3d_paper", "data.root=/x", "trainer=ddp", "trainer.num_nodes=2")
    assert ddp.trainer.num_nodes == 2 and ddp.trainer.strategy == "ddp"


@pytest.mark.parametrize(("sweep", "row"), [("geometry", "bu_gtgeom"), ("geometry", "buol_gtgeom"),
                                            ("prior", "buol_gt2d_noprior"),
                                            ("depth_error", "bu_err50"),
                                            ("depth_error", "buol_err0")])
def test_diagnostic_sweeps_reuse_the_ablations_2d_model(sweep, row):
    """Their rows pair with the ablation's of the same seed: one cached 2D model per seed, so the
    diagnostics train no 2D model of their own."""
    from buol.stage2d_cache import stage2d_key

    search = f"hydra.searchpath=[file://{ABLATION_CONF}]"
    base = _compose(search, "+sweep=ablation", "+row=bu", "seed=1")
    assert stage2d_key(_compose(search, f"+sweep={sweep}", f"+row={row}", "seed=1")) == (
        stage2d_key(base)
    )


@pytest.mark.parametrize(("row", "scale"), [("bu_err0", 0.0), ("buol_err50", 0.5),
                                          ("bu_err80", 0.8)])
def test_depth_error_rows_are_the_ablations_rows_with_only_the_depth_error_scaled(row, scale):
    search = f"hydra.searchpath=[file://{ABLATION_CONF}]"
    base = _compose(search, "+sweep=ablation", f"+row={row.rsplit('_', 1)[0]}")
    probe = _compose(search, "+sweep=depth_error", f"+row={row}")
    assert base.model.stage3d.depth_error_scale == 1.0
    assert probe.model.stage3d.depth_error_scale == scale and probe.row_name == row
    probe.model.stage3d.depth_error_scale = 1.0
    assert probe.model == base.model and probe.budget == base.budget and probe.data == base.data


@pytest.mark.parametrize("row", ["bu_depth10", "buol_depth10"])
def test_depth_probe_rows_change_only_the_2d_depth_weights(row):
    """The depth probe's rows are the ablation's bu / buol with the paper's x10 depth terms."""
    search = f"hydra.searchpath=[file://{ABLATION_CONF}]"
    # the probe ran beside the ablation of its time: 2D 8 epochs validated every 2, 3D 75 steps
    # on the dense backend
    base = _compose(search, "+sweep=ablation", f"+row={row.removesuffix('_depth10')}",
                    "budget.stage2d.max_epochs=8", "budget.stage2d.check_val_every_n_epoch=2",
                    "budget.stage3d.max_epochs=1", "budget.stage3d.limit_train_batches=75",
                    "model.stage3d.model.backend=dense")
    probe = _compose(search, "+sweep=depth", f"+row={row}")
    loss, base_loss = probe.model.stage2d.loss, base.model.stage2d.loss
    assert (loss.depth, loss.gradient, loss.normal) == (10.0, 10.0, 10.0)
    assert (base_loss.depth, base_loss.gradient, base_loss.normal) == (1.0, 1.0, 1.0)
    for key in ("semantic", "center", "offset", "occupancy", "semantic_top_k"):
        assert loss[key] == base_loss[key]
    assert probe.model.stage3d == base.model.stage3d
    assert probe.budget == base.budget and probe.data == base.data


# ------------------------------------------------ the Lightning-Hydra groups (conf/callbacks,
# conf/debug, conf/logger) and experiment=matterport_paper
def _callback_types(cfg, stage: str, tmp: Path, has_logger: bool = True) -> list[str]:
    from buol.callbacks import build_callbacks

    return [type(c).__name__ for c in build_callbacks(cfg, stage, tmp, has_logger=has_logger)]


def test_callbacks_default_builds_the_resumable_checkpoint_lr_monitor_and_progress_bar(tmp_path):
    from buol.callbacks import build_callbacks

    cfg = _compose("checkpoint.every_n_train_steps=5", "checkpoint.every_n_epochs=null")
    built = build_callbacks(cfg, "3d", tmp_path, has_logger=True)
    assert [type(c).__name__ for c in built] == ["ResumableCheckpoint", "EpochTimer",
                                                 "LearningRateMonitor", "TQDMProgressBar"]
    # the checkpoint block of train.yaml reaches it; its folder is the stage's, as resuming reads
    assert built[0].path == tmp_path / "checkpoints_3d" / "last.ckpt"
    assert (built[0].every_steps, built[0].every_epochs, built[0].seed) == (5, 0, 0)
    assert _callback_types(cfg, "2d", tmp_path, has_logger=False) == ["ResumableCheckpoint",
                                                                      "EpochTimer",
                                                                      "TQDMProgressBar"]
    quiet = _compose("trainer.enable_progress_bar=false", "trainer.fast_dev_run=true")
    assert _callback_types(quiet, "2d", tmp_path) == ["EpochTimer", "LearningRateMonitor"]
    extra = _compose("+callbacks.stop._target_=lightning.pytorch.callbacks.Timer",
                     "callbacks.lr_monitor=null")  # fmt: skip
    assert _callback_types(extra, "2d", tmp_path) == ["ResumableCheckpoint", "EpochTimer",
                                                      "TQDMProgressBar", "Timer"]


def test_callbacks_early_stopping_watches_val_prq_of_the_3d_stage_only(tmp_path):
    from buol.callbacks import build_callbacks

    cfg = _compose("callbacks=early_stopping")
    assert "EarlyStopping" not in _callback_types(cfg, "2d", tmp_path)
    stop = build_callbacks(cfg, "3d", tmp_path, has_logger=True)[-1]
    assert type(stop).__name__ == "EarlyStopping"
    assert (stop.monitor, stop.mode, stop.patience) == ("val/prq", "max", 3)
    assert _callback_types(_compose("callbacks=none"), "3d", tmp_path) == []
    with pytest.raises(ValueError, match="callbacks.bad must be a config with a _target_"):
        _callback_types(_compose("+callbacks.bad=3"), "3d", tmp_path)


@pytest.mark.parametrize("name", ["default", "fdr", "limit", "overfit", "profiler"])
def test_debug_configs_compose_into_a_trainer(name):
    cfg = _compose(f"debug={name}")
    assert cfg.task_name == "debug" and list(cfg.logger) == ["csv"] and not cfg.cache_2d
    assert cfg.data.num_workers == 0 and cfg.trainer.accelerator == "cpu"
    for stage in ("stage2d", "stage3d"):
        budget = OmegaConf.to_container(cfg.budget[stage])
        trainer = instantiate(cfg.trainer, **budget, logger=False, enable_checkpointing=False)
        if name == "fdr":
            assert trainer.fast_dev_run
        if name == "limit":
            assert trainer.limit_train_batches == 4 and trainer.max_epochs == 2
        if name == "overfit":
            assert trainer.overfit_batches == 3 and trainer.max_epochs == 20
        if name == "profiler":
            assert type(trainer.profiler).__name__ == "SimpleProfiler"
    if name != "profiler":
        assert cfg.trainer.detect_anomaly


@pytest.mark.parametrize(("choice", "names"), [
    ("csv", ["csv"]), ("tensorboard", ["tensorboard"]), ("wandb", ["wandb"]),
    ("wandb_offline", ["wandb"]), ("none", []), ("default", ["csv", "wandb"]),
    ("[csv,tensorboard]", ["csv", "tensorboard"]), ("[csv,wandb_offline]", ["csv", "wandb"]),
])
def test_logger_configs_compose_and_instantiate(choice, names, tmp_path):
    from buol.pipeline import _loggers

    cfg = _compose(f"logger={choice}", f"paths.output_dir={tmp_path}")
    assert list(cfg.get("logger") or {}) == names
    loggers = _loggers(cfg, "3d")
    assert [type(lg).__name__ for lg in loggers] == [
        {"csv": "CSVLogger", "tensorboard": "TensorBoardLogger", "wandb": "WandbLogger"}[n]
        for n in names]
    for logger in loggers:
        if type(logger).__name__ == "WandbLogger":
            assert logger._offline == (choice != "wandb") and logger._wandb_init["tags"] == [
                "buol", "seed0"]
        else:
            assert logger.name.endswith("_3d")  # csv_3d/, tensorboard_3d/ in the run folder


def test_train_default_is_csv_and_wandb_offline_with_tags_and_task_name():
    cfg = _compose()
    assert list(cfg.logger) == ["csv", "wandb"] and cfg.logger.wandb.offline
    assert cfg.task_name == "train" and list(cfg.tags) == ["buol", "seed0"]
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        hydra_cfg = compose("train", overrides=["task_name=mine"], return_hydra_config=True).hydra
        assert hydra_cfg.run.dir.startswith("./outputs/mine/runs/buol/")
        assert hydra_cfg.sweep.dir.startswith("./outputs/mine/multiruns/")
        for entry in ("predict", "eval"):
            cfg = compose(entry, overrides=["input=x"], return_hydra_config=True)
            assert cfg.task_name == entry and cfg.hydra.run.dir.startswith(f"./outputs/{entry}/")


def test_predict_takes_ckpt_path_with_ckpt_as_its_alias(tmp_path, monkeypatch):
    from buol.predict.config import checkpoint_option

    monkeypatch.chdir(tmp_path)
    for name in ("a.ckpt", "b.ckpt"):  # checkpoint_option also checks the file exists
        (tmp_path / name).write_bytes(b"")
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        new, old, both, none, clash = (compose("predict", overrides=o) for o in (
            ["ckpt_path=a.ckpt"], ["ckpt=a.ckpt"], ["ckpt=a.ckpt", "ckpt_path=a.ckpt"], [],
            ["ckpt=a.ckpt", "ckpt_path=b.ckpt"]))
    assert checkpoint_option(new) == checkpoint_option(old) == checkpoint_option(both) == "a.ckpt"
    assert checkpoint_option(none) is None
    with pytest.raises(ValueError, match="ckpt_path=b.ckpt and ckpt=a.ckpt name two checkpoints"):
        checkpoint_option(clash)
    (tmp_path / "a.ckpt").unlink()
    with pytest.raises(FileNotFoundError, match="ckpt_path=a.ckpt: no such checkpoint file"):
        checkpoint_option(new)


def test_matterport_experiment_has_the_official_matterport_settings():
    paper = _compose("experiment=front3d_paper", "data.root=/nonexistent")
    cfg = _compose("experiment=matterport_paper", "data.root=/nonexistent")
    assert cfg.data.dataset == "matterport" and cfg.data.grid_size == 256
    assert cfg.data.voxel_size == 0.03 and list(cfg.data.image_size) == [320, 240]
    assert cfg.data.targets.small_instance_weight == 1.0  # configs/matterport.yaml
    assert cfg.model.stage3d.grouping_options.surface_threshold == 2.0  # 1.5 on 3D-Front
    assert paper.model.stage3d.grouping_options.surface_threshold == 1.5
    # the official code's Matterport scoring: 12 classes (ceiling), |df| < 2 at 128^3
    protocol = instantiate(cfg.model.stage3d.metric)().protocol
    assert protocol.surface_threshold == 2.0 and protocol.downsample
    # the schedule and the networks are those of the 3D-Front experiment
    assert cfg.budget == paper.budget
    assert cfg.model.stage2d.model == paper.model.stage2d.model
    assert cfg.model.stage3d.model == paper.model.stage3d.model


def test_wide_depth_si_is_the_default_2d_stage_with_only_the_depth_levers_changed():
    default = OmegaConf.to_container(_compose("model/stage2d=default").model.stage2d)
    cfg = _compose("model/stage2d=wide_depth_si").model.stage2d
    changed = OmegaConf.to_container(cfg)
    levers = {"depth_decoder": [128, 64, 32, 16, 16], "depth_mff": 8, "depth_head": 16,
              "depth_mff_project": 16}  # fmt: skip
    assert changed["model"] == default["model"] | levers
    assert changed["loss"] == default["loss"] | {"depth_si": 5.0}
    assert {k: v for k, v in changed.items() if k not in ("model", "loss")} == {
        k: v for k, v in default.items() if k not in ("model", "loss")
    }
    model = instantiate(cfg.model)
    assert model.depth.up[-1].main[0][0].out_channels == 16
    assert instantiate(cfg.loss).weights["depth_si"] == 5.0


@pytest.mark.parametrize("model", sorted(declared_variants([CONF])))
def test_every_variant_trains_the_wide_depth_2d_stage_for_seven_epochs(model):
    cfg = _compose(f"model={model}")
    wide = _compose(f"model={model}", "model/stage2d=wide_depth_si")
    assert cfg.model.stage2d == wide.model.stage2d
    assert cfg.model.stage2d.loss.depth_si == 5.0
    # validated after the last epoch only, whatever the epochs
    assert OmegaConf.to_container(cfg.budget.stage2d, resolve=True) == {
        "max_epochs": 7,
        "check_val_every_n_epoch": 7,
    }
    longer = _compose(f"model={model}", "budget.stage2d.max_epochs=9").budget.stage2d
    assert longer.check_val_every_n_epoch == 9


@pytest.mark.parametrize("experiment", ["front3d_paper", "matterport_paper"])
def test_paper_experiments_keep_the_paper_losses(experiment):
    loss = _compose(f"experiment={experiment}").model.stage2d.loss
    assert "depth_si" not in loss and loss.depth == 10.0
