"""Readers of the export formats, written from the formats' own documentation rather than from
the exporters: BOP (bop_toolkit's docs/bop_datasets_format.md; json and cv2 only) and YOLO
(Ultralytics' dataset docs: images/<split>/X.png beside labels/<split>/X.txt, one `class cx cy w h`
line per object normalised by the image size, or `class x1 y1 ...` polygons; data.yaml with path,
train, val, names)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh


class LazyModels(dict):  # type: ignore[type-arg]
    """obj_id -> the model's vertices (mm), read from models/obj_<id>.ply when first asked for."""

    def __init__(self, folder: Path, ids: Any) -> None:
        super().__init__()
        self.folder, self.ids = folder, sorted(ids)

    def __missing__(self, obj_id: int) -> np.ndarray:
        v = np.asarray(trimesh.load(self.folder / f"obj_{obj_id:06d}.ply", process=False).vertices, float)
        self[obj_id] = v
        return v

    def __len__(self) -> int:
        return len(self.ids)

    def items(self) -> Any:  # type: ignore[override]
        return ((i, self[i]) for i in self.ids)


def read_bop(root: Path, split: str) -> dict[str, Any]:
    """{"models": {obj_id: vertices mm}, "models_info", "scenes": {scene_id: {im_id: {...}}}}."""
    models_info = {int(k): v for k, v in json.loads((root / "models" / "models_info.json").read_text()).items()}
    models = LazyModels(root / "models", models_info)
    scenes: dict[int, dict[int, dict[str, Any]]] = {}
    for d in sorted((root / split).iterdir()):
        gt = json.loads((d / "scene_gt.json").read_text())
        info = json.loads((d / "scene_gt_info.json").read_text())
        cams = json.loads((d / "scene_camera.json").read_text())
        images = {}
        for im in sorted(gt, key=int):
            cam = cams[im]
            depth = cv2.imread(str(d / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED).astype(float) * cam["depth_scale"]
            objs = []
            for k, (g, inf) in enumerate(zip(gt[im], info[im], strict=True)):
                m = d / "mask" / f"{int(im):06d}_{k:06d}.png"
                mv = d / "mask_visib" / f"{int(im):06d}_{k:06d}.png"
                objs.append({"obj_id": g["obj_id"], "R": np.asarray(g["cam_R_m2c"], float).reshape(3, 3),
                             "t_mm": np.asarray(g["cam_t_m2c"], float), **inf,
                             "mask": cv2.imread(str(m), cv2.IMREAD_GRAYSCALE) > 0 if m.is_file() else None,
                             "mask_visib": cv2.imread(str(mv), cv2.IMREAD_GRAYSCALE) > 0 if mv.is_file() else None})
            images[int(im)] = {"K": np.asarray(cam["cam_K"], float).reshape(3, 3), "depth_mm": depth, "objects": objs,
                               "R_w2c": np.asarray(cam["cam_R_w2c"], float).reshape(3, 3), "t_w2c_mm": np.asarray(cam["cam_t_w2c"], float),
                               "rgb": cv2.imread(str(d / "rgb" / f"{int(im):06d}.png"), cv2.IMREAD_COLOR)[..., ::-1]}
        scenes[int(d.name)] = images
    return {"models": models, "models_info": models_info, "scenes": scenes,
            "classes": {int(k): v for k, v in json.loads((root / "classes.json").read_text()).items()}}


def projected_box(vertices_mm: np.ndarray, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[x, y, w, h] of the projected model points (OpenCV pixel centres at integers), pixels."""
    p = (K @ (vertices_mm @ R.T + t_mm).T).T
    uv = p[:, :2] / p[:, 2:]
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]])


def _scalar(text: str) -> Any:
    text = text.split(" #", 1)[0].strip()
    if text.startswith(('"', "'")):
        return json.loads(text) if text[0] == '"' else text[1:-1]
    return int(text) if text.lstrip("-").isdigit() else text


def read_data_yaml(path: Path) -> dict[str, Any]:
    """The block-style YAML of a data.yaml (PyYAML is not installed here): `key: value` lines
    and `names:` as an indented `index: name` map or a `- name` list."""
    data: dict[str, Any] = {}
    last = ""
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, _, value = line.strip().partition(":") if not line.lstrip().startswith("- ") else ("-", "", line.strip()[2:])
        if line.startswith((" ", "\t")):  # an entry of the last key's block
            block = data.setdefault(last, {})
            block[len(block) if key == "-" else int(key)] = _scalar(value)
        else:
            last = key
            if value.strip():
                data[key] = _scalar(value)
    return data


def read_yolo(root: Path) -> tuple[dict[str, Any], dict[str, tuple[np.ndarray, list[list[float]]]]]:
    """(data.yaml, {image stem: (image, label rows)}); a label file is found as Ultralytics does
    (img2label_paths: the image's path with /images/ replaced by /labels/, suffix .txt)."""
    data = read_data_yaml(root / "data.yaml")
    out = {}
    for img_path in sorted((Path(data["path"]) / data["train"]).iterdir()):
        label = Path(str(img_path).replace(f"{os.sep}images{os.sep}", f"{os.sep}labels{os.sep}")).with_suffix(".txt")
        rows = [[float(x) for x in line.split()] for line in label.read_text().splitlines() if line]
        out[img_path.stem] = (cv2.imread(str(img_path), cv2.IMREAD_COLOR), rows)
    return data, out


def yolo_box(cx: float, cy: float, bw: float, bh: float, width: int, height: int) -> tuple[float, float, float, float]:
    """(x1, y1, x2, y2) in pixels of a YOLO box normalised by the image's width and height."""
    return ((cx - bw / 2) * width, (cy - bh / 2) * height, (cx + bw / 2) * width, (cy + bh / 2) * height)


def largest_part(mask: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """The largest 8-connected part of a mask and its pixel box (x1, y1, x2, y2)."""
    _, parts, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = stats[k, :4]
    return parts == k, (int(x), int(y), int(x + w), int(y + h))
