"""Training configurations and presets.

``cpu``: 64 px per lens, reduced widths, batch 16: trainable on 2 CPU cores within an hour.
``paper``: 128 px per lens, the predecessor's full widths (the eight-layer encoder), for GPUs.
``tiny``: 16 px, a few channels: for tests and wiring checks only.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

from exdof.data.samples import MODES
from exdof.models.losses import policy_pool_scales

__all__ = ["MODELS", "PRESETS", "TrainConfig", "resolve"]

MODELS = ("vunet", "envnet", "objnet", "il")

PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {
        "size": 64,
        "vunet_widths": (32, 64, 128, 128, 128, 128, 128),
        "policy_widths": (32, 64, 128, 128, 128, 128),
        "batch": 16,
        "steps": 3000,
        "checkpoint_every": 250,
        "val_every": 250,
        "workers": 2,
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

#: The ObjNet RoI in the front lens (normalised lens coordinates u0, v0, u1, v1; x right, y
#: down): a rectangle around the gripper's region below the lens centre.
DEFAULT_ROI = (-0.45, -0.05, 0.45, 0.75)


@dataclass
class TrainConfig:
    """Everything a training run needs; saved resolved as ``RUN/config.json``.

    ``batch`` is the global batch (split over DDP ranks). ``steps`` is the total optimizer steps;
    raising it and rerunning continues a finished run. ``goal_curriculum`` (policies): over that
    many first steps the farthest goal index grows from 1 to N (0: off); ``reverse_goals``
    (policies): the probability that a goal pair is played backwards (current I(i), goal I(0));
    ``goal_min_index`` 0 lets the current view be its own goal (learning to stop there);
    ``goal_max_index`` caps the goal's step (near goals only, for fine positioning). ``init``: a
    run (or checkpoint) whose weights a fresh run starts from (fine-tuning; same architecture). ``max_angle`` bounds
    the VCR rotation (radians; ``None``: uniform on SO(3)).
    """

    model: str
    data: tuple[str, ...]
    out: str
    preset: str = "cpu"
    val_data: tuple[str, ...] = ()
    val_fraction: float = 0.1
    arch: str = "depth"
    mode: str = "gs+"
    size: int = 64
    horizon: int = 8
    stride: int = 1
    widths: tuple[int, ...] = ()
    batch: int = 16
    steps: int = 3000
    lr: float = 1e-3
    seed: int = 0
    k_r: float = 0.1
    pool_scales: tuple[int, ...] = (2, 4, 8)
    max_angle: float | None = None
    roi: tuple[float, float, float, float] | None = None
    vunet: str | None = None
    goal_curriculum: int = 0
    reverse_goals: float = 0.0
    goal_min_index: int = 1
    goal_max_index: int | None = None
    init: str | None = None
    max_translation: float = 1.0
    max_rotation: float = 1.0
    checkpoint_every: int = 250
    val_every: int = 250
    val_batches: int = 8
    log_every: int = 10
    workers: int = 2
    keep: int = 3
    extra: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not self.data:
            raise ValueError("no training data: pass --data DIR [DIR ...]")
        if self.model in ("envnet", "objnet") and not self.vunet:
            raise ValueError(f"{self.model} trains through a frozen VUNet: pass --vunet RUN")
        if self.steps < 1 or self.batch < 1:
            raise ValueError("steps and batch must be >= 1")
        for name in ("checkpoint_every", "val_every", "log_every", "val_batches", "keep", "horizon", "stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.workers < 0 or self.seed < 0 or self.goal_curriculum < 0:
            raise ValueError("workers, seed and goal_curriculum must be >= 0")
        if not self.lr > 0 or self.k_r < 0:
            raise ValueError(f"lr must be > 0 and k_r >= 0, got {self.lr}, {self.k_r}")
        if self.max_angle is not None and not 0 < self.max_angle <= math.pi:
            raise ValueError(f"max_angle must be in (0, pi] radians, got {self.max_angle}")
        if self.goal_max_index is not None and not 1 <= self.goal_max_index <= self.horizon:
            raise ValueError(f"goal_max_index must be in 1..{self.horizon}, got {self.goal_max_index}")
        if self.goal_min_index not in (0, 1):
            raise ValueError(
                f"goal_min_index must be 0 (the current view may be the goal) or 1, got {self.goal_min_index}"
            )
        if not 0.0 <= self.reverse_goals <= 1.0:
            raise ValueError(f"reverse_goals is a probability in [0, 1], got {self.reverse_goals}")
        if self.model == "objnet" and self.roi is None:
            raise ValueError("objnet needs an RoI")
        from exdof.models.nets import check_widths

        check_widths(self.size, tuple(self.widths), extra=0 if self.model == "vunet" else -1)
        for k in self.pool_scales:
            if k < 2 or self.size % k:
                raise ValueError(f"pool scale {k} must be >= 2 and divide the lens size {self.size}")

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def resolve(model: str, preset: str = "cpu", **overrides: Any) -> TrainConfig:
    """A :class:`TrainConfig` from a preset plus overrides (``None`` values are ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    p = PRESETS[preset]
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
    for key in ("data", "val_data", "widths", "pool_scales", "roi"):
        if base.get(key) is not None:
            base[key] = tuple(base[key])
    cfg = TrainConfig(model=model, preset=preset, **base)
    cfg.validate()
    return cfg
