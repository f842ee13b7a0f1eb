"""The preview PNG of one prediction: input, 2D panoptic, depth, and the 3D result seen from
off the camera axis, coloured by semantics and by instance.

The 3D views splat the mesh vertices (shaded by their normals) into a z-buffer and matplotlib
lays out the figure. Drawing the ~40k triangles of a 64^3 mesh with mplot3d's
``Poly3DCollection`` took 2.1 s for the two views (measured), longer than the whole prediction.
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from buol.classes import CATEGORY_NAMES  # noqa: E402
from buol.export.meshes import SurfaceMesh  # noqa: E402
from buol.export.palette import category_colors, instance_colors  # noqa: E402
from buol.lit.visual import PALETTE  # noqa: E402

VIEW_YAW, VIEW_PITCH = 35.0, 25.0  # degrees: to the right of and above the camera


def view_rotation(yaw: float = VIEW_YAW, pitch: float = VIEW_PITCH) -> np.ndarray:
    """(3, 3) rotation of camera coordinates into a view turned ``yaw`` degrees about the
    vertical axis and tilted ``pitch`` degrees down onto the scene."""
    a, b = np.radians(yaw), np.radians(pitch)
    turn = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    tilt = np.array([[1, 0, 0], [0, np.cos(b), np.sin(b)], [0, -np.sin(b), np.cos(b)]])
    return tilt @ turn


def render_points(
    points: np.ndarray,
    colors: np.ndarray,
    normals: np.ndarray,
    *,
    size: tuple[int, int] = (400, 300),
    spacing: float = 0.12,
    rotation: np.ndarray | None = None,
) -> np.ndarray:
    """Orthographic view of coloured points with a z-buffer.

    Args:
        points: (N, 3) camera coordinates, metres (x right, y down, z forward).
        colors: (N, 3) uint8 RGB.
        normals: (N, 3) unit normals (two-sided Lambert shading).
        size: (W, H) of the image, pixels.
        spacing: point spacing, metres (each point covers a square of about this size).
        rotation: (3, 3) camera -> view rotation; default ``view_rotation()``.

    Returns:
        (H, W, 3) uint8, white background.
    """
    width, height = size
    image = np.full((height, width, 3), 255, dtype=np.uint8)
    if not len(points):
        return image
    rot = view_rotation() if rotation is None else rotation
    view = (points - points.mean(0)) @ rot.T
    lo, hi = view[:, :2].min(0), view[:, :2].max(0)
    scale = 0.92 * min(width / max(hi[0] - lo[0], 1e-6), height / max(hi[1] - lo[1], 1e-6))
    u = (view[:, 0] - (lo[0] + hi[0]) / 2) * scale + width / 2
    v = (view[:, 1] - (lo[1] + hi[1]) / 2) * scale + height / 2
    light = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])
    shade = 0.35 + 0.65 * np.abs((normals @ rot.T) @ light)
    rgb = (colors.astype(np.float64) * shade[:, None]).clip(0, 255).astype(np.uint8)
    radius = max(int(np.ceil(spacing * scale / 2)), 1)
    offsets = np.arange(-radius + 1, radius)
    du, dv = (g.reshape(-1) for g in np.meshgrid(offsets, offsets))
    uu = (np.floor(u)[:, None] + du).reshape(-1).astype(np.int64)
    vv = (np.floor(v)[:, None] + dv).reshape(-1).astype(np.int64)
    depth = np.repeat(view[:, 2], len(du))
    index = np.repeat(np.arange(len(points)), len(du))
    ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
    pixel = vv[ok] * width + uu[ok]
    order = np.lexsort((depth[ok], pixel))  # nearest point first within each pixel
    first = np.ones(len(order), dtype=bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    winner = order[first]
    image.reshape(-1, 3)[pixel[winner]] = rgb[index[ok][winner]]
    return image


def panoptic_colors(semantic: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """(h, w) 2D panoptic -> (h, w, 3) uint8: things by instance, stuff by category."""
    return np.where((instance > 0)[..., None], instance_colors(instance),
                    category_colors(semantic))  # fmt: skip


def preview_png(
    *,
    title: str,
    image: np.ndarray,
    semantic2d: np.ndarray,
    instance2d: np.ndarray,
    depth: np.ndarray,
    mesh: SurfaceMesh,
    voxel_size: float,
    labels_2d: str = "2D panoptic (things by instance)",
) -> bytes:
    """A 1280 x 720 PNG: input | 2D panoptic | depth, 3D by semantics | 3D by instance | legend.

    Args:
        image: (H, W, 3) uint8 model input.
        semantic2d, instance2d: (h, w) integer 2D panoptic (lifting resolution).
        depth: (h, w) float metres.
        mesh: the 3D result (``surface_mesh``).
        voxel_size: metres, sets the splat size.
    """
    fig, axes = plt.subplots(2, 3, figsize=(12.8, 7.2), dpi=100)
    fig.suptitle(title, fontsize=11)
    panels = [
        (image, "input"),
        (panoptic_colors(semantic2d, instance2d), labels_2d),
    ]
    for ax, (picture, name) in zip(axes[0], panels):
        ax.imshow(picture, interpolation="nearest")
        ax.set_title(name, fontsize=9)
    shown = axes[0, 2].imshow(depth, cmap="viridis", interpolation="nearest")
    axes[0, 2].set_title("depth (m)", fontsize=9)
    fig.colorbar(shown, ax=axes[0, 2], fraction=0.035)
    spacing = voxel_size * 1.2  # vertices sit up to a voxel apart: no gaps between splats
    for ax, colors, name in (
        (axes[1, 0], category_colors(mesh.semantic), "3D by category"),
        (axes[1, 1], instance_colors(mesh.instance), "3D by instance (stuff grey)"),
    ):
        ax.imshow(render_points(mesh.vertices, colors, mesh.normals, spacing=spacing),
                  interpolation="nearest")  # fmt: skip
        ax.set_title(f"{name}, {VIEW_YAW:.0f} deg right, {VIEW_PITCH:.0f} deg above", fontsize=9)
    present = sorted(set(np.unique(mesh.semantic).tolist()) | set(np.unique(semantic2d).tolist()))
    handles = [Patch(color=PALETTE[c] / 255, label=CATEGORY_NAMES[c]) for c in present if c > 0]
    axes[1, 2].legend(handles=handles, loc="center", fontsize=9, frameon=False, ncol=2)
    for ax in axes.reshape(-1):
        ax.set_xticks([])
        ax.set_yticks([])
    axes[1, 2].set_axis_off()
    fig.subplots_adjust(left=0.01, right=0.97, bottom=0.01, top=0.9, wspace=0.08, hspace=0.15)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()
