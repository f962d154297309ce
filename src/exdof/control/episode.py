"""One closed-loop episode: a controller drives a robot toward a goal view at a fixed rate, and
what happened is recorded (per-step JSON and CSV, an MP4, a Rerun recording).

The loop (paper Sec. IV-B), at ``period`` s (2 Hz): take the current view, ``decision =
controller.act(view, robot)``, execute the decision's trajectory, let the rest of the period
pass; stop after ``steps`` periods or when the system is stuck. Errors to the goal come from the
robot's measured camera poses: ``e_p`` the distance (m), ``e_r`` the rotation angle (rad) of
``R^T R_goal``.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from exdof.control.interface import Controller, Decision, PrivilegedController
from exdof.control.robot import Robot
from exdof.errors import ConfigError, ControllerError, RobotError, RobotStopped, ShapeError
from exdof.geometry import action_to_pose, random_rotation

__all__ = [
    "COMPOSED_WEIGHT",
    "CONTROL_PERIOD",
    "EPISODE_STEPS",
    "Episode",
    "best_step",
    "composed_error",
    "pose_errors",
    "run_episode",
    "sample_start",
    "write_episode",
]

#: The weight of the rotation error in the paper's composed error ``e_p + 0.1 e_r`` (m + rad).
COMPOSED_WEIGHT = 0.1
#: The control system's period (s, 2 Hz) and an episode's control steps (30: 15 s, a trial's).
CONTROL_PERIOD, EPISODE_STEPS = 0.5, 30


def pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """``(e_p, e_r)`` between two poses ``(4, 4)``: the distance of the origins (m) and the angle
    of the relative rotation (rad)."""
    e_p = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    c = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0
    return e_p, float(math.acos(min(1.0, max(-1.0, c))))


def composed_error(e_p: np.ndarray | float, e_r: np.ndarray | float, weight: float = COMPOSED_WEIGHT):
    """The paper's composed error ``e_p + weight * e_r`` (``e_p`` m, ``e_r`` rad), elementwise."""
    return np.asarray(e_p, dtype=np.float64) + weight * np.asarray(e_r, dtype=np.float64)


def best_step(e_p: np.ndarray, e_r: np.ndarray, weight: float = COMPOSED_WEIGHT) -> int:
    """The index ``k`` of the smallest composed error over an episode's steps ``(K,)``; the
    earliest on ties. A trial's error is taken there (paper Sec. V-D1)."""
    c = composed_error(e_p, e_r, weight)
    if c.ndim != 1 or c.size == 0:
        raise ShapeError(f"best_step needs a non-empty sequence (K,) of errors, got shape {c.shape}")
    return int(np.argmin(c))


@dataclass
class Episode:
    """A finished episode: ``records`` (one dict per control step and a final one), the views
    ``frames`` ``(K, H, 2H, 3)`` uint8 seen at each step, the goal view and pose, the optional
    VUNet ``predictions`` of each chosen sequence, and a summary."""

    records: list[dict]
    frames: list[np.ndarray]
    goal_image: np.ndarray
    goal_pose: np.ndarray
    predictions: list[np.ndarray | None] = field(default_factory=list)
    arm: list[np.ndarray] = field(default_factory=list)
    summary: dict = field(default_factory=dict)


def sample_start(
    robot: Robot,
    q_goal: np.ndarray,
    distance: tuple[float, float] = (0.15, 0.25),
    max_angle: float = 0.3,
    seed: int = 0,
    tries: int = 500,
) -> np.ndarray:
    """Joints whose camera pose lies ``distance`` m (uniform in the range, random direction) and
    at most ``max_angle`` rad from the goal camera pose of ``q_goal``, within the limits and
    collision-free, on the IK branch nearest ``q_goal``."""
    from exdof.control.planner import MotionPlanner

    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    q_goal = np.asarray(q_goal, dtype=np.float64)
    planner = MotionPlanner(robot)
    G = robot.camera_pose_at(q_goal)
    for _ in range(tries):
        u = rng.normal(size=3)
        d = rng.uniform(*distance) * u / np.linalg.norm(u)
        R = random_rotation(generator=gen, max_angle=max_angle, dtype=torch.float64).numpy()
        T = G.copy()
        T[:3, :3] = G[:3, :3] @ R
        T[:3, 3] = G[:3, 3] + d
        goals, _ = planner.ik_goals(T, q_goal)
        if goals:
            return goals[0]
    raise RobotError(
        f"no collision-free start {distance} m and <= {max_angle} rad from the goal joints "
        f"{np.round(q_goal, 3).tolist()} found in {tries} tries (seed {seed}): try another goal or seed"
    )


