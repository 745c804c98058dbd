"""The `uniform` generator (the paper's baseline): objects rendered alone in uniformly random
poses, cut out and pasted at random places on renders of the empty surface. Not physically
realistic on purpose; occlusion comes from the pasting order. One job = one "scene" of as many
images as the rig has cameras, a pure function of (config, seed, index)."""

from __future__ import annotations

import cv2
import numpy as np

from factory.backends.render.renderer import Renderer
from factory.geometry.labels import mask_box
from factory.geometry.sampling import STAGE_UNIFORM, LightingRanges, rng_for, sample_light, sample_rotation, sample_shell_poses
from factory.geometry.transforms import pose_to_matrix
from factory.scene.cameras import scene_camera_poses
from factory.scene.spec import SceneConfig
from factory.scene.state import PlacedObject
from factory.store.messages import encode_png, light_to_proto
from schemas import physim_pb2 as pbm


def _crop_distance(cfg: SceneConfig, rng: np.random.Generator) -> float:
    """A distance drawn like the rig's cameras, so pasted objects have realistic sizes."""
    if cfg.shell is not None and len(cfg.shell.samples):
        return float(cfg.shell.samples[int(rng.integers(len(cfg.shell.samples)))][0])
    if cfg.shell is not None:
        return float(rng.uniform(*cfg.shell.radius_m))
    cams = np.asarray([T[:3, 3] for T in cfg.camera_poses()])
    return float(np.linalg.norm(cams - cfg.surface.T[:3, 3], axis=1)[int(rng.integers(len(cams)))])


def render_pasted(cfg: SceneConfig, index: int, renderer: Renderer) -> pbm.RenderOutput:
    rng = rng_for(cfg.seed, STAGE_UNIFORM, index)
    lights = LightingRanges(enabled=True)
    poses = scene_camera_poses(cfg, index)
    backgrounds = renderer.render_scene(cfg, index, (), [sample_light(rng, lights) for _ in poses], camera_poses=poses)
    n_crops = cfg.scene.objects_max
    crops: list[tuple[int, np.ndarray, np.ndarray]] = []  # (object index, rgb, mask)
    for _ in range(n_crops):
        k = int(rng.integers(len(cfg.objects)))
        obj = cfg.objects[k]
        T = pose_to_matrix(np.zeros(3), sample_rotation(rng))
        cam = sample_shell_poses(rng, 1, (_crop_distance(cfg, rng),) * 2, (-89.0, 89.0), (0.0, 360.0), np.zeros(3))
        placed = (PlacedObject(1, obj.name, obj.class_name, cfg.class_id(obj.class_name), T),)
        v = renderer.render_scene(cfg, index, placed, [sample_light(rng, lights)], camera_poses=cam, with_surface=False)[0]
        m = v.mask == 1
        box = mask_box(m)
        if box is None or m.sum() < 50:
            continue
        x1, y1, x2, y2 = map(int, box)
        crops.append((k, v.rgb[y1:y2, x1:x2].copy(), m[y1:y2, x1:x2].copy()))
    intr = cfg.intrinsics
    out = pbm.RenderOutput(scene_index=index)
    for vi, bg in enumerate(backgrounds):
        img = bg.rgb.copy()
        inst = np.zeros(img.shape[:2], np.uint16)
        pasted: list[tuple[int, int]] = []
        n = int(rng.integers(cfg.scene.objects_min, cfg.scene.objects_max + 1)) if crops else 0
        for _ in range(n):
            k, rgb, m = crops[int(rng.integers(len(crops)))]
            s = rng.uniform(0.8, 1.25)
            h, w = max(4, int(m.shape[0] * s)), max(4, int(m.shape[1] * s))
            if h >= img.shape[0] or w >= img.shape[1]:
                continue
            rgb_s = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR)
            m_s = cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
            if rng.random() < 0.5:
                rgb_s, m_s = rgb_s[:, ::-1], m_s[:, ::-1]
            y0, x0 = int(rng.integers(0, img.shape[0] - h)), int(rng.integers(0, img.shape[1] - w))
            img[y0:y0 + h, x0:x0 + w][m_s] = rgb_s[m_s]
            inst[y0:y0 + h, x0:x0 + w][m_s] = len(pasted) + 1  # later pastes occlude earlier ones
            pasted.append((k, int(m_s.sum())))
        labels = pbm.ViewLabels(scene_index=index, view_index=vi, width=intr.width, height=intr.height,
                                K=intr.K.reshape(-1).tolist(), T_world_cam=poses[vi].reshape(-1).tolist(),
                                renderer="paste", source="synthetic")
        labels.lighting.CopyFrom(light_to_proto(bg.light))
        for j, (k, total) in enumerate(pasted):
            sel = inst == j + 1
            spec = cfg.objects[k]
            n_vis = int(sel.sum())
            fract = n_vis / max(1, total)
            o = labels.objects.add(instance_id=j + 1, class_name=spec.class_name, class_id=cfg.class_id(spec.class_name),
                                   px_count_visib=n_vis, px_count_all=total, visib_fract=fract, in_view=True,
                                   low_visibility=fract < cfg.scene.min_visible_fraction,
                                   px_count_full=total, visib_fract_full=fract)  # pasted whole: never truncated
            b = mask_box(sel)
            if b is not None:
                o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2 = b
                o.amodal_box.CopyFrom(o.visible_box)
                o.amodal_box_unclipped.CopyFrom(o.visible_box)
        out.views.add(view_index=vi, rgb_png=encode_png(img), depth_mm=np.zeros(inst.shape, "<u2").tobytes(),
                      mask=inst.astype("<u2").tobytes(), labels=labels)
    return out
