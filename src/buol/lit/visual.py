"""Dashboards: PRQ by category as a wandb table / bar chart, and sample predictions as images.

Only wandb loggers receive these (CSV logs the same numbers as scalars); nothing here runs when
no wandb logger is configured.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from buol.classes import CATEGORY_NAMES

# One colour per category id 0..12 (0 = free space, black).
PALETTE = np.array(
    [
        [0, 0, 0],
        [174, 199, 232],
        [152, 223, 138],
        [31, 119, 180],
        [255, 187, 120],
        [188, 189, 34],
        [140, 86, 75],
        [255, 152, 150],
        [214, 39, 40],
        [197, 176, 213],
        [148, 103, 189],
        [196, 156, 148],
        [127, 127, 127],
    ],
    dtype=np.uint8,
)


def wandb_loggers(loggers: Sequence) -> list:
    return [lg for lg in loggers if type(lg).__name__ == "WandbLogger"]


def front_view(semantic: torch.Tensor) -> np.ndarray:
    """(G, G, G) int category volume -> (G, G, 3) uint8 image of the first label along depth.

    Axis 0 runs along -X and axis 1 along -Y, so both are reversed to look like the photo.
    """
    occupied = semantic > 0
    first = torch.where(
        occupied.any(-1), occupied.float().argmax(-1), torch.zeros_like(semantic[..., 0])
    )
    labels = torch.gather(semantic, -1, first[..., None])[..., 0]
    labels = labels.flip(0, 1).T  # rows = image rows (v), columns = image columns (u)
    return PALETTE[labels.clamp(0, len(PALETTE) - 1).cpu().numpy()]


def log_category_chart(loggers: Sequence, metrics: Mapping[str, float], prefix: str) -> None:
    """PRQ / RSQ / RRQ per category as a wandb Table and a PRQ bar chart."""
    targets = wandb_loggers(loggers)
    if not targets:
        return
    import wandb

    rows = [
        [name] + [float(metrics[f"{prefix}{m}/{name}"]) for m in ("prq", "rsq", "rrq")]
        for name in CATEGORY_NAMES.values()
        if f"{prefix}prq/{name}" in metrics
    ]
    table = wandb.Table(columns=["category", "prq", "rsq", "rrq"], data=rows)
    chart = wandb.plot.bar(table, "category", "prq", title=f"{prefix}PRQ by category")
    for lg in targets:
        lg.experiment.log({f"{prefix}category_table": table, f"{prefix}prq_by_category": chart})


def log_samples(
    loggers: Sequence, images: Sequence[np.ndarray], captions: Sequence[str], key: str
) -> None:
    """A few (H, W, 3) uint8 panels (input | predicted 3D | GT 3D front views) as wandb images."""
    targets = wandb_loggers(loggers)
    if not targets or not images:
        return
    import wandb

    for lg in targets:
        lg.experiment.log({key: [wandb.Image(im, caption=c) for im, c in zip(images, captions)]})
