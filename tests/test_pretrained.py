"""Shipped weights: the export round trip (float16 within tolerance of the run, hashes), the
refusals (roles, size budget, never replacing a folder that is not an export), and the package
data patterns that carry them into a wheel."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

import exdof
import exdof.models.pretrained as pretrained
from exdof.cli.pretrained import export_runs
from exdof.errors import ExdofError
from exdof.models import Policy, PolicyConfig, VUNetConfig, load, make_vunet
from exdof.models.io import save_checkpoint
from exdof.models.pretrained import PRETRAINED, pretrained_provenance, pretrained_settings


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Tiny random runs as ``exdof train`` lays them out (a checkpoint named by latest.json)."""
    root = tmp_path_factory.mktemp("runs")
    torch.manual_seed(0)
    models = {
        "vunet": make_vunet(VUNetConfig(size=16, horizon=4, widths=(4,) * 5)),
        "envnet": Policy(PolicyConfig(kind="envnet", size=16, horizon=4, widths=(4,) * 4)),
        "objnet": Policy(PolicyConfig(kind="objnet", size=16, horizon=4, widths=(4,) * 4)),
    }
    out = {}
    for role, model in models.items():
        run = root / role
        save_checkpoint(run / "checkpoints" / "step_0000010", model, state={"step": 10})
        (run / "latest.json").write_text(json.dumps({"checkpoint": "checkpoints/step_0000010"}))
        (run / "metrics.json").write_text(json.dumps({"step": 10, "J_v": 0.5}))
        out[role] = run
    return out


def test_export_round_trip_float16(runs, tmp_path):
    out = export_runs(runs, tmp_path / "cpu", command="pytest")
    doc = json.loads((out / "provenance.json").read_text())
    assert set(doc["roles"]) == {"vunet", "envnet", "objnet"} and doc["dtype"] == "float16"
    assert doc["roles"]["vunet"]["metrics"] == {"step": 10, "J_v": 0.5}
    gen = torch.Generator().manual_seed(0)
    image = torch.rand(2, 3, 16, 32, generator=gen)
    goal = torch.rand(2, 3, 16, 32, generator=gen)
    actions = 0.1 * torch.randn(2, 4, 6, generator=gen)
    for role, run in runs.items():
        files = doc["roles"][role]["files"]
        for name, meta in files.items():  # the recorded hashes are the files' own
            assert hashlib.sha256((out / role / name).read_bytes()).hexdigest() == meta["sha256"]
        a, b = load(run), load(out / role)
        if role == "vunet":
            ya, yb = a.predict(image, actions), b.predict(image, actions)
        else:
            ya, yb = a.act(image, goal), b.act(image, goal)
        assert not torch.equal(ya, yb)  # float16 did change the weights ...
        torch.testing.assert_close(ya, yb, atol=2e-2, rtol=2e-2)  # ... within float16's rounding


def test_controller_settings_travel_with_the_weights(runs, tmp_path, monkeypatch):
    export_runs(runs, tmp_path / "p", command="pytest", controller={"gain": [0.5, 1.0], "mask_robot": True})
    monkeypatch.setattr(pretrained, "PRETRAINED", tmp_path)
    settings = pretrained.pretrained_settings("p")
    assert settings == {"gain": (0.5, 1.0), "mask_robot": True}
    ctrl = exdof.control.make_controller("full", runs=pretrained.pretrained_runs("p"), **settings)
    assert ctrl.config.gain == (0.5, 1.0) and ctrl.config.mask_robot
    with pytest.raises(ExdofError, match="unknown controller settings"):
        export_runs(runs, tmp_path / "q", command="x", controller={"gian": [1, 1]})
    with pytest.raises(ExdofError, match="gain"):
        export_runs(runs, tmp_path / "q", command="x", controller={"gain": [0, 1]})
    assert not (tmp_path / "q").exists()


