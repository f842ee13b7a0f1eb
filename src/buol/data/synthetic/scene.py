"""Procedural rooms: walls, floor, ceiling and furniture groups, plus camera sampling.

A room is the box [0, Lx] x [0, H] x [0, Lz] (world frame of ``primitives``: right-handed, y up).
Furniture comes in groups that make objects stand behind and beside each other (a dining table
with chairs around it, a sofa behind a coffee table next to a lamp, a bed between nightstands
carrying table lamps, a desk with its chair) plus single pieces against the walls. Thing
instance ids are distinct values in 1..24 per scene; walls get 2D ids 25..28, the floor 29,
the ceiling (semantic 0, 2D only) id 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from buol.classes import FLOOR, WALL
from buol.data.synthetic import furnish, shapes
from buol.data.synthetic.materials import room_materials
from buol.data.synthetic.primitives import Primitives

WALL_ID, FLOOR_ID = 25, 29
CANDIDATES = 4
# Walls and floor are thin slabs (version 3; 0.3 m before): 3D-Front's room surfaces are
# single faces, and the outer faces of thick slabs were labelled GT surface up to 0.6 m behind
# the room bound, beyond every lifting's reach (docs/scale.md).
WALL_THICKNESS = 0.02


@dataclass(frozen=True)
class Scene:
    """A furnished room.

    Attributes:
        primitives: every primitive of the room (world frame, metres).
        size: (Lx, H, Lz) room extent, metres.
        footprints: (T, 4) float64 world footprint boxes (x0, x1, z0, z1) of the T things.
        targets: (T, 3) float64 centres of the things' bounding boxes (camera aim points).
        light: (3,) float64 unit vector towards the directional light.
        ambient, diffuse, lamp: strengths of ambient, directional and ceiling point light.
    """

    primitives: Primitives
    size: tuple[float, float, float]
    footprints: np.ndarray
    targets: np.ndarray
    light: np.ndarray
    ambient: float
    diffuse: float
    lamp: float


@dataclass(frozen=True)
class Camera:
    """Pinhole camera pose: ``world = position + rotation @ camera`` (camera: x right, y down)."""

    position: np.ndarray
    rotation: np.ndarray

    @staticmethod
    def look(position: np.ndarray, yaw: float, pitch: float) -> Camera:
        """Camera at ``position`` heading ``yaw`` (0 = +z, pi/2 = +x), ``pitch`` > 0 looks down.

        The rotation is proper (det +1) in the right-handed world, so images are not mirrored.
        """
        cp, sp = np.cos(pitch), np.sin(pitch)
        forward = np.array([np.sin(yaw) * cp, -sp, np.cos(yaw) * cp])
        right = np.array([-np.cos(yaw), 0.0, np.sin(yaw)])
        down = np.cross(forward, right)
        return Camera(np.asarray(position, dtype=np.float64), np.stack((right, down, forward), 1))


def _shell(rng: np.random.Generator, size: tuple[float, float, float], ceiling: bool,
           thickness: float, colours: str) -> Primitives:
    """Four walls (each its own 2D instance, with a baseboard), the floor and the ceiling, as
    slabs ``thickness`` metres thick outside the room box."""
    lx, h, lz = size
    t = thickness
    materials = room_materials(rng, colours)
    b, bh = 0.015, rng.uniform(0.06, 0.1)
    # (x0, x1, z0, z1) of the walls at z = 0, x = Lx, z = Lz, x = 0 and of their baseboards
    walls = [(-t, lx + t, -t, 0.0), (lx, lx + t, 0.0, lz), (-t, lx + t, lz, lz + t),
             (-t, 0.0, 0.0, lz)]
    boards = [(0.0, lx, 0.0, b), (lx - b, lx, b, lz - b), (0.0, lx, lz - b, lz),
              (0.0, b, b, lz - b)]
    prims = []
    for n, ((x0, x1, z0, z1), (bx0, bx1, bz0, bz1)) in enumerate(zip(walls, boards)):
        parts = [shapes.box(x0, x1, 0.0, h, z0, z1, "wall"),
                 shapes.box(bx0, bx1, 0.0, bh, bz0, bz1, "baseboard")]
        prims.append(furnish.place_parts(parts, materials, 0.0, 0.0, 0.0, WALL, WALL_ID + n, rng))
    floor = [shapes.box(-t, lx + t, -t, 0.0, -t, lz + t, "floor")]
    prims.append(furnish.place_parts(floor, materials, 0.0, 0.0, 0.0, FLOOR, FLOOR_ID, rng))
    if ceiling:
        top = [shapes.box(-t, lx + t, h, h + t, -t, lz + t, "ceiling")]
        prims.append(furnish.place_parts(top, materials, 0.0, 0.0, 0.0, 0, 0, rng, solid=False))
    return Primitives.concat(prims)


def sample_scene(rng: np.random.Generator, ceiling: bool = True,
                 wall_thickness: float = WALL_THICKNESS, colours: str = "category") -> Scene:
    """A random furnished room (3.2-6 m square-ish, 2.5-3 m high) with random lighting, walls
    and floor ``wall_thickness`` metres thick, things in the colour scheme ``colours``."""
    size = (rng.uniform(3.2, 6.0), rng.uniform(2.5, 3.0), rng.uniform(3.2, 6.0))
    layout = furnish.furnish(rng, size, colours)
    elevation, azimuth = rng.uniform(0.5, 1.2), rng.uniform(-np.pi, np.pi)
    light = np.array([np.cos(elevation) * np.sin(azimuth), np.sin(elevation),
                      np.cos(elevation) * np.cos(azimuth)])
    return Scene(
        primitives=Primitives.concat([_shell(rng, size, ceiling, wall_thickness, colours)]
                                      + layout.prims),
        size=size,
        footprints=np.array(layout.boxes, dtype=np.float64).reshape(-1, 4),
        targets=np.array(layout.centres, dtype=np.float64).reshape(-1, 3),
        light=light,
        ambient=float(rng.uniform(0.3, 0.45)),
        diffuse=float(rng.uniform(0.35, 0.6)),
        lamp=float(rng.uniform(0.2, 0.5)),
    )


def sample_camera(rng: np.random.Generator, scene: Scene, tries: int = 50) -> Camera:
    """A camera inside the room aimed near a random thing: 1.2-5 m from it (the farthest of a
    few free draws), 1-1.9 m high, 0-43 degrees down, at least 35 cm from every footprint.

    Raises:
        RuntimeError: no free position in ``tries`` x ``CANDIDATES`` draws (an over-full room).
    """
    lx, h, lz = scene.size
    lo, hi = scene.footprints[:, [0, 2]] - 0.35, scene.footprints[:, [1, 3]] + 0.35
    target = scene.targets[rng.integers(len(scene.targets))]
    x = rng.uniform(0.3, lx - 0.3, size=(tries, CANDIDATES))
    z = rng.uniform(0.3, lz - 0.3, size=(tries, CANDIDATES))
    distance = np.hypot(target[0] - x, target[2] - z)
    inside = np.any((lo[:, 0] < x[..., None]) & (x[..., None] < hi[:, 0])
                    & (lo[:, 1] < z[..., None]) & (z[..., None] < hi[:, 1]), axis=-1)
    ok = ~inside & (distance >= 1.2) & (distance <= 5.0)
    rows = np.flatnonzero(ok.any(axis=1))
    if not len(rows):
        raise RuntimeError(f"no free camera position in {ok.size} draws in a room of {scene.size}")
    # Of the first row's free positions keep the farthest: wider views with more objects.
    row = rows[0]
    best = int(np.argmax(np.where(ok[row], distance[row], -1.0)))
    x, z, distance = x[row, best], z[row, best], float(distance[row, best])
    height = rng.uniform(1.0, min(1.9, h - 0.4))
    yaw = np.arctan2(target[0] - x, target[2] - z) + rng.normal(0, 0.3)
    pitch = np.clip(np.arctan2(height - target[1], distance) + rng.normal(0, 0.1), 0.0, 0.75)
    return Camera.look(np.array([x, height, z]), float(yaw), float(pitch))
