"""Checkpoints: safetensors weights plus a JSON description, and :func:`load` for trained runs.

A checkpoint folder::

    step_0001000/
      model.json             {"format": "exdof-model", "version": 1, "type": "vunet" | "policy",
                              "config": {...}, "step": 1000}
      model.safetensors      the weights (and BatchNorm statistics)
      optimizer.safetensors  Adam moments, per-parameter step counts and torch's RNG state
      state.json             step, optimizer hyper-parameters, metrics at this step

A run folder (``exdof train ... --out RUN``) holds ``checkpoints/step_*/`` and ``latest.json``
naming the newest complete one; :func:`load` accepts either a run or a checkpoint folder. Nothing
is ever unpickled: weights load through safetensors, nothing else is binary.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn

from exdof.errors import CheckpointError, ConfigError

__all__ = [
    "cast_weights",
    "CheckpointError",
    "FORMAT",
    "build",
    "checkpoint_dir",
    "load",
    "read_model_json",
    "role_of",
    "save_checkpoint",
]

FORMAT = "exdof-model"
VERSION = 1


def _read_json(path: Path) -> dict[str, Any]:
    """A JSON file of a checkpoint; :class:`CheckpointError` when it is missing or malformed."""
    try:
        out = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path} is missing: an incomplete checkpoint") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is not valid JSON ({exc})") from exc
    if not isinstance(out, dict):
        raise CheckpointError(f"{path} does not hold a JSON object")
    return out


def _describe(model: nn.Module) -> dict[str, Any]:
    from exdof.models.policy import Policy
    from exdof.models.vunet import VUNet

    if isinstance(model, VUNet):
        kind = "vunet"
    elif isinstance(model, Policy):
        kind = "policy"
    else:
        raise TypeError(f"not an exdof model: {type(model).__name__}")
    return {"format": FORMAT, "version": VERSION, "type": kind, "config": model.config.to_dict()}


def build(description: dict[str, Any]) -> nn.Module:
    """The (untrained) model of a ``model.json`` description."""
    from exdof.models.policy import Policy, PolicyConfig
    from exdof.models.vunet import VUNetConfig, make_vunet

    if description.get("format") != FORMAT:
        raise CheckpointError(f"not an exdof model description (format {description.get('format')!r})")
    if not isinstance(description.get("config"), dict) or "type" not in description:
        raise CheckpointError("the model description lacks its type or config")
    cfg = dict(description["config"])
    try:
        if description["type"] == "vunet":
            return make_vunet(VUNetConfig(**cfg))
        if description["type"] == "policy":
            return Policy(PolicyConfig(**cfg))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"invalid model configuration {cfg}: {exc}") from exc
    raise CheckpointError(f"unknown model type {description['type']!r}")


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    state: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint folder atomically (``path.partial`` then a rename)."""
    from safetensors.torch import save_file

    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    desc = _describe(model)
    desc["step"] = (state or {}).get("step")
    (tmp / "model.json").write_text(json.dumps(desc, indent=2))
    weights = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(weights, str(tmp / "model.safetensors"))
    meta: dict[str, Any] = dict(state or {})
    if optimizer is not None:
        sd = optimizer.state_dict()
        tensors: dict[str, torch.Tensor] = {"rng.torch": torch.get_rng_state()}
        scalars: dict[str, Any] = {}
        for idx, st in sd["state"].items():
            for name, value in st.items():
                if isinstance(value, torch.Tensor):
                    tensors[f"state.{idx}.{name}"] = value.detach().contiguous().cpu()
                else:
                    scalars[f"{idx}.{name}"] = value
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        meta["optimizer"] = {"param_groups": sd["param_groups"], "scalars": scalars}
    (tmp / "state.json").write_text(json.dumps(meta, indent=2, default=float))
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def load_optimizer(path: str | Path, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore the optimizer and torch's RNG state of checkpoint ``path``; returns its state.json."""
    from safetensors.torch import load_file

    path = Path(path)
    meta = _read_json(path / "state.json")
    if "optimizer" not in meta:
        raise CheckpointError(f"{path} has no optimizer state: it cannot be resumed from")
    tensors = load_file(str(path / "optimizer.safetensors"))
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("state."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = value
    for key, value in meta["optimizer"]["scalars"].items():
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["optimizer"]["param_groups"]})
    torch.set_rng_state(tensors["rng.torch"])
    return meta


