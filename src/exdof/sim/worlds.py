"""Procedural indoor worlds built with ``mujoco.MjSpec``, deterministic in their name.

Families:

- ``wheeled/<seed>`` (any non-negative seed): two to four rooms of varied size, in a row, an
  L or a 2 x 2 block, joined by doorways; for the wheeled robot's data.
- ``arm/0``, ``arm/1``, ``arm/2``: three fixed offices, each with a desk against a wall where the
  arm is mounted (``Layout.arm_base``; ``World.arm_base_pose()``), and a second room through a
  doorway; the Arm data and the evaluation use them, and the wheeled robot can drive in them too.
- ``heldout/<seed>``: offices like ``arm/`` with other layouts, textures and furniture (a
  separate seed stream), never used for training.

Every world has textured floors (wood, tiles, carpet), wallpapered walls, ceilings, windows,
posters and doors, furniture built from primitives (desks, shelves with books, cabinets,
chairs, plants, lamps) and several fixed lights. Lighting belongs to the world: the headlight is
off, so a really rotated camera and a virtually rotated one see the same scene.

World frame: z up, the floor at z = 0, metres.
"""

from __future__ import annotations

import hashlib
import math

import mujoco
import numpy as np

from exdof.errors import WorldError
from exdof.sim import textures as tex
from exdof.sim.layout import Layout, Rect
from exdof.sim.objects import add_objects, add_tray
from exdof.sim.ur3e import HOME, add_ur3e
from exdof.sim.wheeled import BASE_RADIUS, CAMERA_HEIGHT, default_T_c, mast_geometry

__all__ = ["FAMILIES", "parse_world_name", "build_layout", "build_spec"]

FAMILIES = ("wheeled", "arm", "heldout")
WALL = 0.1  # wall thickness, m
DOOR_WIDTH = 1.0
DOOR_HEIGHT = 2.1


def parse_world_name(name: str) -> tuple[str, int]:
    """``"wheeled/12"`` -> ``("wheeled", 12)``, with a clear error for anything else."""
    family, sep, num = name.partition("/")
    if not sep or family not in FAMILIES or not num.isdigit():
        raise WorldError(f"unknown world {name!r}: use wheeled/<seed>, arm/0, arm/1, arm/2 or heldout/<seed>")
    index = int(num)
    if family == "arm" and index > 2:
        raise WorldError(f"there are three arm worlds, arm/0..arm/2; got {name!r}")
    return family, index


