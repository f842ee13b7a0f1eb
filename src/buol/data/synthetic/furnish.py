"""Furniture placement: groups of objects that stand behind and beside each other.

Groups: a dining table with a matching set of chairs around it, a sofa against a wall behind a
coffee table next to a floor lamp, a bed between nightstands carrying table lamps, a desk with
its chair (and sometimes a table lamp); then single pieces, most against a wall. Objects are
placed by rejection on their world footprint boxes (5 cm clearance), except where a group wants
contact (chairs pushed under their table, lamps on furniture).
"""

from __future__ import annotations

import numpy as np

from buol.data.synthetic import shapes
from buol.data.synthetic.materials import Material, instance_materials
from buol.data.synthetic.primitives import Primitives, rotate_yaw

MAX_THINGS = 12
THING_IDS = np.arange(1, 25)
# Odds of the categories 1..9 for single pieces; groups already bring chairs, tables, sofas, beds.
SINGLE_ODDS = np.array([0.12, 0.06, 0.06, 0.06, 0.06, 0.1, 0.22, 0.1, 0.22])


def place_parts(parts: list[shapes.Part], materials: dict[str, Material], x: float, z: float,
                yaw: float, semantic: int, instance: int, rng: np.random.Generator,
                solid: bool = True) -> Primitives:
    """Parts in an object frame -> world primitives at (x, 0, z) rotated by ``yaw``."""
    n = len(parts)
    centre = rotate_yaw(np.array([p.centre for p in parts], dtype=np.float64), yaw)
    mats = [materials[p.role] for p in parts]
    return Primitives(
        kind=np.array([p.kind for p in parts], dtype=np.int64),
        centre=centre + np.array([x, 0.0, z]),
        half=np.array([p.half for p in parts], dtype=np.float64),
        yaw=np.full(n, float(yaw)),
        semantic=np.full(n, semantic, dtype=np.int64),
        instance=np.full(n, instance, dtype=np.int64),
        solid=np.full(n, solid),
        colour=np.array([m[0] for m in mats], dtype=np.float64),
        texture=np.array([m[1] for m in mats], dtype=np.int64),
        texture_scale=np.array([m[2] for m in mats], dtype=np.float64),
        texture_seed=rng.uniform(0, 100, n),
    )


