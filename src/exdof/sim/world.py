"""A compiled world and its dual-fisheye rendering.

``make_world(name)`` builds the layout and MjSpec of :mod:`exdof.sim.worlds`, compiles it, and
returns a :class:`World`, whose :meth:`World.render` renders a dual-fisheye image for any free
camera pose. Headless: see :mod:`exdof.sim._gl` for the choice of ``MUJOCO_GL``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from exdof.errors import ConfigError, RenderError, ShapeError, WorldError
from exdof.geometry import DualFisheye, planar_to_pose
from exdof.sim import _gl
from exdof.sim.camera import FACES, MARGIN, CubemapLookup
from exdof.sim.layout import Layout
from exdof.sim.objects import OBJECTS, PARK, TRAY
from exdof.sim.ur3e import JOINT_NAMES
from exdof.sim.wheeled import default_T_c, mast_geometry
from exdof.sim.worlds import WHEELED_BODY, build_layout, build_spec

__all__ = ["RenderError", "RenderOptions", "World", "make_world"]

#: Geom group of hidden geoms (MuJoCo renders groups 0-2 by default).
HIDDEN_GROUP = 3

#: The renderer's near clip (m), absolute. MuJoCo's default (``znear`` times the world's extent,
#: about 13 cm in these worlds) would clip the gripper, the wrist and the camera's own holder out
#: of the views; a real lens sees them from a few millimetres.
NEAR_CLIP = 0.01


@dataclass(frozen=True)
class RenderOptions:
    """Rendering quality; each costs about 10x on the CPU. Lighting stays the world's."""

    shadows: bool = False
    antialias: bool = False


class FaceRenderer:
    """Renders the six cube faces of a camera into one ``S x 6S`` offscreen strip: six viewports,
    one scene update and one pixel read-back per frame (about 2x faster than six renders).

    Args:
        model: the MuJoCo model; its offscreen buffer must be at least ``6 S`` wide.
        face_size: S, pixels per face (margins included).
        shadows: render shadows (about 10x slower on a CPU).
    """

    def __init__(self, model: mujoco.MjModel, face_size: int, shadows: bool = False) -> None:
        S = face_size
        if 6 * S > model.vis.global_.offwidth or S > model.vis.global_.offheight:
            raise ConfigError(
                f"face size {S} needs an offscreen buffer of at least {6 * S} x {S}, the model has "
                f"{model.vis.global_.offwidth} x {model.vis.global_.offheight}: use a smaller face size or camera"
            )
        self.model, self.S = model, S
        try:
            from mujoco import gl_context

            if gl_context.GLContext is None:
                raise RenderError("no OpenGL backend selected")
            self._gl = gl_context.GLContext(6 * S, S)
            self._gl.make_current()
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        except Exception as exc:  # EGL or OSMesa missing, no GPU driver, wrong MUJOCO_GL, ...
            if _gl.MUJOCO_CHOSE_FIRST:
                raise RenderError(
                    "MuJoCo was imported before exdof.sim with no MUJOCO_GL set, so it chose a windowed "
                    "OpenGL backend and cannot render headless in this process. Set MUJOCO_GL=egl (or osmesa) "
                    "in the environment, or import exdof.sim before mujoco."
                ) from exc
            backend = os.environ.get("MUJOCO_GL", "")
            raise RenderError(
                f"MuJoCo could not create a headless OpenGL context with MUJOCO_GL={backend!r} ({exc}). "
                "Install the EGL libraries (libegl1, libgl1) or OSMesa (apt-get install libosmesa6), and set "
                "MUJOCO_GL=egl or MUJOCO_GL=osmesa before MuJoCo is first imported (exdof.sim sets egl if it "
                "is imported before mujoco)."
            ) from exc
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._rgb = np.empty((S, 6 * S, 3), dtype=np.uint8)
        self._full = mujoco.MjrRect(0, 0, 6 * S, S)
        self._tiles = [mujoco.MjrRect(i * S, 0, S, S) for i in range(6)]

    def render(
        self, data: mujoco.MjData, R_world_from_body: np.ndarray, p_world: np.ndarray, segmentation: bool = False
    ) -> np.ndarray:
        """The strip ``(S, 6 S, 3)`` uint8, face i in columns ``[i S, (i + 1) S)``, rows top-down;
        with ``segmentation``, ``(S, 6 S)`` int32 model geom ids instead (-1: nothing)."""
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        self._gl.make_current()
        # Several renderers may share the thread: bind this one's offscreen buffer again.
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        mujoco.mjv_updateScene(
            self.model, data, self._opt, self._pert, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self.scene
        )
        S = self.S
        tan_half = S / (S - 2.0 * MARGIN)
        near = NEAR_CLIP
        for i, (fwd, up) in enumerate(FACES):
            for gl in self.scene.camera:  # both eyes of the (mono) scene
                gl.pos[:] = p_world
                gl.forward[:] = R_world_from_body @ np.asarray(fwd)
                gl.up[:] = R_world_from_body @ np.asarray(up)
                gl.frustum_near, gl.frustum_far = near, 50.0
                gl.frustum_top, gl.frustum_bottom = near * tan_half, -near * tan_half
                gl.frustum_center, gl.frustum_width, gl.orthographic = 0.0, 0.0, 0
            mujoco.mjr_render(self._tiles[i], self.scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, None, self._full, self._ctx)
        rgb = self._rgb[::-1]  # OpenGL rows run bottom-up
        if not segmentation:
            return rgb
        # Segment colours encode the index in the scene's geom list, plus one (0: background).
        seg = rgb[..., 0].astype(np.int32) + (rgb[..., 1].astype(np.int32) << 8) + (rgb[..., 2].astype(np.int32) << 16)
        objid = np.array([self.scene.geoms[i].objid for i in range(self.scene.ngeom)] + [-1], dtype=np.int32)
        objtype = np.array([self.scene.geoms[i].objtype for i in range(self.scene.ngeom)] + [-1])
        objid[objtype != mujoco.mjtObj.mjOBJ_GEOM] = -1
        index = np.where((seg > 0) & (seg <= self.scene.ngeom), seg - 1, self.scene.ngeom)
        return objid[index]

    def close(self) -> None:
        if getattr(self, "_gl", None) is not None:
            self._gl.free()
            self._gl = None


