"""Writing the outputs of one frame, all or nothing.

Per frame ``NAME``: ``NAME.npz`` (``semantic`` uint8, ``instance`` int32, ``geometry`` float32
(G, G, G), the format ``python -m buol.evaluate`` reads), ``NAME_semantic.ply`` and
``NAME_instances.ply`` (``buol.export.meshes``), ``NAME.png`` (``buol.export.preview``) and
``NAME.json`` (segments, camera, grid). Every file is first written to a temporary file beside
it and renamed only once all of them are complete: a failure or an interrupt before that
leaves none of them.
"""

from __future__ import annotations

import io
import json
import logging
import os
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from buol.data.io import atomic_path
from buol.export.meshes import surface_mesh
from buol.export.palette import palette_table
from buol.export.preview import preview_png
from buol.export.segments import segment_table
from buol.geometry import FrustumGrid

log = logging.getLogger(__name__)


def output_paths(out_dir: Path, name: str) -> dict[str, Path]:
    """The files of frame ``name`` (may contain a ``scene/`` folder) under ``out_dir``."""
    base = Path(out_dir) / name
    return {
        "npz": base.with_name(base.name + ".npz"),
        "semantic_ply": base.with_name(base.name + "_semantic.ply"),
        "instances_ply": base.with_name(base.name + "_instances.ply"),
        "png": base.with_name(base.name + ".png"),
        "json": base.with_name(base.name + ".json"),
    }


def export_frame(
    out_dir: Path,
    name: str,
    *,
    volumes: dict[str, np.ndarray],
    grid: FrustumGrid,
    things: tuple[int, ...],
    image: np.ndarray,
    panoptic2d: tuple[np.ndarray, np.ndarray],
    depth: np.ndarray,
    meta: dict,
    level: float = 0.5,
    meshes: bool = True,
    preview: bool = True,
) -> dict[str, Path]:
    """Write the outputs of one frame atomically; returns the paths written.

    Args:
        volumes: ``semantic`` / ``instance`` (G, G, G) integer, ``geometry`` (G, G, G) float
            unsigned distance field, voxels.
        grid: the frame's frustum grid (camera at the lifting resolution).
        things: thing category ids.
        image: (H, W, 3) uint8 model input; panoptic2d: (h, w) semantic and instance ids;
            depth: (h, w) metres (for the preview).
        meta: extra JSON fields (input file, checkpoint, ...).
        level: iso-value of the meshes, voxels.
        meshes, preview: write the PLY files / the PNG.
    """
    semantic = np.asarray(volumes["semantic"])
    instance = np.asarray(volumes["instance"])
    geometry = np.asarray(volumes["geometry"], dtype=np.float32)
    paths = output_paths(out_dir, name)
    blobs: dict[str, bytes] = {"npz": _npz(semantic, instance, geometry)}
    mesh = None
    if meshes or preview:
        mesh = surface_mesh(geometry, semantic, instance, grid, level=level)
        # e.g. a prediction whose df stays above level; labels are only counted then
        if not len(mesh.vertices) and (labelled := semantic > 0).any():
            log.warning(
                "%s: %d labelled voxels but no mesh at level=%s voxels (their smallest distance "
                "is %.2f voxels); pass level=1.0 for meshes and a 3D preview",
                name, int(labelled.sum()), level, float(geometry[labelled].min()),
            )  # fmt: skip
    if meshes:
        blobs["semantic_ply"] = mesh.trimesh("semantic").export(file_type="ply")
        blobs["instances_ply"] = mesh.trimesh("instance").export(file_type="ply")
    if preview:
        blobs["png"] = preview_png(
            title=meta.get("title", name), image=image, semantic2d=panoptic2d[0],
            instance2d=panoptic2d[1], depth=depth, mesh=mesh, voxel_size=grid.voxel_size,
            labels_2d=meta.get("labels_2d", "2D panoptic (things by instance)"),
        )  # fmt: skip
    record = {
        **{k: v for k, v in meta.items() if k not in ("title", "labels_2d")},
        "camera": _camera(grid),
        "grid": {
            "grid_size": grid.grid_size,
            "voxel_size_m": grid.voxel_size,
            "depth_range_m": [grid.depth_min, grid.depth_max],
            "centre_voxels": [float(c) for c in grid.centre],
            "voxel_to_camera": "X = (c0 - i) * s, Y = (c1 - j) * s, Z = (k - c2) * s",
        },  # fmt: skip
        "mesh_level_voxels": level,
        "palette": palette_table(),
        "segments": segment_table(semantic, instance, grid, things),
    }
    blobs["json"] = json.dumps(record, indent=1).encode()
    umask = os.umask(0)
    os.umask(umask)
    with ExitStack() as stack:  # every file renamed into place only if all were written
        for key, blob in blobs.items():
            tmp = stack.enter_context(atomic_path(paths[key]))
            tmp.write_bytes(blob)
            tmp.chmod(0o666 & ~umask)  # the temporary file is private (0600); outputs are not
    return {k: paths[k] for k in blobs}


def _npz(semantic: np.ndarray, instance: np.ndarray, geometry: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, semantic=semantic.astype(np.uint8),
                        instance=instance.astype(np.int32), geometry=geometry)  # fmt: skip
    return buffer.getvalue()


def _camera(grid: FrustumGrid) -> dict:
    k = grid.intrinsics
    return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
            "height": k.height, "note": "pixels of the lifting resolution"}  # fmt: skip
