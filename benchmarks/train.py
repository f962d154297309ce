"""Training throughput: samples/s of one optimizer step per model and preset, CPU and CUDA,
beside a baseline revision measured in the same run.

    python benchmarks/train.py [--presets cpu paper] [--devices cpu cuda] [--steps 10]
                               [--baseline REV] [--rounds 2] [--cases "vunet (depth)" envnet]

Each row times the full step from a collated batch in memory (its augmentation, forward, loss,
backward, Adam), the way ``exdof train`` runs it (its precision, memory format and optimiser,
and a policy's augmentation warping only its pairs' frames where the revision does): VUNet-6DoF
with both architectures, EnvNet through a frozen depth VUNet (the policy and the predictor's
backward to the actions), and the IL policy. Beside it, in the same run, the eager augmentation
of the same batch alone (VCR of all N + 1 frames + DoF expansion), so the table shows whether
data preparation can keep the model fed. Medians over ``--steps`` after two warm-up steps. The
loader's decoding (worker processes) is not in it: ``benchmarks/pipeline.py``.

With ``--baseline REV`` (a git revision of this repository) the same measurement also runs on
that revision's code: a temporary ``git worktree`` of REV, this script run there in a
subprocess with that tree's ``src`` first on the path. Baseline and current alternate, model by
model, for ``--rounds`` rounds (the medians of the rounds are reported), so drift in a noisy
machine's speed hits both alike; the ``speed-up`` column is current / baseline.
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from exdof.data.samples import HORIZON, SampleConfig, augment
from exdof.train import resolve
from exdof.train.run import build_model, step_loss
from exdof.train.validation import step_generator

#: The rows: (model kind, VUNet architecture).
CASES = (("vunet", "depth"), ("vunet", "flow"), ("envnet", "depth"), ("il", "depth"))
#: The speed-up the `cpu` preset's training is held to against the baseline (issue 22).
TARGET_SPEEDUP = 1.5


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


def _as_trained(cfg, model: torch.nn.Module, device: torch.device):
    """``model`` on ``device`` as ``exdof train`` sets it up, its optimiser and the step's
    precision context. Revisions before these settings existed train plainly (float32, NCHW,
    a plain Adam): what they did."""
    model = model.to(device)
    if getattr(cfg.optim, "channels_last", False):
        model = model.to(memory_format=torch.channels_last)
    try:
        from exdof.train.run import make_optimizer, precision_context
    except ImportError:  # an older revision
        return model, torch.optim.Adam(model.parameters(), lr=cfg.optim.lr), contextlib.nullcontext
    return model, make_optimizer(cfg, model), lambda: precision_context(cfg, device)


def _augment(batch: dict, scfg: SampleConfig, gen: torch.Generator, device, cam, lazy: bool) -> dict:
    """``augment`` as a training step calls it: lazily where asked and the revision has it (a
    revision before lazy frames warped every frame in its steps)."""
    if lazy and "lazy" in inspect.signature(augment).parameters:
        return augment(batch, scfg, None, gen, device=device, camera=cam, lazy=True)
    return augment(batch, scfg, None, gen, device=device, camera=cam)


def bench(model_kind: str, preset: str, device: torch.device, steps: int, arch: str = "depth") -> tuple[float, float]:
    """Training-step (augmentation included) and eager augmentation samples/s of one model at
    one preset on one device."""
    cfg = resolve(model_kind, preset, data=("-",), out="-", arch=arch, vunet="-" if model_kind == "envnet" else None)
    from exdof import DualFisheye

    cam = DualFisheye(cfg.net.size)
    torch.manual_seed(0)
    model, opt, context = _as_trained(cfg, build_model(cfg, cam), device)
    model.train()
    vunet = None
    if model_kind == "envnet":
        vcfg = resolve("vunet", preset, data=("-",), out="-")
        vunet = build_model(vcfg, cam).to(device).eval()
        if getattr(cfg.optim, "channels_last", False):
            vunet = vunet.to(memory_format=torch.channels_last)
        for p in vunet.parameters():
            p.requires_grad_(False)
    batch = _batch(cfg.net.size, cfg.optim.batch)
    scfg = SampleConfig(mode="gs+")
    times, aug = [], []
    for s in range(steps + 2):
        _sync(device)
        t0 = time.perf_counter()
        sample = _augment(batch, scfg, step_generator(0, 0), device, cam, lazy=model_kind != "vunet")
        with context():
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


def _label(kind: str, arch: str) -> str:
    return f"{kind} ({arch})" if kind == "vunet" else kind


def _worker(args: argparse.Namespace) -> int:
    """``--worker KIND ARCH PRESET DEVICE``: one measurement, printed as JSON (the baseline's
    side of a comparison, run in its own tree)."""
    kind, arch, preset, dev = args.worker
    sps, aug = bench(kind, preset, torch.device(dev), args.steps, arch)
    print(json.dumps({"train": sps, "augment": aug}))
    return 0


class Baseline:
    """A worktree of revision ``rev`` in a temporary folder, and measurements run there."""

    def __init__(self, rev: str) -> None:
        self.rev = rev
        root = Path(__file__).resolve().parents[1]
        self._tmp = tempfile.TemporaryDirectory(prefix="exdof-baseline-")
        self.tree = Path(self._tmp.name) / "tree"
        subprocess.run(
            ["git", "-C", str(root), "worktree", "add", "--detach", "-f", str(self.tree), rev],
            check=True,
            capture_output=True,
        )
        self.commit = subprocess.run(
            ["git", "-C", str(self.tree), "rev-parse", "--short", "HEAD"], check=True, capture_output=True, text=True
        ).stdout.strip()
        self._root = root

    def measure(self, kind: str, arch: str, preset: str, dev: str, steps: int, threads: int) -> tuple[float, float]:
        env = dict(os.environ, PYTHONPATH=str(self.tree / "src"))
        cmd = [sys.executable, __file__, "--worker", kind, arch, preset, dev, "--steps", str(steps)]
        cmd += ["--threads", str(threads)]
        out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True, cwd=self.tree).stdout
        row = json.loads(out.strip().splitlines()[-1])
        return row["train"], row["augment"]

    def close(self) -> None:
        subprocess.run(["git", "-C", str(self._root), "worktree", "remove", "--force", str(self.tree)], check=False)
        self._tmp.cleanup()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--devices", nargs="+", default=["cpu", "cuda"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--baseline", metavar="REV", help="also measure this git revision, in the same run")
    ap.add_argument("--rounds", type=int, default=2, help="alternating baseline/current rounds (with --baseline)")
    ap.add_argument(
        "--cases",
        nargs="+",
        choices=[_label(k, a) for k, a in CASES],
        metavar="CASE",
        help=f"only these rows (default all: {', '.join(repr(_label(k, a)) for k, a in CASES)})",
    )
    ap.add_argument("--worker", nargs=4, metavar=("KIND", "ARCH", "PRESET", "DEVICE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.worker:
        return _worker(args)
    base = Baseline(args.baseline) if args.baseline else None
    rows = []
    try:
        for dev in args.devices:
            if dev == "cuda" and not torch.cuda.is_available():
                print("(no CUDA device here: CUDA rows skipped)")
                continue
            for preset in args.presets:
                for kind, arch in CASES:
                    if args.cases and _label(kind, arch) not in args.cases:
                        continue
                    now, then = [], []
                    for _ in range(args.rounds if base else 1):
                        if base:
                            then.append(base.measure(kind, arch, preset, dev, args.steps, args.threads))
                        now.append(bench(kind, preset, torch.device(dev), args.steps, arch))
                    sps = statistics.median(r[0] for r in now)
                    aug = statistics.median(r[1] for r in now)
                    old = statistics.median(r[0] for r in then) if then else None
                    rows.append((_label(kind, arch), preset, dev, sps, aug, old))
                    extra = f"   baseline {old:7.1f}  x{sps / old:.2f}" if old else ""
                    line = (
                        f"{_label(kind, arch):<16} {preset:<6} {dev:<5} {sps:9.1f} samples/s   augmentation {aug:8.0f}"
                    )
                    print(line + extra, flush=True)
    finally:
        if base:
            base.close()
    print()
    if base:
        print(f"Baseline: {base.rev} ({base.commit}); speed-up = current / baseline, medians of {args.rounds} rounds.")
        print()
        print(
            "| model | preset | device | baseline samples/s | current samples/s | speed-up "
            "| eager augmentation samples/s |"
        )
        print("|---|---|---|---|---|---|---|")
        for name, preset, dev, sps, aug, old in rows:
            print(f"| {name} | {preset} | {dev} | {old:.1f} | {sps:.1f} | {sps / old:.2f}x | {aug:.0f} |")
        for name, preset, dev, sps, _, old in rows:
            if preset == "cpu" and dev == "cpu" and name in ("vunet (depth)", "envnet"):
                verdict = "PASS" if sps / old >= TARGET_SPEEDUP else "FAIL"
                target = f"{TARGET_SPEEDUP}x the baseline (issue 22's target, set against 22e64b3)"
                print(f"{verdict}: {name} at the cpu preset >= {target}: {sps / old:.2f}x")
    else:
        print("| model | preset | device | training samples/s (median) | eager augmentation samples/s (same run) |")
        print("|---|---|---|---|---|")
        for name, preset, dev, sps, aug, _ in rows:
            print(f"| {name} | {preset} | {dev} | {sps:.1f} | {aug:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
