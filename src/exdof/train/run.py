"""The training loop for VUNet-6DoF, EnvNet, ObjNet and the IL policy.

``train(config)`` runs (or resumes) one run into ``config.out``::

    RUN/
      config.json        the resolved TrainConfig, world size, provenance (git revision, versions)
                         of the first segment, and ``resumed``: each later segment's
      latest.json        {"checkpoint": "checkpoints/step_0001000", "step": 1000}
      checkpoints/step_*/ weights, optimizer and RNG state (exdof.models.io)
      metrics.csv        step, split, metric, value (train every log_every steps, val at val_every)
      metrics.json       the last validation metrics (and the baselines, for a VUNet)
      val/step_*.png     validation figures: predictions against truth, or actions against truth
      tb/                TensorBoard event files

Reproducible and resumable: the model is initialised from the seed, the windows of step s are a
deterministic function of (seed, s) and so is every random draw of the augmentation (rotations,
goal indices). A killed run resumed from its last checkpoint therefore continues exactly as if
it had not stopped. Multi-GPU / multi-node: launched by ``torchrun``, each rank takes its slice of
every global batch, gradients are averaged by DDP (``nccl`` on CUDA, ``gloo`` on CPU), and rank 0
writes everything.

The validation helpers (fixed batches, per-step J_v, the policies' correlations) are shared with
evaluation in :mod:`exdof.train.validation`; the validation figures are drawn by :mod:`exdof.viz`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from exdof.data.samples import Windows, augment, goal_pairs, roi_mask, rotate_goals, swap_scene
from exdof.data.store import camera_meta
from exdof.errors import ConfigError, ExdofError, TrainError
from exdof.models import Policy, make_vunet
from exdof.models.io import checkpoint_dir, load, load_optimizer, load_weights, read_model_json, save_checkpoint
from exdof.models.losses import action_regulariser, image_loss
from exdof.models.masks import encode_mask, read_mask_file
from exdof.train.configs import STEP_BOUND_MARGIN, TrainConfig, autocast_dtype, lr_at, run_config
from exdof.train.validation import (
    evaluate_vunet,
    fixed_batches,
    policy_correlations,
    step_generator,
    vunet_baselines,
)

__all__ = [
    "StepBatches",
    "TrainError",
    "build_model",
    "goal_limit",
    "make_optimizer",
    "policy_extras",
    "precision_context",
    "step_loss",
    "train",
    "validate",
]


# ----------------------------------------------------------------------------- data
class StepBatches(torch.utils.data.Sampler):
    """Indices of the global batches of steps ``start, start + 1, ...`` (this rank's slice).

    Epoch ``e`` is a permutation drawn from ``seed + e``; step ``s`` takes the next ``batch``
    indices (wrapping into the next epoch), so the samples of any step depend only on
    ``(seed, s)``: the basis of exact resumption.
    """

    def __init__(self, n: int, batch: int, seed: int, start: int, stop: int, rank: int = 0, world: int = 1) -> None:
        if batch % world:
            raise TrainError(f"the global batch {batch} does not split over {world} ranks")
        self.n, self.batch, self.seed, self.start, self.stop = n, batch, seed, start, stop
        self.rank, self.world = rank, world
        self._last: tuple[int, np.ndarray] | None = None

    def _perm(self, epoch: int) -> np.ndarray:
        if self._last is None or self._last[0] != epoch:  # one permutation per epoch, not per step
            self._last = (epoch, np.random.default_rng([self.seed, epoch]).permutation(self.n))
        return self._last[1]

    def indices(self, step: int) -> list[int]:
        first = step * self.batch
        out: list[int] = []
        while len(out) < self.batch:
            epoch, off = divmod(first + len(out), self.n)
            perm = self._perm(epoch)
            out.extend(perm[off : off + self.batch - len(out)].tolist())
        per = self.batch // self.world
        return out[self.rank * per : (self.rank + 1) * per]

    def __iter__(self):
        for s in range(self.start, self.stop):
            yield self.indices(s)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)


def _windows(dirs: tuple[str, ...], config: TrainConfig, split: str | None) -> torch.utils.data.Dataset:
    parts = []
    for d in dirs:
        try:
            w = Windows(
                d,
                horizon=config.sample.horizon,
                stride=config.sample.stride,
                split=split,
                val_fraction=config.val_fraction,
            )
        except ExdofError as exc:
            raise TrainError(str(exc)) from exc
        if w.camera.size != config.net.size:
            raise TrainError(
                f"{d} has {w.camera.size} px per lens, this run expects {config.net.size} "
                f"(collect or import at {config.net.size} px, or pass --size {w.camera.size})"
            )
        if parts and w.camera != parts[0].camera:
            raise TrainError(f"{d} has another camera model than {dirs[0]}: train on one camera model per run")
        if config.sample.mode in ("gs-", "gs+") and w.T_c is None:
            raise TrainError(f"{d} has no camera mount T_c (not wheeled data): use --mode arm")
        parts.append(w)
    return parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)


def _camera_of(ds) -> Any:
    return (ds.datasets[0] if isinstance(ds, torch.utils.data.ConcatDataset) else ds).camera


# ----------------------------------------------------------------------------- models
def build_model(
    config: TrainConfig, camera, step_bound: tuple[float, float] | None = None, self_mask: str | None = None
) -> nn.Module:
    """The untrained model of ``config`` (seeded by the caller); ``step_bound`` and
    ``self_mask``: see :meth:`TrainConfig.model_config` (:func:`policy_extras` resolves them)."""
    net = config.model_config(camera_meta(camera), step_bound=step_bound, self_mask=self_mask)
    return make_vunet(net) if config.model == "vunet" else Policy(net)


def policy_extras(config: TrainConfig, train_ds) -> tuple[tuple[float, float] | None, str | None, dict[str, Any]]:
    """What a policy run resolves from its data and files: the per-step bound of
    ``net.step_bound = "auto"`` (from ``train_ds``'s per-step motion), the encoded self-view
    mask of ``sample.self_mask_file`` at the run's size, and a record of both for
    ``config.json`` (``{}`` for a VUNet run)."""
    if config.model == "vunet":
        return None, None, {}
    record: dict[str, Any] = {}
    bound = None
    parts = train_ds.datasets if isinstance(train_ds, torch.utils.data.ConcatDataset) else [train_ds]
    if config.net.step_bound is not None:
        motion = [w.step_motion(0.99) for w in parts]
        t99, r99 = max(m[0] for m in motion), max(m[1] for m in motion)
        record["data_step_motion_p99"] = {"translation_m": t99, "rotation_rad": r99}
        if config.net.step_bound == "auto":
            bound = (STEP_BOUND_MARGIN * t99, STEP_BOUND_MARGIN * r99)
            record["step_bound"] = list(bound)
    mask = None
    if config.sample.self_mask_file:
        m = read_mask_file(config.sample.self_mask_file, config.net.size)
        mask = encode_mask(m)
        record["self_mask"] = {"file": str(config.sample.self_mask_file), "fraction": float(m.mean())}
    return bound, mask, record


def _frozen_vunet(config: TrainConfig, device, checkpoint: Path) -> nn.Module:
    vunet = load(checkpoint, expect="vunet", device=device)
    if vunet.image_size != config.net.size:
        raise TrainError(f"the VUNet {config.vunet} works at {vunet.image_size} px, this run at {config.net.size}")
    if vunet.config.arch == "flow" and vunet.config.horizon != config.sample.horizon:
        raise TrainError(
            f"the flow VUNet {config.vunet} predicts {vunet.config.horizon} steps, not {config.sample.horizon}"
        )
    for p in vunet.parameters():
        p.requires_grad_(False)
    return vunet


# ----------------------------------------------------------------------------- losses
def goal_limit(config: TrainConfig, step: int | None) -> int | None:
    """The farthest goal index at ``step``: ``goal_max_index`` and the curriculum's (``None``:
    all of 1..N)."""
    top = config.sample.goal_max_index
    if step is None or config.sample.goal_curriculum <= 0 or step >= config.sample.goal_curriculum:
        return top
    cur = 1 + (config.sample.horizon - 1) * step // config.sample.goal_curriculum
    return cur if top is None else min(cur, top)


def make_optimizer(config: TrainConfig, model: nn.Module) -> torch.optim.Adam:
    """Adam over ``model``'s parameters. Not the fused form: with channels-last parameters and
    moments restored from a checkpoint (stored contiguous) it did not resume to identical
    weights, and it saved little here (one Adam step is ~4% of a CPU step)."""
    return torch.optim.Adam(model.parameters(), lr=config.optim.lr)


def precision_context(config: TrainConfig, device: torch.device):
    """The autocast of ``config.optim.precision`` on ``device`` (a no-op context for float32):
    the networks' convolutions and linear layers in bf16; the models keep their geometry,
    rendering and outputs in float32 (see :class:`~exdof.models.DepthVUNet`)."""
    dtype = autocast_dtype(config.optim.precision, device)
    return torch.autocast(device.type, dtype=dtype, enabled=dtype is not None)


def step_loss(
    config: TrainConfig,
    model: nn.Module,
    vunet: nn.Module | None,
    sample: dict,
    gen: torch.Generator,
    step: int | None = None,
    camera: Any = None,
) -> tuple[Tensor, dict[str, float]]:
    """The loss of one augmented batch and its logged terms; ``camera``: the data's camera
    model, which the goals' extra rotation (``sample.goal_rotation``) needs."""
    scales = tuple(config.optim.pool_scales)
    if config.model == "vunet":
        images = sample["images"]
        pred = model(images[:, 0], sample["actions"])
        loss, per_step = image_loss(pred, images[:, 1:], sample["mask"][:, 1:], scales)
        return loss, {"loss": loss.item(), "J_v": float(per_step.mean())}
    pairs = goal_pairs(
        sample,
        gen,
        goal_limit(config, step),
        reverse=config.sample.reverse_goals,
        min_index=config.sample.goal_min_index,
    )
    if turn := config.sample.goal_rotation_at(step):
        if camera is None:
            raise TrainError("goal_rotation rotates the goal images: step_loss needs the data's camera")
        pairs = rotate_goals(pairs, camera, turn, gen)
    if config.sample.roi_swap:
        if camera is None:
            raise TrainError("roi_swap places the RoI in the goal images: step_loss needs the data's camera")
        pairs = swap_scene(pairs, roi_mask(camera, config.sample.roi), config.sample.roi_swap, gen)
    I0, IG, mask = pairs.current, pairs.goal, pairs.mask
    ar = torch.arange(I0.shape[0], device=I0.device)
    actions = model(I0, IG)
    turn = _turn_per_step(model)
    if config.model == "il":
        loss = (actions - pairs.sequence_targets(sample["actions"], turn)).pow(2).mean()  # a(min(j, i)) forward
        return loss, {"loss": loss.item(), "mse": loss.item()}
    if config.model == "objnet":
        mask = sample["roi"][ar, pairs.goal_index]
    mask = _without_self_view(model, mask)
    pred = vunet(I0, actions)
    J_i, _ = image_loss(pred, IG[:, None], mask[:, None], scales)
    J_r = action_regulariser(actions)
    loss = config.optim.k_i * J_i + config.optim.k_r * J_r
    logged = {"J_i": J_i.item(), "J_r": J_r.item()}
    if config.optim.k_a:
        J_a = (actions - pairs.sequence_targets(sample["actions"], turn)).abs().mean()
        loss = loss + config.optim.k_a * J_a
        logged["J_a"] = J_a.item()
    return loss, {"loss": loss.item(), **logged}


def _turn_per_step(model: nn.Module) -> float | None:
    """A bounded policy's largest turn per step (radians), over which the imitation targets
    spread a goal's extra rotation; ``None`` for absolute outputs."""
    bound = getattr(model, "module", model).config.step_bound  # DDP
    return None if bound is None else float(bound[1])


def _without_self_view(model: nn.Module, mask: Tensor) -> Tensor:
    """The loss mask ``(B, H, 2H)`` minus the policy's self-view (the target robot's pixels in
    its own camera: the policy never sees them, and J_i does not compare them)."""
    policy = getattr(model, "module", model)  # DDP
    return mask & ~policy.self_region


# ----------------------------------------------------------------------------- the run
def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


class _Metrics:
    """``metrics.csv`` (long format) and TensorBoard, written by rank 0 only."""

    def __init__(self, run: Path, resume_step: int, enabled: bool) -> None:
        self.enabled = enabled
        self.path = run / "metrics.csv"
        self.tb = None
        if not enabled:
            return
        rows = []
        if self.path.exists():  # keep what the resumed checkpoint had seen
            with self.path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        with self.path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["step", "split", "metric", "value"])
            w.writeheader()
            w.writerows(rows)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"), purge_step=resume_step + 1)
        except ImportError:  # tensorboard is a dependency; tolerate a trimmed install
            self.tb = None

    def log(self, step: int, split: str, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        with self.path.open("a", newline="") as f:
            w = csv.writer(f)
            for k, v in values.items():
                w.writerow([step, split, k, f"{v:.6g}"])
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(f"{split}/{k}", v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _check_resumable(run: Path, config: TrainConfig) -> None:
    """A run folder may only be resumed with the same config (except ``steps`` and logging)."""
    path = run / "config.json"
    if not path.exists():
        return
    # Either layout; a setting added after the run was made reads as its default there.
    recorded = run_config(run)
    old = recorded.flat()
    new = config.flat()
    free = {
        "steps",
        "lr_decay",
        "goal_rotation",
        "goal_rotation_start",
        "out",
        "workers",
        "val_every",
        "log_every",
        "keep",
        "checkpoint_every",
        "val_batches",
    }
    diff = sorted(k for k in new if k not in free and old[k] != new[k])
    if diff:
        changes = ", ".join(f"{k}: {old[k]!r} -> {new[k]!r}" for k in diff)
        raise TrainError(f"{run} holds a run with another configuration ({changes}); use a new --out folder")
    _check_same_schedule(run, recorded, config)


def _check_same_schedule(run: Path, old: TrainConfig, new: TrainConfig) -> None:
    """The settings that act from a step on (``steps`` and ``lr_decay``: the step sizes;
    ``goal_rotation`` and its start) may change on resumption only where the steps already
    taken keep theirs: a run that has begun to anneal, or to rotate its goals, is not continued
    on another schedule."""
    latest = run / "latest.json"
    done = int(json.loads(latest.read_text())["step"]) if latest.exists() else 0
    for what, at in (
        ("lr", lambda c, s: lr_at(c.optim, s)),
        ("goal_rotation", lambda c, s: c.sample.goal_rotation_at(s)),
    ):
        for step in range(done):
            if at(old, step) != at(new, step):
                raise TrainError(
                    f"{run} took step {step} with {what} {at(old, step):.3g}; the new settings would have taken "
                    f"it with {at(new, step):.3g}: start a new run from its weights (--init) instead"
                )


@dataclasses.dataclass
class _Session:
    """One segment of a run, set up and restored: what the loop trains with.

    ``model`` is the module trained and checkpointed; ``net`` runs the forward pass (``model``
    itself, or its DDP wrapper); ``start``: the step the segment starts at (0, or the restored
    checkpoint's); ``camera``: the data's camera model (its VCR augments every batch).
    """

    config: TrainConfig
    run: Path
    device: torch.device
    rank: int
    world: int
    train_ds: torch.utils.data.Dataset
    val_ds: torch.utils.data.Dataset
    camera: Any
    model: nn.Module
    net: nn.Module
    opt: torch.optim.Optimizer
    vunet: nn.Module | None
    start: int

    @property
    def lead(self) -> bool:
        """Rank 0: the process that writes the run folder."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def _device(device: str | torch.device | None, distributed: bool) -> torch.device:
    """The device of this rank (one GPU per rank on CUDA), with the process group started."""
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))  # one GPU per rank
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if distributed and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return device


def _datasets(config: TrainConfig) -> tuple[torch.utils.data.Dataset, torch.utils.data.Dataset, Any]:
    """The training and validation windows and their camera model: ``val_data`` if given, else
    the validation split of ``data``."""
    train_ds = _windows(tuple(config.data), config, None if config.val_data else "train")
    val_ds = (
        _windows(tuple(config.val_data), config, None)
        if config.val_data
        else _windows(tuple(config.data), config, "val")
    )
    return train_ds, val_ds, _camera_of(train_ds)


def _pinned_vunet(config: TrainConfig, device, camera, before: dict) -> tuple[Path | None, nn.Module | None]:
    """The frozen VUNet of an EnvNet or ObjNet run and its checkpoint (``None, None`` for the
    others). The checkpoint is pinned in config.json (``before``: the trained run's), so that a
    resumed policy run trains through the same predictor even if the VUNet run went on meanwhile."""
    if config.model not in ("envnet", "objnet"):
        return None, None
    ckpt = Path(before["vunet_checkpoint"]) if "vunet_checkpoint" in before else checkpoint_dir(config.vunet)
    vunet = _frozen_vunet(config, device, ckpt)
    if vunet.camera != camera:
        raise TrainError(f"the VUNet {config.vunet} was trained for another camera model than the data's")
    return ckpt, vunet


def _restore(config: TrainConfig, run: Path, model: nn.Module, opt: torch.optim.Optimizer, trained: bool) -> int:
    """Load the last checkpoint of a trained run (weights and optimizer), or ``config.init``'s
    weights into a fresh run (fine-tuning); returns the step to start at."""
    if trained:
        ckpt = checkpoint_dir(run)
        load_weights(model, ckpt / "model.safetensors")
        return int(load_optimizer(ckpt, opt)["step"])
    if config.init:  # a fresh run starting from another run's weights (fine-tuning)
        load_weights(model, checkpoint_dir(config.init) / "model.safetensors")
    return 0


def _check_same_model(run: Path, model: nn.Module) -> None:
    """A resumed run must rebuild the model its checkpoint holds: a self-view mask file or data
    that changed since (so another mask or ``"auto"`` step bound) is refused, not trained on."""
    saved = read_model_json(checkpoint_dir(run))["config"]
    now = model.config.to_dict()
    diff = sorted(k for k in now if k in saved and json.dumps(saved[k]) != json.dumps(now[k]))
    if diff:
        raise TrainError(
            f"{run}'s checkpoint holds a model with other {diff} than this config now resolves to "
            "(the self-view mask file or the data changed?); use a new --out folder"
        )


def _write_config(
    run: Path,
    config: TrainConfig,
    world: int,
    before: dict,
    start: int,
    vunet_ckpt: Path | None,
    device: torch.device,
    extras: dict | None = None,
) -> None:
    """``RUN/config.json``. ``provenance`` is the run's first segment's; each resume that trains
    appends its own (step it resumed from, revision, versions), so a run made across revisions
    says so."""
    from exdof.provenance import provenance

    now = provenance()
    resumed = list(before.get("resumed", []))
    if start and start < config.optim.steps:
        resumed.append({"step": start, **now})
    (run / "config.json").write_text(
        json.dumps(
            {
                "config": config.to_dict(),
                "world_size": world,
                "autocast": str(autocast_dtype(config.optim.precision, device) or "off").replace("torch.", ""),
                **({"resolved": extras} if extras else {}),
                "provenance": before.get("provenance") or now,
                **({"resumed": resumed} if resumed else {}),
                **({"vunet_checkpoint": str(vunet_ckpt.resolve())} if vunet_ckpt is not None else {}),
            },
            indent=2,
        )
    )


def _setup(config: TrainConfig, device: torch.device, rank: int, world: int) -> _Session:
    """Check, load the data, build the seeded model, restore what a killed segment left and write
    ``config.json`` (rank 0)."""
    run = Path(config.out)
    _check_resumable(run, config)  # every rank (it only reads), so none waits on a failed one
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
    train_ds, val_ds, camera = _datasets(config)
    step_bound, self_mask, extras = policy_extras(config, train_ds)
    torch.manual_seed(config.seed)
    model = build_model(config, camera, step_bound, self_mask).to(device)
    if config.optim.channels_last:
        model = model.to(memory_format=torch.channels_last)
    # A folder whose run was stopped before its first checkpoint holds a config.json but nothing
    # trained: that run starts afresh, with this segment's provenance and VUNet checkpoint.
    trained = (run / "latest.json").exists()
    before = json.loads((run / "config.json").read_text()) if trained else {}
    vunet_ckpt, vunet = _pinned_vunet(config, device, camera, before)
    opt = make_optimizer(config, model)
    start = _restore(config, run, model, opt, trained)
    if trained:
        _check_same_model(run, model)
    if rank == 0:
        _write_config(run, config, world, before, start, vunet_ckpt, device, extras)
    net = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    return _Session(config, run, device, rank, world, train_ds, val_ds, camera, model, net, opt, vunet, start)


def _loader(s: _Session) -> torch.utils.data.DataLoader:
    """The batches of steps ``s.start .. steps - 1`` (this rank's slice of each)."""
    c = s.config
    sampler = StepBatches(len(s.train_ds), c.optim.batch, c.seed, s.start, c.optim.steps, s.rank, s.world)
    return torch.utils.data.DataLoader(
        s.train_ds,
        batch_sampler=sampler,
        num_workers=c.workers,
        persistent_workers=False,
        prefetch_factor=4 if c.workers else None,
    )


def _step(s: _Session, batch: dict, step: int, metrics: _Metrics) -> dict[str, float]:
    """One optimizer step on the batch of ``step``; returns the logged terms. Stops the run (on
    every rank together, rather than one waiting in an all-reduce) when the loss is not finite."""
    gen = step_generator(s.config.seed, step, s.rank)
    lazy = s.config.model != "vunet"  # a policy's step warps only its pair's two frames (goal_pairs)
    sample = augment(batch, s.config.sample.at_step(step), None, gen, device=s.device, camera=s.camera, lazy=lazy)
    with precision_context(s.config, s.device):
        loss, logged = step_loss(s.config, s.net, s.vunet, sample, gen, step, s.camera)
    finite = math.isfinite(logged["loss"])
    if s.distributed:
        flag = torch.tensor([1.0 if finite else 0.0], device=s.device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MIN)
        finite = bool(flag.item() > 0)
    if not finite:
        metrics.close()
        raise TrainError(f"the loss became {logged['loss']} at step {step}; lower --lr or check the data")
    lr = lr_at(s.config.optim, step)
    for group in s.opt.param_groups:
        group["lr"] = lr
    s.opt.zero_grad(set_to_none=True)
    loss.backward()
    logged["grad_norm"] = _clip_gradient(s.opt, s.config.optim.grad_clip)
    s.opt.step()
    logged["lr"] = lr
    return logged


def _clip_gradient(opt: torch.optim.Optimizer, max_norm: float) -> float:
    """The global L2 norm of the gradients of ``opt``'s parameters (after DDP's all-reduce: the
    same on every rank), scaled down in place to ``max_norm`` when larger (0: left as they are)."""
    params = [p for group in opt.param_groups for p in group["params"] if p.grad is not None]
    norm = torch.nn.utils.get_total_norm([p.grad for p in params])
    if max_norm > 0:
        torch.nn.utils.clip_grads_with_norm_(params, max_norm, norm)  # takes the parameters
    return float(norm)


def _loop(s: _Session, metrics: _Metrics, progress: bool, stop_at: int) -> None:
    """Steps ``s.start .. stop_at`` (<= steps): log every ``log_every``, validate every
    ``val_every`` and checkpoint every ``checkpoint_every`` steps, and at ``stop_at`` (rank 0
    writes)."""
    config = s.config
    loader = _loader(s)
    bar = tqdm(
        total=config.optim.steps, initial=s.start, desc=f"train {config.model}", disable=not (s.lead and progress)
    )
    step = s.start
    t_last, n_last = time.perf_counter(), 0
    last_val: dict[str, Any] = {}
    grad_max = 0.0  # the largest gradient norm since the last log
    s.model.train()
    for batch in loader:
        logged = _step(s, batch, step, metrics)
        step += 1
        n_last += config.optim.batch
        grad_max = max(grad_max, logged["grad_norm"])
        bar.update(1)
        if step % config.log_every == 0 or step == config.optim.steps:
            now = time.perf_counter()
            logged["samples_per_s"] = n_last / max(now - t_last, 1e-9)
            logged["grad_norm_max"] = grad_max
            t_last, n_last, grad_max = now, 0, 0.0
            metrics.log(step, "train", logged)
            bar.set_postfix({k: f"{v:.4f}" for k, v in logged.items() if k != "samples_per_s"})
        if s.lead and (step % config.val_every == 0 or step == stop_at):
            last_val = validate(config, s.model, s.vunet, s.val_ds, s.camera, s.device, s.run, step)
            metrics.log(step, "val", {k: v for k, v in last_val.items() if isinstance(v, float)})
            s.model.train()
        if s.lead and (step % config.checkpoint_every == 0 or step == stop_at):
            _checkpoint(s.run, s.model, s.opt, step, config.keep, last_val)
        if step >= stop_at:
            break
    bar.close()


def train(
    config: TrainConfig, device: str | torch.device | None = None, progress: bool = True, stop_at: int | None = None
) -> Path:
    """Train (or resume) the run ``config.out``; returns the run folder. See the module docstring.
    ``config`` validated itself when it was made (a frozen :class:`TrainConfig`).

    ``stop_at``: stop after this step (validated and checkpointed there) as if stopped by hand,
    on the schedule of ``config.optim.steps`` (the lr, the curricula): rerunning goes on from
    it, exactly as the whole run would have (several seeds of a recipe compared early, each
    then carried on). Nothing is trained where the run is already at or past it."""
    if stop_at is not None and not 1 <= stop_at <= config.optim.steps:
        raise ConfigError(f"stop_at must be in 1..steps ({config.optim.steps}), got {stop_at}")
    rank, world = _dist()
    if config.model == "vunet" and config.optim.batch // world < 2:
        raise TrainError(f"BatchNorm needs >= 2 samples per rank: batch {config.optim.batch} over {world} ranks")
    s = _setup(config, _device(device, world > 1), rank, world)
    metrics = _Metrics(s.run, s.start, s.lead)
    last = stop_at or config.optim.steps
    if s.start < last:
        _loop(s, metrics, progress, last)
    if s.distributed:
        _check_in_sync(s.model, s.run if s.lead else None)
        torch.distributed.barrier()
    metrics.close()
    return s.run


def validate(config, model, vunet, val_ds, camera, device, run: Path, step: int) -> dict[str, Any]:
    """Validation metrics at ``step`` (and a figure under ``RUN/val``)."""
    from exdof.viz import policy_figure, vunet_figure

    model.eval()
    n = config.val_batches * config.optim.batch
    batches = fixed_batches(val_ds, config.sample, camera, config.optim.batch, n, config.seed, device=device)
    out: dict[str, Any] = {"step": step}
    figure = run / "val" / f"step_{step:07d}.png"
    if config.model == "vunet":
        per_step = evaluate_vunet(model, batches)
        out["J_v"] = float(per_step.mean())
        for i, v in enumerate(per_step, start=1):
            out[f"J_v_{i}"] = float(v)
        base_path = run / "baselines.json"
        if not base_path.exists():
            base = vunet_baselines(camera, batches)
            base_path.write_text(json.dumps({k: v.tolist() for k, v in base.items()}, indent=2))
        sample = batches[0][0]
        with torch.no_grad():
            pred = model(sample["images"][:2, 0], sample["actions"][:2])
        vunet_figure(sample["images"][:2], pred, figure)
    else:
        res = policy_correlations(model, batches)
        for k, v in res["corr"].items():
            out[f"corr_{k}"] = v
        if vunet is not None:
            out["J_i"] = _policy_J_i(config, model, vunet, batches)
        policy_figure({config.model: res}, figure)
    (run / "metrics.json").write_text(json.dumps(out, indent=2))
    return out


@torch.no_grad()
def _policy_J_i(config: TrainConfig, model: nn.Module, vunet: nn.Module, batches) -> float:
    """Mean ``J_i`` of the policy's actions through the frozen VUNet over ``batches`` (ObjNet:
    within the goal's region of interest)."""
    tot = 0.0
    for sample, gen in batches:
        I0, IG, i, mask, *_ = goal_pairs(sample, gen)
        if config.model == "objnet":
            mask = sample["roi"][torch.arange(I0.shape[0]), i]
        mask = _without_self_view(model, mask)
        tot += float(image_loss(vunet(I0, model(I0, IG)), IG[:, None], mask[:, None])[0])
    return tot / len(batches)


def _checkpoint(run: Path, model, opt, step: int, keep: int, metrics: dict) -> None:
    name = f"checkpoints/step_{step:07d}"
    save_checkpoint(run / name, model, opt, {"step": step, "metrics": metrics})
    tmp = run / "latest.json.partial"
    tmp.write_text(json.dumps({"checkpoint": name, "step": step}))
    os.replace(tmp, run / "latest.json")
    done = sorted(p for p in (run / "checkpoints").glob("step_*") if not p.name.endswith(".partial"))
    for old in done[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def _check_in_sync(model: nn.Module, run: Path | None) -> None:
    """After DDP training every rank must hold the same weights: gather a checksum per rank."""
    with torch.no_grad():
        s = torch.stack([p.double().sum() for p in model.parameters()]).sum().reshape(1)
    gathered = [torch.zeros_like(s) for _ in range(torch.distributed.get_world_size())]
    torch.distributed.all_gather(gathered, s)
    same = all(float(g) == float(gathered[0]) for g in gathered)
    if run is not None:
        (run / "ddp.json").write_text(
            json.dumps({"world_size": len(gathered), "in_sync": same, "checksums": [float(g) for g in gathered]})
        )
    if not same:
        raise TrainError(f"DDP ranks diverged: parameter checksums {[float(g) for g in gathered]}")
