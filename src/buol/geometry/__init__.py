"""Camera intrinsics and the voxel grid of the camera frustum."""

from buol.geometry import lengths  # registers the config resolvers (buol.voxels, ...)
from buol.geometry.camera import FRONT3D_INTRINSICS, Intrinsics
from buol.geometry.frustum import FrustumGrid, VoxelProjection, paper_grid, scaled_grid

__all__ = [
    "FRONT3D_INTRINSICS",
    "FrustumGrid",
    "Intrinsics",
    "VoxelProjection",
    "paper_grid",
    "lengths",
    "scaled_grid",
]
