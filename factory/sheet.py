"""Contact sheets: every view of a scene with boxes and class names drawn, as one PNG."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
           (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)]


@dataclass(frozen=True)
class DrawBox:
    box: tuple[float, float, float, float]
    text: str
    color: tuple[int, int, int]
    dashed: bool = False


def color_for(class_id: int) -> tuple[int, int, int]:
    return PALETTE[(class_id - 1) % len(PALETTE)]


def draw_boxes(rgb: np.ndarray, boxes: list[DrawBox]) -> np.ndarray:
    img = np.ascontiguousarray(rgb.copy())
    for b in boxes:
        x1, y1, x2, y2 = (int(round(v)) for v in b.box)
        thickness = 1 if b.dashed else 2
        cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), b.color, thickness)
        if b.text:
            (tw, th), _ = cv2.getTextSize(b.text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
            ty = max(y1, th + 4)
            cv2.rectangle(img, (x1, ty - th - 4), (x1 + tw + 4, ty), b.color, -1)
            cv2.putText(img, b.text, (x1 + 2, ty - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def contact_sheet(images: list[np.ndarray], titles: list[str], columns: int = 4) -> np.ndarray:
    """Tile RGB images (all the same size) into a grid with a title bar on each."""
    if not images:
        raise ValueError("no images for the contact sheet")
    h, w = images[0].shape[:2]
    cols = min(columns, len(images))
    rows = (len(images) + cols - 1) // cols
    bar = 22
    sheet = np.full((rows * (h + bar), cols * w, 3), 255, np.uint8)
    for i, (img, title) in enumerate(zip(images, titles)):
        r, c = divmod(i, cols)
        y0, x0 = r * (h + bar), c * w
        sheet[y0 + bar:y0 + bar + h, x0:x0 + w] = cv2.resize(img, (w, h)) if img.shape[:2] != (h, w) else img
        cv2.putText(sheet, title, (x0 + 4, y0 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return sheet


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), rgb[..., ::-1]):
        raise OSError(f"could not write {path}")
    return path


def label_sheet(rgbs: list[np.ndarray], masks: list[np.ndarray], boxes: list[list[DrawBox]], titles: list[str],
                columns: int = 4) -> np.ndarray:
    """Views with their instance masks tinted (by instance id) and boxes drawn."""
    out = []
    for rgb, mask, bs in zip(rgbs, masks, boxes):
        img = rgb.astype(np.float32)
        for iid in np.unique(mask[mask > 0]):
            sel = mask == iid
            img[sel] = 0.55 * img[sel] + 0.45 * np.asarray(color_for(int(iid)), np.float32)
        out.append(draw_boxes(img.astype(np.uint8), bs))
    return contact_sheet(out, titles, columns)
