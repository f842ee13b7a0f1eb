"""The category table shared by the data, the models and the PRQ metric.

Ids follow Dahnert et al.'s preprocessed 3D-Front / Matterport3D data: 0 is free space (void),
1-9 are things, 10-12 are stuff. Networks always predict ``NUM_LOGITS`` = 13 logits; a dataset
decides which categories are evaluated (3D-Front has no ceiling).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

NUM_LOGITS = 13
VOID = 0
WALL, FLOOR, CEILING = 10, 11, 12
LABEL_DIVISOR = 1000  # panoptic id = category * LABEL_DIVISOR + instance (reference convention)

CATEGORY_NAMES: dict[int, str] = {
    1: "cabinet",
    2: "bed",
    3: "chair",
    4: "sofa",
    5: "table",
    6: "desk",
    7: "dresser",
    8: "lamp",
    9: "other_furniture",
    10: "wall",
    11: "floor",
    12: "ceiling",
}


@dataclass(frozen=True)
class ClassTable:
    """Which categories exist, which are things and which are stuff.

    Attributes:
        things: thing category ids (instances are separated).
        stuff: stuff category ids (one segment per category and frame).
    """

    things: tuple[int, ...] = tuple(range(1, 10))
    stuff: tuple[int, ...] = (WALL, FLOOR)

    @property
    def categories(self) -> tuple[int, ...]:
        return self.things + self.stuff

    @property
    def num_logits(self) -> int:
        return NUM_LOGITS

    def name(self, category: int) -> str:
        return CATEGORY_NAMES[category]

    def is_thing(self, category: int) -> bool:
        return category in self.things


FRONT3D = ClassTable()
MATTERPORT = ClassTable(stuff=(WALL, FLOOR, CEILING))


def class_table(name: str) -> ClassTable:
    """The table of a dataset: ``"front3d"`` (also the synthetic benchmark) or ``"matterport"``."""
    tables = {"front3d": FRONT3D, "synthetic": FRONT3D, "matterport": MATTERPORT}
    if name not in tables:
        raise ValueError(f"unknown class table {name!r}; expected one of {sorted(tables)}")
    return tables[name]


def is_in(labels: torch.Tensor, values: tuple[int, ...]) -> torch.Tensor:
    """``torch.isin(labels, values)`` for integer category ids, by table lookup (one gather per
    element instead of a search); ids outside 0..max(values), negative ones too, are False."""
    top = max(values, default=-1) + 1
    table = torch.zeros(top + 1, dtype=torch.bool, device=labels.device)
    table[list(values)] = True
    return table[labels.clamp(0, top)] & (labels >= 0)
