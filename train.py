"""Train and test a panoptic 3D reconstruction variant: `python train.py model=buol`.

Runs the 2D stage (reused from the cache when a checkpoint trained with the same 2D config
exists), the 3D stage with the 2D model frozen, then the test split, and prints the PRQ table.
"""

# OpenMP keeps its default wait policy (idle threads spin briefly, then sleep): PASSIVE, set
# here before, slowed the 2D training step and did not speed up the 3D stage (docs/speed2d.md).
import hydra
from omegaconf import DictConfig

from buol.atomic import LockTimeout
from buol.data.dataset import FrameLoadError
from buol.data.io import DataError, original_message
from buol.data.synthetic.root import DatasetMismatch
from buol.pipeline import run
from buol.safe_load import CheckpointError

USER_ERRORS = (DataError, DatasetMismatch, FrameLoadError, FileNotFoundError, LockTimeout,
               CheckpointError)


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    try:
        return run(cfg)
    except USER_ERRORS as err:  # bad data, paths or locks: the message names the file; no trace
        raise SystemExit(f"error: {original_message(str(err))}") from None


if __name__ == "__main__":
    main()
