"""Procedural surface textures: value noise, :class:`Material` and the texture registry.

A texture is ``fn(material, u, v) -> (n, 3)`` linear-RGB albedo, where ``u, v``
are surface coordinates in metres; ``Material.kind`` names the registered
texture that paints it. All noise is hashed from coordinates (never the global
NumPy RNG), so a surface looks the same however the pixels are batched.

    >>> import numpy as np
    >>> from grmc_plugin.data.synthetic import Material, list_textures
    >>> list_textures("ti*")
    ['tiles']
    >>> albedo = texture(Material("checker", ((1, 0, 0), (0, 0, 1)), {"scale": 1.0}), np.array([0.5, 1.5]), np.zeros(2))
    >>> albedo.tolist()
    [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Sequence, Tuple

import numpy as np

from ...registry import Registry, UnknownNameError

__all__ = ["Color", "Material", "TextureFn", "TEXTURES", "register_texture", "list_textures", "texture"]

Color = Tuple[float, float, float]

# --------------------------------------------------------------------------------------------
# Noise and hashing (vectorized, deterministic, independent of the global numpy RNG)
# --------------------------------------------------------------------------------------------

_NOISE_TABLE = np.random.default_rng(20210530).random((256, 256))


def _hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """A cheap integer hash of lattice cells to [0, 1); all arithmetic stays below 2**63."""
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263 + (salt & 0xFFFF) * 2246822519)
    h &= 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h ^= h >> 16
    return h.astype(np.float64) * (1.0 / 4294967296.0)


def _value_noise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit lattice spacing (bilinear over a smoothstep)."""
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    ix = xf.astype(np.int64) & 255
    iy = yf.astype(np.int64) & 255
    ix1 = (ix + 1) & 255
    iy1 = (iy + 1) & 255
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    t = _NOISE_TABLE
    a = t[iy, ix] + (t[iy, ix1] - t[iy, ix]) * fx
    b = t[iy1, ix] + (t[iy1, ix1] - t[iy1, ix]) * fx
    return a + (b - a) * fy