class Layout:
    """Furniture placement with footprint collision checks."""

    def __init__(self, rng: np.random.Generator, size: tuple[float, float, float],
                 colours: str = "category") -> None:
        self.rng, self.size, self.colours = rng, size, colours
        self.ids = list(rng.permutation(THING_IDS)[:MAX_THINGS])
        self.boxes: list[tuple[float, float, float, float]] = []
        self.tops: list[float] = []
        self.centres: list[tuple[float, float, float]] = []
        self.prims: list[Primitives] = []

    def full(self) -> bool:
        return not self.ids

    def place(self, category: int, parts: list[shapes.Part], x: float, z: float, yaw: float,
              ignore: tuple[int, ...] = (), materials: dict[str, Material] | None = None
              ) -> int | None:
        """Add an object if it fits in the room and overlaps nothing (but the objects of
        ``ignore``); its index or None. ``materials`` reuses the colours of a matching set."""
        if self.full():
            return None
        hx, hz, top = shapes.footprint(parts)
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        ax, az = c * hx + s * hz, s * hx + c * hz
        lx, _, lz = self.size
        if x - ax < 0.02 or z - az < 0.02 or x + ax > lx - 0.02 or z + az > lz - 0.02:
            return None
        new = (x - ax, x + ax, z - az, z + az)
        for n, (x0, x1, z0, z1) in enumerate(self.boxes):
            if n not in ignore and new[0] < x1 + 0.05 and x0 < new[1] + 0.05 and \
                    new[2] < z1 + 0.05 and z0 < new[3] + 0.05:
                return None
        materials = materials or instance_materials(self.rng, category, self.colours)
        self.prims.append(place_parts(parts, materials, x, z, yaw, category, int(self.ids.pop()),
                                      self.rng))
        self.boxes.append(new)
        self.tops.append(top)
        self.centres.append((x, top / 2, z))
        return len(self.boxes) - 1

    def against_wall(self, category: int, parts: list[shapes.Part], wall: int | None = None,
                     along: float | None = None) -> tuple[int | None, tuple[float, float, float]]:
        """Place with the back (-z) to a wall; returns (index, (x, z, yaw))."""
        rng = self.rng
        wall = int(rng.integers(4)) if wall is None else wall
        hx, hz, _ = shapes.footprint(parts)
        lx, _, lz = self.size
        length = lx if wall % 2 == 0 else lz
        if length < 2 * hx + 0.1:
            return None, (0.0, 0.0, 0.0)
        t = rng.uniform(hx + 0.05, length - hx - 0.05) if along is None else along
        gap = hz + rng.uniform(0.03, 0.1)
        x, z, yaw = [(t, gap, 0.0), (lx - gap, t, -np.pi / 2), (t, lz - gap, np.pi),
                     (gap, t, np.pi / 2)][wall]
        yaw += rng.normal(0, 0.03)
        return self.place(category, parts, x, z, yaw), (x, z, yaw)

    def free(self, category: int, parts: list[shapes.Part], yaw: float | None = None):
        """Place anywhere (20 tries); returns (index, (x, z, yaw))."""
        rng, (lx, _, lz) = self.rng, self.size
        for _ in range(20):
            a = rng.uniform(-np.pi, np.pi) if yaw is None else yaw + rng.normal(0, 0.1)
            x, z = rng.uniform(0.3, lx - 0.3), rng.uniform(0.3, lz - 0.3)
            index = self.place(category, parts, x, z, a)
            if index is not None:
                return index, (x, z, a)
        return None, (0.0, 0.0, 0.0)

    def beside(self, anchor: tuple[float, float, float], local_x: float, local_z: float
               ) -> tuple[float, float]:
        """World (x, z) of an offset in the frame of an object placed at ``anchor``."""
        x, z, yaw = anchor
        dx, _, dz = rotate_yaw(np.array([local_x, 0.0, local_z]), yaw)
        return x + dx, z + dz

    def table_lamp(self, anchor: tuple[float, float, float], index: int, local_x: float,
                   local_z: float) -> None:
        """A table lamp standing on the object ``index`` placed at ``anchor``."""
        x, z = self.beside(anchor, local_x, local_z)
        lamp = shapes.lamp(self.rng, base=self.tops[index], table_lamp=True)
        self.place(8, lamp, x, z, self.rng.uniform(-np.pi, np.pi), ignore=(index,))


def dining(layout: Layout) -> None:
    """A table with a matching set of chairs, some pushed under it."""
    rng = layout.rng
    table = shapes.table(rng, coffee=False)
    index, anchor = layout.free(5, table, yaw=float(rng.choice([0.0, np.pi / 2])))
    if index is None:
        return
    hx, hz, _ = shapes.footprint(table)
    chair = shapes.chair(rng)
    materials = instance_materials(rng, 3, layout.colours)
    _, cz, _ = shapes.footprint(chair)
    # (normal, half extent along it, side length, chair yaw relative to the table)
    sides = [((0, 1), hz, 2 * hx, np.pi), ((0, -1), hz, 2 * hx, 0.0),
             ((1, 0), hx, 2 * hz, -np.pi / 2), ((-1, 0), hx, 2 * hz, np.pi / 2)]
    chairs = int(rng.integers(2, 5))
    for side in rng.permutation(4):
        (nx, nz), extent, length, turn = sides[side]
        slots = [-length / 4, length / 4] if length > 1.4 and rng.random() < 0.5 else [0.0]
        for slot in slots[:chairs]:
            chairs -= 1
            distance = extent + cz - rng.uniform(0.0, 0.12)
            lx, lz = nx * distance + nz * slot, nz * distance + nx * slot
            x, z = layout.beside(anchor, lx, lz)
            layout.place(3, chair, x, z, anchor[2] + turn + rng.normal(0, 0.12), ignore=(index,),
                         materials=materials)


