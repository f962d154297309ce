"""Closed-loop episodes: the loop, its records, and the ``exdof control`` CLI end to end."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from exdof.cli.main import main
from exdof.control import make_controller
from exdof.control.episode import pose_errors, run_episode, sample_start
from exdof.geometry import kinematics
from exdof.models import Policy, PolicyConfig, VUNetConfig, make_vunet
from exdof.models.io import save_checkpoint

READY = np.array(kinematics.READY)


def test_pose_errors():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, 3] = [0.03, 0.04, 0.0]
    c, s = np.cos(0.3), np.sin(0.3)
    b[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    e_p, e_r = pose_errors(a, b)
    assert e_p == pytest.approx(0.05) and e_r == pytest.approx(0.3)


def test_sample_start_is_in_range(arm):
    G = arm.camera_pose_at(READY)
    for seed in range(5):
        q = sample_start(arm, READY, seed=seed)
        e_p, e_r = pose_errors(arm.camera_pose_at(q), G)
        assert 0.15 - 1e-9 <= e_p <= 0.25 + 1e-9 and e_r <= 0.3 + 1e-9
        assert arm.within_limits(q) and not arm.in_collision(q)


def test_episode_with_a_policy_that_always_asks_for_the_goal(arm):
    """A 'policy' that knows the answer (the controller's planner reaching the true goal pose
    each step, as an oracle would) ends at the goal: the loop, execution and errors agree."""
    G = arm.camera_pose_at(READY)
    q0 = sample_start(arm, READY, seed=1)
    from exdof.control.controllers import PolicyController, Proposal

    class Oracle(PolicyController):
        def propose(self, image, robot):
            from exdof.geometry import pose_to_action

            a = pose_to_action(torch.as_tensor(np.linalg.inv(robot.camera_pose) @ G)).float()
            seq = a.expand(self.horizon, 6)
            return Proposal("envnet", seq, {"envnet": seq.double().numpy()}, [])

    pol = Policy(PolicyConfig(size=32, horizon=8, widths=(8,) * 5))
    base = make_controller("envnet", models={"envnet": pol})
    ctrl = Oracle("envnet", base.models, base.config)
    ep = run_episode(arm, ctrl, READY, q0, steps=3)
    s = ep.summary
    assert s["start_e_p"] >= 0.15 and s["final_e_p"] < 0.002 and s["final_e_r"] < 0.01
    assert len(ep.records) == 4 and ep.records[0]["index"] == 1 and not s["stuck"]
    assert ep.records[1]["time"] == pytest.approx(max(0.5, ep.records[0]["executed"]))


def test_control_cli_writes_the_episode(tmp_path, capsys):
    torch.manual_seed(0)
    runs = tmp_path / "runs"
    save_checkpoint(runs / "vunet", make_vunet(VUNetConfig(size=16, horizon=4, widths=(4,) * 5)))
    save_checkpoint(runs / "envnet", Policy(PolicyConfig(kind="envnet", size=16, horizon=4, widths=(4,) * 4)))
    save_checkpoint(runs / "objnet", Policy(PolicyConfig(kind="objnet", size=16, horizon=4, widths=(4,) * 4)))
    out = tmp_path / "ep"
    rc = main(
        [
            "control",
            "--world",
            "arm/1",
            "--controller",
            "full",
            "--runs",
            str(runs / "vunet"),  # roles read from the runs
            f"envnet={runs / 'envnet'}",
            str(runs / "objnet"),
            "--steps",
            "3",
            "--seed",
            "2",
            "--mask-robot",
            "--gain",
            "0.5",
            "1",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    for name in ("episode.json", "steps.csv", "episode.mp4", "episode.rrd"):
        assert (out / name).stat().st_size > 0, name
    doc = json.loads((out / "episode.json").read_text())
    assert doc["meta"]["controller"] == "full" and doc["meta"]["world"] == "arm/1"
    assert doc["meta"]["config"]["mask_robot"] and list(doc["meta"]["config"]["gain"]) == [0.5, 1.0]
    first = doc["records"][0]
    for key in ("actions", "index", "policy", "attempts", "camera_pose", "e_p", "e_r", "seconds"):
        assert key in first
    assert np.asarray(first["actions"]).shape == (4, 6) and first["policy"] in ("envnet", "objnet")
    rows = list(csv.DictReader(open(out / "steps.csv")))
    assert len(rows) == len(doc["records"]) and float(rows[0]["e_p"]) == pytest.approx(first["e_p"])
    import imageio.v3 as iio

    frames = iio.imread(out / "episode.mp4")
    assert frames.shape[0] == len(doc["records"]) and frames.shape[-1] == 3
    printed = capsys.readouterr().out
    assert "final_e_p" in printed and str(out / "episode.mp4") in printed
    # The Rerun recording loads in Rerun's own tools and holds the views and the arm in 3D.
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.exists():
        rerun = Path(shutil.which("rerun") or "rerun")
    ok = subprocess.run([str(rerun), "rrd", "verify", str(out / "episode.rrd")], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    shown = subprocess.run([str(rerun), "rrd", "print", str(out / "episode.rrd")], capture_output=True, text=True)
    for entity in ("/camera/view", "/goal/image", "/world/arm", "/world/camera_path", "/prediction/step_1"):
        assert entity in shown.stdout + shown.stderr, entity


def test_control_cli_errors(tmp_path, capsys):
    rc = main(["control", "--runs", "envnet", "--out", str(tmp_path / "x")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    save_checkpoint(tmp_path / "e", Policy(PolicyConfig(size=16, horizon=4, widths=(4,) * 4)))
    rc = main(
        [
            "control",
            "--controller",
            "envnet",
            "--runs",
            f"envnet={tmp_path / 'e'}",
            "--goal-joints",
            "1,2",
            "--out",
            str(tmp_path / "x"),
        ]
    )
    assert rc == 2 and "6 comma-separated" in capsys.readouterr().err
