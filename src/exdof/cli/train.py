"""``exdof train`` (VUNet-6DoF, EnvNet, ObjNet, IL) and ``exdof predict``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from exdof.errors import ConfigError, ShapeError


def add_parser(sub: argparse._SubParsersAction) -> None:
    from exdof.data.samples import MODES, SampleConfig
    from exdof.models.vunet import ARCHS
    from exdof.train.configs import DEFAULT_PRESET, MODELS, TRAIN_PRESETS, NetConfig

    p = sub.add_parser(
        "train",
        help="train VUNet-6DoF, EnvNet, ObjNet or the IL policy (resumes a stopped run in --out)",
        description=(
            "Train a model into RUN. Rerunning the same command resumes from the last checkpoint; "
            "a larger --steps continues a finished run. Under torchrun the run is data-parallel (DDP)."
        ),
    )
    p.add_argument("model", choices=MODELS)
    p.add_argument(
        "--preset",
        choices=sorted(TRAIN_PRESETS),
        default=DEFAULT_PRESET,
        help=f"sizes and widths (default {DEFAULT_PRESET})",
    )
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dataset folders")
    p.add_argument("--val-data", type=Path, nargs="+", default=None, help="held-out dataset folders for validation")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--vunet", type=Path, default=None, help="envnet/objnet: the frozen VUNet run")
    p.add_argument("--arch", choices=ARCHS, default=None, help=f"vunet architecture (default {NetConfig.arch})")
    p.add_argument("--mode", choices=MODES, default=None, help=f"data mode (default {SampleConfig.mode})")
    p.add_argument("--max-angle", type=float, default=None, help="bound on the VCR angle, rad (default: uniform SO(3))")
    p.add_argument("--goal-curriculum", type=int, default=None, help="policies: steps over which goals grow to N")
    p.add_argument(
        "--reverse-goals", type=float, default=None, help="policies: probability of a goal pair played backwards"
    )
    p.add_argument(
        "--goal-min-index", type=int, choices=(0, 1), default=None, help="policies: 0 lets the current view be the goal"
    )
    p.add_argument("--goal-max-index", type=int, default=None, help="policies: the farthest goal step (default N)")
    p.add_argument("--init", default=None, help="start a fresh run from this run's weights (fine-tuning)")
    p.add_argument("--steps", type=int, default=None, help="total optimizer steps")
    p.add_argument("--batch", type=int, default=None, help="global batch")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--size", type=int, default=None, help="pixels per lens (the data's)")
    p.add_argument("--widths", type=int, nargs="+", default=None, help="network widths (first conv, then each block)")
    p.add_argument("--pool-scales", type=int, nargs="*", default=None, help="pooled L1 terms of the image losses")
    p.add_argument("--workers", type=int, default=None, help="data-loader processes")
    p.add_argument("--checkpoint-every", type=int, default=None)
    p.add_argument("--val-every", type=int, default=None)
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda when present)")
    p.set_defaults(func=run_train)

    q = sub.add_parser("predict", help="VUNet-6DoF: the images a trained run predicts for given actions")
    q.add_argument("run", type=Path, help="a VUNet run (or checkpoint) folder")
    q.add_argument("image", type=Path, help="a dual-fisheye image (any size: resized to the model's)")
    q.add_argument(
        "--actions",
        required=True,
        help="';'-separated 6-DoF actions 'x,y,z,roll,pitch,yaw' (metres, radians), e.g. '0.1,0,0,0,0,0;0,0,0,0,0,0.3'",
    )
    q.add_argument("-o", "--out", type=Path, required=True, help="figure: the image and each predicted step")
    q.set_defaults(func=run_predict)


def config_from_args(args: argparse.Namespace):
    """The :class:`~exdof.train.TrainConfig` of parsed ``exdof train`` arguments."""
    from exdof.train import resolve

    return resolve(
        args.model,
        args.preset,
        data=tuple(str(d) for d in args.data),
        val_data=tuple(str(d) for d in args.val_data) if args.val_data else None,
        out=str(args.out),
        vunet=str(args.vunet) if args.vunet else None,
        arch=args.arch,
        mode=args.mode,
        max_angle=args.max_angle,
        goal_curriculum=args.goal_curriculum,
        reverse_goals=args.reverse_goals,
        goal_min_index=args.goal_min_index,
        goal_max_index=args.goal_max_index,
        init=None if args.init is None else str(args.init),
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        size=args.size,
        workers=args.workers,
        widths=tuple(args.widths) if args.widths else None,
        pool_scales=tuple(args.pool_scales) if args.pool_scales is not None else None,
        checkpoint_every=args.checkpoint_every,
        val_every=args.val_every,
    )


def run_train(args: argparse.Namespace) -> int:
    from exdof.train import train

    config = config_from_args(args)
    run = train(config, device=args.device)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"{run}: trained to step {config.optim.steps} (metrics.csv, metrics.json, val/, checkpoints/)")
    return 0


def parse_actions(text: str):
    """``'x,y,z,r,p,y;...'`` -> ``(N, 6)`` float tensor; :class:`~exdof.errors.ConfigError` on malformed input."""
    import torch

    rows = []
    for k, part in enumerate(t for t in text.split(";") if t.strip()):
        try:
            vals = [float(v) for v in part.split(",")]
        except ValueError:
            raise ConfigError(f"--actions: action {k + 1} ({part!r}) is not six comma-separated numbers") from None
        if len(vals) != 6:
            raise ConfigError(
                f"--actions: action {k + 1} ({part!r}) has {len(vals)} values, expected 6 (x, y, z, roll, pitch, yaw)"
            )
        rows.append(vals)
    if not rows:
        raise ConfigError(f"--actions: no actions given in {text!r}")
    out = torch.tensor(rows, dtype=torch.float32)
    if not torch.isfinite(out).all():
        raise ConfigError(f"--actions must be finite, got {text!r}")
    return out


def run_predict(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    import torch.nn.functional as F

    from exdof.images import check_dual_fisheye_shape, read_image
    from exdof.models.io import load
    from exdof.viz import save_figure

    model = load(args.run, expect="vunet")
    actions = parse_actions(args.actions)
    N = model.config.horizon
    if model.config.arch == "flow" and actions.shape[0] != N:
        raise ShapeError(f"this flow VUNet predicts exactly {N} steps; give {N} actions, not {actions.shape[0]}")

    img = read_image(args.image)  # (3, H, W) uint8
    check_dual_fisheye_shape(img, str(args.image))
    x = img[None].float() / 255.0
    H = model.image_size
    if x.shape[-2] != H:
        x = F.interpolate(x, size=(H, 2 * H), mode="area")
    with torch.no_grad():
        pred = model.predict(x, actions[None])[0]
    cols = 1 + pred.shape[0]
    fig, axes = plt.subplots(1, cols, figsize=(3.6 * cols, 2.2), squeeze=False)
    axes[0, 0].imshow(x[0].permute(1, 2, 0).numpy())
    axes[0, 0].set_title("input")
    for i in range(pred.shape[0]):
        a = actions[i].tolist()
        axes[0, i + 1].imshow(pred[i].permute(1, 2, 0).clamp(0, 1).numpy())
        axes[0, i + 1].set_title(f"a({i + 1}) = [{', '.join(f'{v:.2f}' for v in a)}]", fontsize=7)
    for ax in axes.flat:
        ax.axis("off")
    print(save_figure(fig, args.out))
    return 0