def living(layout: Layout) -> None:
    """A sofa against a wall, a coffee table in front of it, a floor lamp at its side."""
    rng = layout.rng
    sofa = shapes.sofa(rng)
    index, anchor = layout.against_wall(4, sofa)
    if index is None:
        return
    hx, hz, _ = shapes.footprint(sofa)
    table = shapes.table(rng, coffee=True)
    _, tz, _ = shapes.footprint(table)
    x, z = layout.beside(anchor, rng.normal(0, 0.1), hz + rng.uniform(0.35, 0.6) + tz)
    layout.place(5, table, x, z, anchor[2] + rng.normal(0, 0.08))
    if rng.random() < 0.6:
        lamp = shapes.lamp(rng)
        lx, lz, _ = shapes.footprint(lamp)
        side = 1 if rng.random() < 0.5 else -1
        x, z = layout.beside(anchor, side * (hx + rng.uniform(0.1, 0.3) + lx), -hz + lz + 0.05)
        layout.place(8, lamp, x, z, 0.0)


def bedroom(layout: Layout) -> None:
    """A bed with its headboard to a wall between nightstands with table lamps."""
    rng = layout.rng
    bed = shapes.bed(rng)
    index, anchor = layout.against_wall(2, bed)
    if index is None:
        return
    hx, hz, _ = shapes.footprint(bed)
    stand = shapes.cabinet(rng, small=True)
    materials = instance_materials(rng, 1, layout.colours)
    sx, sz, _ = shapes.footprint(stand)
    for side in (-1, 1):
        if rng.random() < 0.3:
            continue
        x, z = layout.beside(anchor, side * (hx + 0.06 + sx), -hz + sz)
        near = layout.place(1, stand, x, z, anchor[2], materials=materials)
        if near is not None and rng.random() < 0.6:
            layout.table_lamp((x, z, anchor[2]), near, rng.normal(0, 0.03), rng.normal(0, 0.03))


def study(layout: Layout) -> None:
    """A desk against a wall with its chair in front, sometimes a table lamp on it."""
    rng = layout.rng
    desk = shapes.desk(rng)
    index, anchor = layout.against_wall(6, desk)
    if index is None:
        return
    hx, hz, _ = shapes.footprint(desk)
    chair = shapes.chair(rng)
    _, cz, _ = shapes.footprint(chair)
    x, z = layout.beside(anchor, rng.uniform(-0.2, 0.2), hz + cz - rng.uniform(0.0, 0.15))
    layout.place(3, chair, x, z, anchor[2] + np.pi + rng.normal(0, 0.3), ignore=(index,))
    if rng.random() < 0.4:
        side = 1 if rng.random() < 0.5 else -1
        layout.table_lamp(anchor, index, side * (hx - 0.15), -hz + 0.15)


def single(layout: Layout) -> None:
    """One piece of any category: chairs and tables anywhere, the rest mostly against walls."""
    rng = layout.rng
    category = int(rng.choice(np.arange(1, 10), p=SINGLE_ODDS))
    parts = shapes.BUILDERS[category](rng)
    if category in (3, 5) or (category == 8 and rng.random() < 0.5):
        layout.free(category, parts)
        return
    index, anchor = layout.against_wall(category, parts)
    if index is not None and category in (1, 7) and layout.tops[index] < 1.2 and rng.random() < 0.3:
        layout.table_lamp(anchor, index, rng.uniform(-0.1, 0.1), 0.0)


GROUPS = (dining, living, bedroom, study)


def furnish(rng: np.random.Generator, size: tuple[float, float, float],
            colours: str = "category") -> Layout:
    """Furniture for a room of ``size`` (Lx, H, Lz): one or two groups plus single pieces, in
    the colour scheme ``colours`` (``buol.data.synthetic.materials``)."""
    layout = Layout(rng, size, colours)
    for group in rng.choice(len(GROUPS), size=int(rng.integers(1, 3)), replace=False):
        GROUPS[group](layout)
    for _ in range(int(rng.integers(2, 7))):
        single(layout)
    for _ in range(50):  # a room needs at least two things to aim the camera at
        if len(layout.boxes) >= 2:
            break
        single(layout)
    return layout
