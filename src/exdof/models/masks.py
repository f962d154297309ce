"""The target robot's self-view: a fixed mask of the pixels where the robot shows in its own
camera's view (the UR3e's gripper, holder and wrist), kept with a policy's config.

A policy trained with one (:attr:`~exdof.models.PolicyConfig.self_mask`) hides those pixels in
both its inputs and leaves them out of ``J_i``, so it learns to read the scene around them;
at run time the same hiding is applied by the policy itself (and a controller may hide the
robot's moving links too). Wheeled data never shows the arm, which is why a policy trained
without it reads the arm's pixels as scene (issue 23: 6% of pose goals reached with the arm in
view against 24% with it hidden by the near clip).

The mask travels as text inside the JSON configs (``config.json``, ``model.json``):
``"H W <base64 of numpy.packbits of the (H, W) bool mask>"``, so a run records exactly what it
was trained with and old runs read as ``None``.

Files (:func:`read_mask_file`): a PNG (nonzero: the robot) or a ``.npy`` bool/number array of
shape ``(h, 2h)`` at any size; it is resized to the model's lens size by area, a pixel hidden
when any part of it shows the robot (a conservative mask). The name of a shipped mask
(:data:`SHIPPED`: ``"ur3e"``, the simulated UR3e's) stands for its file, so a config that names
it means the same on every machine.
"""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from exdof.errors import ConfigError

__all__ = ["SHIPPED", "decode_mask", "encode_mask", "mask_path", "read_mask_file", "resize_mask", "write_mask_file"]


#: Shipped self-view masks by name: files in the package's ``assets`` folder (made by
#: :mod:`exdof.assets`, which sits above this layer: located by path, not imported).
SHIPPED = {"ur3e": "ur3e_self_mask.png"}
_ASSETS = Path(__file__).resolve().parent.parent / "assets"


def mask_path(name: str | Path) -> Path:
    """The file of a self-view mask: a shipped mask's name (:data:`SHIPPED`) or a path."""
    return _ASSETS / SHIPPED[str(name)] if str(name) in SHIPPED else Path(name)


def encode_mask(mask: np.ndarray) -> str:
    """``(H, W)`` bool -> ``"H W base64"`` (see the module docstring)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ConfigError(f"a self-view mask is (H, 2H) bool, got shape {m.shape}")
    bits = np.packbits(m.astype(bool).reshape(-1))
    return f"{m.shape[0]} {m.shape[1]} {base64.b64encode(bits.tobytes()).decode('ascii')}"


def decode_mask(text: str) -> np.ndarray:
    """The ``(H, W)`` bool mask of :func:`encode_mask`'s text."""
    try:
        h, w, data = text.split(" ", 2)
        H, W = int(h), int(w)
        bits = np.frombuffer(base64.b64decode(data.encode("ascii"), validate=True), dtype=np.uint8)
    except (ValueError, TypeError) as exc:  # binascii.Error is a ValueError
        raise ConfigError(f"not an encoded self-view mask ({exc}): {text[:40]!r}...") from None
    flat = np.unpackbits(bits)[: H * W]
    if flat.size != H * W:
        raise ConfigError(f"not an encoded self-view mask ({flat.size} bits for {H} x {W}): {text[:40]!r}...")
    return flat.reshape(H, W).astype(bool)


def resize_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """``(h, 2h)`` bool -> ``(size, 2 size)`` bool: a pixel is True where any of its area is
    (area resampling, then > 0), so the mask never shrinks. Any size up or down."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2 or m.shape[1] != 2 * m.shape[0]:
        raise ConfigError(f"a self-view mask is a dual-fisheye (h, 2h) array, got shape {m.shape}")
    if m.shape[0] == size:
        return m.copy()
    t = torch.from_numpy(m.astype(np.float32))[None, None]
    return (F.interpolate(t, size=(size, 2 * size), mode="area")[0, 0] > 0).numpy()


def read_mask_file(path: str | Path, size: int | None = None) -> np.ndarray:
    """The self-view mask in ``path`` (PNG: nonzero pixels; ``.npy``: nonzero values), ``(h,
    2h)`` bool, resized to ``size`` px per lens when given; ``path`` may name a shipped mask
    (:data:`SHIPPED`)."""
    path = mask_path(path)
    if not path.is_file():
        raise ConfigError(f"self-view mask {path} does not exist (make one with `exdof sim self-mask --out FILE`)")
    if path.suffix.lower() == ".npy":
        m = np.load(path, allow_pickle=False)
    else:
        from PIL import Image

        with Image.open(path) as im:
            m = np.asarray(im.convert("L"))
    m = np.asarray(m) != 0
    if m.ndim != 2 or m.shape[1] != 2 * m.shape[0]:
        raise ConfigError(f"{path}: a self-view mask is a dual-fisheye (h, 2h) image, got shape {m.shape}")
    return m if size is None else resize_mask(m, size)


def write_mask_file(mask: np.ndarray, path: str | Path) -> Path:
    """``mask`` ``(H, 2H)`` bool as a PNG (255: the robot) or ``.npy``."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = np.asarray(mask, dtype=bool)
    if path.suffix.lower() == ".npy":
        np.save(path, m)
    else:
        Image.fromarray((m * 255).astype(np.uint8)).save(path)
    return path
