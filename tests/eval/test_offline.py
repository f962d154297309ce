"""The open-loop transfer check: its statistics against numpy on known relations, its filter, and
end to end through a trained (tiny) policy on a collected arm dataset and ``exdof eval open-loop``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from exdof.errors import ExdofError
from exdof.eval.offline import DOF, open_loop, transfer_metrics


def test_transfer_metrics_recover_known_scale_and_noise():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(20000, 6)) * [0.1, 0.1, 0.1, 0.2, 0.2, 0.3]
    scale = np.array([0.5, 1.0, 2.0, 0.25, 1.0, 1.5])
    noise = rng.normal(size=truth.shape) * 0.02
    pred = truth * scale + noise + 0.01
    m = transfer_metrics(pred, truth)
    for k, name in enumerate(DOF):
        assert m[name]["slope"] == pytest.approx(scale[k], rel=0.03)
        sp = np.sqrt((scale[k] * truth[:, k].std()) ** 2 + 0.02**2)
        assert m[name]["corr"] == pytest.approx(scale[k] * truth[:, k].std() / sp, abs=0.01)
        assert m[name]["rmse"] == pytest.approx(np.sqrt(np.mean((pred[:, k] - truth[:, k]) ** 2)))
    const = transfer_metrics(np.zeros_like(truth), truth)
    assert all(const[n]["corr"] == 0.0 and const[n]["slope"] == 0.0 for n in DOF)
    with pytest.raises(ValueError, match=r"\(n, 6\)"):
        transfer_metrics(pred[:, :5], truth[:, :5])


@pytest.fixture(scope="module")
def arm_and_policy(tmp_path_factory):
    from exdof.sim.collect import collect
    from exdof.train import resolve, train

    root = tmp_path_factory.mktemp("ol")
    data = root / "arm"
    collect("arm", ["arm/0"], 40, data, size=16)
    run = root / "il"
    train(resolve("il", "tiny", data=(str(data),), out=str(run), mode="arm", steps=3), progress=False)
    return data, run


def test_open_loop_reads_the_recorded_motion_and_filters(arm_and_policy, tmp_path):
    data, run = arm_and_policy
    full = open_loop(run, data, pairs=1000, batch=16)
    assert full.drawn == 32  # one pair per window: 40 frames hold 32 windows of 8 steps
    assert full.truth.shape == full.pred.shape == (32, 6)
    assert np.abs(full.truth).max() > 0  # real recorded motion, not zeros
    near = open_loop(run, data, pairs=1000, batch=16, max_angle=0.2, max_distance=0.1)
    assert len(near.truth) < 32 or np.abs(full.truth[:, 3:]).max() < 0.2
    assert (np.abs(near.truth[:, 3:]) < 0.2).all() and (np.linalg.norm(near.truth[:, :3], axis=1) < 0.1).all()
    # same seed, same pairs: the unfiltered truths contain the filtered ones
    assert all(any(np.allclose(t, u) for u in full.truth) for t in near.truth)
    with pytest.raises(ExdofError, match="pairs are within"):
        open_loop(run, data, pairs=32, batch=16, max_distance=1e-9)

    from exdof.cli.main import main

    assert (
        main(["eval", "open-loop", "--runs", f"il={run}", "--data", str(data), "--pairs", "16", "--out", str(tmp_path)])
        == 0
    )
    doc = json.loads((tmp_path / "open_loop.json").read_text())
    assert doc["runs"]["il"]["pairs"] == 16 and set(doc["runs"]["il"]["metrics"]) == set(DOF)
    assert (tmp_path / "open_loop.png").stat().st_size > 1000


def test_refined_open_loop_stays_in_its_trust_region_and_reads_rotations_better(arm_and_policy, tmp_path):
    """Refinement through an untrained depth VUNet (it renders rotations exactly whatever its
    depth): each refined action stays within the radius of the policy's, and the rotations
    of the recorded motion are read better than the 3-step policy reads them."""
    import torch

    from exdof.models import VUNetConfig, make_vunet
    from exdof.models.io import save_checkpoint

    data, run = arm_and_policy
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "vunet", make_vunet(VUNetConfig(arch="depth", size=16, horizon=8, widths=(8,) * 5)))
    kw = {"pairs": 32, "batch": 16, "max_angle": 0.3, "vunet": tmp_path / "vunet", "refine_radius": (0.1, 0.4)}
    res = open_loop(run, data, refine_iters=60, **kw)
    r = res.refined
    assert r is not None and r.pred.shape == res.pred.shape
    step = np.abs(r.pred - res.pred)
    assert (step[:, :3] <= 0.1 + 1e-6).all() and (step[:, 3:] <= 0.4 + 1e-6).all()
    assert step.max() > 1e-3  # it moved
    err_policy = np.abs(res.pred[:, 3:] - res.truth[:, 3:]).mean()
    err_refined = np.abs(r.pred[:, 3:] - r.truth[:, 3:]).mean()
    # Refined against other goals than the pairs' (a wrong replay of the goal draws), the
    # rotations would not come nearer the recorded ones.
    assert err_refined < 0.7 * err_policy, (err_refined, err_policy)
    with pytest.raises(ExdofError, match="VUNet"):
        open_loop(run, data, pairs=32, refine_iters=5)

    from exdof.cli.main import main

    args = ["eval", "open-loop", "--runs", f"il={run}", "--data", str(data), "--pairs", "16", "--out", str(tmp_path)]
    assert main([*args, "--vunet", str(tmp_path / "vunet"), "--refine-iters", "5"]) == 0
    doc = json.loads((tmp_path / "open_loop.json").read_text())
    assert set(doc["runs"]["il"]["refined"]["metrics"]) == set(DOF) and doc["settings"]["refine_iters"] == 5


def test_rotation_metrics_recover_a_known_scale_and_the_phantom_translation():
    from exdof.eval.offline import rotation_metrics

    rng = np.random.default_rng(1)
    truth = rng.normal(size=(5000, 3)) * 0.3
    trans = rng.normal(size=(5000, 3)) * 0.02
    m = rotation_metrics(0.5 * truth + rng.normal(size=truth.shape) * 0.01, truth, trans)
    assert all(m.metrics[a]["slope"] == pytest.approx(0.5, abs=0.01) and m.metrics[a]["corr"] > 0.99 for a in "xyz")
    assert m.angle_ratio == pytest.approx(0.5, abs=0.02)
    assert m.phantom_translation == pytest.approx(np.median(np.linalg.norm(trans, axis=1)))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        rotation_metrics(truth[:, :2], truth[:, :2], trans[:, :2])


def test_pure_rotation_probe_end_to_end(arm_and_policy, tmp_path):
    from exdof.cli.main import main
    from exdof.eval.offline import pure_rotation

    data, run = arm_and_policy
    res = pure_rotation(run, data, max_angle=0.4, views=20, batch=8)
    assert res.truth.shape == res.pred.shape == res.translation.shape == (20, 3)
    assert (np.linalg.norm(res.truth, axis=1) <= 0.4 + 1e-9).all() and np.linalg.norm(res.truth, axis=1).max() > 0.1
    again = pure_rotation(run, data, max_angle=0.4, views=20, batch=8)
    assert np.array_equal(res.pred, again.pred)  # seeded
    args = ["eval", "open-loop", "--runs", f"il={run}", "--data", str(data), "--pairs", "16"]
    assert main([*args, "--pure-rotation", "0.4", "--derotate", "1", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "open_loop.json").read_text())
    assert doc["settings"]["derotate"] == 1 and set(doc["runs"]["il"]["pure_rotation"]["metrics"]) == {"x", "y", "z"}
