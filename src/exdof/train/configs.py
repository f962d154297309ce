"""Training configurations and presets.

A :class:`TrainConfig` is composed of parts, each a frozen dataclass validated when it is made
(an invalid value raises :class:`~exdof.errors.ConfigError` naming the field and the value):

- ``sample`` (:class:`~exdof.data.samples.SampleConfig`): the windows, the VCR and the goal pairs;
- ``net`` (:class:`NetConfig`): the network's architecture and size;
- ``optim`` (:class:`OptimConfig`): the objective and the optimiser;

beside the run's own fields: the model kind (``model``), its data, output folder and seed, and
how often it logs, validates and saves. Checks that join parts (the widths of the model kind at
the lens size, the pooled loss terms that must divide it) run in :meth:`TrainConfig.validate`.

Every field has one flat name (no two parts share one): its :func:`resolve` override, its
``exdof train`` flag (``--flat-name``) and its key in the flat ``RUN/config.json`` of the runs
written before the parts. :meth:`TrainConfig.to_dict` writes the parts nested;
:meth:`TrainConfig.from_dict` reads either layout with the same meaning.

Presets (:data:`TRAIN_PRESETS`):

``cpu``: 64 px per lens, reduced widths, batch 16: trainable on 2 CPU cores within an hour.
``paper``: 128 px per lens, the predecessor's full widths (the eight-layer encoder), for GPUs.
``tiny``: 16 px, a few channels: for tests and wiring checks only.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from exdof.data.samples import DEFAULT_ROI, VAL_FRACTION, SampleConfig
from exdof.errors import ConfigError
from exdof.models.losses import policy_pool_scales
from exdof.models.nets import LENS_SIZE
from exdof.models.policy import PolicyConfig, check_step_bound
from exdof.models.vunet import ARCHS, VUNetConfig

__all__ = [
    "DEFAULT_PRESET",
    "MODELS",
    "STEP_BOUND_MARGIN",
    "TRAIN_PRESETS",
    "NetConfig",
    "OptimConfig",
    "PRECISIONS",
    "TrainConfig",
    "autocast_dtype",
    "flat_config",
    "lr_at",
    "resolve",
    "run_config",
]

#: The model kinds a run trains.
MODELS = ("vunet", "envnet", "objnet", "il")
#: :attr:`OptimConfig.precision`'s choices.
PRECISIONS = ("auto", "fp32", "bf16")
#: The preset of :func:`resolve` and ``exdof train`` when none is named.
DEFAULT_PRESET = "cpu"

#: ``step_bound = "auto"``: this factor times the 99th percentile of the data's per-step motion
#: (headroom, so that the tanh is not saturated at the data's own motions).
STEP_BOUND_MARGIN = 1.25


@dataclass(frozen=True)
class NetConfig:
    """The network of a run; the defaults are :class:`~exdof.models.VUNetConfig`'s and
    :class:`~exdof.models.PolicyConfig`'s.

    Attributes:
        arch: the VUNet's architecture, ``flow`` or ``depth`` (VUNet runs only).
        size: pixels per lens H (the data's; a power of two).
        widths: channels of the first conv and of each stride-2 block (the presets give them).
        max_translation, max_rotation: policies: the bound on each action element (m, rad),
            absolute outputs.
        step_bound: policies: output per-step increments composed into a(1..N), each element
            bounded by ``(m, rad)``, or ``"auto"``: :data:`STEP_BOUND_MARGIN` times the 99th
            percentile of the training data's per-step motion (translation norm, rotation
            angle; recorded in ``model.json``); ``None``: absolute outputs.
        derotate: policies: extra looks at the goal de-rotated by the policy's own rotation
            estimate (:class:`~exdof.models.PolicyConfig`); 0: one look.
        goal_roi: ObjNet: the goal input shows only the RoI (``sample.roi``), as the paper's
            ObjNet sees its target image masked outside it; ``False``: the whole goal.
        action_scale, depth_downsample, max_inverse_depth, refine: VUNet: see
            :class:`~exdof.models.VUNetConfig`.
    """

    arch: str = VUNetConfig.arch
    size: int = LENS_SIZE
    widths: tuple[int, ...] = ()
    max_translation: float = PolicyConfig.max_translation
    max_rotation: float = PolicyConfig.max_rotation
    step_bound: tuple[float, float] | str | None = None
    derotate: int = PolicyConfig.derotate
    goal_roi: bool = False
    action_scale: tuple[float, float] = VUNetConfig.action_scale
    depth_downsample: int = VUNetConfig.depth_downsample
    max_inverse_depth: float = VUNetConfig.max_inverse_depth
    refine: int = VUNetConfig.refine

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ConfigError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        object.__setattr__(self, "widths", tuple(self.widths))
        object.__setattr__(self, "action_scale", tuple(self.action_scale))
        if self.step_bound is not None and self.step_bound != "auto":
            object.__setattr__(self, "step_bound", check_step_bound(self.step_bound, "step_bound (or 'auto')"))


@dataclass(frozen=True)
class OptimConfig:
    """The objective and the optimiser.

    Attributes:
        batch: the global batch (split over DDP ranks).
        steps: the total optimizer steps; raising it and rerunning continues a finished run.
        lr: Adam's step size.
        lr_decay: the last ``lr_decay`` of the ``steps`` anneal the step size from ``lr`` toward 0
            on a half cosine (a warmup-free "warmup-stable-decay" schedule; :func:`lr_at`); 0: a
            constant ``lr``. The steps before the decay are those of a constant-``lr`` run, so a
            checkpoint from before the decay resumes into it (raise ``steps`` and set it).
        k_i: the weight of ``J_i`` in the policies' loss ``k_i J_i + k_r J_r (+ k_a J_a)`` (1: the
            paper's; 0 with ``k_a`` > 0 trains on the recorded motion alone).
        k_r: the weight of the action regulariser ``J_r`` in the policies' loss.
        k_a: EnvNet / ObjNet: the weight of ``J_a``, the mean absolute difference (m, rad) of the
            sequence from the recorded motion toward the goal (IL's targets,
            :meth:`~exdof.data.samples.GoalPairs.sequence_targets`), added to ``J_i``: beyond
            the paper, which trains them through the predictor alone (0: off).
        pool_scales: the pooled L1 terms of the image losses (each >= 2, dividing the lens size;
            :func:`resolve` gives policies coarser ones).
        precision: the networks' convolutions and linear layers in ``"fp32"`` or ``"bf16"``
            (autocast; the geometry, the rendering and the losses stay float32), or ``"auto"``:
            bf16 on a CPU with native bf16 (AMX or AVX512-BF16), float32 elsewhere
            (:func:`autocast_dtype`; the run's config.json records what it used).
        channels_last: the networks' 4-D weights and activations in channels-last memory
            format (the same arithmetic, faster convolutions on CPUs).
        grad_clip: the largest global L2 norm of the gradient an optimizer step takes (larger
            ones are scaled down to it, ``torch.nn.utils.clip_grad_norm_``); 0: off. Every run
            logs the norm before clipping (``grad_norm``, and ``grad_norm_max`` over the log
            window).
    """

    batch: int = 16
    steps: int = 3000
    lr: float = 1e-3
    lr_decay: int = 0
    k_i: float = 1.0
    k_r: float = 0.1
    k_a: float = 0.0
    pool_scales: tuple[int, ...] = (2, 4, 8)
    precision: str = "auto"
    channels_last: bool = True
    grad_clip: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "pool_scales", tuple(self.pool_scales))
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        for name in ("batch", "steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if not 0 <= self.lr_decay <= self.steps:
            raise ConfigError(f"lr_decay must be within 0..steps ({self.steps}), got {self.lr_decay}")
        if self.k_r < 0 or self.k_i < 0:
            raise ConfigError(f"k_i and k_r must be >= 0, got {self.k_i} and {self.k_r}")
        if self.k_i == 0 and self.k_a == 0:
            raise ConfigError("k_i = 0 needs k_a > 0: the loss would be the regulariser alone")
        if self.k_a < 0:
            raise ConfigError(f"k_a must be >= 0, got {self.k_a}")
        if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            raise ConfigError(f"grad_clip must be a finite number >= 0 (0: off), got {self.grad_clip}")


def lr_at(optim: OptimConfig, step: int) -> float:
    """The step size of optimizer step ``step`` (0-based): ``optim.lr`` until the last
    ``optim.lr_decay`` steps, then ``lr * (1 + cos(pi k / lr_decay)) / 2`` at the decay's k-th step
    (``lr`` at its first, above 0 at its last)."""
    k = step - (optim.steps - optim.lr_decay)
    if optim.lr_decay == 0 or k < 0:
        return optim.lr
    return optim.lr * 0.5 * (1.0 + math.cos(math.pi * min(k, optim.lr_decay) / optim.lr_decay))


#: The parts of a :class:`TrainConfig`: field name -> dataclass.
PARTS: dict[str, type] = {"sample": SampleConfig, "net": NetConfig, "optim": OptimConfig}
#: Fields of the runs written before the parts that no longer exist (they were never used).
DROPPED = ("extra",)


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; saved resolved as ``RUN/config.json`` (see the module
    docstring for the parts and the flat names).

    Attributes:
        model: the model kind, one of :data:`MODELS`.
        data: the training dataset folders.
        out: the run folder.
        preset: the :data:`TRAIN_PRESETS` entry the sizes came from (a label once resolved).
        val_data: held-out dataset folders; ``()``: the last ``val_fraction`` of each episode.
        val_fraction: the share of each episode held out when there is no ``val_data``.
        vunet: envnet/objnet: the frozen VUNet run they train through.
        init: a run (or checkpoint) whose weights a fresh run starts from (fine-tuning; same
            architecture).
        seed: the seed of the initial weights, of every step's windows and of every random draw.
        sample, net, optim: the parts.
        checkpoint_every, val_every, log_every: steps between checkpoints, validations, logs.
        val_batches: batches of each validation.
        workers: data-loader processes.
        keep: the checkpoints kept.
    """

    model: str
    data: tuple[str, ...]
    out: str
    preset: str = DEFAULT_PRESET
    val_data: tuple[str, ...] = ()
    val_fraction: float = VAL_FRACTION
    vunet: str | None = None
    init: str | None = None
    seed: int = 0
    sample: SampleConfig = field(default_factory=SampleConfig)
    net: NetConfig = field(default_factory=NetConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    checkpoint_every: int = 250
    val_every: int = 250
    val_batches: int = 8
    log_every: int = 10
    workers: int = 2
    keep: int = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", tuple(self.data))
        object.__setattr__(self, "val_data", tuple(self.val_data))
        self.validate()

    def validate(self) -> None:
        """The checks of the run's own fields and of those that join parts (each part checks
        its own when made); :class:`~exdof.errors.ConfigError` names the field and value."""
        if self.model not in MODELS:
            raise ConfigError(f"model must be one of {MODELS}, got {self.model!r}")
        if not self.data:
            raise ConfigError("no training data: pass --data DIR [DIR ...]")
        if self.model in ("envnet", "objnet") and not self.vunet:
            raise ConfigError(f"{self.model} trains through a frozen VUNet: pass --vunet RUN")
        if self.model == "objnet" and self.sample.roi is None:
            raise ConfigError("objnet needs an RoI (roi)")
        if self.net.goal_roi and self.model != "objnet":
            raise ConfigError(f"goal_roi shows the goal only in ObjNet's RoI: a setting of objnet, not {self.model}")
        for name in ("roi_swap", "roi_object"):
            if getattr(self.sample, name) and self.model != "objnet":
                raise ConfigError(f"{name} shapes ObjNet's loss in its RoI: a setting of objnet, not {self.model}")
        if self.sample.goal_rotation and self.model not in ("envnet", "il"):
            raise ConfigError(
                f"goal_rotation rotates EnvNet's and IL's goals (not ObjNet's RoI): not a setting of {self.model}"
            )
        if self.model == "vunet" and (
            self.sample.self_mask_file or self.net.step_bound is not None or self.net.derotate
        ):
            raise ConfigError(
                "self_mask_file, step_bound and derotate are settings of the policies, not of a VUNet run"
            )
        for name in ("checkpoint_every", "val_every", "log_every", "val_batches", "keep"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("workers", "seed"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        self.model_config()  # the widths of this model kind at this size, and the rest (a ConfigError)
        for k in self.optim.pool_scales:
            if k < 2 or self.net.size % k:
                raise ConfigError(f"pool scale {k} must be >= 2 and divide the lens size {self.net.size}")

    def model_config(
        self,
        camera: dict | None = None,
        step_bound: tuple[float, float] | None = None,
        self_mask: str | None = None,
    ) -> VUNetConfig | PolicyConfig:
        """The network's config: a :class:`~exdof.models.VUNetConfig` for a VUNet run, else a
        :class:`~exdof.models.PolicyConfig`; ``camera``: the data's camera entry
        (:func:`~exdof.data.store.camera_meta`). ``step_bound`` and ``self_mask`` (the encoded
        mask) are what the run resolved from ``net.step_bound`` (when ``"auto"``) and
        ``sample.self_mask_file``, which need the data and the file (``train`` resolves them)."""
        n, horizon = self.net, self.sample.horizon
        if self.model == "vunet":
            return VUNetConfig(
                arch=n.arch,
                size=n.size,
                horizon=horizon,
                widths=n.widths,
                camera=camera,
                action_scale=n.action_scale,
                depth_downsample=n.depth_downsample,
                max_inverse_depth=n.max_inverse_depth,
                refine=n.refine,
            )
        return PolicyConfig(
            kind=self.model,
            size=n.size,
            horizon=horizon,
            widths=n.widths,
            max_translation=n.max_translation,
            max_rotation=n.max_rotation,
            camera=camera,
            step_bound=step_bound if n.step_bound == "auto" else n.step_bound,
            self_mask=self_mask,
            derotate=n.derotate,
            goal_roi=self.sample.roi if n.goal_roi else None,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, the parts nested (``{"model": ..., "sample": {...}, "net": {...}, ...}``)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def flat(self) -> dict[str, Any]:
        """JSON-ready, every field under its flat name (the layout of the runs written before
        the parts, without their unused ``extra``)."""
        return flat_config(self.to_dict())

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """The config of :meth:`to_dict`'s layout, of the flat one (``RUN/config.json`` of the
        runs written before the parts) or of a mix (see :func:`flat_config`). A field a dict
        lacks takes its default, as a setting added after a run was made reads there."""
        flat = flat_config(d)
        unknown = sorted(set(flat) - set(FLAT_NAMES))
        if unknown:
            raise ConfigError(f"unknown TrainConfig fields {unknown}; the fields: {sorted(FLAT_NAMES)}")
        required = [f.name for f in dataclasses.fields(cls) if _required(f)]
        missing = [k for k in required if k not in flat]
        if missing:
            raise ConfigError(f"a TrainConfig needs {missing}")
        top: dict[str, Any] = {}
        parts: dict[str, dict[str, Any]] = {p: {} for p in PARTS}
        for k, v in flat.items():
            v = tuple(v) if isinstance(v, list) else v  # JSON lists: the config's tuples
            part = FLAT_NAMES[k]
            (parts[part] if part else top)[k] = v
        return cls(**top, **{p: PARTS[p](**kw) for p, kw in parts.items()})


TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {  # the configs' own defaults: the networks' at LENS_SIZE, the optimiser's, the run's
        "size": LENS_SIZE,
        "vunet_widths": VUNetConfig.widths,
        "policy_widths": PolicyConfig.widths,
        "batch": OptimConfig.batch,
        "steps": OptimConfig.steps,
        "checkpoint_every": TrainConfig.checkpoint_every,
        "val_every": TrainConfig.val_every,
        "workers": TrainConfig.workers,
    },
    "paper": {
        "size": 128,
        "vunet_widths": (64, 128, 256, 512, 512, 512, 512, 512),
        "policy_widths": (64, 128, 256, 512, 512, 512, 512),
        "batch": 32,
        "steps": 100_000,
        "checkpoint_every": 1000,
        "val_every": 1000,
        "workers": 8,
    },
    "tiny": {
        "size": 16,
        "vunet_widths": (4, 8, 8, 8, 8),
        "policy_widths": (4, 8, 8, 8),
        "batch": 4,
        "steps": 4,
        "checkpoint_every": 2,
        "val_every": 2,
        "workers": 0,
    },
}


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of :attr:`OptimConfig.precision` on ``device``: ``torch.bfloat16`` or
    ``None`` (float32). ``"auto"`` picks bf16 on a CPU whose oneDNN has native bf16 (AMX or
    AVX512-BF16: convolutions 2-4x faster there), never on other devices."""
    if precision == "bf16":
        return torch.bfloat16
    if precision == "auto" and device.type == "cpu":
        probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
        native = any(bool(getattr(torch.cpu, p, lambda: False)()) for p in probes)
        return torch.bfloat16 if native else None
    return None


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _flat_names() -> dict[str, str | None]:
    out: dict[str, str | None] = {f.name: None for f in dataclasses.fields(TrainConfig) if f.name not in PARTS}
    for part, cls in PARTS.items():
        for f in dataclasses.fields(cls):
            if f.name in out:
                raise TypeError(f"the flat name {f.name!r} is in two places: {out[f.name]} and {part}")
            out[f.name] = part
    return out


#: Flat name -> the part holding the field (``None``: a field of the run itself).
FLAT_NAMES = _flat_names()


def flat_config(d: Mapping[str, Any]) -> dict[str, Any]:
    """A TrainConfig dict of any layout as the flat one: each part's fields lifted to the top
    (a key given at the top as well wins, as an override does); the unused ``extra`` of the
    runs written before the parts dropped."""
    out: dict[str, Any] = {}
    for part in PARTS:
        out.update(d.get(part) or {})
    out.update({k: v for k, v in d.items() if k not in PARTS and k not in DROPPED})
    return out


def run_config(run: str | Path) -> TrainConfig:
    """The :class:`TrainConfig` recorded in ``RUN/config.json`` (either layout)."""
    return TrainConfig.from_dict(json.loads((Path(run) / "config.json").read_text())["config"])


def resolve(model: str, preset: str = DEFAULT_PRESET, **overrides: Any) -> TrainConfig:
    """A :class:`TrainConfig` from a preset plus overrides by flat name (``None`` values are
    ignored): ``resolve("envnet", "cpu", data=("d",), out="r", vunet="v", lr=1e-4)``."""
    if preset not in TRAIN_PRESETS:
        raise ConfigError(f"preset must be one of {sorted(TRAIN_PRESETS)}, got {preset!r}")
    p = TRAIN_PRESETS[preset]
    base: dict[str, Any] = {
        "size": p["size"],
        "widths": p["vunet_widths"] if model == "vunet" else p["policy_widths"],
        "batch": p["batch"],
        "steps": p["steps"],
        "checkpoint_every": p["checkpoint_every"],
        "val_every": p["val_every"],
        "workers": p["workers"],
    }
    if model == "objnet":
        base["roi"] = DEFAULT_ROI
    base.update({k: v for k, v in overrides.items() if v is not None})
    if model in ("envnet", "objnet") and overrides.get("pool_scales") is None:
        # Coarser image terms for policies: their gradients reach farther (REFERENCE.md, sec. 6).
        base["pool_scales"] = policy_pool_scales(base["size"])
    return TrainConfig.from_dict({**base, "model": model, "preset": preset})
