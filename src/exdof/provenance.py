"""What a run records about itself: versions and the git revision of the code."""

from __future__ import annotations

import hashlib
import platform
import subprocess
from pathlib import Path

from exdof._version import __version__

__all__ = ["git_revision", "provenance", "sha256_file"]


def sha256_file(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, as hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def git_revision() -> str:
    """The git commit of the exdof source tree (``+dirty`` if it has uncommitted changes), or
    ``"unknown"`` outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(**extra) -> dict:
    """Versions, revision and host of this run, plus ``extra`` (command, seed, ...)."""
    import torch

    return {
        "exdof": __version__,
        "git": git_revision(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "host": platform.node(),
        **extra,
    }
