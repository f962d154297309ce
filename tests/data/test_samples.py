"""The sample pipeline end to end on simulated data: expanded actions equal the ground-truth
relative poses of the virtually rotated camera; gs+ covers six DoF; masks; goal pairs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from exdof import DualFisheye, action_to_pose
from exdof.data import Dataset
from exdof.data.samples import SampleConfig, Windows, augment, goal_pairs
from exdof.sim.collect import collect


@pytest.fixture(scope="module")
def wheeled(tmp_path_factory):
    out = tmp_path_factory.mktemp("gs") / "ds"
    collect("wheeled", ["wheeled/0", "wheeled/1"], 40, out, size=16)
    return out


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    out = tmp_path_factory.mktemp("arm") / "ds"
    collect("arm", ["arm/0"], 30, out, size=16)
    return out


def _batch(windows: Windows, n: int, seed: int = 0) -> dict:
    loader = torch.utils.data.DataLoader(
        windows, batch_size=n, shuffle=True, generator=torch.Generator().manual_seed(seed)
    )
    return next(iter(loader))


def test_expanded_actions_equal_the_rotated_cameras_relative_poses(wheeled):
    w = Windows(wheeled, horizon=8, stride=1)
    T_c = Dataset(wheeled).meta["T_c"]
    batch = _batch(w, 32)
    s = augment(batch, SampleConfig(mode="gs+"), T_c, torch.Generator().manual_seed(1))
    C = batch["camera_pose"].double()  # ground-truth camera poses in the world
    T = torch.zeros(32, 4, 4, dtype=torch.float64)
    T[:, :3, :3], T[:, 3, 3] = s["rotation"].double(), 1.0
    virtual = C @ T[:, None]  # the virtually rotated cameras in the world
    truth = torch.linalg.inv(virtual[:, :1]) @ virtual[:, 1:]
    np.testing.assert_allclose(action_to_pose(s["actions"].double()).numpy(), truth.numpy(), atol=1e-5)


def test_gs_plus_covers_six_dof_and_gs_minus_three(wheeled):
    w = Windows(wheeled, horizon=8)
    T_c = Dataset(wheeled).meta["T_c"]
    batch = _batch(w, 64)
    plus = augment(batch, SampleConfig(mode="gs+"), T_c, torch.Generator().manual_seed(2))["actions"]
    std = plus.reshape(-1, 6).std(0)
    assert (std[[2, 3, 4]] > 0.3 * std[[0, 1, 5]].mean()).all(), std
    minus = augment(batch, SampleConfig(mode="gs-"), T_c, torch.Generator().manual_seed(2))["actions"]
    assert minus[..., 2:5].abs().max() < 1e-6 and minus[..., [0, 5]].abs().max() > 0.05


def test_images_and_masks_get_the_same_rotation(wheeled):
    w = Windows(wheeled, horizon=2)
    T_c = Dataset(wheeled).meta["T_c"]
    batch = _batch(w, 4)
    s = augment(batch, SampleConfig(mode="gs+", roi=(-0.5, 0.0, 0.5, 0.9)), T_c, torch.Generator().manual_seed(3))
    cam = DualFisheye(16)
    frame = batch["images"][0, 1].permute(2, 0, 1).float() / 255
    torch.testing.assert_close(s["images"][0, 1], cam.rotate(frame, s["rotation"][0]), atol=1e-5, rtol=0)
    body = cam.warp(batch["mask"][:1, None].float(), cam.rotation_warp(s["rotation"][:1]), mode="nearest")[0, 0] > 0.5
    assert not (s["mask"][0, 0] & body).any()  # the rotated robot body is masked out
    assert not s["mask"][0, 0][~cam.circle_mask()].any()
    assert s["roi"].any() and not s["roi"][..., 16:].any()  # the RoI: front lens only


def test_arm_mode_uses_native_6dof_actions(arm):
    w = Windows(arm, horizon=4)
    batch = _batch(w, 8)
    s = augment(batch, SampleConfig(mode="arm"), None, torch.Generator().manual_seed(0))
    C = batch["camera_pose"].double()
    truth = torch.linalg.inv(C[:, :1]) @ C[:, 1:]
    np.testing.assert_allclose(action_to_pose(s["actions"].double()).numpy(), truth.numpy(), atol=1e-5)
    assert torch.equal(s["rotation"], torch.eye(3).expand(8, 3, 3))


def test_goal_pairs_and_workers(wheeled):
    w = Windows(wheeled, horizon=8)
    T_c = Dataset(wheeled).meta["T_c"]
    loader = torch.utils.data.DataLoader(w, batch_size=8, num_workers=2, shuffle=False)
    batch = next(iter(loader))
    s = augment(batch, SampleConfig(), T_c, torch.Generator().manual_seed(0))
    I0, IG, i, mG, *_ = goal_pairs(s, torch.Generator().manual_seed(0))
    assert I0.shape == IG.shape == (8, 3, 16, 32) and ((i >= 1) & (i <= 8)).all()
    assert torch.equal(IG, s["images"][torch.arange(8), i]) and mG.shape == (8, 16, 32)
    with pytest.raises(ValueError, match="mode"):
        SampleConfig(mode="gs")


@pytest.mark.parametrize("mode", ["gs+", "gs-"])
def test_lazy_frames_give_the_eager_pairs_bit_for_bit(wheeled, mode):
    """``augment(lazy=True)`` warps only the pair's frames when goal_pairs asks: the same pairs,
    masks, labels and later draws as the eager batch (gs- has no warp and stays eager)."""
    w = Windows(wheeled, horizon=8)
    T_c = Dataset(wheeled).meta["T_c"]
    batch = _batch(w, 12, seed=3)
    out = []
    for lazy in (False, True):
        gen = torch.Generator().manual_seed(7)
        s = augment(batch, SampleConfig(mode=mode, roi=(-0.45, -0.05, 0.45, 0.75)), T_c, gen, lazy=lazy)
        out.append((s, goal_pairs(s, gen, reverse=0.5, min_index=0), torch.rand(3, generator=gen)))
    (eager, pe, after_e), (lazy, pl, after_l) = out
    assert ("images" in lazy) == (mode != "gs+") and ("lazy_images" in lazy) == (mode == "gs+")
    for a, b in zip(pe, pl, strict=True):
        assert (a is None and b is None) or (torch.equal(a, b) and a.is_contiguous() == b.is_contiguous())
    for k in ("actions", "mask", "rotation", "roi"):
        assert torch.equal(eager[k], lazy[k]), k
    assert torch.equal(after_e, after_l)  # the same draws, so training after it is the same
    if mode == "gs+":
        index = torch.tensor([[8, 0, 3]] * 12)
        assert torch.equal(lazy["lazy_images"].take(index), eager["images"][torch.arange(12)[:, None], index])
        assert not torch.equal(pl.current, pl.goal)


def test_reversed_goal_pairs_are_the_recording_played_backwards(wheeled):
    """Reversed pairs: current I(i), goal I(0); the true relative pose is the inverse of a(i),
    and the imitation targets are the poses of frames i-1, ..., 0 (then 0) in frame i, all checked
    against the recorded camera poses."""
    w = Windows(wheeled, horizon=8)
    batch = _batch(w, 16)
    s = augment(batch, SampleConfig(mode="gs+"), Dataset(wheeled).meta["T_c"], torch.Generator().manual_seed(1))
    pairs = goal_pairs(s, torch.Generator().manual_seed(2), reverse=0.5)
    ar = torch.arange(16)
    rev, i = pairs.reversed, pairs.index
    assert 0 < int(rev.sum()) < 16
    assert torch.equal(pairs.current[rev], s["images"][ar, i][rev]) and torch.equal(
        pairs.goal[rev], s["images"][rev, 0]
    )
    assert torch.equal(pairs.current[~rev], s["images"][~rev, 0])
    assert torch.equal(pairs.mask, s["mask"][ar, pairs.goal_index])
    # Camera poses of the window in the (rotated) frame of step 0, from the actions.
    P = torch.cat([torch.eye(4, dtype=torch.float64).expand(16, 1, 4, 4), action_to_pose(s["actions"].double())], 1)
    rel = pairs.relative_pose(s["actions"])
    for b in range(16):
        cur, goal = (i[b], 0) if rev[b] else (0, i[b])
        truth = torch.linalg.inv(P[b, cur]) @ P[b, goal]
        torch.testing.assert_close(rel[b], truth, atol=1e-5, rtol=0)
        targets = action_to_pose(pairs.sequence_targets(s["actions"])[b].double())
        for j in range(1, 9):
            frame = max(int(i[b]) - j, 0) if rev[b] else min(j, int(i[b]))
            want = torch.linalg.inv(P[b, cur]) @ P[b, frame]
            torch.testing.assert_close(targets[j - 1], want, atol=1e-4, rtol=0)


def test_the_current_view_as_its_own_goal(wheeled):
    w = Windows(wheeled, horizon=8)
    s = augment(_batch(w, 32), SampleConfig(mode="gs+"), Dataset(wheeled).meta["T_c"], torch.Generator().manual_seed(1))
    pairs = goal_pairs(s, torch.Generator().manual_seed(4), reverse=0.5, min_index=0)
    still = pairs.index == 0
    assert 0 < int(still.sum()) < 32
    assert torch.equal(pairs.current[still], pairs.goal[still])
    torch.testing.assert_close(
        pairs.relative_pose(s["actions"])[still], torch.eye(4, dtype=torch.float64).expand(int(still.sum()), 4, 4)
    )
    assert pairs.sequence_targets(s["actions"])[still].abs().max() < 1e-6
    with pytest.raises(ValueError, match="min_index"):
        goal_pairs(s, torch.Generator(), min_index=2)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_augment_on_cuda_equals_cpu(wheeled):
    windows = Windows(wheeled, horizon=8)
    batch = _batch(windows, 8)
    cfg = SampleConfig(mode="gs+")
    T_c = Dataset(wheeled).meta["T_c"]
    cpu = augment(batch, cfg, T_c, torch.Generator().manual_seed(3))
    gpu = augment(batch, cfg, T_c, torch.Generator().manual_seed(3), device="cuda")
    torch.testing.assert_close(gpu["images"].cpu(), cpu["images"], atol=1e-4, rtol=0)
    torch.testing.assert_close(gpu["actions"].cpu(), cpu["actions"], atol=1e-5, rtol=0)


def test_rotated_goals_match_a_really_rotated_camera_and_their_labels():
    """The goal's extra rotation (``rotate_goals``): its image is what the goal camera, really
    rotated by the recorded rotvec about its centre, sees (an analytic render), and
    ``relative_pose`` / ``sequence_targets`` carry that rotation."""
    from exdof import random_rotation
    from exdof.data.samples import GoalPairs, rotate_goals
    from exdof.geometry import axis_angle_to_matrix, pose_to_action, rotation_angle
    from exdof.geometry.analytic import render_dualfisheye

    cam, B, N = DualFisheye(128), 6, 8
    g = torch.Generator().manual_seed(3)
    R0 = random_rotation(B, generator=g, dtype=torch.float64)
    R1 = random_rotation(B, generator=g, max_angle=0.5, dtype=torch.float64)  # the recorded goal, in frame 0
    P1 = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    P1[:, :3, :3], P1[:, :3, 3] = R1, torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.1
    actions = pose_to_action(P1)[:, None].repeat(1, N, 1).float()  # a(1..N): the goal reached at step 1
    pairs = GoalPairs(
        current=render_dualfisheye(cam, R0).float(),
        goal=render_dualfisheye(cam, R0 @ R1).float(),
        index=torch.full((B,), 4),  # the goal is frame 4 (a(4) = a(1): it moved in the first step)
        mask=cam.circle_mask().expand(B, -1, -1).clone(),
        reversed=torch.zeros(B, dtype=torch.bool),
        goal_index=torch.full((B,), 4),
    )
    out = rotate_goals(pairs, cam, 0.6, torch.Generator().manual_seed(5))
    angle = torch.linalg.vector_norm(out.goal_rotvec, dim=-1)
    assert bool((angle <= 0.6).all()) and float(angle.max()) > 0.1
    Rg = axis_angle_to_matrix(out.goal_rotvec)
    truth = render_dualfisheye(cam, R0 @ R1 @ Rg)
    inside = out.mask & cam.circle_mask()
    assert inside.float().mean() > 0.6  # the loss still sees most of the circles
    err = (out.goal.double() - truth).abs().permute(1, 0, 2, 3)[:, inside]
    assert float(10 * torch.log10(1.0 / (err**2).mean())) > 35.0
    rel = out.relative_pose(actions)
    torch.testing.assert_close(rel[:, :3, :3], R1 @ Rg, atol=1e-5, rtol=0)
    torch.testing.assert_close(rel[:, :3, 3], P1[:, :3, 3], atol=1e-5, rtol=0)  # the centre stays
    targets = action_to_pose(out.sequence_targets(actions).double())
    torch.testing.assert_close(targets[:, 3:], rel[:, None].expand(B, N - 3, 4, 4), atol=1e-4, rtol=0)
    half = axis_angle_to_matrix(out.goal_rotvec * 0.5)  # step 2 of 4: half the extra rotation
    torch.testing.assert_close(targets[:, 1, :3, :3], R1 @ half, atol=1e-4, rtol=0)
    # A bounded policy turns at most b per step: the extra rotation then spreads over
    # max(i, ceil(theta / b)) steps (a still goal's 0.6 rad over 4 steps of 0.15 rad).
    b = 0.1
    spread = action_to_pose(out.sequence_targets(actions, turn_per_step=b).double())
    k = torch.maximum(torch.full((B,), 4), torch.ceil(angle.double() / b).long())
    for n in range(N):
        share = ((n + 1) / k).clamp_max(1.0)
        want = R1 @ axis_angle_to_matrix(out.goal_rotvec.double() * share[:, None])
        torch.testing.assert_close(spread[:, n, :3, :3], want, atol=1e-4, rtol=0)
    still = out._replace(index=torch.zeros(B, dtype=torch.long), goal_index=torch.zeros(B, dtype=torch.long))
    steps = action_to_pose(still.sequence_targets(actions, turn_per_step=b).double())
    turns = torch.cat([torch.eye(3, dtype=torch.float64).expand(B, 1, 3, 3), steps[..., :3, :3]], 1)
    per_step = rotation_angle(turns[:, :-1].transpose(-1, -2) @ turns[:, 1:])
    assert float(per_step.max()) <= b + 1e-5  # no step turns more than the bound
    torch.testing.assert_close(steps[:, -1, :3, :3], axis_angle_to_matrix(out.goal_rotvec.double()), atol=1e-4, rtol=0)
    assert torch.equal(out.current, pairs.current)
    back = out._replace(reversed=torch.ones(B, dtype=torch.bool)).relative_pose(actions)  # goal I(0) seen from I(4)
    torch.testing.assert_close(back[:, :3, :3], R1.transpose(1, 2) @ Rg, atol=1e-5, rtol=0)


def test_goal_rotation_is_an_envnet_and_il_setting():
    from exdof.errors import ConfigError
    from exdof.train import resolve

    assert resolve("envnet", "tiny", data=("d",), out="o", vunet="v", goal_rotation=0.5).sample.goal_rotation == 0.5
    with pytest.raises(ConfigError, match="goal_rotation"):
        resolve("objnet", "tiny", data=("d",), out="o", vunet="v", goal_rotation=0.5)
    with pytest.raises(ConfigError, match="goal_rotation"):
        SampleConfig(goal_rotation=4.0)


def test_swap_scene_keeps_the_rois_goal_and_the_current_view_around_it():
    """``swap_scene``: a swapped pair's goal is the goal inside the RoI and the current view
    outside it; an unswapped pair, its labels and loss masks are untouched; the share is the
    probability per pair."""
    from exdof.data.samples import GoalPairs, roi_mask, swap_scene

    cam, B = DualFisheye(16), 400
    g = torch.Generator().manual_seed(0)
    pairs = GoalPairs(
        current=torch.rand(B, 3, 16, 32, generator=g),
        goal=torch.rand(B, 3, 16, 32, generator=g),
        index=torch.randint(1, 9, (B,), generator=g),
        mask=torch.rand(B, 16, 32, generator=g) > 0.5,
        reversed=torch.zeros(B, dtype=torch.bool),
        goal_index=torch.randint(1, 9, (B,), generator=g),
    )
    roi = roi_mask(cam, (-0.45, -0.05, 0.45, 0.75))
    out = swap_scene(pairs, roi, 0.3, torch.Generator().manual_seed(1))
    assert torch.equal(out.goal[:, :, roi], pairs.goal[:, :, roi])
    swapped = (out.goal != pairs.goal).flatten(1).any(1)
    assert 0.2 < float(swapped.float().mean()) < 0.4
    torch.testing.assert_close(out.goal[swapped][:, :, ~roi], pairs.current[swapped][:, :, ~roi], atol=0, rtol=0)
    assert torch.equal(out.goal[~swapped], pairs.goal[~swapped])
    for name in ("current", "index", "mask", "goal_index"):
        assert torch.equal(getattr(out, name), getattr(pairs, name))
    assert torch.equal(swap_scene(pairs, roi, 0.0, g).goal, pairs.goal)
    assert torch.equal(swap_scene(pairs, roi, 1.0, g).goal[:, :, ~roi], pairs.current[:, :, ~roi])


def test_roi_swap_is_an_objnet_setting():
    from exdof.errors import ConfigError
    from exdof.train import resolve

    kw = {"data": ("d",), "out": "o", "vunet": "v"}
    assert resolve("objnet", "tiny", roi_swap=0.5, **kw).sample.roi_swap == 0.5
    with pytest.raises(ConfigError, match="a setting of objnet"):
        resolve("envnet", "tiny", roi_swap=0.5, roi=(-0.5, 0.0, 0.5, 0.5), **kw)
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="roi_swap"):
            SampleConfig(roi=(-0.5, 0.0, 0.5, 0.5), roi_swap=bad)
    with pytest.raises(ConfigError, match="roi_swap needs an RoI"):
        SampleConfig(roi_swap=0.5)
