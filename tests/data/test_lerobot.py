"""The LeRobot v3.0 format: exports round-trip through the importer (frames within the codec's
error, poses exact), gs+ actions are the expanded ones and its video the VCR'd frames, a
foreign dataset's base velocities integrate to its poses, errors name what is wrong, training
runs on an imported dataset; and (``slow``) lerobot's own LeRobotDataset opens each export in a
Python 3.12 environment this test builds."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from exdof.data import Dataset
from exdof.data.lerobot import IMAGE_KEY, export_lerobot, import_lerobot, write_lerobot
from exdof.errors import ConfigError, DatasetError, MissingFileError
from exdof.geometry import DualFisheye, expand_action, planar_to_pose, pose_to_action
from exdof.sim.collect import collect

SIZE = 64


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    collect("wheeled", ["wheeled/0", "wheeled/1"], 20, root / "gs", size=SIZE)
    collect("arm", ["arm/0"], 12, root / "arm", size=SIZE)
    return root


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return 10 * math.log10(255.0**2 / ((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean())


def _images(ds: Dataset, i: int) -> np.ndarray:
    return np.asarray(ds.episode(i)["images"][:])


def test_gs_minus_round_trip(data, tmp_path):
    export_lerobot(data / "gs", tmp_path / "lr", mode="gs-")
    names = import_lerobot(tmp_path / "lr", tmp_path / "back")
    a, b = Dataset(data / "gs"), Dataset(tmp_path / "back")
    assert len(names) == len(a) == len(b) == 2
    for i in range(2):
        assert _psnr(_images(a, i), _images(b, i)) >= 35.0
        for key in ("camera_pose", "base_pose"):
            assert np.abs(np.asarray(a.episode(i)[key][:]) - np.asarray(b.episode(i)[key][:])).max() < 1e-6
    assert b.meta["camera"] == a.meta["camera"] and b.meta["T_c"] == a.meta["T_c"]
    # The frames are the right ones: each matches its own source frame far better than a neighbour.
    ia, ib = _images(a, 1), _images(b, 1)
    assert _psnr(ia[5], ib[5]) > _psnr(ia[5], ib[9]) + 5
    # Half the colour resolution (yuv420p, for browsers) costs fidelity.
    export_lerobot(data / "gs", tmp_path / "lr420", mode="gs-", pix_fmt="yuv420p")
    import_lerobot(tmp_path / "lr420", tmp_path / "back420")
    assert 28.0 < _psnr(_images(a, 1), _images(Dataset(tmp_path / "back420"), 1)) < _psnr(_images(a, 1), _images(b, 1))


def test_gs_plus_actions_are_the_expanded_ones_and_its_video_is_rotated(data, tmp_path):
    export_lerobot(data / "gs", tmp_path / "lr", mode="gs+", seed=3)
    ours = json.loads((tmp_path / "lr/meta/exdof.json").read_text())
    table = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet").to_pydict()
    src = Dataset(data / "gs")
    T_c = torch.tensor(src.meta["T_c"], dtype=torch.float64)
    video = _video(tmp_path / "lr")
    cam = DualFisheye(SIZE)
    for i in range(2):
        R = torch.tensor(ours["episodes"][i]["vcr_rotation"], dtype=torch.float64)
        base = torch.from_numpy(np.asarray(src.episode(i)["base_pose"][:], dtype=np.float64))
        P = planar_to_pose(base)
        T_ad = torch.linalg.inv(P[:-1]) @ P[1:]  # the base's motion to the next frame
        want = pose_to_action(expand_action(T_ad, R, T_c)).numpy()
        rows = np.flatnonzero(np.array(table["episode_index"]) == i)
        got = np.array([table["action"][k] for k in rows])
        assert np.abs(got[:-1] - want).max() < 1e-9 and np.abs(got[-1]).max() == 0.0
        rotated = cam.rotate(torch.from_numpy(_images(src, i)).permute(0, 3, 1, 2), R.float().expand(20, 3, 3))
        rotated = rotated.permute(0, 2, 3, 1).numpy()
        mine = video[rows]
        assert _psnr(rotated, mine) >= 35.0
        assert _psnr(_images(src, i), mine) < 25.0  # it was rotated
    assert len({json.dumps(e["vcr_rotation"]) for e in ours["episodes"]}) == 2  # one rotation per episode
    for kw in ({}, {"odometry": "observation.base_pose"}):  # rotated views, unrotated base poses: refused
        with pytest.raises(ConfigError, match="already virtually rotated"):
            import_lerobot(tmp_path / "lr", tmp_path / "again", **kw)


def _imported(src: Path, out: Path, **kw) -> Path:
    import_lerobot(src, out, **kw)
    return out


def test_arm_export_has_joints_and_refuses_the_wrong_mode(data, tmp_path):
    info = export_lerobot(data / "arm", tmp_path / "lr", mode="arm")
    assert info["features"]["observation.joints"]["shape"] == [6] and info["robot_type"] == "arm"
    a, b = Dataset(data / "arm"), Dataset(_imported(tmp_path / "lr", tmp_path / "back"))
    assert b.meta["robot"] == "arm" and b.meta["T_flange_camera"] == a.meta["T_flange_camera"]
    for key in ("joints", "camera_pose"):
        assert np.abs(np.asarray(a.episode(0)[key][:]) - np.asarray(b.episode(0)[key][:])).max() < 1e-6
    assert _psnr(_images(a, 0), _images(b, 0)) >= 35.0
    with pytest.raises(ConfigError, match="arm data"):
        export_lerobot(data / "arm", tmp_path / "x", mode="gs+")
    with pytest.raises(ConfigError, match="not empty"):
        export_lerobot(data / "arm", tmp_path / "lr", mode="arm")


def _foreign(tmp_path: Path, vw: np.ndarray, base: np.ndarray, fps: int = 3, equirect: bool = False) -> Path:
    """A wheeled robot's LeRobot dataset as another tool would write it: a 360 video under its own
    key, (v, omega) and odometry features, no exdof metadata."""
    from exdof.geometry.equirect import dualfisheye_to_equirect

    rng = np.random.default_rng(0)
    views = (rng.random((len(vw), SIZE, 2 * SIZE, 3)) * 255).astype(np.uint8)
    views = views * DualFisheye(SIZE).circle_mask().numpy()[None, ..., None]
    if equirect:
        x = torch.from_numpy(views).permute(0, 3, 1, 2)
        views = dualfisheye_to_equirect(x, DualFisheye(SIZE)).permute(0, 2, 3, 1).contiguous().numpy()
    out = tmp_path / "foreign"
    ep = {"images": views, "state": np.zeros((len(vw), 6)), "action": np.zeros((len(vw), 6))}
    ep.update({"observation.velocity": vw, "observation.odom": base})
    write_lerobot(out, iter([ep]), fps, views.shape[1], "mobile", {})
    (out / "meta/exdof.json").unlink()
    info = json.loads((out / "meta/info.json").read_text())
    info["features"]["observation.images.pano"] = info["features"].pop(IMAGE_KEY)
    (out / "meta/info.json").write_text(json.dumps(info))
    (out / "videos" / IMAGE_KEY).rename(out / "videos/observation.images.pano")
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    eps = eps.rename_columns([c.replace(IMAGE_KEY, "observation.images.pano") for c in eps.column_names])
    pq.write_table(eps, out / "meta/episodes/chunk-000/file-000.parquet")
    return out


def test_a_foreign_dataset_imports_by_velocity_or_odometry(tmp_path):
    from exdof.geometry import integrate_unicycle

    n = 15
    vw = np.stack([np.full(n, 0.3), 0.4 * np.sin(np.arange(n) / 3)], 1)
    base = integrate_unicycle(torch.tensor(vw[:-1, 0]), torch.tensor(vw[:-1, 1]), 1 / 3).numpy()
    src = _foreign(tmp_path, vw, base)
    a = Dataset(_import(src, tmp_path / "by_v", base_velocity="observation.velocity"))
    b = Dataset(_import(src, tmp_path / "by_odom", odometry="observation.odom"))
    for ds in (a, b):
        assert np.abs(np.asarray(ds.episode(0)["base_pose"][:]) - base).max() < 1e-6  # float32 timestamps
        assert len(ds.episode(0)) == n and ds.meta["robot"] == "wheeled"
    eq = _foreign(tmp_path / "eq", vw, base, equirect=True)
    c = Dataset(_import(eq, tmp_path / "eq_in", odometry="observation.odom", projection="equirect", size=32))
    assert np.asarray(c.episode(0)["images"][:]).shape == (n, 32, 64, 3)


def _import(src: Path, out: Path, **kw) -> Path:
    import_lerobot(src, out, camera="observation.images.pano", **kw)
    return out


FIXTURE = Path(__file__).parent / "fixtures/lerobot_foreign"


def test_a_dataset_lerobot_wrote_imports(tmp_path):
    """Written by lerobot's own API (scripts/make_lerobot_fixture.py): AV1 video, three data and
    three video files, two tasks, float32 odometry."""
    src = np.load(FIXTURE / "source.npz")
    names = import_lerobot(FIXTURE, tmp_path / "in", camera="observation.images.front", odometry="observation.odom")
    ds = Dataset(tmp_path / "in")
    assert len(names) == 3 and [len(ds.episode(i)) for i in range(3)] == [7, 5, 9]
    views = np.concatenate([_images(ds, i) for i in range(3)])
    mask = DualFisheye(32).circle_mask().numpy()[None, ..., None]
    assert _psnr(views, src["frames"] * mask) >= 28.0  # AV1 at lerobot's crf 30, 32 px
    # each view is its own frame: nearer it than its neighbours
    errs = [[((views[k].astype(float) - src["frames"][j] * mask[0]) ** 2).mean() for j in range(21)] for k in range(21)]
    assert (np.argmin(errs, axis=1) == np.arange(21)).all()
    base = np.concatenate([np.asarray(ds.episode(i)["base_pose"][:]) for i in range(3)])
    assert np.abs(base - src["odom"]).max() < 1e-6
    # the same by its (v, omega) commands
    by_v = Dataset(_import_front(tmp_path / "by_v", base_velocity="action"))
    assert np.abs(np.asarray(by_v.episode(2)["base_pose"][:]) - src["odom"][12:]).max() < 1e-5


def _import_front(out: Path, **kw) -> Path:
    import_lerobot(FIXTURE, out, camera="observation.images.front", **kw)
    return out


def test_odd_sizes_are_refused_and_channel_first_features_sized_right(data, tmp_path):
    ds = Dataset(data / "gs")
    with pytest.raises(ConfigError, match="even"):
        write_lerobot(
            tmp_path / "odd",
            iter(
                [{"images": np.zeros((2, 15, 30, 3), np.uint8), "state": np.zeros((2, 6)), "action": np.zeros((2, 6))}]
            ),
            3,
            15,
            "wheeled",
            {},
        )
    export_lerobot(data / "gs", tmp_path / "lr", mode="gs-")
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    feat = info["features"][IMAGE_KEY]
    feat.pop("info")
    feat["shape"], feat["names"] = [3, SIZE, 2 * SIZE], ["channels", "height", "width"]
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info))
    import_lerobot(tmp_path / "lr", tmp_path / "back")
    assert Dataset(tmp_path / "back").meta["camera"]["size"] == SIZE == ds.meta["camera"]["size"]


def test_import_errors_name_what_is_wrong(tmp_path):
    n = 6
    vw = np.zeros((n, 2))
    base = np.zeros((n, 3))
    base[3, 0] = np.nan
    src = _foreign(tmp_path, vw, base)
    with pytest.raises(DatasetError, match=r"no video feature 'observation\.images\.front'"):
        import_lerobot(src, tmp_path / "a", camera="observation.images.front")
    with pytest.raises(ConfigError, match="--odometry"):
        import_lerobot(src, tmp_path / "b", camera="observation.images.pano")
    with pytest.raises(DatasetError, match="not finite at frame 3"):
        import_lerobot(src, tmp_path / "c", camera="observation.images.pano", odometry="observation.odom")
    with pytest.raises(DatasetError, match="3 values per frame, expected 2"):
        import_lerobot(src, tmp_path / "d", camera="observation.images.pano", base_velocity="observation.odom")
    with pytest.raises(DatasetError, match=r"no feature 'observation\.wheels'"):
        import_lerobot(src, tmp_path / "e", camera="observation.images.pano", odometry="observation.wheels")
    with pytest.raises(MissingFileError, match="not a LeRobot dataset"):
        import_lerobot(tmp_path, tmp_path / "f")
    info = json.loads((src / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (src / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"v2\.1"):
        import_lerobot(src, tmp_path / "g", camera="observation.images.pano", odometry="observation.odom")


def test_training_runs_on_an_imported_dataset(data, tmp_path):
    from exdof.cli.main import main

    assert main(["data", "export", "lerobot", str(data / "gs"), "--out", str(tmp_path / "lr")]) == 0
    back = ["data", "import", "lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "back"), "--size", "16"]
    assert main(back) == 0  # resized to the tiny preset's 16 px per lens
    run = tmp_path / "run"
    args = ["train", "vunet", "--preset", "tiny", "--data", str(tmp_path / "back"), "--out", str(run), "--steps", "2"]
    assert main(args) == 0
    assert json.loads((run / "metrics.json").read_text()) and any((run / "checkpoints").iterdir())


# ---------------------------------------------------------------------- lerobot's own reader
LEROBOT_ENV = Path(os.environ.get("EXDOF_LEROBOT_ENV", "/tmp/exdof-lerobot312"))
CHECK = r"""
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
out = {}
for root in sys.argv[1:]:
    ds = LeRobotDataset("exdof/check", root=root, video_backend="pyav")
    last = ds[len(ds) - 1]
    np.save(root + "/last_view.npy", (last["observation.images.dualfisheye"].numpy() * 255).round().astype("uint8"))
    out[root] = {"len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "task": last["task"],
                 "shapes": {k: list(v.shape) for k, v in last.items() if hasattr(v, "shape")}}
