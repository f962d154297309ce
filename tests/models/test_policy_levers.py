"""The policy's self-view mask and per-step increments (issue 23): masks round-trip through the
configs, hidden pixels cannot reach the output, and increments compose as poses, bounded."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from exdof.errors import ConfigError, ShapeError
from exdof.geometry import action_to_pose, invert_pose, pose_to_action
from exdof.models import Policy, PolicyConfig
from exdof.models.io import save_checkpoint
from exdof.models.masks import decode_mask, encode_mask, read_mask_file, resize_mask, write_mask_file
from exdof.models.policy import compose_increments

H = 16
WIDTHS = (4, 8, 8, 8)


@settings(max_examples=40, deadline=None)
@given(arrays(np.bool_, st.tuples(st.integers(1, 12), st.integers(1, 30))))
def test_masks_round_trip_through_text(mask):
    assert np.array_equal(decode_mask(encode_mask(mask)), mask)


@settings(max_examples=30, deadline=None)
@given(
    st.integers(2, 20).flatmap(lambda h: arrays(np.bool_, (h, 2 * h))),
    st.sampled_from([2, 3, 4, 5, 8, 16]),
)
def test_resized_masks_never_lose_a_shown_pixel(mask, size):
    """Any source pixel that shows the robot lies in a target pixel that is hidden."""
    out = resize_mask(mask, size)
    assert out.shape == (size, 2 * size)
    h = mask.shape[0]
    for y, x in zip(*np.nonzero(mask), strict=True):
        # The source pixel's centre, in the target's pixel grid.
        ty, tx = int((y + 0.5) * size / h), int((x + 0.5) * size / h)
        assert out[ty, tx], (y, x)
    if not mask.any():
        assert not out.any()


def test_mask_files_and_errors(tmp_path):
    m = np.zeros((8, 16), bool)
    m[6:, 2:5] = True
    for name in ("m.png", "m.npy"):
        assert np.array_equal(read_mask_file(write_mask_file(m, tmp_path / name)), m)
    assert read_mask_file(tmp_path / "m.png", 4).shape == (4, 8)
    with pytest.raises(ConfigError, match="does not exist"):
        read_mask_file(tmp_path / "missing.png")
    np.save(tmp_path / "square.npy", np.zeros((8, 8)))
    with pytest.raises(ConfigError, match=r"\(h, 2h\)"):
        read_mask_file(tmp_path / "square.npy")
    with pytest.raises(ConfigError, match="not an encoded"):
        decode_mask("8 16 !!!")
    with pytest.raises(ConfigError, match="16 bits for 8 x 16"):
        decode_mask("8 16 AAA=")  # two bytes where 128 bits are needed


def _mask() -> np.ndarray:
    m = np.zeros((H, 2 * H), bool)
    m[11:, 4:12] = True  # a gripper-like patch at the bottom of the front lens
    m[12:, H + 2 : H + 14] = True
    return m


def _policy(**kw) -> Policy:
    torch.manual_seed(0)
    return Policy(PolicyConfig(size=H, widths=WIDTHS, **kw)).eval()


def test_hidden_pixels_do_not_reach_the_actions():
    mask = _mask()
    p = _policy(self_mask=encode_mask(mask))
    img, goal = torch.rand(2, 1, 3, H, 2 * H)
    noisy_img, noisy_goal = img.clone(), goal.clone()
    sel = torch.from_numpy(mask)
    noisy_img[..., sel] = torch.rand_like(noisy_img[..., sel])
    noisy_goal[..., sel] = torch.rand_like(noisy_goal[..., sel])
    with torch.no_grad():
        a = p.act(img, goal)
        assert torch.equal(a, p.act(noisy_img, noisy_goal))
        # Without the mask the same change does show (the test can fail).
        q = _policy()
        assert not torch.allclose(q.act(img, goal), q.act(noisy_img, noisy_goal))
        # Extra pixels hidden per image (the moving links) behave the same way.
        links = torch.zeros(1, H, 2 * H, dtype=torch.bool)
        links[:, :3, :8] = True
        moved = img.clone()
        moved[..., links[0]] = 0.123
        assert torch.equal(p.act(img, goal, hide=links), p.act(moved, goal, hide=links))
        assert not torch.equal(p.act(img, goal), p.act(moved, goal))
    with pytest.raises(ShapeError, match="hide"):
        p.act(img, goal, hide=links[0])


def test_policy_config_checks_its_mask_and_bound():
    with pytest.raises(ConfigError, match="self_mask"):
        PolicyConfig(size=H, widths=WIDTHS, self_mask=encode_mask(np.zeros((8, 16), bool)))
    for bad in ((0.1,), (0.1, 0.0), ("a", 1)):
        with pytest.raises(ConfigError, match="step_bound"):
            PolicyConfig(size=H, widths=WIDTHS, step_bound=bad)
    assert PolicyConfig(size=H, widths=WIDTHS, step_bound=[0.05, 0.1]).step_bound == (0.05, 0.1)


def _compose_reference(inc: np.ndarray) -> np.ndarray:
    """Sequential float64 composition, one step at a time."""
    P = np.eye(4)
    out = []
    for d in inc:
        P = P @ action_to_pose(torch.as_tensor(d, dtype=torch.float64)).numpy()
        out.append(pose_to_action(torch.as_tensor(P)).numpy())
    return np.stack(out)


@settings(max_examples=25, deadline=None)
@given(arrays(np.float64, (5, 6), elements=st.floats(-0.3, 0.3)))
def test_increments_compose_as_poses(inc):
    got = compose_increments(torch.as_tensor(inc)[None])[0].numpy()
    ref = _compose_reference(inc)
    # Compare poses (rpy may wrap): the composed transforms are equal.
    Pg = action_to_pose(torch.as_tensor(got)).numpy()
    Pr = action_to_pose(torch.as_tensor(ref)).numpy()
    np.testing.assert_allclose(Pg, Pr, atol=1e-9)


def test_increment_outputs_are_bounded_per_step_and_reach_farther():
    bound = (0.05, 0.1)
    p = _policy(step_bound=bound)
    with torch.no_grad():
        p.out.bias.fill_(3.0)  # saturate: every increment near its bound, in one direction
        a = p.act(torch.rand(4, 3, H, 2 * H), torch.rand(4, 3, H, 2 * H)).double()
    P = action_to_pose(a)
    prev = torch.cat([torch.eye(4, dtype=P.dtype).expand(4, 1, 4, 4), P[:, :-1]], 1)
    step = pose_to_action(invert_pose(prev) @ P)  # each step's own motion
    lim = torch.tensor([bound[0]] * 3 + [bound[1]] * 3, dtype=step.dtype)
    assert (step.abs() <= lim + 1e-5).all()
    reach = torch.linalg.vector_norm(a[..., :3], dim=-1)
    assert (reach[:, 1:] > reach[:, :-1]).all()  # a(i) grows with i: a real horizon
    assert float(reach[0, -1]) > 8 * 0.9 * bound[0]


def test_increment_policy_gradients_are_finite_and_flow():
    p = _policy(step_bound=(0.07, 0.15)).train()
    a = p(torch.rand(2, 3, H, 2 * H), torch.rand(2, 3, H, 2 * H))
    a.square().sum().backward()
    g = p.out.weight.grad
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_mask_and_bound_survive_a_checkpoint(tmp_path):
    from exdof.models import load

    p = _policy(self_mask=encode_mask(_mask()), step_bound=(0.07, 0.15))
    save_checkpoint(tmp_path / "ckpt", p, torch.optim.Adam(p.parameters()), {"step": 1})
    q = load(tmp_path / "ckpt")
    assert q.config == p.config
    assert torch.equal(q.self_region, p.self_region)
    x = torch.rand(2, 1, 3, H, 2 * H)
    with torch.no_grad():
        torch.testing.assert_close(q.act(x[0], x[1]), p.act(x[0], x[1]))
    assert math.isclose(q.config.step_bound[1], 0.15)


def test_the_shipped_ur3e_mask_is_the_simulated_arms_self_view():
    """``"ur3e"`` names the shipped file, which equals SimArm's static mask rendered now."""
    from exdof.assets import SELF_MASK_SIZE, render_self_mask
    from exdof.models.masks import mask_path

    shipped = read_mask_file("ur3e")
    assert mask_path("ur3e").is_file() and shipped.shape == (SELF_MASK_SIZE, 2 * SELF_MASK_SIZE)
    rendered = render_self_mask()
    assert np.mean(shipped != rendered) < 1e-3  # regenerate with `python -m exdof.assets` if the arm changed
    assert 0.05 < shipped.mean() < 0.3 and shipped[:, :SELF_MASK_SIZE].any() and shipped[:, SELF_MASK_SIZE:].any()


