"""The wheeled robot and its explorer: never through anything, covers the rooms, consistent logs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from exdof import integrate_unicycle
from exdof.sim import make_world
from exdof.sim.wheeled import BASE_RADIUS, FreeSpace, coverage, explore


def _footprints(world) -> list[tuple[str, np.ndarray]]:
    """2-D footprints of every compiled geom the robot (0-1 m tall) could hit, from MuJoCo's own
    geom poses and sizes (independent of the layout the explorer plans with)."""
    import mujoco

    m, d = world.model, world.data
    out = []
    for g in range(m.ngeom):
        pos, R, size = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            half = np.abs(R) @ size  # the world AABB of a rotated box
        elif m.geom_type[g] in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
            half = np.array([size[0], size[0], size[1] + size[0]])
        elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE:
            half = np.full(3, size[0])
        else:
            continue
        if pos[2] - half[2] > 1.0 or pos[2] + half[2] < 0.01:  # above the robot, or the floor
            continue
        out.append((m.geom(g).name, np.array([pos[0] - half[0], pos[1] - half[1], pos[0] + half[0], pos[1] + half[1]])))
    return out


@pytest.mark.parametrize("name", ["wheeled/0", "arm/0"])
def test_explorer_never_passes_through_anything_and_covers_the_floor(name):
    world = make_world(name)
    free = FreeSpace(world.layout)
    traj = explore(world.layout, 10_000, seed=1, free=free)
    xy = traj.base[:, :2]
    for geom, (x0, y0, x1, y1) in _footprints(world):
        ex = np.maximum(np.maximum(x0 - xy[:, 0], 0), xy[:, 0] - x1)
        ey = np.maximum(np.maximum(y0 - xy[:, 1], 0), xy[:, 1] - y1)
        assert (np.hypot(ex, ey) >= BASE_RADIUS - 1e-9).all(), f"the robot overlapped {geom or 'a geom'}"
    # It roams: most of the free floor is visited, at teleoperation-like speeds.
    assert coverage(free, traj.base) > 0.8
    v, w = traj.commands.T
    assert v.min() >= 0 and v.max() <= 0.5 and np.abs(w).max() <= 1.0
    assert v.mean() > 0.2 and traj.blocked < 0.1 * len(v)


def test_commands_integrate_to_the_recorded_poses():
    world = make_world("wheeled/2")
    traj = explore(world.layout, 300, seed=0)
    v, w = (torch.from_numpy(c) for c in traj.commands.T)
    poses = integrate_unicycle(v[:-1], w[:-1], 1.0 / 3.0, torch.from_numpy(traj.base[0])).numpy()
    np.testing.assert_allclose(poses[:, :2], traj.base[:, :2], atol=1e-9)
    dyaw = (poses[:, 2] - traj.base[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-9)
    cams = traj.camera_poses()
    np.testing.assert_allclose(cams[:, 2, 3], 0.9)  # the camera on the mast
    np.testing.assert_allclose(cams[:, :3, 0], np.stack([np.cos(traj.base[:, 2]), np.sin(traj.base[:, 2]), 0 * v], 1))


def test_explorer_is_deterministic():
    lay = make_world("wheeled/4").layout
    a, b = explore(lay, 200, seed=3), explore(lay, 200, seed=3)
    np.testing.assert_array_equal(a.base, b.base)
    assert not np.array_equal(a.base, explore(lay, 200, seed=4).base)


def test_goals_near_obstacles_bring_the_robot_closer_to_surfaces():
    """With ``near_obstacles`` the explorer spends more of its frames next to walls and
    furniture (distance to the nearest blocked cell, from the free-space grid), still never
    through anything; at 0 it draws exactly what it drew before the option existed."""
    from exdof.sim.wheeled import ExplorerConfig, free_edge

    world = make_world("wheeled/3")
    free = FreeSpace(world.layout)
    edge = free_edge(free.grid)
    assert edge.any() and not (edge & ~free.grid).any()
    blocked = np.argwhere(~free.grid)

    def near_share(traj) -> float:
        cells = np.array([free.cell_of(x, y) for x, y, _ in traj.base])
        d = np.min(np.linalg.norm(cells[:, None, :] - blocked[None, :: max(1, len(blocked) // 4000)], axis=-1), 1)
        return float(np.mean(d * free.cell < 0.15))

    plain = explore(world.layout, 3000, seed=2, free=free)
    same = explore(world.layout, 3000, seed=2, free=free, config=ExplorerConfig(near_obstacles=0.0))
    np.testing.assert_array_equal(plain.base, same.base)
    near = explore(world.layout, 3000, seed=2, free=free, config=ExplorerConfig(near_obstacles=0.8))
    assert near_share(near) > 1.3 * near_share(plain)
    assert free.free(near.base[:, 0], near.base[:, 1], clearance=0.0).all()
    with pytest.raises(ValueError, match="near_obstacles"):
        ExplorerConfig(near_obstacles=1.5)
