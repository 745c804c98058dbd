"""The `reality` generator's captures: physics piles rendered with a deliberate domain gap to the
training generators, so the self-learning loop (detect -> auto-label -> retrain) can run closed
loop without a robot. The gap is appearance only: another lighting model and light, other object
colours, white balance, gamma, blur, sensor noise, depth noise and dropouts at depth edges. The
labels (poses, boxes, masks) stay the exact ground truth, kept for scoring.

`apply_reality` is a pure function of its inputs and the `rng`; `render_reality` seeds it from
(run seed, scene, view), so a re-run yields identical bytes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import cv2
import numpy as np

from factory.backends.render.renderer import Renderer
from factory.geometry.noise import noisy_depth
from factory.geometry.sampling import STAGE_REALITY, LightingRanges, rng_for, sample_light
from factory.scene.cameras import scene_camera_poses
from factory.scene.spec import RealitySettings, SceneConfig
from factory.scene.state import PlacedObject, ViewRender

Look = tuple[float, float, float]  # hue shift deg, saturation gain, value gain


def reality_lighting(s: RealitySettings) -> LightingRanges:
    """The captures' light: lower, more coloured and more specular than the training lights."""
    return LightingRanges(enabled=True, elevation_deg=s.light_elevation_deg, azimuth_deg=(0.0, 360.0),
                          temperature_k=s.light_temperature_k, intensity=s.light_intensity, ambient=s.light_ambient,
                          diffuse=s.light_diffuse, specular=s.light_specular)


def sample_looks(rng: np.random.Generator, s: RealitySettings, n: int) -> list[Look]:
    """`n` colour shifts (hue deg, saturation gain, value gain): how a real object differs from its model."""
    return [(float(rng.uniform(-s.hue_shift_deg, s.hue_shift_deg)), float(rng.uniform(*s.saturation_gain)),
             float(rng.uniform(*s.value_gain))) for _ in range(n)]


def motion_kernel(length_px: float, angle_rad: float) -> np.ndarray:
    """A normalised straight-line blur kernel of `length_px` (>= 1) at `angle_rad`."""
    half = int(np.ceil(length_px / 2))
    size = 2 * half + 1
    k = np.zeros((size, size), np.float32)
    d = np.array([np.cos(angle_rad), np.sin(angle_rad)]) * (length_px - 1) / 2
    p0 = np.round((half - d) * 16).astype(int)
    p1 = np.round((half + d) * 16).astype(int)
    cv2.line(k, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), 1.0, 1, cv2.LINE_AA, shift=4)
    return k / k.sum()


def depth_edge_band(depth_mm: np.ndarray, jump_mm: float, radius_px: int) -> np.ndarray:
    """Pixels within `radius_px` of a depth step above `jump_mm` between neighbours (also to no depth)."""
    if radius_px <= 0:
        return np.zeros(depth_mm.shape, bool)
    z = depth_mm.astype(np.float32)
    k3 = np.ones((3, 3), np.uint8)
    edges = ((cv2.dilate(z, k3) - cv2.erode(z, k3)) > jump_mm).astype(np.uint8)
    if radius_px > 1:
        edges = cv2.dilate(edges, np.ones((2 * radius_px - 1, 2 * radius_px - 1), np.uint8))
    return edges.astype(bool)


