"""Training runs end to end at the ``tiny`` preset: every model, exact resumption after a real
kill, DDP with two gloo processes, and clear errors."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from exdof.cli.main import main
from exdof.models import load
from exdof.sim.collect import collect
from exdof.train import TrainConfig, TrainError, resolve, train


@pytest.fixture(scope="module")
def gs(tmp_path_factory):
    out = tmp_path_factory.mktemp("gs") / "ds"
    collect("wheeled", ["wheeled/0"], 70, out, size=16)
    return out


@pytest.fixture(scope="module")
def vunet_run(gs, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "vunet"
    train(resolve("vunet", "tiny", data=(str(gs),), out=str(run), steps=4), progress=False)
    return run


def _weights(run: Path) -> dict[str, torch.Tensor]:
    latest = json.loads((run / "latest.json").read_text())
    return load_file(str(run / latest["checkpoint"] / "model.safetensors"))


def test_vunet_run_writes_everything_and_loads(vunet_run):
    run = vunet_run
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["config"]["model"] == "vunet" and cfg["config"]["seed"] == 0 and cfg["provenance"]["git"]
    assert cfg["autocast"] in ("bfloat16", "off")  # what the run's precision resolved to here
    assert json.loads((run / "latest.json").read_text())["step"] == 4
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_0000002", "step_0000004"]
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[0] == "step,split,metric,value" and any(",train,J_v," in r for r in rows)
    assert (run / "val" / "step_0000004.png").stat().st_size > 1000
    assert list((run / "tb").glob("events.out.tfevents*"))
    base = json.loads((run / "baselines.json").read_text())
    assert len(base["copy"]) == 8 and len(base["rotation_only"]) == 8
    model = load(run)
    pred = model.predict(torch.rand(1, 3, 16, 32), torch.zeros(1, 8, 6))
    assert pred.shape == (1, 8, 3, 16, 32)


@pytest.mark.parametrize("kind", ["envnet", "objnet", "il"])
def test_policies_train_through_the_frozen_vunet(gs, vunet_run, tmp_path, kind):
    before = _weights(vunet_run)
    run = tmp_path / kind
    vunet = None if kind == "il" else str(vunet_run)
    train(resolve(kind, "tiny", data=(str(gs),), out=str(run), steps=2, vunet=vunet), progress=False)
    policy = load(run, expect="policy")
    a = policy.act(torch.rand(2, 3, 16, 32), torch.rand(2, 3, 16, 32))
    assert a.shape == (2, 8, 6)
    m = json.loads((run / "metrics.json").read_text())
    assert {f"corr_{d}" for d in ("x", "y", "z", "roll", "pitch", "yaw")} <= set(m)
    after = _weights(vunet_run)
    assert all(torch.equal(before[k], after[k]) for k in before)  # the VUNet stayed frozen


def _cli_train(gs: Path, out: Path, steps: int) -> list[str]:
    return [
        sys.executable, "-m", "exdof.cli.main", "train", "vunet", "--preset", "tiny", "--data", str(gs),
        "--out", str(out), "--steps", str(steps), "--checkpoint-every", "3", "--val-every", "100", "--workers", "1",
    ]  # fmt: skip


def test_a_killed_run_resumes_to_identical_weights(gs, tmp_path):
    steps = 30
    straight = tmp_path / "straight"
    subprocess.run(_cli_train(gs, straight, steps), check=True, capture_output=True, timeout=600)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_cli_train(gs, killed, steps), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (killed / "latest.json").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    at_kill = json.loads((killed / "latest.json").read_text())["step"]
    assert 3 <= at_kill < steps, "the run was not killed part-way: the test proves nothing"
    assert main(_cli_train(gs, killed, steps)[3:]) == 0  # resume in-process from the last checkpoint
    a, b = _weights(straight), _weights(killed)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_ddp_with_two_gloo_processes(gs, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += _cli_train(gs, run, 4)[1:]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    ddp = json.loads((run / "ddp.json").read_text())
    assert ddp == {**ddp, "world_size": 2, "in_sync": True}
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
    assert load(run).image_size == 16


def test_clear_errors(gs, vunet_run, tmp_path, capsys):
    with pytest.raises(TrainError, match="another configuration"):
        train(resolve("vunet", "tiny", data=(str(gs),), out=str(vunet_run), steps=4, lr=0.5), progress=False)
    with pytest.raises(TrainError, match="16 px per lens, this run expects 64"):
        train(resolve("vunet", "cpu", data=(str(gs),), out=str(tmp_path / "x"), steps=1), progress=False)
    assert main(["train", "envnet", "--preset", "tiny", "--data", str(gs), "--out", str(tmp_path / "e")]) == 2
    assert "--vunet" in capsys.readouterr().err
    assert main(["train", "envnet", "--preset", "tiny", "--data", str(gs), "--out", str(tmp_path / "e"),
                 "--vunet", str(tmp_path / "nothing")]) == 2  # fmt: skip
    assert "does not exist" in capsys.readouterr().err
    assert main(["train", "vunet", "--preset", "tiny", "--data", str(gs), "--out", str(tmp_path / "w"),
                 "--widths", "4", "4"]) == 2  # fmt: skip
    assert "widths must have 5 entries for 16 px" in capsys.readouterr().err


def test_predict_cli(vunet_run, tmp_path, capsys):
    from exdof.images import write_image

    img = tmp_path / "in.png"
    write_image(img, torch.rand(3, 32, 64))  # another size: resized to the model's
    out = tmp_path / "pred.png"
    assert main(["predict", str(vunet_run), str(img), "--actions", "0.1,0,0,0,0,0;0,0,0,0,0,0.5", "-o", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert main(["predict", str(vunet_run), str(img), "--actions", "0.1,0,0", "-o", str(out)]) == 2
    assert "expected 6" in capsys.readouterr().err


def test_a_resumed_policy_run_keeps_its_vunet_checkpoint(gs, tmp_path):
    v, e = tmp_path / "v", tmp_path / "e"
    train(resolve("vunet", "tiny", data=(str(gs),), out=str(v), steps=2), progress=False)
    train(resolve("envnet", "tiny", data=(str(gs),), out=str(e), steps=2, vunet=str(v)), progress=False)
    train(resolve("vunet", "tiny", data=(str(gs),), out=str(v), steps=4), progress=False)  # the VUNet goes on
    train(resolve("envnet", "tiny", data=(str(gs),), out=str(e), steps=4, vunet=str(v)), progress=False)
    doc = json.loads((e / "config.json").read_text())
    assert doc["vunet_checkpoint"].endswith("step_0000002")
    # The first segment's provenance stays; the resume that trained is appended, one that had
    # nothing left to train is not.
    first = doc["provenance"]
    assert [r["step"] for r in doc["resumed"]] == [2] and doc["resumed"][0]["git"] == first["git"]
    train(resolve("envnet", "tiny", data=(str(gs),), out=str(e), steps=4, vunet=str(v)), progress=False)
    again = json.loads((e / "config.json").read_text())
    assert again["provenance"] == first and [r["step"] for r in again["resumed"]] == [2]


def test_a_run_stopped_before_its_first_checkpoint_starts_afresh(gs, tmp_path):
    # The state a run killed before its first checkpoint leaves: config.json, no latest.json.
    v, e = tmp_path / "v", tmp_path / "e"
    train(resolve("vunet", "tiny", data=(str(gs),), out=str(v), steps=2), progress=False)
    train(resolve("envnet", "tiny", data=(str(gs),), out=str(e), steps=2, vunet=str(v)), progress=False)
    doc = json.loads((e / "config.json").read_text())
    doc["provenance"]["git"] = "an-older-revision"
    (e / "config.json").write_text(json.dumps(doc))
    (e / "latest.json").unlink()
    shutil.rmtree(e / "checkpoints")
    train(resolve("vunet", "tiny", data=(str(gs),), out=str(v), steps=4), progress=False)  # the VUNet goes on
    train(resolve("envnet", "tiny", data=(str(gs),), out=str(e), steps=2, vunet=str(v)), progress=False)
    again = json.loads((e / "config.json").read_text())
    assert again["provenance"]["git"] != "an-older-revision" and "resumed" not in again
    assert again["vunet_checkpoint"].endswith("step_0000004")


def test_goal_limits():
    from exdof.train import resolve
    from exdof.train.run import goal_limit

    base = dict(data=("x",), vunet="v", out="o")
    cfg = resolve("envnet", "tiny", **base)
    assert goal_limit(cfg, 0) is None and goal_limit(cfg, None) is None
    cfg = resolve("envnet", "tiny", goal_curriculum=80, **base)
    assert [goal_limit(cfg, s) for s in (0, 40, 79, 80)] == [1, 4, 7, None]
    cfg = resolve("envnet", "tiny", goal_curriculum=80, goal_max_index=3, **base)
    assert [goal_limit(cfg, s) for s in (0, 40, 80, None)] == [1, 3, 3, 3]
    with pytest.raises(ValueError, match="goal_max_index"):
        resolve("envnet", "tiny", goal_max_index=9, **base)
    with pytest.raises(ValueError, match="goal_min_index"):
        resolve("envnet", "tiny", goal_min_index=2, **base)
    with pytest.raises(ValueError, match="reverse_goals"):
        resolve("envnet", "tiny", reverse_goals=1.5, **base)


def test_a_fresh_run_starts_from_another_runs_weights(gs, vunet_run, tmp_path):
    """init: the new run's first weights are the other run's (with a vanishing learning rate
    one step leaves them equal); reversed and still goals train too."""
    a = tmp_path / "a"
    common = dict(data=(str(gs),), vunet=str(vunet_run), reverse_goals=0.5, goal_min_index=0, goal_max_index=3)
    train(resolve("envnet", "tiny", out=str(a), steps=2, **common), progress=False)
    b = tmp_path / "b"
    train(resolve("envnet", "tiny", out=str(b), steps=1, lr=1e-12, init=str(a), **common), progress=False)
    wa, wb = _weights(a), _weights(b)
    params = [k for k in wa if "running" not in k and "num_batches" not in k]  # BatchNorm statistics move
    assert all(torch.allclose(wa[k].float(), wb[k].float(), atol=1e-6) for k in params)
    c = tmp_path / "c"
    train(resolve("envnet", "tiny", out=str(c), steps=1, lr=1e-12, **common), progress=False)
    wc = _weights(c)
    assert not all(torch.allclose(wa[k].float(), wc[k].float(), atol=1e-6) for k in params)


def _self_mask_file(path: Path, size: int = 16) -> Path:
    from exdof.models.masks import write_mask_file

    m = np.zeros((size, 2 * size), bool)
    m[size * 3 // 4 :, size // 4 : size * 3 // 4] = True
    m[size * 3 // 4 :, size + size // 4 : size + size * 3 // 4] = True
    return write_mask_file(m, path)


def test_the_robot_aware_recipe_trains_records_and_resumes(gs, vunet_run, tmp_path):
    """The self-view mask, per-step increments with the bound from the data, and the VCR
    curriculum, end to end: recorded in config.json and model.json, applied by the loaded policy,
    resumed only with the same mask."""
    from exdof.data.samples import Windows
    from exdof.geometry import rotation_angle

    mask_file = _self_mask_file(tmp_path / "mask.png", 32)  # another size: resized to the run's
    run = tmp_path / "robot_aware"
    cfg = resolve(
        "envnet", "tiny", data=(str(gs),), out=str(run), steps=2, vunet=str(vunet_run),
        self_mask_file=str(mask_file), step_bound="auto", vcr_curriculum=10,
    )  # fmt: skip
    train(cfg, progress=False)
    rec = json.loads((run / "config.json").read_text())["resolved"]
    # The auto bound from the data, computed here independently from the recorded camera poses.
    w = Windows(gs, split="train")
    C = torch.as_tensor(w.ds.episode(0)["camera_pose"][...])
    rel = torch.linalg.inv(C[:-1]) @ C[1:]
    t99 = float(np.quantile(torch.linalg.vector_norm(rel[:, :3, 3], dim=-1).numpy(), 0.99))
    r99 = float(np.quantile(rotation_angle(rel[:, :3, :3]).numpy(), 0.99))
    assert rec["step_bound"] == pytest.approx([1.25 * t99, 1.25 * r99], rel=1e-9)
    assert rec["self_mask"]["fraction"] == pytest.approx(0.25 * 0.5)
    policy = load(run, expect="policy")
    assert policy.config.step_bound == pytest.approx((1.25 * t99, 1.25 * r99))
    assert policy.self_region.shape == (16, 32) and int(policy.self_region.sum()) == 4 * 8 * 2
    # Resuming with another mask is refused.
    other = _self_mask_file(tmp_path / "other.png")
    with pytest.raises(TrainError, match="another configuration"):
        train(TrainConfig.from_dict({**cfg.flat(), "steps": 3, "self_mask_file": str(other)}), progress=False)
    # The same file changed in place: the checkpoint's model differs, also refused.
    _self_mask_file(mask_file, 16)
    from exdof.models.masks import read_mask_file, write_mask_file

    m = read_mask_file(mask_file)
    m[0, :4] = True
    write_mask_file(m, mask_file)
    with pytest.raises(TrainError, match="self-view mask file or the data changed"):
        train(TrainConfig.from_dict({**cfg.flat(), "steps": 3}), progress=False)
    with pytest.raises(ValueError, match="settings of the policies"):
        resolve("vunet", "tiny", data=("x",), out="o", self_mask_file=str(mask_file))


def test_j_i_leaves_the_self_view_out(gs, vunet_run, tmp_path):
    """The gradient of the policy loss reaches no predicted pixel of the self-view."""
    from exdof.data.samples import Windows, augment
    from exdof.models.io import load as load_model
    from exdof.models.masks import encode_mask, read_mask_file
    from exdof.train.run import build_model, step_loss
    from exdof.train.validation import step_generator

    cfg = resolve("envnet", "tiny", data=(str(gs),), out=str(tmp_path / "r"), vunet=str(vunet_run))
    w = Windows(gs)
    mask = read_mask_file(_self_mask_file(tmp_path / "m.png"), 16)
    torch.manual_seed(0)
    policy = build_model(cfg, w.camera, None, encode_mask(mask))
    vunet = load_model(vunet_run)
    batch = torch.utils.data.default_collate([w[i] for i in range(4)])
    sample = augment(batch, cfg.sample, None, step_generator(0, 0), camera=w.camera)
    seen = {}

    def keep(module, args, out):
        out.retain_grad()
        seen["pred"] = out

    handle = vunet.register_forward_hook(keep)
    loss, _ = step_loss(cfg, policy, vunet, sample, step_generator(0, 0))
    handle.remove()
    loss.backward()
    g = seen["pred"].grad.abs().sum(dim=(0, 1, 2))  # (H, 2H)
    sel = torch.from_numpy(mask)
    assert float(g[sel].sum()) == 0.0 and float(g[~sel].sum()) > 0


def test_vcr_curriculum_angles():
    from exdof.data.samples import SampleConfig

    c = SampleConfig(vcr_curriculum=100, vcr_start_angle=0.5)
    assert [c.at_step(s).max_angle for s in (0, 50)] == pytest.approx([0.5, 0.5 + (math.pi - 0.5) / 2])
    assert c.at_step(100).max_angle is None and c.at_step(None) is c  # uniform on SO(3) once it ends
    c = SampleConfig(vcr_curriculum=10, vcr_start_angle=0.2, max_angle=1.0)
    assert c.at_step(5).max_angle == pytest.approx(0.6) and c.at_step(10).max_angle == 1.0
    with pytest.raises(ValueError, match="vcr_start_angle"):
        SampleConfig(vcr_curriculum=10, vcr_start_angle=1.5, max_angle=1.0)
    assert SampleConfig(max_angle=0.05).max_angle == 0.05  # no curriculum: the start angle is not checked


def test_cli_flags_of_the_recipe(gs, vunet_run, tmp_path):
    out = tmp_path / "cli"
    argv = ["train", "envnet", "--preset", "tiny", "--data", str(gs), "--out", str(out), "--vunet", str(vunet_run),
            "--steps", "1", "--step-bound", "0.05", "0.1", "--self-mask-file", str(_self_mask_file(tmp_path / "m.npy")),
            "--vcr-curriculum", "5", "--vcr-start-angle", "0.4"]  # fmt: skip
    assert main(argv) == 0
    c = json.loads((out / "config.json").read_text())["config"]
    assert c["net"]["step_bound"] == [0.05, 0.1] and c["sample"]["vcr_curriculum"] == 5
    assert load(out).config.step_bound == (0.05, 0.1)


def test_policy_correlations_score_each_policys_action_at_the_goals_step(gs):
    """Validation compares a(i) with the goal I(i)'s true pose: a policy whose a(j) is the
    window's true a(j) scores 1 on every moving DoF (its first action alone would not)."""
    from exdof.data.samples import SampleConfig, Windows
    from exdof.train.validation import fixed_batches, policy_correlations

    w = Windows(gs)
    batches = fixed_batches(w, SampleConfig(mode="gs+"), w.camera, 8, 32, seed=0)

    class Oracle(torch.nn.Module):
        def forward(self, image, goal):
            for s, _ in batches:  # the sample whose current images these are
                if image.shape[0] == s["images"].shape[0] and torch.equal(image, s["images"][:, 0]):
                    return s["actions"]
            raise AssertionError("unknown batch")

    res = policy_correlations(Oracle(), batches)
    assert all(r == pytest.approx(1.0) for r in res["corr"].values())
    np.testing.assert_allclose(res["pred"], res["truth"])


