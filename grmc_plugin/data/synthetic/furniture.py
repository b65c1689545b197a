"""Furniture: pieces built from primitives in their own frame, and the weighted furniture registry.

A builder is ``fn(rng, room) -> _Piece`` with the parts in the piece's own
frame (front towards +y, standing on z = 0); :func:`register_furniture` adds it
with a sampling weight. The scene sampler draws pieces in the sorted order of
their names with probabilities proportional to the weights, so registering a
new piece changes every scene drawn afterwards.

    >>> from grmc_plugin.data.synthetic import list_furniture
    >>> list_furniture("b*")
    ['ball', 'bed', 'bin', 'bookshelf']
    >>> FURNITURE.get("table").weight
    1.5
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, List

import numpy as np

from ...registry import Registry
from .materials import _BRIGHT, _FABRICS, _WALL_PAINT, _fabric, _jitter_color, _paint, _pick, _seed, _solid, _wood
from .primitives import Box, Cylinder, Primitive, Sphere
from .textures import Material
from .world import Room

__all__ = ["FurnitureFn", "FurnitureBuilder", "FURNITURE", "register_furniture", "list_furniture"]

@dataclass
class _Piece:
    """A furniture item in its own frame: front faces +y, back at -depth/2, sitting on z = 0."""

    parts: List[Primitive]
    half_w: float
    half_d: float
    height: float
    wall: bool  # prefers to stand with its back to a wall



FurnitureFn = Callable[[np.random.Generator, Room], _Piece]


@dataclass
class FurnitureBuilder:
    """A registered furniture builder and its sampling weight (callable like the builder itself).

    It carries the builder's module and qualified name, so the registry names
    the builder in its errors and accepts a module imported twice.
    """

    build: FurnitureFn
    weight: float

    def __post_init__(self) -> None:
        functools.update_wrapper(self, self.build)

    def __call__(self, rng: np.random.Generator, room: Room) -> _Piece:
        return self.build(rng, room)


#: Furniture name -> :class:`FurnitureBuilder` (builder and weight).
FURNITURE: Registry[FurnitureBuilder] = Registry("furniture")


def register_furniture(name: str, weight: float = 1.0) -> Callable[[FurnitureFn], FurnitureFn]:
    """Register ``fn(rng, room) -> _Piece`` (parts in the piece's own frame) with a sampling ``weight``."""

    def deco(fn: FurnitureFn) -> FurnitureFn:
        FURNITURE.register(name, FurnitureBuilder(fn, float(weight)))
        return fn

    return deco


def list_furniture(pattern: str = "*") -> List[str]:
    """Sorted names of the registered furniture builders that match the shell ``pattern``."""
    return FURNITURE.list(pattern)



def _legs(hw: float, hd: float, h: float, t: float, mat: Material, inset: float = 0.03) -> List[Primitive]:
    return [
        Box((sx * (hw - inset - t), sy * (hd - inset - t), h / 2), (t, t, h / 2), mat)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]


def _clutter(rng: np.random.Generator, hw: float, hd: float, z: float) -> List[Primitive]:
    """Small things on a surface at height ``z``: books, cups, balls, boxes."""
    parts: List[Primitive] = []
    for _ in range(int(rng.integers(0, 4))):
        x = float(rng.uniform(-hw + 0.1, hw - 0.1))
        y = float(rng.uniform(-hd + 0.08, hd - 0.08))
        k = rng.random()
        mat = _solid(rng)
        if k < 0.4:
            bw, bd, bh = rng.uniform(0.05, 0.15), rng.uniform(0.05, 0.12), rng.uniform(0.02, 0.2)
            parts.append(Box((x, y, z + bh), (bw, bd, bh), mat, yaw=float(rng.uniform(0, math.pi))))
        elif k < 0.7:
            r = float(rng.uniform(0.03, 0.07))
            parts.append(Cylinder(x, y, z, z + float(rng.uniform(0.08, 0.3)), r, mat))
        else:
            r = float(rng.uniform(0.05, 0.12))
            parts.append(Sphere((x, y, z + r), r, mat))
    return parts


@register_furniture("table", 1.5)
def _table(rng: np.random.Generator, room: Room) -> _Piece:
    hw, hd = float(rng.uniform(0.4, 0.9)), float(rng.uniform(0.3, 0.5))
    h = float(rng.uniform(0.68, 0.78))
    top_t = float(rng.uniform(0.015, 0.03))
    mat = _wood(rng) if rng.random() < 0.7 else _paint(rng, _BRIGHT + _WALL_PAINT)
    parts: List[Primitive] = [Box((0, 0, h - top_t), (hw, hd, top_t), mat)]
    parts += _legs(hw, hd, h - 2 * top_t, float(rng.uniform(0.02, 0.04)), mat)
    parts += _clutter(rng, hw, hd, h)
    return _Piece(parts, hw, hd, h, wall=rng.random() < 0.3)


@register_furniture("desk", 1.0)
def _desk(rng: np.random.Generator, room: Room) -> _Piece:
    hw, hd, h = float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.3, 0.4)), 0.74
    mat = _wood(rng) if rng.random() < 0.6 else _paint(rng, [(0.9, 0.9, 0.88), (0.2, 0.2, 0.22)])
    parts: List[Primitive] = [Box((0, 0, h - 0.02), (hw, hd, 0.02), mat)]
    dw = 0.22
    drawers = Material("tiles", (mat.colors[0], mat.colors[0], (0.05, 0.05, 0.05)),
                       {"tile_u": 2 * dw, "tile_v": 0.18, "grout": 0.006, "jitter": 0.02}, seed=_seed(rng))
    side = float(_pick(rng, (-1.0, 1.0)))
    parts.append(Box((side * (hw - dw), 0, (h - 0.04) / 2), (dw, hd - 0.02, (h - 0.04) / 2), drawers, top=mat))
    parts.append(Box((-side * (hw - 0.02), 0, (h - 0.04) / 2), (0.02, hd - 0.02, (h - 0.04) / 2), mat))
    if rng.random() < 0.6:  # a monitor
        sw, sh = float(rng.uniform(0.2, 0.3)), float(rng.uniform(0.15, 0.2))
        screen = Material("flat", ((0.02, 0.02, 0.03),), {"noise": 0.0}, seed=0)
        parts.append(Box((0, -hd + 0.12, h + 0.12 + sh), (sw, 0.015, sh), screen))
        parts.append(Box((0, -hd + 0.12, h + 0.06), (0.03, 0.03, 0.06), screen))
    parts += _clutter(rng, hw, hd * 0.5, h)
    return _Piece(parts, hw, hd, h, wall=True)


