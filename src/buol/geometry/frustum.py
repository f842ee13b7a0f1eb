"""The voxel grid of the camera frustum, in the 3D-Front convention of the reference code.

A grid of ``grid_size``^3 voxels of ``voxel_size`` metres holds the part of the camera frustum
between ``depth_min`` and ``depth_max``. As in BUOL's back-projection (and the 3D-Front files as
stored), array axis 0 runs along -X (towards the image's left), axis 1 along -Y (towards the
image's top) and axis 2 along the depth:

    X = (c_x - i) * s,   Y = (c_y - j) * s,   Z = (k - c_z) * s        (metres)

where the centres ``c`` come from the frustum box: the corners of the image back-projected at
``depth_min`` and ``depth_max`` give the box (in voxels), centred in the grid with padding
(grid_size - box_size) / 2. At paper scale (256^3 of 3 cm, 160 x 120 lifting image) this gives
c = (127.75, 128.12, 22.17). A smaller grid over the same frustum (64^3 of 12 cm) uses the same
code path. Matterport volumes are stored mirrored in x and y; their loader flips them into this
convention.

Pixels: a voxel belongs to pixel (floor(u), floor(v)) when 0 <= u < W and 0 <= v < H, as in the
reference's mapping (coordinates floored).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from buol.geometry.camera import Intrinsics


@dataclass(frozen=True)
class VoxelProjection:
    """Where the frustum voxels project, for every voxel with a valid projection.

    Attributes:
        voxel: (N,) int64 flat index into the (G, G, G) grid (C order).
        pixel: (N,) int64 flat index ``v * W + u`` into the (H, W) image.
        depth: (N,) float32 camera z of the voxel, metres.
        plane: (N,) int64 multi-plane index of that depth, in [0, num_planes).
        u, v: (N,) float32 continuous pixel coordinates (before flooring).
    """

    voxel: torch.Tensor
    pixel: torch.Tensor
    depth: torch.Tensor
    plane: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor


@dataclass(frozen=True, eq=False)
class FrustumGrid:
    """Voxel grid of the camera frustum plus the multi-plane depth discretisation.

    Args:
        intrinsics: camera at the lifting resolution (the 2D model's output size).
        grid_size: voxels per axis (256 at paper scale).
        voxel_size: voxel edge, metres (0.03 at paper scale).
        depth_min, depth_max: depth range of the frustum, metres.
        num_planes: M, number of multi-plane occupancy planes (official code 100, paper 128).
        plane_depth: the planes split [0, plane_depth) metres evenly (official code 6.0 m).
        truncation: distance-field truncation after loading, voxels (3 in the reference).
    """

    intrinsics: Intrinsics
    grid_size: int = 256
    voxel_size: float = 0.03
    depth_min: float = 0.4
    depth_max: float = 6.0
    num_planes: int = 100
    plane_depth: float = 6.0
    truncation: float = 3.0

    def __post_init__(self) -> None:
        if not 0 < self.depth_min < self.depth_max:
            raise ValueError(
                f"need 0 < depth_min < depth_max, got {self.depth_min}, {self.depth_max}"
            )
        if self.num_planes < 1 or self.grid_size < 2 or self.voxel_size <= 0:
            raise ValueError("grid_size, voxel_size and num_planes must be positive")
        if np.any(self.box_size > self.grid_size):
            raise ValueError(
                f"frustum box {tuple(self.box_size)} voxels does not fit a {self.grid_size}^3 grid "
                f"of {self.voxel_size} m voxels; enlarge grid_size or voxel_size"
            )

    # ----------------------------------------------------------------- frustum box
    @cached_property
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        k = self.intrinsics
        corners = []
        for depth in (self.depth_min, self.depth_max):
            for u in (0.0, float(k.width)):
                for v in (0.0, float(k.height)):
                    x = (u - k.cx) * depth / k.fx
                    y = (v - k.cy) * depth / k.fy
                    corners.append((x, y, depth))
        pts = np.asarray(corners) / self.voxel_size
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return lo, np.ceil(hi - lo).astype(np.int64)

    @property
    def box_min(self) -> np.ndarray:
        """(3,) float64 frustum box minimum corner in camera coordinates, voxel units."""
        return self._box[0]

    @property
    def box_size(self) -> np.ndarray:
        """(3,) int64 frustum box size in voxels."""
        return self._box[1]

    @property
    def padding(self) -> np.ndarray:
        """(3,) float64 offset of the box inside the grid ((G - size) / 2, not floored)."""
        return (self.grid_size - self.box_size) / 2.0

    @cached_property
    def centre(self) -> np.ndarray:
        """(3,) float64 (c_x, c_y, c_z) of the voxel <-> camera mapping (module docstring)."""
        g, pad, lo = self.grid_size, self.padding, self.box_min
        return np.array([g - 1 - pad[0] + lo[0], g - 1 - pad[1] + lo[1], pad[2] + 1 - lo[2]])

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.grid_size,) * 3

    # ----------------------------------------------------------------- transforms
    def voxel_to_camera(self, ijk: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(..., 3) voxel coordinates (float or int) -> (..., 3) float64 camera points, metres."""
        ijk = torch.as_tensor(ijk).to(torch.float64)
        c = self.centre
        return torch.stack(
            (
                (c[0] - ijk[..., 0]) * self.voxel_size,
                (c[1] - ijk[..., 1]) * self.voxel_size,
                (ijk[..., 2] - c[2]) * self.voxel_size,
            ),
            dim=-1,
        )

    def camera_to_voxel(self, xyz: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(..., 3) camera points, metres -> (..., 3) float64 continuous voxel coordinates."""
        xyz = torch.as_tensor(xyz).to(torch.float64)
        c, s = self.centre, self.voxel_size
        return torch.stack(
            (c[0] - xyz[..., 0] / s, c[1] - xyz[..., 1] / s, xyz[..., 2] / s + c[2]), dim=-1
        )

    def camera_to_pixel(self, xyz: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) camera points -> ((..., 2) float64 pixel coordinates (u, v), (...,) depth z)."""
        xyz = torch.as_tensor(xyz).to(torch.float64)
        k = self.intrinsics
        z = xyz[..., 2]
        safe = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
        uv = torch.stack((k.fx * xyz[..., 0] / safe + k.cx, k.fy * xyz[..., 1] / safe + k.cy), -1)
        return uv, z

    def pixel_to_camera(
        self, uv: torch.Tensor | np.ndarray, depth: torch.Tensor | np.ndarray
    ) -> torch.Tensor:
        """(..., 2) pixel coordinates (u, v) and (...,) z-depth, metres -> (..., 3) camera xyz."""
        uv = torch.as_tensor(uv).to(torch.float64)
        z = torch.as_tensor(depth).to(torch.float64)
        k = self.intrinsics
        x = (uv[..., 0] - k.cx) * z / k.fx
        y = (uv[..., 1] - k.cy) * z / k.fy
        return torch.stack((x, y, z), dim=-1)

    def plane_index(self, depth: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(...,) depth, metres -> (...,) int64 plane index floor(d * M / plane_depth), clamped."""
        depth = torch.as_tensor(depth).to(torch.float64)
        plane = torch.floor(depth * self.num_planes / self.plane_depth).to(torch.int64)
        return plane.clamp_(0, self.num_planes - 1)

    def plane_depth_of(self, plane: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(...,) plane index -> (...,) float64 depth of the plane's near boundary, metres."""
        return torch.as_tensor(plane).to(torch.float64) * (self.plane_depth / self.num_planes)

    # ----------------------------------------------------------------- whole grid
    @cached_property
    def projection(self) -> VoxelProjection:
        """Projection of every voxel that satisfies the validity rule (cached, CPU tensors).

        Rule (BUOL's ``kept`` without the file mask): depth_min <= Z <= depth_max and the
        projection falls inside the image, 0 <= u < W, 0 <= v < H.
        """
        g = self.grid_size
        axis = torch.arange(g, dtype=torch.float64)
        c, s, k = self.centre, self.voxel_size, self.intrinsics
        # Separable: X depends on i only, Y on j, Z on k, so test each (i, j) column per depth.
        x, y, z = (c[0] - axis) * s, (c[1] - axis) * s, (axis - c[2]) * s
        zk = torch.nonzero((z >= self.depth_min) & (z <= self.depth_max)).squeeze(1)
        u = k.fx * x[:, None] / z[None, zk] + k.cx  # (G, K)
        v = k.fy * y[:, None] / z[None, zk] + k.cy
        ok_u, ok_v = (u >= 0) & (u < k.width), (v >= 0) & (v < k.height)
        valid = ok_u[:, None, :] & ok_v[None, :, :]  # (G, G, K)
        ii, jj, kk = torch.nonzero(valid, as_tuple=True)
        uu, vv, zz = u[ii, kk], v[jj, kk], z[zk[kk]]
        pixel = torch.floor(vv).long() * k.width + torch.floor(uu).long()
        voxel = (ii * g + jj) * g + zk[kk]
        return VoxelProjection(
            voxel=voxel,
            pixel=pixel,
            depth=zz.float(),
            plane=self.plane_index(zz),
            u=uu.float(),
            v=vv.float(),
        )

    def frustum_mask(self) -> torch.Tensor:
        """(G, G, G) bool: voxels whose projection is valid (see ``projection``).

        Generated from the intrinsics, so no ``frustum_mask.npz`` is needed. At paper scale it
        differs from the shipped 3D-Front file only on the file's one-voxel boundary band.
        """
        mask = torch.zeros(self.grid_size**3, dtype=torch.bool)
        mask[self.projection.voxel] = True
        return mask.view(self.shape)

    def voxel_coordinates(self, flat: torch.Tensor) -> torch.Tensor:
        """(N,) int64 flat voxel index -> (N, 3) int64 (i, j, k)."""
        g = self.grid_size
        return torch.stack((flat // (g * g), (flat // g) % g, flat % g), dim=-1)


def paper_grid(intrinsics: Intrinsics, **overrides) -> FrustumGrid:
    """The paper-scale grid (256^3 of 3 cm, 0.4-6 m, 100 planes of 6 cm)."""
    return FrustumGrid(intrinsics=intrinsics, **overrides)


def scaled_grid(intrinsics: Intrinsics, grid_size: int, **overrides) -> FrustumGrid:
    """A grid over the same 7.68 m cube with ``grid_size`` voxels per axis (64 -> 12 cm)."""
    return FrustumGrid(
        intrinsics=intrinsics, grid_size=grid_size, voxel_size=7.68 / grid_size, **overrides
    )
