"""Validation helpers shared by training (:mod:`exdof.train.run`) and evaluation
(:mod:`exdof.eval.offline`): fixed validation batches, the VUNet's per-step loss and its
geometric baselines, and the policies' per-DoF correlations.

Deterministic: every random draw comes from a generator seeded by ``(seed, step, rank, salt)``
(:func:`step_generator`), so the same windows and augmentations are drawn at every evaluation.
No I/O: the figures of these results are in :mod:`exdof.viz`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from exdof.data.samples import SampleConfig, augment, goal_pairs
from exdof.models.losses import image_loss

__all__ = ["DOF", "evaluate_vunet", "fixed_batches", "policy_correlations", "step_generator", "vunet_baselines"]

#: The names of an action's DoF, in the order of its components (:mod:`exdof.geometry.se3`).
DOF = ("x", "y", "z", "roll", "pitch", "yaw")


def step_generator(seed: int, step: int, rank: int = 0, salt: int = 0) -> torch.Generator:
    """The CPU generator of the random draws (augmentation, goal indices) of training step
    ``step`` on ``rank`` (``salt`` separates other uses): a function of its arguments only."""
    return torch.Generator().manual_seed(int(np.random.default_rng([seed, step, rank, salt]).integers(2**62)))


def fixed_batches(
    ds, sample_config: SampleConfig, camera, batch: int, count: int, seed: int, salts=(99, 7), device=None
) -> list[tuple[dict, torch.Generator]]:
    """``count`` windows of ``ds`` drawn once from ``seed`` (and ``salts``: the window draw, the
    augmentation draws), augmented in batches: the same windows and draws at every evaluation.
    Returns ``(sample, generator)`` pairs; the generator continues the batch's draws (goal pairs)."""
    rng = np.random.default_rng([seed, salts[0]])
    idx = rng.choice(len(ds), size=min(len(ds), count), replace=False)
    out = []
    for b in range(0, len(idx), batch):
        items = torch.utils.data.default_collate([ds[int(k)] for k in idx[b : b + batch]])
        gen = step_generator(seed, b, salt=salts[1])
        out.append((augment(items, sample_config, None, gen, device=device, camera=camera), gen))
    return out


@torch.no_grad()
def evaluate_vunet(model: nn.Module, batches) -> np.ndarray:
    """Mean J_v per step ``(N,)`` of ``model`` over augmented batches."""
    total, count = None, 0
    for sample, _ in batches:
        images = sample["images"]
        pred = model(images[:, 0], sample["actions"])
        _, per_step = image_loss(pred, images[:, 1:], sample["mask"][:, 1:])
        total = per_step if total is None else total + per_step
        count += 1
    return (total / max(count, 1)).cpu().numpy()


@torch.no_grad()
def vunet_baselines(camera, batches) -> dict[str, np.ndarray]:
    """J_v per step of copying I(0) and of the exact rotation-only VCR of I(0) by each step's
    rotation (geometry without depth)."""
    from exdof.geometry import action_to_pose

    copy, rot, count = None, None, 0
    for sample, _ in batches:
        images, actions, mask = sample["images"], sample["actions"], sample["mask"][:, 1:]
        B, N = actions.shape[:2]
        I0 = images[:, 0]
        _, c = image_loss(I0[:, None].expand(B, N, *I0.shape[1:]), images[:, 1:], mask)
        R = action_to_pose(actions.double())[..., :3, :3].float().reshape(B * N, 3, 3)
        r_img = camera.rotate(I0.repeat_interleave(N, 0), R).view(B, N, *I0.shape[1:])
        _, r = image_loss(r_img, images[:, 1:], mask)
        copy = c if copy is None else copy + c
        rot = r if rot is None else rot + r
        count += 1
    return {"copy": (copy / count).cpu().numpy(), "rotation_only": (rot / count).cpu().numpy()}


@torch.no_grad()
def policy_correlations(model: Callable[[Tensor, Tensor], Tensor], batches) -> dict[str, Any]:
    """Per-DoF Pearson correlation of the policy's action at the goal's step with the goal's true
    relative pose: a(i) against the truth a(i) for the goal I(i), and those actions and truths.

    The same target for every recipe: EnvNet's absolute outputs all aim at the goal (so a(i) is
    a(1)); its per-step increments reach the goal at a(i), which the data's own motion bounds;
    IL's a(i) is trained to the recorded a(i). (The first action alone, a bounded step, is the
    wrong target for the last two.)

    Returns ``{"corr": {name: r} (in the order of DOF), "pred": (n, 6), "truth": (n, 6)}``
    (m, rad). The batches' generators are left as they were (the pairs are drawn from copies), so
    every call on the same batches reads the same pairs."""
    preds, truths = [], []
    for sample, gen in batches:
        draw = torch.Generator(device=gen.device)
        draw.set_state(gen.get_state())
        I0, IG, i, *_ = goal_pairs(sample, draw)
        ar = torch.arange(I0.shape[0])
        preds.append(model(I0, IG)[ar, i - 1].cpu())
        truths.append(sample["actions"][ar, i - 1].cpu())
    p, t = torch.cat(preds).numpy(), torch.cat(truths).numpy()
    corr = {}
    for k, name in enumerate(DOF):
        sp, st = p[:, k].std(), t[:, k].std()
        corr[name] = float(np.corrcoef(p[:, k], t[:, k])[0, 1]) if sp > 1e-9 and st > 1e-9 else 0.0
    return {"corr": corr, "pred": p, "truth": t}