def _rng(name: str) -> np.random.Generator:
    digest = hashlib.sha256(name.encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _room_grid(rng: np.random.Generator, family: str) -> list[Rect]:
    """Rooms as cells of a small grid (row, L or 2 x 2), with varied widths and depths."""
    if family == "wheeled":
        shape = rng.choice(["row2", "row3", "L", "block"], p=[0.25, 0.3, 0.25, 0.2])
    else:
        shape = rng.choice(["row2", "L"])
    widths = rng.uniform(3.0, 6.0, 3)
    depths = rng.uniform(3.0, 5.0, 2) if family == "wheeled" else rng.uniform(4.0, 5.5, 2)
    if family != "wheeled":
        widths[0] = rng.uniform(4.5, 6.5)  # the office with the desk
    cells = {
        "row2": [(0, 0), (1, 0)],
        "row3": [(0, 0), (1, 0), (2, 0)],
        "L": [(0, 0), (1, 0), (0, 1)],
        "block": [(0, 0), (1, 0), (0, 1), (1, 1)],
    }[str(shape)]
    xs = np.concatenate([[0.0], np.cumsum(widths + WALL)])
    ys = np.concatenate([[0.0], np.cumsum(depths + WALL)])
    return [Rect(xs[i], ys[j], xs[i] + widths[i], ys[j] + depths[j]) for i, j in cells]


def build_layout(name: str) -> Layout:
    """The deterministic layout of world ``name`` (rooms, doorways, furniture, desk)."""
    family, _ = parse_world_name(name)
    rng = _rng(name)
    rooms = _room_grid(rng, family)
    layout = Layout(name=name, rooms=rooms, height=float(rng.uniform(2.5, 3.0)))
    # Doorways in every shared wall between adjacent rooms.
    for i, a in enumerate(rooms):
        for b in rooms[i + 1 :]:
            if abs(a.x1 + WALL - b.x0) < 1e-6 or abs(b.x1 + WALL - a.x0) < 1e-6:  # side by side in x
                lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
                if hi - lo > DOOR_WIDTH + 0.4:
                    x = a.x1 + WALL / 2 if a.x1 < b.x0 else b.x1 + WALL / 2
                    layout.doorways.append((x, float(rng.uniform(lo + 0.7, hi - 0.7)), "y"))
            elif abs(a.y1 + WALL - b.y0) < 1e-6 or abs(b.y1 + WALL - a.y0) < 1e-6:
                lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
                if hi - lo > DOOR_WIDTH + 0.4:
                    y = a.y1 + WALL / 2 if a.y1 < b.y0 else b.y1 + WALL / 2
                    layout.doorways.append((float(rng.uniform(lo + 0.7, hi - 0.7)), y, "x"))
    keep_clear = [Rect(x - 0.8, y - 0.8, x + 0.8, y + 0.8) for x, y, _ in layout.doorways]
    if family != "wheeled":
        office = rooms[0]
        # The desk along the office's back wall (y0), away from the corners.
        w, d, h = float(rng.uniform(1.4, 1.8)), 0.75, 0.74
        cx = float(rng.uniform(office.x0 + w / 2 + 0.4, office.x1 - w / 2 - 0.4))
        top = Rect(cx - w / 2, office.y0, cx + w / 2, office.y0 + d)
        layout.desk = (top, h)
        layout.furniture.append(("desk", top, h))
        # The arm near the desk's back edge; yaw -pi/2 turns the base's -x axis (where UR arms
        # reach) into the room (+y).
        layout.arm_base = (cx, office.y0 + 0.3, h, -math.pi / 2)
        keep_clear.append(top.grow(0.5))
    kinds = ["shelf", "cabinet", "chair", "plant", "lamp", "desk"]
    for room in rooms:
        for _ in range(int(rng.integers(3, 7))):
            kind = str(rng.choice(kinds, p=[0.2, 0.2, 0.2, 0.2, 0.1, 0.1]))
            for _attempt in range(20):
                rect, height = _place(rng, kind, room)
                if rect is None:
                    continue
                if any(rect.grow(0.35).overlaps(o) for o in keep_clear + [f for _, f, _ in layout.furniture]):
                    continue
                layout.furniture.append((kind, rect, height))
                break
    # Footprints grown by 3 cm: handles and side boards stand out of the nominal rectangles.
    layout.obstacles = [f.grow(0.03) for _, f, _ in layout.furniture]
    for room in rooms:  # then the walls' footprints, room by room, as build_spec builds them
        for axis, fixed, segments, _ in _wall_sides(layout, room):
            for a, c in segments:
                (x, y), (hx, hy) = _wall_box(axis, fixed, a, c)
                layout.obstacles.append(Rect(x - hx, y - hy, x + hx, y + hy))
    return layout


_SIZES = {  # kind: (width, depth, height) ranges, m
    "shelf": ((0.8, 1.4), (0.3, 0.4), (1.6, 2.1)),
    "cabinet": ((0.5, 1.0), (0.4, 0.6), (0.7, 1.2)),
    "chair": ((0.45, 0.5), (0.45, 0.5), (0.85, 1.0)),
    "plant": ((0.35, 0.5), (0.35, 0.5), (0.8, 1.6)),
    "lamp": ((0.3, 0.35), (0.3, 0.35), (1.4, 1.8)),
    "desk": ((1.1, 1.6), (0.6, 0.8), (0.72, 0.76)),
}


def _place(rng: np.random.Generator, kind: str, room: Rect) -> tuple[Rect | None, float]:
    (w0, w1), (d0, d1), (h0, h1) = _SIZES[kind]
    w, d, h = rng.uniform(w0, w1), rng.uniform(d0, d1), rng.uniform(h0, h1)
    if room.x1 - room.x0 < w + 0.2 or room.y1 - room.y0 < w + 0.2:
        return None, 0.0
    # Against a random wall, or (chairs, plants) anywhere.
    side = int(rng.integers(0, 5 if kind in ("chair", "plant") else 4))
    if side == 4:
        x = rng.uniform(room.x0 + 0.3, room.x1 - 0.3 - w)
        y = rng.uniform(room.y0 + 0.3, room.y1 - 0.3 - d)
        return Rect(x, y, x + w, y + d), h
    if side in (2, 3):
        w, d = d, w
    x = rng.uniform(room.x0, room.x1 - w)
    y = rng.uniform(room.y0, room.y1 - d)
    x = {0: x, 1: x, 2: room.x0, 3: room.x1 - w}[side]
    y = {0: room.y0, 1: room.y1 - d, 2: y, 3: y}[side]
    return Rect(x, y, x + w, y + d), h


# ----------------------------------------------------------------------------------- MjSpec
class _Builder:
    """Adds textured primitives to an MjSpec, with one material per generated texture."""

    def __init__(self, spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        self.n = 0

    def material(self, kind: str, repeat: tuple[float, float] = (1.0, 1.0), size: int | None = None) -> str:
        img = tex.TEXTURES[kind](self.rng, size) if size else tex.TEXTURES[kind](self.rng)
        self.n += 1
        name = f"{kind}{self.n}"
        t = self.spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D)
        t.width, t.height, t.nchannel = img.shape[1], img.shape[0], 3
        t.data = np.ascontiguousarray(img[::-1]).tobytes()  # MuJoCo's texture rows run bottom-up
        m = self.spec.add_material(name=name)
        m.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
        m.texrepeat = list(repeat)
        m.texuniform = True
        m.specular, m.shininess, m.reflectance = 0.05, 0.1, 0.0
        return name

    def box(self, body, center, half, material: str | None = None, rgba=None, name: str | None = None):
        g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(center), size=list(half))
        if name:
            g.name = name
        if material:
            g.material = material
        if rgba is not None:
            g.rgba = list(rgba)
        return g

    def geom(self, body, kind, center, size, rgba=None, material=None, euler=None):
        g = body.add_geom(type=kind, pos=list(center), size=list(size))
        if rgba is not None:
            g.rgba = list(rgba)
        if material:
            g.material = material
        if euler is not None:
            g.alt.euler = list(euler)
        return g


