"""Registration on the real LM-O frame (BOP test scene 000002, frame 3: the one with depth; one
view, 8 modelled objects with ground-truth 6D poses; camera = world), from ground-truth visible
boxes, with every method; and Table III from it.

The ape's visible box lies inside the driller's box with the driller 19 cm in front, so its box
cloud is driller: it must never be accepted. The eggbox's box holds an unannotated occluder, and
one view alone cannot corroborate the turned pose it allows: it must be refused too."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import ROOT

from factory.experiments.importers import import_bop
from factory.experiments.table3 import (
    DETECTOR,
    GROUND_TRUTH,
    bop_symmetries,
    captures_from_run,
    object_errors,
    run_table3,
    scene_poses,
)
from factory.geometry.labels import box_iou
from factory.geometry.registration import METHODS, RegisterParams, pose_success
from factory.geometry.transforms import make_transform
from factory.scene.load import load_config
from schemas import physim_pb2 as pbm

LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}
CROPS = ("none", "auto")
# every method with the default crop (the frame's table plane), the default method without it too;
# the default method labels all eight boxes, the others four (the ape in the driller's box among them)
LABELLINGS = [("auto", m) for m in METHODS] + [("none", "lcp-hypotheses")]
FEW = ("ape", "can", "duck", "glue")
# of 8, best method; measured 5 and 7 (lcp-hypotheses: with the table plane all but the ape in the driller's
# box; without it the one-view search also refuses the eggbox and accepts the glue 83 deg and 10 cm off)
MIN_SUCCESS = {"none": 5, "auto": 7}


@pytest.fixture(scope="module")
def lmo(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> dict[str, Any]:
    from factory.handlers.capture import Models, gt_boxes, label_views

    run = tmp_path_factory.mktemp("lmo") / "lmo-real"
    import_bop(shared_data / "lmo" / "test" / "000002", run)
    cfg = load_config(ROOT / "examples" / "lmo.toml")
    (cap,) = [c for c in captures_from_run(cfg, run) if np.frombuffer(c.views[0].depth_mm, "<u2").any()]
    models = Models(cfg, RegisterParams.voxel_m)
    boxes = gt_boxes(list(cap.views), cfg.class_names)
    few = {c: b for c, b in boxes.items() if c in FEW}
    results = {(crop, m): label_views(cfg, models, cap.scene_index, list(cap.views), boxes if m == "lcp-hypotheses" else few,
                                      RegisterParams(method=m, crop=crop))
               for crop, m in LABELLINGS}
    sym = bop_symmetries(shared_data / "lmo" / "models" / "models_info.json", LMO_NAMES)
    return {"run": run, "cfg": cfg, "capture": cap, "models": models, "boxes": boxes, "results": results, "symmetries": sym}


def _errors(lmo: dict[str, Any], r: Any) -> tuple[float, float]:
    return object_errors(r.T_world_obj, lmo["capture"].poses_world[r.class_name], lmo["symmetries"].get(r.class_name, ()))


def _successes(lmo: dict[str, Any], crop: str, method: str) -> list[str]:
    results, _ = lmo["results"][(crop, method)]
    return [r.class_name for r in results if r.accepted and pose_success(*_errors(lmo, r))]


def test_the_depth_frame_carries_eight_world_poses_in_metres(lmo: dict[str, Any]) -> None:
    cap = lmo["capture"]
    (view,) = cap.views
    assert sorted(cap.poses_world) == sorted(LMO_NAMES.values())
    for o in view.labels.objects:
        (T,) = cap.poses_world[o.class_name]
        np.testing.assert_allclose(T[:3, 3], np.asarray(o.t_cam_obj_mm) / 1000.0)  # camera = world
        assert 0.9 < T[2, 3] < 1.3
    assert lmo["models"].models["driller"].diameter_m < 0.4  # models scaled mm -> m


def test_world_poses_compose_the_camera_pose_and_take_the_best_seen_view() -> None:
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    T_world_obj = make_transform(R, np.array([0.1, -0.2, 0.05]))
    views = []
    for k, px in enumerate((50, 400)):  # two cameras see the object; the second sees more of it
        T_world_cam = make_transform(np.eye(3), np.array([0.3 * k, 0.0, 1.0]))
        T_cam_obj = np.linalg.inv(T_world_cam) @ T_world_obj
        lab = pbm.ViewLabels(view_index=k, T_world_cam=T_world_cam.reshape(-1).tolist())
        lab.objects.add(instance_id=1, class_name="duck", px_count_visib=px, R_cam_obj=T_cam_obj[:3, :3].reshape(-1).tolist(),
                        t_cam_obj_mm=(T_cam_obj[:3, 3] * 1000).tolist())
        lab.objects.add(instance_id=2, class_name="mug", px_count_visib=0)  # no pose, not seen: left out
        views.append(pbm.ViewImages(view_index=k, labels=lab))
    poses = scene_poses(views, ["duck", "mug"])
    assert list(poses) == ["duck"] and len(poses["duck"]) == 1
    np.testing.assert_allclose(poses["duck"][0], T_world_obj, atol=1e-9)


def test_errors_are_taken_modulo_the_bop_symmetries(lmo: dict[str, Any]) -> None:
    sym = lmo["symmetries"]
    assert sorted(sym) == ["eggbox", "glue"] and all(len(s) == 1 for s in sym.values())
    (T,) = lmo["capture"].poses_world["glue"]
    flipped = T @ sym["glue"][0]  # the glue turned 180 deg about its axis: the same shape
    assert object_errors(flipped, (T,))[0] > 170.0
    rot, trans = object_errors(flipped, (T,), sym["glue"])
    assert rot < 1e-4 and trans < 1e-9  # degrees: arccos near 1 resolves about 1e-6


def test_rotation_errors_hold_against_a_ground_truth_that_is_not_orthonormal() -> None:
    """LM-O's ground-truth rotations are not quite rotations (the driller's determinant is 1.003):
    an estimate 2 degrees off must read 2 degrees, not the 0 that arccos clips a trace above 3 to."""
    from scipy.spatial.transform import Rotation

    from factory.geometry.registration import pose_errors

    gt = make_transform(1.003 * np.eye(3), np.zeros(3))
    est = make_transform(Rotation.from_euler("z", 2.0, degrees=True).as_matrix(), np.array([0.0, 0.0, 0.004]))
    rot, trans = pose_errors(est, gt)
    assert abs(rot - 2.0) < 1e-6 and abs(trans - 0.004) < 1e-12


@pytest.mark.parametrize("crop", CROPS)
def test_ground_truth_boxes_give_correct_poses(lmo: dict[str, Any], crop: str) -> None:
    per_method = {m: _successes(lmo, crop, m) for c, m in LABELLINGS if c == crop}
    best = max(per_method.values(), key=len)
    assert len(best) >= MIN_SUCCESS[crop], per_method
    if crop == "auto":  # above the frame's table plane, the unoccluded can is found to within 5 deg and 1 cm
        results, _ = lmo["results"][(crop, "lcp-hypotheses")]
        can = next(r for r in results if r.class_name == "can")
        rot, trans = _errors(lmo, can)
        assert can.accepted and rot < 5.0 and trans < 0.01, (rot, trans)
        # the eggbox's box holds an unannotated occluder: the search's first draws find only a turned
        # pose there, which the one-view check refuses; the wider one-view search finds the right one
        eggbox = next(r for r in results if r.class_name == "eggbox")
        assert eggbox.accepted and pose_success(*_errors(lmo, eggbox)), (eggbox.reason, _errors(lmo, eggbox))


@pytest.mark.parametrize("crop", CROPS)
def test_every_accepted_pose_projects_onto_its_ground_truth_box(lmo: dict[str, Any], crop: str) -> None:
    (view,) = lmo["capture"].views
    gt = {o.class_name: (o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2) for o in view.labels.objects}
    for m in (m for c, m in LABELLINGS if c == crop):
        results, out = lmo["results"][(crop, m)]
        (labels,) = out.views
        auto = {o.class_name: o for o in labels.labels.objects}
        assert sorted(auto) == sorted(r.class_name for r in results if r.accepted)
        for c, o in auto.items():
            b = o.visible_box
            assert o.px_count_visib > 0 and box_iou((b.x1, b.y1, b.x2, b.y2), gt[c]) > 0.5, (m, c)
        ape = next(r for r in results if r.class_name == "ape")
        assert not ape.accepted and ape.reason != "accepted", (m, ape.reason)


def _swapped(models: Any, box_class: str, model_class: str) -> Any:
    from factory.handlers.capture import Models

    wrong = Models.__new__(Models)
    wrong.models = {box_class: models.models[model_class]}
    wrong.reg = {box_class: models.reg[model_class]}
    wrong.casters = {box_class: models.casters[model_class]}
    wrong.caps = {box_class: 1}
    return wrong


@pytest.mark.parametrize("box_class, model_class", [("ape", "driller"), ("duck", "driller"), ("cat", "eggbox")])
def test_a_wrong_model_is_rejected_with_a_reason(lmo: dict[str, Any], box_class: str, model_class: str) -> None:
    from factory.handlers.capture import label_views

    cap = lmo["capture"]
    wrong = _swapped(lmo["models"], box_class, model_class)
    for crop in CROPS:  # the default method (each registration searches for a few seconds)
        (r,), out = label_views(lmo["cfg"], wrong, cap.scene_index, list(cap.views), lmo["boxes"], RegisterParams(crop=crop))
        assert not r.accepted and r.reason and r.reason != "accepted", crop
        assert not out.views[0].labels.objects and not out.objects[0].accepted


def test_an_empty_cloud_is_rejected_without_a_pose(lmo: dict[str, Any]) -> None:
    from factory.handlers.capture import label_views

    cap = lmo["capture"]
    boxes = {"duck": {cap.views[0].view_index: [(0.0, 0.0, 3.0, 3.0)]}}  # nine pixels of the image corner; no other box
    results, out = label_views(lmo["cfg"], lmo["models"], cap.scene_index, list(cap.views), boxes, RegisterParams())
    r = next(r for r in results if r.class_name == "duck")
    assert not r.accepted and "cloud of" in r.reason and r.T_world_obj is None
    assert "duck" not in {o.class_name for o in out.views[0].labels.objects}


@pytest.mark.slow  # 12 registrations of the frame (~20 s)
def test_table3_has_one_row_per_source_and_method(lmo: dict[str, Any], tmp_path: Path) -> None:
    three = ("ape", "can", "duck")  # the frame's objects as far as Table III knows: a refusal and two poses
    cap = replace(lmo["capture"], poses_world={c: T for c, T in lmo["capture"].poses_world.items() if c in three})

    def shifted_boxes(cap: Any) -> dict[str, dict[int, list[tuple[float, float, float, float]]]]:
        """A stand-in detector: the ground-truth boxes 2 px to the right."""
        from factory.handlers.capture import gt_boxes

        return {c: {v: [(b[0] + 2, b[1], b[2] + 2, b[3]) for b in bs] for v, bs in per.items()}
                for c, per in gt_boxes(list(cap.views), list(cap.poses_world)).items()}

    params = RegisterParams(crop="none")
    methods = ("lcp-hypotheses",)
    told: list[str] = []
    res = run_table3([cap], methods, params, tmp_path, detector_boxes=shifted_boxes, symmetries=lmo["symmetries"], seeds=2,
                     progress=told.append)
    assert [m.split(":")[0] for m in told] == [f"{s}, lcp-hypotheses, seed {sd}" for s in (GROUND_TRUTH, DETECTOR) for sd in (0, 1)]
    assert [(r["source"], r["method"]) for r in res["rows"]] == [(s, m) for s in (GROUND_TRUTH, DETECTOR) for m in methods]
    assert all(r["objects"] == 6 and r["seeds"] == [0, 1] for r in res["rows"])  # three objects, once per seed
    for r in res["rows"]:  # each seed's success, and the row's the mean of theirs
        objs = [o for o in res["objects"] if o["source"] == r["source"] and o["method"] == r["method"]]
        by_seed = [sum(o["success"] for o in objs if o["seed"] == sd) / 3 for sd in (0, 1)]
        assert r["success_rate_by_seed"] == by_seed and r["success_rate"] == pytest.approx(sum(by_seed) / 2)
    with pytest.raises(ValueError, match="seeds 0 must be >= 1"):
        run_table3([cap], methods, params, tmp_path, seeds=0)
    written = json.loads((tmp_path / "table3.json").read_text())
    assert written["rows"] == json.loads(json.dumps(res["rows"]))
    md = (tmp_path / "table3.md").read_text().splitlines()
    assert sum(line.startswith(f"| {GROUND_TRUTH} |") or line.startswith(f"| {DETECTOR} |") for line in md) == 2
    assert md[0].endswith("| Success by seed |") and "2 seeds (0 to 1)" in "\n".join(md)
    # table3.png: a tile per (source, method), the first one the ground-truth boxes' poses tinted
    # green where right (red where wrong) inside the boxes used, a refused object's box left untinted
    import cv2

    from factory.store.messages import decode_rgb

    png = cv2.imread(str(tmp_path / "table3.png"))[..., ::-1].astype(int)
    (view,) = cap.views
    h, w = view.labels.height, view.labels.width
    assert png.shape[1] == 2 * w and png.shape[0] > h
    tile, raw = png[22:22 + h, :w], decode_rgb(view.rgb_png).astype(int)

    def tinted(img: np.ndarray, box: list[float], channel: int) -> int:
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        inner = img[y1 + 3:y2 - 3, x1 + 3:x2 - 3]  # inside the drawn outline
        others = [c for c in range(3) if c != channel]
        return int(((inner[..., channel] > inner[..., others[0]] + 40) & (inner[..., channel] > inner[..., others[1]] + 40)).sum())

    gt_objects = [o for o in res["objects"] if o["source"] == GROUND_TRUTH and o["seed"] == 0]  # the tiles show the first seed
    assert {o["class_name"] for o in gt_objects if o["success"]} >= {"can"}
    for o in gt_objects:
        box = o["boxes"]["0"][0]
        if o["accepted"]:
            channel = 1 if o["success"] else 0
            assert tinted(tile, box, channel) > tinted(raw, box, channel) + 200, o["class_name"]
        else:
            assert tinted(tile, box, 1) == tinted(raw, box, 1) and tinted(tile, box, 0) == tinted(raw, box, 0), o["class_name"]
    for m in methods:  # the ground-truth rows' first seed is the module's own registrations of those objects
        row = next(r for r in res["rows"] if r["source"] == GROUND_TRUTH and r["method"] == m)
        assert row["success_rate_by_seed"][0] == len([c for c in _successes(lmo, "none", m) if c in three]) / 3
        results, _ = lmo["results"][("none", m)]
        first = [o for o in res["objects"] if o["source"] == GROUND_TRUTH and o["method"] == m and o["seed"] == 0]
        assert sum(o["accepted"] for o in first) == sum(r.accepted for r in results if r.class_name in three)