# ------------------------------------------------------------------ self de-rotation (derotate)
def test_the_derotated_goal_has_the_current_views_orientation():
    """Against an analytic render: a goal taken by the camera turned by R, de-rotated by R, is
    the current view (a scene at infinity, so rotation only); de-rotating the other way is not."""
    from exdof.geometry import random_rotation
    from exdof.geometry.analytic import render_dualfisheye

    p = _policy(derotate=1)
    cam = p.camera
    g = torch.Generator().manual_seed(3)
    R0 = random_rotation(3, generator=g, dtype=torch.float64)
    R = random_rotation(3, generator=g, max_angle=1.0, dtype=torch.float64)
    current = render_dualfisheye(cam, R0, supersample=2).float()
    goal = render_dualfisheye(cam, R0 @ R, supersample=2).float()
    none = torch.zeros(3, H, 2 * H, dtype=torch.bool)
    seen, hidden = p.derotated_goal(goal, none, R)
    wrong, _ = p.derotated_goal(goal, none, R.transpose(1, 2))
    inside = cam.circle_mask()
    err = (seen - current).abs()[..., inside].mean()
    assert err < 0.01, err  # 0.003 here; the wrong direction 0.18, no de-rotation 0.11
    assert (wrong - current).abs()[..., inside].mean() > 10 * err
    assert not hidden.any()


