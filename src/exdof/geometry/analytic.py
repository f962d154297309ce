"""Analytic scenes rendered per ray: exact reference images for tests, docs and the example.

Two scenes, both pure functions of world-frame ray directions (and, for the room, the camera
position), so a dual-fisheye image "taken" at any orientation is exact up to float rounding:

- :func:`sphere_field`: a smooth RGB colour field on the unit sphere (low-order harmonics),
  the ground truth for VCR accuracy (no texture aliasing, every direction distinct);
- :func:`box_room`: a ray-cast box room with a tiled floor, coloured walls, a window, a
  door, posters and ceiling lights, the example image a person can read.

:func:`render_dualfisheye` takes either scene and a camera orientation.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from exdof.geometry.dualfisheye import DualFisheye

__all__ = ["box_room", "render_dualfisheye", "sphere_field"]

SceneFn = Callable[[Tensor], Tensor]


def sphere_field(d: Tensor) -> Tensor:
    """Smooth colour field: unit directions ``(..., 3)`` -> RGB in [0, 1] ``(..., 3)``.

    Each channel is ``0.5 + 0.5 * sin(k . d + phase)`` summed over a few fixed wave vectors with
    |k| <= 4, so the field is smooth at any resolution yet differs in every direction.
    """
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    waves = torch.tensor(
        [
            [[2.1, -1.3, 0.7, 0.3], [-0.4, 1.7, 2.6, 1.1], [1.2, 0.9, -1.8, 2.0]],
            [[-1.5, 2.2, 1.0, 0.9], [2.4, 0.3, -1.1, 2.5], [0.2, -2.3, 1.6, 0.4]],
            [[0.8, 1.1, -2.5, 1.7], [-2.0, -1.4, 0.6, 0.2], [1.3, -0.5, 2.7, 2.9]],
        ],
        dtype=d.dtype,
        device=d.device,
    )  # (channel, wave, [kx, ky, kz, phase])
    phase = torch.einsum("...j,cwj->...cw", d, waves[..., :3]) + waves[..., 3]
    return 0.5 + 0.5 * torch.sin(phase).mean(-1)


def _room_colour(p: Tensor, face: Tensor) -> Tensor:
    """Procedural colour of points ``p`` ``(N, 3)`` on box faces ``face`` ``(N,)``."""
    x, y, z = p.unbind(-1)
    # Floor (face 4): warm wooden tiles with a checker of two tones and dark grout.
    tile = 0.5
    cx, cy = torch.floor(x / tile), torch.floor(y / tile)
    checker = ((cx + cy) % 2 == 0).to(p.dtype)
    grout = ((x / tile - cx) < 0.04) | ((y / tile - cy) < 0.04)
    floor = torch.stack([0.55 + 0.2 * checker, 0.38 + 0.12 * checker, 0.22 + 0.05 * checker], -1)
    floor = torch.where(grout[:, None], torch.full_like(floor, 0.18), floor)
    # Ceiling (face 5): off-white with two bright light panels.
    ceil = torch.full_like(p, 0.85)
    panel = ((x.abs() - 0.9).abs() < 0.45) & (y.abs() < 0.4)
    ceil = torch.where(panel[:, None], torch.tensor([1.0, 1.0, 0.93], dtype=p.dtype), ceil)
    # Walls: one colour each, horizontal stripes of wallpaper, and features.
    wall_rgb = torch.tensor(
        [[0.30, 0.55, 0.75], [0.80, 0.72, 0.45], [0.45, 0.70, 0.45], [0.75, 0.45, 0.50]], dtype=p.dtype
    )
    stripe = 0.92 + 0.08 * torch.sin(z * 12.0)[:, None]
    wall = wall_rgb[face.clamp(max=3)] * stripe
    skirting = z < 0.12
    wall = torch.where(skirting[:, None], torch.full_like(wall, 0.95), wall)
    # +x wall (face 0): a window (sky gradient with a cross frame).
    window = (face == 0) & (y.abs() < 1.0) & ((z - 1.5).abs() < 0.6)
    sky = torch.stack([0.55 + 0.25 * (z - 0.9), 0.75 + 0.15 * (z - 0.9), torch.ones_like(z)], -1).clamp(0, 1)
    frame = (y.abs() < 0.04) | ((z - 1.5).abs() < 0.04)
    sky = torch.where(frame[:, None], torch.full_like(sky, 0.95), sky)
    wall = torch.where(window[:, None], sky, wall)
    # -x wall (face 1): a dark door with a handle.
    door = (face == 1) & ((y - 0.8).abs() < 0.45) & (z < 2.05)
    door_rgb = torch.tensor([0.35, 0.2, 0.1], dtype=p.dtype).expand_as(wall)
    handle = door & ((y - 0.45).abs() < 0.05) & ((z - 1.0).abs() < 0.05)
    wall = torch.where(door[:, None], door_rgb, wall)
    wall = torch.where(handle[:, None], torch.full_like(wall, 0.9), wall)
    # +y and -y walls (faces 2, 3): posters with coloured rings.
    for f, centre in ((2, (0.8, 1.4)), (3, (-1.0, 1.3))):
        u = x - centre[0]
        w = z - centre[1]
        poster = (face == f) & (u.abs() < 0.5) & (w.abs() < 0.35)
        ring = torch.sin(18.0 * torch.sqrt(u * u + w * w))
        art = torch.stack([0.5 + 0.5 * ring, 0.5 - 0.4 * ring, 0.3 + 0.2 * torch.sign(u)], -1).clamp(0, 1)
        wall = torch.where(poster[:, None], art, wall)
    col = torch.where((face == 4)[:, None], floor, torch.where((face == 5)[:, None], ceil, wall))
    return col


def box_room(
    d: Tensor,
    position: tuple[float, float, float] = (0.3, -0.2, 1.2),
    half_extent: tuple[float, float, float] = (3.0, 2.5, 1.4),
) -> Tensor:
    """Ray-cast a box room: world directions ``(..., 3)`` -> RGB in [0, 1] ``(..., 3)``.

    The room spans ``[-hx, hx] x [-hy, hy] x [0, 2 hz]`` metres (world frame: z up); the camera
    is at ``position`` (metres) inside it. Faces: 0 = +x (window), 1 = -x (door), 2 = +y,
    3 = -y (posters), 4 = floor (tiles), 5 = ceiling (lights).
    """
    shape = d.shape[:-1]
    d = d.reshape(-1, 3)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    half = torch.tensor(half_extent, dtype=d.dtype, device=d.device)
    o = torch.tensor(position, dtype=d.dtype, device=d.device) - torch.tensor(
        [0.0, 0.0, half_extent[2]], dtype=d.dtype, device=d.device
    )
    # Distance to the face each axis exits through; the nearest exit is the hit.
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t_axis = (torch.sign(safe) * half - o) / safe
    t, axis = t_axis.min(-1)
    p = o + t[:, None] * d
    positive = torch.gather(d, -1, axis[:, None]).squeeze(-1) > 0
    face_of_axis = torch.tensor([[1, 0], [3, 2], [4, 5]], device=d.device)
    face = face_of_axis[axis, positive.long()]
    p_world = p + torch.tensor([0.0, 0.0, half_extent[2]], dtype=d.dtype, device=d.device)
    return _room_colour(p_world, face).reshape(*shape, 3)


def render_dualfisheye(
    cam: DualFisheye,
    R_world_from_body: Tensor,
    scene: SceneFn = sphere_field,
    supersample: int = 1,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Render an analytic scene as the dual-fisheye camera at orientation ``R_world_from_body``.

    Args:
        cam: the camera.
        R_world_from_body: ``(3, 3)`` or ``(B, 3, 3)`` camera body orientation in the world.
        scene: world directions ``(..., 3)`` -> RGB ``(..., 3)``.
        supersample: s x s rays per pixel (box filter) for anti-aliasing.

    Returns:
        ``(B, 3, H, 2H)`` images in [0, 1], zero outside the image circles.
    """
    R = torch.as_tensor(R_world_from_body, dtype=dtype)
    if R.dim() == 2:
        R = R[None]
    H = cam.size
    s = supersample
    offs = (torch.arange(s, dtype=dtype) + 0.5) / s
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(2 * H, dtype=dtype), indexing="ij")
    oy, ox = torch.meshgrid(offs, offs, indexing="ij")
    pix = torch.stack([xs[..., None, None] + ox, ys[..., None, None] + oy], -1)  # (H, 2H, s, s, 2)
    # Keep each sub-ray in its own lens, so the box filter never mixes lenses.
    rays, _ = cam.backproject(pix)
    world = torch.einsum("bij,hwstj->bhwsti", R, rays)
    rgb = scene(world).mean(dim=(3, 4))  # (B, H, 2H, 3)
    mask = cam.pixel_rays(dtype)[1]
    out = rgb.permute(0, 3, 1, 2) * mask.to(dtype)
    return out
