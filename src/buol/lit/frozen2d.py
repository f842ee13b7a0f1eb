"""Loading the frozen 2D model of the 3D stage from a Stage2D checkpoint."""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from torch import nn

from buol.lit.stage2d import STAGE_KEY

# 2D-model settings the 3D stage depends on: a checkpoint that differs in one of them was
# trained for another variant or data scale and cannot be lifted correctly.
_MUST_MATCH = ("target", "num_classes", "num_planes", "image_size")


def model_spec(config: dict) -> dict:
    """A Hydra model config as a plain spec ``{"target": dotted.path, **kwargs}``.

    Specs carry no ``_target_`` key, so Hydra passes them to constructors untouched.
    """
    spec = {k: v for k, v in config.items() if k != "_target_"}
    spec["target"] = config["_target_"]
    return spec


def build_model(spec: dict) -> nn.Module:
    kwargs = {k: v for k, v in spec.items() if k != "target"}
    return hydra.utils.get_class(spec["target"])(**kwargs)


def _mismatch(stored: dict, expected: dict) -> list[str]:
    keys = [k for k in _MUST_MATCH if k in stored or k in expected]
    return [
        f"{k}={stored.get(k)!r} (this run expects {expected.get(k)!r})"
        for k in keys
        if stored.get(k) != expected.get(k)
    ]


def load_model2d(path: str | Path, expected: dict | None = None) -> tuple[nn.Module, dict]:
    """Rebuild the 2D model stored in a Stage2D checkpoint, frozen and in eval mode.

    Args:
        path: a checkpoint written by ``buol.lit.Stage2D``.
        expected: the 2D model spec (``model_spec``) of the current run; the checkpoint
            must agree on the keys
            the lifting depends on (``num_planes``, ``num_classes``, ``image_size``, class).

    Returns:
        (model, model config stored in the checkpoint).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"2D checkpoint {path} does not exist; train the 2D stage first (stage=2d) "
            "or point ckpt_2d= at an existing Stage2D checkpoint"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a broken file
        raise ValueError(f"2D checkpoint {path} cannot be read: {err}") from err
    if ckpt.get(STAGE_KEY) != "2d":
        raise ValueError(f"{path} is not a Stage2D checkpoint (stage={ckpt.get(STAGE_KEY)!r})")
    config = ckpt.get("hyper_parameters", {}).get("model_config")
    if not config:
        raise ValueError(f"2D checkpoint {path} does not record its model_config")
    check_compatible(config, expected, source=f"2D checkpoint {path}")
    return build_frozen(config, ckpt["state_dict"], source=str(path)), config


def check_compatible(config: dict, expected: dict | None, source: str) -> None:
    """Raise naming ``source`` if a stored 2D model config disagrees with this run's."""
    problems = _mismatch(config, expected) if expected else []
    if problems:
        raise ValueError(f"{source} is incompatible with this run: " + "; ".join(problems))


def build_frozen(config: dict, state_dict: dict | None, source: str) -> nn.Module:
    """Instantiate ``config``, load the ``model.*`` weights of ``state_dict`` (if any), freeze."""
    model = build_model(config)
    if state_dict is None:
        return model.eval().requires_grad_(False)
    prefix = "model." if any(k.startswith("model.") for k in state_dict) else "model2d."
    weights = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as err:
        raise ValueError(f"2D weights in {source} do not fit the 2D model config: {err}") from err
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model