def test_the_recorded_motion_term_adds_to_j_i(gs, vunet_run, tmp_path):
    """k_a adds k_a * J_a, J_a the L1 of the sequence to IL's targets for the same goal pairs;
    k_i weighs J_i."""
    from exdof.data.samples import Windows, augment, goal_pairs
    from exdof.models.io import load as load_model
    from exdof.train.run import build_model, step_loss
    from exdof.train.validation import step_generator

    w = Windows(gs)
    batch = torch.utils.data.default_collate([w[i] for i in range(4)])
    vunet = load_model(vunet_run)
    out = {}
    for k_a, k_i in ((0.0, 1.0), (2.0, 1.0), (2.0, 0.0)):
        cfg = resolve(
            "envnet", "tiny", data=(str(gs),), out=str(tmp_path / "r"), vunet=str(vunet_run), k_a=k_a, k_i=k_i
        )
        torch.manual_seed(0)
        policy = build_model(cfg, w.camera).eval()
        sample = augment(batch, cfg.sample, None, step_generator(0, 0), camera=w.camera)
        with torch.no_grad():
            loss, logged = step_loss(cfg, policy, vunet, sample, step_generator(0, 1))
            pairs = goal_pairs(sample, step_generator(0, 1))
            want = (policy(pairs.current, pairs.goal) - pairs.sequence_targets(sample["actions"])).abs().mean()
        out[k_a, k_i] = (float(loss), logged)
    plain, both, motion_only = out[0.0, 1.0], out[2.0, 1.0], out[2.0, 0.0]
    assert "J_a" not in plain[1] and both[1]["J_a"] == pytest.approx(float(want), rel=1e-5)
    assert both[0] == pytest.approx(plain[0] + 2.0 * float(want), rel=1e-5)
    # k_i weighs J_i: at 0 the loss is the recorded motion's term and the regulariser's.
    assert motion_only[0] == pytest.approx(both[0] - plain[1]["J_i"], rel=1e-5)


