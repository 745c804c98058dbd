"""The `cycles` render backend: the RGB of a settled scene path-traced by Blender Cycles, the
labels the scene's geometry gives.

Every label (depth, instance masks, amodal and visible boxes, visibility, 6D poses) comes
from the pybullet renderer exactly as for the `auto` backend (EGL where it loads, else
TinyRenderer), so the labels are by construction that backend's; only the pixels of `rgb` are
drawn again, by Cycles, from the same objects at the same poses, seen by the same cameras (the
OpenCV intrinsics as a Blender camera whose pixels fall on the same rays), under lights made
from the same lighting sample. The models are drawn from the same OBJ files (their baked
colours or textures) with Principled materials whose roughness and specular level are drawn
per object from the configured ranges; the surface wears the same procedural texture, and
the textured far background is the same fill behind the scene. Every random number is drawn
here, from the run's seed, and Blender's sampling seed and thread count are fixed, so a scene
gives the same bytes on any worker.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import cv2
import numpy as np

from factory.backends.blender import BlenderProcess
from factory.backends.render.renderer import Renderer, surface_texture_index, textured_surface_meshes
from factory.geometry.noise import jitter_color
from factory.geometry.sampling import STAGE_CYCLES, STAGE_TEXTURES, Light, rng_for
from factory.geometry.surface import surface_boxes
from factory.geometry.textures import background_fill
from factory.geometry.transforms import make_transform
from factory.scene.cameras import scene_camera_poses
from factory.scene.meshes import prepare_asset, render_visual_obj
from factory.scene.spec import SceneConfig
from factory.scene.state import PlacedObject, ViewRender

NAME = "cycles"
KEY_DISTANCE_M = 3.0  # the key light's distance from the surface (as the pybullet renderer's light)
KEY_SIZE_M = 0.5  # the key is an area light this wide: soft shadows
# the key's power that lights a white diffuse surface facing it at KEY_DISTANCE_M to a linear
# value of 1 (measured in Cycles; close to pi^2 d^2, the small-source limit)
KEY_W = 91.3
FILL_ABOVE_CAMERA_M = 0.25
FILL_RADIUS_M = 0.05  # a small point light: sharp highlights


def srgb_to_linear(c: np.ndarray | float) -> np.ndarray:
    """Display (sRGB) values in 0..1 as linear ones: the Phong model's coefficients are display
    values, Cycles' light is linear."""
    c = np.asarray(c, float)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def cycles_lights(light: Light, target: np.ndarray, T_world_cam: np.ndarray) -> dict[str, Any]:
    """Cycles lights for one lighting sample and camera, so that a white diffuse surface is about
    as bright as under the Phong model's light: a key area light along the sample's direction
    (intensity x diffuse), a point light just above the camera (a room light behind the
    photographer: it reaches into bins and shelves the key cannot, and gives the highlights the
    camera sees; intensity x diffuse, as the key) and the world (intensity x ambient), all
    of the sample's colour."""
    d = np.asarray(light.direction, float)
    d = d / max(np.linalg.norm(d), 1e-9)
    colour = srgb_to_linear(np.asarray(light.color, float)).tolist()
    key_pos = target + KEY_DISTANCE_M * d
    fill_pos = np.asarray(T_world_cam, float)[:3, 3] + np.array([0.0, 0.0, FILL_ABOVE_CAMERA_M])
    fill_d = max(float(np.linalg.norm(fill_pos - target)), 0.1)
    key_e = float(srgb_to_linear(min(light.intensity * light.diffuse, 4.0)))
    fill_e = float(srgb_to_linear(min(light.intensity * light.diffuse, 4.0)))
    world_e = float(srgb_to_linear(min(light.intensity * light.ambient, 4.0)))
    return {
        "key": {"position": key_pos.tolist(), "target": target.tolist(), "size_m": KEY_SIZE_M, "power_w": KEY_W * key_e,
                "color": colour},
        # a point light of power P lights a white diffuse surface d away to P / (4 pi^2 d^2)
        "fill": {"position": fill_pos.tolist(), "power_w": 4 * np.pi ** 2 * fill_d ** 2 * fill_e, "color": colour,
                 "radius_m": FILL_RADIUS_M},
        "world": [world_e * c for c in colour],
    }


def _flat(T: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(T, float).reshape(-1)]


def view_seed(cfg: SceneConfig, scene_index: int, view_index: int) -> int:
    """Cycles' sampling seed of one image: fixed by (run seed, scene, view)."""
    return int(np.random.SeedSequence([int(cfg.seed), STAGE_CYCLES, scene_index, view_index, 0]).generate_state(1)[0] & 0x7FFFFFFF)