def _record(k: int, robot: Robot, goal_pose: np.ndarray | None, decision: Decision | None, t_sim: float) -> dict:
    pose = robot.camera_pose
    e_p, e_r = pose_errors(pose, goal_pose) if goal_pose is not None else (math.nan, math.nan)
    rec: dict = {
        "step": k,
        "time": t_sim,
        "joints": robot.joints.tolist(),
        "camera_pose": pose.tolist(),
        "e_p": e_p,
        "e_r": e_r,
    }
    if decision is not None:
        plan = decision.plan
        rec.update(
            policy=decision.policy,
            index=decision.index,
            stuck=decision.stuck,
            switched=decision.switched,
            actions=decision.actions.tolist(),
            proposals={k: v.tolist() for k, v in decision.proposals.items()},
            attempts=[list(a) for a in decision.attempts],
            plan_method=plan.method if plan else None,
            plan_duration=plan.trajectory.duration if plan else None,
            costs=decision.costs,
            seconds=decision.seconds,
        )
    return rec


def _arm_points(robot: Robot) -> np.ndarray:
    """``(8, 3)``: the origins of the DH frames {0}..{6} and the camera, in the world (m)."""
    F = robot.T_world_from_base @ robot.model.frames(robot.joints)
    return np.concatenate([F[:, :3, 3], (robot.camera_pose[:3, 3])[None]])


def _start(
    robot: Robot,
    controller: Controller,
    goal_joints: np.ndarray | None,
    start_joints: np.ndarray | None,
    target_pose: np.ndarray | None,
    after_goal: Callable[[], None] | None,
    seed: int | None,
    goal_image: np.ndarray | None = None,
) -> Episode:
    """Set-up: take the goal view at ``goal_joints`` (or use ``goal_image``), call
    ``after_goal``, move to ``start_joints`` (``None``: start where the arm was before the goal
    view) and start the controller (the target pose only to a privileged one)."""
    if goal_image is None:
        if goal_joints is None:
            raise ConfigError("an episode needs goal_joints (its view is taken there) or a goal_image")
        if start_joints is None:  # start where the arm was, not at the goal it goes to first
            start_joints = robot.joints
        robot.reset(np.asarray(goal_joints, dtype=np.float64))
        goal_image, goal_pose = robot.image(), robot.camera_pose
        goal_mask = robot.self_mask() if controller.needs_goal_mask else None
    else:
        H = robot.camera.size
        if np.shape(goal_image) != (H, 2 * H, 3):
            raise ShapeError(
                f"the goal image must be ({H}, {2 * H}, 3) uint8 (the robot's camera), got {np.shape(goal_image)}"
            )
        goal_pose = None
        goal_mask = robot.static_mask() if controller.needs_goal_mask else None
    if after_goal is not None:
        after_goal()
    if target_pose is not None:
        goal_pose = np.asarray(target_pose, dtype=np.float64)
    if start_joints is not None:
        robot.reset(np.asarray(start_joints, dtype=np.float64))
    controller.reset(goal_image, goal_mask, seed=seed)
    if isinstance(controller, PrivilegedController):
        if goal_pose is None:
            raise ControllerError(f"{controller.name} needs the goal's camera pose (target_pose)")
        controller.set_target(goal_pose)
    return Episode(records=[], frames=[], goal_image=np.asarray(goal_image), goal_pose=goal_pose)


