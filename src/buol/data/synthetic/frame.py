"""One frame of the synthetic benchmark: camera, 2D renders and 3D ground truth as arrays.

A frame is accepted when 90 % of its pixels see a surface inside the depth range, 1 to 12 thing
instances are visible, the largest covers 2 % of the image, and the visible things are exactly
the things with labelled voxels in the frustum (as in the 3D-Front frames Dahnert et al. kept,
whose 2D and 3D instance sets agree); otherwise the camera is drawn again from the same frame
generator. Things hidden in 2D are left out of the 3D ground truth; their removal changes no
pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from buol.data.synthetic.raycast import raycast
from buol.data.synthetic.scene import Camera, Scene, sample_camera
from buol.data.synthetic.shading import shade
from buol.data.synthetic.voxelize import distance_field, weighting
from buol.geometry import FRONT3D_INTRINSICS, FrustumGrid, Intrinsics

MAX_INSTANCES = 12
MIN_VALID_PIXELS = 0.9
MIN_LARGEST_THING = 0.02  # of the image: a frame is about furniture, not a sliver at its edge


@dataclass(frozen=True)
class FrameSetup:
    """Camera and voxel grid shared by every frame of a dataset.

    Args:
        image_size: (W, H) of the rendered images.
        grid_size: G voxels per axis.
        voxel_size: voxel edge, metres.
        depth_min, depth_max: depth range of the frustum, metres.
        truncation: distance-field cap in the files, voxels (12 in 3D-Front).
        ceiling: render a ceiling (2D only, semantic 0).
    """

    image_size: tuple[int, int]
    grid_size: int
    voxel_size: float
    depth_min: float = 0.4
    depth_max: float = 6.0
    truncation: float = 12.0
    ceiling: bool = True

    @cached_property
    def intrinsics(self) -> Intrinsics:
        """The 3D-Front camera (60 degree horizontal field of view) at the image size."""
        return FRONT3D_INTRINSICS.rescale(*self.image_size)

    @cached_property
    def grid(self) -> FrustumGrid:
        """The grid at the lifting resolution (W/2, H/2) of the training pipeline; it fixes the
        voxel <-> camera mapping (its centre depends slightly on the resolution)."""
        width, height = self.image_size
        return FrustumGrid(intrinsics=FRONT3D_INTRINSICS.rescale(width // 2, height // 2),
                           grid_size=self.grid_size, voxel_size=self.voxel_size,
                           depth_min=self.depth_min, depth_max=self.depth_max)

    @cached_property
    def frustum(self) -> np.ndarray:
        """(G, G, G) bool frustum mask (``FrustumGrid.frustum_mask`` at the lifting size)."""
        return self.grid.frustum_mask().numpy()

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Inclusive voxel index box of the frustum mask."""
        inside = np.argwhere(self.frustum)
        return inside.min(axis=0), inside.max(axis=0)

    @cached_property
    def projection(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(voxel, pixel, depth): flat index, full-size pixel (floor of the projection) and z in
        metres of every frustum voxel that projects into the full-size image."""
        voxel = np.flatnonzero(self.frustum)
        ijk = np.stack(np.unravel_index(voxel, self.frustum.shape), axis=-1)
        xyz = self.grid.voxel_to_camera(ijk).numpy()
        k = self.intrinsics
        u = np.floor(k.fx * xyz[:, 0] / xyz[:, 2] + k.cx).astype(np.int64)
        v = np.floor(k.fy * xyz[:, 1] / xyz[:, 2] + k.cy).astype(np.int64)
        inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        return voxel[inside], (v * k.width + u)[inside], xyz[inside, 2]


@dataclass(frozen=True)
class Frame:
    """The arrays of one frame, in file layout and dtype.

    Attributes:
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 z-depth, metres (0 where nothing is hit).
        segmap: (H, W, 2) uint32 semantic id, instance id.
        geometry: (G, G, G) float64 unsigned distance, voxels, capped at the truncation.
        segmentation: (2, G, G, G) int32 semantic id, instance id (0 for stuff).
        weighting: (G, G, G) int16 loss weights in {1, 2, 5, 10}.
        camera: the pose the frame was rendered from.
    """

    rgb: np.ndarray
    depth: np.ndarray
    segmap: np.ndarray
    geometry: np.ndarray
    segmentation: np.ndarray
    weighting: np.ndarray
    camera: Camera


def _thing(semantic: np.ndarray) -> np.ndarray:
    return (semantic >= 1) & (semantic <= 9)


def try_frame(scene: Scene, camera: Camera, rng: np.random.Generator, setup: FrameSetup
              ) -> Frame | None:
    """Render and voxelise one view; None when it breaks an acceptance rule (module docstring)."""
    prims = scene.primitives
    hits = raycast(prims, camera, setup.intrinsics)
    hit = hits.index >= 0
    semantic2d = np.where(hit, prims.semantic[hits.index], 0)
    instance2d = np.where(hit, prims.instance[hits.index], 0)
    in_range = (hits.depth >= setup.depth_min) & (hits.depth <= setup.depth_max)
    visible, pixels = np.unique(instance2d[_thing(semantic2d)], return_counts=True)
    if (in_range.mean() < MIN_VALID_PIXELS or not 1 <= len(visible) <= MAX_INSTANCES
            or pixels.max() < MIN_LARGEST_THING * hit.size):
        return None

    keep = prims.solid & (~_thing(prims.semantic) | np.isin(prims.instance, visible))
    solid = prims.select(keep)
    field, nearest = distance_field(
        solid, camera, centre=setup.grid.centre, voxel_size=setup.voxel_size,
        grid_size=setup.grid_size, bounds=setup.bounds, truncation=setup.truncation,
    )
    field[~setup.frustum] = setup.truncation
    nearest[~setup.frustum] = -1
    labelled = nearest >= 0
    semantic3d = np.where(labelled, solid.semantic[nearest], 0)
    instance3d = np.where(labelled & _thing(semantic3d), solid.instance[nearest], 0)
    if not np.array_equal(np.unique(instance3d[instance3d > 0]), visible):
        return None

    voxel, pixel, z = setup.projection
    occluded = np.zeros(field.size, dtype=bool)
    occluded[voxel] = z > hits.depth.ravel()[pixel]
    depth = np.where(hit, hits.depth, 0.0).astype(np.float32)
    return Frame(
        rgb=shade(scene, hits, rng),
        depth=depth,
        segmap=np.stack((semantic2d, instance2d), axis=-1).astype(np.uint32),
        geometry=field.astype(np.float64),
        segmentation=np.stack((semantic3d, instance3d)).astype(np.int32),
        weighting=weighting(field, occluded.reshape(field.shape), setup.frustum),
        camera=camera,
    )


def render_frame(scene: Scene, rng: np.random.Generator, setup: FrameSetup, attempts: int = 50
                 ) -> Frame:
    """A frame of ``scene`` from a random camera drawn with ``rng`` (redrawn until accepted).

    Raises:
        RuntimeError: no camera in ``attempts`` draws gives an acceptable frame.
    """
    for _ in range(attempts):
        frame = try_frame(scene, sample_camera(rng, scene), rng, setup)
        if frame is not None:
            return frame
    raise RuntimeError(f"no acceptable camera in {attempts} draws for a room of size {scene.size}")
