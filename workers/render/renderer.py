"""Render settled scenes with pybullet: EGL (Mesa software GL here, the GPU elsewhere),
TinyRenderer where EGL is unavailable. RGB, metric depth, instance masks and labels."""

from __future__ import annotations

import hashlib
import logging
import os
import pkgutil
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from factory.assets import cache_dir, prepare_asset
from factory.config import SceneConfig, scene_camera_poses
from factory.domain.camera import gl_projection, gl_view, linearize_depth, to_gl_list
from factory.domain.labels import ObjectViewLabel, label_object
from factory.domain.noise import jitter_color, noisy_depth
from factory.domain.sampling import STAGE_RENDER, STAGE_TEXTURE_POOL, STAGE_TEXTURES, Light, rng_for, sample_light
from factory.domain.surface import SurfaceSpec
from factory.domain.textures import background_fill, procedural_texture
from workers.scene.bodies import create_object, create_surface, quiet_native_stdout, set_object_pose
from workers.simulate.physics import PlacedObject

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewRender:
    view_index: int
    rgb: np.ndarray  # HxWx3 uint8
    depth_mm: np.ndarray  # HxW uint16, 0 = no depth
    mask: np.ndarray  # HxW uint16 instance ids, 0 = background or surface
    labels: tuple[ObjectViewLabel, ...]
    light: Light
    T_world_cam: np.ndarray
    renderer: str
    # the renderer's segmentation (pybullet body per pixel, -1 = nothing) and the body of each
    # object of the scene in order: for checks of the labels, not part of the output
    seg: np.ndarray | None = field(default=None, compare=False, repr=False)
    bodies: tuple[int, ...] = field(default=(), compare=False, repr=False)


PARKED = [0.0, 0.0, -1000.0]  # far outside every view frustum


def _surface_key(spec: SurfaceSpec, *, textured: bool) -> str:
    return repr(spec) + (" textured" if textured else "")


