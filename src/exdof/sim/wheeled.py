"""A Turtlebot2-like differential-drive robot with a dual-fisheye camera on a mast, and an
autonomous "teleoperation-like" explorer that wanders all rooms of a world.

The base moves kinematically (exact arcs, :func:`exdof.integrate_unicycle`) on the floor plane
and is checked against the world's 2-D free space at every control step: a command that would
overlap a wall or furniture is not executed (the robot stops and turns), so it never passes
through anything. This is how the data of a teleoperated robot look (GS4: v in [0, 0.5] m/s,
omega in [-1, 1] rad/s, 3 Hz), without the contact dynamics that would only add noise.

Frames: the base frame is x forward, y left, z up, on the floor; ``T_c`` is the camera body
frame in the base frame (``T_base_from_camera``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from exdof.errors import ConfigError, WorldError
from exdof.geometry import integrate_unicycle, planar_to_pose
from exdof.sim.layout import Layout

__all__ = [
    "BASE_RADIUS",
    "CAMERA_HEIGHT",
    "ExplorerConfig",
    "FreeSpace",
    "Trajectory",
    "camera_mount",
    "default_T_c",
    "explore",
    "free_edge",
    "mast_geometry",
]

BASE_RADIUS = 0.18  # m, Turtlebot2's footprint
CAMERA_HEIGHT = 0.9  # m, the camera centre above the floor on the mast
WALL_DECOR = 0.02  # m, how far decor on the walls stands into a room (with a margin)


#: The lowest camera on the mast (m): the base's top plate (0.4 m) stays 0.2 m below the camera,
#: so that it covers only the bottom of the image circles, as GS4's Turtlebot did.
MIN_CAMERA_HEIGHT = 0.6
MAX_CAMERA_PITCH = 0.5


def camera_mount(height: float = CAMERA_HEIGHT, pitch: float = 0.0) -> np.ndarray:
    """``T_base_from_camera`` ``(4, 4)``: the camera on the mast 5 cm behind the base centre,
    ``height`` m above the floor, looking forward and pitched down by ``pitch`` rad (about the
    camera's y axis, left; positive tilts the front lens toward the floor).

    A lower, pitched-down camera sees the world as the arm's camera does near a desk, so wheeled
    data from several mounts covers the arm's views better (the mast is rebuilt to the height;
    see :meth:`exdof.sim.World.set_wheeled_pose`)."""
    if not MIN_CAMERA_HEIGHT <= height <= 2.0:
        raise ConfigError(f"camera height must be in [{MIN_CAMERA_HEIGHT}, 2.0] m, got {height}")
    if not abs(pitch) <= MAX_CAMERA_PITCH:
        raise ConfigError(f"camera pitch must be within +-{MAX_CAMERA_PITCH} rad, got {pitch}")
    c, s = math.cos(pitch), math.sin(pitch)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]  # Ry(pitch)
    T[:3, 3] = (-0.05, 0.0, height)
    return T


def mast_geometry(height: float) -> tuple[float, float]:
    """``(mast half-length, holder centre z)`` (m) for a camera ``height`` m above the floor: the
    mast stands on the floor and ends 6 cm below the camera, the holder 4.5 cm below it."""
    return (height - 0.06) / 2, height - 0.045


def default_T_c() -> np.ndarray:
    """``T_base_from_camera`` ``(4, 4)``: the camera on the mast, 5 cm behind the base centre,
    0.9 m up, looking forward (:func:`camera_mount` with its defaults)."""
    return camera_mount()


class FreeSpace:
    """The floor's free space for a disc robot: an occupancy grid (rooms minus obstacles, both
    grown by the robot's radius plus a margin), with exact disc-versus-rectangle checks.

    Args:
        layout: the world layout (rooms, walls and furniture footprints).
        radius: the robot's radius, m.
        margin: extra clearance, m.
        cell: grid resolution for planning, m.
    """

    def __init__(self, layout: Layout, radius: float = BASE_RADIUS, margin: float = 0.05, cell: float = 0.05):
        self.layout, self.radius, self.margin, self.cell = layout, radius, margin, cell
        xs = [r.x0 for r in layout.rooms] + [r.x1 for r in layout.rooms]
        ys = [r.y0 for r in layout.rooms] + [r.y1 for r in layout.rooms]
        self.origin = np.array([min(xs) - 0.5, min(ys) - 0.5])
        self.shape = (int((max(ys) - min(ys) + 1.0) / cell) + 1, int((max(xs) - min(xs) + 1.0) / cell) + 1)
        iy, ix = np.mgrid[0 : self.shape[0], 0 : self.shape[1]]
        px, py = self.origin[0] + (ix + 0.5) * cell, self.origin[1] + (iy + 0.5) * cell
        self.grid = self.free(px, py)

    def free(self, x, y, clearance: float | None = None) -> np.ndarray:
        """Whether a disc of the robot's radius (+ margin) at (x, y) (arrays, m) is collision free:
        inside the union of rooms and doorways, clear of every obstacle."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        c = self.radius + (self.margin if clearance is None else clearance)
        inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
        cw = c + WALL_DECOR  # windows, posters and doors stand out of the walls
        for r in self.layout.rooms:  # the disc fully inside a room
            inside |= (x >= r.x0 + cw) & (x <= r.x1 - cw) & (y >= r.y0 + cw) & (y <= r.y1 - cw)
        for dx, dy, axis in self.layout.doorways:  # or passing a doorway
            half = 0.5 - c  # half the door width minus the clearance
            if half > 0:
                if axis == "y":
                    inside |= (np.abs(y - dy) <= half) & (np.abs(x - dx) <= 0.5)
                else:
                    inside |= (np.abs(x - dx) <= half) & (np.abs(y - dy) <= 0.5)
        ok = inside
        for o in self.layout.obstacles:
            # Distance from the point to the rectangle.
            ex = np.maximum(np.maximum(o.x0 - x, 0.0), x - o.x1)
            ey = np.maximum(np.maximum(o.y0 - y, 0.0), y - o.y1)
            ok &= ex * ex + ey * ey > c * c
        return ok

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        return (int((y - self.origin[1]) / self.cell), int((x - self.origin[0]) / self.cell))

    def center_of(self, cell: tuple[int, int]) -> tuple[float, float]:
        return (self.origin[0] + (cell[1] + 0.5) * self.cell, self.origin[1] + (cell[0] + 0.5) * self.cell)

    def path(self, start: tuple[float, float], goal: tuple[int, int]) -> list[tuple[float, float]] | None:
        """A shortest 8-connected path over free cells from ``start`` (m) to cell ``goal``, by a
        numpy wavefront from the goal (steps counted in cells), then steepest descent."""
        s = self.cell_of(*start)
        H, W = self.shape
        if not (0 <= s[0] < H and 0 <= s[1] < W) or not self.grid[goal]:
            return None
        # The robot may stand in a cell that lacks the planning margin: let the path leave it.
        grid = self.grid.copy()
        grid[s] = True
        dist = np.full(self.shape, -1, dtype=np.int32)
        dist[goal] = 0
        front = np.zeros(self.shape, dtype=bool)
        front[goal] = True
        step = 0
        while front.any() and dist[s] < 0:
            step += 1
            grown = front.copy()
            grown[1:] |= front[:-1]
            grown[:-1] |= front[1:]
            grown[:, 1:] |= grown[:, :-1].copy()
            grown[:, :-1] |= grown[:, 1:].copy()
            front = grown & grid & (dist < 0)
            dist[front] = step
        if dist[s] < 0:
            return None
        out, c = [self.center_of(s)], s
        while dist[c] > 0:
            best = None
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    n = (c[0] + dy, c[1] + dx)
                    if (
                        0 <= n[0] < H
                        and 0 <= n[1] < W
                        and 0 <= dist[n] < dist[c]
                        and (best is None or dist[n] < dist[best])
                    ):
                        best = n
            c = best
            out.append(self.center_of(c))
        return out


