"""buol's 3D stage holding a released BUOL file's weights, and the converted checkpoint.

``predict.py`` / ``eval.py`` build it when ``ckpt_path=`` is a released file; ``python -m
buol.official convert`` writes it as a buol 3D checkpoint (``model3d.ckpt`` form: the
``buol_stage`` mark, the state dict and the hyperparameters ``load_stage3d`` checks).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import hydra
import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor

from buol.atomic import atomic_write
from buol.lit.frozen2d import model_spec
from buol.lit.stage2d import STAGE_KEY
from buol.official.reader import OfficialWeightsError, official_table, to_buol

# --dataset of the converter -> the experiment config holding that dataset's settings.
EXPERIMENTS = {"front3d": "front3d_paper", "matterport": "matterport_paper"}
# Marks a converted checkpoint: predict.py / eval.py then run it as the released file.
OFFICIAL_KEY = "buol_official_weights"
HINT = "the released weights need experiment=front3d_paper or experiment=matterport_paper"


def compose_experiment(dataset: str, overrides: list[str] | None = None) -> DictConfig:
    """The predict config of ``experiment=<dataset>_paper`` (no data root is needed).

    Raises:
        ValueError: an unknown dataset (names the choices).
    """
    from hydra import compose, initialize_config_dir

    from buol.lit.variants import CONF

    if dataset not in EXPERIMENTS:
        raise ValueError(f"--dataset must be one of {sorted(EXPERIMENTS)}, got {dataset!r}")
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        overrides = [f"experiment={EXPERIMENTS[dataset]}", "input=none", *(overrides or [])]
        return compose("predict", overrides=overrides)


def build_stage3d(cfg: DictConfig):
    """An untrained ``Stage3D`` of ``cfg.model`` whose 2D model is built from its config
    (no ``pretrained`` file is read: the weights follow)."""
    spec = model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True))
    build = hydra.utils.instantiate(cfg.model.stage3d, _partial_=True)
    return build(model2d_config=spec, expected_model2d=spec)


def stage3d_from_released(released: Mapping[str, Tensor], cfg: DictConfig, source: str):
    """The ``Stage3D`` of ``cfg`` with the released tensors, in eval mode.

    Raises:
        OfficialWeightsError: the file does not match the layout of ``cfg``'s model (one line
            naming the key, its shape and the expected one).
    """
    module = build_stage3d(cfg)
    try:
        state = to_buol(released, module.state_dict(), official_table(), source)
    except OfficialWeightsError as err:
        raise OfficialWeightsError(f"{err}; {HINT}") from None
    module.load_state_dict(state, strict=True)
    return module.eval()


def converted_checkpoint(module) -> dict:
    """A buol 3D checkpoint of ``module`` (what ``Trainer.save_checkpoint(weights_only=True)``
    writes for ``model3d.ckpt``, with the values ``load_stage3d`` reads)."""
    hparams = {k: v for k, v in module.hparams.items()}
    return {
        "epoch": 0,
        "global_step": 0,
        "pytorch-lightning_version": L.__version__,
        "state_dict": {k: v.detach().clone() for k, v in module.state_dict().items()},
        "hyper_parameters": hparams,
        STAGE_KEY: "3d",
        OFFICIAL_KEY: True,
    }


def save_converted(module, out: str | Path) -> Path:
    """Write ``converted_checkpoint(module)`` to ``out`` atomically; returns the path."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    checkpoint = converted_checkpoint(module)
    return atomic_write(out, lambda tmp: torch.save(checkpoint, tmp))