def _wall_segments(lo: float, hi: float, openings: list[tuple[float, float]]) -> list[tuple[float, float]]:
    segs, start = [], lo
    for a, b in sorted(openings):
        if a > start:
            segs.append((start, a))
        start = max(start, b)
    if hi > start:
        segs.append((start, hi))
    return segs


def build_spec(layout: Layout, *, shadows: bool = False, antialias: bool = False) -> mujoco.MjSpec:
    """The MjSpec of a layout: rooms, walls with doorways, decor, furniture and lights."""
    rng = _rng(layout.name + "/materials")
    spec = mujoco.MjSpec()
    spec.modelname = layout.name.replace("/", "_")
    spec.compiler.degree = False  # joint ranges in radians, like everything in exdof
    spec.visual.headlight.active = 0
    spec.visual.headlight.ambient = [0.0, 0.0, 0.0]
    spec.visual.headlight.diffuse = [0.0, 0.0, 0.0]
    spec.visual.quality.offsamples = 4 if antialias else 0
    # One quad per box face: the default (4) tessellates the large walls and floors 16x, which
    # costs the CPU rasteriser about 40% of a frame for no visible change under fixed lights.
    spec.visual.quality.numquads = 1
    # Coarser tessellation of cylinders, capsules and spheres (default 28 x 16): invisible at a
    # few hundred pixels per lens, and a third of the frame time of a world with the arm.
    spec.visual.quality.numslices = 12
    spec.visual.quality.numstacks = 6
    spec.visual.quality.shadowsize = 2048 if shadows else 0
    spec.visual.map.znear = 0.005
    spec.visual.global_.offwidth = 1024
    spec.visual.global_.offheight = 1024
    b = _Builder(spec, rng)
    world = spec.worldbody
    H = layout.height
    for i, room in enumerate(layout.rooms):
        (cx, cy), hx, hy = room.center, (room.x1 - room.x0) / 2 + WALL, (room.y1 - room.y0) / 2 + WALL
        floor = b.material(str(rng.choice(["wood", "tiles", "carpet"])), repeat=(0.5, 0.5))
        b.box(world, (cx, cy, -0.05), (hx, hy, 0.05), floor, name=f"floor{i}")
        ceil = b.material("wallpaper", repeat=(0.3, 0.3))
        b.box(world, (cx, cy, H + 0.05), (hx, hy, 0.05), ceil, name=f"ceiling{i}")
        paper = b.material("wallpaper", repeat=(1.0, 1.0))
        _room_walls(b, layout, room, paper, H)
        _room_decor(b, rng, layout, room, H)
        # One spot light per room under the ceiling (OpenGL's fixed pipeline renders at most
        # eight lights; MuJoCo's point lights do not light the classic renderer at all).
        light = world.add_light(pos=[cx, cy, H - 0.25], dir=[0, 0, -1])
        light.type = mujoco.mjtLightType.mjLIGHT_SPOT
        light.cutoff, light.exponent = 85.0, 2.0
        light.diffuse = [0.5, 0.48, 0.45]
        light.ambient = [0.05, 0.05, 0.05]
        light.specular = [0.02, 0.02, 0.02]
        light.castshadow = shadows
        b.box(world, (cx, cy, H - 0.01), (0.3, 0.3, 0.01), rgba=(1.0, 1.0, 0.95, 1.0))  # the lamp panel
    # The world's ambient and a soft sun through the windows: one directional light for all rooms.
    sun = world.add_light(pos=[0, 0, H + 1.0], dir=[0.35, 0.25, -1.0])
    sun.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    sun.diffuse = [0.3, 0.3, 0.3]
    sun.ambient = [0.45, 0.45, 0.45]
    sun.specular = [0.0, 0.0, 0.0]
    sun.castshadow = shadows
    for kind, rect, height in layout.furniture:
        _furniture(b, rng, kind, rect, height)
    _add_wheeled_robot(spec)
    # Every world has the objects, parked (hidden, so a world's views are as without them): the
    # arm's desk objects, and in wheeled worlds the objects a collection may carry in front of
    # the robot (:mod:`exdof.sim.carry`). Their draws come last, so nothing else changes.
    add_objects(b, rng)
    add_tray(b)  # after the objects' draws too
    if layout.arm_base is not None:
        x, y, z, yaw = layout.arm_base
        add_ur3e(spec, world, (x, y, z), yaw)
        key = spec.add_key(name="home")
        key.qpos = [*HOME, 0.0, 0.0]
        key.ctrl = [*HOME, 0.0, 0.0]
    return spec


