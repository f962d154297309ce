"""The training-sample pipeline: subsequences from the dataset, random virtual camera rotation
(VCR) and the action DoF expansion, masks, and goal pairs (paper Sec. III, V-B, V-C).

Two stages, so decoding runs in DataLoader worker processes and the augmentation on the
training device, batched:

1. :class:`Windows` (a ``torch.utils.data.Dataset``): a subsequence ``(I(0), I(1..N))`` of one
   episode at a stride, as uint8 images ``(N + 1, H, 2H, 3)`` with the camera poses
   ``(N + 1, 4, 4)`` (and base poses for wheeled data), read lazily from the zarr chunks.
2. :func:`augment`: a batch of windows -> float images ``(B, N + 1, 3, H, 2H)`` in [0, 1], one
   random rotation ``T`` per sample applied with one warp to all its images and masks, and the
   6-DoF actions ``a(1..N)`` ``(B, N, 6)``:

   - ``gs-``: no VCR; the camera's relative poses from the recorded 3-DoF base motion
     (``T_c^-1 T_ad T_c``), which have zero z, roll and pitch for a level camera;
   - ``gs+``: VCR with ``T``, actions ``T^-1 T_c^-1 T_ad T_c T`` (:func:`exdof.expand_action`);
   - ``arm``: native 6-DoF data: the camera's relative poses ``C_0^-1 C_i``, no VCR.

Masks (True: pixels a loss may use), ``(B, N + 1, H, 2H)``: inside the image circles, minus the
robot body (the episode's static mask, rotated with the images), and for ObjNet the RoI: a
rectangle of the front lens (normalised lens coordinates), the back lens masked out.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from exdof.data.store import ChunkReader, Dataset, DatasetError, camera_from_meta
from exdof.errors import ConfigError
from exdof.geometry import (
    DualFisheye,
    Warp,
    action_to_pose,
    axis_angle_to_matrix,
    expand_action,
    invert_pose,
    planar_to_pose,
    pose_to_action,
    random_rotation,
    rotation_between,
)

__all__ = [
    "DEFAULT_ROI",
    "HORIZON",
    "MODES",
    "VAL_FRACTION",
    "GoalPairs",
    "LazyFrames",
    "SampleConfig",
    "Windows",
    "augment",
    "check_roi",
    "goal_pairs",
    "rotate_goals",
    "swap_scene",
    "object_disk",
    "roi_mask",
    "roi_centre_ray",
    "uniform_rotvecs",
]

MODES = ("gs-", "gs+", "arm")
#: N, the future steps of a sample, and so of every network and controller by default (the
#: paper's N = 8).
HORIZON = 8
#: The ObjNet RoI in the front lens (normalised lens coordinates u0, v0, u1, v1; x right, y
#: down): a rectangle around the gripper's region below the lens centre. ObjNet's loss compares
#: the goal there in training, and so does the refinement of its proposals at run time.
DEFAULT_ROI = (-0.45, -0.05, 0.45, 0.75)
#: The share of each episode held out for validation when a run has no validation data.
VAL_FRACTION = 0.1
#: Episodes a worker keeps open (least recently used are closed first).
OPEN_EPISODES = 64


@dataclass(frozen=True)
class SampleConfig:
    """How samples are made: the windows, the VCR and DoF expansion (:func:`augment`) and the
    goal pairs of policy training (:func:`goal_pairs`).

    Attributes:
        horizon: N, the future steps per sample (the paper's N = 8).
        stride: frames between steps.
        mode: ``gs-``, ``gs+`` or ``arm``.
        max_angle: bound on the VCR rotation angle (radians); ``None``: uniform on SO(3).
        roi: ObjNet's RoI in the front lens, ``(u0, v0, u1, v1)`` in normalised lens coordinates
            ([-1, 1], x right, y down), or ``None``.
        goal_curriculum: over that many first training steps the farthest goal index grows from
            1 to N (0: off).
        reverse_goals: the probability that a goal pair is played backwards (current I(i),
            goal I(0)).
        goal_min_index: 0 lets the current view be its own goal (learning to stop there), else 1.
        goal_max_index: caps the goal's step (near goals only, for fine positioning); ``None``: N.
        vcr_curriculum: over that many first training steps the VCR's largest angle grows
            linearly from ``vcr_start_angle`` to ``max_angle`` (pi when ``None``: uniform on
            SO(3) once it ends); 0: off.
        vcr_start_angle: the largest VCR angle at step 0 of the curriculum (radians).
        goal_rotation: policies: each training pair's goal camera is also rotated in place by
            its own rotation (uniform axis, angle uniform in [0, goal_rotation] radians; VCR of
            the goal image alone, :func:`rotate_goals`), so that rotations and translations of
            the pairs come in every combination (a wheeled robot's rotation axis is always
            perpendicular to its translation, and VCR of a whole window keeps that); 0: off.
        goal_rotation_start: the training step from which ``goal_rotation`` applies (before
            it, none: :meth:`goal_rotation_at`).
        roi_swap: ObjNet: the probability that a training pair's goal shows the current view
            outside the RoI (and the goal inside it), as a view does where only the object in
            the RoI has moved (:func:`swap_scene`); the label and ``J_i`` stay the goal's. In
            static scenes the RoI and the rest of the view ask for the same motion, so without
            it an ObjNet that sees the whole goal can follow the scene; 0: off.
        roi_object: ObjNet: in a carried object's windows (:mod:`exdof.sim.carry`), ``J_i``
            compares the object's disk in place of the fixed RoI: every pixel whose ray lies
            within the angle that a sphere of this radius (m) about the object's centre (its
            ``focus``) subtends, in each frame's rotated camera (:func:`object_disk`). There the
            RoI's background moves with the robot and the label with the object, so over the
            whole RoI ``J_i`` pulls toward the scene's motion; 0: off (the RoI).
        self_mask_file: policies: the target robot's self-view (a PNG or ``.npy`` ``(h, 2h)``
            mask, or a shipped mask's name such as ``"ur3e"``: :mod:`exdof.models.masks`;
            ``exdof sim self-mask`` makes the UR3e's), hidden
            in the policy's inputs and left out of ``J_i``, in the rotated camera's frame;
            ``None``: none.
    """

    horizon: int = HORIZON
    stride: int = 1
    mode: str = "gs+"
    max_angle: float | None = None
    roi: tuple[float, float, float, float] | None = None
    goal_curriculum: int = 0
    reverse_goals: float = 0.0
    goal_min_index: int = 1
    goal_max_index: int | None = None
    vcr_curriculum: int = 0
    vcr_start_angle: float = 0.9
    goal_rotation: float = 0.0
    goal_rotation_start: int = 0
    roi_swap: float = 0.0
    roi_object: float = 0.0
    self_mask_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("horizon", "stride"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.roi is not None:
            object.__setattr__(self, "roi", check_roi(self.roi))
        if self.max_angle is not None and not 0 < self.max_angle <= math.pi:
            raise ConfigError(f"max_angle must be in (0, pi] radians, got {self.max_angle}")
        if self.goal_curriculum < 0:
            raise ConfigError(f"goal_curriculum must be >= 0, got {self.goal_curriculum}")
        if self.goal_max_index is not None and not 1 <= self.goal_max_index <= self.horizon:
            raise ConfigError(f"goal_max_index must be in 1..{self.horizon}, got {self.goal_max_index}")
        if self.goal_min_index not in (0, 1):
            raise ConfigError(
                f"goal_min_index must be 0 (the current view may be the goal) or 1, got {self.goal_min_index}"
            )
        if not 0.0 <= self.reverse_goals <= 1.0:
            raise ConfigError(f"reverse_goals is a probability in [0, 1], got {self.reverse_goals}")
        if self.vcr_curriculum < 0:
            raise ConfigError(f"vcr_curriculum must be >= 0, got {self.vcr_curriculum}")
        if not 0.0 <= self.goal_rotation <= math.pi:
            raise ConfigError(f"goal_rotation must be in [0, pi] radians, got {self.goal_rotation}")
        if self.goal_rotation_start < 0:
            raise ConfigError(f"goal_rotation_start must be >= 0, got {self.goal_rotation_start}")
        if not 0.0 <= self.roi_swap <= 1.0:
            raise ConfigError(f"roi_swap is a probability in [0, 1], got {self.roi_swap}")
        if self.roi_swap and self.roi is None:
            raise ConfigError("roi_swap needs an RoI (roi)")
        if self.roi_object < 0:
            raise ConfigError(f"roi_object is a radius in metres, >= 0, got {self.roi_object}")
        if self.roi_object and self.roi is None:
            raise ConfigError("roi_object replaces the RoI in a carried object's windows: it needs an RoI (roi)")
        if self.vcr_curriculum and not 0 < self.vcr_start_angle <= (self.max_angle or math.pi):
            raise ConfigError(
                f"vcr_start_angle must be in (0, max_angle = {self.max_angle or math.pi:.3f}] radians, "
                f"got {self.vcr_start_angle}"
            )

    def goal_rotation_at(self, step: int | None) -> float:
        """The goals' largest extra rotation (rad) at training step ``step`` (``None``: the
        final one)."""
        return 0.0 if step is not None and step < self.goal_rotation_start else self.goal_rotation

    def at_step(self, step: int | None) -> SampleConfig:
        """This config as training step ``step`` samples it: with the VCR curriculum's angle
        (``None``: the final one, as validation uses)."""
        if not self.vcr_curriculum or step is None or step >= self.vcr_curriculum:
            return self
        top = self.max_angle or math.pi
        angle = self.vcr_start_angle + (top - self.vcr_start_angle) * step / self.vcr_curriculum
        return dataclasses.replace(self, max_angle=angle)


class Windows(torch.utils.data.Dataset):
    """Every subsequence of ``horizon`` steps at ``stride`` frames in a dataset.

    Items are dicts of numpy arrays: ``images`` ``(N + 1, H, 2H, 3)`` uint8, ``camera_pose``
    ``(N + 1, 4, 4)``, ``base_pose`` ``(N + 1, 3)`` (wheeled data), ``focus`` ``(N + 1, 3)``
    (a point to look at in the camera body frame, m: a carried object's centre,
    :mod:`exdof.sim.carry`; NaN without one), ``mask`` ``(H, 2H)`` bool (the static robot-body
    mask; all False when the episode has none), ``episode`` (index).
    """

    def __init__(
        self,
        root,
        horizon: int = HORIZON,
        stride: int = SampleConfig.stride,
        split: str | None = None,
        val_fraction: float = VAL_FRACTION,
    ) -> None:
        if split not in (None, "train", "val"):
            raise ConfigError(f"split must be None, 'train' or 'val', got {split!r}")
        self.root, self.horizon, self.stride = root, horizon, stride
        self.ds = Dataset(root)
        self.camera = camera_from_meta(self.ds.meta["camera"])
        T_c = self.ds.meta.get("T_c")
        self.T_c = None if T_c is None else np.asarray(T_c, dtype=np.float64)
        span = horizon * stride
        self.index: list[tuple[int, int]] = []
        self.lengths = []
        for e in range(len(self.ds)):
            n = len(self.ds.episode(e))
            self.lengths.append(n)
            starts = range(0, n - span)
            if split is not None:
                # Held-out frames: windows starting in the last val_fraction of each episode are
                # "val"; "train" windows end before that part begins (no frame in both).
                cut = max(0, min(round(n * (1.0 - val_fraction)), n - span - 1))  # >= 1 val window
                starts = range(cut, n - span) if split == "val" else range(0, max(0, cut - span))
            self.index += [(e, s) for s in starts]
        if not self.index:
            what = f" in the {split} split" if split else ""
            raise DatasetError(f"{root}: no window of {span} frames (horizon x stride){what}")
        self._open: collections.OrderedDict[int, dict] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self.index)

    def step_motion(self, quantile: float = 0.99) -> tuple[float, float]:
        """The ``quantile`` of the camera's per-step motion over every step of these windows:
        ``(translation norm m, rotation angle rad)`` of ``C(k)^-1 C(k + stride)``. A virtual
        rotation changes neither (it conjugates the motion), so it holds for every mode. ``C`` is
        the camera's pose, or for a carried object's data (:mod:`exdof.sim.carry`) the pose its
        odometry gives the camera (``base_pose`` T_c): the motion the labels ask for."""
        from exdof.geometry import rotation_angle

        trans, rot = [], []
        for e in sorted({e for e, _ in self.index}):
            C = self._label_poses(e)
            if C.shape[0] <= self.stride:
                continue
            rel = invert_pose(C[: -self.stride]) @ C[self.stride :]
            trans.append(torch.linalg.vector_norm(rel[:, :3, 3], dim=-1))
            rot.append(rotation_angle(rel[:, :3, :3]))
        if not trans:
            raise DatasetError(f"{self.root}: no step of {self.stride} frames to measure")
        t, r = torch.cat(trans), torch.cat(rot)
        return float(torch.quantile(t, quantile)), float(torch.quantile(r, quantile))

    def _label_poses(self, e: int) -> Tensor:
        """``(T, 4, 4)`` float64: the camera poses whose motion episode ``e``'s labels are."""
        ep = self.ds.episode(e)
        if self.ds.meta.get("carry") is not None and self.T_c is not None:
            base = planar_to_pose(torch.as_tensor(ep["base_pose"][...], dtype=torch.float64))
            return base @ torch.as_tensor(self.T_c, dtype=torch.float64)
        return torch.as_tensor(ep["camera_pose"][...], dtype=torch.float64)

    def _episode(self, e: int) -> dict:
        """Episode ``e``, opened lazily per worker process: the images stay on disk (read per
        window), the small per-frame arrays and the static mask are read once."""
        if e in self._open:
            self._open.move_to_end(e)
        else:
            if len(self._open) >= OPEN_EPISODES:  # bounded: one decoded chunk and the poses each
                self._open.popitem(last=False)
            ep = self.ds.episode(e)
            keys = ep.keys()
            H = ep["images"].shape[1]
            self._open[e] = {
                "images": ChunkReader(ep, "images"),
                "camera_pose": ep["camera_pose"][...],
                "base_pose": ep["base_pose"][...] if "base_pose" in keys else None,
                "focus": ep["focus"][...] if "focus" in keys else None,
                "mask": ep["mask"][...] if "mask" in keys else np.zeros((H, 2 * H), dtype=bool),
                "name": ep.name,
            }
        return self._open[e]

    def __getitem__(self, i: int) -> dict:
        e, s = self.index[i]
        ep = self._episode(e)
        sl = slice(s, s + self.horizon * self.stride + 1, self.stride)
        images = ep["images"].read(sl.start, sl.stop, sl.step)  # DatasetError names episode and chunk
        item = {"images": images, "camera_pose": ep["camera_pose"][sl], "mask": ep["mask"], "episode": e}
        if self.T_c is not None:
            item["T_c"] = self.T_c
        if ep["base_pose"] is not None:
            item["base_pose"] = ep["base_pose"][sl]
        # Every item has a focus (NaN without one), so that batches may mix datasets.
        item["focus"] = ep["focus"][sl] if ep["focus"] is not None else np.full((len(images), 3), np.nan)
        return item


