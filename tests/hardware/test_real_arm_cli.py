"""The real-arm commands on the fake RTDE controller (images from SimArm rendering the fake's
joints), with the shipped weights: ``exdof control --robot ur`` follows SimArm's episode on the
same seed (0.1 mm over the first steps, 1 cm at the end), ``--dry-run`` writes the episode
files and moves nothing, ``capture-goal`` and ``record`` write a goal and a dataset, and a
wrong address fails at once."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from exdof.cli.main import main
from exdof.geometry.kinematics import READY

STEPS = 5
FAKE = ["--robot", "ur", "--host", "fake", "--camera", "sim", "--world", "arm/0", "--yes"]


def _csv(q) -> str:
    return ",".join(repr(float(v)) for v in q)


@pytest.fixture(scope="module")
def sim_episode():
    """SimArm's episode (envnet, shipped weights, seed 0), settled tightly so its joints are the
    planned ones (the fake tracks exactly)."""
    import exdof.sim  # noqa: F401
    from exdof.control import SimArm, make_controller
    from exdof.control.episode import run_episode, sample_start
    from exdof.models.pretrained import pretrained_runs
    from exdof.sim import make_world

    # hide_links off: a real arm knows no link masks (Robot.self_mask is its static mask), so the
    # CLI's controller on the fake hides none, where SimArm's rendered ones would be hidden.
    ctrl = make_controller("envnet", runs={"envnet": pretrained_runs()["envnet"]}, seed=0, hide_links=False)
    sim = SimArm(make_world("arm/0"), camera=ctrl.camera, settle_tol=1e-7, settle_max=5.0)
    start = sample_start(sim, np.array(READY), seed=0)
    return run_episode(sim, ctrl, np.array(READY), start, steps=STEPS, seed=0), start


def test_control_on_the_fake_matches_simarm(sim_episode, tmp_path, capsys):
    ep, start = sim_episode
    args = [*FAKE, "--controller", "envnet", "--seed", "0", "--steps", str(STEPS), "--no-video", "--no-rerun"]
    args += ["--goal-joints", _csv(READY), "--start-joints", _csv(start), "--out", str(tmp_path)]
    assert main(["control", *args]) == 0
    doc = json.loads((tmp_path / "episode.json").read_text())
    fake_final = np.array(doc["records"][-1]["camera_pose"])
    sim_final = np.array(ep.records[-1]["camera_pose"])
    moved = np.linalg.norm(sim_final[:3, 3] - np.array(ep.records[0]["camera_pose"])[:3, 3])
    assert moved > 0.01  # the episode went somewhere
    # The same start and the same policy: the first steps match to 0.1 mm. A closed loop then
    # amplifies the fake's tracking residual (4e-5 m after 2 steps on an AMD EPYC VM, 4 mm after
    # 5), so the end is held to 1 cm: far below the ~10 cm a wrong action or frame would give.
    diffs = [
        np.linalg.norm(np.array(a["camera_pose"])[:3, 3] - np.array(b["camera_pose"])[:3, 3])
        for a, b in zip(doc["records"], ep.records, strict=True)
    ]
    assert max(diffs[:3]) < 1e-4, diffs
    assert np.linalg.norm(fake_final[:3, 3] - sim_final[:3, 3]) < 1e-2, diffs
    assert doc["summary"]["steps"] == ep.summary["steps"] and doc["meta"]["trajectories"] >= STEPS


def test_dry_run_writes_the_episode_and_moves_nothing(tmp_path, capsys):
    goal = tmp_path / "goal.png"
    assert main(["capture-goal", *FAKE, "--joints", _csv(READY), "--out", str(goal)]) == 0
    side = json.loads(goal.with_suffix(".json").read_text())
    assert np.allclose(side["joints"], READY, atol=1e-9) and np.shape(side["camera_pose"]) == (4, 4)
    start = np.array(READY) + np.array([0.1, -0.05, 0.05, 0.0, 0.1, 0.1])
    args = [*FAKE, "--controller", "envnet", "--steps", "3", "--dry-run", "--goal", str(goal)]
    args += ["--start-joints", _csv(start), "--out", str(tmp_path / "ep")]
    assert main(["control", *args]) == 0
    doc = json.loads((tmp_path / "ep" / "episode.json").read_text())
    assert doc["meta"]["dry_run"] and doc["meta"]["trajectories"] >= 1
    assert all(np.allclose(r["joints"], start) for r in doc["records"])  # nothing moved
    assert doc["records"][0]["e_p"] > 0.01  # the goal's pose (its sidecar) gives the errors
    for name in ("steps.csv", "episode.mp4", "episode.rrd"):
        assert (tmp_path / "ep" / name).stat().st_size > 0


def test_record_writes_arm_data_on_the_fake(tmp_path, capsys):
    from exdof.data.store import Dataset

    out = tmp_path / "data"
    assert main(["record", *FAKE, "--frames", "6", "--rate", "3", "--out", str(out)]) == 0
    ds = Dataset(out)
    assert len(ds) == 1 and ds.meta["robot"] == "arm" and len(ds.episode(0)) == 6
    poses = np.asarray(ds.episode(0)["camera_pose"][:])
    assert np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]) > 0.01  # it moved between frames
    assert main(["data", "check", str(out)]) == 0


def test_control_with_nothing_at_the_address_fails_at_once(tmp_path, capsys):
    pytest.importorskip("rtde_receive")
    goal = tmp_path / "g.png"
    assert main(["capture-goal", *FAKE, "--out", str(goal)]) == 0
    capsys.readouterr()
    t0 = time.perf_counter()
    args = ["--robot", "ur", "--host", "127.0.0.1", "--camera", "theta-s:/dev/video0", "--goal", str(goal)]
    assert main(["control", *args, "--out", str(tmp_path / "ep")]) == 2
    took = time.perf_counter() - t0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "127.0.0.1" in err[0] and err[0].startswith("exdof control: error:")
    assert took < 5.0  # no timeout waited for (the rest is loading the goal)
