"""Exports of a run: a COCO detection dataset (images + visible boxes + RLE masks)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from factory.store.dataset import read_views
from factory.store.reader import read_metadata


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
        images.append({"id": image_id, "file_name": f"images/{file_name}", "width": lab.width, "height": lab.height,
                       "scene": scene, "view": view, "source": lab.source or "synthetic"})
        mask = np.frombuffer(v.mask, "<u2").reshape(lab.height, lab.width)
        for o in lab.objects:
            if o.px_count_visib == 0 or o.visib_fract < min_visib_fract:
                continue
            if o.class_name not in names:
                names.append(o.class_name)
            b = o.visible_box
            ann = {"id": len(annotations) + 1, "image_id": image_id, "category_id": names.index(o.class_name) + 1,
                   "bbox": [b.x1, b.y1, b.x2 - b.x1, b.y2 - b.y1], "area": float((b.x2 - b.x1) * (b.y2 - b.y1)),
                   "iscrowd": 0, "visib_fract": o.visib_fract}
            inst = mask == o.instance_id
            if inst.any():
                rle = mask_utils.encode(np.asfortranarray(inst.astype(np.uint8)))
                ann["segmentation"] = {"size": rle["size"], "counts": rle["counts"].decode("ascii")}
                ann["area"] = float(inst.sum())
            annotations.append(ann)
    doc = {"info": {"description": f"physim factory export of {run.name}"}, "images": images, "annotations": annotations,
           "categories": [{"id": i + 1, "name": n} for i, n in enumerate(names)]}
    (out / "annotations.json").write_text(json.dumps(doc))
    return {"images": len(images), "annotations": len(annotations), "categories": len(names), "path": str(out / "annotations.json")}
