"""Solid primitives of a synthetic scene, stored as a struct of arrays.

World frame: metres, y up, the floor is the plane y = 0. A primitive is an oriented box or a
vertical (y-axis) cylinder, rotated by ``yaw`` about the vertical through its centre. Local
coordinates ``l`` relate to world coordinates ``w`` by ``w = centre + R_y(yaw) l`` with
``R_y(a) = [[cos a, 0, sin a], [0, 1, 0], [-sin a, 0, cos a]]`` (local +z is the object's front).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

BOX, CYLINDER = 0, 1
# Procedural textures, evaluated on local coordinates (solid textures need no uv mapping).
PLAIN, WOOD, FABRIC, PLANKS, TILES, BOOKS, STRIPES = range(7)
SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


@dataclass(frozen=True)
class Primitives:
    """P primitives.

    Attributes:
        kind: (P,) int64, ``BOX`` or ``CYLINDER``.
        centre: (P, 3) float64 world position, metres.
        half: (P, 3) float64 local half extents, metres (cylinder: radius, half height, radius).
        yaw: (P,) float64 rotation about the vertical, radians.
        semantic: (P,) int64 category id (0 = unlabelled, e.g. the ceiling).
        instance: (P,) int64 2D instance id (things share it with 3D; stuff has 3D id 0).
        solid: (P,) bool, part of the 3D ground truth (False for the ceiling, 2D only).
        colour: (P, 3) float64 albedo in [0, 1].
        texture: (P,) int64 texture code (``PLAIN`` ... ``STRIPES``).
        texture_scale: (P,) float64 pattern frequency, cycles per metre.
        texture_seed: (P,) float64 per-primitive pattern phase.
    """

    kind: np.ndarray
    centre: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    solid: np.ndarray
    colour: np.ndarray
    texture: np.ndarray
    texture_scale: np.ndarray
    texture_seed: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    def select(self, index: np.ndarray) -> Primitives:
        """The primitives at ``index`` (bool mask or int indices)."""
        return Primitives(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concat(parts: list[Primitives]) -> Primitives:
        names = [f.name for f in fields(Primitives)]
        return Primitives(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})

    def to_local(self, index: int, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> local coordinates of primitive ``index``, metres."""
        c, s = np.cos(self.yaw[index]), np.sin(self.yaw[index])
        rel = points - self.centre[index]
        x, y, z = rel[..., 0], rel[..., 1], rel[..., 2]
        return np.stack((c * x - s * z, y, s * x + c * z), axis=-1)

    def corners(self) -> np.ndarray:
        """(P, 8, 3) world corners of the primitives' local bounding boxes."""
        local = SIGNS * self.half[:, None, :]
        return rotate_yaw(local, self.yaw[:, None]) + self.centre[:, None, :]


def rotate_yaw(local: np.ndarray, yaw: float | np.ndarray) -> np.ndarray:
    """(..., 3) local vectors -> world orientation (``R_y(yaw) l``); ``yaw`` broadcasts."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y, z = local[..., 0], local[..., 1], local[..., 2]
    return np.stack((c * x + s * z, y, -s * x + c * z), axis=-1)