WHEELED_BODY = "wheeled_base"


def _add_wheeled_robot(spec: mujoco.MjSpec) -> None:
    """The wheeled robot's visible body (a mocap body, parked below the floor until placed): a
    Turtlebot2-like disc base with two plates and a mast carrying the camera at 0.9 m."""
    body = spec.worldbody.add_body(name=WHEELED_BODY, pos=[0.0, 0.0, -20.0], mocap=True)
    cyl, box = mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX
    dark, grey = (0.12, 0.12, 0.13, 1.0), (0.6, 0.6, 0.62, 1.0)
    for g in (
        body.add_geom(type=cyl, size=[BASE_RADIUS, 0.05], pos=[0, 0, 0.06], rgba=dark),
        body.add_geom(type=cyl, size=[BASE_RADIUS * 0.95, 0.005], pos=[0, 0, 0.2], rgba=grey),
        body.add_geom(type=cyl, size=[BASE_RADIUS * 0.95, 0.005], pos=[0, 0, 0.4], rgba=grey),
    ):
        g.contype = g.conaffinity = 0
    cam = default_T_c()[:3, 3]
    half, holder_z = mast_geometry(CAMERA_HEIGHT)
    mast = body.add_geom(name="wheeled_mast", type=cyl, size=[0.012, half], pos=[cam[0], cam[1], half], rgba=grey)
    holder = body.add_geom(
        name="wheeled_holder", type=box, size=[0.01, 0.02, 0.01], pos=[cam[0], cam[1], holder_z], rgba=dark
    )
    mast.contype = mast.conaffinity = holder.contype = holder.conaffinity = 0


