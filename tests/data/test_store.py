"""The dataset format: round trips, crash safety (a real killed writer), corruption reports."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from exdof.cli.main import main
from exdof.data import Dataset, DatasetError, DatasetWriter, check_dataset

META = {"robot": "wheeled", "camera": {"size": 8, "fov": 3.14159, "lens": "equidistant"}, "rate_hz": 3.0}
ARRAYS = ("images", "t", "camera_pose", "commands", "base_pose")


def _frames(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [
        {
            "images": rng.integers(0, 256, (8, 16, 3), dtype=np.uint8),
            "t": k / 3.0,
            "camera_pose": np.eye(4) + rng.normal(size=(4, 4)) * 0.01,
            "commands": rng.uniform(-1, 1, 2).astype(np.float32),
            "base_pose": rng.normal(size=3),
        }
        for k in range(n)
    ]


def _write(root, name: str, frames: list[dict], mask=None) -> None:
    ep = DatasetWriter(root, META).episode(name, ARRAYS, world="test")
    for f in frames:
        ep.append(**f)
    ep.commit(mask=mask)


def test_round_trip_is_identical(tmp_path):
    frames = _frames(1100)  # more than one block of the small arrays
    mask = np.zeros((8, 16), dtype=bool)
    mask[6:] = True
    _write(tmp_path, "ep0", frames, mask)
    ds = Dataset(tmp_path)
    assert len(ds) == 1 and ds.meta["robot"] == "wheeled"
    ep = ds.episode(0)
    assert len(ep) == 1100 and ep.attrs["world"] == "test"
    for a in ARRAYS:
        got = ep[a][...]
        want = np.stack([np.asarray(f[a]) for f in frames]).astype(got.dtype)
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(ep["mask"][...], mask)
    np.testing.assert_array_equal(ep["images"][517], frames[517]["images"])  # random access
    assert check_dataset(tmp_path) == ([], [])


def test_digest_tells_equal_data_from_different_data(tmp_path):
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        _write(tmp_path / name, "ep0", _frames(20, seed))
    _write(tmp_path / "d", "ep9", _frames(20, 0))  # the same frames in an episode of another name
    d = {name: Dataset(tmp_path / name).digest() for name in "abcd"}
    assert d["a"] == d["b"] and len({d["a"], d["c"], d["d"]}) == 3


def test_bad_frames_are_refused_with_the_episode_named(tmp_path):
    ep = DatasetWriter(tmp_path, META).episode("ep1", ARRAYS)
    f = _frames(1)[0]
    with pytest.raises(DatasetError, match=r"ep1.*images.*shape"):
        ep.append(**{**f, "images": np.zeros((8, 8, 3), np.uint8)})
    with pytest.raises(DatasetError, match=r"ep1.*commands.*not finite"):
        ep.append(**{**f, "commands": np.array([np.nan, 0.0])})
    with pytest.raises(DatasetError, match="lacks"):
        ep.append(images=f["images"])
    with pytest.raises(DatasetError, match="another dataset"):
        DatasetWriter(tmp_path, {**META, "rate_hz": 5.0})
    with pytest.raises(DatasetError, match="not an exdof dataset"):
        Dataset(tmp_path / "nowhere")


WRITER = """
import sys, time, numpy as np
from exdof.data import DatasetWriter
meta = {"robot": "wheeled", "camera": {"size": 8, "fov": 3.14159, "lens": "equidistant"}, "rate_hz": 3.0}
w = DatasetWriter(sys.argv[1], meta)
for e in range(100):
    ep = w.episode(f"ep{e:03d}", ("images", "t", "camera_pose"))
    for k in range(20):
        ep.append(images=np.full((8, 16, 3), e, np.uint8), t=k, camera_pose=np.eye(4))
        time.sleep(0.005)
    ep.commit()
    print(e, flush=True)
