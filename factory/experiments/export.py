"""Exports of a run: a COCO detection dataset (images + visible boxes + RLE masks), with what
the labels know beyond COCO as extra fields: each image's camera, each annotation's 6D pose,
unclipped amodal box (BOP's `bbox_obj`), visible fraction and truncation; and what the
streamed exports (BOP: `export_bop.py`, YOLO: `export_yolo.py`) share: an empty output folder,
the run read scene by scene."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from factory.errors import FactoryError
from factory.store.dataset import read_index, read_scenes, read_views
from factory.store.messages import label_pose
from factory.store.reader import read_metadata
from schemas import physim_pb2 as pbm

SUPERCATEGORY = "object"


def _xywh(b: pbm.Box2D) -> list[float]:
    return [b.x1, b.y1, b.x2 - b.x1, b.y2 - b.y1]


def _camera(lab: pbm.ViewLabels) -> dict[str, Any] | None:
    """The view's pinhole intrinsics (OpenCV, pixels) and camera pose (metres, T_world_cam)."""
    if len(lab.K) != 9:
        return None
    K = np.asarray(lab.K, float).reshape(3, 3)
    cam: dict[str, Any] = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]), "width": lab.width,
                           "height": lab.height, "K": K.tolist()}
    if len(lab.T_world_cam) == 16:
        cam["T_world_cam"] = np.asarray(lab.T_world_cam, float).reshape(4, 4).tolist()
    return cam


def _extra_fields(o: pbm.ObjectLabel) -> dict[str, Any]:
    """Beyond COCO: pose (camera frame, metres), amodal boxes, visibility and truncation; None
    where the label does not know (imported and auto labels record no truncation)."""
    T = label_pose(o)
    known = o.px_count_full > 0
    return {"visib_fract": o.visib_fract,
            "bbox_obj": _xywh(o.amodal_box_unclipped) if o.HasField("amodal_box_unclipped") else None,
            "truncation": o.truncation if known else None, "visib_fract_full": o.visib_fract_full if known else None,
            "px_count_visib": o.px_count_visib, "px_count_all": o.px_count_all, "px_count_full": o.px_count_full if known else None,
            "pose": None if T is None else {"R_cam_obj": T[:3, :3].tolist(), "t_cam_obj_m": T[:3, 3].tolist()}}


def export_coco(run: Path, out: Path, *, min_visib_fract: float = 0.0) -> dict[str, Any]:
    from pycocotools import mask as mask_utils

    views = read_views(run)
    if not views:
        raise ValueError(f"{run}: no rendered or imported views")
    meta = read_metadata(run).get("physim.run", {})
    names: list[str] = json.loads(meta["class_names"]) if "class_names" in meta else []
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    images, annotations = [], []
    for image_id, ((scene, view), v) in enumerate(sorted(views.items()), start=1):
        lab = v.labels
        file_name = f"scene{scene:06d}_view{view:02d}.png"
        (images_dir / file_name).write_bytes(v.rgb_png)
        images.append({"id": image_id, "file_name": file_name, "width": lab.width, "height": lab.height,  # in images/
                       "scene": scene, "view": view, "source": lab.source or "synthetic", "camera": _camera(lab)})
        mask = np.frombuffer(v.mask, "<u2").reshape(lab.height, lab.width)
        for o in lab.objects:
            if o.px_count_visib == 0 or o.visib_fract < min_visib_fract:
                continue
            if o.class_name not in names:
                names.append(o.class_name)
            b = o.visible_box
            ann = {"id": len(annotations) + 1, "image_id": image_id, "category_id": names.index(o.class_name) + 1,
                   "bbox": _xywh(b), "area": float((b.x2 - b.x1) * (b.y2 - b.y1)), "iscrowd": 0, **_extra_fields(o)}
            inst = mask == o.instance_id
            if inst.any():
                rle = mask_utils.encode(np.asfortranarray(inst.astype(np.uint8)))
                ann["segmentation"] = {"size": rle["size"], "counts": rle["counts"].decode("ascii")}
                ann["area"] = float(inst.sum())
            annotations.append(ann)
    doc = {"info": {"description": f"physim factory export of {run.name}"}, "images": images, "annotations": annotations,
           "categories": [{"id": i + 1, "name": n, "supercategory": SUPERCATEGORY} for i, n in enumerate(names)]}
    (out / "annotations.json").write_text(json.dumps(doc))
    return {"images": len(images), "annotations": len(annotations), "categories": len(names), "path": str(out / "annotations.json"),
            "images_dir": str(images_dir)}


Progress = Callable[[int, int], None]  # (views written, views in all)


def refuse_non_empty(out: Path) -> None:
    """Raise unless `out` is a new or an empty folder: an export never mixes with other files."""
    if out.exists():
        if not out.is_dir():
            raise FactoryError(f"{out}: not a folder; give a new or empty folder to export into")
        held = sorted(p.name for p in out.iterdir())
        if held:
            raise FactoryError(f"{out}: not empty ({len(held)} entries, e.g. {held[0]!r}); give a new or empty folder to export into")


@contextmanager
def fresh_out(out: Path) -> Iterator[Path]:
    """`out`, refused unless it is a new or empty folder (nothing is written then); what the
    export wrote is removed again when it fails half-way."""
    refuse_non_empty(out)
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield out
    except BaseException:
        if made:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for p in out.iterdir():
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        raise


def run_scenes(run: Path) -> tuple[list[int], int, list[str]]:
    """(the run's scenes with stored views, its views in all, its class names), from its index."""
    index = read_index(run)
    scenes = [int(s) for s in index["scenes"]]
    views = sum(len(v) for v in index["scenes"].values())
    if not views:
        raise FactoryError(f"{run}: no rendered or imported views to export")
    return scenes, views, list(index["class_names"])


def iter_views(run: Path, scenes: list[int]) -> Iterator[tuple[int, list[tuple[int, pbm.ViewImages]]]]:
    """(scene, its views by view index) one scene at a time: never the whole run in memory."""
    for scene, views in read_scenes(run, scenes):
        yield scene, [(v, msg) for (_, v), msg in sorted(views.items())]


def image_suffix(data: bytes) -> str:
    """.png or .jpg, by the stored image's own bytes (imported captures keep their files)."""
    return ".jpg" if data[:3] == b"\xff\xd8\xff" else ".png"
