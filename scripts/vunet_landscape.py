"""Does the predictor resolve translations? The cost landscape of a depth VUNet along x, y, z.

    python scripts/vunet_landscape.py --vunet runs/vunet_gsplus --data data/arm [--mode arm] \
        [--pairs 480] [--max-angle 0.35] [--max-distance 0.3] [--out out/landscape.json]

For goal pairs ``(I(0), I(i))`` of a dataset (drawn as in training), the controllers' cost J_i
(masked L1 plus the pooled terms 2..H/2) of VUNet's prediction from I(0) is evaluated along
each translation axis around the true relative pose, the other five elements at their true
values (a 1-D sweep of +-15 cm in 1.25 cm steps). The argmin's distance from the truth says how
well the predictor, the teacher of EnvNet and the cost of RO and of refinement, resolves each
translation on that data. Prints, per axis: the median |argmin - truth|, the fraction within
2.5 cm, and the median relative depth of the well ((max J - min J) / min J).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from exdof.data.samples import MODES


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vunet", type=Path, required=True, help="a depth VUNet run")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--mode", default="arm", choices=MODES)
    ap.add_argument("--pairs", type=int, default=480)
    ap.add_argument("--max-angle", type=float, default=0.35)
    ap.add_argument("--max-distance", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, help="write the per-axis numbers as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from exdof.data.samples import SampleConfig, Windows, goal_pairs
    from exdof.models import load
    from exdof.models.losses import masked_l1, policy_pool_scales, pooled_l1
    from exdof.models.vunet import DepthVUNet
    from exdof.provenance import provenance
    from exdof.train.validation import fixed_batches

    model = load(args.vunet, expect="vunet").eval()
    if not isinstance(model, DepthVUNet):
        print("the landscape needs a depth VUNet (arch 'depth')", file=sys.stderr)
        return 2
    H, N = model.config.size, model.config.horizon
    win = Windows(args.data, horizon=N, stride=1)
    sample_config = SampleConfig(horizon=N, stride=1, mode=args.mode)
    batches = fixed_batches(win, sample_config, win.camera, 16, args.pairs, args.seed)
    scales = policy_pool_scales(H)
    deltas = torch.linspace(-0.15, 0.15, 25)
    err = {a: [] for a in "xyz"}
    depth = {a: [] for a in "xyz"}
    with torch.no_grad():
        for sample, gen in batches:
            I0, IG, i, mask, *_ = goal_pairs(sample, gen)
            a = sample["actions"][torch.arange(I0.shape[0]), i - 1]  # (B, 6) true relative poses
            rho = model.inverse_depth(I0)
            for b in range(I0.shape[0]):
                if a[b, 3:].abs().max() >= args.max_angle or a[b, :3].norm() >= args.max_distance:
                    continue
                for k, axis in enumerate("xyz"):
                    cand = a[b].repeat(len(deltas), 1)
                    cand[:, k] += deltas
                    pred = model.render(I0[b : b + 1], rho[b : b + 1], cand[None])[0]
                    m = mask[b : b + 1].expand(len(deltas), -1, -1)
                    g = IG[b : b + 1].expand_as(pred)
                    J = masked_l1(pred, g, m) + pooled_l1(pred, g, m, scales)
                    err[axis].append(float(deltas[int(J.argmin())]))
                    depth[axis].append(float((J.max() - J.min()) / J.min()))
    out = {}
    print(f"{len(err['x'])} pairs of {args.data} through {args.vunet}")
    print("axis  median |argmin - truth|  within 2.5 cm  well depth")
    for axis in "xyz":
        e = np.abs(np.array(err[axis]))
        out[axis] = {
            "median_error_m": float(np.median(e)),
            "within_2p5cm": float(np.mean(e < 0.026)),
            "well_depth": float(np.median(depth[axis])),
        }
        o = out[axis]
        print(f"{axis:4s}  {100 * o['median_error_m']:8.1f} cm {o['within_2p5cm']:17.2f} {o['well_depth']:11.2f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        doc = {"pairs": len(err["x"]), "axes": out, "args": {k: str(v) for k, v in vars(args).items()}}
        args.out.write_text(json.dumps({**doc, **provenance(command="scripts/vunet_landscape.py")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
