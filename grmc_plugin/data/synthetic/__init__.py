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

Layout of this package (everything is importable from ``grmc_plugin.data.synthetic``):

- ``textures``: value noise, :class:`Material` and the texture registry (:func:`register_texture`);
- ``primitives``: :class:`Box`, :class:`Sphere`, :class:`Cylinder`;
- ``world``: :class:`Room`, :class:`Decal`, :class:`Light`, :class:`Camera`, :class:`Scene`, NYU intrinsics;
- ``renderer``: :func:`render`;
- ``materials`` and ``furniture``: random materials, furniture pieces and the weighted furniture registry
  (:func:`register_furniture`);
- ``scenes``: :func:`sample_scene`;
- ``dataset``: :func:`render_scene`, :func:`item_seed` and :class:`SyntheticRGBD`.
"""


from __future__ import annotations

from .dataset import SPLITS, SyntheticRGBD, item_seed, render_scene
from .furniture import FURNITURE, FurnitureBuilder, FurnitureFn, list_furniture, register_furniture
from .furniture import _Piece as _Piece  # what a furniture builder returns; importable here as before the split
from .primitives import Box, Cylinder, Primitive, Sphere
from .renderer import render
from .scenes import CAMERA_CLEARANCE, sample_scene
from .textures import TEXTURES, Material, TextureFn, list_textures, register_texture
from .world import (
    CEILING,
    FLOOR,
    NYU_CX,
    NYU_CY,
    NYU_FX,
    NYU_FY,
    WALL_X0,
    WALL_X1,
    WALL_Y0,
    WALL_Y1,
    Camera,
    Decal,
    Light,
    Room,
    Scene,
    nyu_intrinsics,
)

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
    # Registries and types for extending the scenes.
    "TEXTURES",
    "FURNITURE",
    "FurnitureBuilder",
    "FurnitureFn",
    "TextureFn",
    "Primitive",
    # Room face ids (what ``render(...)["face"]`` holds for the room) and the camera clearance.
    "FLOOR",
    "CEILING",
    "WALL_X0",
    "WALL_X1",
    "WALL_Y0",
    "WALL_Y1",
    "CAMERA_CLEARANCE",
]
