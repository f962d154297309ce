"""How each turned copy of the rotation ensemble reads on its own (docs/ablation.md, "A rotation
ensemble at run time"): the policy's open-loop reading of goal pairs seen by two cameras both
turned by one fixed rotation ``Q_k``, read back into the cameras' frames (``T = Q_k T' Q_k^T``).

    python scripts/ensemble_copies.py RUN DATA [--mode gs-] [--copies 15] [--pairs 512]

For the first ``--copies`` of a uniform draw from the ensemble's seed (the draw before the
front-lens rule of :func:`exdof.models.policy.ensemble_turns`), prints per copy: where the
turned front lens points (its axis' z in the camera body frame: > 0 upward), the per-DoF
correlation with the truth, and the median translation error (cm). Copy 0 is the pair as it is.
"""

from __future__ import annotations

import argparse
from functools import partial

import numpy as np
import torch

from exdof.data.samples import SampleConfig, Windows
from exdof.models import load
from exdof.models.policy import ensemble_turns
from exdof.train.validation import DOF, fixed_batches, policy_correlations


def _one_copy(policy, Q: torch.Tensor, image: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``(B, N, 6)``: ``policy``'s reading of the pair as two cameras turned by ``Q`` see it."""
    return policy.turned_readings(image, goal, Q[None])[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("data")
    ap.add_argument("--mode", default="arm", help="arm, gs+ or gs- (exdof.data.samples.SampleConfig)")
    ap.add_argument("--copies", type=int, default=15)
    ap.add_argument("--pairs", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    policy = load(args.run, expect="policy").eval()
    cfg = SampleConfig(horizon=policy.config.horizon, stride=SampleConfig.stride, mode=args.mode)
    windows = Windows(args.data, horizon=cfg.horizon, stride=cfg.stride)
    batches = fixed_batches(windows, cfg, windows.camera, 32, args.pairs, args.seed)
    turns = ensemble_turns(args.copies, front_down=False)
    print("| copy | front axis z | " + " | ".join(f"corr {d}" for d in DOF) + " | median translation error cm |")
    print("|---:|---:|" + "---:|" * (len(DOF) + 1))
    for k, Q in enumerate(torch.cat([torch.eye(3, dtype=turns.dtype)[None], turns])):
        reader = policy if k == 0 else partial(_one_copy, policy, Q)  # copy 0: the pair as it is
        with torch.no_grad():
            res = policy_correlations(reader, batches)  # the same pairs for every copy
        err = 100 * np.median(np.linalg.norm(res["pred"][:, :3] - res["truth"][:, :3], axis=1))
        corr = " | ".join(f"{res['corr'][d]:.2f}" for d in DOF)
        print(f"| {k} | {float(Q[2, 0]):+.2f} | {corr} | {err:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