def _fbm(x: np.ndarray, y: np.ndarray, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value noise, normalised to [0, 1]."""
    total = np.zeros_like(x)
    amp, norm, freq = 1.0, 0.0, 1.0
    for o in range(octaves):
        # Offsets decorrelate the octaves, which would otherwise share lattice points at the origin.
        total += amp * _value_noise(x * freq + 17.3 * o, y * freq + 5.1 * o)
        norm += amp
        amp *= 0.5
        freq *= 2.03
    return total / norm


# --------------------------------------------------------------------------------------------
# Materials and the texture registry
# --------------------------------------------------------------------------------------------


@dataclass
class Material:
    """A procedural surface: ``kind`` names a registered texture, ``colors`` are linear RGB in [0, 1].

    ``params`` holds kind-specific numbers (sizes in metres, angles in radians);
    ``seed`` decorrelates the noise/hash of two materials of the same kind;
    ``emission`` > 0 makes the surface glow (windows), independent of the lights.
    """

    kind: str = "flat"
    colors: Sequence[Color] = ((0.7, 0.7, 0.7),)
    params: Dict[str, float] = field(default_factory=dict)
    seed: int = 0
    emission: float = 0.0

    def color(self, i: int) -> np.ndarray:
        return np.asarray(self.colors[min(i, len(self.colors) - 1)], dtype=np.float64)


TextureFn = Callable[[Material, np.ndarray, np.ndarray], np.ndarray]

#: Texture name -> ``fn(material, u, v) -> (n, 3) albedo``.
TEXTURES: Registry[TextureFn] = Registry("texture")


def register_texture(name: str) -> Callable[[TextureFn], TextureFn]:
    """Register ``fn(material, u, v) -> (n, 3) albedo`` under ``name`` (``u, v`` in metres on the surface)."""
    return TEXTURES.register(name)


def list_textures(pattern: str = "*") -> List[str]:
    """Sorted names of the registered procedural textures that match the shell ``pattern``."""
    return TEXTURES.list(pattern)


def texture(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The albedo of ``mat`` at surface coordinates ``(u, v)``: ``(n, 3)``, not yet clipped to [0, 1]."""
    try:
        fn = TEXTURES.get(mat.kind)
    except UnknownNameError as err:
        raise UnknownNameError(f"Material.kind: {err}") from None
    return fn(mat, u, v)


def _mix(c0: np.ndarray, c1: np.ndarray, w: np.ndarray) -> np.ndarray:
    return c0[None, :] + (c1 - c0)[None, :] * w[:, None]


def _offset(mat: Material) -> Tuple[float, float]:
    return (mat.seed * 0.6180339887) % 97.0, (mat.seed * 0.4142135623) % 89.0


def _rotate_uv(mat: Material, u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    a = float(mat.params.get("angle", 0.0))
    if a == 0.0:
        return u, v
    c, s = math.cos(a), math.sin(a)
    return c * u + s * v, -s * u + c * v


# --------------------------------------------------------------------------------------------
# The built-in textures
# --------------------------------------------------------------------------------------------


@register_texture("flat")
def _tex_flat(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Paint: one colour with low-amplitude blotchy noise (so flat walls are not perfectly flat in RGB)."""
    amp = float(mat.params.get("noise", 0.06))
    freq = float(mat.params.get("freq", 3.0))
    ox, oy = _offset(mat)
    n = _fbm(u * freq + ox, v * freq + oy, 2) - 0.5
    return mat.color(0)[None, :] * (1.0 + 2.0 * amp * n)[:, None]


@register_texture("checker")
def _tex_checker(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    s = float(mat.params.get("scale", 0.3))
    u, v = _rotate_uv(mat, u, v)
    k = ((np.floor(u / s) + np.floor(v / s)) % 2.0).astype(np.float64)
    return _mix(mat.color(0), mat.color(1), k)


@register_texture("stripes")
def _tex_stripes(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    period = float(mat.params.get("period", 0.2))
    duty = float(mat.params.get("duty", 0.5))
    u, _ = _rotate_uv(mat, u, v)
    k = (((u / period) % 1.0) < duty).astype(np.float64)
    return _mix(mat.color(0), mat.color(1), k)


@register_texture("wood")
def _tex_wood(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Grain: rings across the grain direction, warped by noise along it."""
    u, v = _rotate_uv(mat, u, v)
    ox, oy = _offset(mat)
    freq = float(mat.params.get("rings", 9.0))
    warp = _fbm(u * 0.8 + ox, v * 6.0 + oy, 2)
    rings = 0.5 + 0.5 * np.sin(2.0 * math.pi * (v * freq + 2.5 * warp))
    fine = _value_noise(u * 40.0 + oy, v * 3.0 + ox)
    w = np.clip(0.75 * rings**3 + 0.25 * fine, 0.0, 1.0)
    return _mix(mat.color(0), mat.color(1), w)


@register_texture("noise")
def _tex_noise(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Fabric / carpet / stone: fractal noise between two colours."""
    freq = float(mat.params.get("freq", 8.0))
    ox, oy = _offset(mat)
    n = _fbm(u * freq + ox, v * freq + oy, 3)
    contrast = float(mat.params.get("contrast", 1.6))
    w = np.clip(0.5 + contrast * (n - 0.5), 0.0, 1.0)
    return _mix(mat.color(0), mat.color(1), w)


@register_texture("tiles")
def _tex_tiles(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Tiles, bricks, planks or drawer fronts: a grid with grout lines and per-tile colour jitter.

    ``stagger`` shifts every other row by half a tile (bricks) and ``random_offset``
    shifts each row randomly (floor planks); ``inner="wood"`` gives each tile a grain.
    """
    su = float(mat.params.get("tile_u", 0.3))
    sv = float(mat.params.get("tile_v", 0.3))
    grout = float(mat.params.get("grout", 0.006))
    jitter = float(mat.params.get("jitter", 0.12))
    u, v = _rotate_uv(mat, u, v)
    row = np.floor(v / sv)
    shift = float(mat.params.get("stagger", 0.0)) * (row % 2.0) * 0.5
    if mat.params.get("random_offset", 0.0):
        shift = _hash01(row, row * 0 + 3, mat.seed)
    uu = u / su + shift
    col = np.floor(uu)
    fu = (uu - col) * su
    fv = (v / sv - row) * sv
    edge = np.minimum(np.minimum(fu, su - fu), np.minimum(fv, sv - fv))
    tint = 1.0 + 2.0 * jitter * (_hash01(col, row, mat.seed) - 0.5)
    if mat.params.get("inner", 0.0):  # 1.0 -> wood grain inside each tile
        base = _tex_wood(
            Material("wood", mat.colors[:2], {"rings": 11.0}, seed=mat.seed + 1), u + 13.0 * col, v + 7.0 * col
        )
    else:
        base = np.broadcast_to(mat.color(0), (u.shape[0], 3))
    out = base * tint[:, None]
    g = edge < grout
    out[g] = mat.color(2)
    return out


@register_texture("mondrian")
def _tex_mondrian(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Poster of coloured rectangles between dark lines (edges that carry no depth)."""
    w, h = float(mat.params.get("w", 1.0)), float(mat.params.get("h", 1.0))
    rng = np.random.default_rng(mat.seed)
    cu = np.sort(rng.random(int(mat.params.get("cuts", 3)))) * w
    cv = np.sort(rng.random(int(mat.params.get("cuts", 3)))) * h
    iu = np.searchsorted(cu, u)
    iv = np.searchsorted(cv, v)
    palette = np.asarray(mat.colors, dtype=np.float64)
    pick = (_hash01(iu, iv, mat.seed) * len(palette)).astype(np.int64)
    out = palette[pick]
    lw = 0.012 * max(w, h)
    du = np.min(np.abs(u[:, None] - cu[None, :]), axis=1) if cu.size else np.full_like(u, 1e9)
    dv = np.min(np.abs(v[:, None] - cv[None, :]), axis=1) if cv.size else np.full_like(v, 1e9)
    out[(du < lw) | (dv < lw)] = 0.03
    return out


@register_texture("rings")
def _tex_rings(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    cx, cy = float(mat.params.get("cx", 0.5)), float(mat.params.get("cy", 0.5))
    period = float(mat.params.get("period", 0.08))
    r = np.hypot(u - cx, v - cy)
    k = ((r / period) % 1.0 < 0.5).astype(np.float64)
    return _mix(mat.color(0), mat.color(1), k)


@register_texture("text")
def _tex_text(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A printed page / notice board: rows of dark 'words' on a light ground."""
    w, h = float(mat.params.get("w", 0.6)), float(mat.params.get("h", 0.8))
    lh = float(mat.params.get("line", 0.05))
    cw = float(mat.params.get("char", 0.02))
    margin = 0.1 * min(w, h)
    line = np.floor(v / lh)
    in_line = (v / lh - line) < 0.55
    word = _hash01(np.floor(u / (4.0 * cw) + 0.37 * line), line, mat.seed) > 0.3
    ink = in_line & word & (u > margin) & (u < w - margin) & (v > margin) & (v < h - margin)
    return _mix(mat.color(0), mat.color(1), ink.astype(np.float64))


@register_texture("landscape")
def _tex_landscape(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A framed 'photo': sky gradient, a sun disc and hills (v grows upwards on walls)."""
    w, h = float(mat.params.get("w", 1.0)), float(mat.params.get("h", 0.7))
    s, t = u / w, v / h
    sky = _mix(mat.color(0), mat.color(1), np.clip(t, 0, 1))
    ph = (mat.seed % 17) * 0.37
    hill = 0.35 + 0.12 * np.sin(2.0 * math.pi * (1.3 * s + ph)) + 0.06 * np.sin(2.0 * math.pi * (3.1 * s + 2 * ph))
    sun = np.hypot(s - 0.7, (t - 0.72) * h / w) < 0.08
    out = sky
    out[sun] = mat.color(3)
    out[t < hill] = mat.color(2)
    return out


@register_texture("window")
def _tex_window(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Glass showing a bright sky, split by mullions (drawn with ``emission`` > 0)."""
    w, h = float(mat.params.get("w", 1.0)), float(mat.params.get("h", 1.2))
    nu, nv = int(mat.params.get("panes_u", 2)), int(mat.params.get("panes_v", 2))
    sky = _mix(mat.color(0), mat.color(1), np.clip(v / h, 0, 1))
    bar = 0.025
    pu = (u / w * nu) % 1.0
    pv = (v / h * nv) % 1.0
    mull = (np.minimum(pu, 1 - pu) * w / nu < bar) | (np.minimum(pv, 1 - pv) * h / nv < bar)
    sky[mull] = mat.color(2)
    return sky