@pytest.mark.parametrize("kind", ["envnet", "objnet", "il"])
def test_a_policy_step_on_lazy_frames_is_the_eager_step(gs, vunet_run, tmp_path, kind):
    """The training step of a policy warps only its pairs' frames (augment(lazy=True)): the same
    loss and the same gradients, bit for bit, as on the eagerly warped batch."""
    from exdof.data.samples import Windows, augment
    from exdof.models.io import load as load_model
    from exdof.train.run import build_model, step_loss
    from exdof.train.validation import step_generator

    w = Windows(gs)
    batch = torch.utils.data.default_collate([w[i] for i in range(6)])
    cfg = resolve(kind, "tiny", data=(str(gs),), out=str(tmp_path / "r"), vunet=str(vunet_run), mode="gs+")
    vunet = None if kind == "il" else load_model(vunet_run)
    out = []
    for lazy in (False, True):
        torch.manual_seed(0)
        policy = build_model(cfg, w.camera)
        gen = step_generator(0, 3)
        sample = augment(batch, cfg.sample, None, gen, camera=w.camera, lazy=lazy)
        assert ("lazy_images" in sample) == lazy
        loss, logged = step_loss(cfg, policy, vunet, sample, gen, 3, w.camera)
        loss.backward()
        out.append((loss.detach(), logged, [p.grad.clone() for p in policy.parameters() if p.grad is not None]))
    (l0, g0, d0), (l1, g1, d1) = out
    assert torch.equal(l0, l1) and g0 == g1 and len(d0) == len(d1) > 0
    assert all(torch.equal(a, b) for a, b in zip(d0, d1, strict=True))


