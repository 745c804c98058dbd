"""`factory export bop` of a tiny synthetic run (2 scenes of 2 views at 160x120, real pybullet
piles and renders) and of an imported LM-O frame, read back by a BOP reader written from the
format's documentation, not from the exporter (format_readers.read_bop). The poses, cameras,
depth and masks are the run's, re-projecting the models gives `bbox_obj`, and `factory import
bop` of the export gives the run's labels back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import table_config
from format_readers import projected_box, read_bop
from run_in_process import write_rendered_run

from factory.cli import main
from factory.store import open_run

W, H = 160, 120
CAMERA = {"fx": 154.0, "fy": 154.0, "cx": 79.5, "cy": 59.5, "width": W, "height": H, "near": 0.05, "far": 3.0}


def make_synthetic_run(folder: Path, renderer: Any, scenes: int = 2) -> Path:
    """A run as the render workers store it, written here in-process (no queue)."""
    from factory.scene.load import parse_config

    cfg = parse_config(table_config(num_scenes=scenes, camera=CAMERA, scene={"objects": [3, 3], "min_visible_px": 10}))
    return write_rendered_run(folder, cfg, renderer)


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, renderer: Any) -> tuple[Path, Path, dict[str, Any]]:
    base = tmp_path_factory.mktemp("export-bop")
    run = make_synthetic_run(base / "run", renderer)
    out = base / "bop"
    assert main(["export", "bop", str(run), str(out)]) == 0
    return run, out, read_bop(out, "train")


def test_poses_cameras_depth_and_images_are_the_runs(exported) -> None:  # type: ignore[no-untyped-def]
    run, _, bop = exported
    r = open_run(run)
    assert bop["classes"] == {i + 1: n for i, n in enumerate(r.class_names)}
    n = 0
    for view in r:
        img = bop["scenes"][view.scene][view.view]
        np.testing.assert_array_equal(img["K"], view.K)
        T_cam_world = np.linalg.inv(view.T_world_cam)
        np.testing.assert_allclose(img["R_w2c"], T_cam_world[:3, :3], atol=1e-9)
        np.testing.assert_allclose(img["t_w2c_mm"], T_cam_world[:3, 3] * 1000.0, atol=1e-6)
        np.testing.assert_array_equal(img["depth_mm"], view.depth_mm)
        np.testing.assert_array_equal(img["rgb"], view.image)
        assert len(img["objects"]) == len(view.objects)
        for o, b in zip(view.objects, img["objects"], strict=True):
            assert bop["classes"][b["obj_id"]] == o.class_name
            np.testing.assert_allclose(b["R"], o.T_cam_obj[:3, :3], atol=1e-6)
            np.testing.assert_allclose(b["t_mm"] / 1000.0, o.T_cam_obj[:3, 3], atol=1e-6)
            assert b["visib_fract"] == o.visib_fract and b["px_count_visib"] == o.px_count_visib
            n += 1
    assert n >= 8


def test_reprojected_models_give_bbox_obj_and_the_masks_fit(exported) -> None:  # type: ignore[no-untyped-def]
    _, _, bop = exported
    checked = 0
    for images in bop["scenes"].values():
        for img in images.values():
            for o in img["objects"]:
                if o["bbox_obj"] == [-1, -1, -1, -1]:
                    continue
                box = projected_box(bop["models"][o["obj_id"]], o["R"], o["t_mm"], img["K"])
                np.testing.assert_allclose(o["bbox_obj"], box, atol=2.0)
                visib, full = o["mask_visib"], o["mask"]
                assert int(visib.sum()) == o["px_count_visib"]
                if o["px_count_visib"] > 0:
                    ys, xs = np.nonzero(visib)
                    x, y, w, h = o["bbox_visib"]
                    assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == (x, y, x + w, y + h)
                if o["visib_fract"] == 1.0 and o["px_count_visib"] > 50:  # unoccluded: the silhouette is the visible mask
                    ys, xs = np.nonzero(full)
                    x, y, w, h = o["bbox_obj"]
                    np.testing.assert_allclose((xs.min(), ys.min(), xs.max() + 1, ys.max() + 1),
                                               np.clip((x, y, x + w, y + h), 0, [W, H, W, H]), atol=2.0)
                    assert (visib & full).sum() >= 0.9 * visib.sum()
                    checked += 1
    assert checked >= 2


def test_models_info_is_the_models(exported) -> None:  # type: ignore[no-untyped-def]
    from scipy.spatial.distance import pdist

    _, _, bop = exported
    assert len(bop["models"]) == len(bop["classes"])
    for i, v in bop["models"].items():
        info = bop["models_info"][i]
        np.testing.assert_allclose([info["min_x"], info["min_y"], info["min_z"]], v.min(axis=0), atol=1e-3)
        np.testing.assert_allclose([info["size_x"], info["size_y"], info["size_z"]], np.ptp(v, axis=0), atol=1e-3)
        sample = v[:: max(1, len(v) // 1500)]
        assert pdist(sample).max() <= info["diameter"] + 1e-3
        assert 5.0 < info["diameter"] < 1000.0  # millimetres: built-in objects are 1 to 30 cm


def test_import_bop_of_the_export_gives_the_labels_back(exported, tmp_path) -> None:  # type: ignore[no-untyped-def]
    run, out, _ = exported
    r = open_run(run)
    for scene in r.scenes:
        views = r.scene(scene)
        back = tmp_path / f"reimported-{scene}"
        assert main(["import", "bop", str(out / "train" / f"{scene:06d}"), "--out", str(back)]) == 0
        re = open_run(back)
        assert len(re) == len(views)  # each BOP image is a scene of one view
        for view, again in zip(views, re, strict=True):
            np.testing.assert_array_equal(again.K, view.K)
            np.testing.assert_array_equal(again.depth_mm, view.depth_mm)
            for o, p, po, pp in zip(view.objects, again.objects, view.labels.objects, again.labels.objects, strict=True):
                assert p.class_name == o.class_name
                np.testing.assert_allclose(p.T_cam_obj, o.T_cam_obj, atol=1e-6)
                assert p.visib_fract == o.visib_fract and p.px_count_visib == o.px_count_visib
                assert pp.px_count_all == po.px_count_all
                if o.px_count_visib:
                    np.testing.assert_allclose(p.visible_box, o.visible_box, atol=1.0)
                if po.HasField("amodal_box_unclipped"):
                    u, v = pp.amodal_box_unclipped, po.amodal_box_unclipped
                    np.testing.assert_allclose((u.x1, u.y1, u.x2, u.y2), (v.x1, v.y1, v.x2, v.y2), atol=1.0)


def test_a_non_empty_out_is_refused_and_left_as_it_was(exported, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    run, _, _ = exported
    out = tmp_path / "taken"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["export", "bop", str(run), str(out)]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "not empty" in err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_the_summary_on_stdout(exported, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    run, _, _ = exported
    capsys.readouterr()
    assert main(["export", "bop", str(run), str(tmp_path / "again"), "--split", "val"]) == 0
    res = json.loads(capsys.readouterr().out)
    labels = sum(len(v.objects) for v in open_run(run))
    assert res["views"] == 4 and res["scenes"] == 2 and res["objects"] == labels and res["seconds"] > 0
    assert (tmp_path / "again" / "val" / "000001" / "scene_gt.json").is_file()


def test_an_imported_lmo_frame_exports_with_the_datasets_models(shared_data, tmp_path) -> None:  # type: ignore[no-untyped-def]
    src = shared_data / "lmo" / "test" / "000002"
    assert main(["import", "bop", str(src), "--out", str(tmp_path / "real"), "--frames", "1"]) == 0
    assert main(["export", "bop", str(tmp_path / "real"), str(tmp_path / "bop"), "--split", "test"]) == 0
    bop = read_bop(tmp_path / "bop", "test")
    gt = json.loads((src / "scene_gt.json").read_text())
    first = sorted(gt, key=int)[0]
    names = bop["classes"]
    (img,) = bop["scenes"][0].values()
    assert len(img["objects"]) == len(gt[first])
    lm = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}
    source_info = json.loads((shared_data / "lmo" / "models" / "models_info.json").read_text())
    reprojected: list[int] = []
    for g, o in zip(gt[first], img["objects"], strict=True):
        assert names[o["obj_id"]] == lm[g["obj_id"]]
        np.testing.assert_allclose(o["R"].reshape(-1), g["cam_R_m2c"], atol=1e-9)
        np.testing.assert_allclose(o["t_mm"], g["cam_t_m2c"], atol=1e-6)
        mine_ply = tmp_path / "bop" / "models" / f"obj_{o['obj_id']:06d}.ply"
        assert mine_ply.read_bytes() == (shared_data / "lmo" / "models" / f"obj_{g['obj_id']:06d}.ply").read_bytes()  # BOP's own
        mine, their_info = bop["models_info"][o["obj_id"]], source_info[str(g["obj_id"])]
        assert mine["diameter"] == pytest.approx(their_info["diameter"], abs=0.01)
        assert ("symmetries_discrete" in mine) == ("symmetries_discrete" in their_info)
        if o["bbox_obj"] != [-1, -1, -1, -1] and o["visib_fract"] > 0 and len(reprojected) < 2:  # (ASCII PLYs: two suffice)
            box = projected_box(bop["models"][o["obj_id"]], o["R"], o["t_mm"], img["K"])
            np.testing.assert_allclose(o["bbox_obj"], box, atol=2.5)
            reprojected.append(o["obj_id"])
    assert len(reprojected) == 2


def test_a_label_with_the_clipped_box_only_gets_bbox_obj_from_its_model(exported, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Auto labels made before they carried the whole projection: `bbox_obj` is the model's whole
    projection, past the image's edge, not the box cut there. The camera's centre is moved half an
    image to the left, so that the models cross the right edge."""
    from factory.experiments.export import iter_views, run_scenes
    from factory.experiments.export_bop import _object
    from factory.experiments.export_models import run_models

    run, _, _ = exported
    scenes, _, names = run_scenes(run)
    models, _ = run_models(run, names)
    for sub in ("mask", "mask_visib"):
        (tmp_path / sub).mkdir()
    past_the_edge = 0
    for _, views in iter_views(run, scenes):
        for im, v in views:
            lab = v.labels
            mask = np.frombuffer(v.mask, "<u2").reshape(lab.height, lab.width)
            depth = np.frombuffer(v.depth_mm, "<u2").reshape(lab.height, lab.width)
            K = np.asarray(lab.K, float).reshape(3, 3)
            K[0, 2] += lab.width / 2
            for k, o in enumerate(lab.objects):
                if not o.HasField("amodal_box"):
                    continue
                clipped = type(o)()
                clipped.CopyFrom(o)
                clipped.ClearField("amodal_box_unclipped")
                gt, info = _object(clipped, 1, k, im, mask, depth, K, models[o.class_name], tmp_path, True)
                want = projected_box(models[o.class_name].vertices_m * 1000.0, np.asarray(gt["cam_R_m2c"]).reshape(3, 3),
                                     np.asarray(gt["cam_t_m2c"]), K)
                np.testing.assert_allclose(info["bbox_obj"], want, atol=2.0)
                past_the_edge += want[0] + want[2] > lab.width
    assert past_the_edge >= 3
