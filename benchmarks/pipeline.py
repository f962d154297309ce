"""Sample-pipeline throughput: samples/s from disk to batched, augmented tensors, and the peak
resident memory of the loader.

    python benchmarks/pipeline.py [--size 64] [--frames 5000] [--batch 64] [--workers 2] [--steps 30]

A synthetic wheeled dataset (rendered room views, shifted and with pixel noise, so that
compression behaves like simulator frames; unicycle poses) is written once to a temporary folder, then read
through ``Windows`` + ``DataLoader`` (worker processes decoding zarr chunks) and augmented with
``augment`` (gs+: one random rotation per sample, VCR of all N + 1 images, DoF expansion). One
sample is ``(I(0..8), a(1..8))``. Beside it, in the same run: the loader alone (decoding only)
and ``augment`` alone on an in-memory batch, so the table shows where the time goes.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from exdof import DualFisheye, integrate_unicycle
from exdof.data import DatasetWriter
from exdof.data.samples import HORIZON, SampleConfig, Windows, augment
from exdof.geometry.analytic import box_room, render_dualfisheye
from exdof.models.nets import LENS_SIZE


def make_dataset(root: Path, size: int, frames: int, episode_len: int = 1000) -> None:
    """Write ``frames`` frames in episodes of ``episode_len``: a few rendered views, jittered."""
    cam = DualFisheye(size)
    views = (render_dualfisheye(cam, torch.eye(3, dtype=torch.float64), scene=box_room)[0] * 255).to(torch.uint8)
    base_img = views.permute(1, 2, 0).numpy()
    T_c = np.eye(4)
    T_c[2, 3] = 0.9
    meta = {
        "robot": "wheeled",
        "camera": {"size": size, "fov": cam.fov, "lens": "equidistant"},
        "T_c": T_c.tolist(),
        "rate_hz": 3.0,
    }
    w = DatasetWriter(root, meta)
    rng = np.random.default_rng(0)
    for e in range(0, frames, episode_len):
        n = min(episode_len, frames - e)
        v = torch.full((n - 1,), 0.3, dtype=torch.float64)
        om = torch.from_numpy(rng.uniform(-1, 1, n - 1))
        base = integrate_unicycle(v, om, 1 / 3.0).numpy()
        ep = w.episode(f"synthetic{e:07d}", ("images", "t", "camera_pose", "commands", "base_pose"))
        noise = rng.integers(-6, 7, (64, *base_img.shape)).astype(np.int16)
        for k in tqdm(range(n), desc=f"writing episode {e // episode_len}", leave=False):
            shift = int(k % (2 * size))
            # Shifted views plus sensor-like noise: frames that compress like rendered ones do
            # (lz4 keeps 70-75% of the raw size), never as repeated copies would.
            img = np.clip(np.roll(base_img, shift, axis=1) + noise[k % 64], 0, 255).astype(np.uint8)
            c, s = np.cos(base[k, 2]), np.sin(base[k, 2])
            C = np.array([[c, -s, 0, base[k, 0]], [s, c, 0, base[k, 1]], [0, 0, 1, 0], [0, 0, 0, 1.0]]) @ T_c
            ep.append(images=img, t=k / 3.0, camera_pose=C, commands=(0.3, om[min(k, n - 2)].item()), base_pose=base[k])
        ep.commit()


def peak_rss_mb() -> float:
    """Peak resident memory of this process and of its (finished) children, MB."""
    me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return max(me, kids)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=LENS_SIZE)
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", type=Path, default=None, help="reuse (or create) the dataset here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    root = args.data or Path(tempfile.mkdtemp()) / "synthetic"
    if not (root / "dataset.json").exists():
        make_dataset(root, args.size, args.frames)
    windows = Windows(root, horizon=HORIZON)
    T_c = np.eye(4)
    T_c[2, 3] = 0.9
    cfg = SampleConfig(mode="gs+")
    gen = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(
        windows,
        batch_size=args.batch,
        shuffle=True,
        num_workers=args.workers,
        persistent_workers=args.workers > 0,
        generator=torch.Generator().manual_seed(0),
        prefetch_factor=4 if args.workers else None,
    )

    def timed(fn, steps):
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return times

    def forever():
        while True:
            yield from loader

    it = forever()
    next(it)  # start the workers
    load_t = timed(lambda: next(it), args.steps)
    batch = next(it)
    aug_t = timed(lambda: augment(batch, cfg, T_c, gen), args.steps)

    def full():
        augment(next(it), cfg, T_c, gen)

    full_t = timed(full, args.steps)
    B = args.batch
    print(
        f"exdof pipeline: {len(windows)} windows of 9 frames, 2x{args.size}x{args.size}, batch {B}, "
        f"{args.workers} workers, {args.threads} threads"
    )
    print(f"{'stage':<32} {'samples/s (median)':>19} {'IQR':>17}")
    for name, ts in (
        ("loader only (decode)", load_t),
        ("augment only (VCR + actions)", aug_t),
        ("loader + augment (the pipeline)", full_t),
    ):
        q = statistics.quantiles([B / t for t in ts], n=4)
        print(f"{name:<32} {B / statistics.median(ts):19.0f} {q[0]:8.0f} - {q[2]:6.0f}")
    print(f"peak resident memory (loader process and workers): {peak_rss_mb():.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
