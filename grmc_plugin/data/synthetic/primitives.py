"""Solids the renderer intersects: :class:`Box`, :class:`Sphere` and :class:`Cylinder`.

Every primitive has the same duck-typed interface, on arrays so that one call
handles all rays of an image tile:

- ``intersect(ox, oy, oz, dx, dy, dz)``: the ray parameter ``t`` of the first
  hit in front of the origin (``inf`` on a miss);
- ``surface(px, py, pz)``: the outward normal, surface coordinates ``u, v`` in
  metres (for the texture) and a sub-material index (0 sides, 1 top);
- ``aabb()``: the world bounding box, used to cull pixels and shadow rays;
- ``materials()``: ``[sides, top]`` or ``[material]``.

    >>> import numpy as np
    >>> from grmc_plugin.data.synthetic import Box, Material
    >>> box = Box((3.0, 0.0, 0.0), (0.5, 0.5, 0.5), Material())
    >>> box.intersect(0.0, 0.0, 0.0, np.array([1.0, -1.0]), np.zeros(2), np.zeros(2)).tolist()
    [2.5, inf]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Optional, Tuple

import numpy as np

from .textures import Material

__all__ = ["Vec3", "Box", "Sphere", "Cylinder", "Primitive"]

Vec3 = Tuple[float, float, float]
Primitive = Any  # Box | Sphere | Cylinder (duck-typed: intersect, surface, aabb, materials)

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

