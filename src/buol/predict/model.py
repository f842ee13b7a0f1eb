"""A trained 3D stage for inference: loading its checkpoint and the prediction chain.

``infer`` runs the chain of ``Stage3D.test_step`` without targets or losses: frozen 2D model,
2D panoptic grouping, lifting, 3D model, ``Stage3D.predict_panoptic``. The round-trip test
(``tests/test_predict.py``) checks that its volumes score exactly the PRQ of the test loop.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor

from buol.lit.frozen2d import model_spec
from buol.lit.stage2d import STAGE_KEY
from buol.official.build import OFFICIAL_KEY, stage3d_from_released
from buol.official.reader import is_released, unwrap
from buol.safe_load import CheckpointError, check_choices, load_checkpoint

AUTOCAST = {"bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}
FULL = ("32-true", "32", "64-true", "64")


def load_stage3d(path: str | Path, cfg: DictConfig):
    """The ``buol.lit.Stage3D`` of a 3D-stage checkpoint, in eval mode.

    Args:
        path: ``model3d.ckpt`` (weights only) or ``checkpoints_3d/last.ckpt`` of a run, or a
            released BUOL file (``buol.official``; ``cfg`` of ``experiment=front3d_paper`` or
            ``matterport_paper``).
        cfg: a composed config with the run's ``model`` and ``data`` groups (predict.yaml);
            ``trust_checkpoint`` lifts the weights-only rule (``buol.safe_load``).

    Raises:
        FileNotFoundError: no such file.
        UnsafeCheckpoint: unpickling it would create other objects than tensors and plain data.
        CheckpointError: unreadable, a 2D-stage or foreign checkpoint, or weights / variant
            that do not fit ``cfg.model`` (the message names the mismatch).
    """
    path = Path(path)
    ckpt = load_checkpoint(path, trust=bool(cfg.get("trust_checkpoint")), option="ckpt")
    if is_released(ckpt):  # front3d.pth / matterport3d.pth of chtsy/buol, read strictly
        source = f"ckpt_path={path}"
        module = stage3d_from_released(unwrap(ckpt, source), cfg, source)
        module.official_weights = True  # predict.py then pre-processes as demo.py does
        return module
    stage = ckpt.get(STAGE_KEY) if isinstance(ckpt, dict) else None
    if stage == "2d":
        raise CheckpointError(
            f"ckpt={path} is a 2D-stage checkpoint (Stage2D: the 2D model alone); predictions "
            "need a 3D-stage checkpoint, a run's model3d.ckpt or checkpoints_3d/last.ckpt"
        )
    if stage != "3d":
        raise CheckpointError(
            f"ckpt={path} was not written by buol's Stage3D (no "
            f"{STAGE_KEY!r}: '3d' entry); pass a run's model3d.ckpt"
        )
    saved = ckpt.get("hyper_parameters", {})
    stage3d = cfg.model.stage3d
    check_choices(saved, {k: stage3d[k] for k in ("grouping", "dataset")}, f"ckpt={path}",
                  hint=f" (model={cfg.model.name}); pass the run's model= / data=")  # fmt: skip
    # The stored 2D config reaches Stage3D as plain data, which checks it against this run's
    # (buol.safe_load.check_model_spec): given to Hydra, a `_target_` nested in it would be
    # instantiated.
    build = hydra.utils.instantiate(stage3d, _partial_=True)
    module = build(
        model2d_config=saved.get("model2d_config"),
        expected_model2d=model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True)),
    )
    try:
        module.load_state_dict(ckpt["state_dict"], strict=True)
    except (RuntimeError, KeyError) as err:
        raise CheckpointError(
            f"ckpt={path} does not fit model={cfg.model.name} with this data config: {err}"
        ) from err
    module.official_weights = bool(ckpt.get(OFFICIAL_KEY))  # python -m buol.official convert
    return module.eval()


def autocast(precision: str | int, device: torch.device):
    """The autocast context of a Lightning ``precision`` setting (as the test loop uses it)."""
    precision = str(precision)
    if precision in AUTOCAST:
        return torch.autocast(device.type, dtype=AUTOCAST[precision])
    if precision in FULL:
        return contextlib.nullcontext()
    raise ValueError(
        f"trainer.precision={precision!r} is not supported here; use one of "
        f"{sorted(AUTOCAST) + list(FULL)}"
    )


@torch.no_grad()
def infer(module, image: Tensor, intrinsic: Tensor, batch: dict | None = None) -> dict:
    """Panoptic prediction of a batch.

    Args:
        module: a ``Stage3D`` in eval mode.
        image: (B, 3, H, W) float in [0, 1] at the model's input size.
        intrinsic: (B, 3, 3) float camera at the lifting resolution (H / downsample).
        batch: the dataset batch, for a checkpoint that lifts the ground-truth 2D targets
            (``oracle2d``, a diagnostic): it reads them from there.

    Returns:
        ``frames``: per frame ``semantic`` / ``instance`` (G, G, G) int64 and ``geometry``
        (G, G, G) float32 TDF in voxels (``Stage3D.predict_panoptic``); ``pan2d``: per frame
        ``Panoptic2D``; ``depth``: (B, h, w) float metres; ``out2d``: the 2D model's outputs.
    """
    if module.reads_ground_truth and batch is None:
        raise CheckpointError(
            "this checkpoint lifts ground-truth 2D (model.stage3d.oracle2d or "
            "depth_error_scale, diagnostics): it predicts dataset frames only (input=data)"
        )
    out2d = module.outputs2d(image, batch)
    pan2d = module._panoptic2d(out2d)  # also for grouping=centers3d: the preview shows it
    extra = {}
    if module.lifting.mode == "instance":
        extra["instance2d"], extra["instance_class"] = module._instance_inputs(pan2d)
    lifted = module.lifting(
        depth=out2d["depth"], intrinsic=intrinsic, semantic2d=out2d["semantic2d"],
        occupancy2d=out2d.get("occupancy2d"), **extra,
    )  # fmt: skip
    outputs = {"out2d": out2d, "pan2d": pan2d, "lifted": lifted, "out3d": module.model(lifted)}
    frames = module.predict_panoptic({"image": image, "intrinsic": intrinsic}, outputs)
    depth = out2d["depth"].float().squeeze(1)
    return {"frames": frames, "pan2d": pan2d, "depth": depth, "out2d": out2d}