@dataclass(frozen=True)
class ExplorerConfig:
    """The explorer's behaviour. Speeds in m/s and rad/s, times in s."""

    rate_hz: float = 3.0  # recording (and command) rate, like GS4
    v_max: float = 0.5
    omega_max: float = 1.0
    smoothing: float = 0.5  # weight of the previous command (0: none)
    noise_v: float = 0.05
    noise_omega: float = 0.15
    lookahead: float = 0.35  # m along the path the robot steers to
    substeps: int = 10  # collision checks per control period
    patience: int = 6  # blocked periods in a row before choosing another goal
    # The probability that a new goal lies on the edge of the free floor (next to a wall or
    # furniture), so that more views are taken close to surfaces, as the arm's camera is near
    # its desk; 0: goals anywhere (and the draws of earlier data, unchanged).
    near_obstacles: float = 0.0
    near_dwell: int = 10  # periods spent turning in place at a goal next to an obstacle

    def __post_init__(self) -> None:
        if not 0.0 <= self.near_obstacles <= 1.0:
            raise ConfigError(f"near_obstacles is a probability in [0, 1], got {self.near_obstacles}")


@dataclass
class Trajectory:
    """A recorded run: ``T`` frames at ``rate_hz``.

    Attributes:
        t: ``(T,)`` seconds; ``commands``: ``(T, 2)`` (v, omega) applied after each frame;
        base: ``(T, 3)`` planar base poses (x, y, yaw); ``T_c``: the camera in the base frame.
    """

    t: np.ndarray
    commands: np.ndarray
    base: np.ndarray
    T_c: np.ndarray
    blocked: int = 0
    info: dict = field(default_factory=dict)

    def camera_poses(self) -> np.ndarray:
        """``(T, 4, 4)`` ``T_world_from_camera`` of every frame."""
        return planar_to_pose(torch.from_numpy(self.base)).numpy() @ self.T_c


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def explore(
    layout: Layout,
    frames: int,
    seed: int = 0,
    config: ExplorerConfig | None = None,
    T_c: np.ndarray | None = None,
    free: FreeSpace | None = None,
) -> Trajectory:
    """Drive the robot for ``frames`` control periods through all rooms of ``layout``.

    The explorer picks random free goals anywhere in the world, follows a grid path to each with
    smooth, noisy (v, omega) commands (a teleoperator's style), and turns away when the next
    motion would touch anything; a blocked command is replaced by a turn in place.
    """
    cfg = config or ExplorerConfig()
    free = free or FreeSpace(layout)
    rng = np.random.default_rng(seed)
    cells = np.argwhere(free.grid)
    if len(cells) == 0:
        raise WorldError(f"world {layout.name!r} has no free floor for a robot of radius {free.radius} m")
    edge = np.argwhere(free_edge(free.grid)) if cfg.near_obstacles > 0 else cells

    def goal_cell() -> tuple[tuple[int, int], bool]:
        """A new goal cell, and whether it is next to an obstacle (then the robot dwells there)."""
        at_edge = cfg.near_obstacles > 0 and len(edge) > 0 and rng.random() < cfg.near_obstacles
        pool = edge if at_edge else cells
        return tuple(pool[rng.integers(len(pool))]), at_edge

    dt = 1.0 / cfg.rate_hz
    start = free.center_of(tuple(cells[rng.integers(len(cells))]))
    pose = np.array([start[0], start[1], rng.uniform(-math.pi, math.pi)])
    base, commands = np.zeros((frames, 3)), np.zeros((frames, 2))
    v, w = 0.0, 0.0
    path: list[tuple[float, float]] = []
    blocked, stuck, dwell, to_edge = 0, 0, 0, False
    for k in range(frames):
        base[k] = pose
        if dwell > 0:  # next to a wall or furniture: look around there, turning in place
            dwell -= 1
            v, w = 0.0, float(np.clip(w if abs(w) > 0.2 else 0.5 * cfg.omega_max, -cfg.omega_max, cfg.omega_max))
            nxt = _step(pose, v, w, dt, cfg.substeps, free)
            commands[k] = (v, w) if nxt is not None else (0.0, 0.0)
            pose = nxt if nxt is not None else pose
            continue
        if len(path) < 2 or stuck >= cfg.patience:
            if to_edge and len(path) < 2 and stuck < cfg.patience:
                to_edge, dwell = False, cfg.near_dwell  # arrived: dwell from the next period
            goal, to_edge = goal_cell()
            path = free.path((pose[0], pose[1]), goal) or []
            stuck = 0
        # Drop waypoints already reached; steer at the first one beyond the lookahead distance.
        while len(path) > 1 and math.hypot(path[0][0] - pose[0], path[0][1] - pose[1]) < cfg.lookahead:
            path.pop(0)
        gx, gy = path[0] if path else (pose[0], pose[1])
        err = _wrap(math.atan2(gy - pose[1], gx - pose[0]) - pose[2])
        w_cmd = float(np.clip(2.0 * err, -cfg.omega_max, cfg.omega_max))
        v_cmd = cfg.v_max * max(0.0, math.cos(err)) ** 4
        v = float(np.clip(cfg.smoothing * v + (1 - cfg.smoothing) * v_cmd + rng.normal(0, cfg.noise_v), 0, cfg.v_max))
        w = cfg.smoothing * w + (1 - cfg.smoothing) * w_cmd + rng.normal(0, cfg.noise_omega)
        w = float(np.clip(w, -cfg.omega_max, cfg.omega_max))
        nxt = _step(pose, v, w, dt, cfg.substeps, free)
        if nxt is None:  # the motion would touch something: turn in place toward the path instead
            blocked += 1
            stuck += 1
            turn = err if abs(err) > 0.2 else float(rng.choice([-1.0, 1.0]))  # no heading to follow: any side
            v, w = 0.0, float(np.clip(2.0 * turn, -cfg.omega_max, cfg.omega_max))
            nxt = _step(pose, v, w, dt, cfg.substeps, free)
            if nxt is None:  # cannot even turn here (never expected): stay
                v, w, nxt = 0.0, 0.0, pose.copy()
        else:
            stuck = 0
        commands[k] = (v, w)
        pose = nxt
    t = np.arange(frames) * dt
    return Trajectory(t=t, commands=commands, base=base, T_c=default_T_c() if T_c is None else T_c, blocked=blocked)


