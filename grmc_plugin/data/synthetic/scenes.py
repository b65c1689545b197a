"""The scene sampler: :func:`sample_scene` draws a room, its decals, a camera, furniture and lights from a seed.

Rooms are roughly 3-6.5 m x 3-8.5 m x 2.4-3.2 m, so the depths span about
0.5-10 m like NYU Depth v2. The camera mostly stands near a wall looking
across the room; furniture stands against walls, around tables or anywhere
it fits, never within :data:`CAMERA_CLEARANCE` of the camera.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .furniture import FURNITURE, _Piece, _place
from .materials import (
    _BRIGHT,
    _FABRICS,
    _floor_material,
    _jitter_color,
    _paint,
    _pick,
    _poster_material,
    _seed,
    _wall_material,
    _wood,
)
from .primitives import _INF, Primitive
from .textures import Material
from .world import FLOOR, WALL_X0, WALL_X1, WALL_Y0, WALL_Y1, Camera, Decal, Light, Room, Scene

__all__ = ["sample_scene", "CAMERA_CLEARANCE"]

# --------------------------------------------------------------------------------------------
# Floor-plan geometry: footprints are axis-aligned (x0, y0, x1, y1) rectangles in metres
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------------


def _free_distance(room: Room, x: float, y: float, yaw: float) -> float:
    """Horizontal distance from ``(x, y)`` to the wall straight ahead along ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    tx = (room.width - x) / c if c > 1e-9 else (-x / c if c < -1e-9 else _INF)
    ty = (room.length - y) / s if s > 1e-9 else (-y / s if s < -1e-9 else _INF)
    return min(tx, ty)


def _sample_camera(rng: np.random.Generator, room: Room) -> Camera:
    """Eye height, then the standpoint (of 24 tries) with the most free view ahead, then pitch and roll."""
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



# --------------------------------------------------------------------------------------------
# Decals: image edges with no depth edge behind them
# --------------------------------------------------------------------------------------------

_Taken = Dict[int, List[Tuple[float, float]]]  # wall face -> occupied [a, b] spans along it


def _is_free(taken: _Taken, face: int, a: float, b: float) -> bool:
    return all(b + 0.1 < lo or a - 0.1 > hi for lo, hi in taken[face])


def _sample_decals(rng: np.random.Generator, room: Room) -> List[Decal]:
    """Skirting boards, windows, a door, posters and a rug, in that (drawing and painting) order."""
    spans = {WALL_X0: room.length, WALL_X1: room.length, WALL_Y0: room.width, WALL_Y1: room.width}
    taken: _Taken = {f: [] for f in spans}
    decals: List[Decal] = []
    if rng.random() < 0.5:  # skirting boards: an image edge along every wall's foot with no depth step
        sk = _paint(rng, [(0.92, 0.92, 0.9), (0.35, 0.25, 0.18), (0.2, 0.2, 0.2)])
        hs = float(rng.uniform(0.06, 0.12))
        decals += [Decal(f, 0.0, 0.0, span, hs, sk) for f, span in spans.items()]
    decals += _windows(rng, room, spans, taken)
    decals += _door(rng, room, spans, taken)
    decals += _posters(rng, room, spans, taken)
    decals += _rug(rng, room)
    return decals


def _windows(rng: np.random.Generator, room: Room, spans: Dict[int, float], taken: _Taken) -> List[Decal]:
    """Up to two glowing windows: large, at a fixed sill height."""
    out: List[Decal] = []
    for _ in range(int(rng.integers(0, 3))):
        face = int(rng.integers(2, 6))
        wdt = float(rng.uniform(0.8, 1.8))
        if spans[face] < wdt + 0.6:
            continue
        a = float(rng.uniform(0.3, spans[face] - wdt - 0.3))
        if not _is_free(taken, face, a, a + wdt):
            continue
        v0 = float(rng.uniform(0.7, 1.0))
        v1 = min(room.height - 0.2, v0 + float(rng.uniform(1.0, 1.5)))
        sky = Material("window", ((0.95, 0.95, 0.92), (0.55, 0.75, 1.0), (0.9, 0.9, 0.88)),
                       {"w": wdt, "h": v1 - v0, "panes_u": float(rng.integers(1, 4)),
                        "panes_v": float(rng.integers(1, 3))},
                       seed=_seed(rng), emission=float(rng.uniform(1.5, 3.0)))
        out.append(Decal(face, a, v0, a + wdt, v1, sky, frame=0.05, frame_color=(0.85, 0.85, 0.83)))
        taken[face].append((a, a + wdt))
    return out


