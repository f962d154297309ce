"""The dataset format on disk: zarr v3 episodes, each committed atomically, with checksums.

Why zarr v3 (not HDF5): an episode is a directory of independently compressed chunks, so
appending frames never rewrites earlier ones, a crash cannot corrupt a file that other episodes
share, chunks read concurrently from many DataLoader workers without locks, and the same layout
works on object stores when users outgrow a disk. Chunks of 8 frames give random access to any
frame (decoding one chunk) and read a training window in one or two chunks. Images are
compressed by blosc-lz4 without shuffling: on simulator frames it keeps 72% of the raw size
and decodes a chunk in 0.03 ms, where zstd keeps 52% at 0.23 ms and bit-shuffling made both
larger and slower; decoding, not disk, is what limits training on small machines.
:class:`ChunkReader` reads image chunks straight from their files (the zarr v3 chunk layout)
and is what the training pipeline uses; it is 5-10x faster than slicing through zarr.

Layout::

    DIR/
      dataset.json                 format, version, robot ("wheeled" or "arm"), camera model
                                   (DualFisheye.to_dict: size, fov, lens, T_l), T_c, rate_hz,
                                   provenance; ``carry`` (a carried object's settings) if any
      episodes/
        <name>.zarr/               one committed episode (a zarr v3 group)
          images      (T, H, 2H, 3) uint8   chunks of 8 frames, blosc-lz4 (no shuffle)
          t           (T,) float64          seconds from the episode start
          camera_pose (T, 4, 4) float64     T_world_from_camera (camera body frame in the world)
          commands    (T, 2) float32        wheeled: (v, omega) applied after each frame
          base_pose   (T, 3) float64        wheeled: planar (x, y, yaw) of the base (in the
                                            carried object's frame where the dataset's
                                            ``carry`` is set: exdof.sim.carry)
          focus       (T, 3) float64        optional: a point to look at (a carried object's
                                            centre) in the camera body frame, m
          joints      (T, 6) float64        arm: joint angles, rad
          mask        (H, 2H) bool          static robot-body mask (True: the robot's pixels)
          attrs: {"world", "frames", "checksums": {array: sha256 of its bytes}, ...}
        .<name>.zarr.partial/      an episode being written (or whose writer crashed): ignored

An episode is written under its ``.partial`` name and renamed when complete, so a crash loses
at most the episode in progress. ``check_dataset`` recomputes every checksum.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exdof.errors import DatasetError

__all__ = [
    "FORMAT",
    "VERSION",
    "camera_meta",
    "camera_from_meta",
    "ChunkReader",
    "DatasetError",
    "DatasetWriter",
    "Dataset",
    "Episode",
    "check_dataset",
]

FORMAT = "exdof-dataset"
VERSION = 1
#: Per-frame arrays: name -> (dtype, per-frame shape given H).
FRAME_ARRAYS = {
    "images": ("uint8", lambda H: (H, 2 * H, 3)),
    "t": ("float64", lambda H: ()),
    "camera_pose": ("float64", lambda H: (4, 4)),
    "commands": ("float32", lambda H: (2,)),
    "base_pose": ("float64", lambda H: (3,)),
    "joints": ("float64", lambda H: (6,)),
    "focus": ("float64", lambda H: (3,)),
}
REQUIRED = ("images", "t", "camera_pose")
#: Frames per image chunk: a training window of 9 frames touches one or two chunks (one read
#: each) while a single frame still decodes in well under a millisecond.
IMAGE_CHUNK = 8


def camera_meta(cam) -> dict[str, Any]:
    """The ``camera`` entry of ``dataset.json`` for a :class:`~exdof.geometry.DualFisheye`: its
    :meth:`~exdof.geometry.DualFisheye.to_dict` (``size``, ``fov``, ``lens``, ``T_l`` and, for a
    Kannala-Brandt lens, ``lens_params``)."""
    return cam.to_dict()


def camera_from_meta(meta: dict[str, Any]):
    """The :class:`~exdof.geometry.DualFisheye` of a ``camera`` entry (inverse of :func:`camera_meta`),
    by :meth:`~exdof.geometry.DualFisheye.from_dict`; a bad entry is a :class:`DatasetError`."""
    from exdof.geometry import DualFisheye

    try:
        return DualFisheye.from_dict(meta)
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"camera entry {meta!r} is not a valid camera model ({exc})") from exc


def _zarr():
    import zarr  # imported lazily: only data code needs it

    return zarr


def _checksum(arr) -> str:
    h = hashlib.sha256()
    for k in range(arr.shape[0]) if arr.ndim and arr.shape[0] else [None]:
        h.update(np.ascontiguousarray(arr[k] if k is not None else arr[...]).tobytes())
    return h.hexdigest()


class _EpisodeWriter:
    def __init__(self, root: Path, name: str, size: int, arrays: tuple[str, ...], attrs: dict[str, Any]) -> None:
        zarr = _zarr()
        from zarr.codecs import BloscCodec

        self.final = root / "episodes" / f"{name}.zarr"
        self.partial = root / "episodes" / f".{name}.zarr.partial"
        if self.partial.exists():
            shutil.rmtree(self.partial)  # a crashed earlier attempt
        self.group = zarr.open_group(store=str(self.partial), mode="w")
        self.size, self.attrs = size, dict(attrs)
        self.arrays = {}
        self.hashes = {}
        for a in arrays:
            dtype, shape = FRAME_ARRAYS[a]
            s = shape(size)
            chunks = (IMAGE_CHUNK, *s) if a == "images" else (1024, *s)
            if a == "images":
                codec = BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle", typesize=1)
            else:
                codec = BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
            self.arrays[a] = self.group.create_array(
                a,
                shape=(0, *s),
                chunks=chunks,
                dtype=dtype,
                compressors=codec,
                config={"write_empty_chunks": True},  # every chunk has a file: a missing one is damage
            )
            self.hashes[a] = hashlib.sha256()
        self.frames = 0
        self._buffers: dict[str, list[np.ndarray]] = {a: [] for a in arrays}

    def append(self, **frame: np.ndarray) -> None:
        """Append one frame: every array of the episode, as its per-frame shape."""
        missing = set(self.arrays) - set(frame)
        if missing:
            raise DatasetError(f"episode {self.final.name}: frame {self.frames} lacks {sorted(missing)}")
        for a, value in frame.items():
            if a not in self.arrays:
                raise DatasetError(f"episode {self.final.name}: unknown array {a!r}")
            dtype, shape = FRAME_ARRAYS[a]
            v = np.asarray(value, dtype=dtype)
            if v.shape != shape(self.size):
                want = shape(self.size)
                raise DatasetError(
                    f"episode {self.final.name}: {a} of frame {self.frames} has shape {v.shape}, not {want}"
                )
            if a != "images" and not np.isfinite(v).all():
                raise DatasetError(f"episode {self.final.name}: {a} of frame {self.frames} is not finite")
            self._buffers[a].append(v)
        self.frames += 1
        if self.frames % IMAGE_CHUNK == 0:
            self._flush("images")
        if self.frames % 1024 == 0:
            self._flush()

    def _flush(self, only: str | None = None) -> None:
        for a, buf in self._buffers.items():
            if buf and (only is None or a == only):
                block = np.stack(buf)
                self.arrays[a].append(block, axis=0)
                for row in block:
                    self.hashes[a].update(np.ascontiguousarray(row).tobytes())
                buf.clear()

    def commit(self, mask: np.ndarray | None = None) -> Path:
        """Finish the episode: checksums, the static mask, then the atomic rename."""
        self._flush()
        checksums = {a: h.hexdigest() for a, h in self.hashes.items()}
        if mask is not None:
            m = np.asarray(mask, dtype=bool)
            if m.shape != (self.size, 2 * self.size):
                raise DatasetError(f"episode {self.final.name}: mask has shape {m.shape}")
            arr = self.group.create_array("mask", shape=m.shape, dtype="bool", chunks=m.shape)
            arr[...] = m
            checksums["mask"] = hashlib.sha256(np.ascontiguousarray(m).tobytes()).hexdigest()
        self.group.attrs.update({**self.attrs, "frames": self.frames, "checksums": checksums})
        if self.final.exists():
            raise DatasetError(f"episode {self.final} exists already")
        os.replace(self.partial, self.final)
        return self.final


class DatasetWriter:
    """Creates a dataset (or opens one to add episodes: resumable) and writes its episodes.

    Args:
        root: the dataset folder.
        meta: ``robot`` (``"wheeled"`` or ``"arm"``), ``camera`` (a
            :class:`~exdof.geometry.DualFisheye` or its :meth:`~exdof.geometry.DualFisheye.to_dict`:
            ``size``, ``fov``, ``lens``, ``T_l``), ``T_c`` (4x4 or None), ``rate_hz`` and
            ``provenance``. Reopening a dataset with different metadata (other than provenance)
            is an error.
    """

    def __init__(self, root: str | Path, meta: dict[str, Any]) -> None:
        self.root = Path(root)
        for key in ("robot", "camera", "rate_hz"):
            if key not in meta:
                raise DatasetError(f"dataset metadata needs {key!r}")
        (self.root / "episodes").mkdir(parents=True, exist_ok=True)
        path = self.root / "dataset.json"
        meta = {"format": FORMAT, "version": VERSION, **meta}
        if not isinstance(meta["camera"], dict):
            meta["camera"] = camera_meta(meta["camera"])
        if path.exists():
            old = json.loads(path.read_text())
            same = {k: v for k, v in old.items() if k != "provenance"} == {
                k: v for k, v in json.loads(json.dumps(meta)).items() if k != "provenance"
            }
            if not same:
                raise DatasetError(f"{path} describes another dataset (robot, camera or rate differ)")
        else:
            tmp = path.with_suffix(".json.partial")
            tmp.write_text(json.dumps(meta, indent=2))
            os.replace(tmp, path)
        self.meta = json.loads(path.read_text())

    def has_episode(self, name: str) -> bool:
        return (self.root / "episodes" / f"{name}.zarr").exists()

    def episode(self, name: str, arrays: tuple[str, ...], **attrs: Any) -> _EpisodeWriter:
        """A writer for episode ``name`` with per-frame ``arrays`` (see :data:`FRAME_ARRAYS`)."""
        if not all(a in FRAME_ARRAYS for a in arrays) or not set(REQUIRED) <= set(arrays):
            raise DatasetError(f"episode arrays must include {REQUIRED} and come from {sorted(FRAME_ARRAYS)}")
        if self.has_episode(name):
            raise DatasetError(f"episode {name} exists already in {self.root}")
        return _EpisodeWriter(self.root, name, int(self.meta["camera"]["size"]), tuple(arrays), attrs)


@dataclass
class Episode:
    """A committed episode (arrays read lazily, frame by frame)."""

    path: Path
    group: Any

    @property
    def name(self) -> str:
        return self.path.name.removesuffix(".zarr")

    def __len__(self) -> int:
        return int(self.group.attrs["frames"])

    def __getitem__(self, key: str):
        return self.group[key]

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    def keys(self) -> list[str]:
        return sorted(self.group.array_keys())


class ChunkReader:
    """Fast frame reads of one per-frame array: decodes whole chunks straight from their files.

    zarr v3 stores chunk ``k`` of a ``(T, ...)`` array chunked along frames at ``<array>/c/k/0/...``
    (the default chunk-key encoding); for the codec chain ``bytes`` + ``blosc`` this reader
    decompresses it with one call and skips zarr's per-read machinery. Other layouts (another
    codec, sharding) fall back to zarr slicing. Errors name the episode and the chunk file.

    Args:
        episode: the episode (its path and zarr group).
        key: the array, e.g. ``"images"``.
    """

    def __init__(self, episode: Episode, key: str) -> None:
        self.episode, self.key = episode, key
        self.array = episode[key]
        self.shape = tuple(self.array.shape)
        self.dtype = np.dtype(str(self.array.dtype))
        self.chunk = int(self.array.chunks[0])
        self.dir = episode.path / key / "c"
        meta = json.loads((episode.path / key / "zarr.json").read_text())
        codecs = [c["name"] for c in meta.get("codecs", [])]
        enc = meta.get("chunk_key_encoding", {})
        self.fast = (
            codecs == ["bytes", "blosc"]
            and enc.get("name") == "default"
            and enc.get("configuration", {}).get("separator", "/") == "/"
            and self.dtype.itemsize == 1  # no byte order to handle
            and all(c == s for c, s in zip(self.array.chunks[1:], self.shape[1:], strict=True))
        )
        self._blosc = None
        self._cache: tuple[int, np.ndarray] | None = None

    def _decode(self, k: int) -> np.ndarray:
        if self._cache is not None and self._cache[0] == k:
            return self._cache[1]
        path = self.dir.joinpath(str(k), *("0" for _ in self.shape[1:]))
        where = f"episode {self.episode.name}, {self.key} chunk {k} ({path})"
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(f"{where}: the chunk file is missing") from None
        if self._blosc is None:
            from numcodecs import Blosc

            self._blosc = Blosc()
        try:
            out = np.frombuffer(self._blosc.decode(raw), dtype=self.dtype)
            out = out.reshape(self.chunk, *self.shape[1:])
        except Exception as exc:
            raise DatasetError(f"{where}: cannot be decoded ({type(exc).__name__}: {exc})") from exc
        self._cache = (k, out)
        return out

    def read(self, start: int, stop: int, step: int = 1) -> np.ndarray:
        """Frames ``start:stop:step`` as a new array ``(n, ...)``."""
        if not 0 <= start < stop <= self.shape[0]:
            raise DatasetError(
                f"episode {self.episode.name}: frames {start}-{stop} outside the {self.shape[0]} frames of {self.key}"
            )
        if not self.fast:
            try:
                return np.asarray(self.array[start:stop:step])
            except Exception as exc:
                raise DatasetError(
                    f"episode {self.episode.name}: {self.key} frames {start}-{stop} cannot be read "
                    f"({type(exc).__name__}: {exc})"
                ) from exc
        frames = range(start, stop, step)
        out = np.empty((len(frames), *self.shape[1:]), dtype=self.dtype)
        c = self.chunk
        i = 0
        while i < len(frames):
            k = frames[i] // c
            j = i
            while j < len(frames) and frames[j] // c == k:
                j += 1
            block = self._decode(k)
            out[i:j] = block[frames[i] - k * c : frames[j - 1] - k * c + 1 : step]
            i = j
        return out


class Dataset:
    """A dataset folder: its metadata and committed episodes (partial ones are ignored)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        path = self.root / "dataset.json"
        if not path.exists():
            raise DatasetError(f"{self.root} is not an exdof dataset: no dataset.json")
        try:
            self.meta = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{path} is not valid JSON ({exc})") from exc
        if self.meta.get("format") != FORMAT:
            raise DatasetError(f"{path}: format is {self.meta.get('format')!r}, expected {FORMAT!r}")
        self.episode_paths = sorted(p for p in (self.root / "episodes").glob("*.zarr") if not p.name.startswith("."))

    def __len__(self) -> int:
        return len(self.episode_paths)

    def episode(self, i: int) -> Episode:
        path = self.episode_paths[i]
        try:
            group = _zarr().open_group(store=str(path), mode="r")
        except Exception as exc:
            raise DatasetError(f"cannot open episode {path} ({type(exc).__name__}: {exc})") from exc
        return Episode(path, group)

    def digest(self) -> str:
        """SHA-256 over every committed episode's name and recorded checksums (from their
        metadata; the arrays are not read): equal digests mean the same data, bit for bit."""
        h = hashlib.sha256()
        for i, path in enumerate(self.episode_paths):
            sums = self.episode(i).attrs.get("checksums", {})
            h.update(json.dumps([path.name, sorted(sums.items())]).encode())
        return h.hexdigest()

    @property
    def partial(self) -> list[Path]:
        return sorted((self.root / "episodes").glob(".*.zarr.partial"))


