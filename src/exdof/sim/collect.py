"""Simulated data collection into the dataset format: one episode per world, resumable (worlds
whose episode is committed are skipped), in parallel over worlds with worker processes."""

from __future__ import annotations

import sys
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from exdof.data.store import DatasetWriter, camera_meta
from exdof.errors import ConfigError, WorldError
from exdof.geometry import DualFisheye
from exdof.provenance import provenance
from exdof.sim.carry import CarryConfig, carried_track, paced, seen_from

if TYPE_CHECKING:
    from exdof.sim.wheeled import ExplorerConfig

__all__ = ["collect", "collect_world", "episode_name"]

#: The defaults of a collection: pixels per lens, and the recording rate in Hz (like GS4's).
SIZE = 128
RATE_HZ = 3.0


def _meta(
    robot: str,
    size: int,
    command: str,
    rate_hz: float = RATE_HZ,
    T_c: np.ndarray | None = None,
    carry: CarryConfig | None = None,
) -> dict:
    from exdof.sim.ur3e import T_FLANGE_FROM_CAMERA
    from exdof.sim.wheeled import default_T_c

    T_c = default_T_c() if T_c is None else np.asarray(T_c, dtype=np.float64)
    extra = {} if carry is None else {"carry": asdict(carry)}  # absent otherwise: older datasets match
    return {
        **extra,
        "robot": robot,
        "camera": camera_meta(DualFisheye(size)),
        "T_c": T_c.tolist() if robot == "wheeled" else None,
        "T_flange_camera": T_FLANGE_FROM_CAMERA.tolist() if robot == "arm" else None,
        "rate_hz": rate_hz,
        "provenance": provenance(command=command, source="exdof sim collect"),
    }


def episode_name(robot: str, world: str, seed: int) -> str:
    return f"{robot}-{world.replace('/', '-')}-seed{seed}"


def collect_world(
    robot: str,
    world_name: str,
    frames: int,
    out: str,
    size: int,
    seed: int,
    position: int = 0,
    rate_hz: float = RATE_HZ,
    T_c: np.ndarray | None = None,
    near_obstacles: float = 0.0,
    carry: CarryConfig | None = None,
) -> str:
    """Collect one episode of ``frames`` frames of ``robot`` in ``world_name`` at ``rate_hz`` into
    dataset ``out``; returns what happened (``"written"`` or ``"skipped"``). ``T_c``: the wheeled
    robot's camera mount (:func:`~exdof.sim.wheeled.camera_mount`; default 0.9 m, level);
    ``near_obstacles``: the wheeled explorer's share of goals next to walls and furniture
    (:class:`~exdof.sim.wheeled.ExplorerConfig`); ``carry``: the wheeled robot carries an object
    (:mod:`exdof.sim.carry`), and the run is written as episodes of ``carry.segment`` frames."""
    from exdof.sim import make_world
    from exdof.sim.arm_explorer import collect_arm
    from exdof.sim.wheeled import ExplorerConfig, explore

    writer = DatasetWriter(out, _meta(robot, size, " ".join(sys.argv), rate_hz, T_c, carry))
    name = episode_name(robot, world_name, seed)
    if carry is not None:
        explorer = ExplorerConfig(rate_hz=rate_hz, near_obstacles=near_obstacles)
        return _collect_carried(writer, name, world_name, frames, size, seed, position, explorer, T_c, carry)
    if writer.has_episode(name):
        return "skipped"
    world = make_world(world_name)
    cam = DualFisheye(size)
    bar = tqdm(total=frames, desc=f"{world_name:>12}", position=position, leave=False, unit="frame")
    if robot == "wheeled":
        config = ExplorerConfig(rate_hz=rate_hz, near_obstacles=near_obstacles)
        traj = explore(world.layout, frames, seed=seed, config=config, T_c=T_c)
        ep = writer.episode(name, ("images", "t", "camera_pose", "commands", "base_pose"), world=world_name, seed=seed)
        for k in range(frames):
            x, y, yaw = traj.base[k]
            T = world.set_wheeled_pose(x, y, yaw, traj.T_c)
            if k == 0:
                mask = world.robot_mask(T, cam)
            ep.append(
                images=world.render(T, cam),
                t=traj.t[k],
                camera_pose=T,
                commands=traj.commands[k],
                base_pose=traj.base[k],
            )
            bar.update()
    elif robot == "arm":
        run = collect_arm(world, frames, seed=seed, rate_hz=rate_hz)
        ep = writer.episode(name, ("images", "t", "camera_pose", "joints"), world=world_name, seed=seed)
        for k in range(frames):
            world.set_arm_joints(run.joints[k])
            T = world.arm_camera_pose()
            if k == 0:
                mask = world.robot_mask(T, cam, end_effector=True)
            ep.append(images=world.render(T, cam), t=run.t[k], camera_pose=T, joints=run.joints[k])
            bar.update()
    else:
        raise ConfigError(f"robot must be 'wheeled' or 'arm', got {robot!r}")
    bar.close()
    ep.commit(mask=mask)
    return "written"