def _door(rng: np.random.Generator, room: Room, spans: Dict[int, float], taken: _Taken) -> List[Decal]:
    """A door standing on the floor, tried in three rooms out of five."""
    if not rng.random() < 0.6:
        return []
    face = int(rng.integers(2, 6))
    wdt = float(rng.uniform(0.8, 0.95))
    if spans[face] <= wdt + 0.4:
        return []
    a = float(rng.uniform(0.2, spans[face] - wdt - 0.2))
    if not _is_free(taken, face, a, a + wdt):
        return []
    door = _wood(rng) if rng.random() < 0.6 else _paint(rng, [(0.9, 0.9, 0.88), (0.4, 0.3, 0.2)])
    frame_c = tuple(float(x) * 0.6 for x in door.colors[-1])
    taken[face].append((a, a + wdt))
    return [Decal(face, a, 0.0, a + wdt, min(2.05, room.height - 0.1), door, frame=0.05,
                  frame_color=frame_c)]  # type: ignore[arg-type]


def _posters(rng: np.random.Generator, room: Room, spans: Dict[int, float], taken: _Taken) -> List[Decal]:
    """Up to five posters, pictures and whiteboards: flat texture edges with no depth edge behind them."""
    out: List[Decal] = []
    for _ in range(int(rng.integers(1, 6))):
        face = int(rng.integers(2, 6))
        pw, ph = float(rng.uniform(0.3, 1.2)), float(rng.uniform(0.3, 1.0))
        if spans[face] < pw + 0.4:
            continue
        a = float(rng.uniform(0.2, spans[face] - pw - 0.2))
        if not _is_free(taken, face, a, a + pw):
            continue
        v0 = float(rng.uniform(0.9, max(0.95, room.height - ph - 0.3)))
        if rng.random() < 0.2:  # whiteboard
            mat = Material("flat", ((0.95, 0.95, 0.95),), {"noise": 0.01}, seed=_seed(rng))
        else:
            mat = _poster_material(rng, pw, ph)
        frame = float(rng.uniform(0.01, 0.04)) if rng.random() < 0.7 else 0.0
        out.append(Decal(face, a, v0, a + pw, v0 + ph, mat, frame=frame,
                         frame_color=_pick(rng, [(0.05, 0.05, 0.05), (0.9, 0.9, 0.88), (0.5, 0.35, 0.2)])))
        taken[face].append((a, a + pw))
    return out


def _rug(rng: np.random.Generator, room: Room) -> List[Decal]:
    """A rug on the floor, in half of the rooms."""
    if not rng.random() < 0.5:
        return []
    rw, rl = float(rng.uniform(1.0, 2.5)), float(rng.uniform(0.8, 2.0))
    rw, rl = min(rw, room.width - 0.4), min(rl, room.length - 0.4)
    x0 = float(rng.uniform(0.2, room.width - rw - 0.2))
    y0 = float(rng.uniform(0.2, room.length - rl - 0.2))
    c = np.asarray(_jitter_color(rng, _pick(rng, _FABRICS + _BRIGHT[:4])))
    kind = _pick(rng, ("stripes", "checker", "noise"))
    rug = Material(kind, (tuple(c), tuple(c * 0.55)), {"period": float(rng.uniform(0.1, 0.3)),
                   "scale": float(rng.uniform(0.15, 0.35)), "freq": 20.0}, seed=_seed(rng))
    return [Decal(FLOOR, x0, y0, x0 + rw, y0 + rl, rug, frame=float(rng.uniform(0.0, 0.08)),
                  frame_color=tuple(c * 0.4))]  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Furniture placement
# --------------------------------------------------------------------------------------------

_Pose = Tuple[float, float, float]  # x, y, yaw of a piece in the room


def _furnish(rng: np.random.Generator, room: Room, cam_xy: Sequence[float]) -> Tuple[List[Primitive],
                                                                                      List[Tuple[int, int]]]:
    """Four to eleven draws of a furniture piece, each placed where it fits (or dropped after six tries).

    Returns the placed primitives and the ``[start, end)`` range of each piece in them.
    """
    # Sorted by name: the order (and so every scene) does not depend on registration order.
    entries = FURNITURE.items()
    names = [n for n, _ in entries]
    weights = np.array([b.weight for _, b in entries])
    weights /= weights.sum()
    objects: List[Primitive] = []
    footprints: List[Tuple[float, float, float, float]] = []
    groups: List[Tuple[int, int]] = []
    tables: List[Tuple[float, float, float, float, float]] = []
    for _ in range(int(rng.integers(4, 12))):
        k = int(rng.choice(len(names), p=weights))
        name, piece = names[k], entries[k][1](rng, room)
        for _attempt in range(6):
            pose = _propose_pose(rng, name, piece, room, tables)
            if pose is None:
                continue
            x, y, yaw = pose
            fp = _footprint(x, y, piece.half_w, piece.half_d, yaw)
            if not _fits(fp, piece, room, cam_xy, footprints):
                continue
            footprints.append(fp)
            groups.append((len(objects), len(objects) + len(piece.parts)))
            objects += _place(piece, x, y, yaw)
            if name in ("table", "desk"):
                tables.append((x, y, piece.half_w, piece.half_d, yaw))
            break
    return objects, groups


