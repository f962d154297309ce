"""How well a policy reads translations in open loop, and what hides them.

    python scripts/translation_reading.py RUN DATA [--mode arm] [--pairs 1024] [--seed 0]

Wheeled data expanded by VCR moves the camera in every direction of its *own* frame, but only
horizontally in the *world* (a wheeled robot never rises). An arm rises. If a policy's weak
translation reading on the arm's views were that gap, it would read the horizontal part of the
arm's motion well and the vertical part poorly. This script tells: it draws goal pairs from
DATA as ``exdof eval open-loop`` does (the same windows and goal draws for a seed), keeps those
with every |rotation| < 0.8 rad and 3 cm < |translation| < 40 cm, and reports, for the policy's
a(i) against the recorded a(i):

- the world-vertical share of the true translations' energy;
- corr / slope of the vertical component, and of each camera-frame axis of the horizontal part;
- the median cosine between the predicted and the true translation, whole and horizontal;
- the same policy on the same pairs with the goal virtually rotated back by the *true* relative
  rotation (an oracle: only the translation is left between the two views), and with the goal
  rotated back by the policy's own estimate (``PolicyConfig.derotate``, 1 and 2 more looks):
  corr / slope per axis and the median translation error. If the oracle reads translations
  well where the plain pairs do not, the rotation hides them.

The vertical is the world's z seen in the camera body frame at the pair's first frame
(``camera_pose[0]``, world from camera: its rotation's third row). Translations are in metres.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from exdof.data.samples import SampleConfig, Windows, augment, goal_pairs
from exdof.geometry import action_to_pose
from exdof.models import load
from exdof.models.policy import with_run_settings
from exdof.train.validation import step_generator


def pairs(run: str, data: str, mode: str, count: int, seed: int, batch: int = 32):
    """``(pred {variant: (n, 6)}, truth (n, 6), up (n, 3))``: the policy's a(i) per variant (as
    is, ``oracle``, ``derotate 1``, ``derotate 2``), the recorded a(i), and the world's up
    direction in the camera body frame at the pair's first frame."""
    model = load(run).eval()
    looks = {k: with_run_settings(model, k).eval() for k in (1, 2)}
    windows = Windows(data, horizon=model.config.horizon, stride=1)
    config = SampleConfig(horizon=model.config.horizon, stride=1, mode=mode)
    rng = np.random.default_rng([seed, 99])  # the draws of train.validation.fixed_batches
    idx = rng.choice(len(windows), size=min(len(windows), count), replace=False)
    preds, truths, ups = {"as is": [], "oracle": [], "derotate 1": [], "derotate 2": []}, [], []
    with torch.no_grad():
        for b in range(0, len(idx), batch):
            items = torch.utils.data.default_collate([windows[int(k)] for k in idx[b : b + batch]])
            gen = step_generator(seed, b, salt=7)
            sample = augment(items, config, None, gen, camera=windows.camera)
            I0, IG, i, *_ = goal_pairs(sample, gen)
            ar = torch.arange(I0.shape[0])
            truth = sample["actions"][ar, i - 1]
            R = action_to_pose(truth.double())[:, :3, :3]  # the goal camera in the current one
            none = torch.zeros(IG.shape[0], *IG.shape[2:], dtype=torch.bool)
            oracle, _ = model.derotated_goal(IG, none, R)
            preds["as is"].append(model(I0, IG)[ar, i - 1])
            preds["oracle"].append(model(I0, oracle)[ar, i - 1])
            for k, m in looks.items():
                preds[f"derotate {k}"].append(m(I0, IG)[ar, i - 1])
            truths.append(truth)
            # world z in the (rotated) camera frame: R_wc^T e_z, then the sample's virtual rotation
            up = items["camera_pose"][:, 0, 2, :3].double()
            ups.append(torch.einsum("bji,bj->bi", sample["rotation"].double().cpu(), up))
    pred = {k: torch.cat(v).double().numpy() for k, v in preds.items()}
    return pred, torch.cat(truths).double().numpy(), torch.cat(ups).numpy()


def _fit(p: np.ndarray, t: np.ndarray) -> str:
    return f"corr {np.corrcoef(p, t)[0, 1]:.2f} slope {np.polyfit(t, p, 1)[0]:.2f}"


def _cos(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    return (p * t).sum(1) / np.linalg.norm(p, axis=1).clip(1e-9) / np.linalg.norm(t, axis=1).clip(1e-9)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("data")
    ap.add_argument("--mode", default="arm", choices=("arm", "gs+", "gs-"))
    ap.add_argument("--pairs", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    preds, truth, up = pairs(args.run, args.data, args.mode, args.pairs, args.seed)
    dist = np.linalg.norm(truth[:, :3], axis=1)
    keep = (np.abs(truth[:, 3:]).max(1) < 0.8) & (dist > 0.03) & (dist < 0.4)
    p, t, g = preds["as is"][keep, :3], truth[keep, :3], up[keep]
    g = g / np.linalg.norm(g, axis=1, keepdims=True)
    tv, pv = (t * g).sum(1), (p * g).sum(1)
    th, ph = t - tv[:, None] * g, p - pv[:, None] * g
    print(f"{args.run} on {args.data} ({args.mode}): {int(keep.sum())} of {len(truth)} pairs")
    print(f"  world-vertical share of |t|^2: {np.mean(tv**2) / np.mean((t**2).sum(1)):.2f}")
    print(f"  vertical: {_fit(pv, tv)}")
    for k, name in enumerate("xyz"):
        print(f"  horizontal part, camera {name}: {_fit(ph[:, k], th[:, k])}")
    big = np.linalg.norm(th, axis=1) > 0.05
    print(f"  median cos(pred, true) of the translation: {np.median(_cos(p, t)):.2f}")
    print(
        f"  median cos of the horizontal part (|t_h| > 5 cm, {int(big.sum())} pairs):"
        f" {np.median(_cos(ph, th)[big]):.2f}"
    )
    for name, pred in preds.items():
        q = pred[keep, :3]
        cells = ", ".join(f"{a} {_fit(q[:, k], t[:, k])}" for k, a in enumerate("xyz"))
        err = np.median(np.linalg.norm(q - t, axis=1)) * 100
        print(f"  {name}: {cells}; median error {err:.1f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