def test_an_lr_decay_resumes_from_a_constant_run_and_refuses_another_schedule(gs, tmp_path):
    """A checkpoint taken before the decay resumes into it to the weights of a run trained so from
    the start; a run that has begun to anneal is not continued on another schedule."""

    def cfg(out: Path, steps: int, lr_decay: int) -> TrainConfig:
        return resolve("vunet", "tiny", data=(str(gs),), out=str(out), steps=steps, lr_decay=lr_decay,
                       checkpoint_every=3, val_every=100)  # fmt: skip

    straight = tmp_path / "straight"
    train(cfg(straight, 9, 3), progress=False)
    staged = tmp_path / "staged"
    train(cfg(staged, 6, 0), progress=False)  # constant lr: the first 6 steps of the schedule
    train(cfg(staged, 9, 3), progress=False)
    a, b = _weights(straight), _weights(staged)
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [r.split(",") for r in (straight / "metrics.csv").read_text().splitlines()[1:]]
    lrs = {int(r[0]): float(r[3]) for r in rows if r[1] == "train" and r[2] == "lr"}
    assert lrs[9] < 0.5 * cfg(straight, 9, 3).optim.lr  # the last step anneals
    with pytest.raises(TrainError, match="--init"):
        train(cfg(straight, 12, 3), progress=False)  # steps 6..8 annealed; now they would not be