def test_export_refuses_bad_input(runs, tmp_path):
    with pytest.raises(ExdofError, match="envnet run, given as the objnet run"):
        export_runs({"objnet": runs["envnet"]}, tmp_path / "a", command="x")
    assert not (tmp_path / "a").exists() and not (tmp_path / "a.partial").exists()
    with pytest.raises(ExdofError, match="is not an exdof export"):  # e.g. a run given as --out
        export_runs(runs, runs["vunet"], command="x")
    assert (runs["vunet"] / "latest.json").exists()
    with pytest.raises(ExdofError, match="unknown roles"):
        export_runs({"il": runs["envnet"]}, tmp_path / "b", command="x")
    with pytest.raises(ExdofError, match="more than"):
        export_runs(runs, tmp_path / "c", command="x", max_mb=0.001)
    assert not (tmp_path / "c").exists() and not (tmp_path / "c.partial").exists()
    with pytest.raises(ExdofError, match="no shipped weights for preset 'nope'"):
        exdof.pretrained_runs("nope")


def test_package_data_ships_the_weights():
    """pyproject's package data covers the shipped files (a wheel would lack them otherwise)."""
    import tomllib
    from fnmatch import fnmatch
    from pathlib import Path

    root = Path(exdof.__file__).resolve().parents[2]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["exdof"]
    pkg = Path(exdof.__file__).resolve().parent
    for f in PRETRAINED.rglob("*"):
        if f.is_file():
            rel = f.relative_to(pkg).as_posix()
            assert any(fnmatch(rel, p) for p in patterns), rel


def test_the_recorded_train_command_rebuilds_the_config():
    """`_train_command`'s line, parsed by `exdof train`'s own parser, resolves to the recorded
    config (quoting kept); fields without a flag are listed, not silently dropped."""
    import shlex

    from exdof.cli.main import build_parser
    from exdof.cli.pretrained import train_command as _train_command
    from exdof.cli.train import config_from_args
    from exdof.train.configs import resolve

    cfg = resolve(
        "envnet",
        "cpu",
        data=("/d/gs 0", "/d/gs_1"),
        val_data=("/d/val",),
        out="/tmp/my runs/x",
        vunet="/v",
        widths=(8, 16, 16, 16, 16, 16),
        pool_scales=(2, 4),
        goal_min_index=0,
        reverse_goals=0.5,
        max_angle=0.9,
        steps=123,
        seed=7,
        checkpoint_every=50,
    ).to_dict()
    line, misses = _train_command(cfg)
    assert misses == []
    args = build_parser().parse_args(shlex.split(line)[1:])
    assert config_from_args(args).to_dict() == cfg
    cfg["k_r"] = 0.5  # no flag: reported
    assert _train_command(cfg)[1] == ["k_r"]


# ---------------------------------------------------------------------- the shipped weights
def test_the_shipped_weights_are_whole_and_load():
    runs = exdof.pretrained_runs("cpu")
    assert set(runs) == {"vunet", "envnet", "objnet"}
    doc = pretrained_provenance("cpu")
    total = 0
    for role, path in runs.items():
        r = doc["roles"][role]
        assert r["seed"] is not None and r["train_command"].startswith("exdof train")
        for name, meta in r["files"].items():
            data = (path / name).read_bytes()
            assert hashlib.sha256(data).hexdigest() == meta["sha256"], f"{role}/{name} differs from provenance.json"
            total += len(data)
    on_disk = sum(f.stat().st_size for f in PRETRAINED.joinpath("cpu").rglob("*") if f.is_file())
    assert total < on_disk and abs(doc["bytes"] - on_disk) < 100 and on_disk <= 25e6  # bytes: the folder in all
    from exdof.control import make_controller

    settings = pretrained_settings("cpu")
    ctrl = make_controller("full", runs=runs, **settings)
    assert ctrl.camera.size == load(runs["vunet"]).config.size
    if settings.get("refine_iters"):  # the refinement needs the shipped VUNet, a depth one
        assert ctrl.vunet is not None and ctrl._depth


def test_demo_writes_its_files_and_reaches_the_goal(tmp_path):
    """`exdof demo` end to end on the shipped weights (the README's main job)."""
    from exdof.cli.main import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"final_e_p", "final_e_r", "steps", "success"}
    assert 0.15 <= metrics["initial_e_p"] <= 0.25  # the start is 15-25 cm away
    for name in ("episode.mp4", "strip.png", "episode.json", "steps.csv"):
        assert (out / name).stat().st_size > 1000, name
    ep = json.loads((out / "episode.json").read_text())
    assert np.isclose(ep["summary"]["final_e_p"], metrics["final_e_p"])
    assert metrics["success"] and metrics["final_e_p"] < 0.05, metrics
