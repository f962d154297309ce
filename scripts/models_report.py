"""Measure trained VUNet-6DoF and policy runs on held-out data: the tables and figures of
docs/models.md.

    python scripts/models_report.py --val /work/data/gs_val \
        --vunet depth=RUN_A flow=RUN_B --policy "EnvNet gs+=RUN_C" "EnvNet gs-=RUN_D" \
        --samples 512 --figures docs/figures

VUNet: J_v per step i = 1..N of each run beside copying I(0) and the exact rotation-only VCR of
I(0) by the step's rotation (geometry without depth), on the same augmented (gs+) held-out
windows; a figure of predictions against truth. Policies: on the same kind of windows (gs+,
6-DoF goals I(i), i uniform in 1..N), the per-DoF Pearson correlation of the first action with
the true relative pose of the goal; a scatter figure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from exdof.data.samples import SampleConfig, Windows
from exdof.models import load
from exdof.train.validation import DOF, evaluate_vunet, fixed_batches, policy_correlations, vunet_baselines
from exdof.viz import policy_figure


def batches(val: list[str], samples: int, batch: int, seed: int = 0, horizon: int = 8, max_angle: float | None = None):
    ds = torch.utils.data.ConcatDataset([Windows(v, horizon=horizon) for v in val])
    cam = ds.datasets[0].camera
    cfg = SampleConfig(mode="gs+", max_angle=max_angle)
    return fixed_batches(ds, cfg, cam, batch, samples, seed, salts=(12345, 3)), cam


def _pairs(items: list[str]) -> list[tuple[str, Path]]:
    out = []
    for s in items:
        label, _, path = s.partition("=")
        out.append((label, Path(path)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--val", nargs="+", required=True)
    ap.add_argument("--vunet", nargs="*", default=[], help="label=RUN")
    ap.add_argument("--policy", nargs="*", default=[], help="label=RUN")
    ap.add_argument("--samples", type=int, default=512)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--figures", type=Path, default=Path("docs/figures"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-angle", type=float, default=None, help="bound on the VCR angle of the windows (rad)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    data, cam = batches(args.val, args.samples, args.batch, max_angle=args.max_angle)
    result: dict = {"samples": sum(s["images"].shape[0] for s, _ in data), "val": args.val}
    if args.vunet:
        base = vunet_baselines(cam, data)
        rows = {"copy I(0)": base["copy"], "rotation-only VCR": base["rotation_only"]}
        models = {}
        for label, run in _pairs(args.vunet):
            models[label] = load(run, expect="vunet")
            rows[f"VUNet {label}"] = evaluate_vunet(models[label], data)
        N = len(base["copy"])
        print(f"J_v per step on {result['samples']} held-out gs+ windows ({', '.join(args.val)})\n")
        print("| predictor | " + " | ".join(f"i={i}" for i in range(1, N + 1)) + " | mean |")
        print("|---|" + "---|" * (N + 1))
        for name, v in rows.items():
            print(f"| {name} | " + " | ".join(f"{x:.4f}" for x in v) + f" | {v.mean():.4f} |")
        print("\nJ_v relative to rotation-only VCR (1 - J_v / J_v(rotation-only)):\n")
        print("| predictor | " + " | ".join(f"i={i}" for i in range(1, N + 1)) + " |")
        print("|---|" + "---|" * N)
        for name, v in rows.items():
            if name.startswith("VUNet"):
                print(f"| {name} | " + " | ".join(f"{x:.0%}" for x in 1 - v / base["rotation_only"]) + " |")
        result["vunet"] = {k: v.tolist() for k, v in rows.items()}
        _vunet_figure(models, cam, data[0][0], args.figures / "vunet_predictions.png")
    if args.policy:
        bound = "uniform SO(3)" if args.max_angle is None else f"VCR angle <= {args.max_angle} rad"
        print(f"\nFirst-action correlation with the true relative pose ({result['samples']} gs+ pairs, {bound})\n")
        print("| policy | " + " | ".join(DOF) + " |")
        print("|---|" + "---|" * 6)
        res = {}
        for label, run in _pairs(args.policy):
            r = policy_correlations(load(run, expect="policy"), data)
            res[label] = r
            print(f"| {label} | " + " | ".join(f"{r['corr'][d]:.2f}" for d in DOF) + " |")
        result["policy"] = {k: v["corr"] for k, v in res.items()}
        policy_figure(res, args.figures / f"policy_correlations{'' if args.max_angle is None else '_bounded'}.png")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


def _vunet_figure(models: dict, cam, sample: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from exdof.geometry import action_to_pose
    from exdof.viz import save_figure

    images, actions = sample["images"][:1], sample["actions"][:1]
    steps = (1, 4, 8)
    with torch.no_grad():
        preds = {k: m(images[:, 0], actions)[0] for k, m in models.items()}
        R = action_to_pose(actions[0].double())[:, :3, :3].float()
        rot = cam.rotate(images[0, 0].expand(len(R), -1, -1, -1).contiguous(), R)
    rows = [("truth", images[0, 1:])] + [("rotation-only VCR", rot)] + [(f"VUNet {k}", v) for k, v in preds.items()]
    fig, axes = plt.subplots(len(rows), len(steps) + 1, figsize=(3.3 * (len(steps) + 1), 1.9 * len(rows)))
    for r, (name, imgs) in enumerate(rows):
        axes[r, 0].imshow(images[0, 0].permute(1, 2, 0).clamp(0, 1).numpy() if r == 0 else np.ones((2, 4, 3)))
        axes[r, 0].set_title("I(0)" if r == 0 else "")
        axes[r, 0].axis("off")
        axes[r, 1].set_ylabel(name)
        for c, i in enumerate(steps, start=1):
            axes[r, c].imshow(imgs[i - 1].permute(1, 2, 0).clamp(0, 1).numpy())
            axes[r, c].set_title(f"{name}, step {i}", fontsize=8)
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
    fig.tight_layout()
    save_figure(fig, path)


if __name__ == "__main__":
    sys.exit(main())
