"""Datasets in the LeRobot format (v3.0), both ways, written and read with pyarrow and FFmpeg.

LeRobot (``lerobot`` 0.7) needs Python >= 3.12 and its own torch, so exdof does not import it:
it writes and reads the format itself, and a ``slow`` test proves every export with lerobot's own
``LeRobotDataset`` in a Python 3.12 environment it builds (tests/data/test_lerobot.py,
docs/datasets.md). Layout written (one chunk, one file per kind; episodes concatenated)::

    DIR/
      meta/info.json                          codebase_version v3.0, fps, features, totals
      meta/stats.json                         min/max/mean/std/count/q01..q99 per feature
      meta/tasks.parquet                      one task: "reach the goal view"
      meta/episodes/chunk-000/file-000.parquet  per episode: length, frame range, video span,
                                              its stats (stats/<key>/<stat>)
      meta/exdof.json                         exdof's own: mode, camera model, T_c, the source
                                              dataset, each episode's virtual rotation (gs+)
      data/chunk-000/file-000.parquet         per frame: state, action, timestamp, indices
      videos/observation.images.dualfisheye/chunk-000/file-000.mp4   H.264, crf 10, yuv444p

Video: H.264 at crf 10 in full colour (yuv444p): 64 px views come back at 42-45 dB PSNR, where
yuv420p (``pix_fmt``, for players that need it: browsers) halves the colour resolution and gives
32-36 dB on the simulator's views.

Features: ``observation.images.dualfisheye`` (video, ``(H, 2H, 3)``, front lens left),
``observation.state`` (float64 ``(6,)``: the camera body frame in the world, ``(x, y, z, roll,
pitch, yaw)``, m and rad), ``action`` (float64 ``(6,)``: the next frame's camera pose in this
one's, the 6-DoF action of exdof's convention; zeros on an episode's last frame), and
``observation.base_pose`` (``(3,)`` planar ``x, y, yaw``; wheeled data) or ``observation.joints``
(``(6,)`` rad; arm data).

Modes: ``gs-`` (wheeled data as recorded), ``gs+`` (each episode virtually rotated by one uniform
random rotation: its video by VCR, its poses and actions expanded, ``T_a = T^-1 T_c^-1 T_ad T_c
T``), ``arm`` (arm data).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from exdof.data.store import Dataset, DatasetWriter, camera_from_meta, camera_meta
from exdof.errors import ConfigError, DatasetError, MissingFileError
from exdof.geometry import (
    DualFisheye,
    integrate_unicycle,
    matrix_to_rpy,
    pose_to_action,
    random_rotation,
    rpy_to_matrix,
)
from exdof.provenance import provenance

__all__ = [
    "CODEBASE_VERSION",
    "actions_of",
    "IMAGE_KEY",
    "MODES",
    "TASK",
    "export_lerobot",
    "import_lerobot",
    "pose_to_state",
    "state_to_pose",
    "write_lerobot",
]

CODEBASE_VERSION = "v3.0"
IMAGE_KEY = "observation.images.dualfisheye"
MODES = ("gs-", "gs+", "arm")
TASK = "reach the goal view"
_POSE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw"]
_DATA = "data/chunk-000/file-000.parquet"
_EPISODES = "meta/episodes/chunk-000/file-000.parquet"
_VIDEO = "videos/{key}/chunk-000/file-000.mp4"
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
#: pandas' metadata that makes "task" the index of tasks.parquet, as lerobot reads it.
_TASKS_PANDAS = {
    "index_columns": ["task"],
    "column_indexes": [
        {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": None}
    ],
    "columns": [
        {
            "name": "task_index",
            "field_name": "task_index",
            "pandas_type": "int64",
            "numpy_type": "int64",
            "metadata": None,
        },
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
    ],
    "creator": {"library": "pyarrow", "version": "exdof"},
    "pandas_version": "2.2.3",
}


# ---------------------------------------------------------------------- poses
def pose_to_state(T: np.ndarray) -> np.ndarray:
    """``T_world_from_camera`` ``(..., 4, 4)`` -> ``(x, y, z, roll, pitch, yaw)`` ``(..., 6)``."""
    T = torch.as_tensor(np.asarray(T, dtype=np.float64))
    return torch.cat([T[..., :3, 3], matrix_to_rpy(T[..., :3, :3])], -1).numpy()


def state_to_pose(s: np.ndarray) -> np.ndarray:
    """``(..., 6)`` ``(x, y, z, roll, pitch, yaw)`` -> ``(..., 4, 4)``."""
    s = torch.as_tensor(np.asarray(s, dtype=np.float64))
    T = torch.zeros(*s.shape[:-1], 4, 4, dtype=torch.float64)
    T[..., :3, :3] = rpy_to_matrix(s[..., 3:])
    T[..., :3, 3] = s[..., :3]
    T[..., 3, 3] = 1.0
    return T.numpy()


def actions_of(T: np.ndarray) -> np.ndarray:
    """``(T, 6)``: each frame's next camera pose ``T_world_from_camera`` ``(T, 4, 4)`` in its own
    frame, as a 6-DoF action (zeros on the last)."""
    T = torch.as_tensor(T)
    rel = torch.linalg.inv(T[:-1]) @ T[1:]
    out = torch.zeros(len(T), 6, dtype=torch.float64)
    out[:-1] = pose_to_action(rel)
    return out.numpy()


# ---------------------------------------------------------------------- writing
def _stats(x: np.ndarray, image: bool = False) -> dict[str, list]:
    """LeRobot's statistics of frames ``x`` ``(n, ...)``: per channel ``(3, 1, 1)`` for images
    (uint8 ``(n, H, W, 3)``, scaled to [0, 1]), per component for vectors; ``count`` is ``n``."""
    n = len(x)
    x = np.asarray(x, dtype=np.float64)
    x = x.reshape(-1, 3) / 255.0 if image else x.reshape(n, -1)
    q = np.quantile(x, _QUANTILES, axis=0)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    out.update({f"q{round(p * 100):02d}": v for p, v in zip(_QUANTILES, q, strict=True)})
    shape = (3, 1, 1) if image else (-1,)
    res = {k: np.asarray(v).reshape(shape).tolist() for k, v in out.items()}
    res["count"] = [n]
    return res


def _features(H: int, extra: dict[str, int], fps: int, pix_fmt: str) -> dict:
    feats = {
        IMAGE_KEY: {
            "dtype": "video",
            "shape": [H, 2 * H, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": H,
                "video.width": 2 * H,
                "video.codec": "h264",
                "video.pix_fmt": pix_fmt,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
                "is_depth_map": False,
            },
        },
        "observation.state": {"dtype": "float64", "shape": [6], "names": _POSE_NAMES},
        "action": {"dtype": "float64", "shape": [6], "names": _POSE_NAMES},
    }
    names = {"observation.base_pose": ["x", "y", "yaw"], "observation.joints": [f"joint_{i}" for i in range(6)]}
    for key, n in extra.items():
        feats[key] = {"dtype": "float64", "shape": [n], "names": names.get(key)}
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64")):
        feats[key] = {"dtype": dtype, "shape": [1], "names": None}
    feats["index"] = {"dtype": "int64", "shape": [1], "names": None}
    feats["task_index"] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def _frame_columns(ep: dict, e: int, first: int, fps: int) -> dict[str, np.ndarray]:
    """Episode ``e``'s per-frame columns (its first frame is the dataset's ``first``)."""
    T = len(ep["images"])
    per = {"observation.state": ep["state"], "action": ep["action"]}
    per.update({k: v for k, v in ep.items() if k.startswith("observation.")})
    frame = np.arange(T)
    return {
        **{k: np.asarray(v, dtype=np.float64).reshape(T, -1) for k, v in per.items()},
        "timestamp": (frame / fps).astype(np.float32),
        "frame_index": frame,
        "episode_index": np.full(T, e),
        "index": first + frame,
        "task_index": np.zeros(T, dtype=np.int64),
    }


def _episode_row(e: int, images: np.ndarray, columns: dict, first: int, fps: int) -> dict:
    """Episode ``e``'s row of ``meta/episodes``: its frames, its video span and its stats."""
    T = len(images)
    row = {
        "episode_index": e,
        "tasks": [TASK],
        "length": T,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": first,
        "dataset_to_index": first + T,
        f"videos/{IMAGE_KEY}/chunk_index": 0,
        f"videos/{IMAGE_KEY}/file_index": 0,
        f"videos/{IMAGE_KEY}/from_timestamp": first / fps,
        f"videos/{IMAGE_KEY}/to_timestamp": (first + T) / fps,
    }
    for k, v in columns.items():
        row.update({f"stats/{k}/{stat}": val for stat, val in _stats(v).items()})
    image_stats = {**_stats(images[:: max(1, T // 20)], image=True), "count": [T]}  # on a subsample, as lerobot
    row.update({f"stats/{IMAGE_KEY}/{stat}": val for stat, val in image_stats.items()})
    row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
    return row


def _write_tables(out: Path, data: dict[str, np.ndarray], rows: list[dict]) -> None:
    """``data/``, ``meta/episodes/`` and ``meta/tasks.parquet``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = []
    for v in data.values():
        flat = v.ndim == 2 and v.shape[1] > 0
        arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]) if flat else pa.array(v))
    schema = pa.schema([pa.field(k, a.type) for k, a in zip(data, arrays, strict=True)])
    for rel, table in ((_DATA, pa.Table.from_arrays(arrays, schema=schema)), (_EPISODES, pa.Table.from_pylist(rows))):
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, out / rel)
    tasks = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([TASK], pa.large_string())})
    pq.write_table(tasks.replace_schema_metadata({"pandas": json.dumps(_TASKS_PANDAS)}), out / "meta/tasks.parquet")


def _info(fps: int, features: dict, episodes: int, frames: int, robot_type: str) -> dict:
    return {
        "codebase_version": CODEBASE_VERSION,
        "fps": fps,
        "features": features,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "robot_type": robot_type,
        "splits": {"train": f"0:{episodes}"},
    }


def write_lerobot(
    out: str | Path,
    episodes: Iterator[dict],
    fps: int,
    size: int,
    robot_type: str,
    exdof_meta: dict,
    crf: int = 10,
    pix_fmt: str = "yuv444p",
) -> dict:
    """Write a LeRobot v3.0 dataset to ``out`` from ``episodes``: dicts of ``images`` ``(T, H, 2H,
    3)`` uint8, ``state`` and ``action`` ``(T, 6)``, optional ``observation.*`` arrays ``(T, n)``
    and ``meta`` (kept per episode in ``meta/exdof.json``). Returns ``info.json``'s contents."""
    import imageio.v2 as imageio

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out} exists and is not empty: give a new --out")
    if pix_fmt not in ("yuv420p", "yuv444p"):
        raise ConfigError(f"pix_fmt must be yuv444p (full colour) or yuv420p (plays in browsers), got {pix_fmt!r}")
    video = out / _VIDEO.format(key=IMAGE_KEY)
    video.parent.mkdir(parents=True, exist_ok=True)
    cols: dict[str, list] = {}
    rows, metas, sample = [], [], []
    n_total = 0
    if size % 2:
        raise ConfigError(f"H.264 needs an even frame height: views of {size} px per lens cannot be exported")
    opts = {"fps": fps, "codec": "libx264", "pixelformat": pix_fmt, "macro_block_size": 2}
    with imageio.get_writer(video, output_params=["-crf", str(crf), "-g", "2"], **opts) as writer:
        for e, ep in enumerate(episodes):
            images = np.asarray(ep["images"])
            for img in images:
                writer.append_data(np.ascontiguousarray(img))
            columns = _frame_columns(ep, e, n_total, fps)
            for k, v in columns.items():
                cols.setdefault(k, []).append(v)
            rows.append(_episode_row(e, images, columns, n_total, fps))
            metas.append(ep.get("meta", {}))
            sample.append(images[:: max(1, len(images) // 50)])
            n_total += len(images)
    if not rows:
        raise DatasetError("no episodes to export")
    data = {k: np.concatenate(v) for k, v in cols.items()}
    _write_tables(out, data, rows)
    stats = {k: _stats(v) for k, v in data.items()}
    stats[IMAGE_KEY] = {**_stats(np.concatenate(sample), image=True), "count": [n_total]}  # on a subsample
    (out / "meta/stats.json").write_text(json.dumps(stats, indent=1))
    extra = {k: int(v.shape[1]) for k, v in data.items() if k.startswith("observation.") and k != "observation.state"}
    info = _info(fps, _features(size, extra, fps, pix_fmt), len(rows), n_total, robot_type)
    (out / "meta/info.json").write_text(json.dumps(info, indent=4))
    (out / "meta/exdof.json").write_text(json.dumps({**exdof_meta, "episodes": metas}, indent=1))
    return info


def export_lerobot(
    data: str | Path,
    out: str | Path,
    mode: str = "gs-",
    repo_id: str | None = None,
    seed: int = 0,
    crf: int = 10,
    pix_fmt: str = "yuv444p",
) -> dict:
    """Export the exdof dataset ``data`` as a LeRobot v3.0 dataset in ``out`` (see the module
    docstring for ``mode``); ``gs+`` draws each episode's rotation from ``seed``. Returns
    ``info.json``'s contents."""
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
    ds = Dataset(data)
    robot = ds.meta.get("robot")
    if (mode == "arm") != (robot == "arm"):
        raise ConfigError(
            f"{data} holds {robot} data: export it with --mode {'arm' if robot == 'arm' else 'gs- or gs+'}"
        )
    if ds.meta.get("carry") is not None:
        raise DatasetError(
            f"{data} is a carried object's data (exdof.sim.carry): its odometry is the object's, which a "
            "LeRobot action cannot say; it trains ObjNet here and is not exported"
        )
    cam = camera_from_meta(ds.meta["camera"])
    fps = ds.meta.get("rate_hz")
    if fps is None or abs(fps - round(fps)) > 1e-9:
        raise DatasetError(f"{data}: LeRobot needs an integer frame rate, the dataset's is {fps} Hz")
    gen = torch.Generator().manual_seed(seed)

    def episodes() -> Iterator[dict]:
        from tqdm import tqdm

        for i in tqdm(range(len(ds)), desc="export", unit="episode"):
            ep = ds.episode(i)
            images = np.asarray(ep["images"][:])
            T = np.asarray(ep["camera_pose"][:], dtype=np.float64)
            meta = {"name": ep.name, "world": ep.attrs.get("world")}
            if mode == "gs+":
                R = random_rotation(generator=gen, dtype=torch.float64)
                x = torch.from_numpy(images).permute(0, 3, 1, 2)
                images = (
                    cam.rotate(x, R.to(torch.float32).expand(len(x), 3, 3)).permute(0, 2, 3, 1).contiguous().numpy()
                )
                T = T.copy()
                T[:, :3, :3] = T[:, :3, :3] @ R.numpy()  # the virtual camera's body frame
                meta["vcr_rotation"] = R.numpy().tolist()
            out_ep = {"images": images, "state": pose_to_state(T), "action": actions_of(T), "meta": meta}
            if "base_pose" in ep.keys():
                out_ep["observation.base_pose"] = np.asarray(ep["base_pose"][:], dtype=np.float64)
            if "joints" in ep.keys():
                out_ep["observation.joints"] = np.asarray(ep["joints"][:], dtype=np.float64)
            yield out_ep

    exdof_meta = {
        "mode": mode,
        "repo_id": repo_id or f"exdof/{Path(data).name}",
        "camera": ds.meta["camera"],
        "T_c": ds.meta.get("T_c"),
        "T_flange_camera": ds.meta.get("T_flange_camera"),
        "source": str(Path(data).resolve()),
        "seed": seed,
        "provenance": provenance(command="exdof data export lerobot"),
    }
    return write_lerobot(out, episodes(), round(fps), cam.size, robot or "wheeled", exdof_meta, crf, pix_fmt)


# ---------------------------------------------------------------------- reading
def _read_info(src: Path) -> dict:
    path = src / "meta/info.json"
    if not path.exists():
        raise MissingFileError(f"{src} is not a LeRobot dataset: no meta/info.json")
    info = json.loads(path.read_text())
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise DatasetError(
            f"{src} is LeRobot format {info.get('codebase_version')}: exdof reads v3.0 (convert older datasets with "
            "lerobot's convert_dataset_v21_to_v30)"
        )
    return info


def import_lerobot(
    src: str | Path,
    out: str | Path,
    camera: str = IMAGE_KEY,
    projection: str = "dualfisheye",
    odometry: str | None = None,
    base_velocity: str | None = None,
    size: int | None = None,
    camera_height: float = 0.9,
) -> list[str]:
    """Import a wheeled robot's LeRobot v3.0 dataset with a 360 camera into exdof's store ``out``
    (or an ``arm`` export of exdof's, as Arm data; a ``gs+`` export is refused: its views are
    already rotated).

    Args:
        camera: the video feature with the 360 view (``--camera KEY``).
        projection: ``dualfisheye`` (front lens left) or ``equirect`` frames.
        odometry: a ``(3,)`` feature of planar poses ``(x, y, yaw)`` (m, rad); or
        base_velocity: a ``(2,)`` feature of ``(v, omega)`` (m/s, rad/s) integrated from the origin.
            Without either, an export of exdof's (``meta/exdof.json``) is read with its own poses.
        size: pixels per lens (default: the video's height for dual-fisheye frames, 64 for
            equirectangular ones); camera_height: the camera's height above the floor (m),
            when the dataset does not say.

    Returns the names of the episodes written.
    """
    src = Path(src)
    info, ours = _check_source(src, camera, projection, odometry, base_velocity)
    own = ours is not None and odometry is None and base_velocity is None  # an export of exdof's
    mode = ours.get("mode") if own else "gs-"
    fps = float(info["fps"])
    keys = ("observation.state", "observation.base_pose") if own else (odometry, base_velocity)
    arm = mode in ("arm", "eval")
    wanted = ["episode_index", "timestamp", *(k for k in keys if k), *(["observation.joints"] if arm else [])]
    table = _read_parquets(src / "data", columns=[k for k in wanted if k in info["features"] or k in _INDEX_COLS])
    size = size or (_video_height(info["features"][camera]) if projection == "dualfisheye" else 64)
    meta, T_c = _store_meta(src, ours if own else None, arm, size, camera_height, fps)
    writer = DatasetWriter(out, meta)
    circle = DualFisheye(size).circle_mask().numpy()[..., None]
    groups = _episode_groups(np.asarray(table["episode_index"]))
    rows = _read_parquets(src / "meta/episodes")
    names = []
    for row, views in _episode_views(
        src, info, rows, camera, table, groups, lambda f: _view(f, size, projection, circle)
    ):
        e, n = int(row["episode_index"]), int(row["length"])
        sel = groups[e]
        t = np.asarray(table["timestamp"], dtype=np.float64)[sel]
        t = t - t[0]
        cam_pose, base, cmds = _episode_motion(table, sel, t, keys, own, T_c)
        if not (np.isfinite(cam_pose).all() and np.isfinite(t).all()):
            raise DatasetError(f"{src}: episode {e} has non-finite poses or timestamps")
        name = f"lerobot-ep{e:06d}"
        per = {"camera_pose": cam_pose}
        if arm:
            per["joints"] = _column(table, "observation.joints", sel, 6)
        else:
            per["commands"] = cmds
            if base is not None:
                per["base_pose"] = base
        ep = writer.episode(name, ("images", "t", *per), source=str(src), episode_index=e)
        for k in range(n):
            ep.append(images=views[k], t=t[k], **{a: v[k] for a, v in per.items()})
        ep.commit()
        names.append(name)
    return names


#: The per-frame columns every LeRobot dataset has.
_INDEX_COLS = ("episode_index", "timestamp", "frame_index", "index", "task_index")


def _video_height(feature: dict) -> int:
    """A video feature's frame height: its ``video.height``, else by its ``names``, else ``shape[0]``."""
    info = feature.get("info") or {}
    if "video.height" in info:
        return int(info["video.height"])
    names = feature.get("names") or []
    return int(feature["shape"][list(names).index("height")] if "height" in names else feature["shape"][0])


def _episode_groups(episode_index: np.ndarray) -> dict[int, np.ndarray]:
    """Rows of each episode, in file order (one pass)."""
    order = np.argsort(episode_index, kind="stable")
    eps, starts = np.unique(episode_index[order], return_index=True)
    return {int(e): rows for e, rows in zip(eps, np.split(order, starts[1:]), strict=True)}


def _episode_views(src: Path, info: dict, rows: list[dict], camera: str, table: dict, groups: dict, convert):
    """``(row, views)`` of every episode, each video file decoded once in a stream (one episode's
    views in memory at a time, converted by ``convert`` as they are decoded)."""
    import imageio.v3 as iio

    fps = float(info["fps"])
    spans = []
    for row in rows:
        e, n = int(row["episode_index"]), int(row["length"])
        sel = groups.get(e, np.zeros(0, dtype=int))
        if len(sel) != n:
            raise DatasetError(f"{src}: episode {e} has {len(sel)} frames in data/, {n} in its metadata")
        key = (int(row[f"videos/{camera}/chunk_index"]), int(row[f"videos/{camera}/file_index"]))
        t0 = float(np.asarray(table["timestamp"])[sel[0]]) if n else 0.0  # a video frame's time: from + t
        spans.append((key, round((row[f"videos/{camera}/from_timestamp"] + t0) * fps), n, row))
    spans.sort(key=lambda s: (s[0], s[1]))
    for key in dict.fromkeys(s[0] for s in spans):
        vid = src / info["video_path"].format(video_key=camera, chunk_index=key[0], file_index=key[1])
        if not vid.exists():
            raise MissingFileError(f"the LeRobot dataset's video {vid} is missing")
        todo = [s for s in spans if s[0] == key]
        frames = enumerate(iio.imiter(vid))
        k = -1
        for _, first, n, row in todo:
            views = []
            while len(views) < n:
                k, f = next(frames, (None, None))
                if k is None:
                    e = row["episode_index"]
                    raise DatasetError(f"{vid}: episode {e} needs frames {first}-{first + n}, the video ended")
                if k >= first:
                    views.append(convert(f[..., :3]))
            yield row, views


def _store_meta(src: Path, ours: dict | None, arm: bool, size: int, camera_height: float, fps: float):
    """``(dataset.json, T_c)`` of the import: an export's own camera and mounts, or a camera
    ``camera_height`` m up on the base."""
    if ours is not None:
        cam_meta, T_c = ours["camera"], (np.asarray(ours["T_c"]) if ours.get("T_c") else None)
    else:
        cam_meta, T_c = camera_meta(DualFisheye(size)), np.eye(4)
        T_c[2, 3] = camera_height
    meta = {
        "robot": "arm" if arm else "wheeled",
        "camera": {**cam_meta, "size": size},
        "T_c": None if T_c is None or arm else T_c.tolist(),
        "T_flange_camera": ours.get("T_flange_camera") if arm and ours else None,
        "rate_hz": fps,
        "provenance": provenance(source=f"lerobot:{src}"),
    }
    return meta, T_c


def _check_source(src: Path, camera: str, projection: str, odometry: str | None, velocity: str | None):
    """``(info, exdof.json or None)`` of a LeRobot dataset to import, after the checks (a ``gs+``
    export is refused: its views are rotated, its base poses are not the camera's)."""
    info = _read_info(src)
    feats = info["features"]
    if camera not in feats or feats[camera]["dtype"] != "video":
        videos = [k for k, f in feats.items() if f.get("dtype") == "video"]
        raise DatasetError(f"{src}: no video feature {camera!r} (its videos: {videos}); pass --camera KEY")
    if projection not in ("dualfisheye", "equirect"):
        raise ConfigError(f"projection must be dualfisheye or equirect, got {projection!r}")
    ours = json.loads((src / "meta/exdof.json").read_text()) if (src / "meta/exdof.json").exists() else None
    for key in (odometry, velocity):
        if key is not None and key not in feats:
            raise DatasetError(f"{src}: no feature {key!r}; its features: {sorted(feats)}")
    if odometry is None and velocity is None and ours is None:
        raise ConfigError("give the base's motion: --odometry KEY (x, y, yaw) or --base-velocity KEY (v, omega)")
    if ours is not None and ours.get("mode") == "gs+":
        raise ConfigError(
            f"{src} is a gs+ export: its views are already virtually rotated (its base poses are not the virtual "
            "camera's). Import its gs- export: training applies VCR itself"
        )
    if (
        ours is not None
        and ours.get("mode") == "eval"
        and odometry is None
        and velocity is None
        and "camera" not in ours
    ):
        raise ConfigError(f"{src} is an evaluation export of an older exdof: it does not record its camera model")
    return info, ours


def _episode_motion(table: dict, sel: np.ndarray, t: np.ndarray, keys: tuple, own: bool, T_c: np.ndarray | None):
    """``(camera poses (T, 4, 4), planar base poses (T, 3) or None, commands (T, 2))`` of an
    episode: from an exdof export's own state (``keys``: state, base pose), or from odometry or
    base velocities (``keys``: ``(odometry, velocity)``, one of them given) and the mount ``T_c``."""
    from exdof.data.importers import commands_from_poses, planar_camera_pose

    dt = np.maximum(np.diff(t), 1e-9)
    if own:
        cam_pose = state_to_pose(_column(table, keys[0], sel, 6))
        base = _column(table, keys[1], sel, 3) if keys[1] in table else None
        cmds = commands_from_poses(base, dt) if base is not None else np.zeros((len(sel), 2))
        return cam_pose, base, cmds
    odometry, velocity = keys
    if odometry is not None:
        base = _column(table, odometry, sel, 3)
    else:  # (v, omega) applied after each frame
        vw = torch.from_numpy(_column(table, velocity, sel, 2))
        base = integrate_unicycle(vw[:-1, 0], vw[:-1, 1], torch.from_numpy(np.diff(t))).numpy()
    return planar_camera_pose(base, T_c), base, commands_from_poses(base, dt)


def _view(img: np.ndarray, size: int, projection: str, circle: np.ndarray) -> np.ndarray:
    """A decoded frame as exdof's view ``(size, 2 size, 3)`` uint8."""
    from exdof.data.importers import to_dualfisheye

    if projection == "equirect" or img.shape[0] != size:
        return to_dualfisheye(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1), size, projection)
    return img * circle  # black outside the image circles, as exdof stores views (the codec rings there)


def _read_parquets(folder: Path, columns: list[str] | None = None) -> dict | list[dict]:
    """The parquet files of ``folder`` (``chunk-XXX/file-XXX.parquet``): ``data/`` as columns
    (only ``columns`` when given), ``meta/episodes/`` as rows without their stats."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = sorted(folder.glob("*/*.parquet"))
    if not paths:
        raise MissingFileError(f"{folder}: no parquet files (chunk-XXX/file-XXX.parquet)")
    if folder.name == "episodes":
        tables = [pq.read_table(p) for p in paths]
        tables = [t.select([c for c in t.column_names if not c.startswith("stats/")]) for t in tables]
        return pa.concat_tables(tables).to_pylist()
    table = pa.concat_tables([pq.read_table(p, columns=columns) for p in paths])
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}


def _column(table: dict, key: str, sel: np.ndarray, n: int) -> np.ndarray:
    """``(len(sel), n)`` float64 rows of feature ``key``; a clear error on wrong shapes or NaN."""
    if key not in table:
        raise DatasetError(f"no column {key!r} in the LeRobot data (columns: {sorted(table)})")
    col = table[key][sel]
    arr = (
        np.stack([np.asarray(v, dtype=np.float64) for v in col])
        if col.dtype == object
        else np.asarray(col, dtype=np.float64)
    )
    arr = arr.reshape(len(sel), -1)
    if arr.shape[1] != n:
        raise DatasetError(f"feature {key!r} has {arr.shape[1]} values per frame, expected {n}")
    if not np.isfinite(arr).all():
        bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise DatasetError(f"feature {key!r} is not finite at frame {bad}: {arr[bad].tolist()}")
    return arr