@register_furniture("chair", 1.2)
def _chair(rng: np.random.Generator, room: Room) -> _Piece:
    hw = hd = float(rng.uniform(0.2, 0.25))
    sh = float(rng.uniform(0.42, 0.48))
    mat = _wood(rng) if rng.random() < 0.5 else _solid(rng)
    seat = _fabric(rng) if rng.random() < 0.5 else mat
    parts: List[Primitive] = [Box((0, 0, sh), (hw, hd, 0.025), mat, top=seat)]
    parts += _legs(hw, hd, sh - 0.025, 0.018, mat, inset=0.0)
    bh = float(rng.uniform(0.35, 0.5))
    parts.append(Box((0, -hd + 0.02, sh + bh / 2), (hw, 0.02, bh / 2), mat))
    return _Piece(parts, hw, hd, sh + bh, wall=False)


@register_furniture("bookshelf", 1.2)
def _bookshelf(rng: np.random.Generator, room: Room) -> _Piece:
    hw, hd = float(rng.uniform(0.3, 0.6)), float(rng.uniform(0.14, 0.2))
    h = float(rng.uniform(1.0, min(2.2, room.height - 0.3)))
    mat = _wood(rng) if rng.random() < 0.7 else _paint(rng, [(0.9, 0.9, 0.88), (0.15, 0.15, 0.15)])
    t = 0.015
    parts: List[Primitive] = [
        Box((-hw + t, 0, h / 2), (t, hd, h / 2), mat),
        Box((hw - t, 0, h / 2), (t, hd, h / 2), mat),
        Box((0, -hd + t / 2, h / 2), (hw - 2 * t, t / 2, h / 2), mat),
        Box((0, 0, h - t), (hw, hd, t), mat),
    ]
    n = int(rng.integers(3, 6))
    gap = h / n
    for i in range(n):
        z = i * gap
        parts.append(Box((0, 0, z + t), (hw - 2 * t, hd - t, t), mat))
        if rng.random() < 0.8:  # a row of books as one box with a striped spine texture
            bh = float(rng.uniform(0.5, 0.85)) * (gap - 2 * t) / 2
            bw = float(rng.uniform(0.4, 0.95)) * (hw - 2 * t)
            bx = float(rng.uniform(-(hw - 2 * t - bw), hw - 2 * t - bw))
            spines = Material("mondrian", [tuple(_jitter_color(rng, _pick(rng, _BRIGHT + _FABRICS))) for _ in range(5)],
                              {"w": 2 * bw, "h": 2 * bh, "cuts": float(rng.integers(4, 10))}, seed=_seed(rng))
            bd = float(rng.uniform(0.7, 0.95)) * (hd - 2 * t)
            parts.append(Box((bx, -hd + 2 * t + bd, z + 2 * t + bh), (bw, bd, bh), spines))
    return _Piece(parts, hw, hd, h, wall=True)


