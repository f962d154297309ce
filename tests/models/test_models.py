"""VUNet-6DoF (both architectures), the policy network, losses and checkpoints."""

from __future__ import annotations

import pytest
import torch

from exdof import DualFisheye, rpy_to_matrix
from exdof.errors import ShapeError
from exdof.geometry import action_to_pose, kernels
from exdof.geometry.analytic import box_room, render_dualfisheye
from exdof.models import CheckpointError, Policy, PolicyConfig, VUNetConfig, load, make_vunet
from exdof.models.io import save_checkpoint
from exdof.models.losses import action_regulariser, image_loss, masked_l1, pooled_l1

SMALL = (4, 8, 8, 8, 8)  # 16 px


def _room_distance(d: torch.Tensor, position, half=(3.0, 2.5, 1.4)) -> torch.Tensor:
    """Distance (m) along unit world rays ``d`` from ``position`` to the box room's walls (the
    same room as :func:`box_room`), computed here independently."""
    o = torch.tensor(position, dtype=d.dtype) - torch.tensor([0.0, 0.0, half[2]], dtype=d.dtype)
    h = torch.tensor(half, dtype=d.dtype)
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    return ((torch.sign(safe) * h - o) / safe).min(-1).values


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_depth_render_with_the_true_depth_reproduces_a_translated_view(dtype):
    """With the exact inverse depth of I(0), ``render`` must give the image the camera takes
    after a 6-DoF motion far better than rotation-only geometry (rho = 0). In float32 on a CPU
    the compiled kernels render it (VCR.reproject), in float64 the torch form."""
    torch.manual_seed(0)
    cam = DualFisheye(64)
    p0 = (0.3, -0.2, 1.2)
    t = torch.tensor([0.35, -0.2, 0.1], dtype=torch.float64)
    R = rpy_to_matrix(torch.tensor([0.1, -0.15, 0.4], dtype=torch.float64))
    I0 = render_dualfisheye(cam, torch.eye(3, dtype=torch.float64), lambda d: box_room(d, position=p0), supersample=2)
    p1 = tuple((torch.tensor(p0, dtype=torch.float64) + t).tolist())
    I1 = render_dualfisheye(cam, R, lambda d: box_room(d, position=p1), supersample=2)
    rays, inside = cam.pixel_rays(torch.float64)
    rho = (1.0 / _room_distance(rays, p0))[None, None] * inside
    model = make_vunet(VUNetConfig(arch="depth", size=64, widths=(2, 2, 2, 2, 2, 2, 2), horizon=1)).double()
    action = torch.cat([t, torch.tensor([0.1, -0.15, 0.4], dtype=torch.float64)])[None, None]
    mask = inside[None, None]
    if dtype == torch.float32:
        I0, I1, rho, action, model = I0.float(), I1.float(), rho.float(), action.float(), model.float()
        T = action_to_pose(action)
        fused = model.camera.vcr.reproject(I0, rho, T[..., :3, :3], T[..., :3, 3])
        assert fused is not None or not kernels.available()
    err = {}
    for name, r in (("true depth", rho), ("rotation only", torch.zeros_like(rho))):
        pred = model.render(I0, r, action)
        err[name] = float(masked_l1(pred, I1[:, None], mask))
    model3 = make_vunet(VUNetConfig(arch="depth", size=64, widths=(2,) * 7, horizon=1, refine=3)).to(dtype)
    err["refined"] = float(masked_l1(model3.render(I0, rho, action), I1[:, None], mask))
    copy = float(masked_l1(I0[:, None], I1[:, None], mask))
    assert err["rotation only"] < copy
    assert err["true depth"] < 0.5 * err["rotation only"], err
    assert err["refined"] < 0.93 * err["true depth"], err  # the exact fixed point, not only R d + rho t


@pytest.mark.parametrize("arch", ["depth", "flow"])
def test_shapes_range_zero_action_and_finite_gradients(arch):
    torch.manual_seed(0)
    model = make_vunet(VUNetConfig(arch=arch, size=16, widths=SMALL, horizon=3))
    img = torch.rand(2, 3, 16, 32) * model.circle
    a = torch.zeros(2, 3, 6, requires_grad=True)  # zero actions: rays on the lens axis included
    pred = model.predict(img, a)
    assert pred.shape == (2, 3, 3, 16, 32)
    assert float(pred.detach().min()) >= 0.0 and float(pred.detach().max()) <= 1.0 + 1e-6
    # At initialisation and zero action both architectures return I(0) (flow: up to the 0.25%
    # that the initial visibility logits, softmax(6, 0), take from the other lens).
    atol = 1e-4 if arch == "depth" else 3e-3
    torch.testing.assert_close(pred.detach(), img[:, None].expand_as(pred), atol=atol, rtol=0)
    pred.sum().backward()
    assert torch.isfinite(a.grad).all()
    with pytest.raises(ShapeError, match=r"\(B, 3, 16, 32\)"):
        model.predict(torch.rand(2, 3, 16, 16), a)
    with pytest.raises(ShapeError, match="actions"):
        model.predict(img, torch.zeros(2, 3, 5))


