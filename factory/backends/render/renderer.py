"""Render settled scenes with pybullet: EGL (Mesa software GL here, the GPU elsewhere),
TinyRenderer where EGL is unavailable. RGB, metric depth, instance masks and labels."""

from __future__ import annotations

import hashlib
import logging
import os
import pkgutil
from pathlib import Path

import cv2
import numpy as np
import pybullet as pb

from factory.backends.native import quiet_native, quiet_native_stdout
from factory.backends.physics.bodies import create_object, create_surface, set_object_pose
from factory.geometry.camera import gl_projection, gl_view, linearize_depth, to_gl_list
from factory.geometry.labels import label_object
from factory.geometry.noise import jitter_color, noisy_depth
from factory.geometry.sampling import STAGE_RENDER, STAGE_TEXTURE_POOL, STAGE_TEXTURES, Light, rng_for, sample_light
from factory.geometry.surface import SurfaceSpec, surface_boxes
from factory.geometry.textures import background_fill, procedural_texture
from factory.scene.cameras import scene_camera_poses
from factory.scene.meshes import cache_dir, extreme_vertices, label_raster_mesh, prepare_asset, render_visual_obj
from factory.scene.spec import SceneConfig
from factory.scene.state import PlacedObject, ViewRender

log = logging.getLogger(__name__)

_EGL_OPEN: set[int] = set()  # the process's open EGL Renderer (its id): at most one




PARKED = [0.0, 0.0, -1000.0]  # far outside every view frustum


def _write_textured_boxes(folder: Path, texture: np.ndarray, spec: SurfaceSpec) -> None:
    """One OBJ per surface box (centred, in the box frame) with UVs over each face and a
    material that maps the texture; written to a temporary folder, then moved in place."""
    tmp = folder.with_name(f".{folder.name}-{os.getpid()}")
    tmp.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(tmp / "texture.png"), texture[..., ::-1])
    (tmp / "surface.mtl").write_text("newmtl surface\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd texture.png\n")
    signs = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    for i, box in enumerate(surface_boxes(spec)):
        h = np.array(box.half_extents)
        lines, vt, faces = ["mtllib surface.mtl", "usemtl surface"], [], []
        n = 0
        for axis in range(3):
            u, w = [a for a in range(3) if a != axis]
            for side in (-1, 1):
                for su, sw in signs:
                    p = np.zeros(3)
                    p[axis], p[u], p[w] = side * h[axis], su * h[u], sw * h[w]
                    lines.append(f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}")
                    vt.append(f"vt {(su + 1) / 2:.3f} {(sw + 1) / 2:.3f}")
                a, b, c, d = n + 1, n + 2, n + 3, n + 4
                faces += [f"f {a}/{a} {b}/{b} {c}/{c}", f"f {a}/{a} {c}/{c} {d}/{d}"]
                faces += [f"f {a}/{a} {c}/{c} {b}/{b}", f"f {a}/{a} {d}/{d} {c}/{c}"]  # both windings
                n += 4
        (tmp / f"box-{i:02d}.obj").write_text("\n".join(lines + vt + faces) + "\n")
    (tmp / "surface.obj").write_text("# complete\n")  # written last: its presence means complete
    try:
        os.replace(tmp, folder)
    except OSError:  # another process made it first: same content
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


def surface_texture_index(cfg: SceneConfig, scene_index: int) -> int:
    """Which texture of the run's pool a scene's surface wears (with `render.textures`)."""
    return int(rng_for(cfg.seed, STAGE_TEXTURES, scene_index).integers(cfg.render.texture_pool))


def textured_surface_meshes(spec: SurfaceSpec, k: int, texture: np.ndarray) -> list[str]:
    """The OBJ files (one per surface box, in the box's frame) that draw the surface with
    texture k of the pool (tiled 3-6 times), written once to the cache."""
    tiled = np.tile(texture, (3 + k % 4, 3 + k % 4, 1))
    name = hashlib.sha256(tiled.tobytes() + repr(spec).encode()).hexdigest()[:24]
    folder = cache_dir() / "textures" / name
    if not (folder / "surface.obj").is_file():
        _write_textured_boxes(folder, tiled, spec)
    return [str(p) for p in sorted(folder.glob("box-*.obj"))]


