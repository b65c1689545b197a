"""The ray caster: :func:`render` turns a :class:`Scene` into RGB, exact z-depth, a mask and face ids.

Primary rays are ``R @ ((u - cx) / fx, (v - cy) / fy, 1)`` with NYU's
intrinsics scaled to the output size, so the ray parameter of the first hit
*is* its camera z-depth (what a Kinect reports), taken straight from the
analytic intersection. Shading is Lambertian with point lights, hard shadows
from a shadow ray, a normal-dependent ambient term and auto-exposure; an
optional sensor model drops pixels like a structured-light sensor does.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from ...checks import check_size
from ...errors import ConfigError
from .primitives import _INF, Primitive, _safe_inv
from .textures import texture
from .world import _FACE_NORMALS, CEILING, FLOOR, WALL_X0, WALL_X1, Decal, Room, Scene, nyu_intrinsics

__all__ = ["render"]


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
    return check_size(size, arg, minimum=8, maximum=4096)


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

        >>> from grmc_plugin.data.synthetic import Camera, Room, Scene
        >>> out = render(Scene(Room(6.0, 4.0, 2.8), Camera((3.5, 2.0, 1.4))), (24, 32), rgb_noise=0.0)
        >>> bool((out["face"] == WALL_X1).all()), round(float(out["depth"].max()), 4)
        (True, 2.5)
    """
    h, w = _check_size(size)
    _check_inside(scene)
    intr = nyu_intrinsics((h, w))
    R = scene.camera.rotation()
    o = np.asarray(scene.camera.position, dtype=np.float64)
    dx, dy, dz = _primary_directions(R, h, w)
    tbest, ident = _cast_primary_rays(scene, o, R, intr, dx, dy, dz)

    t_flat = tbest.reshape(-1)
    px = o[0] + t_flat * dx.reshape(-1)
    py = o[1] + t_flat * dy.reshape(-1)
    pz = o[2] + t_flat * dz.reshape(-1)
    normal, albedo, emission = _surfaces(scene, ident.reshape(-1), px, py, pz)
    color = albedo * _radiance(scene, normal, px, py, pz) + emission[:, None] * albedo

    # One generator for the RGB noise and then the dropout, in that order.
    rng = np.random.default_rng(seed)
    rgb, exposed_lum = _develop(color, scene.exposure, rgb_noise, rng, h, w)
    depth = tbest.astype(np.float32)
    mask = np.isfinite(depth) & (depth > 0)
    if sensor_dropout:
        mask &= _sensor_mask(normal, dx, dy, dz, exposed_lum, depth, rng, h, w)
    depth = np.where(mask, depth, 0.0).astype(np.float32)
    fx, fy, cx, cy = intr
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return {"rgb": rgb, "depth": depth, "mask": mask, "name": name, "intrinsics": K, "face": ident}


