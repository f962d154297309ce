"""Reading and writing dual-fisheye images as tensors, with errors a user can act on.

Tensors are ``(C, H, W)``: uint8 as stored, or float in [0, 1]. RGB; a grey image is
expanded to three channels and an alpha channel dropped.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
from torch import Tensor

from exdof.errors import ImageFileError, ShapeError

__all__ = ["check_dual_fisheye_shape", "check_image_suffix", "read_image", "write_image"]


def read_image(path: str | Path) -> Tensor:
    """Read an image file -> uint8 tensor ``(3, H, W)``."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(f"no such image file: {path}")
    try:
        with warnings.catch_warnings():  # imageio's plugin probing of a bad file warns a lot
            warnings.simplefilter("ignore", DeprecationWarning)
            arr = iio.imread(path)
    except Exception as exc:  # imageio raises many types for unreadable files
        raise ImageFileError(f"cannot read {path} as an image ({type(exc).__name__}: {exc})") from exc
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
        raise ImageFileError(f"{path}: expected an RGB image, got an array of shape {arr.shape}")
    if arr.dtype != np.uint8:
        if np.issubdtype(arr.dtype, np.integer):  # e.g. 16-bit PNG
            arr = (arr.astype(np.float64) / np.iinfo(arr.dtype).max * 255.0).round().astype(np.uint8)
        else:
            arr = (np.clip(arr, 0.0, 1.0) * 255.0).round().astype(np.uint8)
    return torch.from_numpy(np.ascontiguousarray(arr[..., :3])).permute(2, 0, 1).contiguous()


def write_image(path: str | Path, image: Tensor) -> Path:
    """Write a ``(3, H, W)`` uint8 or float-in-[0, 1] tensor to an image file (format from the
    extension, e.g. ``.png``); parent folders are created."""
    path = Path(path)
    if image.dim() != 3 or image.shape[0] not in (1, 3):
        raise ShapeError(f"image must be (3, H, W) or (1, H, W), got {tuple(image.shape)}")
    img = image.detach().cpu()
    if img.is_floating_point():
        img = (img.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    check_image_suffix(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(
            path, img.permute(1, 2, 0).numpy().squeeze(-1) if img.shape[0] == 1 else img.permute(1, 2, 0).numpy()
        )
    except Exception as exc:
        raise ImageFileError(f"cannot write {path} ({type(exc).__name__}: {exc})") from exc
    return path


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def check_image_suffix(path: str | Path, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> None:
    """Raise :class:`ImageFileError` unless ``path`` ends in one of ``suffixes``."""
    if Path(path).suffix.lower() not in suffixes:
        raise ImageFileError(f"cannot tell the image format of {path}: give it an extension such as .png")


def check_dual_fisheye_shape(image: Tensor, source: str = "image") -> int:
    """Check that ``image`` ``(C, H, W)`` has the dual-fisheye layout ``W = 2 H``; returns H."""
    H, W = image.shape[-2:]
    if W != 2 * H:
        raise ShapeError(
            f"{source} is {W}x{H} pixels, but a dual-fisheye image is twice as wide as high (front lens "
            "left, back lens right, each an inscribed circle). Crop raw camera frames with "
            "exdof.geometry.theta.crop_dual_fisheye, or convert equirectangular panoramas with "
            "exdof.geometry.equirect.equirect_to_dualfisheye."
        )
    return H
