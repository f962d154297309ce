"""Arm data from a real arm, as the paper's: the arm moves toward random reachable poses inside
its safety limits, and the view, the camera pose and the joints are recorded at a fixed rate.

Targets are drawn as in simulation (:func:`~exdof.sim.arm_explorer.sample_camera_target`: the
camera 0.2-0.5 m out in front of the base, 0.15-0.6 m up, looking out within 60 deg), planned by
the :class:`~exdof.control.MotionPlanner` (which checks them against the safety limits and the
collision model) and driven stop-and-go: the arm stops where the plan is every ``1 / rate_hz`` s
of its motion (each piece a rest-to-rest move, checked again) and its view is taken there, so no
frame is blurred and each frame's pose is the measured one. The episode is written to the dataset format
(:mod:`exdof.data.store`) as the simulated Arm data is, and committed even when the arm stops
or Ctrl-C ends the run early (no recorded frame is lost).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from exdof.control.planner import MotionPlanner
from exdof.control.robot import Trajectory
from exdof.data.store import DatasetWriter, camera_meta
from exdof.errors import ConfigError, RobotStopped
from exdof.provenance import provenance
from exdof.sim.arm_explorer import sample_camera_target

__all__ = ["RecordResult", "record_arm"]


@dataclass(frozen=True)
class RecordResult:
    """What :func:`record_arm` did: frames written, targets tried and reached, and why it ended
    early (a :class:`~exdof.errors.RobotStopped` reason) if it did."""

    frames: int
    targets_tried: int
    targets_reached: int
    stopped: str | None


def _waypoints(traj: Trajectory, period: float) -> np.ndarray:
    """``(n, 6)``: where ``traj`` is every ``period`` s, and its end."""
    return traj.at(np.append(np.arange(period, traj.duration, period), traj.duration))


def record_arm(arm, out: str, frames: int, name: str, rate_hz: float = 3.0, seed: int = 0, max_tries: int = 200):
    """Record ``frames`` frames of ``arm`` (a :class:`~exdof.hardware.URArm`) into dataset ``out``
    as episode ``name``; returns a :class:`RecordResult`."""
    if frames < 1 or rate_hz <= 0:
        raise ConfigError(f"frames must be >= 1 and rate_hz > 0, got {frames}, {rate_hz}")
    meta = {
        "robot": "arm",
        "camera": camera_meta(arm.camera),
        "T_c": None,
        "T_flange_camera": arm.T_flange_from_camera.tolist(),
        "rate_hz": rate_hz,
        "provenance": provenance(command=" ".join(sys.argv), source="exdof record"),
    }
    writer = DatasetWriter(out, meta)
    if writer.has_episode(name):
        raise ConfigError(f"{out} already holds episode {name}: give another --name")
    ep = writer.episode(name, ("images", "t", "camera_pose", "joints"), robot="ur", seed=seed)
    rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    planner = MotionPlanner(arm, seed=seed)
    k = tried = reached = misses = 0
    stopped = None
    bar = tqdm(total=frames, desc="record", unit="frame")

    def take() -> None:
        nonlocal k
        ep.append(images=arm.image(), t=k / rate_hz, camera_pose=arm.camera_pose, joints=arm.joints)
        k += 1
        bar.update()

    try:
        take()
        while k < frames and misses < max_tries:
            tried += 1
            plan = planner.plan_to_pose(sample_camera_target(rng, gen, arm.T_world_from_base))
            if not plan.ok:
                misses += 1
                continue
            misses = 0
            for q in _waypoints(plan.trajectory, 1.0 / rate_hz):
                if k >= frames:
                    break
                step = planner.plan_to_joints(q)  # from rest to rest, checked again
                if not step.ok:
                    break
                arm.execute(step.trajectory)
                take()
            else:
                reached += 1
    except RobotStopped as exc:
        stopped = exc.reason
    finally:
        bar.close()
        if k:
            ep.commit(mask=arm.static_mask())
    if misses >= max_tries:
        raise ConfigError(f"no reachable target in {max_tries} tries: widen the safety workspace or move the arm")
    return RecordResult(k, tried, reached, stopped)
