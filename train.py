"""Train and test a panoptic 3D reconstruction variant: `python train.py model=buol`.

Runs the 2D stage (reused from the cache when a checkpoint trained with the same 2D config
exists), the 3D stage with the 2D model frozen, then the test split, and prints the PRQ table.
"""

import hydra
from omegaconf import DictConfig

from buol.pipeline import run


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    return run(cfg)


if __name__ == "__main__":
    main()
