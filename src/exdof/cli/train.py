"""``exdof train`` (VUNet-6DoF, EnvNet, ObjNet, IL) and ``exdof predict``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from exdof.errors import ConfigError, ShapeError


def add_parser(sub: argparse._SubParsersAction) -> None:
    from exdof.train.configs import DEFAULT_PRESET, MODELS, TRAIN_PRESETS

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
    for flag, options in _config_arguments():
        p.add_argument(flag, default=None, **options)
    p.add_argument(
        "--stop-at",
        type=int,
        default=None,
        metavar="STEP",
        help="stop after this step, on the schedule of --steps: rerunning without it goes on as one run",
    )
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


def _config_arguments() -> list[tuple[str, dict]]:
    """``exdof train``'s flags of :class:`~exdof.train.TrainConfig` fields, in order: ``(flag,
    add_argument options)``. Each defaults to ``None``: the preset's value."""
    return _sample_arguments() + _model_arguments()


def _sample_arguments() -> list[tuple[str, dict]]:
    """The flags of the run's VUNet, architecture and :class:`~exdof.data.samples.SampleConfig`."""
    from exdof.data.samples import MODES, SampleConfig
    from exdof.models.vunet import ARCHS
    from exdof.train.configs import NetConfig

    goal_min = "policies: 0 lets the current view be the goal"
    return [
        ("--vunet", {"type": Path, "help": "envnet/objnet: the frozen VUNet run"}),
        ("--arch", {"choices": ARCHS, "help": f"vunet architecture (default {NetConfig.arch})"}),
        ("--mode", {"choices": MODES, "help": f"data mode (default {SampleConfig.mode})"}),
        ("--max-angle", {"type": float, "help": "bound on the VCR angle, rad (default: uniform SO(3))"}),
        ("--goal-curriculum", {"type": int, "help": "policies: steps over which goals grow to N"}),
        ("--reverse-goals", {"type": float, "help": "policies: probability of a goal pair played backwards"}),
        ("--goal-min-index", {"type": int, "choices": (0, 1), "help": goal_min}),
        ("--goal-max-index", {"type": int, "help": "policies: the farthest goal step (default N)"}),
        ("--vcr-curriculum", {"type": int, "help": "steps over which the VCR angle grows to --max-angle (0: off)"}),
        ("--vcr-start-angle", {"type": float, "help": "the VCR curriculum's first largest angle, rad"}),
        (
            "--goal-rotation",
            {
                "type": float,
                "metavar": "RAD",
                "help": "envnet/il: each goal camera also rotated in place, angle uniform in [0, RAD] (default 0: off)",
            },
        ),
        ("--goal-rotation-start", {"type": int, "help": "the training step --goal-rotation starts at (default 0)"}),
        (
            "--roi-swap",
            {
                "type": float,
                "metavar": "P",
                "help": "objnet: with probability P a goal shows the current view outside the RoI (only the RoI "
                "moved, as a displaced object; default 0: off)",
            },
        ),
        (
            "--roi-object",
            {
                "type": float,
                "metavar": "M",
                "help": "objnet: in a carried object's windows J_i compares the object's disk (a sphere of "
                "M metres about its centre) in place of the RoI (default 0: off)",
            },
        ),
        (
            "--self-mask-file",
            {
                "help": "policies: the target robot's self-view mask (PNG/.npy, or 'ur3e': the shipped one of "
                "the simulated UR3e), hidden in the inputs and left out of J_i (`exdof sim self-mask` makes it)",
            },
        ),
    ]


def _model_arguments() -> list[tuple[str, dict]]:
    """The flags of the network's and the optimiser's settings (and ``--init``)."""
    from exdof.train.configs import PRECISIONS

    return [
        (
            "--step-bound",
            {
                "nargs": "+",
                "metavar": "M_RAD",
                "type": _step_bound_arg,
                "help": "policies: per-step increments composed into a(1..N), bounded by M RAD, or 'auto' "
                "(from the data's per-step motion)",
            },
        ),
        (
            "--derotate",
            {
                "type": int,
                "metavar": "K",
                "help": "policies: K more looks at the goal de-rotated by the policy's own rotation estimate "
                "(translations from the last look; default 0)",
            },
        ),
        (
            "--goal-roi",
            {
                "action": "store_true",
                "help": "objnet: the goal input shows only the RoI (as the paper's masked target image)",
            },
        ),
        ("--init", {"help": "start a fresh run from this run's weights (fine-tuning)"}),
        ("--steps", {"type": int, "help": "total optimizer steps"}),
        ("--batch", {"type": int, "help": "global batch"}),
        ("--lr", {"type": float}),
        (
            "--lr-decay",
            {
                "type": int,
                "metavar": "STEPS",
                "help": "anneal the lr to 0 on a half cosine over the last STEPS steps (default 0: constant)",
            },
        ),
        ("--k-i", {"type": float, "help": "envnet/objnet: weight of J_i, the loss through the VUNet (default 1)"}),
        (
            "--k-a",
            {"type": float, "help": "envnet/objnet: weight of J_a, the L1 to the recorded motion (default 0: off)"},
        ),
        (
            "--grad-clip",
            {
                "type": float,
                "metavar": "NORM",
                "help": "scale each step's gradient down to this global L2 norm when larger (default 0: off)",
            },
        ),
        ("--seed", {"type": int}),
        ("--size", {"type": int, "help": "pixels per lens (the data's)"}),
        ("--widths", {"type": int, "nargs": "+", "help": "network widths (first conv, then each block)"}),
        ("--pool-scales", {"type": int, "nargs": "*", "help": "pooled L1 terms of the image losses"}),
        (
            "--precision",
            {"choices": PRECISIONS, "help": "networks in fp32 or bf16 (default auto: bf16 on CPUs with native bf16)"},
        ),
        ("--workers", {"type": int, "help": "data-loader processes"}),
        ("--checkpoint-every", {"type": int}),
        ("--val-every", {"type": int}),
    ]


def _step_bound_arg(text: str) -> float | str:
    return "auto" if text == "auto" else float(text)


def config_flags() -> dict[str, str]:
    """The flat :class:`~exdof.train.TrainConfig` fields ``exdof train`` sets by a flag of their
    own, with the flag (``{"max_angle": "--max-angle", ...}``), in the parser's order; the model,
    ``--preset``, ``--data``, ``--val-data`` and ``--out`` aside."""
    return {flag[2:].replace("-", "_"): flag for flag, _ in _config_arguments()}


def _plain(value):
    """A parsed flag's value as the config holds it: paths as strings, lists as tuples."""
    if isinstance(value, Path):
        return str(value)
    return tuple(value) if isinstance(value, list) else value


def config_from_args(args: argparse.Namespace):
    """The :class:`~exdof.train.TrainConfig` of parsed ``exdof train`` arguments."""
    from exdof.train import resolve

    values = {name: _plain(getattr(args, name)) for name in config_flags()}
    if values.get("step_bound") == ("auto",):
        values["step_bound"] = "auto"
    return resolve(
        args.model,
        args.preset,
        data=tuple(str(d) for d in args.data),
        val_data=tuple(str(d) for d in args.val_data) if args.val_data else None,
        out=str(args.out),
        **values,
    )


def run_train(args: argparse.Namespace) -> int:
    from exdof.train import train

    config = config_from_args(args)
    run = train(config, device=args.device, stop_at=args.stop_at)
    if int(os.environ.get("RANK", "0")) == 0:
        step = args.stop_at or config.optim.steps
        print(f"{run}: trained to step {step} of {config.optim.steps} (metrics.csv, metrics.json, val/, checkpoints/)")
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