def test_an_envnet_trains_with_rotated_goals_and_resumes_into_them(gs, vunet_run, tmp_path):
    """Rotated goals from a step on: a run resumed into them reaches the weights of one trained
    so from the start; one that has begun to rotate its goals is not continued otherwise."""

    def cfg(out: Path, steps: int, **kw) -> TrainConfig:
        return resolve("envnet", "tiny", data=(str(gs),), out=str(out), steps=steps, vunet=str(vunet_run),
                       checkpoint_every=2, val_every=100, **kw)  # fmt: skip

    straight = tmp_path / "straight"
    train(cfg(straight, 4, goal_rotation=0.5, goal_rotation_start=2), progress=False)
    assert json.loads((straight / "config.json").read_text())["config"]["sample"]["goal_rotation"] == 0.5
    staged = tmp_path / "staged"
    train(cfg(staged, 2), progress=False)
    train(cfg(staged, 4, goal_rotation=0.5, goal_rotation_start=2), progress=False)
    a, b = _weights(straight), _weights(staged)
    assert all(torch.equal(a[k], b[k]) for k in a)
    plain = tmp_path / "plain"
    train(cfg(plain, 4), progress=False)
    assert not all(torch.equal(a[k], _weights(plain)[k]) for k in a)  # the rotated goals changed steps 2, 3
    with pytest.raises(TrainError, match="goal_rotation"):
        train(cfg(straight, 6, goal_rotation=0.5, goal_rotation_start=3), progress=False)


