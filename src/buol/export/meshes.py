"""Meshes of a panoptic volume: marching cubes on the distance field, vertices in camera metres.

The surface is the ``level`` iso-surface of the unsigned distance field (voxels; 0.5 by
default: the middle of the ``df < 1`` shell that PRQ scores), found by
``skimage.measure.marching_cubes`` in voxel index coordinates and mapped to the camera by
``FrustumGrid.voxel_to_camera``::

    X = (c_x - i) * s,   Y = (c_y - j) * s,   Z = (k - c_z) * s     (metres; x right, y down)

Each vertex takes the labels of the nearest labelled voxel within ``label_radius`` voxels;
faces touching an unlabelled vertex are dropped, so the mesh shows the panoptic result only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from buol.export.palette import category_colors, instance_colors
from buol.geometry import FrustumGrid


@dataclass(frozen=True)
class SurfaceMesh:
    """A labelled triangle mesh.

    Attributes:
        vertices: (V, 3) float64 camera coordinates, metres.
        faces: (F, 3) int64 vertex indices (outward winding of marching cubes).
        normals: (V, 3) float64 unit vertex normals in camera coordinates.
        semantic, instance: (V,) int64 labels of each vertex's nearest labelled voxel.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray

    def trimesh(self, colors: str) -> trimesh.Trimesh:
        """The mesh coloured by ``"semantic"`` (category palette) or ``"instance"``."""
        if colors not in ("semantic", "instance"):
            raise ValueError(f"colors must be 'semantic' or 'instance', got {colors!r}")
        if not len(self.vertices):  # nothing reconstructed: a valid PLY with no vertices
            return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
        rgb = category_colors(self.semantic) if colors == "semantic" else instance_colors(
            self.instance)  # fmt: skip
        rgba = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=rgba, process=False)


def surface_mesh(
    geometry: np.ndarray,
    semantic: np.ndarray,
    instance: np.ndarray,
    grid: FrustumGrid,
    *,
    level: float = 0.5,
    label_radius: float = 2.0,
) -> SurfaceMesh:
    """The labelled ``level`` iso-surface of a panoptic volume.

    Args:
        geometry: (G, G, G) float unsigned distance field, voxels.
        semantic, instance: (G, G, G) integer categories and instance ids (0 = unlabelled).
        grid: the frustum grid of the volume (``grid.shape`` = G^3).
        level: iso-value, voxels.
        label_radius: how far (voxels) a vertex looks for a labelled voxel.

    Returns:
        The mesh; empty arrays when nothing is below ``level`` or nothing is labelled.
    """
    geometry = np.asarray(geometry, dtype=np.float32)
    if geometry.shape != grid.shape or semantic.shape != grid.shape:
        raise ValueError(f"volumes {geometry.shape} / {semantic.shape} do not match the grid "
                         f"{grid.shape}")  # fmt: skip
    labelled = np.argwhere(semantic > 0)
    inside = np.argwhere(geometry < level)
    if not len(labelled) or not len(inside):
        return _empty()
    # Marching cubes over the bounding box of the surface only (a few % of a 256^3 grid).
    lo = np.maximum(inside.min(0) - 2, 0)
    hi = np.minimum(inside.max(0) + 3, geometry.shape)
    box = geometry[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    try:
        verts, faces, normals, _ = marching_cubes(box, level=level)
    except (RuntimeError, ValueError):  # no crossing of the level (or a box under 2 voxels)
        return _empty()
    verts = verts.astype(np.float64) + lo
    distance, nearest = cKDTree(labelled).query(verts, distance_upper_bound=label_radius)
    found = np.isfinite(distance)
    keep = found[faces].all(axis=1)
    faces, used = _compact(faces[keep], len(verts))
    where = labelled[nearest[used]]
    flip = np.array([-1.0, -1.0, 1.0])  # d(camera)/d(index) of voxel_to_camera, per axis
    normals = normals[used].astype(np.float64) * flip
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return SurfaceMesh(
        vertices=grid.voxel_to_camera(verts[used]).numpy(),
        faces=faces,
        normals=normals,
        semantic=semantic[tuple(where.T)].astype(np.int64),
        instance=instance[tuple(where.T)].astype(np.int64),
    )


def _compact(faces: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Faces renumbered onto the vertices they use; returns (faces, used vertex indices)."""
    used = np.unique(faces)
    remap = np.full(count, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return remap[faces].astype(np.int64), used


def _empty() -> SurfaceMesh:
    zeros = np.zeros((0, 3))
    return SurfaceMesh(zeros, np.zeros((0, 3), np.int64), zeros, np.zeros(0, np.int64),
                       np.zeros(0, np.int64))  # fmt: skip
