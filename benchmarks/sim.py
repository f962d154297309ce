"""Simulator throughput: dual-fisheye frames/s on the CPU, beside plain MuJoCo renders.

    python benchmarks/sim.py [--worlds arm/0 wheeled/0] [--frames 60] [--threads 2]

Rows per world and lens size (2x64x64 and 2x128x128 RGB):

- ``exdof render``: ``World.render`` of a dual-fisheye frame at a new random camera pose each
  frame (six cube faces in one offscreen strip, then one ``grid_sample`` through the lens model);
- ``cube faces only``: the six-face strip render alone;
- ``peer: mujoco.Renderer``: one ordinary perspective render of the same world at the lens
  size (the cost of a single pinhole image), the floor for anything that renders a view.

Medians over the frames; these machines are noisy, so also the interquartile range.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

import exdof
from exdof.sim import make_world


def _poses(world, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Random free camera poses in the world's main room, at 0.4-1.6 m, any orientation."""
    room = world.layout.rooms[0]
    poses = []
    while len(poses) < n:
        x, y = rng.uniform(room.x0 + 0.3, room.x1 - 0.3), rng.uniform(room.y0 + 0.3, room.y1 - 0.3)
        if not world.free_point(x, y):
            continue
        T = np.eye(4)
        T[:3, :3] = exdof.random_rotation(generator=torch.Generator().manual_seed(len(poses)), dtype=torch.float64)
        T[:3, 3] = (x, y, rng.uniform(0.4, 1.6))
        poses.append(T)
    return poses


def _time(fn, poses: list[np.ndarray]) -> list[float]:
    fn(poses[0])  # warm-up: contexts, caches
    out = []
    for T in poses:
        t0 = time.perf_counter()
        fn(T)
        out.append(time.perf_counter() - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", nargs="+", default=["arm/0", "wheeled/0"])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    import mujoco

    print(
        f"exdof {exdof.__version__}, mujoco {mujoco.__version__}, torch {torch.__version__}, "
        f"threads {args.threads}, MUJOCO_GL={__import__('os').environ.get('MUJOCO_GL')}"
    )
    print(f"{'world':<11} {'lens':>9} {'method':<24} {'frames/s':>9} {'IQR (ms)':>14} {'ratio to peer':>14}")
    rng = np.random.default_rng(0)
    # Every world and peer renderer first, before any exdof render: MuJoCo's Renderer does not
    # rebind its framebuffer after another context was made current, and then renders nothing.
    worlds = [make_world(name) for name in args.worlds]
    peers = {(w.name, size): mujoco.Renderer(w.model, size, size) for w in worlds for size in (64, 128)}
    for world in worlds:
        name = world.name
        poses = _poses(world, args.frames, rng)
        for size in (64, 128):
            cam = exdof.DualFisheye(size)
            S = world.lookup(cam).face_size
            peer_r = peers[(name, size)]
            cam_v = mujoco.MjvCamera()

            def peer(T, r=peer_r, c=cam_v, w=world):
                # A free camera at the pose's position, looking along the pose's forward axis.
                f = T[:3, 0]
                c.lookat[:] = T[:3, 3] + 0.01 * f
                c.distance = 0.01
                c.azimuth = float(np.degrees(np.arctan2(f[1], f[0])))
                c.elevation = float(np.degrees(np.arcsin(np.clip(f[2], -1, 1))))
                r.update_scene(w.data, camera=c)
                return r.render()

            peer_times = _time(peer, poses)
            first, second = peer(poses[0]).copy(), peer(poses[1]).copy()
            if first.mean() < 5 or np.array_equal(first, second):
                raise RuntimeError("the peer rendered nothing (black or frozen image): its timing is meaningless")
            if world.render(poses[0], cam).mean() < 5:
                raise RuntimeError("exdof rendered a black image: its timing would be meaningless")
            rows = [
                ("exdof render", _time(lambda T, c=cam, w=world: w.render(T, c), poses)),
                (f"cube faces only ({S} px)", _time(lambda T, s=S, w=world: w.render_faces(T, s), poses)),
                ("peer: mujoco.Renderer", peer_times),
            ]
            peer_rate = 1.0 / statistics.median(rows[-1][1])
            for method, ts in rows:
                med = statistics.median(ts)
                q = statistics.quantiles(ts, n=4)
                print(
                    f"{name:<11} {f'2x{size}x{size}':>9} {method:<24} {1 / med:9.1f} "
                    f"{q[0] * 1e3:6.1f} - {q[2] * 1e3:5.1f} {(1 / med) / peer_rate:13.2f}x"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
