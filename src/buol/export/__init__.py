"""Exporting panoptic volumes: PLY meshes, preview PNG, segments JSON, prediction ``.npz``."""

from buol.export.meshes import SurfaceMesh, surface_mesh
from buol.export.palette import category_colors, instance_colors
from buol.export.segments import segment_table
from buol.export.writer import export_frame, output_paths

__all__ = [
    "SurfaceMesh",
    "category_colors",
    "export_frame",
    "instance_colors",
    "output_paths",
    "segment_table",
    "surface_mesh",
]
