"""Category shapes: each thing is several primitives in its own frame.

Object frame: metres, y up from the floor (y = 0), the footprint centred on the origin, the front
facing +z (a chair's back, a bed's headboard and a cabinet's back wall are at -z). Every builder
samples its own size ranges and returns ``Part``s whose ``role`` names the material slot
(``primary``, ``secondary``, ``metal``, ``fabric``, ``linen``, ``books``) that ``materials``
fills per instance. Parts touch but do not interpenetrate, so the union's distance field is the
minimum over the parts.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from buol.data.synthetic.primitives import BOX, CYLINDER


class Part(NamedTuple):
    kind: int
    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    role: str


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, role: str) -> Part:
    """Axis-aligned box between the given bounds (object frame)."""
    return Part(BOX, ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2),
                ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2), role)


def cylinder(x: float, z: float, y0: float, y1: float, r: float, role: str) -> Part:
    """Vertical cylinder of radius ``r`` standing on (x, z) from height y0 to y1."""
    return Part(CYLINDER, (x, (y0 + y1) / 2, z), (r, (y1 - y0) / 2, r), role)


def _legs(rng: np.random.Generator, hx: float, hz: float, height: float, role: str) -> list[Part]:
    """Four legs inset from the corners of a (2 hx) x (2 hz) footprint; round or square."""
    r = float(rng.uniform(0.015, 0.03))
    corners = [(sx * (hx - r), sz * (hz - r)) for sx in (-1, 1) for sz in (-1, 1)]
    if rng.random() < 0.5:
        return [cylinder(x, z, 0.0, height, r, role) for x, z in corners]
    return [box(x - r, x + r, 0.0, height, z - r, z + r, role) for x, z in corners]


def cabinet(rng: np.random.Generator, small: bool = False) -> list[Part]:
    """Body on a plinth, one or two doors with handles (``small``: a nightstand)."""
    w = rng.uniform(0.4, 0.6) if small else rng.uniform(0.5, 1.2)
    d = rng.uniform(0.35, 0.45) if small else rng.uniform(0.4, 0.6)
    tall = rng.uniform(1.7, 2.1) if rng.random() < 0.5 else rng.uniform(0.8, 1.0)
    h = rng.uniform(0.45, 0.65) if small else tall
    plinth = rng.uniform(0.04, 0.1)
    hw, hd = w / 2, d / 2
    parts = [box(-hw + 0.02, hw - 0.02, 0, plinth, -hd, hd - 0.03, "secondary"),
             box(-hw, hw, plinth, h, -hd, hd - 0.02, "primary")]
    doors = 1 if w < 0.7 else 2
    edges = np.linspace(-hw + 0.01, hw - 0.01, doors + 1)
    for n in range(doors):
        x0, x1 = edges[n] + 0.005, edges[n + 1] - 0.005
        parts.append(box(x0, x1, plinth + 0.01, h - 0.01, hd - 0.02, hd, "secondary"))
        hx = x1 - 0.04 if n == 0 else x0 + 0.04
        y = plinth + 0.6 * (h - plinth) if h > 1.2 else h - 0.12
        parts.append(box(hx - 0.01, hx + 0.01, y - 0.06, y + 0.06, hd, hd + 0.025, "metal"))
    return parts


def bed(rng: np.random.Generator) -> list[Part]:
    """Frame, mattress, blanket, headboard at -z and pillows."""
    w = rng.uniform(0.9, 1.2) if rng.random() < 0.35 else rng.uniform(1.4, 1.9)
    length, frame = rng.uniform(1.95, 2.2), rng.uniform(0.25, 0.4)
    top = frame + rng.uniform(0.18, 0.25)
    hw, hl = w / 2, length / 2
    head = rng.uniform(0.5, 0.9)
    parts = [box(-hw, hw, 0, frame, -hl + 0.06, hl, "primary"),
             box(-hw, hw, 0, frame + head, -hl, -hl + 0.06, "secondary"),
             box(-hw + 0.03, hw - 0.03, frame, top, -hl + 0.07, hl - 0.45, "linen"),
             # The blanket covers the foot end instead of the mattress, so the parts stay disjoint.
             box(-hw - 0.01, hw + 0.01, top - 0.12, top + 0.03, hl - 0.45, hl + 0.01, "fabric")]
    pillows = 1 if w < 1.3 else 2
    edges = np.linspace(-hw + 0.08, hw - 0.08, pillows + 1)
    for n in range(pillows):
        parts.append(box(edges[n] + 0.03, edges[n + 1] - 0.03, top, top + rng.uniform(0.1, 0.16),
                         -hl + 0.1, -hl + 0.45, "linen"))
    return parts


def chair(rng: np.random.Generator) -> list[Part]:
    """Four legs, a seat, a back at -z and, for armchairs, two arm rests."""
    w, d = rng.uniform(0.4, 0.55), rng.uniform(0.4, 0.52)
    seat, thick = rng.uniform(0.42, 0.5), rng.uniform(0.03, 0.07)
    back_t, back_h = rng.uniform(0.03, 0.06), rng.uniform(0.3, 0.5)
    hw, hd = w / 2, d / 2
    parts = _legs(rng, hw, hd, seat - thick, "primary")
    parts.append(box(-hw, hw, seat - thick, seat, -hd + back_t, hd, "secondary"))
    parts.append(box(-hw, hw, seat - thick, seat + back_h, -hd, -hd + back_t, "secondary"))
    if rng.random() < 0.25:
        for sx in (-1, 1):
            x0 = sx * hw - (0.04 if sx > 0 else 0.0)
            parts.append(box(x0, x0 + 0.04, seat, seat + 0.18, hd - 0.04, hd, "primary"))
            parts.append(box(x0, x0 + 0.04, seat + 0.18, seat + 0.22, -hd + back_t, hd, "primary"))
    return parts


def sofa(rng: np.random.Generator) -> list[Part]:
    """Base, two or three seat cushions, a back at -z and two arms, sometimes on feet."""
    w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
    seat, back_h = rng.uniform(0.38, 0.46), rng.uniform(0.75, 0.95)
    arm_w, arm_h, back_t = rng.uniform(0.12, 0.25), rng.uniform(0.55, 0.7), rng.uniform(0.15, 0.25)
    foot = rng.uniform(0.04, 0.1) if rng.random() < 0.5 else 0.0
    hw, hd = w / 2, d / 2
    inner = hw - arm_w
    parts = [box(-inner, inner, foot, seat - 0.12, -hd + back_t, hd, "primary"),
             box(-inner, inner, foot, back_h, -hd, -hd + back_t, "primary"),
             box(-hw, -inner, foot, arm_h, -hd, hd, "primary"),
             box(inner, hw, foot, arm_h, -hd, hd, "primary")]
    cushions = 2 if w < 1.8 else 3
    edges = np.linspace(-inner, inner, cushions + 1)
    for n in range(cushions):
        parts.append(box(edges[n] + 0.005, edges[n + 1] - 0.005, seat - 0.12, seat,
                         -hd + back_t, hd - 0.02, "secondary"))
    if foot > 0:
        parts += [cylinder(sx * (hw - 0.06), sz * (hd - 0.06), 0.0, foot, 0.025, "metal")
                  for sx in (-1, 1) for sz in (-1, 1)]
    return parts


def table(rng: np.random.Generator, coffee: bool | None = None) -> list[Part]:
    """Dining or coffee table (top and four legs, coffee tables with a shelf) or a round table.

    ``coffee`` forces a low coffee table (True) or a dining height table (False).
    """
    if coffee is None and rng.random() < 0.25:
        r, h = rng.uniform(0.4, 0.6), rng.uniform(0.72, 0.76)
        return [cylinder(0, 0, h - 0.04, h, r, "primary"),
                cylinder(0, 0, 0.03, h - 0.04, rng.uniform(0.04, 0.07), "secondary"),
                cylinder(0, 0, 0.0, 0.03, rng.uniform(0.2, 0.3), "secondary")]
    coffee = rng.random() < 0.35 if coffee is None else coffee
    w = rng.uniform(0.8, 1.3) if coffee else rng.uniform(0.8, 1.8)
    d = rng.uniform(0.45, 0.7) if coffee else rng.uniform(0.7, 1.0)
    h = rng.uniform(0.38, 0.48) if coffee else rng.uniform(0.72, 0.78)
    t = rng.uniform(0.03, 0.05)
    hw, hd = w / 2, d / 2
    parts = [box(-hw, hw, h - t, h, -hd, hd, "primary")]
    parts += _legs(rng, hw - 0.04, hd - 0.04, h - t, "secondary")
    if coffee and rng.random() < 0.5:
        parts.append(box(-hw + 0.1, hw - 0.1, 0.08, 0.1, -hd + 0.1, hd - 0.1, "primary"))
    return parts


def desk(rng: np.random.Generator) -> list[Part]:
    """Top, a drawer pedestal on one side, a panel leg on the other, a modesty panel at -z."""
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.55, 0.75), rng.uniform(0.72, 0.77)
    t, pw, leg = 0.03, rng.uniform(0.35, 0.45), rng.uniform(0.03, 0.05)
    hw, hd = w / 2, d / 2
    side = 1 if rng.random() < 0.5 else -1
    px0, px1 = sorted((side * hw, side * (hw - pw)))
    lx0, lx1 = sorted((-side * hw, -side * (hw - leg)))
    mx0, mx1 = sorted((side * (hw - pw), -side * (hw - leg)))  # between the inner faces
    parts = [box(-hw, hw, h - t, h, -hd, hd, "primary"),
             box(px0, px1, 0, h - t, -hd, hd - 0.02, "secondary"),
             box(lx0, lx1, 0, h - t, -hd, hd, "secondary"),
             box(mx0, mx1, 0.35 * h, h - t, -hd, -hd + 0.02, "secondary")]
    drawers = int(rng.integers(2, 4))
    edges = np.linspace(0.02, h - t - 0.01, drawers + 1)
    for n in range(drawers):
        parts.append(box(px0 + 0.01, px1 - 0.01, edges[n] + 0.005, edges[n + 1] - 0.005,
                         hd - 0.02, hd, "primary"))
    return parts


def dresser(rng: np.random.Generator) -> list[Part]:
    """Body on short legs, a top slab, rows of drawer fronts with handles."""
    w, d, h = rng.uniform(0.8, 1.6), rng.uniform(0.4, 0.55), rng.uniform(0.7, 1.1)
    leg = rng.uniform(0.05, 0.12)
    hw, hd = w / 2, d / 2
    parts = [box(-hw, hw, leg, h, -hd, hd - 0.02, "primary"),
             box(-hw - 0.015, hw + 0.015, h, h + 0.025, -hd, hd + 0.01, "secondary")]
    parts += _legs(rng, hw - 0.01, hd - 0.03, leg, "secondary")
    rows = int(rng.integers(3, 5))
    edges = np.linspace(leg + 0.02, h - 0.02, rows + 1)
    for n in range(rows):
        y0, y1 = edges[n] + 0.008, edges[n + 1] - 0.008
        parts.append(box(-hw + 0.02, hw - 0.02, y0, y1, hd - 0.02, hd, "secondary"))
        yc = (y0 + y1) / 2
        parts.append(box(-0.06, 0.06, yc - 0.012, yc + 0.012, hd, hd + 0.02, "metal"))
    return parts


def lamp(rng: np.random.Generator, base: float = 0.0, table_lamp: bool = False) -> list[Part]:
    """Round base, pole and shade; a table lamp stands at height ``base`` on other furniture."""
    scale = 0.35 if table_lamp else 1.0
    height = base + scale * rng.uniform(1.3, 1.75)
    shade_r, shade_h = scale * rng.uniform(0.28, 0.5) / 2 + 0.03, scale * rng.uniform(0.22, 0.35)
    foot_r = scale * rng.uniform(0.12, 0.18) + 0.02
    return [cylinder(0, 0, base, base + 0.03, foot_r, "metal"),
            cylinder(0, 0, base + 0.03, height - shade_h, rng.uniform(0.012, 0.02), "metal"),
            cylinder(0, 0, height - shade_h, height, shade_r, "linen")]


def shelf(rng: np.random.Generator) -> list[Part]:
    """Other furniture: a shelf or bookcase (sides, top, plinth, back, boards, rows of books)."""
    w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.28, 0.4), rng.uniform(0.5, 2.0)
    t = rng.uniform(0.02, 0.035)
    hw, hd = w / 2, d / 2
    parts = [box(-hw, -hw + t, 0, h, -hd, hd, "primary"), box(hw - t, hw, 0, h, -hd, hd, "primary"),
             box(-hw + t, hw - t, h - t, h, -hd, hd, "primary"),
             box(-hw + t, hw - t, 0, 0.06, -hd, hd, "primary"),
             box(-hw + t, hw - t, 0.06, h - t, -hd, -hd + 0.012, "secondary")]
    rows = max(1, int(round((h - 0.06) / 0.36)))
    levels = np.linspace(0.06, h - t, rows + 1)
    for n in range(rows):
        floor = levels[n] if n == 0 else levels[n] + t / 2
        if n > 0:
            parts.append(box(-hw + t, hw - t, levels[n] - t / 2, levels[n] + t / 2,
                             -hd + 0.012, hd, "primary"))
        room = levels[n + 1] - (t / 2 if n + 1 < rows else 0) - floor
        if rng.random() < 0.7 and room > 0.12:
            bw = rng.uniform(0.2, 0.8) * (w - 2 * t)
            x0 = -hw + t + rng.uniform(0, w - 2 * t - bw)
            top = floor + rng.uniform(0.6, 0.9) * room
            parts.append(box(x0, x0 + bw, floor, top, -hd + 0.02, hd - 0.03, "books"))
    return parts


BUILDERS: dict[int, Callable[[np.random.Generator], list[Part]]] = {
    1: cabinet, 2: bed, 3: chair, 4: sofa, 5: table, 6: desk, 7: dresser, 8: lamp, 9: shelf,
}


def footprint(parts: list[Part]) -> tuple[float, float, float]:
    """(half width along x, half depth along z, height) of the parts' bounding box."""
    c = np.array([p.centre for p in parts])
    h = np.array([p.half for p in parts])
    return (float(np.max(np.abs(c[:, 0]) + h[:, 0])), float(np.max(np.abs(c[:, 2]) + h[:, 2])),
            float(np.max(c[:, 1] + h[:, 1])))
