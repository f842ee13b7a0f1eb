"""``python train.py init_3d=PATH``: train the 3D stage from a released BUOL file.

The official Matterport3D model starts from the released 3D-Front one: ``main.py`` loads
``MODEL.WEIGHTS`` (every 2D and 3D tensor, strictly) and trains with ``MODEL.FREEZE2D: True``
(``configs/matterport.yaml``). ``init_3d=PATH`` does the same in buol's two-stage pipeline: no
2D stage runs, the frozen 2D model is the file's, and the 3D network starts from the file's 3D
weights. The file is read weights-only and through the declared key table
(``buol.official.reader``): a missing, unexpected or mis-shaped key is one line naming it.
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from buol.lit.frozen2d import model_spec
from buol.official.reader import OfficialWeightsError, official_table, read_released, to_buol

OPTION = "init_3d"


def init_path(cfg: DictConfig) -> str | None:
    """``cfg.init_3d`` (None when unset or when ``ckpt_path`` resumes: resuming wins).

    Raises:
        ValueError: ``init_3d`` with ``stage=2d`` or ``ckpt_2d`` (they contradict it: the
            released file holds the frozen 2D model).
    """
    path = cfg.get(OPTION)
    if not path:
        return None
    if cfg.get("stage") == "2d" or cfg.get("ckpt_2d"):
        raise ValueError(
            f"{OPTION}={path} holds the frozen 2D model (the official FREEZE2D training): "
            "it trains the 3D stage only; drop stage=2d / ckpt_2d"
        )
    return None if cfg.get("ckpt_path") else str(path)


def frozen_2d_kwargs(cfg: DictConfig) -> dict:
    """``Stage3D`` keyword arguments building the 2D model of ``cfg`` (its weights follow)."""
    spec = model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True))
    return {"model2d_config": spec, "expected_model2d": spec}


def load_released(module, path: str, trust: bool = False) -> None:
    """Load every tensor of the released file at ``path`` into the ``Stage3D`` ``module``
    (2D and 3D, strict), keeping its frozen 2D model frozen.

    Raises:
        FileNotFoundError, UnsafeCheckpoint: as ``buol.safe_load.load_checkpoint``.
        OfficialWeightsError: not a released BUOL file, or one whose layout is not the model's
            (one line naming the key and both shapes).
    """
    source = f"{OPTION}={path}"
    released = read_released(path, option=OPTION, trust=trust)
    try:
        state = to_buol(released, module.state_dict(), official_table(), source)
    except OfficialWeightsError as err:
        raise OfficialWeightsError(
            f"{err}; the released weights need experiment=front3d_paper or matterport_paper"
        ) from None
    module.load_state_dict(state, strict=True)
    module.model2d.eval().requires_grad_(False)