def check_dataset(root: str | Path) -> tuple[list[str], list[str]]:
    """Verify every episode of a dataset: returns ``(problems, notes)``; ``problems`` names each
    corrupt or missing piece by episode and array (empty: the dataset is sound). Episodes left
    partial by a crashed writer are notes, not problems: they were never committed."""
    problems: list[str] = []
    ds = Dataset(root)
    notes = [f"{p.name}: an episode that was never committed (crashed or running writer); ignored" for p in ds.partial]
    for i, path in enumerate(ds.episode_paths):
        where = f"episode {path.name}"
        try:
            ep = ds.episode(i)
            attrs = ep.attrs
            sums = attrs["checksums"]
            frames = int(attrs["frames"])
        except (DatasetError, KeyError) as exc:
            problems.append(f"{where}: unreadable metadata ({exc})")
            continue
        for a in REQUIRED:
            if a not in sums:
                problems.append(f"{where}: missing array {a!r}")
        for a, digest in sums.items():
            try:
                arr = ep[a]
                if a != "mask" and arr.shape[0] != frames:
                    problems.append(f"{where}: {a} has {arr.shape[0]} frames, the episode {frames}")
                    continue
                got = (
                    hashlib.sha256(np.ascontiguousarray(arr[...]).tobytes()).hexdigest()
                    if a == "mask"
                    else _checksum(arr)
                )
            except Exception as exc:  # a missing or undecodable chunk
                problems.append(f"{where}: {a} cannot be read ({type(exc).__name__}: {exc})")
                continue
            if got != digest:
                problems.append(f"{where}: {a} does not match its checksum (corrupt data under {path / a})")
    return problems, notes
