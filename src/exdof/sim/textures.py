"""Procedural textures for the simulator's indoor worlds, deterministic in a numpy Generator.

Every function returns an ``(H, W, 3)`` uint8 RGB array. The textures carry detail at several
scales (planks and grain, tiles and grout, printed patterns, noise), so that a camera moving
10 cm or turning 5 deg sees the image change clearly anywhere in a room, while staying smooth
enough at a few pixels per texel that a really rotated camera and a virtually rotated one see
nearly the same image.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "TEXTURES",
    "books",
    "carpet",
    "door",
    "fabric",
    "poster",
    "smooth_noise",
    "tiles",
    "wallpaper",
    "window",
    "wood",
]


def smooth_noise(rng: np.random.Generator, size: int, cells: int, channels: int = 1) -> np.ndarray:
    """Value noise ``(size, size, channels)`` in [0, 1]: a random ``cells x cells`` lattice,
    bicubically smoothed (smoothstep) and tiled seamlessly."""
    lattice = rng.random((cells + 1, cells + 1, channels))
    lattice[-1], lattice[:, -1] = lattice[0], lattice[:, 0]  # seamless wrap
    t = np.linspace(0.0, cells, size, endpoint=False)
    i = np.floor(t).astype(int)
    f = t - i
    f = f * f * (3.0 - 2.0 * f)
    a = lattice[i][:, i]
    b = lattice[i][:, i + 1]
    c = lattice[i + 1][:, i]
    d = lattice[i + 1][:, i + 1]
    fx, fy = f[None, :, None], f[:, None, None]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _to_u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _palette(rng: np.random.Generator, base: tuple[float, float, float], spread: float) -> np.ndarray:
    return np.clip(np.asarray(base) + rng.uniform(-spread, spread, 3), 0.0, 1.0)


def wood(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Wooden planks: per-plank tint, grain along the planks, dark joints."""
    base = _palette(rng, (0.55, 0.36, 0.2), 0.12)
    planks = int(rng.integers(4, 9))
    y = np.arange(size)[:, None] / size * planks
    plank = np.floor(y).astype(int)
    tint = 0.85 + 0.3 * rng.random(planks)[plank]
    offset = rng.random(planks)[plank] * 10.0
    x = np.arange(size)[None, :] / size
    # Grain lines run along the planks, wavering with a low-frequency noise.
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (y * 7.0 + offset + 1.2 * smooth_noise(rng, size, 4)[..., 0]))
    img = base * (tint * (0.8 + 0.2 * grain))[..., None]
    joint = (y - plank) < 0.04
    # Butt joints at a random position per plank.
    ends = (np.abs(x - rng.random(planks)[plank]) < 0.006) & ~joint
    img[joint | ends] *= 0.45
    return _to_u8(img)


