"""A UR3e arm written from its Denavit-Hartenberg table, with a two-finger gripper and the
dual-fisheye camera at the end-effector.

No UR3e model can be downloaded here, so the MJCF is generated: one body per DH frame, a hinge
about each body's z axis, capsules along the links and cylinders at the joints with the real
arm's approximate radii, position actuators, and the joint limits of the real arm. The flange
pose equals the standard DH product (and ``ur_analytic_ik``'s forward kinematics) exactly.

Frames: ``base`` is the arm's DH frame {0} (z up, on the mounting surface); ``flange`` is
frame {6} (z along the tool axis). The camera's body frame (x forward along the tool axis, y
left, z up) sits at :data:`T_FLANGE_FROM_CAMERA` in the flange frame, offset so the gripper lies in
the lower part of the front lens image.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from exdof.geometry.kinematics import (  # re-exported: the model is built from them
    DH_A,
    DH_ALPHA,
    DH_D,
    HOME,
    JOINT_LIMITS,
    JOINT_NAMES,
    JOINT_VELOCITY_LIMITS,
    T_FLANGE_FROM_CAMERA,
    dh_forward,
    dh_transform,
)

__all__ = [
    "DH_A",
    "DH_ALPHA",
    "DH_D",
    "HOME",
    "JOINT_LIMITS",
    "JOINT_NAMES",
    "JOINT_VELOCITY_LIMITS",
    "T_FLANGE_FROM_CAMERA",
    "add_ur3e",
    "dh_forward",
]

#: Link radii (m) of the capsules along the DH segments and of the joint cylinders.
_RADII = (0.06, 0.054, 0.045, 0.04, 0.04, 0.035)


def _mat_to_quat(R: np.ndarray) -> list[float]:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(-1))
    return q.tolist()


def add_ur3e(spec: mujoco.MjSpec, parent, pos, yaw: float, prefix: str = "ur3e_") -> dict[str, str]:
    """Add the arm (mounted at ``pos`` with heading ``yaw`` on ``parent``) to ``spec``.

    Returns the names of its parts: ``base``, ``flange``, ``camera`` (a site at the camera body
    frame), ``joints`` (comma-separated), and ``gripper`` (the finger actuator).
    """
    grey, dark, blue = (0.75, 0.76, 0.78, 1.0), (0.2, 0.2, 0.22, 1.0), (0.25, 0.45, 0.7, 1.0)
    cap, cyl, box = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX
    base = parent.add_body(name=f"{prefix}base", pos=list(pos), quat=_mat_to_quat(_yaw(yaw)))
    base.add_geom(type=cyl, size=[0.064, 0.025], pos=[0, 0, 0.025], rgba=dark)
    body = base
    offset = np.eye(4)  # where this link's joint frame sits in its parent body
    for i in range(6):
        link = body.add_body(name=f"{prefix}link{i + 1}", pos=offset[:3, 3].tolist(), quat=_mat_to_quat(offset[:3, :3]))
        link.gravcomp = 1.0
        lo, hi = JOINT_LIMITS[i]
        j = link.add_joint(name=f"{prefix}{JOINT_NAMES[i]}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        j.range = [lo, hi]
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.damping = [2.0, 0.0, 0.0]
        j.armature = 0.05
        r = _RADII[i]
        # The first joint's housing sits on the base (above the mounting surface).
        z0 = 0.05 + r if i == 0 else 0.0
        link.add_geom(type=cyl, size=[r, r * 1.1], pos=[0, 0, z0], rgba=blue if i in (0, 3) else grey, mass=0.8)
        # The segment to the next joint's frame: Tz(d) then Tx(a), in this link's frame.
        d, a = DH_D[i], DH_A[i]
        if abs(d) > 1e-9:
            link.add_geom(type=cap, fromto=[0, 0, z0, 0, 0, d], size=[r * 0.85], rgba=grey, mass=0.5)
        if abs(a) > 1e-9:
            link.add_geom(type=cap, fromto=[0, 0, d, a, 0, d], size=[r * 0.85], rgba=grey, mass=0.5)
        offset = dh_transform(np.float64(0.0), d, a, DH_ALPHA[i])
        body = link
    flange = body.add_body(name=f"{prefix}flange", pos=offset[:3, 3].tolist(), quat=_mat_to_quat(offset[:3, :3]))
    flange.gravcomp = 1.0
    # The gripper: a palm and two fingers on slide joints, closing along the flange x axis.
    flange.add_geom(type=box, size=[0.045, 0.02, 0.02], pos=[0, 0, 0.03], rgba=dark, mass=0.3)
    for side in (-1, 1):
        finger = flange.add_body(name=f"{prefix}finger{'_lr'[side]}", pos=[side * 0.03, 0, 0.07])
        finger.gravcomp = 1.0
        s = finger.add_joint(name=f"{prefix}finger_joint{'_lr'[side]}", type=mujoco.mjtJoint.mjJNT_SLIDE)
        s.axis = [-side, 0, 0]
        s.range = [0.0, 0.025]
        s.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        s.damping = [5.0, 0.0, 0.0]
        finger.add_geom(type=box, size=[0.006, 0.012, 0.03], rgba=(0.3, 0.3, 0.3, 1.0), mass=0.05)
    # The camera: a small body at the camera frame, and a site marking that frame exactly.
    Rc, pc = T_FLANGE_FROM_CAMERA[:3, :3], T_FLANGE_FROM_CAMERA[:3, 3]
    # Its holder hangs below the lenses (like a 360 camera's body), where both image circles
    # see it only at their bottom edge, and reaches to the flange.
    flange.add_geom(
        type=box,
        size=[0.01, 0.012, 0.02],
        pos=(pc + Rc @ np.array([0.0, 0.0, -0.035])).tolist(),
        quat=_mat_to_quat(Rc),
        rgba=dark,
    )
    flange.add_site(name=f"{prefix}camera", pos=pc.tolist(), quat=_mat_to_quat(Rc), size=[0.005])
    # The arm's geoms collide with the world but not with each other (contype 2 meets only
    # conaffinity 1 of the world's geoms): self-collision is the motion planner's job.
    for b in [base, *_descendants(base)]:
        for g in b.geoms:
            g.contype, g.conaffinity = 2, 1
    joints = [f"{prefix}{n}" for n in JOINT_NAMES]
    for i, name in enumerate(joints):
        act = spec.add_actuator(name=f"{name}_act", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        kp = 400.0 if i < 3 else 120.0
        act.gainprm[0] = kp
        act.biasprm[:3] = [0.0, -kp, -2.0 * math.sqrt(kp)]
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.ctrlrange = list(JOINT_LIMITS[i])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    for side in "lr":
        act = spec.add_actuator(name=f"{prefix}gripper_{side}", target=f"{prefix}finger_joint{side}")
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gainprm[0] = 200.0
        act.biasprm[:3] = [0.0, -200.0, -10.0]
        act.gaintype, act.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
        act.ctrlrange = [0.0, 0.025]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return {
        "base": f"{prefix}base",
        "flange": f"{prefix}flange",
        "camera": f"{prefix}camera",
        "joints": ",".join(joints),
        "gripper": f"{prefix}gripper_l,{prefix}gripper_r",
    }


def _descendants(body) -> list:
    out = []
    for child in body.bodies:
        out += [child, *_descendants(child)]
    return out


def _yaw(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