def test_derotate_takes_translations_from_the_derotated_look():
    mask = _mask()
    p = _policy(derotate=1, step_bound=(0.05, 0.2), self_mask=encode_mask(mask))
    plain = _policy(step_bound=(0.05, 0.2), self_mask=encode_mask(mask))
    img, goal = torch.rand(2, 2, 3, H, 2 * H)
    with torch.no_grad():
        first = plain.act(img, goal)  # the same weights (same seed), one look
        R_hat = action_to_pose(first[:, -1].double())[:, :3, :3]
        hidden = torch.from_numpy(mask).expand(2, -1, -1)
        seen, seen_hidden = p.derotated_goal(goal, hidden, R_hat)
        second = plain._look(img, seen, None, seen_hidden, plain.keep)
        out = p.act(img, goal)
    assert torch.allclose(out[..., 3:], first[..., 3:])
    assert torch.allclose(out[..., :3], second[..., :3], atol=1e-6)
    assert not torch.allclose(out[..., :3], first[..., :3])
    # The goal's hidden pixels are hidden in every look, wherever the rotation moves them.
    noisy = goal.clone()
    sel = torch.from_numpy(mask)
    noisy[..., sel] = torch.rand_like(noisy[..., sel])
    with torch.no_grad():
        assert torch.equal(p.act(img, noisy), out)


def test_derotate_trains_and_is_checked():
    p = Policy(PolicyConfig(size=H, widths=WIDTHS, derotate=2, step_bound=(0.05, 0.2))).train()
    img, goal = torch.rand(2, 2, 3, H, 2 * H)
    p(img, goal).abs().sum().backward()
    grads = [q.grad for q in p.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ConfigError, match="derotate"):
            PolicyConfig(size=H, widths=WIDTHS, derotate=bad)


ROI = (-0.45, -0.05, 0.45, 0.75)


