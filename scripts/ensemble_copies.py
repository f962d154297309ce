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

import numpy as np
import torch
from torch import nn

from exdof.data.samples import SampleConfig, Windows
from exdof.geometry import action_to_pose, make_pose, pose_to_action, random_rotation
from exdof.models import load
from exdof.models.policy import ENSEMBLE_SEED
from exdof.train.validation import DOF, fixed_batches, policy_correlations


class OneCopy(nn.Module):
    """``policy`` reading the pair as two cameras turned by ``Q`` ``(3, 3)`` see it, read back
    into the cameras' frames: ``(B, N, 6)``, as one copy of :meth:`Policy._ensemble`."""

    def __init__(self, policy: nn.Module, Q: torch.Tensor) -> None:
        super().__init__()
        self.policy, self.Q = policy, Q.double()

    def forward(self, image: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        cam, B = self.policy.camera, image.shape[0]
        warp = cam.rotation_warp(self.Q.float().expand(B, 3, 3), device=image.device)
        shown = self.policy.self_region.expand(B, -1, -1)
        moved = cam.warp(shown[:, None].float(), warp)[:, 0] > 0  # the self-view, rotated with the view
        read = self.policy(cam.warp(image, warp), cam.warp(goal, warp), moved, moved)
        Q4 = make_pose(self.Q, self.Q.new_zeros(3))
        return pose_to_action(Q4 @ action_to_pose(read.double()) @ Q4.T).float()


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
    g = torch.Generator().manual_seed(ENSEMBLE_SEED)
    turns = [torch.eye(3, dtype=torch.float64)]
    turns += [random_rotation(generator=g, dtype=torch.float64) for _ in range(args.copies)]
    print("| copy | front axis z | " + " | ".join(f"corr {d}" for d in DOF) + " | median translation error cm |")
    print("|---:|---:|" + "---:|" * (len(DOF) + 1))
    for k, Q in enumerate(turns):
        with torch.no_grad():
            res = policy_correlations(OneCopy(policy, Q), batches)
        err = 100 * np.median(np.linalg.norm(res["pred"][:, :3] - res["truth"][:, :3], axis=1))
        corr = " | ".join(f"{res['corr'][d]:.2f}" for d in DOF)
        print(f"| {k} | {float(Q[2, 0]):+.2f} | {corr} | {err:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
