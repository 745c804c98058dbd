"""Registration on the real APC shelf scene (15 views, three modelled objects and an unmodelled
book), from ground-truth segmentation boxes: fused clouds, poses, projected labels."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from factory.experiments.importers import import_apc
from factory.geometry.labels import box_iou
from factory.geometry.registration import RegisterParams, params_from_json
from factory.scene.load import load_config
from factory.store.dataset import read_views
from factory.store.reader import read_metadata

MODELLED = ("creativity_chenille_stems", "kleenex_tissue_box", "laugh_out_loud_joke_book")


@pytest.fixture(scope="module")
def apc(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    from factory.handlers.capture import Models, gt_boxes, load_background

    run = tmp_path_factory.mktemp("apc") / "apc-real"
    import_apc(shared_data / "apc" / "shelf-scene-0000", run)
    cfg = load_config(ROOT / "examples" / "apc_shelf.toml")
    cfg = replace(cfg, objects=tuple(o for o in cfg.objects if o.class_name in MODELLED))
    views = [v for _, v in sorted(read_views(run).items())]
    T_bin = tuple(json.loads(read_metadata(run)["physim.run"]["T_world_bin"]))
    params = RegisterParams(background_cloud=str(shared_data / "apc" / "bins" / "binB.ply"), background_T_world=T_bin)
    models = Models(cfg, params.voxel_m)
    background = load_background(params.background_cloud, params.background_T_world)
    return cfg, views, params, models, background, gt_boxes(views, list(MODELLED))


def _label(apc, **over):  # type: ignore[no-untyped-def]
    from factory.handlers.capture import label_views

    cfg, views, params, models, background, boxes = apc
    return label_views(cfg, models, 0, views, over.pop("boxes", boxes), replace(params, **over), background)


def test_ground_truth_boxes_give_accepted_poses_whose_projections_match_the_segmentation(apc) -> None:  # type: ignore[no-untyped-def]
    results, out = _label(apc)
    assert {r.class_name: r.accepted for r in results} == dict.fromkeys(MODELLED, True), [(r.class_name, r.reason) for r in results]
    views = apc[1]
    auto = {v.view_index: {o.class_name: o for o in v.labels.objects} for v in out.views}
    pairs = hits = 0
    for v in views:
        for g in v.labels.objects:
            if g.class_name not in MODELLED or g.px_count_visib == 0:
                continue
            pairs += 1
            a = auto[v.view_index].get(g.class_name)
            if a is not None and a.px_count_visib:
                b = a.visible_box
                hits += box_iou((b.x1, b.y1, b.x2, b.y2), (g.visible_box.x1, g.visible_box.y1, g.visible_box.x2, g.visible_box.y2)) > 0.5
    assert pairs == 45
    assert hits >= 0.9 * pairs, f"{hits}/{pairs} projected visible boxes with IoU > 0.5"
    for v in out.views:  # the unmodelled book never gets a label; labels are auto, per capture view
        assert v.labels.source == "auto" and "i_am_a_bunny_book" not in {o.class_name for o in v.labels.objects}
        mask = np.frombuffer(v.mask, "<u2").reshape(480, 640)
        for o in v.labels.objects:
            assert o.px_count_visib == int((mask == o.instance_id).sum()) or o.low_visibility
    for r in results:  # the cloud stays inside the bin and its pose is a rigid transform
        assert len(r.cloud) >= 500
        R = r.T_world_obj[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert r.lcp >= 0.5 and r.depth_violation <= 0.25
    assert out.objects[0].cloud_xyz and len(out.objects[0].cloud_xyz) == 12 * out.objects[0].cloud_points


# before the segment check, seeds 0-3 accepted it from exact boxes (lcp ~0.6); of the points the
# views do not carve away, 80-93% lie inside its extent, highest from boxes at IoU 0.6 or exact
@pytest.mark.parametrize(("iou", "seed"), [(1.0, 0), (1.0, 1), (0.8, 1), (0.6, 1)])
def test_a_wrong_model_is_rejected_and_labels_nothing(apc, iou: float, seed: int) -> None:  # type: ignore[no-untyped-def]
    from factory.geometry.perturb import perturb_boxes
    from factory.handlers.capture import Models

    cfg, views, params, models, background, boxes = apc
    boxes = perturb_boxes(boxes, iou, seed, (views[0].labels.width, views[0].labels.height))
    wrong = Models.__new__(Models)  # the tissue box's cloud against the flat book's model
    wrong.models = {"kleenex_tissue_box": models.models["laugh_out_loud_joke_book"]}
    wrong.reg = {"kleenex_tissue_box": models.reg["laugh_out_loud_joke_book"]}
    wrong.casters = {"kleenex_tissue_box": models.casters["laugh_out_loud_joke_book"]}
    wrong.caps = {"kleenex_tissue_box": 1}
    from factory.handlers.capture import label_views

    results, out = label_views(cfg, wrong, 0, views, boxes, replace(params, seed=seed), background)
    (r,) = results
    assert not r.accepted and r.reason != "accepted"
    assert r.segment_inside < params.min_segment_inside, r.reason  # the box's top and sides lie outside the flat book
    assert r.segment_inside_carved < params.min_segment_inside_carved, r.reason
    assert all(not v.labels.objects for v in out.views)


def test_an_empty_cloud_is_rejected_without_a_pose(apc) -> None:  # type: ignore[no-untyped-def]
    boxes = {"kleenex_tissue_box": {0: [(0.0, 0.0, 3.0, 3.0)]}}  # a corner with nothing of the bin in it (the other objects: no box)
    results, out = _label(apc, boxes=boxes)
    r = next(r for r in results if r.class_name == "kleenex_tissue_box")
    assert not r.accepted and "cloud" in r.reason and r.T_world_obj is None
    o = next(o for o in out.objects if o.class_name == "kleenex_tissue_box")
    assert not o.accepted and not o.T_world_obj
    assert all("kleenex_tissue_box" not in {x.class_name for x in v.labels.objects} for v in out.views)


def test_register_params_are_validated_with_the_field_named() -> None:
    assert params_from_json('{"method": "fgr-icp"}').method == "fgr-icp"
    for bad, field in (('{"method": "icp"}', "method"), ('{"voxel_m": 0}', "voxel_m"), ('{"min_lcp": 2}', "min_lcp"), ('{"min_segment_inside": 2}', "min_segment_inside"), ('{"min_segment_inside_carved": -1}', "min_segment_inside_carved"),
                       ('{"crop": "x"}', "crop"), ('{"voxl_m": 1}', "voxl_m"), ('{"background_T_world": [1, 2]}', "background_T_world")):
        with pytest.raises(ValueError, match=field):
            params_from_json(bad)


def test_the_search_on_two_threads_gives_the_poses_and_labels_of_one(apc) -> None:  # type: ignore[no-untyped-def]
    # loose boxes (IoU 0.7 with the truth), so that every stage of the search has candidates to
    # split: the fits of the hypotheses and the climbs run on two threads, in any interleaving
    from factory.geometry.perturb import perturb_boxes
    from factory.handlers.capture import label_views

    cfg, views, params, models, background, boxes = apc
    lab = views[0].labels
    loose = perturb_boxes(boxes, 0.7, 0, (lab.width, lab.height))
    (one, out_one), (two, out_two) = (label_views(cfg, models, 0, views, loose, params, background, threads=n) for n in (1, 2))
    assert [r.accepted for r in one] == [True] * 3, [(r.class_name, r.reason) for r in one]
    for a, b in zip(one, two):
        assert a.class_name == b.class_name and a.reason == b.reason
        assert np.array_equal(a.T_world_obj, b.T_world_obj), a.class_name
        assert (a.surface_agreement, a.depth_violation, a.segment_points) == (b.surface_agreement, b.depth_violation, b.segment_points)
    assert [v.labels.SerializeToString() for v in out_one.views] == [v.labels.SerializeToString() for v in out_two.views]
    assert [v.mask for v in out_one.views] == [v.mask for v in out_two.views]
