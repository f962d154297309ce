"""Importers: the formats real 360-camera datasets come in, into exdof's dataset format.

- ``gnm``: GNM / ViNT / NoMaD-style trajectory folders: numbered images ``0.jpg, 1.jpg, ...``
  and ``traj_data.pkl`` with ``position`` ``(T, 2)`` and ``yaw`` ``(T,)``, read through a
  restricted unpickler (plain containers and numpy arrays only, never arbitrary objects).
- ``theta``: a raw Theta-style dual-fisheye video (or a folder of frames) plus a CSV with one row
  per frame: ``timestamp, v, omega`` (seconds, m/s, rad/s); frames are cropped through
  :mod:`exdof.geometry.theta`; base poses are integrated from the commands.
- ``equirect``: equirectangular 360 images or video plus the same optional CSV, converted
  through :mod:`exdof.geometry.equirect`.

Images of any source layout end as ``(size, 2 size, 3)`` uint8 dual-fisheye frames. Each source
(trajectory folder, video) becomes one episode; a source already imported is skipped.
"""

from __future__ import annotations

import csv
import io
import math
import pickle
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from exdof.data.store import DatasetError, DatasetWriter, camera_meta
from exdof.errors import ConfigError, ImageFileError
from exdof.geometry import DualFisheye, integrate_unicycle, planar_to_pose
from exdof.geometry.equirect import equirect_to_dualfisheye
from exdof.geometry.theta import THETA_S_1280x720, ThetaLayout, crop_dual_fisheye
from exdof.images import read_image
from exdof.provenance import provenance

__all__ = [
    "RestrictedUnpickler",
    "commands_from_poses",
    "import_equirect",
    "import_gnm",
    "import_theta",
    "load_pickle",
    "planar_camera_pose",
    "to_dualfisheye",
]

#: The importers' defaults: pixels per lens, the frame rate in Hz when the source has no times,
#: and the camera's height above the base in m (``T_c``).
IMPORT_SIZE = 128
IMPORT_RATE_HZ = 3.0
CAMERA_HEIGHT = 0.9

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm")


# ----------------------------------------------------------------------------- safe pickles
class RestrictedUnpickler(pickle.Unpickler):
    """Unpickles plain containers (dict, list, tuple, set), numbers, strings and numpy arrays
    only: any other class or function in the stream is refused, so a crafted ``.pkl`` cannot run
    code."""

    ALLOWED: frozenset[tuple[str, str]] = frozenset(
        {
            ("builtins", "dict"),
            ("builtins", "list"),
            ("builtins", "tuple"),
            ("builtins", "set"),
            ("builtins", "frozenset"),
            ("builtins", "complex"),
            ("collections", "OrderedDict"),
            ("numpy", "ndarray"),
            ("numpy", "dtype"),
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "scalar"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy._core.multiarray", "scalar"),
            ("numpy", "float64"),
            ("numpy", "float32"),
            ("numpy", "int64"),
        }
    )

    def find_class(self, module: str, name: str):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused to unpickle {module}.{name}: only containers and numpy arrays")