def cast_weights(src: str | Path, dst: str | Path, dtype: str = "float16") -> Path:
    """Write the safetensors weights ``src`` to ``dst`` with floating tensors cast to ``dtype``
    (``float16`` or ``float32``; others unchanged), through a temporary name. Loading casts back
    to the model's dtype (:func:`load_weights`). Returns ``dst``."""
    from safetensors.torch import load_file, save_file

    if dtype not in ("float16", "float32"):
        raise ConfigError(f"dtype must be float16 or float32, got {dtype!r}")
    cast = getattr(torch, dtype)
    weights = load_file(str(src))
    weights = {k: (v.to(cast) if v.is_floating_point() else v).contiguous() for k, v in weights.items()}
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".partial")
    save_file(weights, str(tmp))
    os.replace(tmp, dst)
    return dst


def checkpoint_dir(run: str | Path) -> Path:
    """The checkpoint folder of ``run``: itself if it holds ``model.json``, else the one named by
    its ``latest.json``."""
    run = Path(run)
    if (run / "model.json").exists():
        return run
    latest = run / "latest.json"
    if not latest.exists():
        if not run.exists():
            raise CheckpointError(f"{run} does not exist")
        raise CheckpointError(f"{run} is neither a run (no latest.json) nor a checkpoint (no model.json)")
    name = _read_json(latest).get("checkpoint")
    if not isinstance(name, str):
        raise CheckpointError(f"{latest} names no checkpoint")
    ckpt = run / name
    if not (ckpt / "model.json").exists():
        raise CheckpointError(f"{run}: latest.json names {ckpt}, which is missing or incomplete")
    return ckpt


def read_model_json(run: str | Path) -> dict[str, Any]:
    return _read_json(checkpoint_dir(run) / "model.json")


def role_of(description: dict[str, Any], where: str | Path = "") -> str:
    """The role a ``model.json`` description plays in a controller: ``vunet``, or a policy's
    kind (``envnet``, ``objnet``, ``il``); :class:`CheckpointError` for another type."""
    if description.get("type") == "vunet":
        return "vunet"
    if description.get("type") == "policy":
        return description.get("config", {}).get("kind", "envnet")
    raise CheckpointError(f"{where}: unknown model type {description.get('type')!r}")


def load_weights(model: nn.Module, path: str | Path) -> None:
    """Load ``path``'s safetensors weights into ``model``, with a clear error when the tensors
    are of another model or size (never a shape traceback)."""
    from safetensors.torch import load_file

    path = Path(path)
    try:
        weights = load_file(str(path))
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable safetensors file ({exc})") from exc
    own = model.state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{path} holds the weights of another model: {len(missing)} tensors missing "
            f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})"
        )
    wrong = [(k, tuple(weights[k].shape), tuple(v.shape)) for k, v in own.items() if weights[k].shape != v.shape]
    if wrong:
        k, got, want = wrong[0]
        raise CheckpointError(
            f"{path} was trained with another width or size: {len(wrong)} tensors differ in shape, "
            f"e.g. {k} is {got} in the file and {want} in this model"
        )
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in weights.items()})


def load(run: str | Path, expect: str | None = None, device=None) -> nn.Module:
    """The trained model of a run (or checkpoint) folder, in eval mode.

    Args:
        run: ``exdof train ... --out RUN`` or one of its ``checkpoints/step_*`` folders.
        expect: ``"vunet"`` or ``"policy"``: raise :class:`CheckpointError` if the run is of the other.

    Returns:
        A :class:`~exdof.models.VUNet` (``predict(image, actions)``) or a
        :class:`~exdof.models.Policy` (``act(image, goal)``), with ``image_size`` and its
        preprocessing and masks built in.
    """
    ckpt = checkpoint_dir(run)
    desc = _read_json(ckpt / "model.json")
    if expect is not None and desc.get("type") != expect:
        raise CheckpointError(f"{run} is a {desc.get('type')} run, expected a {expect} run")
    model = build(desc)
    load_weights(model, ckpt / "model.safetensors")
    return model.to(device).eval()
