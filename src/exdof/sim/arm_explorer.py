"""Arm data collection like the paper's: the UR3e moves toward random reachable, collision-free
6-D camera poses, and the camera pose and joints are recorded at a fixed rate.

Targets are sampled in front of the arm (the camera 0.2-0.5 m out, 0.15-0.6 m above the desk,
looking into the room within 60 deg of the home direction, any roll within +-45 deg). Each is
solved with ``ur_analytic_ik`` (all eight analytic solutions, the nearest within the joint
limits), the straight joint-space path to it is checked for collision with the world at 20
points (MuJoCo contacts; the arm's own links are excluded by the model), and the arm's position
actuators then track the path in simulated time under the UR3e's joint speed limits. A target
counts as reached when the camera is within 1 cm and 0.02 rad of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
import ur_analytic_ik

from exdof.geometry import random_rotation, rotation_angle
from exdof.sim.ur3e import JOINT_LIMITS, JOINT_NAMES, JOINT_VELOCITY_LIMITS, T_FLANGE_FROM_CAMERA

__all__ = ["ArmRun", "collect_arm", "sample_camera_target"]


@dataclass
class ArmRun:
    """A recorded arm run: ``T`` frames at ``rate_hz``: joints ``(T, 6)`` rad, camera poses
    ``T_world_from_camera`` ``(T, 4, 4)``; and how the targets went."""

    t: np.ndarray
    joints: np.ndarray
    camera: np.ndarray
    targets_tried: int
    targets_reachable: int
    targets_reached: int


def sample_camera_target(rng: np.random.Generator, gen: torch.Generator, T_base: np.ndarray) -> np.ndarray:
    """A camera pose in the world: in front of the arm, looking roughly into the room."""
    # In the base frame the arm reaches along -x; the home camera looks along base -x.
    r, phi, h = rng.uniform(0.2, 0.5), rng.uniform(-0.9, 0.9), rng.uniform(0.15, 0.6)
    p = np.array([-r * math.cos(phi), -r * math.sin(phi), h])
    home = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])  # camera x = base -x, z = up
    tilt = random_rotation(generator=gen, max_angle=math.radians(60), dtype=torch.float64).numpy()
    T = np.eye(4)
    T[:3, :3] = home @ tilt
    T[:3, 3] = p
    return T_base @ T


def _wrap_near(q: np.ndarray, ref: np.ndarray) -> np.ndarray | None:
    """The 2 pi-equivalent of ``q`` nearest ``ref`` joint by joint, if within the limits."""
    out = ref + (q - ref + math.pi) % (2 * math.pi) - math.pi
    lo, hi = np.array(JOINT_LIMITS).T
    return out if ((out >= lo) & (out <= hi)).all() else None


def _collides(world, data: mujoco.MjData, q: np.ndarray, idx: np.ndarray) -> bool:
    data.qpos[idx] = q
    mujoco.mj_forward(world.model, data)
    return data.ncon > 0


def collect_arm(world, frames: int, seed: int = 0, rate_hz: float = 3.0, speed: float = 0.5) -> ArmRun:
    """Run the arm of ``world`` toward random targets for ``frames`` recorded frames.

    Args:
        speed: fraction of the UR3e's joint speed limits used on the way.
    """
    world.check_arm()
    m = world.model
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    probe = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, probe, m.key("home").id)
    idx = np.array([m.joint(f"ur3e_{n}").qposadr[0] for n in JOINT_NAMES])
    site = m.site("ur3e_camera").id
    T_base = world.arm_base_pose()
    T_camera_from_flange = np.linalg.inv(T_FLANGE_FROM_CAMERA)
    vmax = speed * np.array(JOINT_VELOCITY_LIMITS)
    steps_per_frame = max(1, round(1.0 / (rate_hz * m.opt.timestep)))
    joints, cams = np.zeros((frames, 6)), np.zeros((frames, 4, 4))
    tried = reachable = reached = 0
    k = 0
    plan: list[np.ndarray] = []
    target_cam = None
    while k < frames:
        if not plan:
            tried += 1
            target_cam = sample_camera_target(rng, gen, T_base)
            T_flange = np.linalg.inv(T_base) @ target_cam @ T_camera_from_flange
            q_now = d.qpos[idx].copy()
            candidates = (_wrap_near(np.asarray(q), q_now) for q in ur_analytic_ik.ur3e.inverse_kinematics(T_flange))
            sols = [s for s in candidates if s is not None]
            sols.sort(key=lambda s: float(np.abs(s - q_now).max()))
            for q_goal in sols:
                path = [q_now + (q_goal - q_now) * a for a in np.linspace(0.0, 1.0, 21)[1:]]
                if not any(_collides(world, probe, q, idx) for q in path):
                    # A joint-space ramp within the speed limits, then two periods to settle.
                    n = max(1, math.ceil(float(np.max(np.abs(q_goal - q_now) / vmax)) * rate_hz))
                    plan = [q_now + (q_goal - q_now) * (i + 1) / n for i in range(n)] + [q_goal, q_goal]
                    reachable += 1
                    break
            if not plan:
                continue
        d.ctrl[:6] = plan.pop(0)
        for _ in range(steps_per_frame):
            mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)  # poses of the state just reached (mj_step leaves the previous ones)
        joints[k] = d.qpos[idx]
        cams[k, :3, :3] = d.site_xmat[site].reshape(3, 3)
        cams[k, :3, 3] = d.site_xpos[site]
        cams[k, 3, 3] = 1.0
        k += 1
        if not plan:
            err_p = float(np.linalg.norm(cams[k - 1, :3, 3] - target_cam[:3, 3]))
            R_err = torch.from_numpy(cams[k - 1, :3, :3].T @ target_cam[:3, :3])
            if err_p < 0.01 and float(rotation_angle(R_err)) < 0.02:
                reached += 1
    if plan:  # the last target was cut off by the end of the run: it does not count
        reachable -= 1
    return ArmRun(
        t=np.arange(frames) / rate_hz,
        joints=joints,
        camera=cams,
        targets_tried=tried,
        targets_reachable=reachable,
        targets_reached=reached,
    )
