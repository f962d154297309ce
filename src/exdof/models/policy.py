"""EnvNet, ObjNet and the imitation-learning policy: current + goal image -> N 6-DoF actions
(paper Sec. IV-A; PoliNet's structure, ../shared/REFERENCE.md).

One network for all three: the two dual-fisheye images lens-stacked into 12 channels (current
front, current back, goal front, goal back), the VUNet encoder's first conv and stride-2 blocks
down to ``2 x 2``, then a 4x4 stride-2 conv to ``6 N`` outputs at ``1 x 1``. EnvNet and ObjNet
differ only in the loss masks they are trained with (ObjNet: the RoI); IL in its loss (MSE to
the dataset's actions).

Two output forms (:attr:`PolicyConfig.step_bound`):

- absolute (``None``, the first recipe): each a(i) tanh-bounded on its own at
  ``max_translation`` / ``max_rotation``;
- increments (the predecessors' per-step velocities): N per-step motions ``d(k)``, each element
  tanh-bounded at the per-step bound ``(m, rad)``, composed in the camera body frame,
  ``P(i) = P(i - 1) T(d(i))`` with ``P(0) = I``, and ``a(i) = P(i)`` as an action. So a(i)
  reaches farther with i, and the receding horizon's later steps are real alternatives.

With :attr:`PolicyConfig.derotate` K > 0 the network looks K more times, each time at the goal
virtually rotated (VCR) by the inverse of its rotation estimate so far, so that the goal seen again
has about the current view's orientation: ``R_hat = R(a(N))`` of the first look; look k sees
``rotate(goal, R_hat^T)`` and refines ``R_hat <- R(a_k(N)) R_hat``. A large rotation hides the
small parallax that tells the translation (on the arm's views the translation's corr is 0.2-0.4
as is and 0.8-0.9 with the goal de-rotated by the true rotation, docs/ablation.md), so the
output keeps the first look's rotations and takes the translations of the last look. The
estimates are detached between looks (the warp is not differentiated in ``R_hat``); the pixels
hidden in the goal are rotated with it. With :attr:`PolicyConfig.rotation_from_looks` the output
takes the looks' rotation estimate too: the correction ``C = R_hat R(a_1(N))^T`` of the first
look's a(N) is spread along the sequence, ``R(a(i)) <- C^(i/N) R(a_1(i))`` (a geodesic share), so
a(N)'s rotation is the final ``R_hat``.

With :attr:`PolicyConfig.ensemble` K > 0 the policy also reads K copies of its two inputs, both
virtually rotated (VCR) by the same fixed rotation ``Q_k`` (uniform on SO(3), drawn once from a
fixed seed, with the turned front lens at or below the horizon, :func:`ensemble_turns`): the
views of the two cameras each turned by ``Q_k`` in its own frame. A relative
pose read between the turned cameras is ``T' = Q_k^T T Q_k``, so each copy's sequence is read back
as ``T = Q_k T' Q_k^T``, and the K + 1 sequences are averaged per step: the translations by their
mean, the rotations by their chordal mean (:func:`~exdof.geometry.mean_rotation`). It is the
test-time augmentation that VCR makes exact: the policy was trained on views in every
orientation, and its errors on differently turned copies of one pair partly cancel. The pixels
each input hides (the self-view, a caller's ``hide``) are rotated with it, and the self-view's
own place stays hidden too, as in training. A run-time setting (:func:`with_run_settings`), for
EnvNet and IL: ObjNet aligns its RoI, a fixed place in the camera's frame that a turn moves onto
other parts of the scene, so it takes none.

With a self-view mask (:attr:`PolicyConfig.self_mask`, :mod:`exdof.models.masks`) the pixels where
the target robot shows in its own camera are set to 0 (grey, as outside the image circles) in
both inputs, here in ``forward``, so training and run time hide the same pixels; callers may
hide more per image (a robot's moving links).

With a goal RoI (:attr:`PolicyConfig.goal_roi`, ObjNet) the goal input shows only that rectangle of
the front lens, as the paper's ObjNet sees its target image masked outside the RoI: the current
view stays whole, so the network has to find the RoI's content in it, and follows the object
rather than the scene around it when the two disagree.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
from torch import Tensor, nn

from exdof.data.samples import HORIZON, check_roi, roi_mask
from exdof.errors import ConfigError, ShapeError
from exdof.geometry import (
    action_to_pose,
    axis_angle_to_matrix,
    make_pose,
    matrix_to_axis_angle,
    matrix_to_rpy,
    mean_rotation,
    pose_to_action,
    random_rotation,
)
from exdof.models.masks import decode_mask
from exdof.models.nets import LENS_SIZE, Encoder, check_widths, lenses_to_channels, model_camera

__all__ = [
    "ENSEMBLE_SEED",
    "KINDS",
    "PolicyConfig",
    "Policy",
    "check_step_bound",
    "compose_increments",
    "ensemble_turns",
    "with_run_settings",
]

KINDS = ("envnet", "objnet", "il")

#: The seed of the ensemble's fixed rotations (:func:`ensemble_turns`).
ENSEMBLE_SEED = 20261221


@dataclass(frozen=True)
class PolicyConfig:
    """A policy network.

    Attributes:
        kind: ``envnet``, ``objnet`` or ``il`` (metadata: the network is the same).
        size: pixels per lens H (a power of two).
        horizon: N, the number of actions.
        widths: channels of the first conv and of each stride-2 block down to 2x2
            (``log2(H)`` entries).
        max_translation: bound on each translation element, metres (absolute outputs).
        max_rotation: bound on each roll, pitch, yaw element, radians (absolute outputs).
        camera: the camera model entry (for the circle mask); ``None``: equidistant 180 deg.
        step_bound: ``(m, rad)``: output per-step increments, each element bounded by these,
            composed into a(1..N); ``None``: absolute outputs (see the module docstring).
        self_mask: the target robot's self-view, hidden in both inputs (the text of
            :func:`exdof.models.masks.encode_mask`, ``(size, 2 size)``); ``None``: none.
        derotate: K, the extra looks at the goal de-rotated by the rotation estimate (see the
            module docstring); 0: one look.
        rotation_from_looks: with ``derotate``: the rotations take the looks' refined estimate
            (see the module docstring); ``False``: the first look's.
        ensemble: K, the copies of both inputs virtually rotated by fixed rotations whose
            read-back outputs are averaged with the pass as is (see the module docstring); 0:
            one pass. A run-time setting: training never sets it.
        goal_roi: ``(u0, v0, u1, v1)`` normalised front-lens coordinates (x right, y down): the
            goal input shows only this rectangle (ObjNet, see the module docstring); ``None``:
            the whole goal.
    """

    kind: str = "envnet"
    size: int = LENS_SIZE
    horizon: int = HORIZON
    widths: tuple[int, ...] = (32, 64, 128, 128, 128, 128)
    max_translation: float = 1.0
    max_rotation: float = 1.0
    camera: dict | None = None
    step_bound: tuple[float, float] | None = None
    self_mask: str | None = None
    derotate: int = 0
    rotation_from_looks: bool = False
    ensemble: int = 0
    goal_roi: tuple[float, float, float, float] | None = None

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
        if isinstance(self.derotate, bool) or not isinstance(self.derotate, int) or self.derotate < 0:
            raise ConfigError(f"PolicyConfig derotate is an int >= 0 (extra looks), got {self.derotate!r}")
        if isinstance(self.ensemble, bool) or not isinstance(self.ensemble, int) or self.ensemble < 0:
            raise ConfigError(f"PolicyConfig ensemble is an int >= 0 (rotated copies), got {self.ensemble!r}")
        if self.ensemble and self.kind == "objnet":
            raise ConfigError(
                "an ObjNet takes no ensemble: it aligns its RoI, a fixed place in the camera's frame, "
                "and a turned copy would align another part of the scene"
            )
        if self.step_bound is not None:
            object.__setattr__(self, "step_bound", check_step_bound(self.step_bound, "PolicyConfig step_bound"))
        if self.goal_roi is not None:
            object.__setattr__(self, "goal_roi", check_roi(self.goal_roi, "PolicyConfig goal_roi"))
        if self.self_mask is not None:
            shape = decode_mask(self.self_mask).shape
            if shape != (self.size, 2 * self.size):
                raise ConfigError(
                    f"PolicyConfig self_mask is {shape}, the policy's images ({self.size}, {2 * self.size})"
                )

    def to_dict(self) -> dict:
        return asdict(self)


class Policy(nn.Module):
    """``act(image, goal)``: two ``(B, 3, H, 2H)`` images in [0, 1] -> ``(B, N, 6)`` actions."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.camera = model_camera(config.camera, config.size)
        circle = self.camera.circle_mask()
        self.register_buffer("circle", circle, persistent=False)
        shown = (
            torch.zeros_like(circle) if config.self_mask is None else torch.from_numpy(decode_mask(config.self_mask))
        )
        #: ``(H, 2H)`` bool: the target robot's self-view (all False without a self mask).
        self.register_buffer("self_region", shown, persistent=False)
        self.register_buffer("keep", circle & ~shown, persistent=False)
        region = circle if config.goal_roi is None else roi_mask(self.camera, config.goal_roi)
        #: ``(H, 2H)`` bool: the goal pixels shown to the network (its RoI, minus the self-view).
        self.register_buffer("goal_keep", region & ~shown, persistent=False)
        #: ``(H, 2H)`` bool: the goal's pixels in the image circles but outside its RoI.
        self.register_buffer("goal_outside", circle & ~region, persistent=False)
        self.encoder = Encoder(12, config.widths)
        self.out = nn.Conv2d(config.widths[-1], 6 * config.horizon, 4, 2, 1)
        if config.step_bound is None:
            scale = torch.tensor([config.max_translation] * 3 + [config.max_rotation] * 3)
        else:
            scale = torch.tensor([config.step_bound[0]] * 3 + [config.step_bound[1]] * 3)
        self.register_buffer("scale", scale, persistent=False)
        #: ``(K, 3, 3)`` float64: the ensemble's rotations (empty without one).
        self.register_buffer("turns", ensemble_turns(config.ensemble), persistent=False)

    @property
    def image_size(self) -> int:
        return self.config.size

    def _input(self, image: Tensor, hide: Tensor | None, keep: Tensor) -> Tensor:
        keep = keep if hide is None else keep & ~hide[:, None]
        return lenses_to_channels((2.0 * image - 1.0) * keep)

    def forward(
        self, image: Tensor, goal: Tensor, hide: Tensor | None = None, hide_goal: Tensor | None = None
    ) -> Tensor:
        """``(B, N, 6)`` actions; ``hide`` / ``hide_goal`` ``(B, H, 2H)`` bool: more pixels to
        hide in the image / the goal (beside the self mask), e.g. the robot's moving links."""
        if self.config.ensemble:
            return self._ensemble(image, goal, hide, hide_goal)
        return self._read(image, goal, hide, hide_goal)

    def _ensemble(self, image: Tensor, goal: Tensor, hide: Tensor | None, hide_goal: Tensor | None) -> Tensor:
        """:meth:`_read` of the inputs as they are and of their K turned copies, read back into
        the cameras' frames and averaged (the module docstring): ``(B, N, 6)``."""
        T = self._turned_poses(image, goal, hide, hide_goal, self.turns)  # (K + 1, B, N, 4, 4)
        with torch.autocast(image.device.type, enabled=False):
            mean = make_pose(mean_rotation(T[..., :3, :3], 0), T[..., :3, 3].mean(0))
            return pose_to_action(mean).float()  # as _look outputs

    def turned_readings(
        self,
        image: Tensor,
        goal: Tensor,
        turns: Tensor,
        hide: Tensor | None = None,
        hide_goal: Tensor | None = None,
    ) -> Tensor:
        """Each copy of the rotation ensemble on its own: ``(K + 1, B, N, 6)``, the pair read as
        it is (index 0) and as two cameras both turned by each of ``turns`` ``(K, 3, 3)`` see it
        (VCR of both images, the self-view and ``hide`` / ``hide_goal`` rotated with them), each
        read back into the cameras' own frames (``T = Q T' Q^T``). Their average is the
        ensemble's output (:meth:`forward` with ``config.ensemble``)."""
        if not isinstance(turns, Tensor) or turns.dim() != 3 or turns.shape[0] < 1 or turns.shape[1:] != (3, 3):
            got = tuple(turns.shape) if isinstance(turns, Tensor) else type(turns).__name__
            raise ShapeError(f"turns must be (K, 3, 3) rotations with K >= 1, got {got}")
        T = self._turned_poses(image, goal, hide, hide_goal, turns.double())
        with torch.autocast(image.device.type, enabled=False):
            return pose_to_action(T).float()

    def _turned_poses(
        self, image: Tensor, goal: Tensor, hide: Tensor | None, hide_goal: Tensor | None, turns: Tensor
    ) -> Tensor:
        """:meth:`turned_readings` as poses ``(K + 1, B, N, 4, 4)`` float64."""
        B, K = image.shape[0], turns.shape[0]
        Q = turns.to(image.device)
        with torch.autocast(image.device.type, enabled=False):
            warp = self.camera.rotation_warp(Q.repeat_interleave(B, 0).float(), device=image.device)
            inputs, hidden = [], []
            for x, extra in ((image, hide), (goal, hide_goal)):
                shown = self.self_region.expand(B, -1, -1)
                shown = shown if extra is None else shown | extra
                turned = self.camera.warp(x.float().repeat(K, 1, 1, 1), warp).to(x.dtype)
                moved = self.camera.warp(shown[:, None].float().repeat(K, 1, 1, 1), warp)[:, 0] > 0
                inputs.append(torch.cat([x, turned]))
                hidden.append(torch.cat([torch.zeros_like(shown) if extra is None else extra, moved]))
        read = self._read(inputs[0], inputs[1], hidden[0], hidden[1])  # ((K + 1) B, N, 6)
        with torch.autocast(image.device.type, enabled=False):
            T = action_to_pose(read.double()).view(K + 1, B, *read.shape[1:-1], 4, 4)
            Q4 = make_pose(torch.cat([torch.eye(3, dtype=Q.dtype, device=Q.device)[None], Q]), Q.new_zeros(K + 1, 3))
            Q4 = Q4[:, None, None]
            return Q4 @ T @ Q4.transpose(-1, -2)  # each copy's reading in the cameras' own frames

    def _read(self, image: Tensor, goal: Tensor, hide: Tensor | None, hide_goal: Tensor | None) -> Tensor:
        """One reading of the pair: the first look and any de-rotated ones, ``(B, N, 6)``."""
        first = self._look(image, goal, hide, hide_goal, self.goal_keep)
        if not self.config.derotate:
            return first
        # What the goal does not show (its self-view, and outside its RoI), rotated with it.
        hidden = (self.self_region | self.goal_outside).expand(goal.shape[0], -1, -1)
        hidden = hidden if hide_goal is None else hidden | hide_goal
        R_hat = action_to_pose(first[:, -1].detach().double())[:, :3, :3]
        last = self.config.derotate - 1  # only the last look's translations are output
        for k in range(self.config.derotate):
            seen, seen_hidden = self.derotated_goal(goal, hidden, R_hat)
            with torch.set_grad_enabled(torch.is_grad_enabled() and k == last):
                look = self._look(image, seen, hide, seen_hidden, self.keep)
            R_hat = action_to_pose(look[:, -1].detach().double())[:, :3, :3] @ R_hat
        rotations = first[..., 3:]
        if self.config.rotation_from_looks:
            rotations = self._spread_rotation(first, R_hat)
        return torch.cat([look[..., :3], rotations], -1)

    @staticmethod
    def _spread_rotation(first: Tensor, R_hat: Tensor) -> Tensor:
        """The rotations ``(B, N, 3)`` (roll, pitch, yaw) of ``first`` ``(B, N, 6)`` corrected
        toward the estimate ``R_hat`` ``(B, 3, 3)`` of a(N)'s rotation: ``C^(i/N) R(a(i))``."""
        with torch.autocast(first.device.type, enabled=False):
            R = action_to_pose(first.double())[..., :3, :3]  # (B, N, 3, 3)
            C = matrix_to_axis_angle(R_hat @ R[:, -1].detach().transpose(-1, -2))  # (B, 3)
            N = first.shape[1]
            share = torch.arange(1, N + 1, dtype=C.dtype, device=C.device) / N
            Ci = axis_angle_to_matrix(C[:, None] * share[None, :, None])  # (B, N, 3, 3)
            return matrix_to_rpy(Ci @ R).to(first.dtype)

    def _look(
        self, image: Tensor, goal: Tensor, hide: Tensor | None, hide_goal: Tensor | None, goal_keep: Tensor
    ) -> Tensor:
        """One pass of the network: ``(B, N, 6)`` actions; ``goal_keep`` ``(H, 2H)``: the goal
        pixels it may see (before ``hide_goal``)."""
        x = torch.cat([self._input(image, hide, self.keep), self._input(goal, hide_goal, goal_keep)], 1)
        raw = self.out(self.encoder(x)).float().view(image.shape[0], self.config.horizon, 6)  # float32 under autocast
        bounded = torch.tanh(raw) * self.scale
        if self.config.step_bound is None:
            return bounded
        return compose_increments(bounded)

    def derotated_goal(self, goal: Tensor, hidden: Tensor, R_hat: Tensor) -> tuple[Tensor, Tensor]:
        """The goal ``(B, 3, H, 2H)`` seen by a camera at its place turned by ``R_hat^T``
        (``R_hat`` ``(B, 3, 3)``: the goal camera's estimated orientation in the current camera's
        frame), so with about the current view's orientation; and its hidden pixels ``(B, H, 2H)``
        bool (``hidden``, rotated with it: a pixel is hidden if it samples any hidden one)."""
        with torch.autocast(goal.device.type, enabled=False):
            warp = self.camera.rotation_warp(R_hat.transpose(1, 2).float(), device=goal.device)
            seen = self.camera.warp(goal.float(), warp)
            if hidden.any():
                moved = self.camera.warp(hidden[:, None].float(), warp)[:, 0] > 0
            else:
                moved = torch.zeros_like(hidden)
        return seen.to(goal.dtype), moved

    def act(self, image: Tensor, goal: Tensor, hide: Tensor | None = None, hide_goal: Tensor | None = None) -> Tensor:
        """Checked :meth:`forward`."""
        H = self.config.size
        for name, x in (("image", image), ("goal", goal)):
            if not isinstance(x, Tensor) or x.dim() != 4 or tuple(x.shape[1:]) != (3, H, 2 * H):
                got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                raise ShapeError(f"{name} must be (B, 3, {H}, {2 * H}) float in [0, 1] for this policy, got {got}")
        if image.shape[0] != goal.shape[0]:
            raise ShapeError(f"image batch {image.shape[0]} != goal batch {goal.shape[0]}")
        for name, m in (("hide", hide), ("hide_goal", hide_goal)):
            if m is not None and (m.dtype != torch.bool or tuple(m.shape) != (image.shape[0], H, 2 * H)):
                raise ShapeError(
                    f"{name} must be ({image.shape[0]}, {H}, {2 * H}) bool, got {tuple(m.shape)} {m.dtype}"
                )
        return self(image, goal, hide, hide_goal)