def _step(ep: Episode, robot: Robot, controller: Controller, k: int, t_sim: float, period: float, predict: bool):
    """One control step ``k`` at sim time ``t_sim`` (s): decide from the current view, record it,
    and (unless stuck) execute the plan and let the rest of the ``period`` pass. Returns the
    decision and the sim time after the step."""
    view = robot.image()
    decision = controller.act(view, robot)
    ep.records.append(_record(k, robot, ep.goal_pose, decision, t_sim))
    ep.frames.append(view)
    ep.arm.append(_arm_points(robot))
    ep.predictions.append(controller.predict(view, decision.actions) if predict else None)
    if decision.stuck:
        return decision, t_sim
    try:
        ex = robot.execute(decision.plan.trajectory)
        if period > ex.duration:
            robot.wait(period - ex.duration)
    except RobotStopped as exc:
        ep.records[-1].update(stopped=exc.reason, stopped_message=str(exc))
        raise
    t_sim += max(period, ex.duration)
    ep.records[-1].update(executed=ex.duration, tracking_error=ex.tracking_error, contact=ex.contact)
    return decision, t_sim


def _final_view(ep: Episode, robot: Robot, t_sim: float) -> tuple[dict, np.ndarray, np.ndarray]:
    """The final record, view and arm points; after a lost connection, the last step's."""
    try:
        final = _record(len(ep.records), robot, ep.goal_pose, None, t_sim)
        return final, robot.image(), _arm_points(robot)
    except RobotStopped:
        last = ep.records[-1]
        final = {k: last[k] for k in ("joints", "camera_pose", "e_p", "e_r")}
        final.update(step=len(ep.records), time=t_sim, measured=False)
        return final, ep.frames[-1], ep.arm[-1]


def _finish(ep: Episode, robot: Robot, name: str, t_sim: float, stuck: bool, t0: float, stopped: str | None) -> None:
    """The final record and view after the last step, and the episode's summary (``t0``: the
    ``perf_counter`` at the loop's start; ``stopped``: the reason a real arm stopped, if it did)."""
    final, view, arm = _final_view(ep, robot, t_sim)
    final["final"] = True
    ep.records.append(final)
    ep.frames.append(view)
    ep.arm.append(arm)
    ep.predictions.append(None)
    act_s = [r["seconds"].get("total", 0.0) for r in ep.records if "seconds" in r]
    ep.summary = {
        "controller": name,
        "steps": len(ep.records) - 1,
        "stuck": stuck,
        "stopped": stopped,
        "start_e_p": ep.records[0]["e_p"],
        "start_e_r": ep.records[0]["e_r"],
        "final_e_p": final["e_p"],
        "final_e_r": final["e_r"],
        "best_step": None,
        "best_e_p": None,
        "best_e_r": None,
        "sim_seconds": t_sim,
        "wall_seconds": time.perf_counter() - t0,
        "act_ms_median": 1e3 * float(np.median(act_s or [0.0])),
    }
    if ep.goal_pose is not None:  # errors are known only toward a known goal pose
        k_best = best_step(np.array([r["e_p"] for r in ep.records]), np.array([r["e_r"] for r in ep.records]))
        best = ep.records[k_best]
        ep.summary.update(best_step=k_best, best_e_p=best["e_p"], best_e_r=best["e_r"])


