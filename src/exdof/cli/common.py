"""Parsing the arguments several ``exdof`` commands share: training runs by role and ``--set``
settings."""

from __future__ import annotations

import json
from pathlib import Path

from exdof.errors import ConfigError

__all__ = ["parse_runs", "parse_settings"]


def parse_runs(items: list[str]) -> dict[str, Path]:
    """``ROLE=DIR`` or plain ``DIR`` (the role read from the run: ``vunet`` or the policy's kind)."""
    from exdof.models.io import read_model_json, role_of

    runs: dict[str, Path] = {}
    for item in items:
        role, sep, path = item.partition("=")
        if not sep:
            # CheckpointError names a missing or foreign folder
            role, path = role_of(read_model_json(item), item), item
        if role in runs:
            raise ConfigError(f"two {role} runs given: {runs[role]} and {path}; give one run per role")
        runs[role] = Path(path)
    return runs


def parse_settings(items: list[str]) -> dict:
    """``KEY=VALUE`` items (``--set``) as a dict; a value is JSON where it parses, else the string."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set takes KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out
