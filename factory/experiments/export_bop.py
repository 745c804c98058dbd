"""`factory export bop RUN OUT`: a run in the BOP format (bop.felk.cvut.cz, docs/bop_datasets_format.md),
what GDRNPP, CosyPose, FoundationPose fine-tuning and bop_toolkit read.

Written scene by scene (a scene of the run is a BOP scene, its views are the scene's images):

    OUT/classes.json                     {"<obj_id>": "<class name>"}: obj_id = the class's 1-based index in the run's class order
    OUT/camera.json                      the first view's intrinsics, image size and depth_scale
    OUT/models/obj_<obj_id:06d>.ply      the run's models, millimetres; models_info.json beside them
    OUT/<split>/<scene:06d>/scene_gt.json, scene_gt_info.json, scene_camera.json
    OUT/<split>/<scene:06d>/rgb/<view:06d>.png (.jpg where the run stored JPEG), depth/<view:06d>.png
    OUT/<split>/<scene:06d>/mask/<view:06d>_<gt:06d>.png        the model's silhouette in the image (occluded parts too)
    OUT/<split>/<scene:06d>/mask_visib/<view:06d>_<gt:06d>.png  its visible pixels (where the run has instance masks)

Depth PNGs are uint16 in millimetres (`depth_scale` 1.0: depth_mm = value * depth_scale), the
run's own depth unchanged. Poses (`cam_R_m2c` row-major, `cam_t_m2c` mm) and the camera pose
(`cam_R_w2c`, `cam_t_w2c` mm) are BOP's conventions. `bbox_obj` is the pixel box of the model's
whole projection (it may extend past the image), `bbox_visib` that of the visible mask, both
[x, y, w, h] in pixels; `visib_fract`, `px_count_all` and `px_count_visib` are the run's
labels (BOP's meaning), `px_count_valid` the silhouette's pixels with depth. Objects whose
labels carry no 6D pose (an APC import) are left out.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from factory.experiments.export import Progress, fresh_out, image_suffix, iter_views, refuse_non_empty, run_scenes
from factory.experiments.export_models import RunModel, models_info_entry, run_models, write_model_ply
from factory.geometry.labels import project_mesh, rasterize, unclipped_box
from factory.geometry.transforms import invert
from factory.store.messages import PNG_PARAMS, label_pose
from schemas import physim_pb2 as pbm

DEPTH_SCALE = 1.0  # depth PNG units per millimetre: the run's depth is stored in millimetres
NEAR_M = 0.01  # faces nearer the camera than this are left out of the silhouette masks
NO_BOX = [-1, -1, -1, -1]  # BOP's box of an object with no pixels


def pixel_box(x1: float, y1: float, x2: float, y2: float) -> list[int]:
    """[x, y, w, h] of the pixels a continuous box (COCO: pixel i covers [i, i + 1)) touches, as
    BOP's boxes count pixels."""
    x0, y0 = math.floor(x1), math.floor(y1)
    return [x0, y0, max(1, math.ceil(x2) - x0), max(1, math.ceil(y2) - y0)]


def _camera(lab: pbm.ViewLabels) -> dict[str, Any]:
    T_cam_world = invert(np.asarray(lab.T_world_cam, float).reshape(4, 4)) if len(lab.T_world_cam) == 16 else np.eye(4)
    return {"cam_K": [float(x) for x in lab.K], "cam_R_w2c": T_cam_world[:3, :3].reshape(-1).tolist(),
            "cam_t_w2c": (T_cam_world[:3, 3] * 1000.0).tolist(), "depth_scale": DEPTH_SCALE}


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image, PNG_PARAMS):
        raise OSError(f"{path}: could not be written")