def test_depth_action_gradient_matches_finite_differences():
    torch.manual_seed(1)
    cam = DualFisheye(16)
    img = render_dualfisheye(cam, torch.eye(3, dtype=torch.float64))  # smooth field
    model = make_vunet(VUNetConfig(arch="depth", size=16, widths=SMALL, horizon=2)).double().eval()
    rho = torch.rand(1, 1, 16, 32, dtype=torch.float64) * 0.5 + 0.2
    a = torch.tensor([[[0.1, -0.05, 0.08, 0.1, -0.2, 0.15], [0.2, 0.1, -0.1, -0.1, 0.1, 0.3]]], dtype=torch.float64)
    w = torch.rand(1, 2, 3, 16, 32, dtype=torch.float64)

    def f(x):
        return (model.render(img, rho, x) * w).sum()

    x = a.clone().requires_grad_()
    f(x).backward()
    v = torch.randn_like(a)
    h = 1e-5
    fd = (f(a + h * v) - f(a - h * v)) / (2 * h)
    assert float((x.grad * v).sum()) == pytest.approx(float(fd), rel=0.02)


def test_policy_bounds_and_shapes():
    cfg = PolicyConfig(size=16, widths=(4, 8, 8, 8), horizon=4, max_translation=0.3, max_rotation=0.7)
    p = Policy(cfg)
    with torch.no_grad():
        for m in p.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.mul_(50.0)  # saturate the tanh
        a = p.act(torch.rand(3, 3, 16, 32), torch.rand(3, 3, 16, 32))
    assert a.shape == (3, 4, 6)
    assert float(a[..., :3].abs().max()) <= 0.3 + 1e-6 and float(a[..., 3:].abs().max()) <= 0.7 + 1e-6
    assert float(a[..., 3:].abs().max()) > 0.3  # rotations use their own, larger scale
    with pytest.raises(ShapeError, match="goal"):
        p.act(torch.rand(3, 3, 16, 32), torch.rand(2, 3, 16, 16))


def test_losses_against_direct_computation():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.rand(2, 3, 3, 8, 16, generator=g), torch.rand(2, 3, 3, 8, 16, generator=g)
    mask = torch.rand(2, 3, 8, 16, generator=g) > 0.4
    got = masked_l1(pred, target, mask)
    for b in range(2):
        for n in range(3):
            m = mask[b, n]
            want = (pred[b, n][:, m] - target[b, n][:, m]).abs().mean()
            assert float(got[b, n]) == pytest.approx(float(want), rel=1e-5)
    loss, per_step = image_loss(pred, target, mask, scales=(2, 4))
    assert per_step.shape == (3,) and float(loss) > float(per_step.mean())
    assert float(pooled_l1(target, target, mask, (2, 4)).abs().max()) == 0.0
    a = torch.randn(4, 8, 6)
    assert float(action_regulariser(a)) == pytest.approx(float((a**2).sum() / (4 * 6 * 8)), rel=1e-6)