"""


def test_a_killed_writer_loses_only_the_episode_in_progress(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    done = [proc.stdout.readline() for _ in range(3)]  # three episodes committed
    time.sleep(0.05)  # well into the fourth
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert all(line.strip() for line in done)
    ds = Dataset(tmp_path)
    assert len(ds) >= 3
    for i in range(len(ds)):
        ep = ds.episode(i)
        assert len(ep) == 20 and (ep["images"][...] == i).all()
    problems, notes = check_dataset(tmp_path)
    assert problems == []
    assert len(notes) == 1 and "never committed" in notes[0]
    # A new writer resumes: the partial episode is started over, the committed ones stay.
    partial = ds.partial[0].name.removeprefix(".").removesuffix(".zarr.partial")
    ep = DatasetWriter(tmp_path, META).episode(partial, ("images", "t", "camera_pose"))
    for k in range(3):
        ep.append(images=np.zeros((8, 16, 3), np.uint8), t=k, camera_pose=np.eye(4))
    ep.commit()
    assert check_dataset(tmp_path) == ([], [])
    assert len(Dataset(tmp_path)) == len(ds) + 1


def test_corruption_and_missing_chunks_are_reported(tmp_path, capsys):
    _write(tmp_path, "ep0", _frames(5))
    _write(tmp_path, "ep1", _frames(5, seed=1))
    chunks = sorted((tmp_path / "episodes" / "ep1.zarr" / "images").rglob("c/*/*/*/*"))
    assert chunks, "expected image chunk files"
    data = bytearray(chunks[0].read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunks[0].write_bytes(bytes(data))
    next((tmp_path / "episodes" / "ep0.zarr" / "t").rglob("c/*")).unlink()  # a missing chunk
    problems, _ = check_dataset(tmp_path)
    assert any("ep1.zarr" in p and "images" in p for p in problems), problems
    assert any("ep0.zarr: t " in p for p in problems), problems
    assert main(["data", "check", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "ep1.zarr" in out and "2 problems" in out


def test_broken_metadata_is_named(tmp_path):
    _write(tmp_path, "ep0", _frames(2))
    attrs = tmp_path / "episodes" / "ep0.zarr" / "zarr.json"
    meta = json.loads(attrs.read_text())
    del meta["attributes"]["checksums"]
    attrs.write_text(json.dumps(meta))
    problems, _ = check_dataset(tmp_path)
    assert problems and "ep0.zarr" in problems[0]


@pytest.mark.parametrize("n", [61, 64])  # a partial and a full last chunk
def test_chunk_reader_equals_zarr_slicing(tmp_path, n):
    from exdof.data import ChunkReader

    frames = _frames(n, seed=3)
    _write(tmp_path, "ep0", frames)
    ep = Dataset(tmp_path).episode(0)
    reader = ChunkReader(ep, "images")
    assert reader.fast
    want = np.stack([f["images"] for f in frames])
    rng = np.random.default_rng(0)
    cases = [(0, n, 1), (n - 9, n, 1), (n - 1, n, 1), (5, 6, 1)]
    draws = rng.integers([0, 0, 1], [30, 9, 4], (40, 3))
    cases += [(int(a), int(a) + int(k) * int(st) + 1, int(st)) for a, k, st in draws]
    for a, b, st in cases:
        b = min(b, n)
        np.testing.assert_array_equal(reader.read(a, b, st), want[a:b:st], err_msg=f"{a}:{b}:{st}")
    with pytest.raises(DatasetError, match="outside"):
        reader.read(0, n + 1)


def test_chunk_reader_names_the_episode_and_chunk_of_bad_data(tmp_path):
    from exdof.data import ChunkReader
    from exdof.data.samples import Windows

    _write(tmp_path, "ep0", _frames(40))
    chunk = tmp_path / "episodes" / "ep0.zarr" / "images" / "c" / "2" / "0" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[:16] = bytes(16)  # a broken blosc header
    chunk.write_bytes(bytes(raw))
    (tmp_path / "episodes" / "ep0.zarr" / "images" / "c" / "4" / "0" / "0" / "0").unlink()
    reader = ChunkReader(Dataset(tmp_path).episode(0), "images")
    with pytest.raises(DatasetError, match=r"episode ep0, images chunk 2 .*cannot be decoded"):
        reader.read(16, 20)
    with pytest.raises(DatasetError, match=r"episode ep0, images chunk 4 .*missing"):
        reader.read(30, 34)
    windows = Windows(tmp_path, horizon=8)
    with pytest.raises(DatasetError, match="episode ep0"):
        windows[12]  # frames 12..20 touch chunk 2 (frames 16..23)
    assert windows[0]["images"].shape == (9, 8, 16, 3)  # chunks 0 and 1 are sound


def test_all_black_chunks_are_written_and_windows_pickle(tmp_path):
    """A chunk of all-zero frames still gets a file (ChunkReader treats a missing one as damage),
    and Windows survives pickling (DataLoader workers started by 'spawn')."""
    import pickle

    from exdof.data import ChunkReader
    from exdof.data.samples import Windows

    frames = _frames(24)
    for f in frames[8:16]:
        f["images"] = np.zeros_like(f["images"])
    _write(tmp_path, "ep0", frames)
    reader = ChunkReader(Dataset(tmp_path).episode(0), "images")
    np.testing.assert_array_equal(reader.read(6, 18), np.stack([f["images"] for f in frames[6:18]]))
    windows = pickle.loads(pickle.dumps(Windows(tmp_path, horizon=8)))
    assert windows[3]["images"].shape == (9, 8, 16, 3)