def collect(
    robot: str,
    worlds: list[str],
    frames: int,
    out: str | Path,
    size: int = SIZE,
    seed: int = 0,
    workers: int = 1,
    rate_hz: float = RATE_HZ,
    T_c: np.ndarray | None = None,
    near_obstacles: float = 0.0,
    carry: CarryConfig | None = None,
) -> dict[str, str]:
    """Collect ``frames`` frames per world (one episode each) at ``rate_hz`` into ``out``;
    resumable. A higher rate gives smaller steps between frames (finer goals for policies).
    ``T_c``: the wheeled robot's camera mount (one per dataset, kept in its metadata);
    ``near_obstacles``: the wheeled explorer's share of goals next to walls and furniture;
    ``carry``: an object rides in front of the wheeled robot (:mod:`exdof.sim.carry`)."""
    from exdof.sim.worlds import parse_world_name

    for w in worlds:
        family, _ = parse_world_name(w)
        if robot == "arm" and family == "wheeled":
            raise WorldError(f"{w} has no arm: collect arm data in arm/ or heldout/ worlds")
    if frames < 1:
        raise ConfigError(f"frames must be positive, got {frames}")
    if not rate_hz > 0:
        raise ConfigError(f"rate_hz must be positive, got {rate_hz}")
    if T_c is not None and robot != "wheeled":
        raise ConfigError("a camera mount T_c is for the wheeled robot (the arm's camera is on its flange)")
    if near_obstacles and robot != "wheeled":
        raise ConfigError("near_obstacles is for the wheeled robot's explorer")
    if not 0.0 <= near_obstacles <= 1.0:
        raise ConfigError(f"near_obstacles is a probability in [0, 1], got {near_obstacles}")
    if carry is not None and robot != "wheeled":
        raise ConfigError("carry is for the wheeled robot (the arm's objects stand on its desk)")
    if carry is not None and frames < carry.segment:
        raise ConfigError(f"frames ({frames}) must hold at least one carry segment ({carry.segment})")
    # Create (or check) the dataset first.
    DatasetWriter(out, _meta(robot, size, " ".join(sys.argv), rate_hz, T_c, carry))
    results: dict[str, str] = {}
    if workers <= 1:
        for i, w in enumerate(worlds):
            results[w] = collect_world(
                robot, w, frames, str(out), size, seed + i, rate_hz=rate_hz, T_c=T_c, near_obstacles=near_obstacles,
                carry=carry,
            )  # fmt: skip
        return results
    jobs = [
        (robot, w, frames, str(out), size, seed + i, i % workers, rate_hz, T_c, near_obstacles, carry)
        for i, w in enumerate(worlds)
    ]
    # Spawned, not forked: every worker makes its own OpenGL context. A pool, not an executor:
    # leaving the block early (an error, Ctrl-C, `exdof reproduce`'s SIGTERM raised as SystemExit)
    # terminates the workers at once, where an executor's shutdown would first collect every
    # world still queued. A world cut off loses only the episode it was writing (``.partial``,
    # cleared by the next run, which goes on from the committed ones).
    with get_context("spawn").Pool(workers) as pool:
        for world, status in tqdm(
            pool.imap_unordered(_collect_job, jobs), total=len(jobs), desc="worlds", unit="world"
        ):
            results[world] = status
    return results


