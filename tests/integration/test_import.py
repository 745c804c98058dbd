"""Real data import: the MCAP run holds exactly the source ground truth."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from factory.errors import ConfigError
from factory.experiments.importers import APC_2016, decode_apc_depth, import_apc, import_bop
from factory.geometry.camera import backproject_depth
from factory.geometry.transforms import transform_points
from factory.store.dataset import read_views, summarize
from factory.store.messages import decode_u16
from factory.store.reader import read_metadata


@pytest.fixture(scope="module")
def lmo_run(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("lmo") / "lmo-real"
    import_bop(shared_data / "lmo" / "test" / "000002", out)
    return out


@pytest.fixture(scope="module")
def apc_run(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("apc") / "apc-real"
    import_apc(shared_data / "apc" / "shelf-scene-0000", out)
    return out


def test_bop_import_round_trip(shared_data, lmo_run):
    src = shared_data / "lmo" / "test" / "000002"
    gt = json.loads((src / "scene_gt.json").read_text())
    info = json.loads((src / "scene_gt_info.json").read_text())
    views = read_views(lmo_run)
    frames = sorted(gt, key=int)
    assert len(views) == len(frames) == 40
    for scene, f in enumerate(frames):
        lab = views[(scene, 0)].labels
        assert lab.source == "real" and len(lab.objects) == len(gt[f])
        for o, g, inf in zip(lab.objects, gt[f], info[f]):
            x, y, w, h = inf["bbox_visib"]
            if w > 0:
                assert (o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2) == (x, y, x + w, y + h)
            x, y, w, h = inf["bbox_obj"]
            if w > 0:
                assert (o.amodal_box.x1, o.amodal_box.y1, o.amodal_box.x2, o.amodal_box.y2) == (x, y, x + w, y + h)
                b = o.amodal_box_unclipped  # BOP's bbox_obj is the unclipped box; truncation unknown
                assert (b.x1, b.y1, b.x2, b.y2) == (x, y, x + w, y + h) and o.px_count_full == 0
            assert o.in_view == (w > 0)
            np.testing.assert_allclose(o.t_cam_obj_mm, g["cam_t_m2c"])
            np.testing.assert_allclose(o.R_cam_obj, g["cam_R_m2c"])
            assert o.visib_fract == pytest.approx(inf["visib_fract"])
    # the one real depth frame is carried, in millimetres
    depth_src = cv2.imread(str(src / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
    v0 = views[(0, 0)]
    assert np.array_equal(decode_u16(v0.depth_mm, 640, 480), depth_src)
    meta = read_metadata(lmo_run)["physim.run"]
    assert meta["source"] == "real" and json.loads(meta["class_names"])[0] == "ape"
    assert summarize(lmo_run)["images"] == 40


def test_apc_boxes_are_segmentation_bounds(shared_data, apc_run):
    src = shared_data / "apc" / "shelf-scene-0000"
    views = read_views(apc_run)
    assert len(views) == 15
    for (_scene, v), view in views.items():
        seg = cv2.imread(str(src / "segm" / f"frame-{v:06d}.segm.png"), cv2.IMREAD_UNCHANGED)
        mask = decode_u16(view.mask, 640, 480)
        for o in view.labels.objects:
            sel = seg == (APC_2016.index(o.class_name) + 1) * 6
            assert np.array_equal(mask == o.instance_id, sel)
            ys, xs = np.nonzero(sel)
            assert (o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert {o.class_name for o in views[(0, 0)].labels.objects} == {
        "creativity_chenille_stems", "i_am_a_bunny_book", "kleenex_tissue_box", "laugh_out_loud_joke_book"}


def test_apc_depth_agrees_across_views_in_world_frame(shared_data, apc_run):
    raw = cv2.imread(str(shared_data / "apc" / "shelf-scene-0000" / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    depth0 = decode_apc_depth(raw)
    assert np.median(depth0[depth0 > 0]) == pytest.approx(550, abs=10)  # the data README: 0.55 m
    views = read_views(apc_run)
    for name in ("kleenex_tissue_box",):  # a compact object seen whole; a flat book leaning at the side spreads ~5 cm
        centroids = []
        for (_, _v), view in sorted(views.items()):
            lab = view.labels
            obj = next(o for o in lab.objects if o.class_name == name)
            mask = cv2.erode((decode_u16(view.mask, 640, 480) == obj.instance_id).astype(np.uint8), np.ones((7, 7), np.uint8))
            depth_m = np.where(mask > 0, decode_u16(view.depth_mm, 640, 480), 0).astype(float) / 1000.0
            pts = backproject_depth(depth_m, np.asarray(lab.K).reshape(3, 3))
            if len(pts) < 200:
                continue
            centroids.append(np.median(transform_points(np.asarray(lab.T_world_cam).reshape(4, 4), pts), axis=0))
        c = np.asarray(centroids)
        assert len(c) >= 10
        spread = np.linalg.norm(c - np.median(c, axis=0), axis=1)
        assert spread.max() < 0.03, f"{name}: view centroids spread {spread.max() * 100:.1f} cm"


def test_malformed_folders_fail_clearly(shared_data, tmp_path):
    bop = tmp_path / "scene"
    shutil.copytree(shared_data / "lmo" / "test" / "000002", bop)
    (bop / "scene_gt_info.json").unlink()
    with pytest.raises(ConfigError, match="scene_gt_info.json"):
        import_bop(bop, tmp_path / "out1")
    apc = tmp_path / "apc"
    shutil.copytree(shared_data / "apc" / "shelf-scene-0000", apc)
    seg = cv2.imread(str(apc / "segm" / "frame-000003.segm.png"), cv2.IMREAD_UNCHANGED)
    seg[0, 0] = 7
    cv2.imwrite(str(apc / "segm" / "frame-000003.segm.png"), seg)
    with pytest.raises(ConfigError, match=r"frame-000003.segm.png: values: \[7\]"):
        import_apc(apc, tmp_path / "out2")
    assert not (tmp_path / "out1").exists() and not (tmp_path / "out2").exists()  # refused before anything is written


def test_imported_segmentation_labels_are_evaluation_targets(apc_run, lmo_run):
    """APC labels come from a segmentation (no amodal extent, so no visible fraction): the
    detection samples keep them; LM-O's partly hidden objects are filtered by visibility."""
    from factory.backends.detector.data import LocalRun, to_samples

    classes = ["creativity_chenille_stems", "kleenex_tissue_box", "laugh_out_loud_joke_book"]
    samples = to_samples(LocalRun(apc_run), classes)
    per_view = [len(s.boxes) for s in samples]
    assert len(samples) == 15 and sum(per_view) >= 35 and max(per_view) == 3
    lmo = LocalRun(lmo_run)
    kept = sum(len(s.boxes) for s in to_samples(lmo, lmo.class_names(), min_visib_fract=0.1, min_px=0))
    hidden = sum(1 for v in lmo.views() for o in v.labels.objects if o.visib_fract < 0.1)
    assert hidden > 0 and kept == sum(len(v.labels.objects) for v in lmo.views()) - hidden


def test_bop_import_of_the_first_frames_only(shared_data, lmo_run, tmp_path):
    """--frames N: the first N frames of the scene, exactly as the whole import has them."""
    src = shared_data / "lmo" / "test" / "000002"
    part = tmp_path / "first5"
    rep = import_bop(src, part, frames=5)
    whole = read_views(lmo_run)
    views = read_views(part)
    assert rep.views == len(views) == 5 and sorted(views) == sorted(whole)[:5]
    for key, v in views.items():
        assert v == whole[key]
    with pytest.raises(ConfigError, match="frames: must be at least 1, got 0"):
        import_bop(src, tmp_path / "none", frames=0)
    assert not (tmp_path / "none").exists()
