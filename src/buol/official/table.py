"""One row of the declared key table between a released BUOL state dict and buol's.

The table is the single place that says where each released tensor goes: ``table2d()`` for
``bb2d.*``, ``bu2d.*`` and ``depth.*``, ``table3d()`` (``buol.official.table3d``) for ``bb3d.*``
and ``bu3d.*``. ``layout`` names the re-layout between the two shapes, a key of
``buol.official.relayout.LAYOUTS``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Entry:
    """One released tensor.

    Attributes:
        official: its key in the released state dict (``"bb3d.conv1.kernel"``), no ``module.``.
        buol: its key in ``buol.lit.Stage3D.state_dict()`` (``"model2d.…"``, ``"model.…"``), or
            ``None`` for a fixed tensor buol computes instead (checked, not loaded).
        layout: re-layout name in ``buol.official.relayout.LAYOUTS`` (``"same"``: identical shape).
    """

    official: str
    buol: str | None
    layout: str = "same"