class Renderer:
    """One pybullet client kept for many scenes: loading the EGL plugin costs about a second,
    so it is loaded once. Bodies are pooled per asset and moved between scenes rather than
    re-created: the EGL plugin never frees the graphics of removed bodies (memory would grow
    by megabytes per scene) and re-parsing meshes per scene is slow."""

    def __init__(self, backend: str = "auto") -> None:
        self.client = pb.connect(pb.DIRECT)
        self.backend = "tiny"
        self._plugin = -1
        self._pool: dict[str, list[int]] = {}  # asset digest -> bodies
        self._surfaces: dict[str, list[tuple[int, list[float], list[float]]]] = {}  # spec -> (body, pos, quat)
        self._textures: dict[tuple[int, int], tuple[int, np.ndarray]] = {}  # (seed, k) -> (pybullet id, rgb)
        if backend in ("auto", "egl"):
            self._plugin = self._load_egl()
            if self._plugin >= 0:
                self.backend = "egl"
            elif backend == "egl":
                self.close()
                raise RuntimeError("EGL renderer requested but the eglRenderer plugin could not be loaded")
            else:
                log.warning("EGL renderer unavailable; falling back to TinyRenderer")
        self._warm_up()

    def _load_egl(self) -> int:
        loader = pkgutil.get_loader("eglRenderer")
        if loader is None:
            return -1
        with quiet_native_stdout():
            return int(pb.loadPlugin(loader.get_filename(), "_eglRendererPlugin", physicsClientId=self.client))  # type: ignore[attr-defined]

    def _warm_up(self) -> None:
        """The first frames after loading EGL differ slightly; render until stable."""
        pb.resetSimulation(physicsClientId=self.client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[0.05] * 3, physicsClientId=self.client)
        probe = pb.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=self.client)
        view = pb.computeViewMatrix([0.3, 0.3, 0.3], [0, 0, 0], [0, 0, 1])
        proj = pb.computeProjectionMatrixFOV(60, 4 / 3, 0.01, 2)
        with quiet_native_stdout():
            for size in ((64, 48), (64, 48), (640, 480), (640, 480)):  # also sizes the framebuffer once
                pb.getCameraImage(*size, view, proj, renderer=self._renderer_flag, physicsClientId=self.client)
        pb.resetBasePositionAndOrientation(probe, PARKED, [0, 0, 0, 1], physicsClientId=self.client)

    def _place_surface(self, spec: SurfaceSpec | None, *, textured: bool = False) -> None:
        """Textured surfaces get bodies of their own: pybullet cannot take a texture off again."""
        key = _surface_key(spec, textured=textured) if spec is not None else None
        if spec is not None and key not in self._surfaces:
            created = []
            for b in create_surface(spec, self.client):
                pos, quat = pb.getBasePositionAndOrientation(b, physicsClientId=self.client)
                created.append((b, list(pos), list(quat)))
            self._surfaces[key] = created  # type: ignore[index]
        for k, boxes in self._surfaces.items():
            for b, pos, quat in boxes:
                pb.resetBasePositionAndOrientation(b, pos if k == key else PARKED, quat, physicsClientId=self.client)

    def _texture(self, seed: int, k: int) -> tuple[int, np.ndarray]:
        """Texture k of a run's pool: made from (seed, k), written once (tiled, for the surface)
        to a cache file, since pybullet loads textures from files only, and loaded once per
        client. Returns the pybullet texture and the untiled RGB (for backgrounds)."""
        if (seed, k) not in self._textures:
            rgb = procedural_texture(rng_for(seed, STAGE_TEXTURE_POOL, k))
            tiled = np.tile(rgb, (3 + k % 4, 3 + k % 4, 1))  # the surface repeats it 3-6 times
            folder = cache_dir() / "textures"
            folder.mkdir(exist_ok=True)
            path = str(folder / f"{hashlib.sha256(tiled.tobytes()).hexdigest()[:24]}.png")
            if not os.path.exists(path):
                import cv2

                tmp = f"{path}.{os.getpid()}.png"
                cv2.imwrite(tmp, tiled[..., ::-1])
                os.replace(tmp, path)
            tex = int(pb.loadTexture(path, physicsClientId=self.client))
            self._textures[(seed, k)] = (tex, rgb)
        return self._textures[(seed, k)]

    def _texture_surface(self, cfg: SceneConfig, scene_index: int) -> None:
        """This scene's texture on the surface's own textured bodies (see `_place_surface`)."""
        rng = rng_for(cfg.seed, STAGE_TEXTURES, scene_index)
        tex, _ = self._texture(cfg.seed, int(rng.integers(cfg.render.texture_pool)))
        for b, _, _ in self._surfaces[_surface_key(cfg.surface, textured=True)]:
            pb.changeVisualShape(b, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=self.client)

    @property
    def _renderer_flag(self) -> int:
        return pb.ER_BULLET_HARDWARE_OPENGL if self.backend == "egl" else pb.ER_TINY_RENDERER

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            with quiet_native_stdout():
                if self._plugin >= 0:
                    pb.unloadPlugin(self._plugin, physicsClientId=self.client)
                pb.disconnect(physicsClientId=self.client)
        self.client = None  # type: ignore[assignment]

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def render_scene(self, cfg: SceneConfig, scene_index: int, objects: tuple[PlacedObject, ...],
                     lights: list[Light] | None = None, *, camera_poses: list[np.ndarray] | None = None,
                     with_surface: bool = True) -> list[ViewRender]:
        """Render every camera view of a settled scene, with labels per object."""
        c = self.client
        self._place_surface(cfg.surface if with_surface else None, textured=cfg.render.textures)
        if with_surface and cfg.render.textures:
            self._texture_surface(cfg, scene_index)
        bodies = []
        taken: dict[str, int] = {}
        for obj in objects:
            spec = cfg.spec(obj.asset)
            if spec is None:
                raise ValueError(f"the scene holds {obj.asset!r}, which the configuration does not list")
            asset = prepare_asset(spec)
            pool = self._pool.setdefault(asset.digest, [])
            k = taken.get(asset.digest, 0)
            taken[asset.digest] = k + 1
            if k == len(pool):
                pool.append(create_object(asset, obj.T_world_obj, c, dynamic=False))
            set_object_pose(pool[k], asset, obj.T_world_obj, c)
            bodies.append((obj, asset, pool[k]))
        for digest, pool in self._pool.items():  # park what this scene does not use
            for body in pool[taken.get(digest, 0):]:
                pb.resetBasePositionAndOrientation(body, PARKED, [0, 0, 0, 1], physicsClientId=c)
        intr = cfg.intrinsics
        proj = to_gl_list(gl_projection(intr))
        views = []
        poses = camera_poses if camera_poses is not None else scene_camera_poses(cfg, scene_index)
        for v, T_world_cam in enumerate(poses):
            rng = rng_for(cfg.seed, STAGE_RENDER, scene_index, v)
            light = lights[v] if lights is not None else sample_light(rng, cfg.lighting)
            color = np.clip(np.array(light.color) * light.intensity, 0, None)
            _, _, rgba, zbuf, seg = pb.getCameraImage(
                intr.width, intr.height, to_gl_list(gl_view(T_world_cam)), proj,
                lightDirection=list(light.direction), lightColor=color.tolist(), lightDistance=3.0,
                lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse, lightSpecularCoeff=light.specular,
                shadow=int(cfg.render.shadows), renderer=self._renderer_flag, physicsClientId=c,
            )
            rgb = np.asarray(rgba, np.uint8).reshape(intr.height, intr.width, 4)[..., :3].copy()
            depth_m = linearize_depth(np.asarray(zbuf, np.float64).reshape(intr.height, intr.width), intr.near, intr.far)
            seg = np.asarray(seg, np.int64).reshape(intr.height, intr.width)
            depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
            if cfg.render.textures and with_surface:  # nothing hit: a textured far background
                trng = rng_for(cfg.seed, STAGE_TEXTURES, scene_index, v)
                _, tex_rgb = self._texture(cfg.seed, int(trng.integers(cfg.render.texture_pool)))
                empty = seg < 0
                rgb[empty] = background_fill(trng, tex_rgb, intr.height, intr.width)[empty]
            mask = np.zeros((intr.height, intr.width), np.uint16)
            labels = []
            for obj, asset, body in bodies:
                if obj.class_id == 0:
                    continue  # a distractor: rendered, never labelled
                mask[seg == body] = obj.instance_id
                labels.append(label_object(
                    instance_id=obj.instance_id, class_name=obj.class_name, class_id=obj.class_id,
                    vertices=asset.vertices, faces=asset.faces, T_world_obj=obj.T_world_obj,
                    T_world_cam=T_world_cam, K=intr.K, width=intr.width, height=intr.height, near=intr.near,
                    seg=seg, body=body, min_visible_fraction=cfg.scene.min_visible_fraction,
                    min_visible_px=cfg.scene.min_visible_px,
                ))
            if cfg.render.depth_noise:
                depth_mm = noisy_depth(depth_mm, rng)
            if cfg.render.color_jitter:
                rgb = jitter_color(rgb, rng)
            views.append(ViewRender(v, rgb, depth_mm, mask, tuple(labels), light, T_world_cam, self.backend,
                                    seg=seg, bodies=tuple(b for _, _, b in bodies)))
        return views