def _object(o: pbm.ObjectLabel, obj_id: int, gt_id: int, im: int, mask: np.ndarray, depth: np.ndarray, K: np.ndarray,
            model: RunModel | None, scene_dir: Path, has_masks: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """One object's scene_gt and scene_gt_info entries, its masks written."""
    T = label_pose(o)
    assert T is not None
    gt = {"cam_R_m2c": [float(x) for x in o.R_cam_obj], "cam_t_m2c": [float(x) for x in o.t_cam_obj_mm], "obj_id": obj_id}
    h, w = mask.shape
    visible = mask == o.instance_id
    b = o.amodal_box_unclipped if o.HasField("amodal_box_unclipped") else o.amodal_box if o.HasField("amodal_box") else None
    box = (b.x1, b.y1, b.x2, b.y2) if b is not None else None
    if model is not None:
        front_uv, faces, uv = project_mesh(model.vertices_m, model.faces, T, K, NEAR_M)
        sil = rasterize(uv, faces, w, h)  # the posed model's silhouette, occluded parts included (BOP's mask/)
        if box is not None and not o.HasField("amodal_box_unclipped"):  # a label with the clipped box only: the model's whole projection
            box = unclipped_box(front_uv)
        _write_png(scene_dir / "mask" / f"{im:06d}_{gt_id:06d}.png", sil.astype(np.uint8) * 255)
        valid = int((sil & (depth > 0)).sum())
        valid = min(valid, int(o.px_count_all)) if o.px_count_all else valid  # (the labels' count is the renderer's)
    else:
        valid = int((visible & (depth > 0)).sum())
    if has_masks:
        _write_png(scene_dir / "mask_visib" / f"{im:06d}_{gt_id:06d}.png", visible.astype(np.uint8) * 255)
    vb = o.visible_box
    info = {"bbox_obj": pixel_box(*box) if box is not None and box[2] > box[0] else NO_BOX,
            "bbox_visib": pixel_box(vb.x1, vb.y1, vb.x2, vb.y2) if o.px_count_visib > 0 and vb.x2 > vb.x1 else NO_BOX,
            "px_count_all": int(o.px_count_all), "px_count_valid": valid, "px_count_visib": int(o.px_count_visib),
            "visib_fract": float(o.visib_fract)}
    return gt, info


def _scene(views: list[tuple[int, pbm.ViewImages]], obj_ids: dict[str, int], models: dict[str, RunModel],
           scene_dir: Path) -> tuple[int, int, int]:
    """One BOP scene folder; returns (images, objects written, labels left out for want of a pose)."""
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    scene_gt: dict[str, list[dict[str, Any]]] = {}
    scene_info: dict[str, list[dict[str, Any]]] = {}
    scene_camera: dict[str, dict[str, Any]] = {}
    n_obj = unposed = 0
    for im, v in views:
        lab = v.labels
        h, w = lab.height, lab.width
        (scene_dir / "rgb" / f"{im:06d}{image_suffix(v.rgb_png)}").write_bytes(v.rgb_png)
        depth = np.frombuffer(v.depth_mm, "<u2").reshape(h, w)
        _write_png(scene_dir / "depth" / f"{im:06d}.png", depth)
        mask = np.frombuffer(v.mask, "<u2").reshape(h, w)
        K = np.asarray(lab.K, float).reshape(3, 3)
        posed = [o for o in lab.objects if label_pose(o) is not None]
        unposed += len(lab.objects) - len(posed)
        # a run without instance masks (a BOP import) stores an empty mask: no mask_visib then
        has_masks = bool(mask.any()) or not any(o.px_count_visib > 0 for o in posed)
        scene_camera[str(im)] = _camera(lab)
        entries = [_object(o, obj_ids.get(o.class_name, o.class_id), k, im, mask, depth, K, models.get(o.class_name), scene_dir,
                           has_masks) for k, o in enumerate(posed)]
        scene_gt[str(im)] = [e[0] for e in entries]
        scene_info[str(im)] = [e[1] for e in entries]
        n_obj += len(entries)
    for name, table in (("scene_gt.json", scene_gt), ("scene_gt_info.json", scene_info), ("scene_camera.json", scene_camera)):
        (scene_dir / name).write_text(json.dumps(table))
    return len(views), n_obj, unposed


def _write_models(models: dict[str, RunModel], out: Path) -> None:
    folder = out / "models"
    folder.mkdir()
    info = {}
    for m in sorted(models.values(), key=lambda m: m.obj_id):
        write_model_ply(m, folder / f"obj_{m.obj_id:06d}.ply")
        info[str(m.obj_id)] = models_info_entry(m)
    (folder / "models_info.json").write_text(json.dumps(info, indent=1))


def export_bop(run: Path, out: Path, *, split: str = "train", progress: Progress | None = None) -> dict[str, Any]:
    """The run as a BOP dataset in `out` (a new or empty folder), one scene in memory at a time."""
    t0 = time.perf_counter()
    refuse_non_empty(out)  # before the run is read
    scenes, total, class_names = run_scenes(run)
    models, notes = run_models(run, class_names)  # (before anything is written: a changed mesh stops here)
    obj_ids = {n: i for i, n in enumerate(class_names, start=1)}
    done = n_obj = unposed = 0
    with fresh_out(out):
        (out / "classes.json").write_text(json.dumps({str(i): n for i, n in enumerate(class_names, start=1)}, indent=1))
        _write_models(models, out)
        models_s = time.perf_counter() - t0
        camera: dict[str, Any] | None = None
        for scene, views in iter_views(run, scenes):
            if camera is None and views:
                lab = views[0][1].labels
                K = np.asarray(lab.K, float).reshape(3, 3)
                camera = {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": DEPTH_SCALE, "fx": K[0, 0], "fy": K[1, 1],
                          "height": lab.height, "width": lab.width}
                (out / "camera.json").write_text(json.dumps(camera, indent=1))
            n_views, n, left_out = _scene(views, obj_ids, models, out / split / f"{scene:06d}")
            done += n_views
            n_obj += n
            unposed += left_out
            if progress is not None:
                progress(done, total)
    seconds = time.perf_counter() - t0
    return {"format": "bop", "out": str(out), "split": split, "scenes": len(scenes), "views": done, "objects": n_obj, "objects_without_pose": unposed,
            "models": len(models), "classes": class_names, "depth_scale": DEPTH_SCALE, "seconds": seconds, "models_seconds": models_s,
            "views_per_s": done / seconds if seconds > 0 else 0.0, "notes": notes}
