"""Random materials for the scene sampler: palettes and one sampler per kind of surface.

Every sampler draws from the ``rng`` it is given, in a fixed order, so a scene
seed always gives the same materials.

    >>> import numpy as np
    >>> m = _wood(np.random.default_rng(0))
    >>> m.kind, len(m.colors)
    ('wood', 2)
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import numpy as np

from .textures import Color, Material

_WALL_PAINT = [
    (0.82, 0.80, 0.74), (0.75, 0.78, 0.80), (0.85, 0.78, 0.66), (0.70, 0.75, 0.66), (0.88, 0.86, 0.84),
    (0.62, 0.68, 0.78), (0.80, 0.66, 0.62), (0.60, 0.60, 0.58), (0.90, 0.88, 0.80), (0.55, 0.62, 0.55),
]
_WOODS = [
    ((0.55, 0.35, 0.18), (0.35, 0.20, 0.09)), ((0.72, 0.55, 0.36), (0.52, 0.36, 0.20)),
    ((0.38, 0.22, 0.12), (0.22, 0.12, 0.06)), ((0.80, 0.68, 0.50), (0.62, 0.48, 0.32)),
]
_FABRICS = [
    (0.25, 0.30, 0.45), (0.55, 0.20, 0.18), (0.35, 0.45, 0.30), (0.60, 0.55, 0.45), (0.20, 0.20, 0.22),
    (0.70, 0.60, 0.30), (0.45, 0.30, 0.45), (0.80, 0.80, 0.78), (0.15, 0.35, 0.40),
]
_BRIGHT = [
    (0.85, 0.15, 0.12), (0.12, 0.30, 0.75), (0.95, 0.80, 0.15), (0.10, 0.55, 0.25), (0.92, 0.92, 0.90),
    (0.95, 0.50, 0.10), (0.55, 0.15, 0.60), (0.05, 0.05, 0.05),
]


def _pick(rng: np.random.Generator, seq: Sequence[Any]) -> Any:
    return seq[int(rng.integers(len(seq)))]


def _jitter_color(rng: np.random.Generator, c: Color, amount: float = 0.08) -> Color:
    f = rng.uniform(-amount, amount, 3) + 1.0
    return tuple(min(max(float(x) * float(k), 0.0), 1.0) for x, k in zip(c, f))  # type: ignore[return-value]


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(1 << 30))


def _wood(rng: np.random.Generator) -> Material:
    a, b = _pick(rng, _WOODS)
    return Material("wood", (_jitter_color(rng, a), _jitter_color(rng, b)), {"rings": float(rng.uniform(5, 14)),
                    "angle": float(_pick(rng, (0.0, math.pi / 2)))}, seed=_seed(rng))


def _fabric(rng: np.random.Generator) -> Material:
    c = np.asarray(_jitter_color(rng, _pick(rng, _FABRICS)))
    kind = _pick(rng, ("noise", "noise", "stripes", "checker", "flat"))
    c2 = tuple(np.clip(c * rng.uniform(0.55, 0.8), 0, 1))
    if kind == "noise":
        return Material("noise", (tuple(c), c2), {"freq": float(rng.uniform(10, 30))}, seed=_seed(rng))
    if kind == "stripes":
        return Material("stripes", (tuple(c), c2), {"period": float(rng.uniform(0.05, 0.2)),
                        "angle": float(rng.uniform(0, math.pi))}, seed=_seed(rng))
    if kind == "checker":
        return Material("checker", (tuple(c), c2), {"scale": float(rng.uniform(0.05, 0.15))}, seed=_seed(rng))
    return Material("flat", (tuple(c),), {"noise": 0.08, "freq": 12.0}, seed=_seed(rng))


def _paint(rng: np.random.Generator, colors: Optional[Sequence[Color]] = None) -> Material:
    c = _jitter_color(rng, _pick(rng, colors or _WALL_PAINT), 0.06)
    return Material("flat", (c,), {"noise": float(rng.uniform(0.02, 0.07)), "freq": float(rng.uniform(1.5, 5))},
                    seed=_seed(rng))


def _solid(rng: np.random.Generator) -> Material:
    """Any of the surface types, for furniture and small objects."""
    r = rng.random()
    if r < 0.35:
        return _wood(rng)
    if r < 0.6:
        return _fabric(rng)
    if r < 0.8:
        return _paint(rng, _BRIGHT + _FABRICS)
    return _paint(rng, [(0.85, 0.85, 0.83), (0.15, 0.15, 0.16), (0.6, 0.62, 0.65)])


def _floor_material(rng: np.random.Generator) -> Material:
    r = rng.random()
    if r < 0.35:  # planks
        a, b = _pick(rng, _WOODS)
        return Material("tiles", (_jitter_color(rng, a), _jitter_color(rng, b), (0.1, 0.07, 0.05)),
                        {"tile_u": float(rng.uniform(0.8, 1.6)), "tile_v": float(rng.uniform(0.1, 0.22)),
                         "grout": 0.004, "jitter": 0.15, "random_offset": 1.0, "inner": 1.0,
                         "angle": float(_pick(rng, (0.0, math.pi / 2)))}, seed=_seed(rng))
    if r < 0.6:  # ceramic tiles
        c = _jitter_color(rng, _pick(rng, [(0.85, 0.83, 0.8), (0.6, 0.58, 0.55), (0.75, 0.7, 0.62),
                                           (0.4, 0.42, 0.45)]))
        s = float(rng.uniform(0.25, 0.6))
        return Material("tiles", (c, c, (0.3, 0.3, 0.3)), {"tile_u": s, "tile_v": s, "grout": 0.008,
                        "jitter": 0.06}, seed=_seed(rng))
    if r < 0.72:
        c0 = _jitter_color(rng, _pick(rng, _WALL_PAINT + [(0.1, 0.1, 0.1)]))
        c1 = _jitter_color(rng, _pick(rng, [(0.15, 0.15, 0.15), (0.9, 0.9, 0.88), (0.5, 0.2, 0.15)]))
        return Material("checker", (c0, c1), {"scale": float(rng.uniform(0.3, 0.6))}, seed=_seed(rng))
    c = np.asarray(_jitter_color(rng, _pick(rng, _FABRICS + [(0.5, 0.45, 0.4)])))  # carpet
    return Material("noise", (tuple(c), tuple(c * 0.7)), {"freq": float(rng.uniform(15, 40)), "contrast": 1.2},
                    seed=_seed(rng))


def _wall_material(rng: np.random.Generator, base: Material) -> Material:
    r = rng.random()
    c = base.colors[0]
    if r < 0.12:  # wallpaper stripes
        c2 = tuple(float(x) * 0.82 for x in c)
        return Material("stripes", (c, c2), {"period": float(rng.uniform(0.08, 0.3)), "duty": 0.5,
                        "angle": math.pi * 0.0}, seed=_seed(rng))
    if r < 0.2:  # brick / tiled wall
        b = _jitter_color(rng, _pick(rng, [(0.6, 0.3, 0.2), (0.8, 0.8, 0.78), (0.5, 0.5, 0.52)]))
        return Material("tiles", (b, b, (0.75, 0.72, 0.68)), {"tile_u": 0.24, "tile_v": 0.08, "grout": 0.008,
                        "stagger": 1.0, "jitter": 0.12}, seed=_seed(rng))
    if r < 0.3:  # accent wall
        return _paint(rng, _WALL_PAINT + _FABRICS)
    return base


def _poster_material(rng: np.random.Generator, w: float, h: float) -> Material:
    kind = _pick(rng, ("mondrian", "rings", "text", "landscape", "checker", "stripes"))
    pal = [tuple(_jitter_color(rng, _pick(rng, _BRIGHT))) for _ in range(4)]
    if kind == "mondrian":
        return Material("mondrian", pal + [(0.92, 0.92, 0.9)], {"w": w, "h": h, "cuts": float(rng.integers(2, 5))},
                        seed=_seed(rng))
    if kind == "rings":
        return Material("rings", pal[:2], {"cx": w * rng.uniform(0.3, 0.7), "cy": h * rng.uniform(0.3, 0.7),
                        "period": float(rng.uniform(0.04, 0.15))}, seed=_seed(rng))
    if kind == "text":
        return Material("text", ((0.93, 0.92, 0.88), (0.08, 0.08, 0.1)), {"w": w, "h": h,
                        "line": float(rng.uniform(0.03, 0.07)), "char": float(rng.uniform(0.01, 0.03))},
                        seed=_seed(rng))
    if kind == "landscape":
        return Material("landscape", ((0.9, 0.75, 0.55), (0.35, 0.55, 0.9), (0.15, 0.35, 0.15), (1.0, 0.9, 0.5)),
                        {"w": w, "h": h}, seed=_seed(rng))
    if kind == "checker":
        return Material("checker", pal[:2], {"scale": float(rng.uniform(0.05, 0.2)),
                        "angle": float(rng.uniform(0, math.pi))}, seed=_seed(rng))
    return Material("stripes", pal[:2], {"period": float(rng.uniform(0.05, 0.2)),
                    "angle": float(rng.uniform(0, math.pi))}, seed=_seed(rng))