def ensemble_turns(k: int, front_down: bool = True) -> Tensor:
    """The ensemble's ``k`` fixed rotations ``(k, 3, 3)`` float64, from :data:`ENSEMBLE_SEED`
    (the first ``k`` of any larger ensemble's): uniform on SO(3) given that the turned camera's
    front lens axis ``Q e_x`` is at or below the camera's horizontal plane (z <= 0). Turned
    copies that face their front lens upward read worse, on wheeled views as on the arm's (the
    median translation error 8.3-11.1 cm against 7.5-8.0 on wheeled validation views,
    docs/ablation.md, "A rotation ensemble at run time"). ``front_down=False``: the same draw
    without that rule (uniform on SO(3)), as that comparison read it."""
    g = torch.Generator().manual_seed(ENSEMBLE_SEED)
    turns: list[Tensor] = []
    while len(turns) < k:
        Q = random_rotation(generator=g, dtype=torch.float64)
        if Q[2, 0] <= 0 or not front_down:
            turns.append(Q)
    return torch.stack(turns) if turns else torch.zeros(0, 3, 3, dtype=torch.float64)


def with_run_settings(
    policy: Policy,
    derotate: int | None = None,
    rotation_from_looks: bool | None = None,
    ensemble: int | None = None,
) -> Policy:
    """``policy`` with the run-time settings given (``None``: as it is): ``derotate`` de-rotated
    looks, ``rotation_from_looks`` and an ``ensemble`` of K turned copies. The same weights, in a
    new module on the same device and in its mode; ``policy`` itself when it already has them."""
    given = (("derotate", derotate), ("rotation_from_looks", rotation_from_looks), ("ensemble", ensemble))
    changes = {k: v for k, v in given if v is not None}
    if all(getattr(policy.config, k) == v for k, v in changes.items()):
        return policy
    other = Policy(replace(policy.config, **changes))
    other.load_state_dict(policy.state_dict())
    ref = next(policy.parameters())
    return other.to(device=ref.device).train(policy.training)


def check_step_bound(value, name: str = "step_bound") -> tuple[float, float]:
    """``value`` as a per-step bound ``(m, rad)``, both > 0; a :class:`ConfigError` naming
    ``name`` otherwise."""
    try:
        bound = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} is (m, rad), got {value!r}") from None
    if len(bound) != 2 or not min(bound) > 0:
        raise ConfigError(f"{name} is (m, rad), both > 0, got {value}")
    return bound


def compose_increments(increments: Tensor) -> Tensor:
    """Per-step motions ``(..., N, 6)`` -> the actions ``(..., N, 6)`` they compose to: step k's
    motion is the camera body frame at k in its frame at k - 1, so ``P(i) = d(1) ... d(i)``
    (4x4 poses, in float32 or wider, outside any autocast) and ``a(i) = P(i)``."""
    with torch.autocast(increments.device.type, enabled=False):
        steps = action_to_pose(
            increments.float() if increments.dtype in (torch.float16, torch.bfloat16) else increments
        )
        poses = [steps[..., 0, :, :]]
        for k in range(1, steps.shape[-3]):
            poses.append(poses[-1] @ steps[..., k, :, :])
        return pose_to_action(torch.stack(poses, -3))