def test_the_gradient_clip_scales_to_the_norm_and_leaves_smaller_ones():
    """``_clip_gradient`` returns the global L2 norm (against a float64 sum), leaves the
    gradients bit for bit when off or under the limit, and scales them onto it when over."""
    from exdof.train.run import _clip_gradient

    gen = torch.Generator().manual_seed(0)
    params = [torch.nn.Parameter(torch.zeros(s)) for s in ((3, 4), (5,), (2, 2, 2))]
    opt = torch.optim.Adam(params)
    grads = [torch.randn(p.shape, generator=gen) for p in params]
    norm = math.sqrt(sum(float((g.double() ** 2).sum()) for g in grads))
    for max_norm in (0.0, 2 * norm):
        for p, g in zip(params, grads, strict=True):
            p.grad = g.clone()
        assert _clip_gradient(opt, max_norm) == pytest.approx(norm, rel=1e-6)
        assert all(torch.equal(p.grad, g) for p, g in zip(params, grads, strict=True))
    for p, g in zip(params, grads, strict=True):
        p.grad = g.clone()
    assert _clip_gradient(opt, norm / 4) == pytest.approx(norm, rel=1e-6)  # the norm before clipping
    clipped = math.sqrt(sum(float((p.grad.double() ** 2).sum()) for p in params))
    assert clipped == pytest.approx(norm / 4, rel=1e-5)
    assert all(torch.allclose(p.grad, g / 4, rtol=1e-5) for p, g in zip(params, grads, strict=True))
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="grad_clip"):
            resolve("vunet", "tiny", data=("x",), out="y", grad_clip=bad)