def _primary_directions(R: np.ndarray, h: int, w: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-space primary directions (H x W each) with camera-z component 1, so the ray parameter is z-depth."""
    xs, ys = _camera_dirs(h, w)
    dx = R[0, 0] * xs[None, :] + R[0, 1] * ys[:, None] + R[0, 2]
    dy = R[1, 0] * xs[None, :] + R[1, 1] * ys[:, None] + R[1, 2]
    dz = R[2, 0] * xs[None, :] + R[2, 1] * ys[:, None] + R[2, 2]
    return dx, dy, dz


def _cast_primary_rays(scene: Scene, o: np.ndarray, R: np.ndarray, intr, dx, dy, dz) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest hit distance and what was hit (face id, or 6 + object index) of every primary ray."""
    h, w = dx.shape
    tbest, ident = _room_hit(scene.room, o, dx, dy, dz)
    for k, prim in enumerate(scene.objects):
        lo, hi = prim.aabb()
        # Only the pixels inside the object's projected bounding box can see it.
        rect = _screen_rect(lo, hi, o, R, intr, h, w)
        if rect is None:
            continue
        v0, v1, u0, u1 = rect
        t = prim.intersect(o[0], o[1], o[2], dx[v0:v1, u0:u1], dy[v0:v1, u0:u1], dz[v0:v1, u0:u1])
        sub_t = tbest[v0:v1, u0:u1]
        closer = t < sub_t
        sub_t[closer] = t[closer]
        ident[v0:v1, u0:u1][closer] = 6 + k
    return tbest, ident


def _surfaces(scene: Scene, id_flat: np.ndarray, px, py, pz) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normal, albedo (clipped to [0, 1]) and emission of every hit point, one surface at a time."""
    n_pix = id_flat.size
    normal = np.empty((n_pix, 3))
    albedo = np.empty((n_pix, 3))
    emission = np.zeros(n_pix)
    # Grouping the pixels by what they hit lets each texture run once, vectorized, per surface.
    order = np.argsort(id_flat, kind="stable")
    ids_sorted = id_flat[order]
    uniq, starts = np.unique(ids_sorted, return_index=True)
    ends = np.append(starts[1:], n_pix)
    for pid, s0, s1 in zip(uniq.tolist(), starts.tolist(), ends.tolist()):
        idx = order[s0:s1]
        qx, qy, qz = px[idx], py[idx], pz[idx]
        if pid < 6:
            normal[idx] = _FACE_NORMALS[pid]
            albedo[idx], emission[idx] = _room_surface(scene.room, pid, qx, qy, qz)
        else:
            normal[idx], albedo[idx], emission[idx] = _object_surface(scene.objects[pid - 6], qx, qy, qz)
    np.clip(albedo, 0.0, 1.0, out=albedo)
    return normal, albedo, emission


def _room_surface(room: Room, face: int, qx, qy, qz) -> Tuple[np.ndarray, np.ndarray]:
    """Albedo and emission of points on one room face, with the decals painted over it."""
    u, v = _face_uv(face, qx, qy, qz)
    col = texture(room.face_material(face), u, v)
    em = np.zeros(qx.size)
    for dec in room.decals:
        if dec.face == face:
            _paint_decal(dec, u, v, col, em)
    return col, em


def _paint_decal(dec: Decal, u: np.ndarray, v: np.ndarray, col: np.ndarray, em: np.ndarray) -> None:
    """Overwrite ``col`` / ``em`` (in place) where the face coordinates ``(u, v)`` fall inside ``dec``."""
    inside = (u >= dec.u0) & (u <= dec.u1) & (v >= dec.v0) & (v <= dec.v1)
    if not inside.any():
        return
    du, dv = u[inside] - dec.u0, v[inside] - dec.v0
    c = texture(dec.material, du, dv)
    e = np.full(du.shape, dec.material.emission)
    if dec.frame > 0:
        fr = (
            (du < dec.frame)
            | (dv < dec.frame)
            | (du > dec.u1 - dec.u0 - dec.frame)
            | (dv > dec.v1 - dec.v0 - dec.frame)
        )
        c[fr] = dec.frame_color
        e[fr] = 0.0  # a window frame does not glow
    col[inside] = c
    em[inside] = e


def _object_surface(prim: Primitive, qx, qy, qz) -> Tuple[np.ndarray, np.ndarray, Any]:
    """Normal, albedo and emission of points on one object; a separate top material where it has one."""
    nrm, u, v, sub = prim.surface(qx, qy, qz)
    mats = prim.materials()
    if len(mats) == 1 or mats[1] is mats[0] or not sub.any():
        return nrm, texture(mats[0], u, v), mats[0].emission
    col = np.empty((qx.size, 3))
    for s in (0, 1):
        m = sub == s
        if m.any():
            col[m] = texture(mats[s], u[m], v[m])
    return nrm, col, 0.0


def _radiance(scene: Scene, normal: np.ndarray, px, py, pz) -> np.ndarray:
    """Incoming light at every hit point: ambient plus each point light, Lambertian, with hard shadows."""
    # Ambient rises slightly for upward normals (light bouncing off the ceiling/floor).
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
    return radiance


def _develop(color: np.ndarray, exposure: float, rgb_noise: float, rng: np.random.Generator,
             h: int, w: int) -> Tuple[np.ndarray, np.ndarray]:
    """Auto-expose, gamma-encode and add sensor noise: the uint8 image and the exposed luminance."""
    lum = color @ np.array([0.2126, 0.7152, 0.0722])
    # The 97th percentile, not the maximum, sets the exposure: a few very bright pixels (a window) do not
    # darken the whole image.
    ref = float(np.percentile(lum, 97.0))
    scale = exposure / max(ref, 1e-6)
    color = np.clip(color * scale, 0.0, 1.0) ** (1.0 / 2.2)
    rgb = color.reshape(h, w, 3) * 255.0
    if rgb_noise > 0:
        rgb = rgb + rng.normal(0.0, rgb_noise, rgb.shape)
    rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    return rgb, lum * scale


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

