"""EnvNet, ObjNet and the imitation-learning policy: current + goal image -> N 6-DoF actions
(paper Sec. IV-A; PoliNet's structure, ../shared/REFERENCE.md).

One network for all three: the two dual-fisheye images lens-stacked into 12 channels (current
front, current back, goal front, goal back), the VUNet encoder's first conv and stride-2 blocks
down to ``2 x 2``, then a 4x4 stride-2 conv to ``6 N`` outputs at ``1 x 1``, tanh-bounded with
separate scales for translation (metres) and rotation (radians). EnvNet and ObjNet differ only
in the loss masks they are trained with (ObjNet: the RoI); IL in its loss (MSE to the dataset's
actions).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from exdof.data.samples import HORIZON
from exdof.errors import ConfigError, ShapeError
from exdof.models.nets import LENS_SIZE, Encoder, check_widths, lenses_to_channels, model_camera

__all__ = ["KINDS", "PolicyConfig", "Policy"]

KINDS = ("envnet", "objnet", "il")


@dataclass(frozen=True)
class PolicyConfig:
    """A policy network.

    Attributes:
        kind: ``envnet``, ``objnet`` or ``il`` (metadata: the network is the same).
        size: pixels per lens H (a power of two).
        horizon: N, the number of actions.
        widths: channels of the first conv and of each stride-2 block down to 2x2
            (``log2(H)`` entries).
        max_translation: bound on each translation element, metres.
        max_rotation: bound on each roll, pitch, yaw element, radians.
        camera: the camera model entry (for the circle mask); ``None``: equidistant 180 deg.
    """

    kind: str = "envnet"
    size: int = LENS_SIZE
    horizon: int = HORIZON
    widths: tuple[int, ...] = (32, 64, 128, 128, 128, 128)
    max_translation: float = 1.0
    max_rotation: float = 1.0
    camera: dict | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"PolicyConfig kind must be one of {KINDS}, got {self.kind!r}")
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        check_widths(self.size, self.widths, extra=-1)
        if self.max_translation <= 0 or self.max_rotation <= 0:
            raise ConfigError(
                "PolicyConfig max_translation and max_rotation must be > 0, "
                f"got {self.max_translation}, {self.max_rotation}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


class Policy(nn.Module):
    """``act(image, goal)``: two ``(B, 3, H, 2H)`` images in [0, 1] -> ``(B, N, 6)`` actions."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.camera = model_camera(config.camera, config.size)
        self.register_buffer("circle", self.camera.circle_mask(), persistent=False)
        self.encoder = Encoder(12, config.widths)
        self.out = nn.Conv2d(config.widths[-1], 6 * config.horizon, 4, 2, 1)
        scale = torch.tensor([config.max_translation] * 3 + [config.max_rotation] * 3)
        self.register_buffer("scale", scale, persistent=False)

    @property
    def image_size(self) -> int:
        return self.config.size

    def forward(self, image: Tensor, goal: Tensor) -> Tensor:
        x = torch.cat(
            [
                lenses_to_channels((2.0 * image - 1.0) * self.circle),
                lenses_to_channels((2.0 * goal - 1.0) * self.circle),
            ],
            1,
        )
        raw = self.out(self.encoder(x)).float().view(image.shape[0], self.config.horizon, 6)  # float32 under autocast
        return torch.tanh(raw) * self.scale

    def act(self, image: Tensor, goal: Tensor) -> Tensor:
        """Checked :meth:`forward`."""
        H = self.config.size
        for name, x in (("image", image), ("goal", goal)):
            if not isinstance(x, Tensor) or x.dim() != 4 or tuple(x.shape[1:]) != (3, H, 2 * H):
                got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                raise ShapeError(f"{name} must be (B, 3, {H}, {2 * H}) float in [0, 1] for this policy, got {got}")
        if image.shape[0] != goal.shape[0]:
            raise ShapeError(f"image batch {image.shape[0]} != goal batch {goal.shape[0]}")
        return self(image, goal)