def _collect_job(job: tuple) -> tuple[str, str]:
    """A worker's :func:`collect_world` call (its positional arguments): ``(world, status)``."""
    return job[1], collect_world(*job)


def _collect_carried(
    writer: DatasetWriter,
    name: str,
    world_name: str,
    frames: int,
    size: int,
    seed: int,
    position: int,
    explorer: ExplorerConfig,
    T_c: np.ndarray | None,
    carry: CarryConfig,
) -> str:
    """The wheeled run of ``frames`` frames with an object carried before its camera, written
    as episodes ``<name>-c<k>`` of ``carry.segment`` frames (a last shorter part is dropped),
    each with its own object, place and walk (a share ``carry.still`` of them with the robot
    standing still, or creeping past the object at ``carry.still_pace``); resumable per episode.
    ``explorer``: the robot's :class:`~exdof.sim.wheeled.ExplorerConfig` (its rate is the frames')."""
    from exdof.sim import make_world
    from exdof.sim.wheeled import explore

    segments = frames // carry.segment
    names = [f"{name}-c{k:03d}" for k in range(segments)]
    if all(writer.has_episode(n) for n in names):
        return "skipped"
    world = make_world(world_name)
    cam = DualFisheye(size)
    traj = explore(world.layout, frames, seed=seed, config=explorer, T_c=T_c)
    rate_hz = explorer.rate_hz
    bar = tqdm(total=segments * carry.segment, desc=f"{world_name:>12}", position=position, leave=False, unit="frame")
    for k, ep_name in enumerate(names):
        part = slice(k * carry.segment, (k + 1) * carry.segment)
        base, commands = traj.base[part], traj.commands[part]
        still = np.random.default_rng([seed, k, 1]).random() < carry.still
        creeps = not still and carry.pace != 1.0
        explored = base, commands
        if still:  # the robot waits where it is
            base, commands = np.repeat(base[:1], len(base), 0), np.zeros_like(commands)
        elif creeps:  # the robot creeps along its path's shape
            base, commands = paced(base, carry.pace), commands * carry.pace
        # Each segment draws from its own seed: a resumed collection makes the same episodes.
        track = carried_track(base, traj.T_c, rate_hz, np.random.default_rng([seed, k]), carry)
        if still and carry.still_pace:  # the object stays in the world; the robot creeps past it
            base, commands = paced(explored[0], carry.still_pace), explored[1] * carry.still_pace
            track = seen_from(track, base, traj.T_c)
        if writer.has_episode(ep_name):
            bar.update(carry.segment)
            continue
        arrays = ("images", "t", "camera_pose", "commands", "base_pose", "focus")
        ep = writer.episode(ep_name, arrays, world=world_name, seed=seed, object=track.object)
        if carry.tray and (still or creeps):
            heading = base[0, 2]
            x, y = track.world[0, :2] + 0.05 * np.array([np.cos(heading), np.sin(heading)])
            world.place_tray(x, y, track.z, heading)
        for i, f in enumerate(range(part.start, part.stop)):
            x, y, yaw = base[i]
            T = world.set_wheeled_pose(x, y, yaw, traj.T_c)
            if i == 0:
                mask = world.robot_mask(T, cam)
            world.place_object(track.object, *track.world[i], z=track.z)
            ep.append(
                images=world.render(T, cam),
                t=traj.t[f],
                camera_pose=T,
                commands=commands[i],
                base_pose=track.base_in_object[i],
                focus=track.focus[i],
            )
            bar.update()
        ep.commit(mask=mask)
        world.park_object(track.object)
        world.park_tray()
    bar.close()
    return "written"
