"""Orchestration of `python train.py`: 2D stage (cached), 3D stage with the 2D model frozen, test.

Kept out of ``train.py`` so that tests and sweeps can call :func:`run` with a composed config.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import signal
from pathlib import Path

import hydra
import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_only
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from buol import stage2d_cache
from buol.atomic import atomic_write, file_lock
from buol.callbacks import build_callbacks
from buol.checkpointing import AtomicCheckpointIO, Preempted
from buol.config_tree import print_config_tree
from buol.data.datamodule import SPLITS
from buol.lit.frozen2d import model_spec
from buol.lit.stage2d import STAGE_KEY
from buol.lit.variants import check_variant
from buol.official.init import frozen_2d_kwargs, init_path, load_released
from buol.report import write_run_summary
from buol.safe_load import check_choices, check_model_spec, load_checkpoint
from buol.stage2d_cache import stage2d_key  # noqa: F401 - public name of this module before

log = logging.getLogger("buol")


def _container(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


@functools.lru_cache(maxsize=8)  # train_2d and train_3d both ask about ckpt_path
def checkpoint_info(path: str | Path, trust: bool = False) -> tuple[str, dict]:
    """(stage '2d' or '3d', saved hyperparameters) of a buol Lightning checkpoint; clear error
    if it was written by neither stage. Loaded without running code unless ``trust``
    (``buol.safe_load``); tensors are memory-mapped, not read."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    ckpt = load_checkpoint(path, trust=trust, mmap=True)
    stage = ckpt.get(STAGE_KEY) if isinstance(ckpt, dict) else None
    if stage not in {"2d", "3d"}:
        raise ValueError(f"checkpoint {path} was not written by buol's Stage2D or Stage3D")
    return stage, dict(ckpt.get("hyper_parameters", {}))


def checkpoint_stage(path: str | Path, trust: bool = False) -> str:
    """Which stage ('2d' or '3d') wrote a Lightning checkpoint; clear error if neither."""
    return checkpoint_info(path, trust)[0]


def _trusted(cfg: DictConfig) -> bool:
    return bool(cfg.get("trust_checkpoint", False))


def check_checkpoints(cfg: DictConfig) -> None:
    """Before the data and any training: ``ckpt_path`` and ``ckpt_2d`` load without running
    code (``buol.safe_load``) and store only what this run's config builds: plain data, the 2D
    model spec (class and the settings the lifting depends on), the 3D grouping and class
    table."""
    expected = model_spec(_container(cfg.model.stage2d.model))
    for option in ("ckpt_path", "ckpt_2d"):
        if not cfg.get(option):
            continue
        stage, saved = checkpoint_info(cfg[option], _trusted(cfg))
        source = f"{option}={cfg[option]}"
        if stage == "2d":
            check_model_spec(saved.get("model_config"), expected, source)
            check_choices(saved, {"dataset": cfg.model.stage2d.get("dataset")}, source)
        else:
            stage3d = cfg.model.stage3d
            check_choices(saved, {k: stage3d.get(k) for k in ("grouping", "dataset")}, source,
                          hint=f" (model={cfg.model.name})")  # fmt: skip
            spec = saved.get("model2d_config")
            check_model_spec(spec, expected, f"{source}: the Stage3D checkpoint")


def _trainer(cfg: DictConfig, stage: str, output_dir: Path, logger, datamodule) -> L.Trainer:
    budget = _container(cfg.budget[f"stage{stage}"])
    # The two stages may use different batch sizes (paper: 32 for 2D, 8 for 3D).
    datamodule.batch_size = budget.pop("batch_size", None) or cfg.data.batch_size
    # conf/callbacks: one resumable checkpoint per stage, last.ckpt (with optimizer state:
    # 155 MB for the default 2D model), rewritten atomically, not a second copy per epoch.
    callbacks = build_callbacks(cfg, stage, output_dir, has_logger=bool(logger))
    return hydra.utils.instantiate(
        cfg.trainer,
        **budget,
        callbacks=callbacks,
        logger=logger,
        default_root_dir=str(output_dir),
        enable_checkpointing=False,  # no extra Lightning ModelCheckpoint; see ResumableCheckpoint
        # A kill during a save never truncates a checkpoint; resuming loads by buol's rule.
        plugins=[AtomicCheckpointIO(trust=_trusted(cfg))],
    )


def _resume_path(cfg: DictConfig, stage: str, output_dir: Path) -> str | None:
    """The checkpoint a stage resumes from: ``ckpt_path`` when it is of this stage, else the
    run folder's own ``checkpoints_<stage>/last.ckpt`` (a requeued or restarted job)."""
    if cfg.ckpt_path:
        return cfg.ckpt_path if checkpoint_stage(cfg.ckpt_path, _trusted(cfg)) == stage else None
    last = output_dir / f"checkpoints_{stage}" / "last.ckpt"
    if last.is_file() and not cfg.trainer.get("fast_dev_run"):
        log.info("resuming the %s stage from this run folder's %s", stage.upper(), last)
        return str(last)
    return None


