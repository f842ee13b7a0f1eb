"""Colours of the exported meshes and previews.

Categories use ``buol.lit.visual.PALETTE`` (the wandb sample views' colours), one RGB row per
category id 0..12. Thing instances cycle through matplotlib's ``tab20`` by id (id 1 is the
first colour); stuff in the instance mesh is light grey.
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps

from buol.classes import CATEGORY_NAMES
from buol.lit.visual import PALETTE

STUFF_GREY = np.array([200, 200, 200], dtype=np.uint8)
INSTANCE_COLORS = (np.asarray(colormaps["tab20"].colors) * 255).round().astype(np.uint8)


def category_colors(semantic: np.ndarray) -> np.ndarray:
    """(...) integer categories 0..12 -> (..., 3) uint8 RGB of ``PALETTE``."""
    semantic = np.asarray(semantic)
    if semantic.size and (semantic.min() < 0 or semantic.max() >= len(PALETTE)):
        raise ValueError(f"categories must be 0..{len(PALETTE) - 1}")
    return PALETTE[semantic]


def instance_colors(instance: np.ndarray) -> np.ndarray:
    """(...) integer instance ids -> (..., 3) uint8: ``tab20`` by id, grey for id 0 (stuff)."""
    instance = np.asarray(instance)
    colors = INSTANCE_COLORS[(np.maximum(instance, 1) - 1) % len(INSTANCE_COLORS)]
    return np.where((instance > 0)[..., None], colors, STUFF_GREY)


def palette_table() -> list[dict]:
    """The category palette as rows (id, name, rgb) for documentation and the JSON files."""
    return [{"id": c, "name": n, "rgb": PALETTE[c].tolist()} for c, n in CATEGORY_NAMES.items()]
