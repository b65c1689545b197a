"""Procedurally rendered indoor RGB-D scenes with exact metric depth (pure NumPy).

Each image is a small ray-cast room: floor, four walls and a ceiling forming a
box around the camera (rooms of roughly 3-6.5 m x 3-8.5 m x 2.4-3.2 m, so the
depths span about 0.5-10 m like NYU Depth v2), furniture built from
axis-aligned and rotated boxes (tables with legs, desks, chairs, bookshelves
with book rows, cabinets with drawers, beds, sofas, wardrobes, wall-mounted
screens), other solids (spheres, capped vertical cylinders: lamps, bins,
pillars, plants, balls) and small clutter on table tops. Surfaces carry
procedural textures (checkerboards, stripes, wood grain, value-noise fabric,
tiles and planks with grout, flat paint with noise) and the walls and floor
carry decals (posters, windows, doors, whiteboards, rugs). Those decals and
tile grout make image edges that are *not* depth edges, while object
silhouettes make depth edges, which is what gradient-field pretraining has to
tell apart. Shading is Lambertian with one or two point lights near the
ceiling, hard shadows from a shadow ray, a normal-dependent ambient term and
auto-exposure.

The depth is the camera z-depth (what a Kinect reports), not the ray length,
in metres, float32, taken straight from the analytic intersection: primary
rays are ``R @ ((u - cx) / fx, (v - cy) / fy, 1)``, so the ray parameter of
the hit *is* its z-depth. Intrinsics are NYU's (``fx ~ 518.9``, ``fy ~
519.5``, principal point near the centre at 640 x 480) scaled to the output
size. Every pixel hits something (the room is closed), so ``mask`` is all True
unless the optional sensor model (``sensor_dropout=True``) drops grazing,
very dark or randomly chosen edge pixels like a structured-light sensor does.

This is a stand-in for NYU Depth v2 in CPU-scale demos, tests and examples
(e.g. showing that gradient-field pretraining helps depth fine-tuning when
labels are scarce); it is *not* a benchmark and numbers on it are not
comparable with published NYU results.

Example::

    >>> from grmc_plugin.data.synthetic import SyntheticRGBD, render_scene
    >>> s = render_scene(7, size=(96, 128))
    >>> s["rgb"].shape, s["depth"].dtype, bool(s["mask"].all())
    ((96, 128, 3), dtype('float32'), True)
    >>> ds = SyntheticRGBD(num_images=100, size=(96, 128), split="train")
    >>> sample = ds[0]
    >>> sorted(sample)
    ['depth', 'mask', 'name', 'rgb']
    >>> bool(0.3 < sample["depth"].min() and sample["depth"].max() < 12.0)
    True

A scene can also be written by hand, e.g. a camera 2.5 m in front of a wall::

    >>> from grmc_plugin.data.synthetic import Camera, Room, Scene, render
    >>> scene = Scene(room=Room(width=6.0, length=4.0, height=2.8),
    ...               camera=Camera(position=(3.5, 2.0, 1.4), yaw=0.0, pitch=0.0, roll=0.0))
    >>> out = render(scene, size=(48, 64))
    >>> round(float(out["depth"][24, 32]), 4)
    2.5
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch.utils.data

from ..errors import ConfigError

__all__ = [
    "NYU_FX",
    "NYU_FY",
    "NYU_CX",
    "NYU_CY",
    "nyu_intrinsics",
    "Material",
    "Box",
    "Sphere",
    "Cylinder",
    "Decal",
    "Room",
    "Light",
    "Camera",
    "Scene",
    "render",
    "sample_scene",
    "render_scene",
    "item_seed",
    "register_texture",
    "list_textures",
    "register_furniture",
    "list_furniture",
    "SyntheticRGBD",
    "SPLITS",
]

# NYU Depth v2 RGB intrinsics at 640 x 480 (pixel centres at integer coordinates).
NYU_FX = 518.8579
NYU_FY = 519.4696
NYU_CX = 325.5824
NYU_CY = 253.7362
_NYU_W, _NYU_H = 640, 480

SPLITS = ("train", "test", "unlabeled")

Vec3 = Tuple[float, float, float]
Color = Tuple[float, float, float]


def nyu_intrinsics(size: Tuple[int, int]) -> Tuple[float, float, float, float]:
    """NYU's ``(fx, fy, cx, cy)`` scaled to an output ``size = (H, W)``.

    The principal point is scaled in continuous coordinates (pixel centre at
    ``j + 0.5``), so a half-size image keeps the same field of view and the
    same relative principal point.
    """
    h, w = size
    sx, sy = w / _NYU_W, h / _NYU_H
    return (NYU_FX * sx, NYU_FY * sy, (NYU_CX + 0.5) * sx - 0.5, (NYU_CY + 0.5) * sy - 0.5)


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
_TEXTURES: Dict[str, TextureFn] = {}


def register_texture(name: str) -> Callable[[TextureFn], TextureFn]:
    """Register ``fn(material, u, v) -> (n, 3) albedo`` under ``name`` (``u, v`` in metres on the surface)."""

    def deco(fn: TextureFn) -> TextureFn:
        if name in _TEXTURES:
            raise ConfigError(f"texture {name!r} is already registered")
        _TEXTURES[name] = fn
        return fn

    return deco


def list_textures() -> List[str]:
    """Names of the registered procedural textures."""
    return sorted(_TEXTURES)


def _texture(mat: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    try:
        fn = _TEXTURES[mat.kind]
    except KeyError:
        raise ConfigError(f"Material.kind: unknown texture {mat.kind!r}; known: {list_textures()}") from None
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


# --------------------------------------------------------------------------------------------
# Primitives: each intersects rays (arrays, broadcasting origins) and describes its surface
# --------------------------------------------------------------------------------------------

_INF = np.inf
_EPS = 1e-6


def _safe_inv(d: np.ndarray) -> np.ndarray:
    # Axis-parallel rays would divide by zero; a tiny stand-in keeps the slab test's signs right.
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    return 1.0 / d


@dataclass
class Box:
    """A box rotated by ``yaw`` (radians, about the vertical z axis) around its ``center``.

    ``half`` are the half extents along the box's own x, y, z. ``top`` (optional)
    is a separate material for the upward face (table tops, mattresses).
    """

    center: Vec3
    half: Vec3
    material: Material
    yaw: float = 0.0
    top: Optional[Material] = None

    def materials(self) -> List[Material]:
        return [self.material, self.top or self.material]

    def _local(self, ox, oy, oz, dx, dy, dz):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        px, py, pz = ox - self.center[0], oy - self.center[1], oz - self.center[2]
        return (c * px + s * py, -s * px + c * py, pz, c * dx + s * dy, -s * dx + c * dy, dz)

    def intersect(self, ox, oy, oz, dx, dy, dz) -> np.ndarray:
        lx, ly, lz, ldx, ldy, ldz = self._local(ox, oy, oz, dx, dy, dz)
        tnear = None
        tfar = None
        for o, d, h in ((lx, ldx, self.half[0]), (ly, ldy, self.half[1]), (lz, ldz, self.half[2])):
            inv = _safe_inv(d)
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            tnear = lo if tnear is None else np.maximum(tnear, lo)
            tfar = hi if tfar is None else np.minimum(tfar, hi)
        hit = (tnear <= tfar) & (tnear > _EPS)
        return np.where(hit, tnear, _INF)

    def surface(self, px, py, pz):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        qx, qy, qz = px - self.center[0], py - self.center[1], pz - self.center[2]
        lx, ly, lz = c * qx + s * qy, -s * qx + c * qy, qz
        hx, hy, hz = self.half
        r = np.stack([np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / hz])
        axis = np.argmax(r, axis=0)
        sign = np.where(np.choose(axis, [lx, ly, lz]) >= 0, 1.0, -1.0)
        nlx = np.where(axis == 0, sign, 0.0)
        nly = np.where(axis == 1, sign, 0.0)
        nlz = np.where(axis == 2, sign, 0.0)
        normal = np.stack([c * nlx - s * nly, s * nlx + c * nly, nlz], axis=1)
        # Face coordinates in metres: the two local axes spanning the face.
        u = np.where(axis == 0, ly, lx)
        v = np.where(axis == 2, ly, lz)
        sub = ((axis == 2) & (sign > 0)).astype(np.int64)
        return normal, u + hx + hy, v + hz + hy, sub

    def aabb(self) -> Tuple[np.ndarray, np.ndarray]:
        c, s = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
        ex = c * self.half[0] + s * self.half[1]
        ey = s * self.half[0] + c * self.half[1]
        e = np.array([ex, ey, self.half[2]])
        ctr = np.asarray(self.center, dtype=np.float64)
        return ctr - e, ctr + e


@dataclass
class Sphere:
    center: Vec3
    radius: float
    material: Material

    def materials(self) -> List[Material]:
        return [self.material]

    def intersect(self, ox, oy, oz, dx, dy, dz) -> np.ndarray:
        px, py, pz = ox - self.center[0], oy - self.center[1], oz - self.center[2]
        a = dx * dx + dy * dy + dz * dz
        b = px * dx + py * dy + pz * dz
        c = px * px + py * py + pz * pz - self.radius**2
        disc = b * b - a * c
        ok = disc >= 0.0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        t = np.where(t0 > _EPS, t0, t1)
        return np.where(ok & (t > _EPS), t, _INF)

    def surface(self, px, py, pz):
        n = np.stack([px - self.center[0], py - self.center[1], pz - self.center[2]], axis=1) / self.radius
        u = np.arctan2(n[:, 1], n[:, 0]) * self.radius
        v = np.arcsin(np.clip(n[:, 2], -1, 1)) * self.radius
        return n, u, v, np.zeros(px.shape[0], np.int64)

    def aabb(self) -> Tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center, dtype=np.float64)
        return c - self.radius, c + self.radius


@dataclass
class Cylinder:
    """A vertical capped cylinder: axis through ``(x, y)``, from height ``z0`` to ``z1``."""

    x: float
    y: float
    z0: float
    z1: float
    radius: float
    material: Material
    top: Optional[Material] = None

    def materials(self) -> List[Material]:
        return [self.material, self.top or self.material]

    def intersect(self, ox, oy, oz, dx, dy, dz) -> np.ndarray:
        px, py = ox - self.x, oy - self.y
        a = dx * dx + dy * dy
        a = np.where(a < 1e-12, 1e-12, a)
        b = px * dx + py * dy
        c = px * px + py * py - self.radius**2
        disc = b * b - a * c
        ok = disc >= 0.0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        best = np.full(np.broadcast(dx, ox).shape, _INF)
        for t in ((-b - sq) / a, (-b + sq) / a):
            z = oz + t * dz
            good = ok & (t > _EPS) & (z >= self.z0) & (z <= self.z1)
            best = np.where(good & (t < best), t, best)
        inv = _safe_inv(dz)
        r2 = self.radius**2
        for zc in (self.z0, self.z1):
            t = (zc - oz) * inv
            hx, hy = px + t * dx, py + t * dy
            good = (t > _EPS) & (hx * hx + hy * hy <= r2)
            best = np.where(good & (t < best), t, best)
        return best

    def surface(self, px, py, pz):
        qx, qy = px - self.x, py - self.y
        rr = np.hypot(qx, qy)
        # A point is on a cap when it lies (numerically) on a cap plane and not on the rim.
        cap_top = np.abs(pz - self.z1) < 1e-6 * max(1.0, abs(self.z1)) + 1e-7
        cap_bot = np.abs(pz - self.z0) < 1e-6 * max(1.0, abs(self.z0)) + 1e-7
        cap_top &= rr < self.radius * (1 - 1e-6)
        cap_bot &= rr < self.radius * (1 - 1e-6)
        side = ~(cap_top | cap_bot)
        safe = np.where(rr > 0, rr, 1.0)
        nx = np.where(side, qx / safe, 0.0)
        ny = np.where(side, qy / safe, 0.0)
        nz = np.where(cap_top, 1.0, np.where(cap_bot, -1.0, 0.0))
        normal = np.stack([nx, ny, nz], axis=1)
        u = np.where(side, np.arctan2(qy, qx) * self.radius, qx)
        v = np.where(side, pz, qy)
        return normal, u, v, cap_top.astype(np.int64)

    def aabb(self) -> Tuple[np.ndarray, np.ndarray]:
        return (
            np.array([self.x - self.radius, self.y - self.radius, self.z0]),
            np.array([self.x + self.radius, self.y + self.radius, self.z1]),
        )


Primitive = Any  # Box | Sphere | Cylinder (duck-typed: intersect, surface, aabb, materials)

# Room faces: index -> (axis, at max side?) and inward normal.
FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Y0, WALL_Y1 = range(6)
_FACE_NORMALS = np.array(
    [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=np.float64
)


@dataclass
class Decal:
    """A flat rectangle painted on a room face (poster, window, door, rug).

    ``face`` is one of FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Y0, WALL_Y1; the
    rectangle ``[u0, u1] x [v0, v1]`` is in that face's coordinates (metres):
    floor/ceiling ``(x, y)``, walls ``x = const`` -> ``(y, z)``, walls ``y = const`` -> ``(x, z)``.
    ``frame`` draws a border of that width in ``frame_color``.
    """

    face: int
    u0: float
    v0: float
    u1: float
    v1: float
    material: Material
    frame: float = 0.0
    frame_color: Color = (0.05, 0.05, 0.05)


@dataclass
class Room:
    """The box ``[0, width] x [0, length] x [0, height]`` (metres, z up) enclosing the camera."""

    width: float
    length: float
    height: float
    floor: Material = field(default_factory=lambda: Material("flat", ((0.45, 0.4, 0.35),)))
    walls: Sequence[Material] = field(default_factory=lambda: [Material("flat", ((0.75, 0.73, 0.7),))] * 4)
    ceiling: Material = field(default_factory=lambda: Material("flat", ((0.85, 0.85, 0.85),)))
    decals: List[Decal] = field(default_factory=list)

    def face_material(self, face: int) -> Material:
        if face == FLOOR:
            return self.floor
        if face == CEILING:
            return self.ceiling
        return self.walls[face - 2]


@dataclass
class Light:
    """A point light; ``intensity`` is relative (the renderer auto-exposes)."""

    position: Vec3
    color: Color = (1.0, 0.95, 0.85)
    intensity: float = 10.0


@dataclass
class Camera:
    """Pinhole camera at ``position`` (metres); ``yaw`` about z from +x, ``pitch`` up (+) / down (-), ``roll``."""

    position: Vec3
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0

    def rotation(self) -> np.ndarray:
        """Camera-to-world rotation; columns are the camera's x (right), y (down), z (forward) axes."""
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        f = np.array([cp * cy, cp * sy, sp])
        r = np.array([sy, -cy, 0.0])  # f x z_up, normalised (pitch never reaches +-90 deg here)
        d = np.cross(f, r)
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        r2 = cr * r + sr * d
        d2 = -sr * r + cr * d
        return np.stack([r2, d2, f], axis=1)