def test_a_run_clips_its_gradient_and_logs_the_norm(gs, tmp_path):
    """``--grad-clip`` is recorded and applied in the loop: a limit far above every norm trains
    the weights of an unclipped run, a tiny one others; every run logs the norms."""

    def run(name: str, *clip: str) -> Path:
        out = tmp_path / name
        argv = ["train", "vunet", "--preset", "tiny", "--data", str(gs), "--out", str(out), "--steps", "4", *clip]
        assert main(argv) == 0
        return out

    free, loose, tight = run("free"), run("loose", "--grad-clip", "1e9"), run("tight", "--grad-clip", "1e-6")
    assert json.loads((tight / "config.json").read_text())["config"]["optim"]["grad_clip"] == 1e-6
    a, b, c = _weights(free), _weights(loose), _weights(tight)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())
    rows = [r.split(",") for r in (tight / "metrics.csv").read_text().splitlines()[1:]]
    logged = {(int(r[0]), r[2]): float(r[3]) for r in rows if r[1] == "train"}
    steps = sorted({s for s, m in logged if m == "grad_norm"})
    assert steps and all(logged[s, "grad_norm_max"] >= logged[s, "grad_norm"] > 1e-6 for s in steps)


def test_a_run_stopped_at_a_step_goes_on_as_one_run(gs, tmp_path, capsys):
    """``--stop-at``: the run stops after that step (off the checkpoint grid: checkpointed and
    validated there) on the whole run's schedule; a second stop there trains nothing, and
    rerunning without it reaches the weights of the run trained in one go, lr decay included."""

    def argv(out: Path, *extra: str) -> list[str]:
        return [*_cli_train(gs, out, 9)[3:], "--lr-decay", "3", "--val-every", "4", *extra]

    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert main(argv(straight)) == 0
    assert main(argv(stopped, "--stop-at", "5")) == 0
    assert "trained to step 5 of 9" in capsys.readouterr().out
    latest = json.loads((stopped / "latest.json").read_text())
    assert latest["step"] == 5 and (stopped / latest["checkpoint"]).is_dir()
    rows = [r.split(",") for r in (stopped / "metrics.csv").read_text().splitlines()[1:]]
    assert {int(r[0]) for r in rows if r[1] == "val"} == {4, 5} and max(int(r[0]) for r in rows) == 5
    before = (stopped / "metrics.csv").read_text()
    assert main(argv(stopped, "--stop-at", "5")) == 0  # already there: nothing trained
    assert (stopped / "metrics.csv").read_text() == before
    assert main(argv(stopped)) == 0
    a, b = _weights(straight), _weights(stopped)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    capsys.readouterr()
    for bad in ("0", "10"):
        assert main(argv(tmp_path / "bad", "--stop-at", bad)) == 2
        assert f"stop_at must be in 1..steps (9), got {bad}" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()  # refused before the run folder is made