@register_furniture("cabinet", 1.0)
def _cabinet(rng: np.random.Generator, room: Room) -> _Piece:
    hw, hd = float(rng.uniform(0.25, 0.6)), float(rng.uniform(0.2, 0.3))
    h = float(rng.uniform(0.5, 1.2))
    body = _wood(rng) if rng.random() < 0.5 else _paint(rng, _WALL_PAINT + _BRIGHT)
    rows = int(rng.integers(1, 4))
    drawers = Material("tiles", (body.colors[0], body.colors[-1], (0.04, 0.04, 0.04)),
                       {"tile_u": float(2 * hw / rng.integers(1, 3)), "tile_v": h / rows, "grout": 0.006,
                        "jitter": 0.03, "inner": 1.0 if body.kind == "wood" else 0.0}, seed=_seed(rng))
    top = _wood(rng) if rng.random() < 0.5 else body
    parts: List[Primitive] = [Box((0, 0, h / 2), (hw, hd, h / 2), drawers, top=top)]
    parts += _clutter(rng, hw, hd, h)
    return _Piece(parts, hw, hd, h, wall=True)


@register_furniture("wardrobe", 0.6)
def _wardrobe(rng: np.random.Generator, room: Room) -> _Piece:
    hw, hd = float(rng.uniform(0.45, 0.9)), float(rng.uniform(0.28, 0.32))
    h = float(rng.uniform(1.7, min(2.1, room.height - 0.2)))
    body = _wood(rng) if rng.random() < 0.6 else _paint(rng)
    doors = Material("tiles", (body.colors[0], body.colors[-1], (0.05, 0.05, 0.05)),
                     {"tile_u": float(hw), "tile_v": 4.0, "grout": 0.005, "jitter": 0.02,
                      "inner": 1.0 if body.kind == "wood" else 0.0}, seed=_seed(rng))
    return _Piece([Box((0, 0, h / 2), (hw, hd, h / 2), doors, top=body)], hw, hd, h, wall=True)


@register_furniture("bed", 0.8)
def _bed(rng: np.random.Generator, room: Room) -> _Piece:
    hw, hd = float(rng.uniform(0.45, 0.9)), float(rng.uniform(0.95, 1.05))
    frame = _wood(rng)
    sheet = _fabric(rng)
    base_h = float(rng.uniform(0.2, 0.35))
    mat_h = float(rng.uniform(0.15, 0.25))
    parts: List[Primitive] = [
        Box((0, 0, base_h / 2), (hw, hd, base_h / 2), frame),
        Box((0, 0.02, base_h + mat_h / 2), (hw - 0.03, hd - 0.05, mat_h / 2), sheet),
        Box((0, -hd + 0.03, 0.5), (hw + 0.02, 0.03, 0.5), frame),
    ]
    pillow = _paint(rng, [(0.92, 0.92, 0.9), (0.8, 0.85, 0.9)])
    npil = 2 if hw > 0.7 else 1
    for i in range(npil):
        x = 0.0 if npil == 1 else (i - 0.5) * hw
        parts.append(Box((x, -hd + 0.25, base_h + mat_h + 0.06), (min(0.3, hw / npil - 0.05), 0.15, 0.06), pillow))
    if rng.random() < 0.6:  # a blanket over the foot end
        parts.append(Box((0, hd * 0.45, base_h + mat_h + 0.015), (hw - 0.02, hd * 0.5, 0.02), _fabric(rng)))
    return _Piece(parts, hw + 0.02, hd, 1.0, wall=True)


@register_furniture("sofa", 0.8)
def _sofa(rng: np.random.Generator, room: Room) -> _Piece:
    hw, hd = float(rng.uniform(0.7, 1.1)), float(rng.uniform(0.4, 0.48))
    cloth = _fabric(rng)
    arm = 0.1
    seat_h = 0.42
    parts: List[Primitive] = [
        Box((0, 0.05, seat_h / 2), (hw - arm, hd - 0.05, seat_h / 2), cloth),
        Box((0, -hd + 0.1, 0.45), (hw, 0.1, 0.45), cloth),
        Box((-hw + arm / 2, 0, 0.3), (arm / 2, hd, 0.3), cloth),
        Box((hw - arm / 2, 0, 0.3), (arm / 2, hd, 0.3), cloth),
    ]
    for i in range(int(rng.integers(0, 3))):
        x = float(rng.uniform(-hw + 0.3, hw - 0.3))
        cushion_yaw = float(rng.uniform(-0.2, 0.2))
        parts.append(Box((x, -hd + 0.26, seat_h + 0.17), (0.17, 0.05, 0.17), _fabric(rng), yaw=cushion_yaw))
    return _Piece(parts, hw, hd, 0.9, wall=True)