def _wall_sides(
    layout: Layout, room: Rect
) -> list[tuple[str, float, list[tuple[float, float]], list[tuple[float, float]]]]:
    """The four walls of ``room`` as ``(axis, fixed, segments, openings)``: the wall runs along
    ``axis`` at ``fixed`` (m), built as ``segments`` ``(lo, hi)`` around the doorway
    ``openings`` ``(lo, hi)`` (m along the axis)."""
    sides = []
    for axis, fixed, lo, hi in (
        ("x", room.y0 - WALL / 2, room.x0 - WALL, room.x1 + WALL),
        ("x", room.y1 + WALL / 2, room.x0 - WALL, room.x1 + WALL),
        ("y", room.x0 - WALL / 2, room.y0, room.y1),
        ("y", room.x1 + WALL / 2, room.y0, room.y1),
    ):
        openings = [
            (c - DOOR_WIDTH / 2, c + DOOR_WIDTH / 2)
            for dx, dy, dax in layout.doorways
            if dax == axis and abs((dy if axis == "x" else dx) - fixed) < 1e-6
            for c in [(dx if axis == "x" else dy)]
        ]
        sides.append((axis, fixed, _wall_segments(lo, hi, openings), openings))
    return sides


def _wall_box(axis: str, fixed: float, a: float, c: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """The floor centre ``(x, y)`` and half sizes ``(hx, hy)`` (m) of the wall segment ``(a, c)``
    along ``axis`` at ``fixed``."""
    mid, half = 0.5 * (a + c), 0.5 * (c - a)
    return ((mid, fixed), (half, WALL / 2)) if axis == "x" else ((fixed, mid), (WALL / 2, half))


def _room_walls(b: _Builder, layout: Layout, room: Rect, material: str, H: float) -> None:
    """The walls of ``room`` (their footprints are already in ``layout.obstacles``), ``H`` m high,
    with lintels above the doorways."""
    world = b.spec.worldbody
    for axis, fixed, segments, openings in _wall_sides(layout, room):
        for a, c in segments:
            (x, y), (hx, hy) = _wall_box(axis, fixed, a, c)
            b.box(world, (x, y, H / 2), (hx, hy, H / 2), material)
        for a, c in openings:  # lintels above the doorways
            mid = 0.5 * (a + c)
            h = (H - DOOR_HEIGHT) / 2
            center = (mid, fixed, DOOR_HEIGHT + h) if axis == "x" else (fixed, mid, DOOR_HEIGHT + h)
            size = (DOOR_WIDTH / 2, WALL / 2, h) if axis == "x" else (WALL / 2, DOOR_WIDTH / 2, h)
            b.box(world, center, size, material)


def _room_decor(b: _Builder, rng: np.random.Generator, layout: Layout, room: Rect, H: float) -> None:
    """Windows, posters and (closed) doors flat on the walls, clear of the doorways."""
    world = b.spec.worldbody
    walls = [
        ("x", room.y0 + 0.006, room.x0, room.x1),
        ("x", room.y1 - 0.006, room.x0, room.x1),
        ("y", room.x0 + 0.006, room.y0, room.y1),
        ("y", room.x1 - 0.006, room.y0, room.y1),
    ]
    for axis, fixed, lo, hi in walls:
        used: list[tuple[float, float]] = [
            (c - 0.9, c + 0.9)
            for dx, dy, dax in layout.doorways
            if dax == axis and abs((dy if axis == "x" else dx) - fixed) < 0.2
            for c in [(dx if axis == "x" else dy)]
        ]
        for kind in rng.permutation(["window", "poster", "poster", "door"])[: int(rng.integers(1, 4))]:
            w, h, z = {"window": (1.2, 1.1, 1.5), "poster": (0.6, 0.8, 1.5), "door": (0.9, 2.0, 1.0)}[str(kind)]
            for _ in range(10):
                c = float(rng.uniform(lo + w / 2 + 0.1, hi - w / 2 - 0.1)) if hi - lo > w + 0.2 else None
                if c is None or any(a < c + w / 2 and c - w / 2 < bb for a, bb in used):
                    continue
                used.append((c - w / 2, c + w / 2))
                mat = b.material(str(kind), repeat=(1.0 / w, 1.0 / h))
                center = (c, fixed, z) if axis == "x" else (fixed, c, z)
                size = (w / 2, 0.005, h / 2) if axis == "x" else (0.005, w / 2, h / 2)
                b.box(world, center, size, mat)  # texrepeat 1/w x 1/h per metre: one image per item
                break


def _furniture(b: _Builder, rng: np.random.Generator, kind: str, r: Rect, h: float) -> None:
    world = b.spec.worldbody
    body = world.add_body(name=f"{kind}{len(b.spec.bodies)}")
    (cx, cy), hx, hy = r.center, (r.x1 - r.x0) / 2, (r.y1 - r.y0) / 2
    cyl, sph = mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE
    dark = (0.2, 0.2, 0.22, 1.0)
    if kind == "desk":
        top = b.material("wood", repeat=(1.0, 1.0))
        b.box(body, (cx, cy, h - 0.02), (hx, hy, 0.02), top)
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg = (cx + sx * (hx - 0.04), cy + sy * (hy - 0.04), (h - 0.04) / 2)
                b.box(body, leg, (0.025, 0.025, (h - 0.04) / 2), rgba=dark)
    elif kind == "shelf":
        side = b.material("wood", repeat=(1.5, 1.5))
        levels = int(rng.integers(3, 6))
        long_x = hx >= hy
        for k in range(levels + 1):
            z = 0.05 + k * (h - 0.1) / levels
            b.box(body, (cx, cy, z), (hx, hy, 0.015), side)
            if k < levels:  # a row of books: one textured box per level
                gap = (h - 0.1) / levels
                bh = 0.85 * gap
                width = 2 * (hx if long_x else hy) - 0.04
                mat = b.material("books", repeat=(1.0 / width, 1.0 / bh))
                pos = (cx, cy, z + 0.015 + bh / 2)
                half = (width / 2, 0.85 * hy, bh / 2) if long_x else (0.85 * hx, width / 2, bh / 2)
                b.box(body, pos, half, mat)
        for s in (-1, 1):
            pos = (cx + s * hx, cy, h / 2) if long_x else (cx, cy + s * hy, h / 2)
            half = (0.015, hy, h / 2) if long_x else (hx, 0.015, h / 2)
            b.box(body, pos, half, side)
    elif kind == "cabinet":
        mat = b.material("fabric", repeat=(2.0, 2.0))
        b.box(body, (cx, cy, h / 2), (hx, hy, h / 2), mat)
        handle = (0.08 if hx > hy else hx + 0.02, 0.08 if hy >= hx else hy + 0.02, 0.015)
        b.box(body, (cx, cy, h / 2 + 0.1), handle, rgba=(0.85, 0.85, 0.85, 1))
    elif kind == "chair":
        mat = b.material("fabric", repeat=(3.0, 3.0))
        seat = 0.45
        b.box(body, (cx, cy, seat), (hx, hy, 0.03), mat)
        b.box(body, (cx, cy + hy - 0.02, (seat + h) / 2), (hx, 0.02, (h - seat) / 2), mat)
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg = (cx + sx * (hx - 0.03), cy + sy * (hy - 0.03), seat / 2)
                b.geom(body, cyl, leg, (0.015, seat / 2), rgba=dark)
    elif kind == "plant":
        pot = 0.25
        b.geom(body, cyl, (cx, cy, pot / 2), (min(hx, hy) * 0.7, pot / 2), rgba=np.append(rng.uniform(0.4, 0.7, 3), 1))
        leaf = np.array([0.15, 0.45, 0.15, 1.0]) * rng.uniform(0.7, 1.2)
        leaf[3] = 1.0
        for _ in range(int(rng.integers(3, 7))):  # foliage, kept within the plant's footprint
            r = min(hx, hy) * rng.uniform(0.6, 1.0)
            p = (cx + rng.uniform(-1, 1) * (hx - r), cy + rng.uniform(-1, 1) * (hy - r), rng.uniform(pot + r, h - r))
            b.geom(body, sph, p, (r,), rgba=np.clip(leaf, 0, 1))
    elif kind == "lamp":
        b.geom(body, cyl, (cx, cy, 0.02), (hx, 0.02), rgba=(0.2, 0.2, 0.2, 1))
        b.geom(body, cyl, (cx, cy, h / 2), (0.015, h / 2), rgba=(0.3, 0.3, 0.3, 1))
        b.geom(body, cyl, (cx, cy, h - 0.1), (hx, 0.12), rgba=np.append(rng.uniform(0.6, 1.0, 3), 1))