def _fit(trainer: L.Trainer, module, datamodule, resume: str | None) -> None:
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=resume)
    except SIGTERMException as err:  # Lightning's exit on SIGTERM has status 0 ("success")
        raise Preempted(128 + signal.SIGTERM) from err


def _loggers(cfg: DictConfig, stage: str) -> list:
    if not cfg.get("logger"):
        return []
    loggers = []
    for conf in cfg.logger.values():
        if conf is None:  # logger.wandb=null drops one logger of a list
            continue
        extra = {"name": f"{cfg.model.name}-{stage}"} if "Wandb" in conf._target_ else {}
        if "CSV" in conf._target_ or "TensorBoard" in conf._target_:
            extra = {"name": f"{conf.name}_{stage}"}  # csv_2d/, tensorboard_3d/, ...
        loggers.append(hydra.utils.instantiate(conf, **extra))
    return loggers


def _finish_loggers(loggers: list) -> None:
    for logger in loggers:
        experiment = getattr(logger, "_experiment", None)
        if experiment is not None and hasattr(experiment, "finish"):
            experiment.finish()  # separate wandb runs per stage and per multirun job


def _fit_2d(cfg: DictConfig, datamodule, output_dir: Path, resume, model: Path) -> None:
    """Train the 2D stage (resuming from ``resume`` when given) and save the frozen 2D model
    to ``model``: weights only (a third of the size; resuming uses checkpoints_2d/last.ckpt,
    which keeps the optimizer state), written atomically."""
    module = hydra.utils.instantiate(
        cfg.model.stage2d, model_config=model_spec(_container(cfg.model.stage2d.model))
    )
    loggers = _loggers(cfg, "2d")
    trainer = _trainer(cfg, "2d", output_dir, loggers, datamodule)
    datamodule.volumes = False  # the 2D stage never reads the 3D targets
    try:
        _fit(trainer, module, datamodule, resume)
    finally:
        datamodule.volumes = True
    _finish_loggers(loggers)
    trainer.save_checkpoint(model, weights_only=True)
    if trainer.is_global_zero:  # the last validation of the 2D model, kept beside it
        scores = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        text = json.dumps(scores, indent=1, sort_keys=True)
        atomic_write(model.parent / stage2d_cache.METRICS, lambda tmp: tmp.write_text(text))


def train_2d(cfg: DictConfig, datamodule, output_dir: Path) -> Path | None:
    """Train (or reuse) the 2D model; returns the path of its checkpoint.

    None when resuming the 3D stage: its checkpoint holds the frozen 2D model. With the cache
    on, runs of the same 2D config hold the cache entry's lock while they look it up and train,
    so concurrent runs train it once; an explicit 2D ``ckpt_path`` resumes even when the cache
    holds a model (the cache entry is filled only when it has none).
    """
    stage = checkpoint_stage(cfg.ckpt_path, _trusted(cfg)) if cfg.ckpt_path else None
    if stage == "3d" and not cfg.ckpt_2d:
        log.info("resuming the 3D stage from %s with the 2D model it holds", cfg.ckpt_path)
        return None
    if init_path(cfg):  # a released BUOL file holds the frozen 2D model (buol.official.init)
        return None
    if cfg.ckpt_2d:
        if stage == "2d":
            raise ValueError(
                f"ckpt_2d={cfg.ckpt_2d} and the 2D-stage ckpt_path={cfg.ckpt_path} contradict "
                "each other: give ckpt_2d to use a trained 2D model, ckpt_path to resume one"
            )
        if checkpoint_stage(cfg.ckpt_2d, _trusted(cfg)) != "2d":
            raise ValueError(f"ckpt_2d={cfg.ckpt_2d} is a 3D-stage checkpoint, not a 2D one")
        return Path(cfg.ckpt_2d)
    explicit = cfg.ckpt_path if stage == "2d" else None
    resume = _resume_path(cfg, "2d", output_dir)
    if not cfg.cache_2d or cfg.trainer.fast_dev_run:
        _fit_2d(cfg, datamodule, output_dir, resume, output_dir / stage2d_cache.MODEL)
        return output_dir / stage2d_cache.MODEL
    cached = stage2d_cache.entry_path(cfg)
    with stage2d_cache.claim(cached, cfg.cache_2d_lock_timeout):
        found = stage2d_cache.lookup(cached)
        if found is not None and explicit is None:
            log.info("reusing cached 2D checkpoint %s", cached)
        elif found is None and cfg.stage == "3d":
            raise FileNotFoundError(
                f"stage=3d needs a 2D checkpoint: none cached at {cached} for this 2D config; "
                "run stage=2d first or pass ckpt_2d=PATH"
            )
        elif found is not None:  # an explicit resume wins; the cached model stays as it is
            log.info("ckpt_path=%s: resuming the 2D stage instead of reusing %s", resume, cached)
            _fit_2d(cfg, datamodule, output_dir, resume, output_dir / stage2d_cache.MODEL)
            return output_dir / stage2d_cache.MODEL
        else:
            _fit_2d(cfg, datamodule, output_dir, resume, cached)
    if stage2d_cache.is_rank_zero():
        stage2d_cache.link_into(output_dir, cached)
    return cached