print(json.dumps(out))
"""


def _lerobot_python() -> Path:
    """Python 3.12 with lerobot[dataset] 0.7.1 (built once at ``EXDOF_LEROBOT_ENV``; its own torch)."""
    py = LEROBOT_ENV / "bin/python"
    if not py.exists():
        py312 = shutil.which("python3.12")
        if py312 is None:
            pytest.skip("no python3.12 to build lerobot's environment (lerobot 0.7 needs Python >= 3.12)")
        subprocess.run([py312, "-m", "venv", str(LEROBOT_ENV)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", "lerobot[dataset]==0.7.1"], check=True)
    return py


@pytest.mark.slow
def test_lerobot_opens_every_export(data, tmp_path):
    py = _lerobot_python()
    roots = []
    for name, mode in (("gs", "gs-"), ("gs", "gs+"), ("arm", "arm")):
        root = tmp_path / f"{name}{mode}"
        export_lerobot(data / name, root, mode=mode)
        roots.append(str(root))
    res = subprocess.run([str(py), "-c", CHECK, *roots], check=True, capture_output=True, text=True)
    got = json.loads(res.stdout.strip().splitlines()[-1])
    for root in roots:
        g = got[root]
        assert g["fps"] == 3  # the collection's rate
        assert g["shapes"][IMAGE_KEY] == [3, SIZE, 2 * SIZE] and g["shapes"]["observation.state"] == [6]
        assert g["shapes"]["action"] == [6] and g["task"] == "reach the goal view"
        extra = "observation.joints" if root.endswith("arm") else "observation.base_pose"
        assert extra in g["shapes"]
        # lerobot finds the export's last frame at its timestamp: the same decoded pixels.
        theirs = np.load(Path(root) / "last_view.npy").transpose(1, 2, 0)
        assert np.array_equal(_last_frame(Path(root)), theirs)
    assert got[roots[0]]["episodes"] == 2 and got[roots[0]]["len"] == 40


def _video(root: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.stack(list(iio.imiter(root / f"videos/{IMAGE_KEY}/chunk-000/file-000.mp4")))[..., :3]


def _last_frame(root: Path) -> np.ndarray:
    return _video(root)[-1]
