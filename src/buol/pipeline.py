"""Orchestration of `python train.py`: 2D stage (cached), 3D stage with the 2D model frozen, test.

Kept out of ``train.py`` so that tests and sweeps can call :func:`run` with a composed config.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import shutil
from pathlib import Path

import hydra
import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import DictConfig, OmegaConf

from buol.lit.frozen2d import model_spec
from buol.lit.stage2d import STAGE_KEY
from buol.lit.variants import check_combination
from buol.report import format_table

log = logging.getLogger("buol")


def _container(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


def stage2d_key(cfg: DictConfig) -> str:
    """Hash of everything that determines the 2D checkpoint: 2D config, data, seed, budget."""
    data = {k: v for k, v in _container(cfg.data).items() if k not in {"num_workers", "batch_size"}}
    if isinstance(data.get("synthetic"), dict):  # generator processes do not change the data
        from buol.data.synthetic.generate import VERSION

        data["synthetic"] = {k: v for k, v in data["synthetic"].items() if k != "workers"}
        data["synthetic"]["version"] = VERSION  # new generator bytes: a new 2D checkpoint
    trainer = {k: v for k, v in _container(cfg.trainer).items() if k != "enable_progress_bar"}
    payload = {
        "stage2d": _container(cfg.model.stage2d),
        "data": data,
        "seed": cfg.seed,
        "budget": _container(cfg.budget.stage2d),
        "trainer": trainer,
    }
    return hashlib.sha1(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=8)  # train_2d and train_3d both ask about ckpt_path
def checkpoint_info(path: str | Path) -> tuple[str, dict]:
    """(stage '2d' or '3d', saved hyperparameters) of a buol Lightning checkpoint; clear error
    if it was written by neither stage. Tensors are memory-mapped, not read."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a broken file
        raise ValueError(f"checkpoint {path} cannot be read: {err}") from err
    stage = ckpt.get(STAGE_KEY)
    if stage not in {"2d", "3d"}:
        raise ValueError(f"checkpoint {path} was not written by buol's Stage2D or Stage3D")
    return stage, dict(ckpt.get("hyper_parameters", {}))


def checkpoint_stage(path: str | Path) -> str:
    """Which stage ('2d' or '3d') wrote a Lightning checkpoint; clear error if neither."""
    return checkpoint_info(path)[0]


def _trainer(cfg: DictConfig, stage: str, output_dir: Path, logger, datamodule) -> L.Trainer:
    budget = _container(cfg.budget[f"stage{stage}"])
    # The two stages may use different batch sizes (paper: 32 for 2D, 8 for 3D).
    datamodule.batch_size = budget.pop("batch_size", None) or cfg.data.batch_size
    # One resumable checkpoint per stage, last.ckpt (with optimizer state: 155 MB for the default
    # 2D model), not a second copy per epoch. A fast_dev_run cannot be resumed, so it writes
    # none, as Lightning documents for that mode.
    callbacks = []
    if not cfg.trainer.get("fast_dev_run"):
        dirpath = output_dir / f"checkpoints_{stage}"
        callbacks.append(ModelCheckpoint(dirpath=dirpath, save_top_k=0, save_last=True))
    return hydra.utils.instantiate(
        cfg.trainer, **budget, callbacks=callbacks, logger=logger, default_root_dir=str(output_dir)
    )


def _loggers(cfg: DictConfig, stage: str) -> list:
    if not cfg.get("logger"):
        return []
    loggers = []
    for conf in cfg.logger.values():
        extra = {"name": f"{cfg.model.name}-{stage}"} if "Wandb" in conf._target_ else {}
        if "CSV" in conf._target_:
            extra = {"name": f"csv_{stage}"}
        loggers.append(hydra.utils.instantiate(conf, **extra))
    return loggers


def _finish_loggers(loggers: list) -> None:
    for logger in loggers:
        experiment = getattr(logger, "_experiment", None)
        if experiment is not None and hasattr(experiment, "finish"):
            experiment.finish()  # separate wandb runs per stage and per multirun job