def scene_request(cfg: SceneConfig, scene_index: int, objects: Sequence[PlacedObject], views: Sequence[ViewRender],
                  renderer: Renderer, blender: BlenderProcess, *, with_surface: bool = True) -> dict[str, Any]:
    """The request that draws every view of a scene, with every random draw made: materials per
    object (the surface's first, then the objects' in the scene's order), a seed per view."""
    rs = cfg.render
    rng = rng_for(cfg.seed, STAGE_CYCLES, scene_index)

    def material() -> tuple[float, float]:
        return float(rng.uniform(*rs.cycles_roughness)), float(rng.uniform(*rs.cycles_specular))

    surface_rough, surface_spec = material()
    meshes: list[dict[str, Any]] = []
    boxes: list[dict[str, Any]] = []
    spec = cfg.surface
    if with_surface:
        placed = [spec.T @ make_transform(np.eye(3), np.array(b.center)) for b in surface_boxes(spec)]
        if rs.textures:
            k = surface_texture_index(cfg, scene_index)
            objs = textured_surface_meshes(spec, k, renderer.texture(cfg.seed, k))
            meshes += [{"obj": o, "T_world": _flat(T), "roughness": surface_rough, "specular": surface_spec}
                       for o, T in zip(objs, placed, strict=True)]
        else:
            boxes += [{"T_world": _flat(T), "half_extents": list(b.half_extents), "color": list(spec.color),
                       "roughness": surface_rough, "specular": surface_spec} for b, T in zip(surface_boxes(spec), placed, strict=True)]
    for obj in objects:
        ospec = cfg.spec(obj.asset)
        if ospec is None:
            raise ValueError(f"the scene holds {obj.asset!r}, which the configuration does not list")
        drawn = render_visual_obj(prepare_asset(ospec), rs.render_mesh_tolerance_mm)
        rough, spec_level = material()
        meshes.append({"obj": drawn, "T_world": _flat(obj.T_world_obj), "roughness": rough, "specular": spec_level})
    intr = cfg.intrinsics
    target = np.asarray(spec.T[:3, 3], float)
    req_views = []
    for v in views:
        req_views.append({"T_world_cam": _flat(v.T_world_cam), "seed": view_seed(cfg, scene_index, v.view_index),
                          "out": str(blender.scratch()), **cycles_lights(v.light, target, v.T_world_cam)})
    return {
        "op": "render",
        "camera": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width, "height": intr.height,
                   "near": intr.near, "far": intr.far},
        "settings": {"samples": rs.cycles_samples, "denoise": rs.cycles_denoise, "threads": rs.cycles_threads,
                     "transparent": bool(rs.textures and with_surface), "max_bounces": rs.cycles_bounces},
        "meshes": meshes,
        "boxes": boxes,
        "views": req_views,
    }


def read_rgba(path: str, width: int, height: int) -> np.ndarray:
    """An RGBA PNG Cycles wrote, as HxWx4 uint8 (removed once read)."""
    from pathlib import Path

    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    Path(path).unlink(missing_ok=True)
    if img is None or img.shape != (height, width, 4):
        raise RuntimeError(f"Cycles' image {path} is {None if img is None else img.shape}, expected {(height, width, 4)}")
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)


def render_cycles(cfg: SceneConfig, scene_index: int, objects: tuple[PlacedObject, ...], renderer: Renderer,
                  blender: BlenderProcess, lights: list[Light] | None = None, *, camera_poses: list[np.ndarray] | None = None,
                  with_surface: bool = True) -> list[ViewRender]:
    """Every view of a settled scene: labels, depth and mask from `renderer` (pybullet), the RGB
    by Cycles in `blender`, composited over the textured background where textures are on."""
    poses = camera_poses if camera_poses is not None else scene_camera_poses(cfg, scene_index)
    truth = renderer.render_scene(cfg, scene_index, objects, lights, camera_poses=poses, with_surface=with_surface)
    req = scene_request(cfg, scene_index, objects, truth, renderer, blender, with_surface=with_surface)
    blender.request(req)
    intr = cfg.intrinsics
    out = []
    for t, rv in zip(truth, req["views"], strict=True):
        rgba = read_rgba(rv["out"], intr.width, intr.height)
        rgb = rgba[..., :3]
        if req["settings"]["transparent"]:  # the same far background as the pybullet renderer's, behind the scene
            trng = rng_for(cfg.seed, STAGE_TEXTURES, scene_index, t.view_index)
            back = background_fill(trng, renderer.texture(cfg.seed, int(trng.integers(cfg.render.texture_pool))), intr.height, intr.width)
            alpha = rgba[..., 3:].astype(np.float32) / 255.0
            rgb = np.clip(np.round(rgb * alpha + back * (1.0 - alpha)), 0, 255).astype(np.uint8)
        if cfg.render.color_jitter:
            rgb = jitter_color(rgb, rng_for(cfg.seed, STAGE_CYCLES, scene_index, t.view_index, 1))
        out.append(replace(t, rgb=np.ascontiguousarray(rgb), renderer=NAME))
    return out