def run_episode(
    robot: Robot,
    controller: Controller,
    goal_joints: np.ndarray | None,
    start_joints: np.ndarray | None,
    steps: int = EPISODE_STEPS,
    period: float = CONTROL_PERIOD,
    predict: bool = False,
    progress: bool = False,
    target_pose: np.ndarray | None = None,
    after_goal: Callable[[], None] | None = None,
    seed: int | None = None,
    goal_image: np.ndarray | None = None,
) -> Episode:
    """Drive ``robot`` (e.g. :class:`~exdof.control.SimArm`) from
    ``start_joints`` toward the view at ``goal_joints`` for at most ``steps`` control periods.

    Args:
        goal_joints: where the goal view is taken; ``None`` with ``goal_image``.
        start_joints: where the episode starts; ``None``: where the arm is (was, before it went to
            ``goal_joints`` for the goal view).
        goal_image: the goal view ``(H, 2H, 3)`` uint8 (e.g. captured before on a real arm);
            the errors are then measured only toward ``target_pose``, when given.
        target_pose: the camera pose ``T_world_from_camera`` ``(4, 4)`` the errors are measured to;
            default: the pose where the goal image is taken. Object reaching moves the object
            after the goal image is taken, and the target with it. A
            :class:`~exdof.control.PrivilegedController` is given it (``set_target``).
        after_goal: called once the goal image is taken, before the start (e.g. to displace
            the object).
        seed: the controller's random seed for this episode (default: its config's).
        predict: also keep VUNet's predicted views of each chosen sequence (for recordings).

    The episode's ``summary`` has ``final_e_p``, ``final_e_r``, the best step by ``e_p + 0.1 e_r``
    (``best_step``, ``best_e_p``, ``best_e_r``; ``None`` without a goal pose), ``steps`` taken,
    ``stuck``, ``stopped`` (a real arm's :class:`~exdof.errors.RobotStopped` reason, which ends
    the episode, or ``None``) and wall times.
    """
    ep = _start(robot, controller, goal_joints, start_joints, target_pose, after_goal, seed, goal_image)
    t_sim, stuck, stopped, t0 = 0.0, False, None, time.perf_counter()
    bar = range(steps)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, desc=f"episode ({controller.name})", unit="step")
    for k in bar:
        try:
            decision, t_sim = _step(ep, robot, controller, k, t_sim, period, predict)
        except RobotStopped as exc:
            if not ep.records:  # stopped before the first step: nothing to record
                raise
            stopped = exc.reason
            break
        if decision.stuck:
            stuck = True
            break
    _finish(ep, robot, controller.name, t_sim, stuck, t0, stopped)
    return ep


# ---------------------------------------------------------------------- writing
_CSV_FIELDS = ("step", "time", "policy", "index", "stuck", "plan_method", "e_p", "e_r", "act_ms", "plan_ms")