def _propose_pose(rng: np.random.Generator, name: str, piece: _Piece, room: Room,
                  tables: Sequence[Tuple[float, float, float, float, float]]) -> Optional[_Pose]:
    """Where to try ``piece``: at a table (chairs), against a wall, or anywhere; None when it cannot fit."""
    if name == "chair" and tables and rng.random() < 0.7:
        return _pose_at_table(rng, tables)
    if piece.wall and rng.random() < 0.85:
        return _pose_against_wall(rng, piece, room)
    return _pose_anywhere(rng, piece, room)


def _pose_at_table(rng: np.random.Generator, tables: Sequence[Tuple[float, float, float, float, float]]) -> _Pose:
    """Chairs gather around tables, facing them."""
    tx, ty, thw, thd, tyaw = tables[int(rng.integers(len(tables)))]
    side = int(rng.integers(4))
    off = [(0, -(thd + 0.25)), (0, thd + 0.25), (-(thw + 0.25), 0), (thw + 0.25, 0)][side]
    c, s = math.cos(tyaw), math.sin(tyaw)
    x = tx + c * off[0] - s * off[1] + float(rng.uniform(-0.1, 0.1))
    y = ty + s * off[0] + c * off[1] + float(rng.uniform(-0.1, 0.1))
    # The front (+y) of a piece with yaw a points along (-sin a, cos a): turn it to the table.
    yaw = math.atan2(ty - y, tx - x) - math.pi / 2 + float(rng.uniform(-0.3, 0.3))
    return x, y, yaw


def _pose_against_wall(rng: np.random.Generator, piece: _Piece, room: Room) -> Optional[_Pose]:
    """Back to a random wall, facing into the room; None when the wall is too short for the piece."""
    wall = int(rng.integers(2, 6))
    yaw = _WALL_YAW[wall] + float(rng.uniform(-0.03, 0.03))
    gap = piece.half_d + 0.02
    if wall in (WALL_X0, WALL_X1):
        if room.length < 2 * piece.half_w + 0.1:
            return None
        y = float(rng.uniform(piece.half_w + 0.05, room.length - piece.half_w - 0.05))
        x = gap if wall == WALL_X0 else room.width - gap
    else:
        if room.width < 2 * piece.half_w + 0.1:
            return None
        x = float(rng.uniform(piece.half_w + 0.05, room.width - piece.half_w - 0.05))
        y = gap if wall == WALL_Y0 else room.length - gap
    return x, y, yaw


def _pose_anywhere(rng: np.random.Generator, piece: _Piece, room: Room) -> Optional[_Pose]:
    """Anywhere on the floor, at a random or roughly axis-aligned yaw; None when the room is too small."""
    ext = max(piece.half_w, piece.half_d) + 0.05
    if room.width < 2 * ext or room.length < 2 * ext:
        return None
    x = float(rng.uniform(ext, room.width - ext))
    y = float(rng.uniform(ext, room.length - ext))
    yaw = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.5 else float(
        _pick(rng, (0.0, math.pi / 2, math.pi, -math.pi / 2)) + rng.uniform(-0.15, 0.15))
    return x, y, yaw


def _fits(fp: Tuple[float, float, float, float], piece: _Piece, room: Room, cam_xy: Sequence[float],
          footprints: Sequence[Tuple[float, float, float, float]]) -> bool:
    """Inside the room, clear of the camera and of every piece placed so far."""
    if fp[0] < 0.005 or fp[1] < 0.005 or fp[2] > room.width - 0.005 or fp[3] > room.length - 0.005:
        # Wall-aligned pieces may touch the wall within the tiny yaw jitter; anything else must fit.
        if not piece.wall:
            return False
    if _rect_distance(cam_xy[0], cam_xy[1], fp) < CAMERA_CLEARANCE:
        return False
    return not any(_overlaps(fp, other) for other in footprints)


# --------------------------------------------------------------------------------------------
# The whole scene
# --------------------------------------------------------------------------------------------


def _sample_room(rng: np.random.Generator) -> Room:
    """Size and surface materials of the room (decals come later, once the size is final)."""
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
    return room


def _sample_lights(rng: np.random.Generator, room: Room) -> List[Light]:
    """One or two point lights of one warm or cool tint, just below the ceiling."""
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
    return lights


def sample_scene(seed: int) -> Scene:
    """Draw a random room, its furniture, decals, lights and a camera from ``seed`` (deterministic).

        >>> scene = sample_scene(3)
        >>> len(scene.objects) == scene.groups[-1][1], scene == sample_scene(3)
        (True, True)
    """
    # One generator, drawn from in a fixed order: changing the order changes every scene.
    rng = np.random.default_rng(seed)
    room = _sample_room(rng)
    room.decals = _sample_decals(rng, room)
    camera = _sample_camera(rng, room)
    objects, groups = _furnish(rng, room, camera.position[:2])
    lights = _sample_lights(rng, room)
    return Scene(
        room=room,
        camera=camera,
        objects=objects,
        groups=groups,
        lights=lights,
        ambient=float(rng.uniform(0.12, 0.35)),
        exposure=float(rng.uniform(0.75, 0.95)),
    )
