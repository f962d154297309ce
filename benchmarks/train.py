"""Training throughput: samples/s of one optimizer step per model and preset, CPU and CUDA.

    python benchmarks/train.py [--presets cpu paper] [--devices cpu cuda] [--steps 10]

Each row times the full step on an augmented batch already in memory (forward, loss, backward,
Adam): VUNet-6DoF with both architectures, EnvNet through a frozen depth VUNet (the policy and
the predictor's backward to the actions), and the IL policy. Beside it, in the same run, the
sample pipeline's augmentation of the same batch (VCR + DoF expansion), so the table shows
whether data preparation can keep the model fed. Medians over ``--steps`` after two warm-up steps.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

from exdof.data.samples import HORIZON, SampleConfig, augment
from exdof.train import resolve
from exdof.train.run import build_model, step_loss
from exdof.train.validation import step_generator


def _batch(size: int, B: int, N: int = HORIZON) -> dict:
    """A collated batch of windows: random frames, a smooth random walk of the wheeled base."""
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (B, N + 1, size, 2 * size, 3), dtype=np.uint8)
    yaw = np.cumsum(rng.normal(0, 0.1, (B, N + 1)), 1)
    xy = np.cumsum(0.1 * np.stack([np.cos(yaw), np.sin(yaw)], -1), 1)
    base = np.concatenate([xy, yaw[..., None]], -1)
    T_c = np.eye(4)
    T_c[2, 3] = 0.9
    return {
        "images": torch.from_numpy(images),
        "base_pose": torch.from_numpy(base),
        "camera_pose": torch.eye(4, dtype=torch.float64).expand(B, N + 1, 4, 4).clone(),
        "mask": torch.zeros(B, size, 2 * size, dtype=torch.bool),
        "T_c": torch.from_numpy(T_c).expand(B, 4, 4).clone(),
    }


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def bench(model_kind: str, preset: str, device: torch.device, steps: int, arch: str = "depth") -> tuple[float, float]:
    cfg = resolve(model_kind, preset, data=("-",), out="-", arch=arch, vunet="-" if model_kind == "envnet" else None)
    from exdof import DualFisheye

    cam = DualFisheye(cfg.net.size)
    torch.manual_seed(0)
    model = build_model(cfg, cam).to(device).train()
    vunet = None
    if model_kind == "envnet":
        vcfg = resolve("vunet", preset, data=("-",), out="-")
        vunet = build_model(vcfg, cam).to(device).eval()
        for p in vunet.parameters():
            p.requires_grad_(False)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    batch = _batch(cfg.net.size, cfg.optim.batch)
    scfg = SampleConfig(mode="gs+")
    sample = augment(batch, scfg, None, step_generator(0, 0), device=device, camera=cam)
    times, aug = [], []
    for s in range(steps + 2):
        _sync(device)
        t0 = time.perf_counter()
        loss, _ = step_loss(cfg, model, vunet, sample, step_generator(0, s))
        opt.zero_grad()
        loss.backward()
        opt.step()
        _sync(device)
        t1 = time.perf_counter()
        augment(batch, scfg, None, step_generator(0, s), device=device, camera=cam)
        _sync(device)
        t2 = time.perf_counter()
        if s >= 2:
            times.append(t1 - t0)
            aug.append(t2 - t1)
    return cfg.optim.batch / statistics.median(times), cfg.optim.batch / statistics.median(aug)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--devices", nargs="+", default=["cpu", "cuda"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    for dev in args.devices:
        if dev == "cuda" and not torch.cuda.is_available():
            print("(no CUDA device here: CUDA rows skipped)")
            continue
        device = torch.device(dev)
        for preset in args.presets:
            for kind, arch in (("vunet", "depth"), ("vunet", "flow"), ("envnet", "depth"), ("il", "depth")):
                sps, aug = bench(kind, preset, device, args.steps, arch)
                name = f"{kind} ({arch})" if kind == "vunet" else kind
                rows.append((name, preset, dev, sps, aug))
                line = f"{name:<16} {preset:<6} {dev:<5} {sps:9.1f} samples/s   augmentation {aug:8.0f} samples/s"
                print(line, flush=True)
    print()
    print("| model | preset | device | training samples/s (median) | augmentation samples/s (same run) |")
    print("|---|---|---|---|---|")
    for name, preset, dev, sps, aug in rows:
        print(f"| {name} | {preset} | {dev} | {sps:.1f} | {aug:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
