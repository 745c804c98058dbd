"""Procedural textures for the appearance randomisation of the resting surface and the
background (`[render] textures = true`): value noise, checker and marker-board grids, wood-like
stripes and cluttered patches of colour, each a pure function of its generator. No image is
read from anywhere, so no test image can leak into training."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

KINDS = ("noise", "grid", "stripes", "patches")


def _colour(rng: np.random.Generator, sat: tuple[float, float] = (0.0, 0.9), val: tuple[float, float] = (0.1, 1.0)) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*sat), rng.uniform(*val))) * 255.0


def _noise(rng: np.random.Generator, size: int) -> np.ndarray:
    """Multi-octave value noise in [0, 1]."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for cells in (4, 8, 16, 32, 64):
        grid = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= rng.uniform(0.4, 0.7)
    out /= total
    return (out - out.min()) / max(float(np.ptp(out)), 1e-6)


def procedural_texture(rng: np.random.Generator, size: int = 256, kind: str | None = None) -> np.ndarray:
    """An RGB uint8 texture, size x size."""
    kind = kind or KINDS[int(rng.integers(len(KINDS)))]
    a, b = _colour(rng), _colour(rng)
    if kind == "noise":
        t = _noise(rng, size)[..., None]
        img = a * (1 - t) + b * t
    elif kind == "grid":  # checkers, or a marker board: light cells with dark squares
        cells = int(rng.integers(4, 16))
        y, x = np.mgrid[0:size, 0:size] * cells / size
        if rng.random() < 0.5:
            t = ((np.floor(x) + np.floor(y)) % 2)[..., None]
        else:
            fx, fy = x % 1, y % 1
            t = ((fx > 0.2) & (fx < 0.8) & (fy > 0.2) & (fy < 0.8))[..., None].astype(np.float32)
            a, b = np.full(3, rng.uniform(180, 255)), np.full(3, rng.uniform(0, 60))
        img = a * (1 - t) + b * t
    elif kind == "stripes":  # wood grain or fabric
        y, x = np.mgrid[0:size, 0:size].astype(np.float32)
        angle = rng.uniform(0, np.pi)
        u = x * np.cos(angle) + y * np.sin(angle)
        warp = _noise(rng, size) * rng.uniform(5, 40)
        t = (0.5 + 0.5 * np.sin((u + warp) * 2 * np.pi / rng.uniform(6, 40)))[..., None]
        img = a * (1 - t) + b * t
    elif kind == "patches":  # clutter: rectangles and ellipses of many colours over a base
        img = np.broadcast_to(a, (size, size, 3)).astype(np.float32).copy()
        for _ in range(int(rng.integers(8, 40))):
            c = tuple(float(v) for v in _colour(rng))
            p = rng.integers(0, size, 2)
            s = rng.integers(size // 32 + 1, size // 3, 2)
            if rng.random() < 0.5:
                cv2.rectangle(img, (int(p[0]), int(p[1])), (int(p[0] + s[0]), int(p[1] + s[1])), c, -1)
            else:
                cv2.ellipse(img, (int(p[0]), int(p[1])), (int(s[0] // 2), int(s[1] // 2)), float(rng.uniform(0, 180)), 0, 360, c, -1)
    else:
        raise ValueError(f"unknown texture kind {kind!r}; known: {', '.join(KINDS)}")
    shade = 1.0 - rng.uniform(0, 0.3) * _noise(rng, size)[..., None]  # uneven light and dirt
    return np.clip(img * shade, 0, 255).astype(np.uint8)


def background_fill(rng: np.random.Generator, texture: np.ndarray, height: int, width: int) -> np.ndarray:
    """A texture stretched over an image of height x width: a random crop, scaled and blurred
    a little, as a far background out of focus."""
    size = texture.shape[0]
    c = int(rng.integers(size // 4, size + 1))
    x0, y0 = (int(v) for v in rng.integers(0, size - c + 1, 2))
    crop = texture[y0:y0 + c, x0:x0 + c]
    img = cv2.resize(crop, (width, height), interpolation=cv2.INTER_LINEAR)
    k = int(rng.choice([1, 3, 5]))
    return cv2.GaussianBlur(img, (k, k), 0) if k > 1 else img
