"""The labelling fast paths give the labels of the whole-image reference: every object of the
example configurations, rendered by the real renderer, compared with a per-object silhouette
of the full model rasterised over the whole image (the implementation before the fast paths).
Amodal and visible boxes are equal; the visible fraction is equal where the full model is
rasterised and within 0.01 where a decimated model stands in for it (dense LM-O scans)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import ROOT

from factory.backends.physics.settle import settle
from factory.geometry.labels import OCCLUSION_ERODE_PX, amodal_box, mask_box, project_mesh
from factory.geometry.transforms import invert
from factory.scene.load import load_config
from factory.scene.meshes import prepare_asset


def _reference_rasterize(uv, faces, width, height):
    mask = np.zeros((height, width), np.uint8)
    if len(faces):
        tris = np.round(uv[faces] * 16).astype(np.int32)
        e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
        area2 = e1[:, 0].astype(np.int64) * e2[:, 1] - e1[:, 1].astype(np.int64) * e2[:, 0]
        front, back = tris[area2 > 0], tris[area2 < 0]
        cv2.fillPoly(mask, list(front if len(front) >= len(back) else back), 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def _reference_label(vertices, faces, T_world_obj, T_world_cam, K, width, height, near, seg, body):
    """Amodal box, visible box and visible fraction, the whole image at a time."""
    T_cam_obj = invert(T_world_cam) @ T_world_obj
    uv_front, ok_faces, uv_all = project_mesh(vertices, faces, T_cam_obj, K, near)
    box_a = amodal_box(uv_front, width, height)
    visible = seg == body
    n_vis = int(visible.sum())
    occluded = 0
    if box_a is not None and len(ok_faces):
        raster = _reference_rasterize(uv_all, ok_faces, width, height)
        kernel = np.ones((2 * OCCLUSION_ERODE_PX + 1,) * 2, np.uint8)
        core = cv2.erode(raster.astype(np.uint8), kernel).astype(bool)
        occluded = int((core & (seg >= 0) & ~visible).sum())
    total = n_vis + occluded
    return box_a, mask_box(visible), (n_vis / total if total else 0.0), total


CONFIGS = ["tabletop.toml", "lmo.toml"]


@pytest.mark.parametrize("name", CONFIGS)
def test_labels_equal_the_whole_image_reference(name, renderer, shared_data):
    from factory.scene.meshes import label_raster_mesh

    cfg = load_config(ROOT / "examples" / name)
    checked = decimated = 0
    worst = 0.0
    for scene_index in range(2):
        scene = settle(cfg, scene_index)
        views = renderer.render_scene(cfg, scene_index, scene.objects)
        for v in views:
            seg, bodies = v.seg, dict(zip((o.instance_id for o in scene.objects), v.bodies))
            assert seg is not None and len(bodies) == len(scene.objects) == len(v.labels)
            for lab, obj in zip(v.labels, scene.objects):
                asset = prepare_asset(cfg.spec(obj.asset))
                box_a, box_v, fract, total = _reference_label(
                    asset.vertices, asset.faces, obj.T_world_obj, v.T_world_cam, cfg.intrinsics.K,
                    cfg.intrinsics.width, cfg.intrinsics.height, cfg.intrinsics.near, seg, bodies[obj.instance_id])
                where = f"{name} scene {scene_index} view {v.view_index} object {obj.instance_id} ({obj.class_name})"
                assert lab.amodal_box == box_a, where
                assert lab.visible_box == box_v, where
                if label_raster_mesh(asset, cfg.render.label_mesh_tolerance_mm)[1] is asset.faces:
                    assert lab.px_count_all == total and lab.visib_fract == fract, where
                else:  # the decimated silhouette: within the bound
                    decimated += 1
                    worst = max(worst, abs(lab.visib_fract - fract))
                    assert abs(lab.visib_fract - fract) <= 0.01, (where, lab.visib_fract, fract)
                checked += 1
    assert checked >= 16
    if name == "lmo.toml":  # every LM-O scan is dense enough to be decimated
        assert decimated == checked, (decimated, checked)
    print(f"{name}: {checked} objects, {decimated} with a decimated silhouette, worst visible-fraction error {worst:.4f}")


def test_decimated_render_meshes_move_labels_by_at_most_a_pixel(renderer, shared_data):
    """LM-O's dense scans drawn by their decimations (`render_mesh_tolerance_mm`, 0.5 mm) against
    the full models, same scenes and cameras: every visible box within 1 px, every visible
    fraction within 0.01, amodal boxes equal (they come from the full model either way), and
    the models are drawn with at most a quarter of their faces."""
    from dataclasses import replace

    from factory.scene.meshes import render_visual_obj

    cfg = load_config(ROOT / "examples" / "lmo.toml")
    full = replace(cfg, render=replace(cfg.render, render_mesh_tolerance_mm=0.0))
    assert cfg.render.render_mesh_tolerance_mm == 0.5
    for spec in cfg.objects:
        asset = prepare_asset(spec)
        drawn = render_visual_obj(asset, 0.5)
        assert drawn != asset.visual_obj and render_visual_obj(asset, 0.0) == asset.visual_obj, spec.name
        import trimesh

        assert len(trimesh.load(drawn, force="mesh", process=False).faces) <= len(asset.faces) // 4, spec.name
    checked, worst_box, worst_fract = 0, 0.0, 0.0
    for scene_index in range(4):
        scene = settle(cfg, scene_index)
        fast = renderer.render_scene(cfg, scene_index, scene.objects)
        exact = renderer.render_scene(full, scene_index, scene.objects)
        for vf, ve in zip(fast, exact):
            for a, b in zip(vf.labels, ve.labels):
                where = f"scene {scene_index} view {vf.view_index} object {a.instance_id} ({a.class_name})"
                assert a.amodal_box == b.amodal_box, where
                assert (a.visible_box is None) == (b.visible_box is None), where
                if a.visible_box is not None:
                    d = float(np.abs(np.subtract(a.visible_box, b.visible_box)).max())
                    worst_box = max(worst_box, d)
                    assert d <= 1.0, (where, a.visible_box, b.visible_box)
                worst_fract = max(worst_fract, abs(a.visib_fract - b.visib_fract))
                assert abs(a.visib_fract - b.visib_fract) <= 0.01, (where, a.visib_fract, b.visib_fract)
                checked += 1
    assert checked >= 48
    print(f"decimated render meshes: {checked} objects, worst visible-box shift {worst_box:.0f} px, "
          f"worst visible-fraction change {worst_fract:.4f}")
