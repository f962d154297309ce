"""VUNet-6DoF: predicts the dual-fisheye images that N future 6-DoF camera actions would produce
(paper Sec. IV-A, Fig. "Neural network models").

Two architectures behind one interface (:class:`VUNet`, ``forward(image, actions)``):

``flow`` (the paper's): the current image is encoded to a feature vector (the eight-layer
encoder at 128 px), the N actions are concatenated to it at the 1x1 bottleneck and a decoder of
transposed convolutions emits, in one pass, per step and per output lens, a sampling grid into
each input lens and two visibility logits; the softmax of the logits blends the two sampled
lenses, so each output lens may take pixels from either input lens. Grids are residuals around
the identity (the older VUNet's residual flow).

``depth`` (beyond the paper): the network predicts a coarse inverse-depth map ``rho`` (1/m) of
the current image I(0) only, and each step's image follows from exact geometry: an output ray
``d`` (body frame of the camera at step i) sees the point whose direction in step 0's body
frame is ``R_i d + rho(R_i d) t_i`` (``R_i``, ``t_i``: the rotation and translation of action
a(i), the pose of camera i in camera 0), looked up in I(0) through the lens model. ``refine``
> 1 adds exact fixed-point iterations: the scale of ``t_i`` becomes ``1 / lam`` with ``lam`` the
distance along ``d`` at which the point lies ``1 / rho(u)`` from camera 0 along its direction u.
Because ``rho`` depends on I(0) only, a controller computes it once per control step and each
candidate action costs only geometry and one sampling (:meth:`DepthVUNet.render`).

Images are float ``(B, 3, H, 2H)`` in [0, 1]; the networks see them lens-stacked, scaled to
[-1, 1] and zero outside the image circles (the predecessor's preprocessing). Actions are
``(B, N, 6)`` = (x, y, z, roll, pitch, yaw), metres and radians, camera body frame at step i in
the body frame at step 0.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from exdof.data.samples import HORIZON
from exdof.errors import ConfigError, ShapeError
from exdof.geometry import action_to_pose
from exdof.models.nets import (
    LENS_SIZE,
    Encoder,
    channels_to_lenses,
    check_widths,
    lenses_to_channels,
    model_camera,
    up_block,
)

__all__ = ["ARCHS", "VUNetConfig", "VUNet", "FlowVUNet", "DepthVUNet", "make_vunet"]

ARCHS = ("flow", "depth")


@dataclass(frozen=True)
class VUNetConfig:
    """A VUNet-6DoF.

    Attributes:
        arch: ``"flow"`` or ``"depth"`` (see the module docstring).
        size: pixels per lens H (a power of two).
        horizon: N, the number of predicted steps.
        widths: channels of the encoder's first conv and of each stride-2 block (``log2(H) + 1``
            entries); the decoder mirrors them.
        camera: the camera model (``dataset.json``'s ``camera`` entry); ``None``: equidistant,
            180 deg, default T_l.
        action_scale: ``(metres, radians)`` that actions are divided by before they enter the
            flow network (depth uses them exactly).
        depth_downsample: the inverse-depth map's resolution is ``H / depth_downsample``.
        max_inverse_depth: the largest inverse depth, 1/m (the nearest surface, 0.1 m).
        refine: iterations of the depth lookup (1: the formula as written; more: exact fixed point).
    """

    arch: str = "depth"
    size: int = LENS_SIZE
    horizon: int = HORIZON
    widths: tuple[int, ...] = (32, 64, 128, 128, 128, 128, 128)
    camera: dict | None = None
    action_scale: tuple[float, float] = (0.5, 1.0)
    depth_downsample: int = 4
    max_inverse_depth: float = 10.0
    refine: int = 1

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ConfigError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "action_scale", tuple(float(a) for a in self.action_scale))
        check_widths(self.size, self.widths)
        if self.horizon < 1:
            raise ConfigError(f"horizon must be >= 1, got {self.horizon}")
        d = self.depth_downsample
        if d < 1 or self.size % d or (d & (d - 1)):
            raise ConfigError(f"depth_downsample must be a power of two dividing the size {self.size}, got {d}")
        if self.refine < 1:
            raise ConfigError(f"refine must be >= 1, got {self.refine}")
        if not self.max_inverse_depth > 0.5:
            raise ConfigError(f"max_inverse_depth must be > 0.5 /m, got {self.max_inverse_depth}")

    def to_dict(self) -> dict:
        return asdict(self)


class VUNet(nn.Module):
    """The interface of both architectures: ``forward(image, actions) -> images``.

    ``image`` ``(B, 3, H, 2H)`` float in [0, 1], ``actions`` ``(B, N, 6)`` -> predicted images
    ``(B, N, 3, H, 2H)`` in [0, 1] (0 outside the image circles). Differentiable with respect to
    the actions (policies train through it).
    """

    config: VUNetConfig

    def __init__(self, config: VUNetConfig) -> None:
        super().__init__()
        self.config = config
        self.camera = model_camera(config.camera, config.size)
        self.register_buffer("circle", self.camera.circle_mask(), persistent=False)

    @property
    def image_size(self) -> int:
        """Pixels per lens H."""
        return self.config.size

    def check(self, image: Tensor, actions: Tensor | None = None) -> None:
        H, N = self.config.size, self.config.horizon
        if not isinstance(image, Tensor) or image.dim() != 4 or tuple(image.shape[1:]) != (3, H, 2 * H):
            got = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
            raise ShapeError(f"image must be (B, 3, {H}, {2 * H}) float in [0, 1] for this model, got {got}")
        if actions is not None:
            if not isinstance(actions, Tensor) or actions.dim() != 3 or actions.shape[-1] != 6:
                got = tuple(actions.shape) if isinstance(actions, Tensor) else type(actions).__name__
                raise ShapeError(f"actions must be (B, N, 6), got {got}")
            if actions.shape[0] != image.shape[0]:
                raise ShapeError(f"actions batch {actions.shape[0]} != image batch {image.shape[0]}")
            if self.config.arch == "flow" and actions.shape[1] != N:
                raise ShapeError(f"this flow VUNet predicts N = {N} steps, got {actions.shape[1]} actions")

    def preprocess(self, image: Tensor) -> Tensor:
        """``(B, 3, H, 2H)`` in [0, 1] -> the network input ``(B, 6, H, H)`` in [-1, 1], 0
        outside the circles."""
        return lenses_to_channels((2.0 * image - 1.0) * self.circle)

    def predict(self, image: Tensor, actions: Tensor) -> Tensor:
        """Checked :meth:`forward`: ``(B, 3, H, 2H)``, ``(B, N, 6)`` -> ``(B, N, 3, H, 2H)``."""
        self.check(image, actions)
        return self(image, actions.to(image.dtype))


class FlowVUNet(VUNet):
    """The paper's appearance-flow VUNet-6DoF (see the module docstring)."""

    def __init__(self, config: VUNetConfig) -> None:
        super().__init__(config)
        w, N = config.widths, config.horizon
        self.encoder = Encoder(6, w)
        ups = [up_block(w[-1] + 6 * N, w[-2])]
        ups += [up_block(a, b) for a, b in zip(w[-2:0:-1], w[-3::-1], strict=True)]
        self.decoder = nn.Sequential(*ups)
        # Per step, per output lens: grid into the front lens (2), into the back lens (2),
        # visibility logits (2).
        self.head = nn.Conv2d(w[0], 12 * N, 3, 1, 1)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():  # start as the copy of I(0): each output lens from its own lens
            bias = torch.zeros(N, 2, 6)
            bias[:, 0, 4] = bias[:, 1, 5] = 6.0
            self.head.bias.copy_(bias.flatten())
        H = config.size
        t = (torch.arange(H, dtype=torch.float32) + 0.5) * (2.0 / H) - 1.0
        gy, gx = torch.meshgrid(t, t, indexing="ij")
        self.register_buffer("identity", torch.stack([gx, gy], -1), persistent=False)  # (H, H, 2)
        scale = torch.tensor([config.action_scale[0]] * 3 + [config.action_scale[1]] * 3)
        self.register_buffer("scale", scale, persistent=False)

    def forward(self, image: Tensor, actions: Tensor) -> Tensor:
        B, N, H = image.shape[0], self.config.horizon, self.config.size
        z = self.encoder(self.preprocess(image))  # (B, C, 1, 1)
        a = (actions / self.scale).reshape(B, 6 * N, 1, 1)
        out = self.head(self.decoder(torch.cat([z, a.to(z.dtype)], 1))).float().view(B, N, 2, 6, H, H)
        grids = self.identity + 2.0 * torch.tanh(out[:, :, :, :4]).view(B, N, 2, 2, 2, H, H).permute(
            0, 1, 2, 3, 5, 6, 4
        )
        weights = torch.softmax(out[:, :, :, 4:], dim=3)  # (B, N, out lens, source lens, H, H)
        src = torch.stack([image[..., :H], image[..., H:]], 1)  # (B, source lens, 3, H, H)
        src = src[:, None, None].expand(B, N, 2, 2, 3, H, H).reshape(-1, 3, H, H)
        sampled = F.grid_sample(src, grids.reshape(-1, H, H, 2), padding_mode="zeros", align_corners=False)
        sampled = sampled.view(B, N, 2, 2, 3, H, H)
        lenses = (sampled * weights[:, :, :, :, None]).sum(3)  # (B, N, out lens, 3, H, H)
        pred = torch.cat([lenses[:, :, 0], lenses[:, :, 1]], dim=-1)
        return pred * self.circle


class DepthVUNet(VUNet):
    """Inverse depth of I(0) plus exact reprojection (see the module docstring)."""

    def __init__(self, config: VUNetConfig) -> None:
        super().__init__(config)
        w = config.widths
        self.encoder = Encoder(6, w)
        n = len(w) - 1
        stop = round(math.log2(config.depth_downsample))  # decode up to level `stop`
        self.ups = nn.ModuleList()
        self.fuse = nn.ModuleList()
        ch = w[-1]
        for level in range(n - 1, stop - 1, -1):
            self.ups.append(up_block(ch, w[level]))
            self.fuse.append(
                nn.Sequential(
                    nn.Conv2d(2 * w[level], w[level], 3, 1, 1, bias=False), nn.BatchNorm2d(w[level]), nn.ReLU()
                )
            )
            ch = w[level]
        self.head = nn.Conv2d(ch, 2, 3, 1, 1)  # front and back lens inverse depth logits
        nn.init.zeros_(self.head.weight)
        # sigmoid(b) * max = 0.5 / m at the start: every surface 2 m away.
        nn.init.constant_(self.head.bias, math.log(0.5 / (config.max_inverse_depth - 0.5)))
        self._stop = stop

    def inverse_depth(self, image: Tensor) -> Tensor:
        """``(B, 3, H, 2H)`` -> ``rho`` ``(B, 1, H, 2H)``: inverse depth along each pixel's ray, 1/m."""
        feats = self.encoder.features(self.preprocess(image))
        x = feats[-1]
        for k, (up, fuse) in enumerate(zip(self.ups, self.fuse, strict=True)):
            level = len(feats) - 2 - k
            x = fuse(torch.cat([up(x), feats[level]], 1))
        # (B, 2, h, h), float32 under autocast too
        rho = torch.sigmoid(self.head(x).float()) * self.config.max_inverse_depth
        rho = F.interpolate(rho, size=(self.config.size, self.config.size), mode="bilinear", align_corners=False)
        return channels_to_lenses(rho)

    def render(self, image: Tensor, rho: Tensor, actions: Tensor) -> Tensor:
        """Images after ``actions`` ``(B, N, 6)`` from ``image`` ``(B, 3, H, 2H)`` and its inverse
        depth ``rho`` ``(B, 1, H, 2H)``: ``(B, N, 3, H, 2H)``. Batch 1 image/rho serve any B."""
        cam, H = self.camera, self.config.size
        B, N = actions.shape[:2]
        T = action_to_pose(actions)  # (B, N, 4, 4): camera i in camera 0
        R, t = T[..., :3, :3], T[..., :3, 3]
        if self.config.refine == 1 and (out := cam.vcr.reproject(image, rho, R, t)) is not None:
            return out  # the compiled kernels' one pass of the same formula (0 outside the circles)
        rays, _ = cam.pixel_rays(actions.dtype, actions.device, copy=False)  # (H, 2H, 3), body frame, read only
        Rd = torch.einsum("bnij,hwj->bnhwi", R, rays).reshape(B * N, H, 2 * H, 3)
        tt = t.reshape(B * N, 1, 1, 3)
        if image.shape[0] == 1 and rho.shape[0] == 1 and B * N > 1:
            # One image serves every candidate (a controller's CEM): sample it once through one
            # tall grid instead of copying it B N times.
            # Split into one part per thread: the CPU grid sampler parallelises over the batch.
            parts = next(p for p in range(min(torch.get_num_threads(), B * N), 0, -1) if (B * N) % p == 0)

            def sample(x: Tensor, rays: Tensor) -> Tensor:
                grid = rays.reshape(parts, B * N * H // parts, 2 * H, 3)
                out = cam.warp(x.expand(parts, -1, -1, -1), cam.lookup(grid))  # (parts, C, BNH/parts, 2H)
                C = x.shape[1]
                return out.view(parts, C, B * N // parts, H, 2 * H).transpose(1, 2).reshape(B * N, C, H, 2 * H)
        else:
            # Each image serves its N steps: sample it once through a grid N images tall
            # (B, N H, 2H) instead of repeating it N times (same values, N times fewer copies).
            rho = rho.expand(B, -1, -1, -1)
            image = image.expand(B, -1, -1, -1)

            def sample(x: Tensor, rays: Tensor) -> Tensor:
                out = cam.warp(x, cam.lookup(rays.reshape(B, N * H, 2 * H, 3)))  # (B, C, N H, 2H)
                C = x.shape[1]
                return out.view(B, C, N, H, 2 * H).transpose(1, 2).reshape(B * N, C, H, 2 * H)

        # Iteration 1 is the formula as written: the inverse depth of I(0) at R_i d scales t_i.
        rho_src = sample(rho, Rd).permute(0, 2, 3, 1)
        src = Rd + rho_src * tt
        for _ in range(self.config.refine - 1):
            # Exact refinement: the point P = lam R_i d + t_i must lie at distance 1 / rho0(u)
            # from camera 0 along its own direction u, so lam solves |lam R_i d + t_i| = 1 / rho0(u):
            # lam = -(R_i d . t) + sqrt((R_i d . t)^2 - |t|^2 + rho0(u)^-2); src = R_i d + t / lam.
            rho_u = sample(rho, src).permute(0, 2, 3, 1).clamp_min(1e-3)
            dt = (Rd * tt).sum(-1, keepdim=True)
            disc = (dt * dt - (tt * tt).sum(-1, keepdim=True) + rho_u.pow(-2)).clamp_min(1e-8)
            lam = (disc.sqrt() - dt).clamp_min(1e-2)
            src = Rd + tt / lam
        pred = sample(image, src)
        return pred.reshape(B, N, 3, H, 2 * H) * self.circle

    def forward(self, image: Tensor, actions: Tensor) -> Tensor:
        rho = self.inverse_depth(image)
        # The geometry in float32 even under a training's bf16 autocast (rays, poses, sampling).
        with torch.autocast(image.device.type, enabled=False):
            return self.render(image.float(), rho.float(), actions.float())


def make_vunet(config: VUNetConfig) -> VUNet:
    """The VUNet of ``config.arch``."""
    return (FlowVUNet if config.arch == "flow" else DepthVUNet)(config)
