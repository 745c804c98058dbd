"""Two instances of one class in a capture: a `reality` run of a pile that holds two mugs (two
objects of the configuration share the class) is labelled with one pose per mug, each scored and
accepted on its own, from the ground-truth boxes and from loose, shuffled detector-like boxes
that the views' consensus splits into instances."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from factory_helpers import reality_pile

from factory.geometry.labels import box_iou, match_boxes
from factory.geometry.perturb import perturb_boxes
from factory.geometry.registration import RegisterParams
from factory.scene.load import load_config
from factory.store.dataset import read_views
from factory.store.messages import label_pose

pytestmark = pytest.mark.slow

TWINS = """
[[objects]]
builtin = "mug"
[[objects]]
builtin = "mug"
name = "mug_2"
class_name = "mug"
[[objects]]
builtin = "duck"
"""


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return reality_pile(tmp_path_factory.mktemp("twins"), "twins", 3, TWINS, 3)


def _label(config: Path, run: Path, boxes_of: object) -> tuple[list, object, list, dict]:
    from factory.handlers.capture import Models, gt_boxes, label_views

    cfg = load_config(config)
    images = [v for _, v in sorted(read_views(run).items())]
    params = RegisterParams()
    models = Models(cfg, params.voxel_m)
    detections = None  # ground truth; a detector's boxes come with its detections, as in the register handler
    if callable(boxes_of):
        boxes, detections = boxes_of(images, gt_boxes(images, ["mug", "duck"]), models)
    else:
        boxes = gt_boxes(images, ["mug", "duck"])
    results, out = label_views(cfg, models, 0, images, boxes, params, detections=detections)
    truth = {}  # instance id -> world pose, from the capture's exact labels
    for v in images:
        T_wc = np.asarray(v.labels.T_world_cam).reshape(4, 4)
        for o in v.labels.objects:
            if o.class_name == "mug" and (T := label_pose(o)) is not None:
                truth[o.instance_id] = T_wc @ T
    return results, out, images, truth


def _check_twins(results: list, out: object, images: list, truth: dict) -> None:
    mugs = [r for r in results if r.class_name == "mug"]
    assert [r.instance for r in mugs] == [1, 2] and len(truth) == 2
    assert all(r.accepted for r in mugs), [(r.instance, r.reason) for r in mugs]
    assert [(o.class_name, o.instance) for o in out.objects if o.class_name == "mug"] == [("mug", 1), ("mug", 2)]
    # one pose per mug: each near its own mug (the mug's handle may be hidden: its centre, not its turn)
    centres = {k: T[:3, 3] for k, T in truth.items()}
    nearest = [min(centres, key=lambda k: np.linalg.norm(r.T_world_obj[:3, 3] - centres[k])) for r in mugs]
    assert sorted(nearest) == sorted(centres)
    for r, k in zip(mugs, nearest):
        assert np.linalg.norm(r.T_world_obj[:3, 3] - centres[k]) < 0.015
    # every view that shows a mug well labels it: its own auto box, one to one with the truth
    right = pairs = 0
    for v, lab in zip(images, out.views):
        gt = [("mug", (o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2)) for o in v.labels.objects
              if o.class_name == "mug" and o.px_count_visib >= 300]
        auto = [("mug", (o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2)) for o in lab.labels.objects
                if o.class_name == "mug" and o.px_count_visib > 0]
        pairs += len(gt)
        right += len(match_boxes(gt, auto, 0.5))
    assert pairs >= 6 and right == pairs


def test_two_mugs_from_ground_truth_boxes_get_a_pose_each(capture: tuple[Path, Path]) -> None:
    from factory.backends.register.consensus import instance_caps

    config, run = capture
    assert instance_caps(load_config(config)) == {"mug": 2, "duck": 1}
    views = read_views(run)
    assert all(sum(o.class_name == "mug" and o.px_count_visib > 0 for o in v.labels.objects) == 2 for v in views.values())
    results, out, images, truth = _label(config, run, None)
    _check_twins(results, out, images, truth)
    # as the label pipeline stores it: each mug its own cloud topic
    from factory.pipelines.label import accept_register
    from factory.queue.jobs import JobRow

    row = JobRow("register-0", "register", 0, 0, b"", "done", 1, "w", None)
    topics = [t for t, _ in accept_register(row, out, run, 0, [v.view_index for v in images], load_config(config).class_names).topics]
    assert {"/register/mug/cloud", "/register/mug/2/cloud", "/register/duck/cloud"} <= set(topics)
    assert topics.count("/register/objects") == 3


def test_two_mugs_from_loose_shuffled_boxes_split_by_the_views(capture: tuple[Path, Path]) -> None:
    """Detector-like boxes: loosened to IoU 0.8 with the truth, each view's two mug boxes in a
    random order with random scores; the consensus keys them mug and mug#2, each view's box of
    a key on the same mug, and both are labelled (as a detector's boxes, which are not split
    again)."""
    from factory.backends.register.consensus import consistent_boxes
    from factory.handlers.capture import to_view

    config, run = capture
    seen: dict[str, set[int]] = {}

    def loose(images: list, truth_boxes: dict, models: object) -> tuple[dict, list]:
        rng = np.random.default_rng(4)
        boxes = perturb_boxes(truth_boxes, 0.8, 4, (320, 240))
        cands = {c: {i: sorted(((float(rng.uniform(0.6, 0.95)), bs[k]) for k in rng.permutation(len(bs))), reverse=True)
                     for i, bs in per.items()} for c, per in boxes.items()}
        views = {v.view_index: to_view(v) for v in images}
        kept = consistent_boxes(cands, views, {c: models.reg[c].model.diameter_m for c in models.reg}, models.caps)
        assert sorted(kept) == ["duck", "mug", "mug#2"]
        for key in ("mug", "mug#2"):  # each key's boxes lie on one mug, the same one in every view
            for i, (b,) in kept[key].items():
                img = next(v for v in images if v.view_index == i)
                ids = [(box_iou(b, (o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2)), o.instance_id)
                       for o in img.labels.objects if o.class_name == "mug"]
                seen.setdefault(key, set()).add(max(ids)[1])
        return kept, [(i, c, b, sc) for c, per in sorted(cands.items()) for i, bs in sorted(per.items()) for sc, b in bs]

    _check_twins(*_label(config, run, loose))
    assert all(len(ids) == 1 for ids in seen.values()) and seen["mug"] != seen["mug#2"], seen