@pytest.mark.parametrize("derotate", [0, 2])
def test_the_goal_roi_is_all_the_goal_shows(derotate):
    """With a goal RoI, the goal's pixels outside it cannot reach the actions (in every look,
    wherever a de-rotation moves them); those inside do, and so does the whole current view."""
    from exdof.data.samples import roi_mask

    p = _policy(goal_roi=ROI, derotate=derotate, step_bound=(0.05, 0.2))
    region = roi_mask(p.camera, ROI)
    assert region.any() and not region[:, H:].any()  # the front lens only
    assert torch.equal(p.goal_keep, region)
    img, goal, other = torch.rand(3, 2, 3, H, 2 * H)
    outside = ~region
    with torch.no_grad():
        out = p.act(img, goal)
        changed = goal.clone()
        changed[..., outside] = other[..., outside]
        assert torch.equal(p.act(img, changed), out)
        inside = goal.clone()
        inside[..., region] = other[..., region]
        assert not torch.allclose(p.act(img, inside), out)
        now = img.clone()
        now[..., outside] = other[..., outside]
        assert not torch.allclose(p.act(now, goal), out)
    whole = _policy(derotate=derotate, step_bound=(0.05, 0.2))
    with torch.no_grad():
        assert not torch.allclose(whole.act(img, changed), whole.act(img, goal))


def test_the_goal_roi_is_checked_and_survives_a_checkpoint(tmp_path):
    from exdof.models import load

    for bad in ((0.5, 0, 0.2, 1), (-2, 0, 0, 1), (0, 0, 1), "roi"):
        with pytest.raises(ConfigError, match="goal_roi"):
            PolicyConfig(size=H, widths=WIDTHS, goal_roi=bad)
    p = _policy(goal_roi=ROI, self_mask=encode_mask(_mask()))
    save_checkpoint(tmp_path / "ckpt", p, torch.optim.Adam(p.parameters()), {"step": 1})
    q = load(tmp_path / "ckpt")
    assert q.config == p.config and q.config.goal_roi == ROI
    assert torch.equal(q.goal_keep, p.goal_keep)
    assert not (q.goal_keep & q.self_region).any()


def test_rotation_from_looks_ends_at_the_looks_estimate():
    """a(N)'s rotation is the looks' final estimate R_hat; a(i)'s is C^(i/N) R(a_1(i)) with
    C = R_hat R(a_1(N))^T; the translations are those of the plain de-rotated policy."""
    from exdof.geometry import axis_angle_to_matrix, matrix_to_axis_angle

    kw = {"step_bound": (0.05, 0.2), "self_mask": encode_mask(_mask())}
    p = _policy(derotate=1, rotation_from_looks=True, **kw)
    looks = _policy(derotate=1, **kw)
    plain = _policy(**kw)
    img, goal = torch.rand(2, 2, 3, H, 2 * H)
    with torch.no_grad():
        first = plain.act(img, goal)
        R0 = action_to_pose(first.double())[..., :3, :3]
        hidden = torch.from_numpy(_mask()).expand(2, -1, -1)
        seen, seen_hidden = p.derotated_goal(goal, hidden, R0[:, -1])
        look = plain._look(img, seen, None, seen_hidden, plain.keep)
        R_hat = action_to_pose(look[:, -1].double())[:, :3, :3] @ R0[:, -1]
        out = p.act(img, goal)
        torch.testing.assert_close(out[..., :3], looks.act(img, goal)[..., :3])
    R = action_to_pose(out.double())[..., :3, :3]
    torch.testing.assert_close(R[:, -1], R_hat, atol=2e-6, rtol=0)
    C = matrix_to_axis_angle(R_hat @ R0[:, -1].transpose(-1, -2))
    assert (C.norm(dim=-1) > 1e-3).all()  # the looks do correct the rotation here
    for i in range(first.shape[1]):
        expect = axis_angle_to_matrix(C * (i + 1) / first.shape[1]) @ R0[:, i]
        torch.testing.assert_close(R[:, i], expect, atol=2e-6, rtol=0)
    # gradients reach the weights through the spread rotations
    p.train()
    p(img, goal)[..., 3:].square().sum().backward()
    assert p.out.weight.grad is not None and p.out.weight.grad.abs().sum() > 0