def tiles(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Square tiles with grout, colour jitter per tile and an optional two-colour checker."""
    n = int(rng.integers(3, 7))
    c1 = _palette(rng, (0.75, 0.72, 0.68), 0.25)
    c2 = _palette(rng, (0.4, 0.42, 0.45), 0.25) if rng.random() < 0.5 else c1 * 0.85
    t = np.arange(size) / size * n
    ix, iy = np.floor(t).astype(int), np.floor(t).astype(int)
    checker = ((ix[None, :] + iy[:, None]) % 2)[..., None]
    jitter = 0.9 + 0.2 * rng.random((n, n))[iy[:, None], ix[None, :]]
    img = np.where(checker, c1, c2) * jitter[..., None]
    img *= 0.92 + 0.08 * smooth_noise(rng, size, 16)
    fx, fy = t - ix, t - iy
    grout = (fx[None, :] < 0.05) | (fy[:, None] < 0.05)
    img[grout] = _palette(rng, (0.3, 0.3, 0.3), 0.1)
    return _to_u8(img)


def carpet(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Carpet: a base colour with blotches and fine fibre noise."""
    base = _palette(rng, (0.35, 0.35, 0.45), 0.25)
    blotch = smooth_noise(rng, size, 8)
    fibre = smooth_noise(rng, size, 64)
    img = base * (0.75 + 0.3 * blotch + 0.15 * (fibre - 0.5))
    return _to_u8(img)


def wallpaper(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Wallpaper: stripes, dots or diamonds in two colours over a faint noise."""
    c1 = _palette(rng, (0.8, 0.78, 0.7), 0.2)
    c2 = _palette(rng, (0.55, 0.6, 0.7), 0.3)
    y, x = np.mgrid[0:size, 0:size] / size
    kind = int(rng.integers(0, 3))
    n = int(rng.integers(4, 10))
    if kind == 0:
        pattern = 0.5 + 0.5 * np.sin(2 * np.pi * n * x)
    elif kind == 1:
        gx, gy = (x * n) % 1.0 - 0.5, (y * n) % 1.0 - 0.5
        pattern = (np.hypot(gx, gy) < 0.25).astype(float)
    else:
        pattern = (((x * n) % 1.0 + (y * n) % 1.0) % 1.0 < 0.5).astype(float)
    img = c1 * (1 - pattern[..., None]) + c2 * pattern[..., None]
    img *= 0.9 + 0.1 * smooth_noise(rng, size, 12)
    return _to_u8(img)


def poster(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A poster: random discs and bars on a coloured ground, with a white margin."""
    img = np.ones((size, size, 3)) * _palette(rng, (0.5, 0.5, 0.5), 0.45)
    y, x = np.mgrid[0:size, 0:size] / size
    for _ in range(int(rng.integers(3, 8))):
        col = rng.random(3)
        if rng.random() < 0.5:
            cx, cy, r = [*rng.uniform(0.2, 0.8, 2).tolist(), rng.uniform(0.08, 0.3)]
            img[np.hypot(x - cx, y - cy) < r] = col
        else:
            x0, y0 = rng.uniform(0.05, 0.7, 2)
            w, h = rng.uniform(0.1, 0.4, 2)
            img[(x > x0) & (x < x0 + w) & (y > y0) & (y < y0 + h)] = col
    margin = (x < 0.05) | (x > 0.95) | (y < 0.05) | (y > 0.95)
    img[margin] = 0.95
    return _to_u8(img)


def window(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A window: sky gradient with clouds behind a frame with glazing bars."""
    y, x = np.mgrid[0:size, 0:size] / size
    sky = np.stack([0.45 + 0.35 * y, 0.65 + 0.25 * y, np.ones_like(y)], -1)
    clouds = smooth_noise(rng, size, 5)[..., 0]
    sky = sky * (1 - 0.6 * (clouds > 0.6)[..., None]) + 0.95 * 0.6 * (clouds > 0.6)[..., None]
    frame_col = _palette(rng, (0.9, 0.9, 0.88), 0.1)
    bars = int(rng.integers(1, 4))
    frame = (x < 0.06) | (x > 0.94) | (y < 0.06) | (y > 0.94)
    for k in range(1, bars + 1):
        frame |= np.abs(x - k / (bars + 1)) < 0.02
    frame |= np.abs(y - 0.5) < 0.02
    sky[frame] = frame_col
    return _to_u8(sky)


def door(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A panelled wooden door (the texture of a 1 x 2 door stretched over a square)."""
    img = wood(rng, size).astype(float) / 255.0
    y, x = np.mgrid[0:size, 0:size] / size
    for y0, y1 in ((0.08, 0.45), (0.55, 0.92)):
        edge = ((np.abs(x - 0.15) < 0.015) | (np.abs(x - 0.85) < 0.015)) & (y > y0) & (y < y1)
        edge |= ((np.abs(y - y0) < 0.008) | (np.abs(y - y1) < 0.008)) & (x > 0.15) & (x < 0.85)
        img[edge] *= 0.5
    handle = np.hypot((x - 0.9) * 2.0, y - 0.5) < 0.03
    img[handle] = 0.85
    return _to_u8(img)


def books(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A row of book spines (for one shelf level): varied widths, heights, colours and bands."""
    img = np.ones((size, size, 3)) * 0.12  # the dark back of the shelf
    x = 0
    while x < size:
        w = int(rng.integers(size // 24, size // 8))
        h = int(rng.integers(size // 2, size))
        col = rng.random(3) * 0.8 + 0.1
        img[size - h :, x : x + w - 1] = col
        band = int(rng.integers(size - h + 4, size - 4)) if h > 12 else size - 2
        img[band : band + 3, x : x + w - 1] = 0.9
        x += w
    return _to_u8(img)


def fabric(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Upholstery or painted furniture: a colour with a woven check and soft noise."""
    base = rng.random(3) * 0.7 + 0.15
    y, x = np.mgrid[0:size, 0:size] / size
    n = int(rng.integers(4, 12))
    weave = 0.5 + 0.25 * (np.sin(2 * np.pi * n * x) + np.sin(2 * np.pi * n * y))
    img = base * (0.8 + 0.2 * weave[..., None]) * (0.9 + 0.2 * smooth_noise(rng, size, 6))
    return _to_u8(img)


TEXTURES = {
    "wood": wood,
    "tiles": tiles,
    "carpet": carpet,
    "wallpaper": wallpaper,
    "poster": poster,
    "window": window,
    "door": door,
    "books": books,
    "fabric": fabric,
}
