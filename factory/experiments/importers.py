"""Real data into the same MCAP layout as synthetic runs (source = "real"), so train,
evaluate, inspect and show treat both alike.

- BOP scenes (rgb/, depth/ where present, scene_camera.json, scene_gt.json, scene_gt_info.json):
  every frame is a scene with one view; boxes, visibility and 6D poses from the ground truth.
- The APC Shelf&Tote layout (frame-*.color.png, bit-shifted depth, cam.info.txt, segm/): one
  scene, every frame a view; visible boxes and instance masks from the segmentation.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from factory.errors import ConfigError
from factory.geometry.labels import mask_box
from factory.scene.cameras import read_apc_cam_info
from factory.store.channels import view_topics
from factory.store.layout import scene_log_time_ns
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

LM_NAMES = {1: "ape", 2: "benchvise", 3: "bowl", 4: "camera", 5: "can", 6: "cat", 7: "cup", 8: "driller", 9: "duck",
            10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone"}

APC_2016 = [
    "barkely_hide_bones", "cherokee_easy_tee_shirt", "clorox_utility_brush", "cloud_b_plush_bear", "cool_shot_glue_sticks",
    "command_hooks", "crayola_24_ct", "creativity_chenille_stems", "dasani_water_bottle", "dove_beauty_bar",
    "dr_browns_bottle_brush", "easter_turtle_sippy_cup", "elmers_washable_no_run_school_glue", "expo_dry_erase_board_eraser",
    "fiskars_scissors_red", "fitness_gear_3lb_dumbbell", "folgers_classic_roast_coffee", "hanes_tube_socks",
    "i_am_a_bunny_book", "jane_eyre_dvd", "kleenex_paper_towels", "kleenex_tissue_box", "kyjen_squeakin_eggs_plush_puppies",
    "laugh_out_loud_joke_book", "oral_b_toothbrush_green", "oral_b_toothbrush_red", "peva_shower_curtain_liner",
    "platinum_pets_dog_bowl", "rawlings_baseball", "rolodex_jumbo_pencil_cup", "safety_first_outlet_plugs",
    "scotch_bubble_mailer", "scotch_duct_tape", "soft_white_lightbulb", "staples_index_cards", "ticonderoga_12_pencils",
    "up_glucose_bottle", "woods_extension_cord", "womens_knit_gloves",
]


@dataclass(frozen=True)
class ImportReport:
    folder: Path
    scenes: int
    views: int
    objects: int
    class_names: list[str]


def _json(path: Path) -> Any:
    if not path.is_file():
        raise ConfigError(str(path), "<file>", "missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(str(path), "<file>", f"not valid JSON: {exc}") from exc


def _read_png(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ConfigError(str(path), "<file>", "missing or not a readable image")
    return img


def _writer(folder: Path, source_kind: str, class_names: list[str], src: Path, extra: dict[str, str] | None = None) -> ShardWriter:
    run = folder.name
    if any(folder.glob("shard-*.mcap")):
        raise ConfigError(str(folder), "--out", "already holds a run; choose another folder")
    return ShardWriter(folder, metadata={
        "physim.run": {"run": run, "source": "real", "dataset": source_kind, "class_names": json.dumps(class_names),
                       "imported_from": str(src), **(extra or {})},
    })


@contextmanager
def _undone_on_error(out: Path) -> Iterator[None]:
    """A run folder this import makes is removed again when the import fails half-way (an
    unreadable image): an import writes all of its scenes or nothing."""
    made = not out.exists()
    try:
        yield
    except BaseException:
        if made:
            shutil.rmtree(out, ignore_errors=True)
        raise


def _need_files(paths: list[Path], what: str) -> None:
    """Every file an import reads, checked before anything is written; the first missing one named."""
    for p in paths:
        if not p.is_file():
            raise ConfigError(str(p), "<file>", f"missing ({what})")


def apc_bin_to_world(cam_info: Path) -> np.ndarray | None:
    """The `Bin-to-world transformation matrix` of an APC cam.info.txt (the frame of the
    pre-scanned empty-bin clouds), or None when the file has none."""
    lines = cam_info.read_text().splitlines()
    for i, line in enumerate(lines):
        if line.strip().lstrip("# ").lower().startswith("bin-to-world"):
            rows = [[float(x) for x in r.split()] for r in lines[i + 1:i + 5]]
            T = np.asarray(rows, float)
            if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
                raise ConfigError(str(cam_info), "bin-to-world", f"not a 4x4 rigid transform: {rows}")
            return T
    return None


def _view(labels: pbm.ViewLabels, rgb_png: bytes, depth_mm: np.ndarray | None, mask: np.ndarray | None) -> pbm.ViewImages:
    h, w = labels.height, labels.width
    depth = depth_mm if depth_mm is not None else np.zeros((h, w), np.uint16)
    m = mask if mask is not None else np.zeros((h, w), np.uint16)
    return pbm.ViewImages(view_index=labels.view_index, rgb_png=rgb_png, depth_mm=depth.astype("<u2").tobytes(),
                          mask=m.astype("<u2").tobytes(), labels=labels)


def _box(msg: pbm.Box2D, xywh: list[float]) -> bool:
    x, y, w, h = xywh
    if w <= 0 or h <= 0:
        return False
    msg.x1, msg.y1, msg.x2, msg.y2 = float(x), float(y), float(x + w), float(y + h)
    return True


def dataset_names(root: Path) -> dict[int, str] | None:
    """The class names of a BOP dataset's object ids where it says them: `classes.json` at its
    root ({"<obj_id>": "<name>"}, as `factory export bop` writes it); None where it has none."""
    path = root / "classes.json"
    if not path.is_file():
        return None
    table = _json(path)
    if not isinstance(table, dict) or not all(str(k).isdigit() and isinstance(v, str) for k, v in table.items()):
        raise ConfigError(str(path), "<file>", 'not a table of object ids to class names ({"1": "ape", ...})')
    return {int(k): v for k, v in table.items()}


def import_bop(scene_dir: Path, out: Path, *, names: dict[int, str] | None = None,
               min_visib_fract: float = 0.1, frames: int | None = None) -> ImportReport:
    """One BOP scene folder (e.g. lmo/test/000002) into the run folder `out`; `frames`: only the
    first that many frames (a quick trial of a long scene)."""
    scene_dir = Path(scene_dir)
    if frames is not None and frames < 1:
        raise ConfigError(str(scene_dir), "frames", f"must be at least 1, got {frames}")
    gt = _json(scene_dir / "scene_gt.json")
    info = _json(scene_dir / "scene_gt_info.json")
    cams = _json(scene_dir / "scene_camera.json")
    names = names or dataset_names(scene_dir.resolve().parent.parent) or LM_NAMES
    limit = frames
    frames = sorted(gt, key=int)[:limit]
    for f in frames:
        for where, table in (("scene_gt_info.json", info), ("scene_camera.json", cams)):
            if f not in table:
                raise ConfigError(str(scene_dir / where), f, "frame listed in scene_gt.json is missing here")
        if len(info[f]) != len(gt[f]):
            raise ConfigError(str(scene_dir / "scene_gt_info.json"), f, f"{len(info[f])} entries for {len(gt[f])} objects")
    obj_ids = sorted({int(o["obj_id"]) for f in frames for o in gt[f]})
    class_names = [names.get(i, f"obj_{i:06d}") for i in obj_ids]
    _need_files([scene_dir / "rgb" / f"{int(f):06d}.png" for f in frames], "a frame listed in scene_gt.json needs its rgb/ image")
    with _undone_on_error(out):
        return _write_bop(scene_dir, out, frames, gt, info, cams, names, obj_ids, class_names, min_visib_fract)


def _write_bop(scene_dir: Path, out: Path, frames: list[str], gt: Any, info: Any, cams: Any, names: dict[int, str],
               obj_ids: list[int], class_names: list[str], min_visib_fract: float) -> ImportReport:
    writer = _writer(out, "bop", class_names, scene_dir)
    n_obj = 0
    try:
        for scene_index, f in enumerate(frames):
            rgb_path = scene_dir / "rgb" / f"{int(f):06d}.png"
            rgb = _read_png(rgb_path, cv2.IMREAD_COLOR)
            h, w = rgb.shape[:2]
            K = np.asarray(cams[f].get("cam_K", []), float)
            if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
                raise ConfigError(str(scene_dir / "scene_camera.json"), f"{f}.cam_K", f"invalid intrinsics {K.tolist()}")
            labels = pbm.ViewLabels(scene_index=scene_index, view_index=0, width=w, height=h, K=K.tolist(),
                                    T_world_cam=np.eye(4).reshape(-1).tolist(), renderer="", source="real")
            for k, (o, inf) in enumerate(zip(gt[f], info[f])):
                oid = int(o["obj_id"])
                lab = labels.objects.add(instance_id=k + 1, class_name=names.get(oid, f"obj_{oid:06d}"),
                                         class_id=obj_ids.index(oid) + 1, visib_fract=float(inf.get("visib_fract", 0.0)),
                                         px_count_visib=int(inf.get("px_count_visib", 0)), px_count_all=int(inf.get("px_count_all", 0)),
                                         R_cam_obj=[float(x) for x in o["cam_R_m2c"]], t_cam_obj_mm=[float(x) for x in o["cam_t_m2c"]])
                lab.in_view = _box(lab.amodal_box, inf["bbox_obj"])
                _box(lab.amodal_box_unclipped, inf["bbox_obj"])  # BOP's bbox_obj is not clipped to the image
                if not _box(lab.visible_box, inf["bbox_visib"]):
                    lab.px_count_visib = 0
                lab.low_visibility = lab.visib_fract < min_visib_fract
                n_obj += 1
            depth = None
            depth_path = scene_dir / "depth" / f"{int(f):06d}.png"
            if depth_path.is_file():
                d = _read_png(depth_path, cv2.IMREAD_UNCHANGED).astype(np.float64) * float(cams[f].get("depth_scale", 1.0))
                depth = np.clip(np.round(d), 0, 65535).astype(np.uint16)
            png = rgb_path.read_bytes()
            for topic, msg in view_topics(_view(labels, png, depth, None), scene_log_time_ns(scene_index)):
                writer.write(topic, msg, scene_log_time_ns(scene_index))
            writer.commit()
    finally:
        writer.finish()
    return ImportReport(out, len(frames), len(frames), n_obj, class_names)


def decode_apc_depth(raw: np.ndarray) -> np.ndarray:
    """APC depth PNGs are circularly bit-shifted, in units of 0.1 mm: returns millimetres."""
    v = raw.astype(np.uint32)
    tenth_mm = ((v << 13) | (v >> 3)) & 0xFFFF
    return np.round(tenth_mm / 10.0).astype(np.uint16)


def import_apc(scene_dir: Path, out: Path) -> ImportReport:
    """An APC Shelf&Tote scene folder: one scene, one view per frame."""
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise ConfigError(str(scene_dir), "<folder>", "no such folder (an APC scene folder, e.g. shelf-scene-0000)")
    _need_files([scene_dir / "cam.info.txt"], "an APC scene folder has one: the color intrinsics and each frame's camera pose")
    K, poses = read_apc_cam_info(scene_dir / "cam.info.txt")
    colors = sorted(scene_dir.glob("frame-*.color.png"))
    if not colors:
        raise ConfigError(str(scene_dir), "frame-*.color.png", "no color frames")
    if len(colors) != len(poses):
        raise ConfigError(str(scene_dir / "cam.info.txt"), "camera-to-world", f"{len(poses)} poses for {len(colors)} frames")
    stems = [c.name.replace(".color.png", "") for c in colors]
    _need_files([scene_dir / f"{stem}.depth.png" for stem in stems], "each color frame needs its depth frame")
    _need_files([scene_dir / "segm" / f"{stem}.segm.png" for stem in stems], "each color frame needs its segmentation in segm/")
    segs = []
    for c in colors:
        stem = c.name.replace(".color.png", "")
        seg_path = scene_dir / "segm" / f"{stem}.segm.png"
        seg = _read_png(seg_path, cv2.IMREAD_UNCHANGED)
        if seg.ndim != 2:
            raise ConfigError(str(seg_path), "<file>", "segmentation must be single-channel")
        bad = np.setdiff1d(np.unique(seg), np.arange(0, 6 * len(APC_2016) + 1, 6))
        if bad.size:
            raise ConfigError(str(seg_path), "values", f"{bad.tolist()} are not multiples of 6 up to {6 * len(APC_2016)}")
        segs.append(seg)
    present = sorted({int(v) // 6 for s in segs for v in np.unique(s) if v})
    class_names = [APC_2016[i - 1] for i in present]
    T_bin = apc_bin_to_world(scene_dir / "cam.info.txt")
    extra = {"T_world_bin": json.dumps(T_bin.reshape(-1).tolist())} if T_bin is not None else None
    with _undone_on_error(out):
        return _write_apc(scene_dir, out, K, poses, colors, segs, present, class_names, extra)


def _write_apc(scene_dir: Path, out: Path, K: np.ndarray, poses: list[np.ndarray], colors: list[Path],
               segs: list[np.ndarray], present: list[int], class_names: list[str], extra: dict[str, str] | None) -> ImportReport:
    writer = _writer(out, "apc", class_names, scene_dir, extra)
    n_obj = 0
    try:
        for view_index, (c, seg, T) in enumerate(zip(colors, segs, poses)):
            stem = c.name.replace(".color.png", "")
            rgb = _read_png(c, cv2.IMREAD_COLOR)
            h, w = rgb.shape[:2]
            depth = decode_apc_depth(_read_png(scene_dir / f"{stem}.depth.png", cv2.IMREAD_UNCHANGED))
            mask = np.zeros((h, w), np.uint16)
            labels = pbm.ViewLabels(scene_index=0, view_index=view_index, width=w, height=h, K=K.reshape(-1).tolist(),
                                    T_world_cam=T.reshape(-1).tolist(), source="real")
            for k, apc_index in enumerate(present):
                sel = seg == apc_index * 6
                mask[sel] = k + 1
                lab = labels.objects.add(instance_id=k + 1, class_name=APC_2016[apc_index - 1], class_id=k + 1,
                                         px_count_visib=int(sel.sum()), in_view=bool(sel.any()))
                box = mask_box(sel)
                if box is not None:
                    lab.visible_box.x1, lab.visible_box.y1, lab.visible_box.x2, lab.visible_box.y2 = box
                    lab.amodal_box.CopyFrom(lab.visible_box)  # unknown without a pose: the visible box
                    n_obj += 1
            for topic, msg in view_topics(_view(labels, c.read_bytes(), depth, mask), scene_log_time_ns(0)):
                writer.write(topic, msg, scene_log_time_ns(0))
            writer.commit()
    finally:
        writer.finish()
    return ImportReport(out, 1, len(colors), n_obj, class_names)