@dataclass
class Scene:
    """Everything needed to render one image: room, objects, lights, camera and look parameters."""

    room: Room
    camera: Camera
    objects: List[Primitive] = field(default_factory=list)
    lights: List[Light] = field(default_factory=lambda: [])
    ambient: float = 0.25
    ambient_color: Color = (1.0, 1.0, 1.0)
    exposure: float = 0.85
    shadows: bool = True
    # Optional [start, end) ranges of ``objects`` that form one piece of furniture; shadow rays
    # test a group's bounding box before its parts, which only makes rendering faster.
    groups: Optional[List[Tuple[int, int]]] = None


# --------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=16)
def _camera_dirs(h: int, w: int) -> Tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy = nyu_intrinsics((h, w))
    x = (np.arange(w, dtype=np.float64) - cx) / fx
    y = (np.arange(h, dtype=np.float64) - cy) / fy
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def _screen_rect(lo, hi, cam_pos, R, intr, h, w) -> Optional[Tuple[int, int, int, int]]:
    """Pixel rectangle covering a world AABB, or the whole image when a corner is behind the camera."""
    corners = np.array(
        [[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])], dtype=np.float64
    )
    pc = (corners - cam_pos) @ R  # world -> camera: R^T (p - o), written row-wise
    z = pc[:, 2]
    if np.all(z <= 0.0):
        return None
    if np.any(z <= 0.05):
        return 0, h, 0, w
    fx, fy, cx, cy = intr
    u = fx * pc[:, 0] / z + cx
    v = fy * pc[:, 1] / z + cy
    u0 = max(int(math.floor(u.min())) - 1, 0)
    u1 = min(int(math.ceil(u.max())) + 2, w)
    v0 = max(int(math.floor(v.min())) - 1, 0)
    v1 = min(int(math.ceil(v.max())) + 2, h)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _room_hit(room: Room, o: np.ndarray, dx, dy, dz) -> Tuple[np.ndarray, np.ndarray]:
    """Exit distance and face index of rays leaving the room box from an interior origin."""
    ts = []
    for axis, (d, hi) in enumerate(((dx, room.width), (dy, room.length), (dz, room.height))):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d > 0, (hi - o[axis]) / d, np.where(d < 0, (0.0 - o[axis]) / d, _INF))
        ts.append(t)
    stack = np.stack(ts)
    axis = np.argmin(stack, axis=0)
    t = np.take_along_axis(stack, axis[None], axis=0)[0]
    dsel = np.choose(axis, [dx, dy, dz])
    # Face ids: z -> floor (0)/ceiling (1), x -> 2/3, y -> 4/5.
    base = np.choose(axis, [2, 4, 0])
    face = base + (dsel > 0)
    return t, face.astype(np.int32)


