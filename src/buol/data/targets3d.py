"""3D training targets: instance categories, instance voxels in the occupied band, offsets and
3D centers.

Voxel coordinates are array indices (i, j, k) of the (G, G, G) grid; pixel coordinates of a
voxel are the indices (row v, column u) of the lifting-image pixel it projects to
(``FrustumGrid.projection.pixel``: floor of the continuous projection), the same frame as the 2D
instance centers (mask means of pixel indices).
"""

from __future__ import annotations

import torch
from scipy.spatial import cKDTree

from buol.classes import FLOOR, NUM_LOGITS, VOID, WALL
from buol.data.targets2d import gaussian_heatmap, instance_centers
from buol.geometry import FrustumGrid


def instance_categories(
    semantic3d: torch.Tensor, instance3d: torch.Tensor, fallback: torch.Tensor
) -> torch.Tensor:
    """Category of each kept instance: majority 3D label of its voxels ignoring void, wall and
    floor (ties: smallest label), else ``fallback`` (its 2D class).

    Args:
        semantic3d: (G, G, G) int64 categories 0..12.
        instance3d: (G, G, G) int64 kept instance ids 1..K (before stuff voxels are zeroed).
        fallback: (K,) int64 2D classes.

    Returns:
        (K,) int64 categories.
    """
    count = fallback.shape[0]
    flat = instance3d.reshape(-1)
    sel = torch.nonzero(flat).squeeze(1)
    votes = torch.bincount(
        (flat[sel] - 1) * NUM_LOGITS + semantic3d.reshape(-1)[sel], minlength=count * NUM_LOGITS
    ).view(count, NUM_LOGITS)
    votes[:, [VOID, WALL, FLOOR]] = 0
    best = votes.argmax(dim=1)  # first maximum: ties -> smallest label
    return torch.where(votes.amax(dim=1) > 0, best, fallback)


def _coordinates(flat: torch.Tensor, g: int) -> torch.Tensor:
    """(N,) flat indices of a (g, g, g) grid -> (N, 3) int64 (i, j, k)."""
    return torch.stack((flat // (g * g), flat // g % g, flat % g), dim=1)


def instance_band(
    instance3d: torch.Tensor, labelled: torch.Tensor, occupied: torch.Tensor, *, radius: float
) -> torch.Tensor:
    """Spread instance ids from the labelled voxels over the occupied band.

    The stored labels sit on the surface (3D-Front: exactly df < 1 voxel) while occupancy is the
    wider band df < truncation. Every occupied voxel takes the instance of the nearest labelled
    voxel (Euclidean, within ``radius`` voxels; stuff and unkept labels give 0), so a band voxel
    next to a wall stays off the object. Labelled occupied voxels keep their own id.

    Args:
        instance3d: (G, G, G) int64 instance ids (0 = stuff / none) on labelled voxels.
        labelled: (G, G, G) bool voxels carrying a stored label (semantic > 0).
        occupied: (G, G, G) bool occupied voxels.
        radius: search radius, voxels.

    Returns:
        (G, G, G) int64 instance id of every occupied voxel (0 elsewhere).
    """
    flat_ids = instance3d.reshape(-1)
    out = torch.where(occupied & labelled, instance3d, 0)
    source = torch.nonzero(labelled.reshape(-1)).squeeze(1)
    target = torch.nonzero((occupied & ~labelled).reshape(-1)).squeeze(1)
    if source.numel() == 0 or target.numel() == 0 or not bool(flat_ids[source].any()):
        return out
    g = instance3d.shape[0]
    tree = cKDTree(_coordinates(source, g).numpy())
    _, nearest = tree.query(_coordinates(target, g).numpy(), distance_upper_bound=radius)
    nearest = torch.from_numpy(nearest)
    found = nearest < source.numel()  # cKDTree returns n for "none within radius"
    out.view(-1)[target[found]] = flat_ids[source[nearest[found]]]
    return out


def instance_targets_3d(
    members: torch.Tensor,
    centers2d: torch.Tensor,
    grid: FrustumGrid,
    *,
    sigma: float,
) -> dict[str, torch.Tensor]:
    """Offsets to the 2D center (BUOL), offsets and Gaussian heatmap at the 3D mean (BU-3D).

    For every instance voxel with a valid projection onto pixel (v, u):
    ``offset3d`` = (v_c - v, u_c - u, mean_k - k) with (v_c, u_c) the instance's 2D center in
    pixels at (h, w) and mean_k the mean k of the instance's voxels; ``offset3d_voxel`` =
    (mean - (i, j, k)) in voxels to the instance's 3D mean. ``center3d`` puts a Gaussian of
    ``sigma`` voxels at each instance's rounded 3D mean, max-combined.

    Args:
        members: (G, G, G) int64 instance id 1..K of each occupied voxel (``instance_band``).
        centers2d: (K, 2) float64 (row, col) 2D instance centers at the grid's image size.
        grid: the frustum grid.
        sigma: 3D center Gaussian sigma, voxels.

    Returns:
        ``offset3d`` (3, G, G, G), ``offset3d_weight`` (G, G, G), ``offset3d_voxel``
        (3, G, G, G), ``center3d`` (G, G, G); all float32.
    """
    count, n = centers2d.shape[0], grid.grid_size**3
    width = grid.intrinsics.width
    means = instance_centers(members, count)  # (K, 3), NaN for instances without voxels
    proj = grid.projection
    ids = members.reshape(-1)[proj.voxel]
    sel = ids > 0
    voxel, ids, pixel = proj.voxel[sel], ids[sel] - 1, proj.pixel[sel]
    ijk = grid.voxel_coordinates(voxel).double()
    offset = torch.zeros(3, n, dtype=torch.float32)
    offset[0, voxel] = (centers2d[ids, 0] - pixel // width).float()
    offset[1, voxel] = (centers2d[ids, 1] - pixel % width).float()
    offset[2, voxel] = (means[ids, 2] - ijk[:, 2]).float()
    offset_voxel = torch.zeros(3, n, dtype=torch.float32)
    offset_voxel[:, voxel] = (means[ids] - ijk).T.float()
    weight = torch.zeros(n, dtype=torch.float32)
    weight[voxel] = 1.0
    present = torch.isfinite(means).all(dim=1)
    return {
        "offset3d": offset.view(3, *grid.shape),
        "offset3d_weight": weight.view(grid.shape),
        "offset3d_voxel": offset_voxel.view(3, *grid.shape),
        "center3d": gaussian_heatmap(grid.shape, means[present], sigma),
    }