# ------------------------------------------------------------------ the rotation ensemble (ensemble)
def _turned_reading(plain: Policy, img, goal, Q: torch.Tensor) -> torch.Tensor:
    """What the turned copy of an ensemble should contribute, from public parts: the pair as
    cameras turned by ``Q`` see it (``rotate``), read by the plain policy with the self-view's
    pixels hidden where the turn moved them, and the reading put back into the cameras' own
    frames. With the current camera at I, the turned ones sit at ``P0 = Q`` and their goal at
    ``P0 T'``; the goal camera itself is ``P0 T' Q^-1``, so ``T = Q T' Q^-1``."""
    from exdof.geometry import as_pose

    cam = plain.camera
    Qb = Q.float().expand(img.shape[0], 3, 3)
    shown = plain.self_region.expand(img.shape[0], -1, -1)
    moved = cam.rotate(shown[:, None].float(), Qb)[:, 0] > 0
    read = plain._read(cam.rotate(img, Qb), cam.rotate(goal, Qb), moved, moved)
    P0 = as_pose(Q.double())
    return P0 @ action_to_pose(read.double()) @ invert_pose(P0)


def test_an_ensemble_averages_the_readings_of_turned_copies_in_the_cameras_frames():
    from exdof.geometry import matrix_to_rpy, mean_rotation
    from exdof.models.policy import ensemble_turns

    mask = encode_mask(_mask())
    plain = _policy(step_bound=(0.05, 0.2), self_mask=mask)
    ens = _policy(step_bound=(0.05, 0.2), self_mask=mask, ensemble=2)  # the same weights (seed)
    turns = ensemble_turns(2)
    assert torch.equal(ens.turns, turns) and torch.equal(ensemble_turns(1), turns[:1])
    img, goal = torch.rand(2, 3, 3, H, 2 * H)
    with torch.no_grad():
        out = ens.act(img, goal)
        first = action_to_pose(plain.act(img, goal).double())
        turned = [_turned_reading(plain, img, goal, Q) for Q in turns]
    every = torch.stack([first, *turned])  # (3, B, N, 4, 4)
    torch.testing.assert_close(out[..., :3].double(), every[..., :3, 3].mean(0), atol=1e-5, rtol=0)
    R = mean_rotation(every[..., :3, :3], 0)
    torch.testing.assert_close(out[..., 3:].double(), matrix_to_rpy(R), atol=1e-5, rtol=0)
    # The turned copies count: the ensemble is not the plain reading.
    assert (out.double() - pose_to_action(first)).abs().max() > 1e-4


def test_an_ensemble_of_unturned_copies_is_the_plain_reading():
    plain = _policy(step_bound=(0.05, 0.2))
    ens = _policy(step_bound=(0.05, 0.2), ensemble=3)
    ens.turns = torch.eye(3, dtype=torch.float64).expand(3, 3, 3).clone()
    img, goal = torch.rand(2, 2, 3, H, 2 * H)
    with torch.no_grad():
        torch.testing.assert_close(ens.act(img, goal), plain.act(img, goal), atol=1e-5, rtol=0)


@pytest.mark.parametrize("derotate", [0, 1])
def test_an_ensemble_never_sees_the_hidden_pixels(derotate):
    """The self-view and a caller's hidden pixels cannot reach the output through any turned
    copy, wherever the turn moves them."""
    mask = _mask()
    p = _policy(self_mask=encode_mask(mask), ensemble=3, derotate=derotate, step_bound=(0.05, 0.2))
    img, goal, other = torch.rand(3, 2, 3, H, 2 * H)
    extra = torch.zeros(2, H, 2 * H, dtype=torch.bool)
    extra[:, 2:5, 20:26] = True
    sel = torch.from_numpy(mask)
    with torch.no_grad():
        out = p.act(img, goal, extra, extra)
        a, b = img.clone(), goal.clone()
        for x in (a, b):
            x[..., sel] = other[..., sel]
            x[..., extra[0]] = other[..., extra[0]]
        assert torch.equal(p.act(a, b, extra, extra), out)
        shown = img.clone()
        shown[..., 8, 8] = 1.0 - shown[..., 8, 8]  # a pixel nothing hides
        assert not torch.equal(p.act(shown, goal, extra, extra), out)


