"""The compiled image-loss kernels (exdof.models.kernels) against the torch form of image_loss.

The torch form, in float64, is the reference (test_models.py holds it to the loss' definition);
the kernels serve float32 CPU tensors with a bool mask, so they are held to float32 rounding of
it: values and gradients, goals broadcast over the steps, strided targets (``images[:, 1:]``),
empty masks and every chain of pooling scales.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from exdof.geometry import kernels as geometry_kernels
from exdof.models import kernels
from exdof.models.losses import image_loss

pytestmark = pytest.mark.skipif(not geometry_kernels.available(), reason="numba is not installed")


def _loss_and_grad(pred, target, mask, scales):
    p = pred.clone().requires_grad_()
    loss, per_step = image_loss(p, target, mask, scales)
    (grad,) = torch.autograd.grad(loss, p)
    return loss.detach().double(), per_step.double(), grad.double()


def _compare(pred, target, mask, scales, atol=2e-6):
    """The kernels' float32 result against the torch form in float64."""
    assert kernels.serves(pred, target, mask, scales)
    got = _loss_and_grad(pred, target, mask, scales)
    want = _loss_and_grad(pred.double(), target.double(), mask, scales)
    for name, a, b in zip(("loss", "per step", "gradient"), got, want, strict=True):
        assert float((a - b).abs().max()) <= atol * float(b.abs().max()), name


@pytest.mark.parametrize("goal", [False, True])
@pytest.mark.parametrize("scales", [(), (2,), (2, 4, 8), (4, 8), (2, 4, 8, 16), (4, 16)])
def test_image_terms_match_the_torch_form(goal, scales):
    g = torch.Generator().manual_seed(0)
    B, N, H = 3, 4, 16
    pred = torch.rand(B, N, 3, H, 2 * H, generator=g)
    target = torch.rand(B, 1 if goal else N, 3, H, 2 * H, generator=g)
    mask = torch.rand(B, 1 if goal else N, H, 2 * H, generator=g) > 0.3
    _compare(pred, target, mask, scales)


def test_strided_targets_empty_masks_and_the_fallback():
    """A slice of a window (``images[:, 1:]``, not contiguous) reads the same values as its
    copy; an empty mask gives zero terms and zero gradient; scales that do not form a chain, a
    float mask and float64 go to the torch form."""
    g = torch.Generator().manual_seed(1)
    window = torch.rand(2, 4, 3, 8, 16, generator=g)
    masks = torch.rand(2, 4, 8, 16, generator=g) > 0.5
    masks[1, 2] = False
    pred = torch.rand(2, 3, 3, 8, 16, generator=g)
    strided = _loss_and_grad(pred, window[:, 1:], masks[:, 1:], (2, 4))
    copied = _loss_and_grad(pred, window[:, 1:].contiguous(), masks[:, 1:].contiguous(), (2, 4))
    for a, b in zip(strided, copied, strict=True):
        assert torch.equal(a, b)
    _compare(pred, window[:, 1:], masks[:, 1:], (2, 4))
    plain, pooled = kernels.image_terms(pred.requires_grad_(), window[:, 1:], masks[:, 1:], (2, 4))
    assert float(plain[1, 1].detach()) == 0.0 and float(pooled[1, 1].detach()) == 0.0
    (grad,) = torch.autograd.grad((plain + pooled).sum(), pred)
    assert float(grad[1, 1].abs().max()) == 0.0
    assert not kernels.serves(pred, window[:, 1:], masks[:, 1:], (2, 3))
    assert not kernels.serves(pred, window[:, 1:], masks[:, 1:].float(), (2, 4))
    assert not kernels.serves(pred.double(), window[:, 1:].double(), masks[:, 1:], (2, 4))
    assert kernels.chained((2, 4, 8)) and kernels.chained((3,)) and not kernels.chained((4, 2))


@settings(max_examples=25, deadline=None)
@given(
    B=st.integers(1, 3),
    N=st.integers(1, 3),
    goal=st.booleans(),
    size=st.sampled_from([4, 8, 16]),
    chain=st.sampled_from([(), (2,), (4,), (2, 4), (2, 8), (2, 4, 8)]),
    density=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**16),
)
def test_any_shape_and_mask_density(B, N, goal, size, chain, density, seed):
    scales = tuple(k for k in chain if size % k == 0)
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(B, N, 3, size, 2 * size, generator=g)
    target = torch.rand(B, 1 if goal else N, 3, size, 2 * size, generator=g)
    mask = torch.rand(B, 1 if goal else N, size, 2 * size, generator=g) < density
    _compare(pred, target, mask, scales)
