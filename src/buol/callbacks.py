"""The Lightning callbacks of a stage, built from the ``callbacks`` config group (conf/callbacks).

``cfg.callbacks`` maps a name to a ``_target_`` config; a ``null`` entry is skipped
(``callbacks.lr_monitor=null``), and ``_stages_: [3d]`` keeps an entry to those stages (early
stopping on ``val/prq``, which only the 3D stage logs). Some callbacks depend on the run
rather than on their own options, so they are completed or left out here:

- ``buol.checkpointing.ResumableCheckpoint`` writes ``checkpoints_<stage>/last.ckpt`` of the
  run folder (the file a restarted run resumes from), so its folder is set here; a
  ``fast_dev_run`` cannot be resumed and gets none, as Lightning documents for that mode;
- ``LearningRateMonitor`` needs a logger: left out with ``logger=none``;
- a progress bar is left out with ``trainer.enable_progress_bar=false`` (Lightning refuses both).

``EpochTimer`` logs each training epoch's wall time (``time/train_epoch_s``), so a run's logs
show what an epoch costs and speed changes can be read off two runs' ``metrics.csv``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import hydra
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ProgressBar
from omegaconf import DictConfig, OmegaConf

from buol.checkpointing import ResumableCheckpoint

log = logging.getLogger("buol")
STAGES_KEY = "_stages_"


def build_callbacks(cfg: DictConfig, stage: str, output_dir: Path, *, has_logger: bool
                    ) -> list[Callback]:
    """The callbacks of ``stage`` ('2d' or '3d') in the order of ``cfg.callbacks``."""
    callbacks = []
    for name, conf in (cfg.get("callbacks") or {}).items():
        if conf is None:
            continue
        if not isinstance(conf, DictConfig) or "_target_" not in conf:
            raise ValueError(f"callbacks.{name} must be a config with a _target_, got {conf}")
        conf = OmegaConf.to_container(conf, resolve=True)
        stages = conf.pop(STAGES_KEY, None)
        if stages is not None and stage not in [str(s) for s in stages]:
            continue
        cls = hydra.utils.get_class(conf["_target_"])
        extra = {}
        if issubclass(cls, ResumableCheckpoint):
            if cfg.trainer.get("fast_dev_run"):
                continue
            extra = {"dirpath": output_dir / f"checkpoints_{stage}"}
        elif issubclass(cls, LearningRateMonitor) and not has_logger:
            log.info("callbacks.%s: no logger to report the learning rate to, left out", name)
            continue
        elif issubclass(cls, ProgressBar) and not cfg.trainer.get("enable_progress_bar", True):
            continue
        callbacks.append(hydra.utils.instantiate(conf, **extra))
    return callbacks


class EpochTimer(Callback):
    """Log the wall time of every training epoch, in seconds, as ``time/train_epoch_s`` (with
    the epoch's validation pass, if it has one)."""

    def __init__(self) -> None:
        self._start: float | None = None

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._start = time.perf_counter()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        # Lightning runs an end-of-epoch validation before this hook: its time is included
        if self._start is not None:
            pl_module.log("time/train_epoch_s", time.perf_counter() - self._start)