def _publish(src: Path, dst: Path) -> None:
    """Copy a checkpoint to the cache atomically: a crash never leaves a truncated file."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(f".tmp{os.getpid()}")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def train_2d(cfg: DictConfig, datamodule, output_dir: Path) -> Path | None:
    """Train (or reuse) the 2D model; returns the path of its checkpoint.

    None when resuming the 3D stage: its checkpoint holds the frozen 2D model.
    """
    if cfg.ckpt_path and not cfg.ckpt_2d and checkpoint_stage(cfg.ckpt_path) == "3d":
        log.info("resuming the 3D stage from %s with the 2D model it holds", cfg.ckpt_path)
        return None
    if cfg.ckpt_2d:
        if checkpoint_stage(cfg.ckpt_2d) != "2d":
            raise ValueError(f"ckpt_2d={cfg.ckpt_2d} is a 3D-stage checkpoint, not a 2D one")
        return Path(cfg.ckpt_2d)
    cached = Path(cfg.paths.cache_dir) / "stage2d" / stage2d_key(cfg) / "model2d.ckpt"
    if cfg.cache_2d and cached.is_file() and not cfg.trainer.fast_dev_run:
        log.info("reusing cached 2D checkpoint %s", cached)
        return cached
    if cfg.stage == "3d":
        raise FileNotFoundError(
            f"stage=3d needs a 2D checkpoint: none cached at {cached} for this 2D config; "
            "run stage=2d first or pass ckpt_2d=PATH"
        )
    module = hydra.utils.instantiate(
        cfg.model.stage2d, model_config=model_spec(_container(cfg.model.stage2d.model))
    )
    loggers = _loggers(cfg, "2d")
    trainer = _trainer(cfg, "2d", output_dir, loggers, datamodule)
    resume = cfg.ckpt_path if cfg.ckpt_path and checkpoint_stage(cfg.ckpt_path) == "2d" else None
    datamodule.volumes = False  # the 2D stage never reads the 3D targets
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=resume)
    finally:
        datamodule.volumes = True
    _finish_loggers(loggers)
    # The frozen 2D model the 3D stage loads: weights only (a third of the size); resuming the
    # 2D stage uses checkpoints_2d/last.ckpt, which keeps the optimizer state.
    final = output_dir / "model2d.ckpt"
    trainer.save_checkpoint(final, weights_only=True)
    if cfg.cache_2d and not cfg.trainer.fast_dev_run:
        _publish(final, cached)
    return final


def _frozen_2d(cfg: DictConfig, ckpt_2d: Path | None) -> dict:
    """Where Stage3D gets its frozen 2D model: a Stage2D checkpoint, or the config stored in the
    Stage3D checkpoint being resumed (whose weights Lightning then restores)."""
    expected = model_spec(_container(cfg.model.stage2d.model))
    if ckpt_2d is not None:
        return {"model2d_checkpoint": str(ckpt_2d), "expected_model2d": expected}
    config = checkpoint_info(cfg.ckpt_path)[1].get("model2d_config")
    if not config:
        raise ValueError(f"checkpoint {cfg.ckpt_path} does not record its model2d_config")
    return {"model2d_config": config, "expected_model2d": expected}


def train_3d(
    cfg: DictConfig, datamodule, output_dir: Path, ckpt_2d: Path | None
) -> dict[str, float]:
    """Train the 3D stage on a frozen 2D model and test it; returns the test metrics."""
    module = hydra.utils.instantiate(cfg.model.stage3d, **_frozen_2d(cfg, ckpt_2d))
    loggers = _loggers(cfg, "3d")
    trainer = _trainer(cfg, "3d", output_dir, loggers, datamodule)
    resume = cfg.ckpt_path if cfg.ckpt_path and checkpoint_stage(cfg.ckpt_path) == "3d" else None
    trainer.fit(module, datamodule=datamodule, ckpt_path=resume)
    # What predict.py / eval.py load: weights only (the frozen 2D model included), also
    # written by a fast_dev_run, which keeps no resumable checkpoint.
    trainer.save_checkpoint(output_dir / "model3d.ckpt", weights_only=True)
    trainer.test(module, datamodule=datamodule)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("test/")}
    _finish_loggers(loggers)
    return metrics


def run(cfg: DictConfig) -> float | None:
    """The whole pipeline; returns ``cfg.optimized_metric`` for sweepers."""
    check_combination(cfg.model.name, cfg.model.stage3d.lifting.assignment)
    # Freshly initialised heads (N(0, 0.001^2)) in eval mode produce denormal floats, which made
    # the frozen 2D forward ~20x slower on CPU (3.0 s vs 0.16 s per batch of 8, measured).
    torch.set_flush_denormal(True)
    L.seed_everything(cfg.seed, workers=True)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    datamodule = hydra.utils.instantiate(cfg.data)
    ckpt_2d = train_2d(cfg, datamodule, output_dir)
    if cfg.stage == "2d":
        return None
    metrics = train_3d(cfg, datamodule, output_dir, ckpt_2d)
    table = format_table(metrics, prefix="test/")
    print(table)
    (output_dir / "test_metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    (output_dir / "test_table.md").write_text(table + "\n")
    return metrics.get(cfg.optimized_metric)
