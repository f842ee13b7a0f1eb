"""Vectorised ray casting of boxes and vertical cylinders: z-depth, hit primitive, normals.

Each primitive is intersected with all the rays of its screen rectangle at once (the projected
bounding box, or the whole image when the box straddles the camera plane), and a z-buffer keeps
the nearest hit. Pixel (u, v) samples the ray through (u + 0.5, v + 0.5), the centre of the
footprint that ``FrustumGrid`` assigns to it (a point projects to pixel (floor(u), floor(v))).
Rays are scaled to a camera-frame z of 1, so the ray parameter of a hit is its z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from buol.data.synthetic.primitives import BOX, Primitives, rotate_yaw
from buol.data.synthetic.scene import Camera
from buol.geometry import Intrinsics

EPS = 1e-6
NEAR = 1e-3  # corners closer to the camera plane than this force a whole-image rectangle


@dataclass(frozen=True)
class Hits:
    """Nearest hit per pixel.

    Attributes:
        depth: (H, W) float64 z-depth, metres; inf where the ray hits nothing.
        index: (H, W) int64 primitive index; -1 where nothing is hit.
        points: (H, W, 3) float64 world hit points (origin where nothing is hit).
    """

    depth: np.ndarray
    index: np.ndarray
    points: np.ndarray


def camera_rays(intrinsics: Intrinsics, camera: Camera) -> np.ndarray:
    """(3, H, W) float64 world directions of the pixel-centre rays, camera z component 1."""
    k = intrinsics
    u = (np.arange(k.width) + 0.5 - k.cx) / k.fx
    v = (np.arange(k.height) + 0.5 - k.cy) / k.fy
    r = camera.rotation
    return (r[:, 0, None, None] * u[None, None, :] + r[:, 1, None, None] * v[None, :, None]
            + r[:, 2, None, None])


def screen_rects(prims: Primitives, camera: Camera, intrinsics: Intrinsics) -> np.ndarray:
    """(P, 4) int64 pixel rectangles (v0, v1, u0, u1) that contain each primitive's image.

    Empty (v0 = v1) when the primitive is behind the camera or off screen; the whole image when
    its bounding box straddles the camera plane.
    """
    k = intrinsics
    cam = (prims.corners() - camera.position) @ camera.rotation  # (P, 8, 3) camera frame
    z = cam[..., 2]
    safe = np.maximum(z, NEAR)
    u, v = k.fx * cam[..., 0] / safe + k.cx, k.fy * cam[..., 1] / safe + k.cy
    rects = np.stack([np.floor(v.min(1)) - 1, np.ceil(v.max(1)) + 1,
                      np.floor(u.min(1)) - 1, np.ceil(u.max(1)) + 1], axis=1)
    limits = np.array([k.height, k.height, k.width, k.width])
    rects = np.clip(rects, 0, limits).astype(np.int64)
    straddle = np.any(z <= NEAR, axis=1)
    rects[straddle] = [0, k.height, 0, k.width]
    rects[np.all(z <= NEAR, axis=1)] = 0
    return rects


def _safe(d: np.ndarray) -> np.ndarray:
    """Directions with exact zeros nudged, so slab and cap divisions stay finite."""
    return np.where(np.abs(d) < 1e-12, 1e-12, d)


def _box(o: np.ndarray, d: list[np.ndarray], half: np.ndarray) -> np.ndarray:
    """Slab test in the box frame: entry ray parameter, inf on a miss."""
    near, far = None, None
    for a in range(3):
        da = _safe(d[a])
        h = np.copysign(half[a], da)
        lo, hi = (-h - o[a]) / da, (h - o[a]) / da
        near = lo if near is None else np.maximum(near, lo)
        far = hi if far is None else np.minimum(far, hi)
    return np.where((near <= far) & (near > EPS), near, np.inf)


def _cylinder(o: np.ndarray, d: list[np.ndarray], radius: float, half_height: float
              ) -> np.ndarray:
    """Vertical cylinder in its own frame: entry ray parameter (side or cap), inf on a miss."""
    ox, oy, oz = o
    dx, dy, dz = d
    a = np.maximum(dx * dx + dz * dz, 1e-18)
    b = 2.0 * (ox * dx + oz * dz)
    disc = b * b - 4.0 * a * (ox * ox + oz * oz - radius * radius)
    side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    ok = (disc >= 0) & (side > EPS) & (np.abs(oy + side * dy) <= half_height)
    t = np.where(ok, side, np.inf)
    if abs(oy) > half_height:  # only the cap facing the camera can be the entry point
        cap = (np.copysign(half_height, oy) - oy) / _safe(dy)
        cx, cz = ox + cap * dx, oz + cap * dz
        t = np.where((cap > EPS) & (cx * cx + cz * cz <= radius * radius), np.minimum(t, cap), t)
    return t


def intersect(prims: Primitives, index: int, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """(...,) ray parameter of the first hit of ``rays`` (3, ...) from ``origin`` with one
    primitive; inf on a miss."""
    o = prims.to_local(index, origin)
    c, s = np.cos(prims.yaw[index]), np.sin(prims.yaw[index])
    d = [c * rays[0] - s * rays[2], rays[1], s * rays[0] + c * rays[2]]
    half = prims.half[index]
    if prims.kind[index] == BOX:
        return _box(o, d, half)
    return _cylinder(o, d, half[0], half[1])


def raycast(prims: Primitives, camera: Camera, intrinsics: Intrinsics) -> Hits:
    """Render the nearest primitive of every pixel (z-buffer over per-primitive rectangles)."""
    rays = camera_rays(intrinsics, camera)
    depth = np.full((intrinsics.height, intrinsics.width), np.inf)
    index = np.full(depth.shape, -1, dtype=np.int64)
    for i, (v0, v1, u0, u1) in enumerate(screen_rects(prims, camera, intrinsics).tolist()):
        if v0 >= v1 or u0 >= u1:
            continue
        t = intersect(prims, i, camera.position, rays[:, v0:v1, u0:u1])
        view, ids = depth[v0:v1, u0:u1], index[v0:v1, u0:u1]
        closer = t < view
        view[closer] = t[closer]
        ids[closer] = i
    t = np.where(np.isfinite(depth), depth, 0.0)
    points = camera.position + np.moveaxis(t * rays, 0, -1)
    return Hits(depth=depth, index=index, points=points)


def pixel_groups(index: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """[(primitive, flat pixel indices)] for every primitive hit by at least one pixel."""
    flat = index.ravel()
    order = np.argsort(flat, kind="stable")
    values, starts = np.unique(flat[order], return_index=True)
    bounds = np.append(starts, len(flat))
    return [(int(p), order[bounds[n] : bounds[n + 1]]) for n, p in enumerate(values) if p >= 0]


def normals(prims: Primitives, hits: Hits) -> np.ndarray:
    """(H, W, 3) float64 world unit normals at the hit points (0 where nothing is hit)."""
    points = hits.points.reshape(-1, 3)
    out = np.zeros_like(points)
    for i, pixels in pixel_groups(hits.index):
        local = prims.to_local(i, points[pixels])
        half = prims.half[i]
        n = np.zeros_like(local)
        if prims.kind[i] == BOX:
            axis = np.argmax(np.abs(local) / half, axis=1)
            rows = np.arange(len(local))
            n[rows, axis] = np.sign(local[rows, axis])
        else:
            radial = np.hypot(local[:, 0], local[:, 2])
            cap = np.abs(local[:, 1]) / half[1] > radial / half[0]
            n[:, 0] = np.where(cap, 0.0, local[:, 0] / np.maximum(radial, 1e-12))
            n[:, 2] = np.where(cap, 0.0, local[:, 2] / np.maximum(radial, 1e-12))
            n[:, 1] = np.where(cap, np.sign(local[:, 1]), 0.0)
        out[pixels] = rotate_yaw(n, float(prims.yaw[i]))
    return out.reshape(hits.points.shape)
