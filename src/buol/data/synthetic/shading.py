"""Procedural textures and Lambert shading of the ray-cast hits.

Textures are solid (functions of the hit point in the primitive's local frame, metres), so no
uv mapping is needed: wood grain along the longer horizontal axis, a fabric weave, floor planks
and tiles, multicoloured book spines and wallpaper stripes. Light: ambient + a directional light
+ a point light under the ceiling centre (Lambert, inverse-square-like falloff), soft contact
shadows on the floor around furniture; then a random exposure and Gaussian sensor noise.
"""

from __future__ import annotations

import numpy as np

from buol.classes import FLOOR
from buol.data.synthetic.primitives import (
    BOOKS,
    FABRIC,
    PLAIN,
    PLANKS,
    STRIPES,
    TILES,
    WOOD,
    Primitives,
)
from buol.data.synthetic.raycast import Hits, normals, pixel_groups
from buol.data.synthetic.scene import Scene


def _hash(n: np.ndarray, seed: float) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) per integer cell ``n`` (float array)."""
    x = np.sin(n * 12.9898 + seed * 78.233) * 43758.5453
    return x - np.floor(x)


def _pattern(code: int, local: np.ndarray, half: np.ndarray, scale: float, seed: float
             ) -> np.ndarray:
    """(N,) brightness factor, or (N, 3) colour factor for ``BOOKS``, at local points (N, 3)."""
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    if code == WOOD:
        along, across = (x, z) if half[0] >= half[2] else (z, x)
        phase = scale * (across + 0.6 * y + 0.04 * np.sin(2.3 * along + seed)) + seed
        return 0.82 + 0.18 * (0.5 + 0.5 * np.sin(2 * np.pi * phase)) ** 3
    if code == FABRIC:
        a, b = np.floor(scale * (x + z)), np.floor(scale * y)
        coarse = _hash(np.floor(0.15 * scale * (x + z)) * 3.0 + np.floor(0.15 * scale * y), seed)
        return 0.86 + 0.12 * _hash(a * 7.0 + b, seed) + 0.06 * coarse
    if code == PLANKS:
        row = np.floor(z * scale)
        column = np.floor(x / 1.4 + _hash(row, seed))
        seam = ((z * scale) % 1.0 < 0.06) | ((x / 1.4 + _hash(row, seed)) % 1.0 < 0.01)
        grain = 0.96 + 0.04 * np.sin(2 * np.pi * (40 * z + 0.3 * np.sin(3 * x)))
        return np.where(seam, 0.6, (0.8 + 0.3 * _hash(row * 31.0 + column, seed)) * grain)
    if code == TILES:
        gx, gz = x * scale, z * scale
        grout = (gx % 1.0 < 0.04) | (gz % 1.0 < 0.04)
        return np.where(grout, 0.65, 0.95 + 0.1 * _hash(np.floor(gx) * 17.0 + np.floor(gz), seed))
    if code == BOOKS:
        spine = np.floor(x * scale + seed)
        colour = np.stack([_hash(spine, seed + c) for c in range(3)], axis=-1)
        return 0.4 + 1.2 * colour
    if code == STRIPES:
        return 0.93 + 0.07 * (np.sin(2 * np.pi * scale * (x + z) + seed) > 0)
    if code == PLAIN:
        return 0.97 + 0.06 * _hash(np.floor(local * 12.0) @ [1.0, 57.0, 113.0], seed)
    raise ValueError(f"unknown texture code {code}")


def albedo(prims: Primitives, hits: Hits) -> np.ndarray:
    """(H, W, 3) float64 textured surface colour (0 where nothing is hit)."""
    points = hits.points.reshape(-1, 3)
    out = np.zeros_like(points)
    for i, pixels in pixel_groups(hits.index):
        local = prims.to_local(i, points[pixels])
        factor = _pattern(int(prims.texture[i]), local, prims.half[i],
                          float(prims.texture_scale[i]), float(prims.texture_seed[i]))
        out[pixels] = prims.colour[i] * (factor if factor.ndim == 2 else factor[:, None])
    return np.clip(out, 0.0, 1.0).reshape(hits.points.shape)


def contact_shadow(scene: Scene, hits: Hits, strength: float = 0.45, reach: float = 0.15
                   ) -> np.ndarray:
    """(H, W) float64 light factor: floor points under and next to furniture get darker,
    ``1 - strength * exp(-d / reach)`` with d the distance to the nearest footprint box."""
    factor = np.ones(hits.depth.shape)
    floor = (hits.index >= 0) & (scene.primitives.semantic[hits.index] == FLOOR)
    if not floor.any() or not len(scene.footprints):
        return factor
    x, z = hits.points[floor][:, 0, None], hits.points[floor][:, 2, None]
    x0, x1, z0, z1 = scene.footprints.T
    dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
    dz = np.maximum(np.maximum(z0 - z, z - z1), 0.0)
    factor[floor] = 1.0 - strength * np.exp(-np.hypot(dx, dz).min(axis=1) / reach)
    return factor


def shade(scene: Scene, hits: Hits, rng: np.random.Generator, noise: float = 0.012) -> np.ndarray:
    """(H, W, 3) uint8 image: albedo x (ambient + directional + point light) x contact shadow,
    exposure, noise."""
    prims = scene.primitives
    n = normals(prims, hits)
    colour = albedo(prims, hits) * contact_shadow(scene, hits)[..., None]
    lx, h, lz = scene.size
    to_lamp = np.array([lx / 2, h - 0.3, lz / 2]) - hits.points
    distance = np.linalg.norm(to_lamp, axis=-1, keepdims=True)
    lamp = np.clip(np.sum(n * to_lamp / distance, axis=-1, keepdims=True), 0, None)
    sun = np.clip(n @ scene.light, 0, None)[..., None]
    light = scene.ambient + scene.diffuse * sun + scene.lamp * lamp / (1.0 + (distance / 2.5) ** 2)
    image = colour * light * rng.uniform(0.9, 1.15)
    image = image + rng.normal(0.0, noise, image.shape)
    return np.round(np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)
