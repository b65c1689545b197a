"""What :func:`render` draws: the room and its decals, lights, the NYU camera and the :class:`Scene`.

Coordinates are metres with z up; the room is the box ``[0, width] x [0,
length] x [0, height]`` and the camera must stand inside it, so every pixel
sees a surface.

    >>> from grmc_plugin.data.synthetic import FLOOR, Camera, Room, Scene, nyu_intrinsics
    >>> scene = Scene(room=Room(6.0, 4.0, 2.8), camera=Camera((3.0, 2.0, 1.4)))
    >>> scene.room.face_material(FLOOR).kind, len(scene.room.walls)
    ('flat', 4)
    >>> [round(float(f), 2) for f in nyu_intrinsics((48, 64))]  # (fx, fy, cx, cy) at 64 x 48
    [51.89, 51.95, 32.11, 24.92]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

from .primitives import Primitive, Vec3
from .textures import Color, Material

__all__ = ["NYU_FX", "NYU_FY", "NYU_CX", "NYU_CY", "nyu_intrinsics", "FLOOR", "CEILING", "WALL_X0", "WALL_X1",
           "WALL_Y0", "WALL_Y1", "Decal", "Room", "Light", "Camera", "Scene"]

# NYU Depth v2 RGB intrinsics at 640 x 480 (pixel centres at integer coordinates).
NYU_FX = 518.8579
NYU_FY = 519.4696
NYU_CX = 325.5824
NYU_CY = 253.7362
_NYU_W, _NYU_H = 640, 480


def nyu_intrinsics(size: Tuple[int, int]) -> Tuple[float, float, float, float]:
    """NYU's ``(fx, fy, cx, cy)`` scaled to an output ``size = (H, W)``.

    The principal point is scaled in continuous coordinates (pixel centre at
    ``j + 0.5``), so a half-size image keeps the same field of view and the
    same relative principal point.
    """
    h, w = size
    sx, sy = w / _NYU_W, h / _NYU_H
    return (NYU_FX * sx, NYU_FY * sy, (NYU_CX + 0.5) * sx - 0.5, (NYU_CY + 0.5) * sy - 0.5)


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

