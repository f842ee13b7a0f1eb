"""Score a trained model on a split: `python eval.py ckpt_path=PATH data=... split=test`.

Prints and saves (metrics.json, table.md in the output folder) the full PRQ table, per
category included, with the metric of the test loop of train.py; `save_predictions=DIR` also
writes each frame's .npz for `python -m buol.evaluate`.
"""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from buol.config_guard import ConfigRefused
from buol.predict.config import checkpoint_option, with_run_overrides
from buol.predict.run import evaluate_checkpoint
from buol.safe_load import CheckpointError


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> float:
    try:
        ckpt = checkpoint_option(cfg)  # ckpt_path=, or its alias ckpt=
        cfg = with_run_overrides(cfg, ckpt, "eval", list(HydraConfig.get().overrides.task))
        return evaluate_checkpoint(cfg)["test/prq"]
    # A missing file or a run folder whose config would choose what gets built: the message
    # names the file (and the override); no trace.
    except (CheckpointError, ConfigRefused, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    main()
