"""Optional sensor models: depth noise with edge dropouts, colour jitter (off by default)."""

from __future__ import annotations

import cv2
import numpy as np


def noisy_depth(depth_mm: np.ndarray, rng: np.random.Generator, *, sigma0_mm: float = 1.0,
                sigma_per_m2_mm: float = 2.5, edge_mm: float = 20.0, dropout: float = 0.5) -> np.ndarray:
    """Gaussian noise growing with depth squared; dropouts where depth jumps (edges)."""
    z = depth_mm.astype(np.float64)
    valid = z > 0
    sigma = sigma0_mm + sigma_per_m2_mm * (z / 1000.0) ** 2
    out = z + rng.standard_normal(z.shape) * sigma
    gx = cv2.Sobel(z, cv2.CV_64F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(z, cv2.CV_64F, 0, 1, ksize=3) / 8.0
    edges = np.hypot(gx, gy) > edge_mm
    drop = edges & (rng.random(z.shape) < dropout)
    out[~valid | drop] = 0
    return np.clip(np.round(out), 0, 65535).astype(np.uint16)


def jitter_color(rgb: np.ndarray, rng: np.random.Generator, *, brightness: float = 0.2,
                 contrast: float = 0.2, saturation: float = 0.2) -> np.ndarray:
    img = rgb.astype(np.float64)
    img *= 1.0 + rng.uniform(-brightness, brightness)
    mean = img.mean()
    img = (img - mean) * (1.0 + rng.uniform(-contrast, contrast)) + mean
    gray = img.mean(axis=2, keepdims=True)
    img = (img - gray) * (1.0 + rng.uniform(-saturation, saturation)) + gray
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