def _recolor(img: np.ndarray, mask: np.ndarray, looks: Mapping[int, Look]) -> np.ndarray:
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float32: H in degrees, S and V in [0, 1]
    for inst in sorted(looks):
        sel = mask == inst
        if not sel.any():
            continue
        dh, sg, vg = looks[inst]
        h, sv = hsv[..., 0], hsv[..., 1:]
        h[sel] = np.mod(h[sel] + dh, 360.0)
        sv[sel] = np.clip(sv[sel] * np.array([sg, vg], np.float32), 0.0, 1.0)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def apply_reality(rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, settings: RealitySettings,
                  rng: np.random.Generator, *, looks: Mapping[int, Look] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The capture's RGB (HxWx3 uint8) and depth (HxW uint16 mm, 0 = none) from a clean render.

    `mask` (instance ids) says where each object's colour shift `looks[id]` applies (id 0:
    surface and background); without `looks`, one is drawn per id in the mask. The mask is read,
    never changed: geometry stays the ground truth."""
    s = settings
    if rgb.shape[:2] != depth_mm.shape or mask.shape != depth_mm.shape:
        raise ValueError(f"rgb {rgb.shape}, depth {depth_mm.shape} and mask {mask.shape} must have one size")
    # every scalar is drawn, in one order, whatever the settings: a setting changes only its own effect
    gains = rng.uniform(*s.color_gain, size=3).astype(np.float32)
    gamma = float(rng.uniform(*s.gamma))
    sigma = float(rng.uniform(*s.blur_sigma_px))
    motion_px = float(rng.uniform(*s.motion_blur_px))
    angle = float(rng.uniform(0.0, np.pi))
    if looks is None:
        ids = [int(i) for i in np.unique(mask)]
        looks = dict(zip(ids, sample_looks(rng, s, len(ids)), strict=True))
    img = _recolor(rgb.astype(np.float32) / 255.0, mask, looks)
    img = np.clip(img * gains, 0.0, 1.0) ** gamma
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    if motion_px >= 1.5:
        img = cv2.filter2D(img, -1, motion_kernel(motion_px, angle), borderType=cv2.BORDER_REFLECT)
    img = img * 255.0 + rng.standard_normal(img.shape).astype(np.float32) * s.noise_std
    out_rgb = np.clip(np.round(img), 0, 255).astype(np.uint8)
    depth = noisy_depth(depth_mm, rng, sigma0_mm=s.depth_noise_mm, sigma_per_m2_mm=s.depth_noise_per_m2_mm,
                        edge_mm=s.edge_jump_mm, dropout=0.0)
    drop = depth_edge_band(depth_mm, s.edge_jump_mm, s.edge_dropout_px) & (rng.random(depth.shape) < s.edge_dropout)
    depth[drop] = 0
    return out_rgb, depth


def world_looks(cfg: SceneConfig) -> list[Look]:
    """One look per class for the whole world (index 0: the surface): a real duck is one
    off-model yellow in every capture of it, whatever the run's seed, given `world_seed`."""
    s = cfg.reality
    return sample_looks(rng_for(cfg.seed if s.world_seed is None else s.world_seed, STAGE_REALITY), s, len(cfg.class_names) + 1)


def render_reality(cfg: SceneConfig, scene_index: int, objects: tuple[PlacedObject, ...], renderer: Renderer,
                   rgb_renderer: Renderer | None = None, *, camera_poses: list[np.ndarray] | None = None) -> list[ViewRender]:
    """Every view of a settled scene as a capture: labels, mask and ground-truth depth from
    `renderer` (as the physics generator renders them), RGB from `rgb_renderer` (another
    lighting model; None: the same renderer) under the reality light, then `apply_reality`."""
    s = cfg.reality
    poses = camera_poses if camera_poses is not None else scene_camera_poses(cfg, scene_index)
    ranges = reality_lighting(s)
    lights = [sample_light(rng_for(cfg.seed, STAGE_REALITY, scene_index, v, 0), ranges) for v in range(len(poses))]
    truth = renderer.render_scene(cfg, scene_index, objects, lights, camera_poses=poses)
    shaded = truth if rgb_renderer is None else rgb_renderer.render_scene(cfg, scene_index, objects, lights, camera_poses=poses)
    per_class = world_looks(cfg)
    looks = {0: per_class[0], **{o.instance_id: per_class[o.class_id] for o in objects}}
    out = []
    for t, a in zip(truth, shaded, strict=True):
        rng = rng_for(cfg.seed, STAGE_REALITY, scene_index, t.view_index, 1)
        rgb, depth_mm = apply_reality(a.rgb, t.depth_mm, a.mask, s, rng, looks=looks)
        out.append(replace(t, rgb=rgb, depth_mm=depth_mm, renderer=a.renderer))
    return out
