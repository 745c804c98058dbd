"""The COCO export of a tiny run (one view: a tile half out of frame, one inside it, and an
imported-style label with neither pose nor truncation) loads in pycocotools and carries what COCO
users look for: supercategories, file names relative to images/, each image's camera, and per
annotation the 6D pose (camera frame, metres), the unclipped amodal box, visibility and truncation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_truncation import BODY, CUBE, H, K, W, cube_at, perfect_seg

from factory.experiments.export import export_coco
from factory.geometry.labels import label_object
from factory.store.channels import view_topics
from factory.store.layout import scene_log_time_ns
from factory.store.messages import encode_png, label_to_proto
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

T_WORLD_CAM = np.eye(4)
T_WORLD_CAM[:3, 3] = (0.1, -0.2, 0.3)  # any pose: the labels are in the camera frame


def _tiny_run(folder):  # type: ignore[no-untyped-def]
    mask = np.zeros((H, W), np.uint16)
    labels = pbm.ViewLabels(scene_index=0, view_index=0, width=W, height=H, K=K.reshape(-1).tolist(),
                            T_world_cam=T_WORLD_CAM.reshape(-1).tolist(), renderer="tiny", source="synthetic")
    made = []
    for iid, (u, name) in enumerate(((W, "tile"), (W / 3, "block")), start=1):
        T_cam_obj = cube_at(u)
        seg = perfect_seg(T_cam_obj)
        mask[seg == BODY] = iid
        lab = label_object(instance_id=iid, class_name=name, class_id=iid, vertices=CUBE.vertices, faces=CUBE.faces,
                           T_world_obj=T_WORLD_CAM @ T_cam_obj, T_world_cam=T_WORLD_CAM, K=K, width=W, height=H, near=0.05,
                           seg=seg, body=BODY, min_visible_fraction=0.1, min_visible_px=10)
        labels.objects.append(label_to_proto(lab))
        made.append((lab, T_cam_obj))
    mask[100:110, 10:30] = 3  # an imported segment: no pose, no amodal extent
    o = labels.objects.add(instance_id=3, class_name="book", class_id=3, px_count_visib=200, in_view=True)
    o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2 = 10.0, 100.0, 30.0, 110.0
    view = pbm.ViewImages(view_index=0, rgb_png=encode_png(np.full((H, W, 3), 90, np.uint8)),
                          depth_mm=np.zeros((H, W), "<u2").tobytes(), mask=mask.astype("<u2").tobytes(), labels=labels)
    w = ShardWriter(folder, metadata={"physim.run": {"run": "tiny", "class_names": json.dumps(["tile", "block"])}})
    for topic, msg in view_topics(view, scene_log_time_ns(0)):
        w.write(topic, msg, scene_log_time_ns(0))
    w.commit()
    w.finish()
    return made


def test_the_export_loads_in_pycocotools_with_the_extra_fields(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from pycocotools.coco import COCO

    (tile, T_tile), (block, T_block) = _tiny_run(tmp_path / "run")
    res = export_coco(tmp_path / "run", tmp_path / "coco")
    coco = COCO(res["path"])
    cats = coco.loadCats(coco.getCatIds())
    assert [(c["name"], c["supercategory"]) for c in cats] == [("tile", "object"), ("block", "object"), ("book", "object")]
    (img,) = coco.loadImgs(coco.getImgIds())
    assert img["file_name"] == "scene000000_view00.png" and (tmp_path / "coco" / "images" / img["file_name"]).is_file()
    cam = img["camera"]
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"]) == (K[0, 0], K[1, 1], K[0, 2], K[1, 2], W, H)
    np.testing.assert_array_equal(cam["K"], K)
    np.testing.assert_array_equal(cam["T_world_cam"], T_WORLD_CAM)

    anns = {coco.loadCats(a["category_id"])[0]["name"]: a for a in coco.loadAnns(coco.getAnnIds(imgIds=img["id"]))}
    assert set(anns) == {"tile", "block", "book"}
    for name, lab, T in (("tile", tile, T_tile), ("block", block, T_block)):
        a = anns[name]
        np.testing.assert_allclose(a["pose"]["R_cam_obj"], T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(a["pose"]["t_cam_obj_m"], T[:3, 3], atol=1e-12)  # metres, camera frame
        x1, y1, x2, y2 = lab.amodal_box_unclipped
        np.testing.assert_allclose(a["bbox_obj"], [x1, y1, x2 - x1, y2 - y1])
        assert a["truncation"] == lab.truncation and a["visib_fract"] == lab.visib_fract
        assert a["visib_fract_full"] == lab.visib_fract_full and a["px_count_full"] == lab.px_count_full
        vx1, vy1, vx2, vy2 = lab.visible_box
        assert a["bbox"] == [vx1, vy1, vx2 - vx1, vy2 - vy1]  # COCO's box stays the visible one
        assert coco.annToMask(a).sum() == a["area"] == lab.px_count_visib
    assert anns["tile"]["truncation"] == pytest.approx(0.5, abs=0.03) and anns["tile"]["bbox_obj"][0] + anns["tile"]["bbox_obj"][2] > W
    assert anns["block"]["truncation"] == 0.0
    book = anns["book"]
    assert book["pose"] is None and book["bbox_obj"] is None and book["truncation"] is None and book["visib_fract_full"] is None
    assert book["bbox"] == [10.0, 100.0, 20.0, 10.0] and coco.annToMask(book).sum() == 200
