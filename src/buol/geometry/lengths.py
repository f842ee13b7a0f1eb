"""Physical lengths (metres) -> whole voxels or depth planes of the grid in use.

The paper and the official code state their lengths in voxels of 3 cm or planes of 6 cm (TDF
truncation 3 voxels, surface band +-3 voxels, output region ~ +-4 voxels, multi-plane
occupancy dilation +-1 plane, lifting margins 3 and 5 planes). The configs hold these lengths
in metres (``conf/lengths/paper.yaml``) and convert them here, once, when the config is
resolved, so a 64^3 grid of 12 cm and the 256^3 grid of 3 cm apply the same physical rules;
components keep plain voxel / plane counts.

The one rounding rule: ``n = max(minimum, floor(length / unit + 1/2))``, i.e. the nearest
whole number of units, halves rounded up, and never below ``minimum`` (1 unless stated): a
length below one unit becomes one unit, so a rule of the paper never vanishes on a coarse
grid, it only gets coarser. At 3 cm voxels / 6 cm planes every official count comes back
exactly. The one length with a larger minimum is the truncation (``truncation_voxels``,
minimum 2 voxels): the grouping marks |TDF| < 1.5 voxels as surface and fills voxels of
negative occupancy with the truncation, so a truncation <= 1.5 would turn empty space into
surface.

Lengths that stay in voxels on purpose: the metric's surface threshold (|df| < 1) and the
grouping's (< 1.5) define which voxels the surface passes through at the evaluation
resolution, so they are resolution-relative by definition.

The OmegaConf resolvers ``buol.voxels``, ``buol.planes``, ``buol.kernel`` and
``buol.truncation`` wrap these functions for the configs; they are registered when
``buol.geometry`` is imported.
"""

from __future__ import annotations

import math

from omegaconf import OmegaConf

# Allowance for binary floating point: 0.09 / 0.03 = 2.9999999999999996 must count as 3.
_EPS = 1e-9
# The surface threshold of the grouping (buol-official-code.md §10): a truncation must exceed it.
MIN_TRUNCATION_VOXELS = 2


def to_units(length: float, unit: float, *, minimum: int = 1) -> int:
    """Whole units of a physical length (module docstring's rule).

    Args:
        length: metres, >= 0.
        unit: metres per unit (voxel edge or plane depth), > 0.
        minimum: smallest result.

    Returns:
        int, ``max(minimum, floor(length / unit + 1/2))``.
    """
    length, unit = float(length), float(unit)
    if unit <= 0 or length < 0 or not math.isfinite(length / unit):
        raise ValueError(f"need length >= 0 and unit > 0 metres, got {length}, {unit}")
    return max(int(minimum), math.floor(length / unit + 0.5 + _EPS))


def voxels(length: float, voxel_size: float, minimum: int = 1) -> int:
    """Metres -> voxels of ``voxel_size`` metres."""
    return to_units(length, voxel_size, minimum=minimum)


def planes(length: float, num_planes: int, plane_depth: float, minimum: int = 1) -> int:
    """Metres -> depth planes (M planes split [0, plane_depth) metres evenly)."""
    return to_units(length, float(plane_depth) / int(num_planes), minimum=minimum)


def kernel(radius: float, voxel_size: float) -> int:
    """Edge of the cubic dilation kernel of a radius in metres: 2 * voxels(radius) + 1 (>= 3)."""
    return 2 * voxels(radius, voxel_size) + 1


def truncation_voxels(length: float, voxel_size: float) -> int:
    """TDF truncation in voxels; at least ``MIN_TRUNCATION_VOXELS`` (module docstring)."""
    return voxels(length, voxel_size, minimum=MIN_TRUNCATION_VOXELS)


def _register() -> None:
    for name, fn in (("buol.voxels", voxels), ("buol.planes", planes), ("buol.kernel", kernel),
                     ("buol.truncation", truncation_voxels)):
        OmegaConf.register_new_resolver(name, fn, replace=True)


_register()
