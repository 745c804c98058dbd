"""Contact sheets: every view of a scene with boxes and class names drawn, as one PNG."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
           (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)]


DASH_PX, GAP_PX = 6, 4  # a dashed box: 6 pixels drawn, 4 left out, along each side
BOX_THICKNESS_PX = 2


@dataclass(frozen=True)
class DrawBox:
    box: tuple[float, float, float, float]
    text: str
    color: tuple[int, int, int]
    dashed: bool = False


@dataclass(frozen=True)
class LegendEntry:
    """What one box style means: a line sample in `color`, dashed or solid, then `text`."""
    text: str
    color: tuple[int, int, int]
    dashed: bool = False


def color_for(class_id: int) -> tuple[int, int, int]:
    return PALETTE[(class_id - 1) % len(PALETTE)]


def _dashed_line(img: np.ndarray, p: tuple[int, int], q: tuple[int, int], color: tuple[int, int, int], thickness: int) -> None:
    """A horizontal or vertical line from p to q (both included) in dashes of DASH_PX pixels,
    GAP_PX apart, each a band `thickness` pixels across (square ends: the gaps stay gaps)."""
    length = max(abs(q[0] - p[0]), abs(q[1] - p[1]))
    dx, dy = (q[0] > p[0]) - (q[0] < p[0]), (q[1] > p[1]) - (q[1] < p[1])
    across = -(thickness // 2)
    for start in range(0, length + 1, DASH_PX + GAP_PX):
        end = min(start + DASH_PX - 1, length)
        a = (p[0] + dx * start, p[1] + dy * start)
        b = (p[0] + dx * end, p[1] + dy * end)
        if dy == 0:  # horizontal: the band spans rows y + across ...
            lo, hi = (min(a[0], b[0]), a[1] + across), (max(a[0], b[0]), a[1] + across + thickness - 1)
        else:
            lo, hi = (a[0] + across, min(a[1], b[1])), (a[0] + across + thickness - 1, max(a[1], b[1]))
        cv2.rectangle(img, lo, hi, color, -1)


def draw_rectangle(img: np.ndarray, p: tuple[int, int], q: tuple[int, int], color: tuple[int, int, int], thickness: int,
                   dashed: bool = False) -> None:
    """A box outline from corner p to corner q (pixels, both included), solid or dashed."""
    if not dashed:
        cv2.rectangle(img, p, q, color, thickness)
        return
    (x1, y1), (x2, y2) = p, q
    for a, b in (((x1, y1), (x2, y1)), ((x2, y1), (x2, y2)), ((x2, y2), (x1, y2)), ((x1, y2), (x1, y1))):
        _dashed_line(img, a, b, color, thickness)


def draw_boxes(rgb: np.ndarray, boxes: list[DrawBox]) -> np.ndarray:
    img = np.ascontiguousarray(rgb.copy())
    for b in boxes:
        x1, y1, x2, y2 = (int(round(v)) for v in b.box)
        draw_rectangle(img, (x1, y1), (x2 - 1, y2 - 1), b.color, BOX_THICKNESS_PX, b.dashed)
        if b.text:
            (tw, th), _ = cv2.getTextSize(b.text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
            ty = max(y1, th + 4)
            cv2.rectangle(img, (x1, ty - th - 4), (x1 + tw + 4, ty), b.color, -1)
            cv2.putText(img, b.text, (x1 + 2, ty - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


LEGEND_ROW_PX = 22


def draw_legend(width: int, entries: list[LegendEntry]) -> np.ndarray:
    """A white bar `width` pixels wide, one row per entry: a line sample drawn as its boxes are,
    then what it means."""
    bar = np.full((LEGEND_ROW_PX * len(entries) + 6, width, 3), 255, np.uint8)
    sample_px = 3 * (DASH_PX + GAP_PX) + DASH_PX  # four dashes
    for i, e in enumerate(entries):
        y = 3 + i * LEGEND_ROW_PX + LEGEND_ROW_PX // 2
        if e.dashed:
            _dashed_line(bar, (8, y), (8 + sample_px - 1, y), e.color, BOX_THICKNESS_PX)
        else:
            cv2.line(bar, (8, y), (8 + sample_px - 1, y), e.color, BOX_THICKNESS_PX)
        cv2.putText(bar, e.text, (sample_px + 18, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


def contact_sheet(images: list[np.ndarray], titles: list[str], columns: int = 4,
                  legend: list[LegendEntry] | None = None) -> np.ndarray:
    """Tile RGB images (all the same size) into a grid with a title bar on each; `legend`: a
    bar below saying what each box style means."""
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
    if legend:
        sheet = np.vstack([sheet, draw_legend(sheet.shape[1], legend)])
    return sheet


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), rgb[..., ::-1]):
        raise OSError(f"could not write {path}")
    return path


def label_sheet(rgbs: list[np.ndarray], masks: list[np.ndarray], boxes: list[list[DrawBox]], titles: list[str],
                columns: int = 4, legend: list[LegendEntry] | None = None) -> np.ndarray:
    """Views with their instance masks tinted (by instance id) and boxes drawn."""
    out = []
    for rgb, mask, bs in zip(rgbs, masks, boxes):
        img = rgb.astype(np.float32)
        for iid in np.unique(mask[mask > 0]):
            sel = mask == iid
            img[sel] = 0.55 * img[sel] + 0.45 * np.asarray(color_for(int(iid)), np.float32)
        out.append(draw_boxes(img.astype(np.uint8), bs))
    return contact_sheet(out, titles, columns, legend)