class Renderer:
    """One pybullet client kept for many scenes: loading the EGL plugin costs about a second,
    so it is loaded once. Bodies are pooled per asset and moved between scenes rather than
    re-created: the EGL plugin never frees the graphics of removed bodies (memory would grow
    by megabytes per scene) and re-parsing meshes per scene is slow. One EGL renderer to a
    process: the plugin's GL programs are shared by a process's EGL clients and freed when any
    of them closes, leaving the others drawing nothing: a second one while one is open is
    refused (one after another is fine)."""

    def __init__(self, backend: str = "auto") -> None:
        if backend not in ("auto", "egl", "tiny"):
            raise ValueError(f"pybullet renders with auto, egl or tiny, not {backend!r} (cycles: backends/render/cycles.py)")
        if backend in ("auto", "egl") and _EGL_OPEN:
            raise RuntimeError(f"Renderer({backend!r}): this process already holds an open EGL renderer, and a second one "
                               "would leave its frames without their bodies; share that one (handlers.render.renderer_for), "
                               "close it first, or ask for 'tiny'")
        self.client = pb.connect(pb.DIRECT)
        self.backend = "tiny"
        self._plugin = -1
        self._pool: dict[tuple[str, str], list[int]] = {}  # (asset digest, OBJ drawn) -> bodies
        self._surfaces: dict[str, list[tuple[int, list[float], list[float]]]] = {}  # spec -> (body, pos, quat)
        self._textures: dict[tuple[int, int], np.ndarray] = {}  # (seed, k) -> RGB
        if backend in ("auto", "egl"):
            self._plugin = self._load_egl()
            if self._plugin >= 0:
                self.backend = "egl"
                _EGL_OPEN.add(id(self))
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
        with quiet_native():  # its device choice (stderr) and GL strings (stdout)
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

    def _place_surface(self, spec: SurfaceSpec | None, visual_meshes: list[str] | None = None, key: str | None = None) -> None:
        """The surface (its bodies made once per key) in place, every other surface parked."""
        if spec is not None:
            key = key or repr(spec)
            if key not in self._surfaces:
                created = []
                for b in create_surface(spec, self.client, visual_meshes=visual_meshes):
                    pos, quat = pb.getBasePositionAndOrientation(b, physicsClientId=self.client)
                    created.append((b, list(pos), list(quat)))
                self._surfaces[key] = created
        for k, boxes in self._surfaces.items():
            for b, pos, quat in boxes:
                pb.resetBasePositionAndOrientation(b, pos if k == key else PARKED, quat, physicsClientId=self.client)

    def texture(self, seed: int, k: int) -> np.ndarray:
        """Texture k of a run's pool (RGB, made from (seed, k); kept for backgrounds)."""
        if (seed, k) not in self._textures:
            self._textures[(seed, k)] = procedural_texture(rng_for(seed, STAGE_TEXTURE_POOL, k))
        return self._textures[(seed, k)]

    def _place_textured_surface(self, cfg: SceneConfig, k: int) -> None:
        """The surface drawn by OBJ meshes whose material is texture k (tiled 3-6 times), made
        once per texture. A texture given by changeVisualShape would be looked up by an index
        the EGL plugin numbers its own way (it depends on what was loaded before), so it is
        loaded as every object's texture is: through the mesh's material file."""
        key = f"{cfg.surface!r} textured {cfg.seed} {k}"
        meshes = None if key in self._surfaces else textured_surface_meshes(cfg.surface, k, self.texture(cfg.seed, k))
        self._place_surface(cfg.surface, meshes, key)

    @property
    def _renderer_flag(self) -> int:
        return pb.ER_BULLET_HARDWARE_OPENGL if self.backend == "egl" else pb.ER_TINY_RENDERER

    def close(self) -> None:
        _EGL_OPEN.discard(id(self))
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
        if with_surface and cfg.render.textures:
            self._place_textured_surface(cfg, surface_texture_index(cfg, scene_index))
        else:
            self._place_surface(cfg.surface if with_surface else None)
        bodies = []
        taken: dict[str, int] = {}
        for obj in objects:
            spec = cfg.spec(obj.asset)
            if spec is None:
                raise ValueError(f"the scene holds {obj.asset!r}, which the configuration does not list")
            asset = prepare_asset(spec)
            drawn = render_visual_obj(asset, cfg.render.render_mesh_tolerance_mm)
            pool = self._pool.setdefault((asset.digest, drawn), [])
            k = taken.get((asset.digest, drawn), 0)
            taken[(asset.digest, drawn)] = k + 1
            if k == len(pool):
                pool.append(create_object(asset, obj.T_world_obj, c, dynamic=False, visual_obj=drawn))
            set_object_pose(pool[k], asset, obj.T_world_obj, c)
            bodies.append((obj, asset, pool[k]))
        for key, pool in self._pool.items():  # park what this scene does not use
            for body in pool[taken.get(key, 0):]:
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
            rgb = cv2.cvtColor(np.asarray(rgba, np.uint8).reshape(intr.height, intr.width, 4), cv2.COLOR_RGBA2RGB)
            depth_m = linearize_depth(np.asarray(zbuf, np.float64).reshape(intr.height, intr.width), intr.near, intr.far)
            seg = np.asarray(seg, np.int64).reshape(intr.height, intr.width)
            depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
            if cfg.render.textures and with_surface:  # nothing hit: a textured far background
                trng = rng_for(cfg.seed, STAGE_TEXTURES, scene_index, v)
                tex_rgb = self.texture(cfg.seed, int(trng.integers(cfg.render.texture_pool)))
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
                    raster_mesh=label_raster_mesh(asset, cfg.render.label_mesh_tolerance_mm),
                    extremes=extreme_vertices(asset),
                ))
            if cfg.render.depth_noise:
                depth_mm = noisy_depth(depth_mm, rng)
            if cfg.render.color_jitter:
                rgb = jitter_color(rgb, rng)
            views.append(ViewRender(v, rgb, depth_mm, mask, tuple(labels), light, T_world_cam, self.backend,
                                    seg=seg, bodies=tuple(b for _, _, b in bodies)))
        return views
