"""Open-loop transfer check: how well a policy reads recorded motion of another robot or world.

Closed-loop trials (:mod:`exdof.eval.runner`) say whether a controller reaches its goals, not
why it misses. This check feeds a policy (EnvNet, ObjNet, IL) goal pairs ``(I(0), I(i))`` from
any dataset, e.g. the target robot's own recordings, and compares its action at the goal's
step, a(i) (for a policy with absolute outputs, which all aim at the goal, its first action;
see :func:`exdof.train.validation.policy_correlations`), with the recorded relative pose of
the goal per DoF:

- ``corr``: Pearson correlation (does it read the direction of the motion?);
- ``slope``: least-squares slope of prediction on truth (1: the right scale; < 1 it
  under-reads the motion, > 1 it over-reads it; a controller gain cannot fix a low ``corr``);
- ``rmse``: root-mean-square error, in the DoF's unit (m or rad).

A policy trained on wheeled-robot data that scores well on the wheeled validation set and poorly
on the arm's recordings has a transfer gap (scenes or motions unlike its training data), not
a training failure. Pairs are drawn as in training (:func:`exdof.data.samples.goal_pairs`,
moving goals only) from windows of the policy's horizon; ``max_angle`` and ``max_distance``
keep only the pairs whose true relative pose is within reach of the policy's training range.

With a VUNet run and ``refine_iters``, each such action is also refined by gradient descent on
``J_i`` through the frozen VUNet (:func:`exdof.control.refine`, as the controllers'
``refine_iters`` setting does) and scored the same way (``OpenLoop.refined``): what the
predictor adds to the policy's reading.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exdof.control.controllers import REFINE_LR, REFINE_RADIUS
from exdof.errors import CheckpointError, ConfigError, DatasetError, EvalError, ShapeError
from exdof.train.validation import DOF

__all__ = ["DOF", "OpenLoop", "PureRotation", "open_loop", "pure_rotation", "rotation_metrics", "transfer_metrics"]


@dataclass
class OpenLoop:
    """One policy on one dataset.

    Attributes:
        metrics: per DoF name, ``{"corr", "slope", "rmse", "std_truth", "std_pred"}``.
        pred, truth: ``(n, 6)`` the actions at the goals' steps and true relative poses ``(x, y, z, roll, pitch,
            yaw)`` of the goal in the camera body frame at step 0 (m, rad), after the filter.
        drawn: pairs drawn before the filter.
    """

    metrics: dict[str, dict[str, float]]
    pred: np.ndarray
    truth: np.ndarray
    drawn: int
    refined: OpenLoop | None = None

    def to_json(self) -> dict:
        doc = {"metrics": self.metrics, "pairs": len(self.truth), "drawn": int(self.drawn)}
        if self.refined is not None:
            doc["refined"] = self.refined.to_json()
        return doc


def transfer_metrics(pred: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float]]:
    """Per-DoF ``corr``, ``slope`` (least squares of ``pred`` on ``truth``), ``rmse`` and the
    standard deviations of ``pred, truth (n, 6)``; corr and slope are 0 for a constant column."""
    pred, truth = np.asarray(pred, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if pred.shape != truth.shape or pred.ndim != 2 or pred.shape[1] != 6:
        raise ShapeError(f"pred and truth must both be (n, 6), got {pred.shape} and {truth.shape}")
    out = {}
    for k, name in enumerate(DOF):
        p, t = pred[:, k], truth[:, k]
        out[name] = {
            **_fit(p, t),
            "rmse": float(np.sqrt(np.mean((p - t) ** 2))) if len(t) else float("nan"),
            "std_truth": float(t.std()),
            "std_pred": float(p.std()),
        }
    return out


def _fit(p: np.ndarray, t: np.ndarray) -> dict[str, float]:
    """``{"corr", "slope"}`` of ``p`` on ``t`` ``(n,)``: Pearson correlation and least-squares
    slope, 0 where a column is constant."""
    sp, st = float(p.std()), float(t.std())
    tc = t - t.mean()
    return {
        "corr": float(np.corrcoef(p, t)[0, 1]) if len(t) > 1 and sp > 1e-12 and st > 1e-12 else 0.0,
        "slope": float(tc @ (p - p.mean()) / (tc @ tc)) if st > 1e-12 else 0.0,
    }


def _policy(run: Path, device: str, derotate: int | None, ensemble: int | None = None):
    """The policy of ``run`` in eval mode, with ``derotate`` looks and an ``ensemble`` of turned
    copies (``None``: as trained); a :class:`CheckpointError` for a run of another model."""
    from exdof.models import Policy, load
    from exdof.models.policy import with_run_settings

    model = load(run, device=device).eval()
    if not isinstance(model, Policy):
        raise CheckpointError(f"{run} is not a policy run (EnvNet, ObjNet or IL): got {type(model).__name__}")
    return with_run_settings(model, derotate, ensemble=ensemble).eval()


def _check_size(data, run, windows, model) -> None:
    if windows.camera.size != model.config.size:
        raise DatasetError(f"{data} has {windows.camera.size} px per lens; the policy {run} takes {model.config.size}")


def open_loop(
    run: str | Path,
    data: str | Path,
    *,
    mode: str = "arm",
    pairs: int = 1024,
    batch: int = 32,
    stride: int | None = None,
    max_angle: float | None = None,
    max_distance: float | None = None,
    seed: int = 0,
    device: str = "cpu",
    vunet: str | Path | None = None,
    refine_iters: int = 0,
    refine_lr: float = REFINE_LR,
    refine_radius: tuple[float, float] = REFINE_RADIUS,
    derotate: int | None = None,
    ensemble: int | None = None,
) -> OpenLoop:
    """Feed the policy of ``run`` (a run or checkpoint folder) goal pairs from ``data``.

    Args:
        mode: the sampling mode of the pairs (:class:`~exdof.data.samples.SampleConfig`):
            ``arm`` (the recorded 6-DoF motion as it is; use it for arm recordings), or
            ``gs+``/``gs-`` (wheeled data, with or without the virtual rotations of training).
        pairs: goal pairs to draw, one per window (at most the dataset's windows).
        stride: frames between steps (default: the run's, else 1).
        max_angle: keep pairs whose true |roll|, |pitch|, |yaw| are all below this (rad).
        max_distance: keep pairs whose true translation is shorter than this (m).
        vunet, refine_iters, refine_lr, refine_radius: refine each action through this
            VUNet run (``OpenLoop.refined``); the cost is the controllers' ``J_i`` (masked L1
            plus pooled terms 2..H/2, masks of the goal pairs).
        derotate, ensemble: the policy's de-rotated looks and turned copies (``None``: as
            trained; :class:`~exdof.models.PolicyConfig`).
    """
    from exdof.data.samples import SampleConfig, Windows
    from exdof.models import load
    from exdof.train.configs import run_config
    from exdof.train.validation import fixed_batches, policy_correlations

    if pairs < 2:
        raise ConfigError(f"pairs must be >= 2, got {pairs}")
    run = Path(run)
    model = _policy(run, device, derotate, ensemble)
    cfg_path = run / "config.json"
    if stride is None:
        stride = run_config(run).sample.stride if cfg_path.exists() else SampleConfig.stride
    windows = Windows(data, horizon=model.config.horizon, stride=stride)
    _check_size(data, run, windows, model)
    if len(windows) == 0:
        raise DatasetError(f"{data} has no window of {model.config.horizon + 1} frames at stride {stride}")
    sample_config = SampleConfig(horizon=model.config.horizon, stride=stride, mode=mode)
    batches = fixed_batches(windows, sample_config, windows.camera, batch, pairs, seed, device=device)
    states = [gen.get_state() for _, gen in batches]  # the goal draws, replayed for the refinement
    res = policy_correlations(model, batches)
    pred, truth = res["pred"], res["truth"]
    refined = None
    if refine_iters:
        if vunet is None:
            raise ConfigError(f"refine_iters={refine_iters} needs a VUNet run (vunet=...)")
        net = load(vunet, expect="vunet", device=device).eval()
        refined = _refined(net, pred, batches, states, model.config.size, refine_iters, refine_lr, refine_radius)
    keep = np.ones(len(truth), dtype=bool)
    if max_angle is not None:
        keep &= np.abs(truth[:, 3:]).max(axis=1) < max_angle
    if max_distance is not None:
        keep &= np.linalg.norm(truth[:, :3], axis=1) < max_distance
    if keep.sum() < 2:
        raise EvalError(
            f"only {int(keep.sum())} of {len(truth)} pairs are within max_angle/max_distance "
            f"({max_angle}, {max_distance}): loosen them or draw more pairs"
        )
    out = OpenLoop(transfer_metrics(pred[keep], truth[keep]), pred[keep], truth[keep], len(truth))
    if refined is not None:
        r = refined[keep]
        out.refined = OpenLoop(transfer_metrics(r, truth[keep]), r, truth[keep], len(truth))
    return out


def _refined(vunet, pred: np.ndarray, batches, states, size: int, iters: int, lr: float, radius) -> np.ndarray:
    """The actions ``pred`` ``(n, 6)`` (in the order of ``batches``' pairs) refined
    through ``vunet`` against each pair's goal; ``states``: each batch generator's state before
    its goal pairs were drawn."""
    import torch

    from exdof.control import refine
    from exdof.data.samples import goal_pairs
    from exdof.models.losses import masked_l1, policy_pool_scales, pooled_l1
    from exdof.models.vunet import DepthVUNet

    if not isinstance(vunet, DepthVUNet):
        raise CheckpointError(f"refinement needs a depth VUNet (arch 'depth'), got a {type(vunet).__name__}")
    if vunet.config.size != size:
        raise CheckpointError(
            f"the VUNet takes {vunet.config.size} px per lens, the policy {size}: pass a VUNet of the same size"
        )
    vunet.requires_grad_(False)
    scales = policy_pool_scales(size)
    out, k = [], 0
    for (sample, _), state in zip(batches, states, strict=True):
        g = torch.Generator()
        g.set_state(state)
        I0, IG, _, mask, *_ = goal_pairs(sample, g)
        B = I0.shape[0]
        with torch.no_grad():
            rho = vunet.inverse_depth(I0)

        def cost(a, I0=I0, IG=IG, mask=mask, rho=rho):
            p = vunet.render(I0, rho, a)
            return (masked_l1(p, IG[:, None], mask[:, None]) + pooled_l1(p, IG[:, None], mask[:, None], scales))[:, 0]

        start = torch.as_tensor(pred[k : k + B], dtype=torch.float32, device=I0.device)
        best, _ = refine(cost, start, iters, lr, radius)
        out.append(best.cpu().numpy())
        k += B
    return np.concatenate(out)


@dataclass
class PureRotation:
    """A policy's reading of pure rotations (:func:`pure_rotation`).

    Attributes:
        metrics: per body axis ``"x"``, ``"y"``, ``"z"``: ``{"corr", "slope"}`` of the read
            rotation vector's component on the true one (slope 1: the right angle).
        angle_ratio: the median of |read rotation| / |true rotation|.
        phantom_translation: the median translation read (m) where the truth is none.
        pred, truth: ``(n, 3)`` read and true rotation vectors (axis times angle, rad, in the
            camera body frame); ``translation`` ``(n, 3)``: the read translations (m).
    """

    metrics: dict[str, dict[str, float]]
    angle_ratio: float
    phantom_translation: float
    pred: np.ndarray
    truth: np.ndarray
    translation: np.ndarray

    def to_json(self) -> dict:
        return {
            "metrics": self.metrics,
            "angle_ratio": self.angle_ratio,
            "phantom_translation": self.phantom_translation,
            "views": len(self.truth),
        }


def pure_rotation(
    run: str | Path,
    data: str | Path,
    *,
    max_angle: float = 0.6,
    views: int = 256,
    batch: int = 32,
    seed: int = 0,
    derotate: int | None = None,
    ensemble: int | None = None,
    device: str = "cpu",
) -> PureRotation:
    """Feed the policy of ``run`` goals that are its current view (frames of ``data``) rotated
    by VCR: a uniform axis and an angle uniform in [0, ``max_angle``] rad, so the true motion is
    that rotation and no translation, with no parallax to read. It tells a policy that cannot
    read rotations on these views from one that takes part of a rotation for a translation (a
    wheeled robot's motions always couple the two), in a minute, before any closed loop.
    Scored on a(N), the whole motion; ``derotate``, ``ensemble``: its looks and turned copies at
    run time (``None``: as trained)."""
    import torch

    from exdof.data.samples import SampleConfig, Windows, goal_pairs, uniform_rotvecs
    from exdof.geometry import axis_angle_to_matrix, matrix_to_axis_angle, rpy_to_matrix
    from exdof.train.validation import fixed_batches

    if not 0 < max_angle <= np.pi:
        raise ConfigError(f"max_angle must be in (0, pi] rad, got {max_angle}")
    model = _policy(Path(run), device, derotate, ensemble)
    windows = Windows(data, horizon=model.config.horizon, stride=1)
    _check_size(data, run, windows, model)
    config = SampleConfig(horizon=model.config.horizon, mode="arm")
    gen = torch.Generator().manual_seed(seed)
    pred, truth, trans = [], [], []
    with torch.no_grad():
        for sample, g in fixed_batches(windows, config, windows.camera, batch, views, seed, device=device):
            current = goal_pairs(sample, g).current
            w = uniform_rotvecs(current.shape[0], max_angle, gen)
            goal = windows.camera.rotate(current, axis_angle_to_matrix(w).to(current))
            a = model(current, goal)[:, -1].double().cpu()
            pred.append(matrix_to_axis_angle(rpy_to_matrix(a[:, 3:])))
            truth.append(w)
            trans.append(a[:, :3])
    return rotation_metrics(*(torch.cat(x).numpy() for x in (pred, truth, trans)))


def rotation_metrics(pred: np.ndarray, truth: np.ndarray, translation: np.ndarray) -> PureRotation:
    """The scores of read rotation vectors ``pred`` against true ones ``truth`` ``(n, 3)`` (rad)
    and of the translations read with them ``(n, 3)`` (m), where the truth is none."""
    pred, truth, translation = (np.asarray(x, dtype=np.float64) for x in (pred, truth, translation))
    if not pred.shape == truth.shape == translation.shape or pred.ndim != 2 or pred.shape[1] != 3:
        raise ShapeError(
            f"pred, truth and translation must be (n, 3), got {pred.shape}, {truth.shape}, {translation.shape}"
        )
    metrics = {name: _fit(pred[:, k], truth[:, k]) for k, name in enumerate("xyz")}
    ratio = np.linalg.norm(pred, axis=1) / np.maximum(np.linalg.norm(truth, axis=1), 1e-9)
    phantom = float(np.median(np.linalg.norm(translation, axis=1)))
    return PureRotation(metrics, float(np.median(ratio)), phantom, pred, truth, translation)