def load_pickle(path: str | Path):
    """Load a pickle through :class:`RestrictedUnpickler`, with a clear error naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return RestrictedUnpickler(io.BufferedReader(f)).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
        raise DatasetError(f"{path}: {exc}") from exc


# ----------------------------------------------------------------------------- helpers
def _numbered_images(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and re.fullmatch(r"\d+", p.stem)]
    return sorted(files, key=lambda p: int(p.stem))


def to_dualfisheye(img: torch.Tensor, size: int, source: str, layout: ThetaLayout | None = None) -> np.ndarray:
    """A ``(3, h, w)`` uint8 frame in layout ``source`` -> ``(size, 2 size, 3)`` uint8."""
    x = img[None].float()
    if source == "dualfisheye":
        h, w = x.shape[-2:]
        if w != 2 * h:
            raise DatasetError(f"a dual-fisheye frame must be twice as wide as high, got {w}x{h}")
        cam = DualFisheye(size)
        out = F.interpolate(x, size=(size, 2 * size), mode="bilinear", antialias=True, align_corners=False)
        out = out * cam.circle_mask().to(out.dtype)
    elif source == "theta":
        lay = layout or THETA_S_1280x720
        if tuple(x.shape[-1:-3:-1]) != tuple(lay.frame_size):
            lay = lay.scaled(x.shape[-1], x.shape[-2])
        out = crop_dual_fisheye(x, size, lay)
    elif source == "equirect":
        out = equirect_to_dualfisheye(x, DualFisheye(size))
    else:
        raise ConfigError(f"unknown image layout {source!r}: use dualfisheye, theta or equirect")
    return out[0].round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()


def planar_camera_pose(base: np.ndarray, T_c: np.ndarray) -> np.ndarray:
    """Planar base poses ``(T, 3)`` and the camera mount -> ``T_world_from_camera`` ``(T, 4, 4)``."""
    return planar_to_pose(torch.from_numpy(np.asarray(base, dtype=np.float64))).numpy() @ T_c


def commands_from_poses(base: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """(v, omega) that carry each planar pose to the next (the last repeats), from exact arcs."""
    d = np.diff(base, axis=0)
    dyaw = (d[:, 2] + math.pi) % (2 * math.pi) - math.pi
    heading = base[:-1, 2] + 0.5 * dyaw
    chord = d[:, 0] * np.cos(heading) + d[:, 1] * np.sin(heading)
    half = 0.5 * dyaw
    sinc = np.where(np.abs(half) < 1e-6, 1.0, np.sin(half) / np.where(half == 0, 1.0, half))
    v, w = chord / sinc / dt, dyaw / dt
    cmd = np.stack([v, w], -1)
    return np.concatenate([cmd, cmd[-1:]], 0) if len(cmd) else np.zeros((len(base), 2))


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``timestamp, v, omega`` rows (a header line is allowed) -> times ``(T,)``, commands ``(T, 2)``."""
    rows = []
    with path.open(newline="") as f:
        for i, row in enumerate(csv.reader(f)):
            if not row or row[0].strip().startswith("#"):
                continue
            try:
                rows.append([float(c) for c in row[:3]])
            except ValueError:
                if i == 0:
                    continue  # the header
                raise DatasetError(f"{path}, line {i + 1}: expected numbers 'timestamp, v, omega', got {row}") from None
    arr = np.asarray(rows, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise DatasetError(f"{path}: expected rows of 'timestamp, v, omega'")
    if not np.isfinite(arr).all():
        bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise DatasetError(f"{path}: row {bad + 1} is not finite: {arr[bad].tolist()}")
    return arr[:, 0] - arr[0, 0], arr[:, 1:]


def _frames(src: Path) -> Iterator[torch.Tensor]:
    """Frames of a video file or an image folder, as ``(3, h, w)`` uint8."""
    import imageio.v3 as iio

    if src.is_dir():
        files = _numbered_images(src) or sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        for p in files:
            yield read_image(p)
    elif src.suffix.lower() in VIDEO_SUFFIXES:
        try:
            for frame in iio.imiter(src):
                yield torch.from_numpy(np.ascontiguousarray(frame[..., :3])).permute(2, 0, 1)
        except Exception as exc:
            raise ImageFileError(f"cannot read video {src} ({type(exc).__name__}: {exc})") from exc
    else:
        raise DatasetError(f"{src}: expected a folder of frames or a video ({', '.join(VIDEO_SUFFIXES)})")


def _meta(size: int, rate_hz: float, T_c: np.ndarray, source: str) -> dict:
    return {
        "robot": "wheeled",
        "camera": camera_meta(DualFisheye(size)),
        "T_c": T_c.tolist(),
        "T_flange_camera": None,
        "rate_hz": rate_hz,
        "provenance": provenance(source=source),
    }


def _default_T_c(height: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = height
    return T


# ----------------------------------------------------------------------------- importers
def import_gnm(
    src: str | Path,
    out: str | Path,
    size: int = IMPORT_SIZE,
    rate_hz: float = IMPORT_RATE_HZ,
    layout: str = "dualfisheye",
    camera_height: float = CAMERA_HEIGHT,
) -> list[str]:
    """Import GNM-style trajectory folders under ``src`` (``src`` itself may be one) into ``out``.

    Args:
        layout: what the images are: ``dualfisheye`` (W = 2H), ``theta`` (raw frames) or
            ``equirect``.
        rate_hz: the recording rate (GNM folders do not store times).
        camera_height: camera above the base, m (``T_c``).

    Returns:
        The names of the episodes written (folders already imported are skipped).
    """
    src = Path(src)
    folders = [src] if (src / "traj_data.pkl").exists() else sorted(p.parent for p in src.rglob("traj_data.pkl"))
    if not folders:
        raise DatasetError(f"no GNM trajectory folder (with traj_data.pkl) under {src}")
    T_c = _default_T_c(camera_height)
    writer = DatasetWriter(out, _meta(size, rate_hz, T_c, f"gnm:{src}"))
    written = []
    for folder in folders:
        name = "gnm-" + re.sub(r"[^A-Za-z0-9_.-]+", "-", str(folder.relative_to(src.parent)))
        if writer.has_episode(name):
            continue
        data = load_pickle(folder / "traj_data.pkl")
        if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
            raise DatasetError(f"{folder / 'traj_data.pkl'}: needs 'position' (T, 2) and 'yaw' (T,)")
        pos = np.asarray(data["position"], dtype=np.float64)
        yaw = np.asarray(data["yaw"], dtype=np.float64).reshape(-1)
        images = _numbered_images(folder)
        if pos.ndim != 2 or pos.shape[1] != 2 or len(pos) != len(yaw) or len(images) != len(yaw):
            raise DatasetError(
                f"{folder}: {len(images)} images, position {pos.shape}, yaw {yaw.shape}: they must agree (T, 2), (T,)"
            )
        if not (np.isfinite(pos).all() and np.isfinite(yaw).all()):
            raise DatasetError(f"{folder / 'traj_data.pkl'}: position or yaw is not finite")
        base = np.concatenate([pos, yaw[:, None]], 1)
        t = np.arange(len(base)) / rate_hz
        commands = commands_from_poses(base, np.full(max(1, len(base) - 1), 1.0 / rate_hz))
        cams = planar_camera_pose(base, T_c)
        ep = writer.episode(name, ("images", "t", "camera_pose", "commands", "base_pose"), source=str(folder))
        for k, p in enumerate(images):
            ep.append(
                images=to_dualfisheye(read_image(p), size, layout),
                t=t[k],
                camera_pose=cams[k],
                commands=commands[k],
                base_pose=base[k],
            )
        ep.commit()
        written.append(name)
    return written


def _import_video_like(
    src: Path,
    out: str | Path,
    csv_path: str | Path | None,
    kind: str,
    size: int = IMPORT_SIZE,
    rate_hz: float = IMPORT_RATE_HZ,
    camera_height: float = CAMERA_HEIGHT,
    theta_layout: ThetaLayout | None = None,
) -> list[str]:
    """Import one video or frame folder ``src`` of layout ``kind`` (``theta`` or ``equirect``)."""
    csv_path = Path(csv_path) if csv_path else None
    T_c = _default_T_c(camera_height)
    writer = DatasetWriter(out, _meta(size, rate_hz, T_c, f"{kind}:{src}"))
    name = f"{kind}-" + re.sub(r"[^A-Za-z0-9_.-]+", "-", src.stem if src.is_file() else src.name)
    if writer.has_episode(name):
        return []
    arrays = ("images", "t", "camera_pose", "commands", "base_pose") if csv_path else ("images", "t", "camera_pose")
    if csv_path:
        t, commands = _read_csv(csv_path)
        dt = np.diff(t)
        if (dt <= 0).any():
            raise DatasetError(f"{csv_path}: timestamps must increase (row {int(np.argmax(dt <= 0)) + 2})")
        v, w = torch.from_numpy(commands[:-1, 0]), torch.from_numpy(commands[:-1, 1])
        base = integrate_unicycle(v, w, torch.from_numpy(dt)).numpy() if len(t) > 1 else np.zeros((1, 3))
        cams = planar_camera_pose(base, T_c)
    ep = writer.episode(name, arrays, source=str(src))
    n = 0
    for k, frame in enumerate(_frames(src)):
        if csv_path and k >= len(t):
            break  # more frames than rows: the CSV decides the episode's length
        extra = {"commands": commands[k], "base_pose": base[k]} if csv_path else {}
        pose = cams[k] if csv_path else T_c
        ep.append(
            images=to_dualfisheye(frame, size, kind, theta_layout),
            t=t[k] if csv_path else k / rate_hz,
            camera_pose=pose,
            **extra,
        )
        n += 1
    if csv_path and n < len(t):
        raise DatasetError(f"{src}: {n} frames but {csv_path} has {len(t)} rows")
    ep.commit()
    return [name]


def import_theta(
    src: str | Path,
    out: str | Path,
    csv_path: str | Path | None = None,
    size: int = IMPORT_SIZE,
    rate_hz: float = IMPORT_RATE_HZ,
    layout: ThetaLayout | None = None,
    camera_height: float = CAMERA_HEIGHT,
) -> list[str]:
    """Import a raw Theta-style video or frame folder ``src`` (+ a ``timestamp, v, omega`` CSV)."""
    return _import_video_like(Path(src), out, csv_path, "theta", size, rate_hz, camera_height, layout)


def import_equirect(src: str | Path, out: str | Path, csv_path: str | Path | None = None, **options) -> list[str]:
    """Import equirectangular 360 images or video ``src`` (+ an optional ``timestamp, v, omega`` CSV).

    ``options``: ``size``, ``rate_hz`` and ``camera_height``, as for :func:`import_theta`.
    """
    return _import_video_like(Path(src), out, csv_path, "equirect", **options)