@functools.lru_cache(maxsize=8)
def _camera(size: int) -> DualFisheye:
    """One camera per size, so its cached rays and rim band are built once."""
    return DualFisheye(size)


def check_roi(value, name: str = "roi") -> tuple[float, float, float, float]:
    """``value`` as an RoI ``(u0, v0, u1, v1)`` in normalised lens coordinates, ``-1 <= u0 < u1
    <= 1`` and the same for v; a :class:`ConfigError` naming ``name`` otherwise."""
    try:
        roi = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} is (u0, v0, u1, v1), got {value!r}") from None
    if len(roi) != 4 or not (-1 <= roi[0] < roi[2] <= 1 and -1 <= roi[1] < roi[3] <= 1):
        raise ConfigError(f"{name} is (u0, v0, u1, v1) with -1 <= u0 < u1 <= 1 and -1 <= v0 < v1 <= 1, got {value}")
    return roi


def roi_mask(cam: DualFisheye, roi: tuple[float, float, float, float], device=None) -> Tensor:
    """``(H, 2H)`` bool: the rectangle ``(u0, v0, u1, v1)`` (normalised coordinates) of the front
    lens, inside its circle; the back lens all False."""
    H = cam.size
    t = (torch.arange(H, device=device) + 0.5) * (2.0 / H) - 1.0
    v, u = torch.meshgrid(t, t, indexing="ij")
    u0, v0, u1, v1 = roi
    front = (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
    out = torch.zeros(H, 2 * H, dtype=torch.bool, device=device)
    out[:, :H] = front
    return out & cam.circle_mask(device)


def roi_centre_ray(cam: DualFisheye, roi: tuple[float, float, float, float]) -> Tensor:
    """``(3,)`` float64: the unit ray through the centre of ``roi`` (front lens) in the camera
    body frame."""
    uv = torch.tensor([(roi[0] + roi[2]) / 2, (roi[1] + roi[3]) / 2], dtype=torch.float64)
    ray = cam.backproject_optical(uv)
    return cam.R_body_from_optical.to(torch.float64)[0] @ ray


def _carried(batch: dict, config: SampleConfig) -> tuple[Tensor, Tensor] | None:
    """The batch's ``focus`` ``(B, N+1, 3)`` float64 on the CPU and which windows have one
    ``(B,)`` bool (a carried object's, :mod:`exdof.sim.carry`), or ``None`` where none has. A
    :class:`DatasetError` where such windows would train without an RoI or in ``arm`` mode
    (which reads the camera's poses in the world, not their odometry, the object's)."""
    focus = batch.get("focus")
    if focus is None:
        return None
    f = torch.as_tensor(focus).to("cpu", torch.float64)
    carried = torch.isfinite(f).all(-1).all(-1)
    if not bool(carried.any()):
        return None
    if config.roi is None or config.mode == "arm":
        raise DatasetError(
            "windows with a focus are a carried object's data (their odometry is the object's, "
            "exdof.sim.carry): they train ObjNet, with an RoI, in gs+ or gs- mode"
        )
    return f, carried


def _aimed(T: Tensor, f: Tensor, carried: Tensor, roi: tuple, cam: DualFisheye, generator: torch.Generator) -> Tensor:
    """``T`` ``(B, 3, 3)`` with the VCR rotation of every ``carried`` window replaced by one
    that shows its focus ``f`` (the mean direction over the window) at the centre of ``roi``,
    turned about that ray at random; the others as drawn."""
    ahead = (f / torch.linalg.vector_norm(f, dim=-1, keepdim=True)).mean(1)  # (B, 3)
    r = roi_centre_ray(cam, roi).expand_as(ahead)
    psi = torch.rand(ahead.shape[0], generator=generator, dtype=torch.float64) * (2 * torch.pi)
    aim = rotation_between(r, torch.where(carried[:, None], ahead, r)) @ axis_angle_to_matrix(r * psi[:, None])
    return torch.where(carried[:, None, None].to(T.device), aim.to(T.device, T.dtype), T)


def augment(
    batch: dict,
    config: SampleConfig,
    T_c: Tensor | np.ndarray | None,
    generator: torch.Generator,
    device=None,
    camera: DualFisheye | None = None,
    lazy: bool = False,
) -> dict:
    """VCR, DoF expansion and masks for a collated batch of :class:`Windows` items.

    ``T_c`` (the camera mount, ``T_base_from_camera``) is taken per sample from the batch's
    ``T_c`` when the windows carry it (their dataset's ``T_c``), else from the argument;
    ``camera`` is the datasets' camera model (default: equidistant 180 deg of the images' size).

    Returns ``images`` ``(B, N + 1, 3, H, 2H)`` float in [0, 1], ``actions`` ``(B, N, 6)``
    (x, y, z, roll, pitch, yaw of step i in step 0's camera frame), ``mask`` ``(B, N + 1, H, 2H)``
    bool, ``rotation`` ``(B, 3, 3)`` (the T of each sample; identity without VCR) and, with an
    RoI, ``roi`` ``(B, N + 1, H, 2H)``.

    With ``lazy`` (gs+ only; the other modes copy their frames, which costs little) there is no
    ``images``: ``lazy_images`` (:class:`LazyFrames`) warps the frames that a step asks for, when
    it asks (:func:`goal_pairs`: two of the N + 1, about a quarter of the warp's time). The draws
    and every value are those of the eager form: a frame warps to the same bits alone or in the
    stack.
    """
    images = torch.as_tensor(batch["images"], device=device)  # (B, N+1, H, 2H, 3) uint8
    B, H = images.shape[0], images.shape[2]
    cam = camera if camera is not None else _camera(H)
    if cam.size != H:
        raise DatasetError(f"images of {H} px per lens, camera model of {cam.size} px")
    frames = images.permute(0, 1, 4, 2, 3)  # (B, N+1, 3, H, 2H), a strided uint8 view
    body = torch.as_tensor(batch["mask"], device=device)  # (B, H, 2H)
    cam_pose = torch.as_tensor(batch["camera_pose"], dtype=torch.float64, device=device)
    carried = _carried(batch, config)  # checked in every mode; aimed in gs+ (no draw without one)
    if config.mode == "gs+":
        T = random_rotation(B, generator=generator, max_angle=config.max_angle, dtype=torch.float64).to(device)
        if carried is not None:
            T = _aimed(T, *carried, config.roi, cam, generator)
    else:
        T = torch.eye(3, dtype=torch.float64, device=device).expand(B, 3, 3).clone()
    # Actions.
    if config.mode == "arm":
        rel = invert_pose(cam_pose[:, :1]) @ cam_pose[:, 1:]
    else:
        if "T_c" in batch:
            T_c = batch["T_c"]
        if "base_pose" not in batch or T_c is None:
            raise DatasetError("gs-/gs+ samples need wheeled data: base poses and the camera mount T_c")
        base = planar_to_pose(torch.as_tensor(batch["base_pose"], dtype=torch.float64, device=device))
        T_ad = invert_pose(base[:, :1]) @ base[:, 1:]  # T_base0_from_basei, (B, N, 4, 4)
        Tc = torch.as_tensor(np.asarray(T_c), dtype=torch.float64, device=device)
        if Tc.dim() == 3:
            Tc = Tc[:, None]  # per sample
        rel = expand_action(T_ad, T[:, None], Tc)
    actions = pose_to_action(rel).float()
    x, keep = _images_and_mask(frames, body, T, cam, config.mode == "gs+", lazy)
    out = {
        **({"lazy_images": x} if isinstance(x, LazyFrames) else {"images": x}),
        "actions": actions,
        "mask": keep,
        "rotation": T.float(),
    }
    if config.roi is not None:
        roi = keep & roi_mask(cam, config.roi, device)
        if config.roi_object and carried is not None:
            focus, has = carried
            disk = object_disk(cam, focus.to(device), T, config.roi_object)
            roi = torch.where(has.to(device)[:, None, None, None], keep & disk, roi)
        out["roi"] = roi
    return out


def _images_and_mask(
    frames: Tensor, body: Tensor, T: Tensor, cam: DualFisheye, rotate: bool, lazy: bool
) -> tuple[Tensor | LazyFrames, Tensor]:
    """:func:`augment`'s images and loss mask: ``frames`` ``(B, S, 3, H, 2H)`` uint8 (a view),
    ``body`` ``(B, H, 2H)`` bool (the recording robot's own pixels) and, with ``rotate`` (gs+),
    the VCR ``T`` ``(B, 3, 3)``: one warp per sample for all its images and its masks. Returns
    float images in [0, 1] (or, with ``rotate`` and ``lazy``, :class:`LazyFrames`) and the
    ``(B, S, H, 2H)`` bool mask."""
    B, S, _, H = frames.shape[:4]
    if not rotate:
        x = torch.empty(frames.shape, device=frames.device).copy_(frames).div_(255.0)
        return x, (cam.circle_mask(frames.device) & ~body)[:, None].expand(B, S, H, 2 * H)
    warp = cam.rotation_warp(T.float(), device=frames.device)
    if lazy:
        x, valid = LazyFrames(frames, warp, cam), warp.valid.expand(B, *warp.valid.shape[1:])
    else:
        x, valid = cam.warp_frames(frames, warp, scale=1 / 255)  # one sampling pass, all N + 1 images
    body_rot = cam.warp(body[:, None].float(), warp, mode="nearest")[:, 0] > 0.5
    return x, (valid & ~body_rot)[:, None].expand(B, S, H, 2 * H)


@dataclass(frozen=True)
class LazyFrames:
    """A gs+ batch's frames, warped when asked for (:func:`augment` with ``lazy``).

    Attributes:
        frames: ``(B, N + 1, 3, H, 2H)`` uint8, the stored frames (a strided view).
        warp: the batch's VCR, one rotation per sample (:meth:`DualFisheye.rotation_warp`).
        camera: the data's camera model.
    """

    frames: Tensor
    warp: Warp
    camera: DualFisheye

    def take(self, index: Tensor) -> Tensor:
        """The warped images of window positions ``index`` ``(B, K)`` int: ``(B, K, 3, H, 2H)``
        float32 in [0, 1], equal to the eager batch's ``images[b, index[b]]``."""
        ar = torch.arange(self.frames.shape[0], device=self.frames.device)[:, None]
        return self.camera.warp_frames(self.frames[ar, index.to(self.frames.device)], self.warp, scale=1 / 255)[0]


def object_disk(cam: DualFisheye, focus: Tensor, T: Tensor, radius: float) -> Tensor:
    """``(B, S, H, 2H)`` bool: the pixels of a sphere of ``radius`` (m) about ``focus``
    ``(B, S, 3)`` (a point per frame in the camera body frame, m) as the camera rotated by ``T``
    ``(B, 3, 3)`` (the virtual body frame in the original one, as :func:`augment` draws it) sees
    it: every pixel whose ray is within ``asin(radius / |focus|)`` of the point's direction (a
    hemisphere of rays where the camera is inside the sphere; nowhere where ``focus`` is NaN)."""
    rays = cam.pixel_rays(torch.float64, focus.device, copy=False)[0]  # (H, 2H, 3)
    f = torch.einsum("bji,bsj->bsi", T.to(focus.device, torch.float64), focus.to(torch.float64))
    dist = torch.linalg.vector_norm(f, dim=-1)  # (B, S)
    cos_edge = torch.cos(torch.asin(torch.clamp(radius / dist, max=1.0)))
    cosine = torch.einsum("hwc,bsc->bshw", rays, f / dist[..., None])
    return cosine >= cos_edge[..., None, None]


class GoalPairs(NamedTuple):
    """Policy-training pairs: the ``current`` image ``(B, 3, H, 2H)``, the ``goal`` image, the
    step ``index`` i ``(B,)`` of the pair, the loss ``mask`` of the goal ``(B, H, 2H)``, which
    pairs are ``reversed`` ``(B,)`` bool (current I(i), goal I(0)), ``goal_index`` ``(B,)``
    (the window position of the goal: i, or 0 when reversed) and ``goal_rotvec`` ``(B, 3)``
    float64 or ``None``: the goal camera's extra rotation in its own body frame (axis times
    angle, rad; :func:`rotate_goals`)."""

    current: Tensor
    goal: Tensor
    index: Tensor
    mask: Tensor
    reversed: Tensor
    goal_index: Tensor
    goal_rotvec: Tensor | None = None

    def _turn(self, poses: Tensor, share: Tensor) -> Tensor:
        """``poses`` ``(B, ..., 4, 4)`` with the goal's extra rotation, a ``share`` ``(B, ...)`` of
        its angle, applied in each pose's own frame (unchanged without one)."""
        if self.goal_rotvec is None:
            return poses
        w = self.goal_rotvec.to(poses).reshape(-1, *([1] * (share.dim() - 1)), 3) * share[..., None].to(poses)
        out = poses.clone()
        out[..., :3, :3] = poses[..., :3, :3] @ axis_angle_to_matrix(w)
        return out

    def _poses(self, actions: Tensor) -> Tensor:
        """``(B, N + 1, 4, 4)``: the window's camera poses in frame 0 (``P_0 = I``)."""
        B = actions.shape[0]
        eye = torch.eye(4, dtype=torch.float64, device=actions.device).expand(B, 1, 4, 4)
        return torch.cat([eye, action_to_pose(actions.double())], 1)

    def relative_pose(self, actions: Tensor) -> Tensor:
        """The true pose of the goal camera in the current camera's body frame ``(B, 4, 4)``
        from the window's actions ``(B, N, 6)``: ``a(i)``, inverted for reversed pairs."""
        ar = torch.arange(actions.shape[0], device=actions.device)
        P = self._poses(actions)[ar, self.index]
        P = torch.where(self.reversed[:, None, None], invert_pose(P), P)
        return self._turn(P, torch.ones(P.shape[0], dtype=P.dtype, device=P.device))

    def sequence_targets(self, actions: Tensor, turn_per_step: float | None = None) -> Tensor:
        """Imitation targets ``(B, N, 6)``: the recorded motion toward the goal, ``a(min(j, i))``
        for forward pairs; for reversed ones the poses of frames ``i - j`` (clamped at 0) in the
        frame of I(i) (the recording played backwards); zeros when the goal is the current view.

        A goal's extra rotation (angle ``theta``) is spread along the way: step j turns by
        ``min(j / k, 1)`` of it, with ``k = max(i, 1)``, or with ``turn_per_step`` (radians:
        a bounded policy's largest turn per step) ``k = max(i, ceil(theta / turn_per_step))``, so
        that no step asks for more turn than the policy can give (a still goal turned by 0.6 rad
        then takes 4 steps of 0.15 rad, not one of 0.6)."""
        B, N = actions.shape[:2]
        ar = torch.arange(B, device=actions.device)[:, None]
        j = torch.arange(1, N + 1, device=actions.device)[None]
        P = self._poses(actions)
        i = self.index[:, None]
        fwd = P[ar, torch.minimum(j, i)]
        back = invert_pose(P[ar[:, 0], self.index])[:, None] @ P[ar, (i - j).clamp_min(0)]
        T = torch.where(self.reversed[:, None, None, None], back, fwd)
        k = i.clamp_min(1)
        if turn_per_step is not None and self.goal_rotvec is not None:
            if not turn_per_step > 0:
                raise ConfigError(f"turn_per_step must be > 0 radians, got {turn_per_step}")
            theta = torch.linalg.vector_norm(self.goal_rotvec.double(), dim=-1)[:, None].to(actions.device)
            k = torch.maximum(k, torch.ceil(theta / turn_per_step - 1e-9).long())
        T = self._turn(T, (j / k).clamp_max(1.0).double())
        return pose_to_action(T).to(actions.dtype)


def goal_pairs(
    sample: dict,
    generator: torch.Generator,
    max_index: int | None = SampleConfig.goal_max_index,
    reverse: float = SampleConfig.reverse_goals,
    min_index: int = SampleConfig.goal_min_index,
) -> GoalPairs:
    """Policy-training pairs from augmented samples: ``(I(0), I_G = I(i))`` with i uniform in
    ``min_index``..N per sample (..``max_index`` if given: near goals first in a curriculum).

    With probability ``reverse`` a pair is played backwards: current I(i), goal I(0). Recorded
    motion is mostly forward (a wheeled robot drives ahead), so without reversed pairs a policy
    only sees goals in front of it. ``min_index = 0`` also draws the current view as its own
    goal, whose answer is not to move: without it a policy never sees a goal nearer than one
    recorded step and keeps moving at the goal.
    """
    B, S = sample["mask"].shape[:2]
    device = sample["mask"].device
    if min_index not in (0, 1):
        raise ConfigError(f"min_index must be 0 or 1, got {min_index}")
    top = S if max_index is None else max(2, min(S, max_index + 1))
    i = torch.randint(min_index, top, (B,), generator=generator).to(device)
    if reverse > 0:
        rev = (torch.rand(B, generator=generator) < reverse).to(device)
    else:
        rev = torch.zeros(B, dtype=torch.bool, device=device)
    ar = torch.arange(B, device=device)
    cur = torch.where(rev, i, torch.zeros_like(i))
    goal = torch.where(rev, torch.zeros_like(i), i)
    if "images" in sample:
        current, goal_image = sample["images"][ar, cur], sample["images"][ar, goal]
    else:  # augment(lazy=True): warp only the pair's two frames
        both = sample["lazy_images"].take(torch.stack([cur, goal], 1))
        current, goal_image = both[:, 0].contiguous(), both[:, 1].contiguous()  # as the eager indexing lays them out
    return GoalPairs(current, goal_image, i, sample["mask"][ar, goal], rev, goal)


def swap_scene(pairs: GoalPairs, roi: Tensor, share: float, generator: torch.Generator) -> GoalPairs:
    """``pairs`` where, with probability ``share`` per pair, the goal image outside ``roi``
    ``(H, 2H)`` bool is the current view: the scene says "stay" and the RoI alone shows the
    goal's motion, as where an object in the RoI was moved. Labels and loss masks are the goal's
    (``J_i`` compares the real goal inside the RoI)."""
    B = pairs.goal.shape[0]
    swap = (torch.rand(B, generator=generator) < share).to(pairs.goal.device)
    outside = swap[:, None, None, None] & ~roi.to(pairs.goal.device)[None, None]  # (B, 1, H, 2H)
    return pairs._replace(goal=torch.where(outside, pairs.current, pairs.goal))


def uniform_rotvecs(n: int, max_angle: float, generator: torch.Generator) -> Tensor:
    """``(n, 3)`` float64 rotation vectors (axis times angle, rad): a uniform axis and an angle
    uniform in [0, ``max_angle``] (not the Haar measure: small rotations are as likely as large)."""
    axis = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp_min(1e-12)
    return axis * torch.rand(n, 1, generator=generator, dtype=torch.float64) * max_angle


def rotate_goals(pairs: GoalPairs, camera: DualFisheye, max_angle: float, generator: torch.Generator) -> GoalPairs:
    """``pairs`` with each goal camera rotated in place (VCR of the goal image and its loss mask):
    a uniform axis and an angle uniform in [0, ``max_angle``] (rad) per pair, recorded in
    ``goal_rotvec`` so that :meth:`GoalPairs.relative_pose` and
    :meth:`GoalPairs.sequence_targets` include it. The rotated goal keeps its camera centre, so
    its label is exact; where the rotated view has no source pixel the loss mask is off."""
    rotvec = uniform_rotvecs(pairs.goal.shape[0], max_angle, generator)
    R = axis_angle_to_matrix(rotvec).to(device=pairs.goal.device, dtype=pairs.goal.dtype)
    warp = camera.rotation_warp(R, device=pairs.goal.device)
    goal, valid = camera.warp(pairs.goal, warp, return_mask=True)
    kept = camera.warp(pairs.mask[:, None].to(goal.dtype), warp, mode="nearest")[:, 0] > 0.5
    return pairs._replace(goal=goal, mask=kept & valid.reshape(kept.shape), goal_rotvec=rotvec.to(pairs.goal.device))