def test_ensemble_is_a_run_time_setting_and_is_checked():
    from exdof.models.policy import ensemble_turns, with_run_settings

    p = _policy(step_bound=(0.05, 0.2))
    e = with_run_settings(p, ensemble=4)
    assert e.config.ensemble == 4 and e.turns.shape == (4, 3, 3) and p.config.ensemble == 0
    assert with_run_settings(p, ensemble=0) is p and with_run_settings(e, None, None, None) is e
    for a, b in zip(p.parameters(), e.parameters(), strict=True):
        assert torch.equal(a, b)
    R = e.turns
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand(4, 3, 3))
    assert torch.allclose(torch.det(R), torch.ones(4, dtype=R.dtype))
    assert (R[:, 2, 0] <= 0).all()  # the turned front lens at or below the horizon
    assert torch.equal(ensemble_turns(9)[:4], R) and ensemble_turns(0).shape == (0, 3, 3)
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ConfigError, match="ensemble"):
            PolicyConfig(size=H, widths=WIDTHS, ensemble=bad)
    with pytest.raises(ConfigError, match="ObjNet takes no ensemble"):
        PolicyConfig(kind="objnet", size=H, widths=WIDTHS, ensemble=2)


def _one_turned_copy(policy, Q: torch.Tensor, image: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """An independent reading of one turned copy ``(B, N, 6)``: both images turned by VCR
    outside the policy, the self-view rotated with them, read once and mapped back by ``Q``."""
    from exdof.geometry import make_pose

    cam, B = policy.camera, image.shape[0]
    warp = cam.rotation_warp(Q.float().expand(B, 3, 3), device=image.device)
    moved = cam.warp(policy.self_region.expand(B, -1, -1)[:, None].float(), warp)[:, 0] > 0
    read = policy.act(cam.warp(image, warp), cam.warp(goal, warp), moved, moved)
    Q4 = make_pose(Q.double(), Q.new_zeros(3).double())
    return pose_to_action(Q4 @ action_to_pose(read.double()) @ Q4.T).float()


def test_turned_readings_are_the_ensembles_copies():
    """``Policy.turned_readings``: copy 0 is the plain reading, copy k agrees with the copy
    turned outside the policy, and the ensemble is their average (translations by the mean,
    rotations by the chordal mean); ``scripts/ensemble_copies.py`` reads the copies so."""
    from exdof.geometry import mean_rotation
    from exdof.models.policy import ensemble_turns, with_run_settings

    p = _policy(self_mask=encode_mask(_mask()), step_bound=(0.05, 0.2))
    img, goal = torch.rand(2, 2, 3, H, 2 * H)
    Q = ensemble_turns(2)
    with torch.no_grad():
        plain = p.act(img, goal)
        copies = p.turned_readings(img, goal, Q)
        assert copies.shape == (3, 2, p.config.horizon, 6)
        torch.testing.assert_close(copies[0], plain, atol=1e-5, rtol=0)
        for k in range(2):
            torch.testing.assert_close(copies[k + 1], _one_turned_copy(p, Q[k], img, goal), atol=1e-4, rtol=0)
        both = with_run_settings(p, ensemble=2).act(img, goal)
    torch.testing.assert_close(both[..., :3], copies[..., :3].mean(0), atol=1e-5, rtol=0)
    R = action_to_pose(copies.double())[..., :3, :3]
    torch.testing.assert_close(action_to_pose(both.double())[..., :3, :3], mean_rotation(R, 0), atol=1e-5, rtol=0)
    assert not torch.allclose(copies[1], plain, atol=1e-3)  # the copy reads otherwise: the test can fail
    for bad in (torch.eye(3), torch.zeros(0, 3, 3), torch.eye(4)[None]):
        with pytest.raises(ShapeError, match="turns"):
            p.turned_readings(img, goal, bad)
    uniform = ensemble_turns(6, front_down=False)
    assert (uniform[:, 2, 0] > 0).any() and torch.equal(ensemble_turns(2), uniform[uniform[:, 2, 0] <= 0][:2])