class World:
    """A compiled indoor world.

    Attributes:
        name: the world's name, e.g. ``"arm/0"``.
        layout: rooms, doorways, obstacles, desk and arm base (see :class:`Layout`).
        model, data: the MuJoCo model and its state.
        default_camera_position: ``(3,)`` metres, a free point inside the main room (above the
            desk in arm and heldout worlds).
    """

    def __init__(self, name: str, options: RenderOptions | None = None) -> None:
        self.name = name
        self.options = options or RenderOptions()
        self.layout: Layout = build_layout(name)
        self.spec = build_spec(self.layout, shadows=self.options.shadows, antialias=self.options.antialias)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self.has_arm = self.layout.arm_base is not None
        if self.has_arm:
            mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key("home").id)
            self._arm_qpos = np.array([self.model.joint(f"ur3e_{n}").qposadr[0] for n in JOINT_NAMES])
        mujoco.mj_forward(self.model, self.data)
        self._renderers: dict[int, FaceRenderer] = {}
        # Parked mocap bodies (objects, the wheeled robot) are hidden (geom group 3, not
        # rendered): out of view anyway, but every drawn geom costs time on a CPU rasteriser.
        self._mocap_geoms = {
            self.model.body(b).name: np.flatnonzero(self.model.geom_bodyid == b)
            for b in range(self.model.nbody)
            if self.model.body_mocapid[b] >= 0
        }
        for geoms in self._mocap_geoms.values():
            self.model.geom_group[geoms] = HIDDEN_GROUP
        self._lookups: dict[tuple, CubemapLookup] = {}
        if self.has_arm:  # the arm's camera at home: above the desk
            self.default_camera_position = self.arm_camera_pose()[:3, 3].copy()
        else:
            x, y = self.layout.rooms[0].center
            self.default_camera_position = np.array([x, y, 1.0])

    def __repr__(self) -> str:
        return f"World({self.name!r}, {len(self.layout.rooms)} rooms, {self.model.ngeom} geoms)"

    def _renderer(self, face_size: int) -> FaceRenderer:
        if face_size not in self._renderers:
            self._renderers[face_size] = FaceRenderer(self.model, face_size, shadows=self.options.shadows)
        return self._renderers[face_size]

    def lookup(self, camera: DualFisheye, face_size: int | None = None) -> CubemapLookup:
        """The cached cubemap-to-fisheye lookup of ``camera``."""
        key = (id(camera), face_size)
        if key not in self._lookups:
            self._lookups[key] = CubemapLookup(camera, face_size)
        return self._lookups[key]

    def render_faces(self, T_world_from_camera: np.ndarray, face_size: int) -> np.ndarray:
        """The six cube faces as one strip ``(S, 6 S, 3)`` uint8 at the camera centre, aligned
        with the camera body frame (face order :data:`exdof.sim.camera.FACES`)."""
        T = np.asarray(T_world_from_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ShapeError(f"T_world_from_camera must be a finite 4x4 pose, got shape {T.shape}")
        return self._renderer(face_size).render(self.data, T[:3, :3], T[:3, 3])

    def render(self, T_world_from_camera: np.ndarray, camera: DualFisheye, face_size: int | None = None) -> np.ndarray:
        """A dual-fisheye image ``(H, 2H, 3)`` uint8 of the world from camera pose
        ``T_world_from_camera`` (4x4: the camera body frame in the world), black outside the circles."""
        lk = self.lookup(camera, face_size)
        faces = self.render_faces(T_world_from_camera, lk.face_size)
        img = lk.sample(faces)
        return img.round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()

    def robot_mask(
        self,
        T_world_from_camera: np.ndarray,
        camera: DualFisheye,
        face_size: int | None = None,
        end_effector: bool = False,
    ) -> np.ndarray:
        """``(H, 2H)`` bool: pixels that show the robot itself (the arm with its gripper, or the
        wheeled robot's base and mast), from segmentation rendering. With ``end_effector``, only
        the parts rigid with the arm's camera (flange, gripper, camera housing): a static mask."""
        lk = self.lookup(camera, face_size)
        T = np.asarray(T_world_from_camera, dtype=np.float64)
        ids = self._renderer(lk.face_size).render(self.data, T[:3, :3], T[:3, 3], segmentation=True)
        robot = np.zeros(self.model.ngeom + 1, dtype=np.float32)
        robot[self._end_effector_geoms if end_effector else self._robot_geoms] = 1.0
        strip = robot[np.where(ids >= 0, ids, self.model.ngeom)][..., None]
        return (lk.sample(strip, mode="nearest")[0] > 0.5).numpy()

    @property
    def _robot_geoms(self) -> np.ndarray:
        roots = [self.model.body(WHEELED_BODY).id]
        if self.has_arm:
            roots.append(self.model.body("ur3e_base").id)
        body = np.arange(self.model.nbody)
        root_of = body.copy()
        for b in body:  # walk up to the child of the world
            while self.model.body_parentid[root_of[b]] != 0:
                root_of[b] = self.model.body_parentid[root_of[b]]
        return np.flatnonzero(np.isin(root_of[self.model.geom_bodyid], roots))

    @property
    def _end_effector_geoms(self) -> np.ndarray:
        self.check_arm()
        flange = self.model.body("ur3e_flange").id
        bodies = [b for b in range(self.model.nbody) if self._descends(b, flange)]
        return np.flatnonzero(np.isin(self.model.geom_bodyid, bodies))

    def _descends(self, body: int, ancestor: int) -> bool:
        while body != ancestor and body != 0:
            body = self.model.body_parentid[body]
        return body == ancestor

    # ------------------------------------------------------------------ the wheeled robot, objects
    def set_wheeled_pose(self, x: float, y: float, yaw: float, T_c: np.ndarray | None = None) -> np.ndarray:
        """Place the wheeled robot's body at planar pose (x, y, yaw) (m, rad) and return its
        camera pose ``T_world_from_camera`` (4x4). ``T_c``: the camera mount ``T_base_from_camera``
        (default :func:`~exdof.sim.wheeled.default_T_c`); the mast is cut to end below it."""
        T_c = default_T_c() if T_c is None else np.asarray(T_c, dtype=np.float64)
        self._set_mast(float(T_c[2, 3]))
        self._set_mocap(WHEELED_BODY, (x, y, 0.0), yaw)
        T_base = planar_to_pose(torch.tensor([x, y, yaw], dtype=torch.float64)).numpy()
        return T_base @ T_c

    def _set_mast(self, height: float) -> None:
        """The mast from the base to just below a camera ``height`` m above the floor."""
        m = self.model
        mast, holder = m.geom("wheeled_mast").id, m.geom("wheeled_holder").id
        m.geom_size[mast, 1], m.geom_pos[holder, 2] = mast_geometry(height)
        m.geom_pos[mast, 2] = m.geom_size[mast, 1]

    def place_object(self, name: str, x: float, y: float, yaw: float = 0.0, z: float | None = None) -> None:
        """Stand object ``name`` (see :data:`exdof.sim.objects.OBJECTS`) at (x, y) with heading
        ``yaw``, its base at height ``z`` (m; default: the desk top, in worlds with a desk)."""
        if name not in OBJECTS:
            raise ConfigError(f"unknown object {name!r}; the objects are {OBJECTS}")
        if z is None and not self.has_arm:
            raise WorldError(f"world {self.name!r} has no desk (arm/ and heldout/ worlds do): give the height z")
        self._set_mocap(f"obj_{name}", (x, y, self.layout.desk[1] if z is None else z), yaw)

    def park_object(self, name: str) -> None:
        """Put object ``name`` away (out of every view)."""
        self._set_mocap(f"obj_{name}", PARK, 0.0)

    def place_tray(self, x: float, y: float, z: float, yaw: float = 0.0) -> None:
        """Lay the tray (:func:`exdof.sim.objects.add_tray`) with the middle of its top face at
        (x, y, z) (m), its long side across heading ``yaw`` (rad)."""
        self._set_mocap(TRAY, (x, y, z), yaw)

    def park_tray(self) -> None:
        """Put the tray away (out of every view)."""
        self._set_mocap(TRAY, PARK, 0.0)

    def _set_mocap(self, body: str, pos, yaw: float) -> None:
        self.model.geom_group[self._mocap_geoms[body]] = HIDDEN_GROUP if tuple(pos) == PARK else 0
        mocap = self.model.body(body).mocapid[0]
        self.data.mocap_pos[mocap] = pos
        self.data.mocap_quat[mocap] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        mujoco.mj_kinematics(self.model, self.data)

    # ------------------------------------------------------------------ the arm
    def check_arm(self) -> None:
        """:class:`~exdof.errors.WorldError` unless this world has the UR3e (arm/ and heldout/ worlds)."""
        if not self.has_arm:
            raise WorldError(f"world {self.name!r} has no arm (arm/ and heldout/ worlds do)")

    def set_arm_joints(self, q: np.ndarray) -> None:
        """Set the arm's joint angles ``(6,)`` (rad) kinematically (no dynamics) and update poses."""
        self.check_arm()
        self.data.qpos[self._arm_qpos] = np.asarray(q, dtype=np.float64)
        mujoco.mj_kinematics(self.model, self.data)

    def arm_base_pose(self) -> np.ndarray:
        """``T_world_from_base`` ``(4, 4)``: the arm's DH base frame {0} on the desk."""
        self.check_arm()
        x, y, z, yaw = self.layout.arm_base
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])

    def arm_joints(self) -> np.ndarray:
        """The arm's joint angles ``(6,)``, rad."""
        return self.data.qpos[self._arm_qpos].copy()

    def arm_camera_pose(self) -> np.ndarray:
        """``T_world_from_camera`` ``(4, 4)``: the end-effector camera's body frame in the world."""
        self.check_arm()
        site = self.data.site("ur3e_camera")
        T = np.eye(4)
        T[:3, :3] = site.xmat.reshape(3, 3)
        T[:3, 3] = site.xpos
        return T

    def free_point(self, x: float, y: float, margin: float = 0.2) -> bool:
        """Whether floor point (x, y) is inside a room and at least ``margin`` m from obstacles."""
        if not any(r.contains(x, y) for r in self.layout.rooms):
            return False
        return not any(o.grow(margin).contains(x, y) for o in self.layout.obstacles)


def make_world(name: str, options: RenderOptions | None = None) -> World:
    """The world ``name`` (``wheeled/<seed>``, ``arm/0..2``, ``heldout/<seed>``), compiled."""
    return World(name, options)