@register_furniture("lamp", 0.6)
def _lamp(rng: np.random.Generator, room: Room) -> _Piece:
    h = float(rng.uniform(1.2, 1.7))
    metal = _paint(rng, [(0.1, 0.1, 0.1), (0.7, 0.7, 0.72), (0.6, 0.5, 0.3)])
    shade = _paint(rng, [(0.95, 0.9, 0.8), (0.9, 0.9, 0.9), (0.8, 0.3, 0.2)])
    r = float(rng.uniform(0.14, 0.22))
    parts: List[Primitive] = [
        Cylinder(0, 0, 0, 0.03, 0.15, metal),
        Cylinder(0, 0, 0.03, h, 0.015, metal),
    ]
    if rng.random() < 0.5:
        parts.append(Cylinder(0, 0, h - 0.05, h + 0.22, r, shade))
    else:
        parts.append(Sphere((0, 0, h + r * 0.8), r, shade))
    return _Piece(parts, r, r, h + 0.25, wall=False)


@register_furniture("bin", 0.6)
def _bin(rng: np.random.Generator, room: Room) -> _Piece:
    r = float(rng.uniform(0.12, 0.3))
    h = float(rng.uniform(0.3, 0.8))
    return _Piece([Cylinder(0, 0, 0, h, r, _solid(rng))], r, r, h, wall=False)


@register_furniture("plant", 0.6)
def _plant(rng: np.random.Generator, room: Room) -> _Piece:
    r = float(rng.uniform(0.12, 0.22))
    ph = float(rng.uniform(0.25, 0.45))
    leaves = Material("noise", ((0.12, 0.35, 0.1), (0.05, 0.18, 0.04)), {"freq": 25.0, "contrast": 2.0},
                      seed=_seed(rng))
    pot = _paint(rng, [(0.6, 0.3, 0.2), (0.85, 0.85, 0.82), (0.2, 0.2, 0.22)])
    fr = float(rng.uniform(0.2, 0.4))
    parts: List[Primitive] = [Cylinder(0, 0, 0, ph, r, pot), Sphere((0, 0, ph + fr * 0.9), fr, leaves)]
    return _Piece(parts, max(r, fr), max(r, fr), ph + 2 * fr, wall=False)


@register_furniture("ball", 0.4)
def _ball(rng: np.random.Generator, room: Room) -> _Piece:
    r = float(rng.uniform(0.1, 0.35))
    return _Piece([Sphere((0, 0, r), r, _solid(rng))], r, r, 2 * r, wall=False)


@register_furniture("pillar", 0.25)
def _pillar(rng: np.random.Generator, room: Room) -> _Piece:
    r = float(rng.uniform(0.12, 0.3))
    mat = _paint(rng) if rng.random() < 0.6 else _solid(rng)
    return _Piece([Cylinder(0, 0, 0, room.height, r, mat)], r, r, room.height, wall=rng.random() < 0.5)


@register_furniture("screen", 0.5)
def _screen(rng: np.random.Generator, room: Room) -> _Piece:
    """A wall-mounted TV (its depth step off the wall is small but real)."""
    hw, hh = float(rng.uniform(0.35, 0.7)), float(rng.uniform(0.22, 0.4))
    z = float(rng.uniform(1.0, 1.5))
    black = Material("flat", ((0.03, 0.03, 0.035),), {"noise": 0.02}, seed=_seed(rng))
    return _Piece([Box((0, 0, z), (hw, 0.03, hh), black)], hw, 0.03, z + hh, wall=True)


def _place(piece: _Piece, x: float, y: float, yaw: float) -> List[Primitive]:
    """Move a piece's parts from its own frame to the room: rotate by ``yaw`` then translate."""
    c, s = math.cos(yaw), math.sin(yaw)
    out: List[Primitive] = []
    for p in piece.parts:
        if isinstance(p, Box):
            cx, cy, cz = p.center
            out.append(Box((x + c * cx - s * cy, y + s * cx + c * cy, cz), p.half, p.material, p.yaw + yaw, p.top))
        elif isinstance(p, Sphere):
            cx, cy, cz = p.center
            out.append(Sphere((x + c * cx - s * cy, y + s * cx + c * cy, cz), p.radius, p.material))
        else:
            out.append(Cylinder(x + c * p.x - s * p.y, y + s * p.x + c * p.y, p.z0, p.z1, p.radius, p.material, p.top))
    return out