def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    torch.manual_seed(0)
    model = make_vunet(VUNetConfig(arch="depth", size=16, widths=SMALL, horizon=2))
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(torch.randn_like(prm) * 0.01)
    save_checkpoint(tmp_path / "v", model, state={"step": 3})
    loaded = load(tmp_path / "v")
    assert not loaded.training and loaded.image_size == 16
    img, a = torch.rand(2, 3, 16, 32), torch.randn(2, 2, 6) * 0.1
    model.eval()
    torch.testing.assert_close(loaded.predict(img, a), model.predict(img, a), rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="vunet run, expected a policy"):
        load(tmp_path / "v", expect="policy")
    # The weights of another width under this description: a clear error, not a shape traceback.
    other = make_vunet(VUNetConfig(arch="depth", size=16, widths=(4, 8, 8, 8, 16), horizon=2))
    save_checkpoint(tmp_path / "w", other)
    (tmp_path / "v" / "model.safetensors").write_bytes((tmp_path / "w" / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="another width or size"):
        load(tmp_path / "v")
    pol = Policy(PolicyConfig(size=16, widths=(4, 8, 8, 8), horizon=2))
    save_checkpoint(tmp_path / "p", pol)
    (tmp_path / "v" / "model.safetensors").write_bytes((tmp_path / "p" / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="another model"):
        load(tmp_path / "v")
    with pytest.raises(CheckpointError, match="neither a run"):
        load(tmp_path)


def test_malformed_checkpoint_files_give_checkpoint_errors(tmp_path):
    model = make_vunet(VUNetConfig(arch="depth", size=16, widths=SMALL, horizon=2))
    save_checkpoint(tmp_path / "run" / "c", model, state={"step": 1})
    (tmp_path / "run" / "latest.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load(tmp_path / "run")
    (tmp_path / "run" / "latest.json").write_text('{"step": 1}')
    with pytest.raises(CheckpointError, match="names no checkpoint"):
        load(tmp_path / "run")
    (tmp_path / "run" / "c" / "model.json").write_text('{"format": "exdof-model"}')
    with pytest.raises(CheckpointError, match="lacks its type"):
        load(tmp_path / "run" / "c")


def test_depth_render_of_one_image_for_many_candidates_equals_the_batched_render():
    """The one-image fast path (one tall grid, CEM's case) equals rendering per-candidate copies."""
    torch.manual_seed(0)
    v = make_vunet(VUNetConfig(arch="depth", size=16, horizon=3, widths=(4,) * 5, refine=2)).eval()
    img = torch.rand(1, 3, 16, 32)
    a = torch.randn(5, 3, 6) * 0.1
    with torch.no_grad():
        rho = v.inverse_depth(img)
        fast = v.render(img, rho, a)
        slow = v.render(img.expand(5, -1, -1, -1).clone(), rho.expand(5, -1, -1, -1).clone(), a)
    torch.testing.assert_close(fast, slow, atol=1e-6, rtol=0)


def _pooled_reference(pred, target, mask, scales):
    """The pooled terms written out: each scale pooled from full resolution, the masked images
    pooled separately (the definition; losses.py pools their difference, level by level)."""
    import torch.nn.functional as F

    lead, (C, H, W) = pred.shape[:-3], pred.shape[-3:]
    m = mask.to(pred.dtype).expand(*lead, H, W).reshape(-1, 1, H, W)
    p = pred.reshape(-1, C, H, W) * m
    t = target.expand_as(pred).reshape(-1, C, H, W) * m
    total = pred.new_zeros(p.shape[0])
    for k in scales:
        keep = F.avg_pool2d(m, k)[:, 0] > 0
        total = total + masked_l1(F.avg_pool2d(p, k), F.avg_pool2d(t, k), keep)
    return total.view(lead)


@pytest.mark.parametrize("scales", [(), (2,), (2, 4, 8), (4, 2), (2, 8), (4, 8, 16)])
def test_image_loss_equals_its_definition_with_gradients(scales):
    """image_loss's single pass (the masked difference pooled level by level) against the
    definition, value and gradient, in float64; one goal broadcast over the steps."""
    g = torch.Generator().manual_seed(1)
    pred = torch.rand(2, 3, 3, 16, 32, generator=g, dtype=torch.float64, requires_grad=True)
    goal = torch.rand(2, 1, 3, 16, 32, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 1, 16, 32, generator=g) > 0.3
    loss, per_step = image_loss(pred, goal, mask, scales)
    (grad,) = torch.autograd.grad(loss, pred)
    full = mask.expand(2, 3, 16, 32)
    plain = masked_l1(pred, goal.expand_as(pred), full)
    want = plain.mean() + (_pooled_reference(pred, goal, full, scales).mean() if scales else 0.0)
    (want_grad,) = torch.autograd.grad(want, pred)
    torch.testing.assert_close(loss, want, atol=1e-12, rtol=0)
    torch.testing.assert_close(grad, want_grad, atol=1e-12, rtol=0)
    torch.testing.assert_close(per_step, plain.detach().mean(0), atol=1e-12, rtol=0)
    if scales:
        torch.testing.assert_close(pooled_l1(pred, goal, full, scales), _pooled_reference(pred, goal, full, scales))


def test_depth_render_of_a_batch_equals_per_step_copies():
    """The batched render (each image sampled once through an N-tall grid) equals sampling
    per-step copies of the images, value and gradient to the actions."""
    torch.manual_seed(0)
    v = make_vunet(VUNetConfig(arch="depth", size=16, horizon=3, widths=(4,) * 5, refine=2)).eval()
    img = torch.rand(4, 3, 16, 32)
    a = (torch.randn(4, 3, 6) * 0.1).requires_grad_()
    with torch.no_grad():
        rho = v.inverse_depth(img)
    out = v.render(img, rho, a)
    (g,) = torch.autograd.grad(out.sum(), a)
    # The reference: every (image, step) pair rendered on its own, batch 1 and one step at a time.
    ref, ref_g = [], []
    for b in range(4):
        for n in range(3):
            an = a[b : b + 1, n : n + 1].detach().requires_grad_()
            o = v.render(img[b : b + 1], rho[b : b + 1], an)
            ref.append(o[0, 0])
            ref_g.append(torch.autograd.grad(o.sum(), an)[0][0, 0])
    torch.testing.assert_close(out.detach().reshape(12, 3, 16, 32), torch.stack(ref).detach(), atol=1e-5, rtol=0)
    torch.testing.assert_close(g.reshape(12, 6), torch.stack(ref_g), atol=1e-4, rtol=1e-4)