def _frozen_2d(cfg: DictConfig, ckpt_2d: Path | None) -> dict:
    """Where Stage3D gets its frozen 2D model: a Stage2D checkpoint, or the config stored in the
    Stage3D checkpoint being resumed (whose weights Lightning then restores)."""
    expected = model_spec(_container(cfg.model.stage2d.model))
    if ckpt_2d is None and init_path(cfg):
        return frozen_2d_kwargs(cfg)
    if ckpt_2d is not None:
        return {"model2d_checkpoint": str(ckpt_2d), "expected_model2d": expected,
                "trust_checkpoint": _trusted(cfg)}  # fmt: skip
    config = checkpoint_info(cfg.ckpt_path, _trusted(cfg))[1].get("model2d_config")
    if not config:
        raise ValueError(f"checkpoint {cfg.ckpt_path} does not record its model2d_config")
    return {"model2d_config": config, "expected_model2d": expected}


def train_3d(
    cfg: DictConfig, datamodule, output_dir: Path, ckpt_2d: Path | None
) -> dict[str, float]:
    """Train the 3D stage on a frozen 2D model and test it; returns the test metrics, those of
    the last validation and ``preview`` (``Stage3D.test_preview``)."""
    # From the seed, whether the 2D model was trained in this process (which drew from the
    # generators) or came from the cache or ckpt_2d: one seeded run, one 3D stage.
    L.seed_everything(cfg.seed, workers=True)
    # A stored 2D config reaches Stage3D as plain data, which checks it against this run's;
    # given to Hydra, a `_target_` nested in it would be instantiated.
    module = hydra.utils.instantiate(cfg.model.stage3d, _partial_=True)(**_frozen_2d(cfg, ckpt_2d))
    if init_path(cfg):  # train.py init_3d=PATH: every 2D and 3D tensor of a released file
        load_released(module, init_path(cfg), trust=_trusted(cfg))
    loggers = _loggers(cfg, "3d")
    trainer = _trainer(cfg, "3d", output_dir, loggers, datamodule)
    _fit(trainer, module, datamodule, _resume_path(cfg, "3d", output_dir))
    # What predict.py / eval.py load: weights only (the frozen 2D model included), also
    # written by a fast_dev_run, which keeps no resumable checkpoint.
    trainer.save_checkpoint(output_dir / "model3d.ckpt", weights_only=True)
    # The last validation's metrics: val/prq is what hparams_search=optuna optimises.
    validated = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
    trainer.test(module, datamodule=datamodule)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("test/")}
    metrics |= validated
    _finish_loggers(loggers)
    return metrics | {"preview": module.test_preview}


def run(cfg: DictConfig) -> float | None:
    """The whole pipeline; returns ``cfg.optimized_metric`` for sweepers."""
    check_variant(cfg.model)  # an impossible variant config stops here, naming the valid ones
    check_checkpoints(cfg)  # a checkpoint that would run code or build another model, too
    # Freshly initialised heads (N(0, 0.001^2)) in eval mode produce denormal floats, which made
    # the frozen 2D forward ~20x slower on CPU (3.0 s vs 0.16 s per batch of 8, measured).
    torch.set_flush_denormal(True)
    L.seed_everything(cfg.seed, workers=True)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    # Two live runs never share a folder (logs and checkpoints would mix): the second one stops.
    # Launched DDP ranks write into their rank zero's folder.
    guard = (
        file_lock(output_dir / ".run.lock", 0, what=f"the run folder {output_dir}")
        if stage2d_cache.is_rank_zero()
        else contextlib.nullcontext()
    )
    with guard:
        return _run(cfg, output_dir)


def _run(cfg: DictConfig, output_dir: Path) -> float | None:
    if cfg.get("print_config") and stage2d_cache.is_rank_zero():
        print_config_tree(cfg, output_dir)  # and config_tree.log in the run folder
    datamodule = hydra.utils.instantiate(cfg.data)
    datamodule.prepare_data()  # the dataset root: used as it is, generated or refused
    if stage2d_cache.is_rank_zero():  # before any training: a bad frame fails now, named
        datamodule.check_frames(("train", "val") if cfg.stage == "2d" else SPLITS)
    ckpt_2d = train_2d(cfg, datamodule, output_dir)
    if cfg.stage == "2d":
        return None
    metrics = train_3d(cfg, datamodule, output_dir, ckpt_2d)
    preview = metrics.pop("preview")
    if rank_zero_only.rank == 0:  # DDP: every rank holds the synced metrics; one writes them
        tested = {k: v for k, v in metrics.items() if k.startswith("test/")}
        print(write_run_summary(output_dir, tested, preview))
    if cfg.optimized_metric not in metrics:
        raise ValueError(
            f"optimized_metric={cfg.optimized_metric} was not logged (logged: {sorted(metrics)}); "
            "a val/ metric needs a validation pass (budget.stage3d.check_val_every_n_epoch)"
        )
    return metrics[cfg.optimized_metric]
