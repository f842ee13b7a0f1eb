"""Pinhole camera intrinsics with the rescaling rule of the reference code.

Camera frame: x to the right, y down, z forward, metres; pixel (u, v) = (column, row) with
u = fx * X / Z + cx and v = fy * Y / Z + cy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics valid for an image of ``width`` x ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width < 2 or self.height < 2:
            raise ValueError(f"image size must be at least 2x2, got {self.width}x{self.height}")

    def rescale(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera for an image resized to ``width`` x ``height``.

        Follows ``adjust_intrinsic`` of both reference repositories: focal lengths scale with the
        size, principal points with (size - 1), i.e. pixel centres sit on integer coordinates.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=self.cx * (width - 1) / (self.width - 1),
            cy=self.cy * (height - 1) / (self.height - 1),
            width=width,
            height=height,
        )

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @classmethod
    def from_matrix(cls, matrix: np.ndarray, width: int, height: int) -> Intrinsics:
        """From a (3, 3) or (4, 4) matrix (Matterport stores 4 x 4) valid at width x height."""
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape not in {(3, 3), (4, 4)}:
            raise ValueError(f"intrinsic matrix must be 3x3 or 4x4, got shape {matrix.shape}")
        if not np.all(np.isfinite(matrix[:3, :3])):
            raise ValueError("intrinsic matrix contains NaN or inf")
        return cls(
            fx=float(matrix[0, 0]),
            fy=float(matrix[1, 1]),
            cx=float(matrix[0, 2]),
            cy=float(matrix[1, 2]),
            width=width,
            height=height,
        )


# The single intrinsic of every 3D-Front frame (60 degree horizontal field of view), at 320 x 240.
FRONT3D_INTRINSICS = Intrinsics(
    fx=277.1281435, fy=277.1281435, cx=159.5, cy=119.5, width=320, height=240
)
