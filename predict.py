"""Predict with a trained model: `python predict.py ckpt_path=PATH input=IMAGE_OR_FOLDER ...`.

`ckpt=PATH` is an alias of `ckpt_path=PATH`.

Writes per input NAME.npz (volumes, the format `python -m buol.evaluate` reads),
NAME_semantic.ply / NAME_instances.ply (meshes in camera metres), NAME.png (preview) and
NAME.json (segments). `input=data split=test` predicts every frame of a split; add
`export_gt=true` to export its ground truth instead. See README, "Your own photo".
"""

import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from buol.config_guard import ConfigRefused
from buol.predict.config import checkpoint_option, with_run_overrides
from buol.predict.run import predict, write_failures
from buol.safe_load import CheckpointError


@hydra.main(version_base="1.3", config_path="conf", config_name="predict")
def main(cfg: DictConfig) -> None:
    try:
        ckpt = checkpoint_option(cfg)  # ckpt_path=, or its alias ckpt=
        cfg = with_run_overrides(cfg, ckpt, "predict", list(HydraConfig.get().overrides.task))
        failures = predict(cfg)
    # A missing file or a run folder whose config would choose what gets built: the message
    # names the file (and the override); no trace.
    except (CheckpointError, ConfigRefused, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    write_failures(cfg.out, failures)
    if failures:
        for name, error in failures:
            print(f"error: {name}: {error}", file=sys.stderr)
        sys.exit(1)
    print(f"outputs in {cfg.out}")


if __name__ == "__main__":
    main()