def _face_uv(face: int, px, py, pz):
    if face in (FLOOR, CEILING):
        return px, py
    if face in (WALL_X0, WALL_X1):
        return py, pz
    return px, pz


def _check_inside(scene: Scene) -> None:
    room, p = scene.room, scene.camera.position
    if not (room.width > 0 and room.length > 0 and room.height > 0):
        raise ConfigError(f"Room: width, length and height must be > 0, got {room.width}, {room.length}, {room.height}")
    if not (0 < p[0] < room.width and 0 < p[1] < room.length and 0 < p[2] < room.height):
        raise ConfigError(
            f"Camera.position {tuple(p)} is outside the room "
            f"[0, {room.width}] x [0, {room.length}] x [0, {room.height}]"
        )


def _check_size(size: Any, arg: str = "size") -> Tuple[int, int]:
    try:
        h, w = (int(s) for s in size)
        ok = all(float(s) == int(s) for s in size)
    except (TypeError, ValueError):
        raise ConfigError(f"{arg} must be a pair (H, W) of integers, got {size!r}") from None
    if not ok or h < 8 or w < 8 or h > 4096 or w > 4096:
        raise ConfigError(f"{arg} must be (H, W) with 8 <= H, W <= 4096, got {size!r}")
    return h, w


def render(
    scene: Scene,
    size: Tuple[int, int] = (96, 128),
    *,
    name: str = "synthetic",
    rgb_noise: float = 1.5,
    sensor_dropout: bool = False,
    seed: int = 0,
) -> Dict[str, Any]:
    """Ray-cast ``scene`` at ``size = (H, W)``.

    Returns ``{"rgb": uint8 HxWx3, "depth": float32 HxW z-depth in metres, "mask": bool HxW,
    "name": str, "intrinsics": float64 3x3 K, "face": int32 HxW}`` where ``face`` says what each
    pixel sees: 0-5 the room faces (FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Y0, WALL_Y1), ``6 + k``
    ``scene.objects[k]``.
    ``rgb_noise`` is the std of additive sensor noise in 8-bit levels; ``sensor_dropout``
    marks grazing, very dark and some depth-edge pixels invalid (``mask`` False, depth 0).
    ``seed`` only drives that noise and dropout, so the geometry is independent of it.
    """
    h, w = _check_size(size)
    _check_inside(scene)
    intr = nyu_intrinsics((h, w))
    xs, ys = _camera_dirs(h, w)
    R = scene.camera.rotation()
    o = np.asarray(scene.camera.position, dtype=np.float64)
    # World-space primary directions with camera-z component 1, so the ray parameter is z-depth.
    dx = R[0, 0] * xs[None, :] + R[0, 1] * ys[:, None] + R[0, 2]
    dy = R[1, 0] * xs[None, :] + R[1, 1] * ys[:, None] + R[1, 2]
    dz = R[2, 0] * xs[None, :] + R[2, 1] * ys[:, None] + R[2, 2]

    tbest, ident = _room_hit(scene.room, o, dx, dy, dz)
    for k, prim in enumerate(scene.objects):
        lo, hi = prim.aabb()
        rect = _screen_rect(lo, hi, o, R, intr, h, w)
        if rect is None:
            continue
        v0, v1, u0, u1 = rect
        t = prim.intersect(o[0], o[1], o[2], dx[v0:v1, u0:u1], dy[v0:v1, u0:u1], dz[v0:v1, u0:u1])
        sub_t = tbest[v0:v1, u0:u1]
        closer = t < sub_t
        sub_t[closer] = t[closer]
        ident[v0:v1, u0:u1][closer] = 6 + k

    n_pix = h * w
    t_flat = tbest.reshape(-1)
    id_flat = ident.reshape(-1)
    px = o[0] + t_flat * dx.reshape(-1)
    py = o[1] + t_flat * dy.reshape(-1)
    pz = o[2] + t_flat * dz.reshape(-1)
    normal = np.empty((n_pix, 3))
    albedo = np.empty((n_pix, 3))
    emission = np.zeros(n_pix)

    order = np.argsort(id_flat, kind="stable")
    ids_sorted = id_flat[order]
    uniq, starts = np.unique(ids_sorted, return_index=True)
    ends = np.append(starts[1:], n_pix)
    for pid, s0, s1 in zip(uniq.tolist(), starts.tolist(), ends.tolist()):
        idx = order[s0:s1]
        qx, qy, qz = px[idx], py[idx], pz[idx]
        if pid < 6:
            normal[idx] = _FACE_NORMALS[pid]
            u, v = _face_uv(pid, qx, qy, qz)
            col = _texture(scene.room.face_material(pid), u, v)
            em = np.zeros(idx.size)
            for dec in scene.room.decals:
                if dec.face != pid:
                    continue
                inside = (u >= dec.u0) & (u <= dec.u1) & (v >= dec.v0) & (v <= dec.v1)
                if not inside.any():
                    continue
                du, dv = u[inside] - dec.u0, v[inside] - dec.v0
                c = _texture(dec.material, du, dv)
                e = np.full(du.shape, dec.material.emission)
                if dec.frame > 0:
                    fr = (
                        (du < dec.frame)
                        | (dv < dec.frame)
                        | (du > dec.u1 - dec.u0 - dec.frame)
                        | (dv > dec.v1 - dec.v0 - dec.frame)
                    )
                    c[fr] = dec.frame_color
                    e[fr] = 0.0
                col[inside] = c
                em[inside] = e
            albedo[idx] = col
            emission[idx] = em
        else:
            prim = scene.objects[pid - 6]
            nrm, u, v, sub = prim.surface(qx, qy, qz)
            normal[idx] = nrm
            mats = prim.materials()
            if len(mats) == 1 or mats[1] is mats[0] or not sub.any():
                albedo[idx] = _texture(mats[0], u, v)
                emission[idx] = mats[0].emission
            else:
                col = np.empty((idx.size, 3))
                for s in (0, 1):
                    m = sub == s
                    if m.any():
                        col[m] = _texture(mats[s], u[m], v[m])
                albedo[idx] = col
    np.clip(albedo, 0.0, 1.0, out=albedo)

    # Lighting: ambient rises slightly for upward normals (light bouncing off the ceiling/floor).
    amb = scene.ambient * (0.8 + 0.2 * normal[:, 2])
    radiance = amb[:, None] * np.asarray(scene.ambient_color)[None, :]
    for light in scene.lights:
        lp = np.asarray(light.position, dtype=np.float64)
        lx, ly, lz = lp[0] - px, lp[1] - py, lp[2] - pz
        d2 = lx * lx + ly * ly + lz * lz
        cos = (normal[:, 0] * lx + normal[:, 1] * ly + normal[:, 2] * lz) / np.sqrt(d2)
        lit = cos > 0.0
        if scene.shadows and scene.objects and lit.any():
            li = np.flatnonzero(lit)
            # Offset along the normal so a surface does not shadow itself.
            sx = px[li] + 1e-4 * normal[li, 0]
            sy = py[li] + 1e-4 * normal[li, 1]
            sz = pz[li] + 1e-4 * normal[li, 2]
            blocked = _occluded(scene.objects, scene.groups, sx, sy, sz, lx[li], ly[li], lz[li])
            lit[li[blocked]] = False
        gain = np.where(lit, cos, 0.0) * light.intensity / (d2 + 0.3)
        radiance += gain[:, None] * np.asarray(light.color)[None, :]
    color = albedo * radiance + emission[:, None] * albedo

    lum = color @ np.array([0.2126, 0.7152, 0.0722])
    ref = float(np.percentile(lum, 97.0))
    scale = scene.exposure / max(ref, 1e-6)
    color = np.clip(color * scale, 0.0, 1.0) ** (1.0 / 2.2)
    rng = np.random.default_rng(seed)
    rgb = color.reshape(h, w, 3) * 255.0
    if rgb_noise > 0:
        rgb = rgb + rng.normal(0.0, rgb_noise, rgb.shape)
    rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)

    depth = tbest.astype(np.float32)
    mask = np.isfinite(depth) & (depth > 0)
    if sensor_dropout:
        mask &= _sensor_mask(normal, dx, dy, dz, lum * scale, depth, rng, h, w)
    depth = np.where(mask, depth, 0.0).astype(np.float32)
    fx, fy, cx, cy = intr
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return {"rgb": rgb, "depth": depth, "mask": mask, "name": name, "intrinsics": K, "face": ident}