def free_edge(grid: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: the free cells of ``grid`` with a blocked (or off-grid) 4-neighbour, the
    floor next to walls and furniture."""
    blocked = np.pad(~grid, 1, constant_values=True)
    near = blocked[:-2, 1:-1] | blocked[2:, 1:-1] | blocked[1:-1, :-2] | blocked[1:-1, 2:]
    return grid & near


def _step(pose: np.ndarray, v: float, w: float, dt: float, substeps: int, free: FreeSpace) -> np.ndarray | None:
    """The pose after (v, w) for dt, or None if any of ``substeps`` points along the arc collides."""
    n = substeps
    traj = integrate_unicycle(
        torch.full((n,), v, dtype=torch.float64),
        torch.full((n,), w, dtype=torch.float64),
        dt / n,
        torch.tensor(pose, dtype=torch.float64),
    ).numpy()
    if not free.free(traj[1:, 0], traj[1:, 1], clearance=0.0).all():
        return None
    out = traj[-1].copy()
    out[2] = _wrap(out[2])
    return out


def coverage(free: FreeSpace, base: np.ndarray) -> float:
    """Fraction of the free floor cells within 0.5 m of a visited base position."""
    visited = np.zeros(free.shape, dtype=bool)
    r = round(0.5 / free.cell)
    for x, y, _ in base[:: max(1, len(base) // 5000)]:
        cy, cx = free.cell_of(x, y)
        visited[max(0, cy - r) : cy + r + 1, max(0, cx - r) : cx + r + 1] = True
    return float((visited & free.grid).sum() / max(1, free.grid.sum()))
