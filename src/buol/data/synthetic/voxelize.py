"""3D ground truth: exact unsigned distance to the primitives' surfaces, labels, loss weights.

The distance of a voxel centre to the union of the primitives' surfaces is the minimum over the
primitives of the distance to each surface (box: outside the Euclidean distance to the box,
inside the distance to the nearest face; cylinder alike), in voxel units. Only voxels within the
truncation of a primitive's bounding box are evaluated for it (a block of the grid, sliced, not
gathered), everything else keeps the truncation value. Voxel (i, j, k) sits at camera point
``FrustumGrid.voxel_to_camera`` ((c_x - i) s, (c_y - j) s, (k - c_z) s).
"""

from __future__ import annotations

import numpy as np

from buol.data.synthetic.primitives import BOX, SIGNS, Primitives
from buol.data.synthetic.scene import Camera

SURFACE = 1.0  # labelled voxels: distance below one voxel, as in 3D-Front


def voxel_affine(centre: np.ndarray, voxel_size: float, camera: Camera
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), axes (3, 3)): world point of voxel (i, j, k) = origin + axes @ (i, j, k)."""
    flip = np.array([-1.0, -1.0, 1.0])
    axes = voxel_size * camera.rotation * flip
    origin = camera.position - voxel_size * camera.rotation @ (np.asarray(centre) * flip)
    return origin, axes


def _blocks(prims: Primitives, origin: np.ndarray, axes: np.ndarray, voxel_size: float,
            lo: np.ndarray, hi: np.ndarray, margin: float):
    """Per primitive: the grid block that can lie within ``margin`` voxels of it, and the affine
    map voxel index -> local coordinates in voxel units.

    Returns (start (P, 3), stop (P, 3)) int64 index ranges (empty where stop <= start), base
    (P, 3) local coordinates of voxel (0, 0, 0) and basis (P, 3, 3) with
    ``local = base + basis @ (i, j, k)``.
    """
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    zero, one = np.zeros_like(c), np.ones_like(c)
    to_local = np.stack([np.stack([c, zero, -s], -1), np.stack([zero, one, zero], -1),
                         np.stack([s, zero, c], -1)], axis=1) / voxel_size  # (P, 3, 3)
    base = np.einsum("pab,pb->pa", to_local, origin - prims.centre)
    basis = to_local @ axes  # orthogonal: one voxel per grid step
    reach = prims.half / voxel_size + margin
    corners = (SIGNS * reach[:, None, :] - base[:, None, :]) @ basis  # basis^-1 = basis^T
    start = np.maximum(np.floor(corners.min(axis=1)).astype(np.int64), lo)
    stop = np.minimum(np.ceil(corners.max(axis=1)).astype(np.int64) + 1, hi + 1)
    return start, stop, base, basis


def _local_coordinates(start: np.ndarray, stop: np.ndarray, base: np.ndarray, basis: np.ndarray
                       ) -> list[np.ndarray]:
    """[lx, ly, lz], each (ni, nj, nk) float32, of the voxels of one block."""
    i, j, k = (np.arange(a, b, dtype=np.float64) for a, b in zip(start, stop))
    coords = []
    for row in range(3):
        plane = (base[row] + basis[row, 0] * i)[:, None] + basis[row, 1] * j
        line = (basis[row, 2] * k).astype(np.float32)
        coords.append(plane.astype(np.float32)[:, :, None] + line)
    return coords


def _surface_distance(kind: int, coords: list[np.ndarray], half: np.ndarray) -> np.ndarray:
    """Unsigned distance to a box or cylinder surface from local coordinates (in place)."""
    if kind == BOX:
        q = [np.subtract(np.abs(x, out=x), np.float32(h), out=x) for x, h in zip(coords, half)]
    else:
        radial = np.sqrt(coords[0] * coords[0] + coords[2] * coords[2])
        q = [np.subtract(radial, np.float32(half[0]), out=radial),
             np.subtract(np.abs(coords[1], out=coords[1]), np.float32(half[1]), out=coords[1])]
    inner = q[0].copy()
    for x in q[1:]:
        np.maximum(inner, x, out=inner)
    np.minimum(inner, 0, out=inner)  # -(distance to the nearest face) inside, 0 outside
    outer = None
    for x in q:
        np.maximum(x, 0, out=x)
        np.multiply(x, x, out=x)
        outer = x if outer is None else np.add(outer, x, out=outer)
    np.sqrt(outer, out=outer)
    return np.subtract(outer, inner, out=outer)


def distance_field(
    prims: Primitives,
    camera: Camera,
    *,
    centre: np.ndarray,
    voxel_size: float,
    grid_size: int,
    bounds: tuple[np.ndarray, np.ndarray],
    truncation: float = 12.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distance field of the primitives and the nearest primitive on the surface.

    Args:
        prims: the primitives to voxelise (world frame).
        camera: the frame's camera.
        centre: (3,) ``FrustumGrid.centre`` of the voxel <-> camera mapping.
        voxel_size: voxel edge, metres.
        grid_size: G.
        bounds: (lo, hi) (3,) int inclusive voxel index box to fill (the frustum's box).
        truncation: distance cap, voxels.

    Returns:
        (G, G, G) float32 distance in voxels, capped at ``truncation``, and (G, G, G) int64
        index of the nearest primitive where the distance is below 1 voxel (-1 elsewhere).
    """
    field = np.full((grid_size,) * 3, truncation, dtype=np.float32)
    nearest = np.full(field.shape, -1, dtype=np.int64)
    origin, axes = voxel_affine(centre, voxel_size, camera)
    lo, hi = (np.asarray(b, dtype=np.int64) for b in bounds)
    start, stop, base, basis = _blocks(prims, origin, axes, voxel_size, lo, hi, truncation)
    for i in np.flatnonzero(np.all(stop > start, axis=1)):
        coords = _local_coordinates(start[i], stop[i], base[i], basis[i])
        d = _surface_distance(int(prims.kind[i]), coords, prims.half[i] / voxel_size)
        slices = tuple(slice(a, b) for a, b in zip(start[i], stop[i]))
        view = field[slices]
        closer = d < view
        np.minimum(view, d, out=view)
        closer &= d < SURFACE
        nearest[slices][closer] = i
    return field, nearest


def weighting(field: np.ndarray, occluded: np.ndarray, frustum: np.ndarray,
              band: float = 3.0) -> np.ndarray:
    """(G, G, G) int16 loss weights in {1, 2, 5, 10}, like the 3D-Front files.

    Rule: 5 within ``band`` voxels of a surface, else 1; doubled where the voxel lies behind the
    visible surface along its pixel's ray (``occluded``: what the image cannot show); 1 outside
    the frustum.
    """
    weight = np.where(field < band, 5, 1).astype(np.int16)
    weight[occluded] *= 2
    weight[~frustum] = 1
    return weight