def write_episode(
    ep: Episode, out: str | Path, video: bool = True, rerun: bool = True, meta: dict | None = None
) -> dict[str, Path]:
    """Write ``episode.json`` (summary, meta, every record), ``steps.csv``, ``views.npz`` (the
    views as seen, ``views`` ``(K, H, 2H, 3)`` uint8 one per record, and ``goal`` ``(H, 2H, 3)``:
    what ``exdof eval export lerobot`` reads), ``episode.mp4`` and ``episode.rrd`` under ``out``;
    returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "episode.json", "csv": out / "steps.csv", "views": out / "views.npz"}
    np.savez_compressed(paths["views"], views=np.stack(ep.frames), goal=ep.goal_image)
    doc = {
        "summary": ep.summary,
        "meta": meta or {},
        "goal_pose": None if ep.goal_pose is None else ep.goal_pose.tolist(),
        "records": ep.records,
    }
    tmp = paths["json"].with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(paths["json"])
    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*_CSV_FIELDS, "a1_x", "a1_y", "a1_z", "a1_roll", "a1_pitch", "a1_yaw"])
        for r in ep.records:
            s = r.get("seconds", {})
            a1 = r["actions"][0] if "actions" in r else [""] * 6
            row = [r.get(k, "") for k in _CSV_FIELDS[:6]] + [r["e_p"], r["e_r"]]
            row += [s.get("total", 0.0) * 1e3 if s else "", s.get("plan", 0.0) * 1e3 if s else ""]
            w.writerow(row + list(a1))
    if video:
        paths["mp4"] = write_video(ep, out / "episode.mp4")
    if rerun:
        paths["rrd"] = write_rerun(ep, out / "episode.rrd")
    return paths


def _upscale(img: np.ndarray, k: int) -> np.ndarray:
    return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def episode_frame(ep: Episode, k: int, scale: int | None = None) -> np.ndarray:
    """One video frame ``(h, w, 3)`` uint8: the view at record ``k`` beside the goal (and VUNet's
    prediction of the chosen step when kept), with the policy and errors written on it."""
    from PIL import Image, ImageDraw

    H = ep.goal_image.shape[0]
    scale = scale or max(1, 256 // H)
    rec = ep.records[k]
    tiles = [ep.frames[k], ep.goal_image]
    pred = ep.predictions[k] if k < len(ep.predictions) else None
    if pred is not None and rec.get("index"):
        tiles.append(pred[rec["index"] - 1])
    row = np.concatenate([_upscale(t, scale) for t in tiles], axis=1)
    band = np.full((28, row.shape[1], 3), 24, dtype=np.uint8)
    img = Image.fromarray(np.concatenate([band, row], axis=0))
    d = ImageDraw.Draw(img)
    what = "final" if rec.get("final") else f"{rec.get('policy', '')} step {rec.get('index') or '-'}"
    if rec.get("stuck"):
        what += " STUCK"
    d.text((6, 8), f"t={rec['time']:5.1f}s  {what}", fill=(255, 255, 255))
    d.text((row.shape[1] // 3, 8), f"e_p={100 * rec['e_p']:5.1f} cm  e_r={rec['e_r']:.3f} rad", fill=(255, 230, 120))
    w = _upscale(ep.goal_image, scale).shape[1]
    d.text((w + 6, 30), "goal", fill=(120, 255, 120))
    d.text((6, 30), "view", fill=(120, 200, 255))
    if len(tiles) == 3:
        d.text((2 * w + 6, 30), "VUNet: chosen step", fill=(255, 160, 255))
    return np.asarray(img)


def write_video(ep: Episode, path: str | Path, fps: float = 2.0) -> Path:
    """The episode as an MP4 at the control rate (libx264 from imageio-ffmpeg)."""
    import imageio.v2 as imageio

    path = Path(path)
    frames = [episode_frame(ep, k) for k in range(len(ep.records))]
    h = max(f.shape[0] for f in frames)
    w = max(f.shape[1] for f in frames)
    h, w = h + (16 - h % 16) % 16, w + (16 - w % 16) % 16  # macroblock multiples
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=8, macro_block_size=16) as writer:
        for f in frames:
            pad = np.zeros((h, w, 3), dtype=np.uint8)
            pad[: f.shape[0], : f.shape[1]] = f
            writer.append_data(pad)
    return path


def write_rerun(ep: Episode, path: str | Path) -> Path:
    """A Rerun recording (``rerun path`` opens it): the views, the goal, VUNet's predictions,
    the arm and the camera's path in 3D, and the errors over time."""
    import rerun as rr

    path = Path(path)
    rec = rr.RecordingStream("exdof_episode")
    rec.save(str(path))
    rec.log("goal/image", rr.Image(ep.goal_image), static=True)
    G = ep.goal_pose
    if G is not None:  # unknown for a goal image taken elsewhere
        rec.log("world/goal", rr.Transform3D(translation=G[:3, 3], mat3x3=G[:3, :3]), static=True)
    path_pts = []
    for k, r in enumerate(ep.records):
        rec.set_time("step", sequence=k)
        rec.set_time("sim_time", duration=float(r["time"]))
        T = np.asarray(r["camera_pose"])
        path_pts.append(T[:3, 3])
        rec.log("camera/view", rr.Image(ep.frames[k]))
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log("world/camera_path", rr.LineStrips3D([np.stack(path_pts)], radii=0.003))
        rec.log("world/arm", rr.LineStrips3D([ep.arm[k]], radii=0.02, colors=[[180, 180, 190]]))
        rec.log("errors/e_p_m", rr.Scalars(r["e_p"]))
        rec.log("errors/e_r_rad", rr.Scalars(r["e_r"]))
        pred = ep.predictions[k] if k < len(ep.predictions) else None
        if pred is not None:
            for i, p in enumerate(pred, start=1):
                rec.log(f"prediction/step_{i}", rr.Image(p))
        if "actions" in r:
            # The chosen sequence's camera poses, drawn in the world.
            poses = T @ action_to_pose(torch.tensor(r["actions"], dtype=torch.float64)).numpy()
            rec.log("world/planned", rr.LineStrips3D([np.concatenate([T[None, :3, 3], poses[:, :3, 3]])], radii=0.002))
    rec.flush()
    return path