def _aabb_union(prims: Sequence[Primitive]) -> Tuple[np.ndarray, np.ndarray]:
    boxes = [p.aabb() for p in prims]
    return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


def _occluded(
    objects: Sequence[Primitive], groups: Optional[Sequence[Tuple[int, int]]], ox, oy, oz, dx, dy, dz
) -> np.ndarray:
    """Whether each segment ``o + t d, 0 < t < 1`` (towards a light) hits an object."""
    n = ox.shape[0]
    blocked = np.zeros(n, dtype=bool)
    inv = (_safe_inv(dx), _safe_inv(dy), _safe_inv(dz))
    orig = (ox, oy, oz)

    def slab(sel: Optional[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        # Which rays (all when ``sel`` is None, else those in ``sel``) cross the box [lo, hi]
        # within the segment; the all-rays case avoids gathers, which cost more than the math.
        tn: Any = 0.0
        tf: Any = 1.0
        for axis in range(3):
            o_, iv = (orig[axis], inv[axis]) if sel is None else (orig[axis][sel], inv[axis][sel])
            t1 = (lo[axis] - o_) * iv
            t2 = (hi[axis] - o_) * iv
            tn = np.maximum(tn, np.minimum(t1, t2))
            tf = np.minimum(tf, np.maximum(t1, t2))
        if sel is None:
            return np.flatnonzero((tn <= tf) & ~blocked)
        return sel[tn <= tf]

    if groups is None:
        groups = [(k, k + 1) for k in range(len(objects))]
    for g0, g1 in groups:
        members = objects[g0:g1]
        if not members:
            continue
        cand_g = slab(None, *_aabb_union(members))
        for prim in members:
            if cand_g.size == 0:
                break
            cand = slab(cand_g, *prim.aabb()) if len(members) > 1 else cand_g
            if cand.size == 0:
                continue
            t = prim.intersect(ox[cand], oy[cand], oz[cand], dx[cand], dy[cand], dz[cand])
            hit = cand[t < 1.0 - 1e-6]
            blocked[hit] = True
            cand_g = cand_g[~blocked[cand_g]]
    return blocked


def _sensor_mask(normal, dx, dy, dz, lum, depth, rng, h, w) -> np.ndarray:
    """Kinect-like holes: grazing surfaces, very dark pixels and a few pixels at depth edges."""
    d = np.stack([dx.reshape(-1), dy.reshape(-1), dz.reshape(-1)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    grazing = np.abs(np.sum(d * normal, axis=1)) < 0.12
    dark = lum < 0.02
    bad = (grazing | dark).reshape(h, w)
    gy = np.abs(np.diff(depth, axis=0, prepend=depth[:1]))
    gx = np.abs(np.diff(depth, axis=1, prepend=depth[:, :1]))
    edge = (np.maximum(gx, gy) > 0.08 * depth) & (rng.random((h, w)) < 0.5)
    return ~(bad | edge)


# --------------------------------------------------------------------------------------------
# Scene sampling: palettes, furniture registry, placement
# --------------------------------------------------------------------------------------------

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


@dataclass
class _Piece:
    """A furniture item in its own frame: front faces +y, back at -depth/2, sitting on z = 0."""

    parts: List[Primitive]
    half_w: float
    half_d: float
    height: float
    wall: bool  # prefers to stand with its back to a wall


FurnitureFn = Callable[[np.random.Generator, Room], _Piece]
_FURNITURE: Dict[str, Tuple[FurnitureFn, float]] = {}


def register_furniture(name: str, weight: float = 1.0) -> Callable[[FurnitureFn], FurnitureFn]:
    """Register ``fn(rng, room) -> _Piece`` (parts in the piece's own frame) with a sampling ``weight``."""

    def deco(fn: FurnitureFn) -> FurnitureFn:
        if name in _FURNITURE:
            raise ConfigError(f"furniture {name!r} is already registered")
        _FURNITURE[name] = (fn, float(weight))
        return fn

    return deco


def list_furniture() -> List[str]:
    """Names of the registered furniture builders."""
    return sorted(_FURNITURE)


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


def _footprint(x: float, y: float, hw: float, hd: float, yaw: float) -> Tuple[float, float, float, float]:
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    ex, ey = c * hw + s * hd, s * hw + c * hd
    return x - ex, y - ey, x + ex, y + ey


def _overlaps(a: Tuple[float, ...], b: Tuple[float, ...], margin: float = 0.04) -> bool:
    return not (a[2] + margin <= b[0] or b[2] + margin <= a[0] or a[3] + margin <= b[1] or b[3] + margin <= a[1])


def _rect_distance(px: float, py: float, r: Tuple[float, ...]) -> float:
    dx = max(r[0] - px, 0.0, px - r[2])
    dy = max(r[1] - py, 0.0, py - r[3])
    return math.hypot(dx, dy)


# Inward normal directions of the four walls, as yaw angles of a piece's front (+y) after placement.
_WALL_YAW = {WALL_Y0: 0.0, WALL_X1: math.pi / 2, WALL_Y1: math.pi, WALL_X0: -math.pi / 2}

CAMERA_CLEARANCE = 0.6  # metres; with NYU's field of view this keeps every z-depth above ~0.45 m


def _free_distance(room: Room, x: float, y: float, yaw: float) -> float:
    """Horizontal distance from ``(x, y)`` to the wall straight ahead along ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    tx = (room.width - x) / c if c > 1e-9 else (-x / c if c < -1e-9 else _INF)
    ty = (room.length - y) / s if s > 1e-9 else (-y / s if s < -1e-9 else _INF)
    return min(tx, ty)


def _sample_camera(rng: np.random.Generator, room: Room) -> Camera:
    z = float(rng.uniform(1.0, 1.8))
    m = 0.55
    # Most NYU frames look across the room; a few are close-ups of a wall or corner.
    want = 0.0 if rng.random() < 0.1 else min(2.5, 0.7 * max(room.width, room.length))
    best: Optional[Tuple[float, float, float, float]] = None
    for _ in range(24):
        if rng.random() < 0.75:
            # Stand near a wall and look into the room.
            wall = int(rng.integers(2, 6))
            d = float(rng.uniform(m, min(1.6, 0.45 * min(room.width, room.length))))
            if wall == WALL_X0:
                x, y = d, float(rng.uniform(m, room.length - m))
            elif wall == WALL_X1:
                x, y = room.width - d, float(rng.uniform(m, room.length - m))
            elif wall == WALL_Y0:
                x, y = float(rng.uniform(m, room.width - m)), d
            else:
                x, y = float(rng.uniform(m, room.width - m)), room.length - d
            yaw = _WALL_YAW[wall] + math.pi / 2 + float(rng.uniform(-0.7, 0.7))
        else:
            x, y = float(rng.uniform(m, room.width - m)), float(rng.uniform(m, room.length - m))
            yaw = float(rng.uniform(-math.pi, math.pi))
        free = _free_distance(room, x, y, yaw)
        if best is None or free > best[0]:
            best = (free, x, y, yaw)
        if free >= want:
            break
    assert best is not None
    _, x, y, yaw = best
    pitch = float(np.clip(rng.normal(-0.2, 0.15), -0.6, 0.15))
    roll = float(rng.uniform(-0.06, 0.06))
    return Camera((x, y, z), yaw, pitch, roll)


def _sample_decals(rng: np.random.Generator, room: Room) -> List[Decal]:
    decals: List[Decal] = []
    spans = {WALL_X0: room.length, WALL_X1: room.length, WALL_Y0: room.width, WALL_Y1: room.width}
    taken: Dict[int, List[Tuple[float, float]]] = {f: [] for f in spans}

    def free(face: int, a: float, b: float) -> bool:
        return all(b + 0.1 < lo or a - 0.1 > hi for lo, hi in taken[face])

    if rng.random() < 0.5:  # skirting boards: an image edge along every wall's foot with no depth step
        sk = _paint(rng, [(0.92, 0.92, 0.9), (0.35, 0.25, 0.18), (0.2, 0.2, 0.2)])
        hs = float(rng.uniform(0.06, 0.12))
        decals += [Decal(f, 0.0, 0.0, span, hs, sk) for f, span in spans.items()]
    # Doors and windows: large, few, at fixed heights.
    for _ in range(int(rng.integers(0, 3))):
        face = int(rng.integers(2, 6))
        wdt = float(rng.uniform(0.8, 1.8))
        if spans[face] < wdt + 0.6:
            continue
        a = float(rng.uniform(0.3, spans[face] - wdt - 0.3))
        if not free(face, a, a + wdt):
            continue
        v0 = float(rng.uniform(0.7, 1.0))
        v1 = min(room.height - 0.2, v0 + float(rng.uniform(1.0, 1.5)))
        sky = Material("window", ((0.95, 0.95, 0.92), (0.55, 0.75, 1.0), (0.9, 0.9, 0.88)),
                       {"w": wdt, "h": v1 - v0, "panes_u": float(rng.integers(1, 4)),
                        "panes_v": float(rng.integers(1, 3))},
                       seed=_seed(rng), emission=float(rng.uniform(1.5, 3.0)))
        decals.append(Decal(face, a, v0, a + wdt, v1, sky, frame=0.05, frame_color=(0.85, 0.85, 0.83)))
        taken[face].append((a, a + wdt))
    if rng.random() < 0.6:
        face = int(rng.integers(2, 6))
        wdt = float(rng.uniform(0.8, 0.95))
        if spans[face] > wdt + 0.4:
            a = float(rng.uniform(0.2, spans[face] - wdt - 0.2))
            if free(face, a, a + wdt):
                door = _wood(rng) if rng.random() < 0.6 else _paint(rng, [(0.9, 0.9, 0.88), (0.4, 0.3, 0.2)])
                frame_c = tuple(float(x) * 0.6 for x in door.colors[-1])
                decals.append(Decal(face, a, 0.0, a + wdt, min(2.05, room.height - 0.1), door, frame=0.05,
                                    frame_color=frame_c))  # type: ignore[arg-type]
                taken[face].append((a, a + wdt))
    # Posters, pictures and boards: flat texture edges with no depth edge behind them.
    for _ in range(int(rng.integers(1, 6))):
        face = int(rng.integers(2, 6))
        pw, ph = float(rng.uniform(0.3, 1.2)), float(rng.uniform(0.3, 1.0))
        if spans[face] < pw + 0.4:
            continue
        a = float(rng.uniform(0.2, spans[face] - pw - 0.2))
        if not free(face, a, a + pw):
            continue
        v0 = float(rng.uniform(0.9, max(0.95, room.height - ph - 0.3)))
        if rng.random() < 0.2:  # whiteboard
            mat = Material("flat", ((0.95, 0.95, 0.95),), {"noise": 0.01}, seed=_seed(rng))
        else:
            mat = _poster_material(rng, pw, ph)
        frame = float(rng.uniform(0.01, 0.04)) if rng.random() < 0.7 else 0.0
        decals.append(Decal(face, a, v0, a + pw, v0 + ph, mat, frame=frame,
                            frame_color=_pick(rng, [(0.05, 0.05, 0.05), (0.9, 0.9, 0.88), (0.5, 0.35, 0.2)])))
        taken[face].append((a, a + pw))
    # A rug.
    if rng.random() < 0.5:
        rw, rl = float(rng.uniform(1.0, 2.5)), float(rng.uniform(0.8, 2.0))
        rw, rl = min(rw, room.width - 0.4), min(rl, room.length - 0.4)
        x0 = float(rng.uniform(0.2, room.width - rw - 0.2))
        y0 = float(rng.uniform(0.2, room.length - rl - 0.2))
        c = np.asarray(_jitter_color(rng, _pick(rng, _FABRICS + _BRIGHT[:4])))
        kind = _pick(rng, ("stripes", "checker", "noise"))
        rug = Material(kind, (tuple(c), tuple(c * 0.55)), {"period": float(rng.uniform(0.1, 0.3)),
                       "scale": float(rng.uniform(0.15, 0.35)), "freq": 20.0}, seed=_seed(rng))
        decals.append(Decal(FLOOR, x0, y0, x0 + rw, y0 + rl, rug, frame=float(rng.uniform(0.0, 0.08)),
                            frame_color=tuple(c * 0.4)))  # type: ignore[arg-type]
    return decals


def sample_scene(seed: int) -> Scene:
    """Draw a random room, its furniture, decals, lights and a camera from ``seed`` (deterministic)."""
    rng = np.random.default_rng(seed)
    wall_base = _paint(rng)
    room = Room(
        width=float(rng.uniform(3.0, 6.5)),
        length=float(rng.uniform(3.2, 8.5)),
        height=float(rng.uniform(2.4, 3.2)),
        floor=_floor_material(rng),
        walls=[_wall_material(rng, wall_base) for _ in range(4)],
        ceiling=_paint(rng, [(0.92, 0.92, 0.9), (0.88, 0.86, 0.82), (0.95, 0.95, 0.95)]),
    )
    if room.width > room.length and rng.random() < 0.5:
        room.width, room.length = room.length, room.width
    room.decals = _sample_decals(rng, room)
    camera = _sample_camera(rng, room)
    cam_xy = camera.position[:2]

    names = sorted(_FURNITURE)
    weights = np.array([_FURNITURE[n][1] for n in names])
    weights /= weights.sum()
    objects: List[Primitive] = []
    footprints: List[Tuple[float, float, float, float]] = []
    groups: List[Tuple[int, int]] = []
    tables: List[Tuple[float, float, float, float, float]] = []
    for _ in range(int(rng.integers(4, 12))):
        name = names[int(rng.choice(len(names), p=weights))]
        piece = _FURNITURE[name][0](rng, room)
        for _attempt in range(6):
            if name == "chair" and tables and rng.random() < 0.7:
                # Chairs gather around tables, facing them.
                tx, ty, thw, thd, tyaw = tables[int(rng.integers(len(tables)))]
                side = int(rng.integers(4))
                off = [(0, -(thd + 0.25)), (0, thd + 0.25), (-(thw + 0.25), 0), (thw + 0.25, 0)][side]
                c, s = math.cos(tyaw), math.sin(tyaw)
                x = tx + c * off[0] - s * off[1] + float(rng.uniform(-0.1, 0.1))
                y = ty + s * off[0] + c * off[1] + float(rng.uniform(-0.1, 0.1))
                # The front (+y) of a piece with yaw a points along (-sin a, cos a): turn it to the table.
                yaw = math.atan2(ty - y, tx - x) - math.pi / 2 + float(rng.uniform(-0.3, 0.3))
            elif piece.wall and rng.random() < 0.85:
                wall = int(rng.integers(2, 6))
                yaw = _WALL_YAW[wall] + float(rng.uniform(-0.03, 0.03))
                gap = piece.half_d + 0.02
                if wall in (WALL_X0, WALL_X1):
                    if room.length < 2 * piece.half_w + 0.1:
                        continue
                    y = float(rng.uniform(piece.half_w + 0.05, room.length - piece.half_w - 0.05))
                    x = gap if wall == WALL_X0 else room.width - gap
                else:
                    if room.width < 2 * piece.half_w + 0.1:
                        continue
                    x = float(rng.uniform(piece.half_w + 0.05, room.width - piece.half_w - 0.05))
                    y = gap if wall == WALL_Y0 else room.length - gap
            else:
                ext = max(piece.half_w, piece.half_d) + 0.05
                if room.width < 2 * ext or room.length < 2 * ext:
                    continue
                x = float(rng.uniform(ext, room.width - ext))
                y = float(rng.uniform(ext, room.length - ext))
                yaw = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.5 else float(
                    _pick(rng, (0.0, math.pi / 2, math.pi, -math.pi / 2)) + rng.uniform(-0.15, 0.15))
            fp = _footprint(x, y, piece.half_w, piece.half_d, yaw)
            if fp[0] < 0.005 or fp[1] < 0.005 or fp[2] > room.width - 0.005 or fp[3] > room.length - 0.005:
                # Wall-aligned pieces may touch the wall within the tiny yaw jitter; anything else must fit.
                if not piece.wall:
                    continue
            if _rect_distance(cam_xy[0], cam_xy[1], fp) < CAMERA_CLEARANCE:
                continue
            if any(_overlaps(fp, other) for other in footprints):
                continue
            footprints.append(fp)
            groups.append((len(objects), len(objects) + len(piece.parts)))
            objects += _place(piece, x, y, yaw)
            if name in ("table", "desk"):
                tables.append((x, y, piece.half_w, piece.half_d, yaw))
            break

    lights: List[Light] = []
    warm = _pick(rng, [(1.0, 0.92, 0.8), (1.0, 0.97, 0.92), (0.92, 0.95, 1.0)])
    for _ in range(int(rng.integers(1, 3))):
        lights.append(
            Light(
                (float(rng.uniform(0.3, room.width - 0.3)), float(rng.uniform(0.3, room.length - 0.3)),
                 room.height - float(rng.uniform(0.15, 0.4))),
                _jitter_color(rng, warm, 0.04),
                float(rng.uniform(5.0, 15.0)),
            )
        )
    return Scene(
        room=room,
        camera=camera,
        objects=objects,
        groups=groups,
        lights=lights,
        ambient=float(rng.uniform(0.12, 0.35)),
        exposure=float(rng.uniform(0.75, 0.95)),
    )


def render_scene(
    seed: int,
    size: Tuple[int, int] = (96, 128),
    *,
    rgb_noise: float = 1.5,
    sensor_dropout: bool = False,
    name: Optional[str] = None,
) -> Dict[str, Any]:
    """Sample scene ``seed`` and render it at ``size = (H, W)``.

    Returns the ``render`` dict (``rgb``, ``depth``, ``mask``, ``name``, ``intrinsics``, ``face``)
    plus ``"scene"``: the :class:`Scene` that was drawn (room, objects, lights, camera).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"render_scene: seed must be a non-negative integer, got {seed!r}")
    scene = sample_scene(int(seed))
    out = render(scene, size, name=name or f"synthetic/{int(seed)}", rgb_noise=rgb_noise,
                 sensor_dropout=sensor_dropout, seed=int(seed))
    out["scene"] = scene
    return out


# --------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------


def item_seed(seed: int, split: str, index: int) -> int:
    """The scene seed of item ``index`` of ``split``.

    Injective in ``(seed, split, index)`` for ``index < 2**32``, so splits never share a scene.
    """
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    return ((int(seed) * len(SPLITS) + SPLITS.index(split)) << 32) + int(index)


class SyntheticRGBD(torch.utils.data.Dataset):
    """Lazily rendered synthetic indoor RGB-D images in the shared sample format.

    Item ``i`` is ``{"rgb": uint8 HxWx3, "depth": float32 HxW metres, "mask": bool HxW,
    "name": str}`` (only ``rgb`` and ``name`` when ``load_depth=False``) and is always
    the same image for a given ``(split, seed, size)``: it is rendered from
    ``item_seed(seed, split, i)``, so ``train``, ``test`` and ``unlabeled`` never
    overlap. Nothing is rendered up front; ``cache=True`` keeps rendered items in
    memory (per worker process).

    Args:
        num_images: number of items.
        size: ``(H, W)`` of every image.
        split: ``"train"`` (fine-tuning labels), ``"test"`` (evaluation) or ``"unlabeled"`` (pretraining).
        seed: base seed; different seeds give different datasets.
        load_depth: False drops ``depth``/``mask`` from the items (pretraining needs RGB only).
        cache: keep rendered items in memory.
        sensor_dropout: Kinect-like holes in the mask (off by default; depth is exact either way).
        rgb_noise: std of additive RGB noise in 8-bit levels.

    Example::

        >>> ds = SyntheticRGBD(num_images=8, size=(48, 64), split="unlabeled", load_depth=False)
        >>> len(ds), sorted(ds[3]), ds[3]["rgb"].shape
        (8, ['name', 'rgb'], (48, 64, 3))
    """

    def __init__(
        self,
        num_images: int = 1000,
        size: Tuple[int, int] = (96, 128),
        split: str = "train",
        seed: int = 0,
        load_depth: bool = True,
        cache: bool = False,
        sensor_dropout: bool = False,
        rgb_noise: float = 1.5,
    ) -> None:
        if isinstance(num_images, bool) or not isinstance(num_images, (int, np.integer)) or not 1 <= num_images < 2**32:
            raise ConfigError(f"SyntheticRGBD: num_images must be an integer in [1, 2**32), got {num_images!r}")
        if split not in SPLITS:
            raise ConfigError(f"SyntheticRGBD: split must be one of {SPLITS}, got {split!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"SyntheticRGBD: seed must be a non-negative integer, got {seed!r}")
        if not (isinstance(rgb_noise, (int, float)) and 0.0 <= rgb_noise < 64.0):
            raise ConfigError(f"SyntheticRGBD: rgb_noise must be a number in [0, 64), got {rgb_noise!r}")
        self.num_images = int(num_images)
        self.size = _check_size(size, "SyntheticRGBD: size")
        self.split = split
        self.seed = int(seed)
        self.load_depth = bool(load_depth)
        self.sensor_dropout = bool(sensor_dropout)
        self.rgb_noise = float(rgb_noise)
        self._cache: Optional[Dict[int, Dict[str, Any]]] = {} if cache else None

    def __len__(self) -> int:
        return self.num_images

    def name_of(self, index: int) -> str:
        return f"synthetic/{self.split}/seed{self.seed}/{index:06d}"

    @property
    def names(self) -> list[str]:
        """All item names, without rendering (label subsets are chosen by name)."""
        return [self.name_of(i) for i in range(len(self))]

    def __getitem__(self, index: int) -> Dict[str, Any]:
        if isinstance(index, (int, np.integer)) and -self.num_images <= index < 0:
            index += self.num_images
        if not isinstance(index, (int, np.integer)) or not 0 <= index < self.num_images:
            raise IndexError(f"SyntheticRGBD: index {index!r} out of range for {self.num_images} images")
        index = int(index)
        if self._cache is not None and index in self._cache:
            sample = self._cache[index]
        else:
            s = item_seed(self.seed, self.split, index)
            scene = sample_scene(s)
            out = render(scene, self.size, name=self.name_of(index), rgb_noise=self.rgb_noise,
                         sensor_dropout=self.sensor_dropout, seed=s)
            sample = {"rgb": out["rgb"], "name": out["name"]}
            if self.load_depth:
                sample["depth"] = out["depth"]
                sample["mask"] = out["mask"]
            if self._cache is not None:
                self._cache[index] = sample
        # Copies, so a transform that works in place cannot corrupt the cache.
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in sample.items()}

    def __repr__(self) -> str:
        h, w = self.size
        return (
            f"{type(self).__name__}(num_images={self.num_images}, size=({h}, {w}), split={self.split!r}, "
            f"seed={self.seed}, load_depth={self.load_depth}, cache={self._cache is not None}, "
            f"sensor_dropout={self.sensor_dropout}; procedural indoor scenes, exact z-depth in metres)"
        )
