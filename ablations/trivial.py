"""PRQ of the trivial baselines on a split, to put trained numbers in perspective.

    python -m ablations.trivial [hydra overrides of conf/train.yaml, e.g. data.limit_frames=50]

- ``empty``: predicts nothing (every voxel free space);
- ``majority_stuff_on_gt_surface``: the GT surface (oracle geometry) labelled entirely with the
  majority stuff class, wall; a generous version of "predict only the majority class";
- ``perfect``: the GT itself (must be 100: checks targets and metric agree).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from buol.classes import WALL

CONF = Path(__file__).resolve().parents[1] / "conf"


def baselines(overrides: list[str], split: str = "test") -> dict[str, dict[str, float]]:
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", overrides=["paths.output_dir=/tmp/buol-trivial", *overrides])
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()
    datamodule.setup("test" if split == "test" else "validate")
    loader = datamodule.test_dataloader() if split == "test" else datamodule.val_dataloader()
    metric = instantiate(cfg.model.stage3d.metric)
    metrics = {name: metric() for name in ("empty", "majority_stuff_on_gt_surface", "perfect")}
    for batch in loader:
        sem, ins = batch["semantic3d"], batch["instance3d"]
        geo, mask = batch["geometry"], batch["frustum_mask"]
        nothing = torch.zeros_like(sem)
        truncated = torch.full_like(geo, float(datamodule.grid.truncation))
        common = {"gt_distance": geo, "frustum_mask": mask}
        metrics["empty"].update(nothing, nothing, sem, ins, pred_distance=truncated, **common)
        wall = torch.where(sem > 0, WALL, 0)
        metrics["majority_stuff_on_gt_surface"].update(
            wall, nothing, sem, ins, pred_distance=geo, **common
        )
        metrics["perfect"].update(sem, ins, sem, ins, pred_distance=geo, **common)
    return {name: m.compute() for name, m in metrics.items()}


def main(argv: list[str] | None = None) -> int:
    results = baselines(list(sys.argv[1:] if argv is None else argv))
    print("| baseline | PRQ | RSQ | RRQ | PRQ_th | PRQ_st |\n|---|---|---|---|---|---|")
    for name, r in results.items():
        cells = " | ".join(f"{r[k]:.2f}" for k in ("prq", "rsq", "rrq", "prq_th", "prq_st"))
        print(f"| {name} | {cells} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
