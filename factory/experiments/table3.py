"""The paper's Table III: pose labelling by registration, per segmentation source (ground-truth
boxes, detector boxes) and registration method, against ground-truth 6D poses: mean rotation and
translation errors, success (< 15 deg and < 5 cm), acceptance and time per object.

No torch here: detector boxes come in through a callable (see `detector_source`)."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from factory.geometry.registration import SUCCESS_ROT_DEG, SUCCESS_TRANS_M, Boxes, RegisterParams, pose_errors, pose_success
from factory.scene.spec import SceneConfig
from factory.sheet import color_for
from factory.store.messages import label_pose
from schemas import physim_pb2 as pbm

BoxSource = Callable[["Capture"], Boxes]
Symmetries = Mapping[str, Sequence[np.ndarray]]  # class -> T_model_model' that leave the model unchanged

GROUND_TRUTH = "ground truth"
DETECTOR = "detector"


@dataclass(frozen=True)
class Capture:
    """One multi-view RGB-D scene with its ground truth: every instance's T_world_obj per class."""

    cfg: SceneConfig
    run: Path
    scene_index: int
    views: tuple[pbm.ViewImages, ...]
    poses_world: Mapping[str, tuple[np.ndarray, ...]]


def scene_poses(views: Sequence[pbm.ViewImages], classes: Sequence[str]) -> dict[str, tuple[np.ndarray, ...]]:
    """T_world_obj = T_world_cam @ T_cam_obj of every modelled instance visible in some view, taken
    from the view that sees most of it."""
    best: dict[tuple[str, int], tuple[int, np.ndarray]] = {}
    for v in views:
        T_world_cam = np.asarray(v.labels.T_world_cam, float).reshape(4, 4)
        for o in v.labels.objects:
            T = label_pose(o)
            key = (o.class_name, o.instance_id)
            if o.class_name in classes and T is not None and o.px_count_visib > 0 and o.px_count_visib > best.get(key, (0, T))[0]:
                best[key] = (o.px_count_visib, T_world_cam @ T)
    out: dict[str, list[np.ndarray]] = {}
    for (c, _), (_, T) in sorted(best.items(), key=lambda kv: kv[0]):
        out.setdefault(c, []).append(T)
    return {c: tuple(Ts) for c, Ts in out.items()}


def captures_from_run(cfg: SceneConfig, run_folder: Path, scenes: Sequence[int] | None = None) -> list[Capture]:
    """The scenes of a run whose labels carry 6D poses (imported BOP frames, factory runs, reality
    runs), each with the poses of its modelled, visible instances; scenes without any are left out."""
    from factory.store.dataset import read_views

    by_scene: dict[int, list[pbm.ViewImages]] = {}
    for (s, _), v in sorted(read_views(Path(run_folder)).items()):
        if scenes is None or s in scenes:
            by_scene.setdefault(s, []).append(v)
    out = []
    for s, views in sorted(by_scene.items()):
        poses = scene_poses(views, cfg.class_names)
        if poses:
            out.append(Capture(cfg, Path(run_folder), s, tuple(views), poses))
    return out


def bop_symmetries(models_info: Path, names: Mapping[int, str], *, scale: float = 0.001, steps: int = 72) -> dict[str, list[np.ndarray]]:
    """BOP `symmetries_discrete` (4x4, translation in model units) and `symmetries_continuous`
    (axis, offset; sampled every 360/steps degrees) of the named models, in metres."""
    from scipy.spatial.transform import Rotation

    info = json.loads(Path(models_info).read_text())
    out: dict[str, list[np.ndarray]] = {}
    for oid, name in names.items():
        m = info.get(str(oid), {})
        syms = []
        for s in m.get("symmetries_discrete", []):
            T = np.asarray(s, float).reshape(4, 4)
            T[:3, 3] *= scale
            syms.append(T)
        for s in m.get("symmetries_continuous", []):
            axis = np.asarray(s["axis"], float) / np.linalg.norm(s["axis"])
            offset = np.asarray(s.get("offset", [0, 0, 0]), float) * scale
            for k in range(1, steps):
                T = np.eye(4)
                T[:3, :3] = Rotation.from_rotvec(axis * 2 * np.pi * k / steps).as_matrix()
                T[:3, 3] = offset - T[:3, :3] @ offset
                syms.append(T)
        if syms:
            out[name] = syms
    return out


def object_errors(T_est: np.ndarray, truths: Sequence[np.ndarray], symmetries: Sequence[np.ndarray] = ()) -> tuple[float, float]:
    """(rotation deg, translation m) to the nearest instance of the class, modulo the model's
    symmetries: the equivalent pose that best meets the success criterion."""
    cands = [pose_errors(T_est, T @ S) for T in truths for S in (np.eye(4), *symmetries)]
    return min(cands, key=lambda e: max(e[0] / SUCCESS_ROT_DEG, e[1] / SUCCESS_TRANS_M))


def detector_source(detector: Any, classes: list[str], score_threshold: float, consensus: bool = True) -> BoxSource:
    """Box source from a trained detector (torch is imported only when it is called): per class
    and view the box a register job would keep, the one that agrees with the capture's other views
    (factory.backends.register.consensus, as many instances of a class as the configuration
    allows, as register jobs do) unless `consensus` is off, then the best-scoring one."""
    from factory.backends.register.consensus import instance_caps
    from factory.handlers.capture import detector_boxes, to_view

    def boxes(cap: Capture) -> Boxes:
        views = {v.view_index: to_view(v) for v in cap.views} if consensus else None
        out, _ = detector_boxes(detector, classes, list(cap.views), cap.cfg.class_names, score_threshold, views,
                                _diameters(cap.cfg) if consensus else None, instance_caps(cap.cfg) if consensus else None)
        return out

    return boxes


def _diameters(cfg: SceneConfig) -> dict[str, float]:
    """Each class's model diameter (its bounding box's diagonal, metres), as registration measures it."""
    from factory.scene.meshes import load_mesh

    out: dict[str, float] = {}
    for o in cfg.objects:
        if o.class_name not in out:
            out[o.class_name] = float(np.linalg.norm(np.ptp(np.asarray(load_mesh(o).vertices), axis=0)))
    return out


def _mean(xs: list[float]) -> float | None:
    return float(np.mean(xs)) if xs else None


def summarize_rows(objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (source, method), in first-seen order, over every seed of the search its
    objects were registered with (each seed registers the same objects): the rates are the
    seeds' means, and `success_rate_by_seed` gives each seed's."""
    keys: list[tuple[str, str]] = []
    for o in objects:
        if (o["source"], o["method"]) not in keys:
            keys.append((o["source"], o["method"]))
    rows = []
    for source, method in keys:
        objs = [o for o in objects if o["source"] == source and o["method"] == method]
        acc = [o for o in objs if o["accepted"]]
        posed = [o for o in objs if o["rot_deg"] is not None]
        rows.append({
            "source": source, "method": method, "objects": len(objs),
            "rot_deg_mean": _mean([o["rot_deg"] for o in acc]), "trans_m_mean": _mean([o["trans_m"] for o in acc]),
            "success_rate": sum(o["success"] for o in objs) / len(objs),
            "acceptance_rate": len(acc) / len(objs),
            "precision": sum(o["success"] for o in acc) / len(acc) if acc else None,
            "rot_deg_mean_all": _mean([o["rot_deg"] for o in posed]), "trans_m_mean_all": _mean([o["trans_m"] for o in posed]),
            "success_rate_all": sum(o["pose_success"] for o in objs) / len(objs),
            "seconds_per_object": float(np.mean([o["seconds"] for o in objs])),
        })
        seeds = sorted({o["seed"] for o in objs})
        rows[-1]["seeds"] = seeds
        rows[-1]["success_rate_by_seed"] = [float(np.mean([o["success"] for o in objs if o["seed"] == sd])) for sd in seeds]
    return rows


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def markdown(rows: list[dict[str, Any]]) -> str:
    seeded = any(len(r["seeds"]) > 1 for r in rows)
    head = ("| Segmentation | Method | Objects | Rot. err. (deg) | Trans. err. (m) | Success | Accepted | Precision | s/object |"
            + (" Success by seed |\n" if seeded else "\n") + "|---|---|---:|---:|---:|---:|---:|---:|---:|" + ("---|\n" if seeded else "\n"))
    body = "".join(
        f"| {r['source']} | {r['method']} | {r['objects']} | {_fmt(r['rot_deg_mean'], '.1f')} | {_fmt(r['trans_m_mean'], '.3f')} "
        f"| {r['success_rate']:.0%} | {r['acceptance_rate']:.0%} | {_fmt(r['precision'], '.0%')} | {r['seconds_per_object']:.2f} |"
        + (" " + ", ".join(f"{x:.0%}" for x in r["success_rate_by_seed"]) + " |" if seeded else "") + "\n"
        for r in rows)
    note = (f"\nErrors are means over accepted poses (modulo model symmetries where known); success: an accepted pose within "
            f"{SUCCESS_ROT_DEG:g} deg and {SUCCESS_TRANS_M * 100:g} cm, over all objects; precision: successes among accepted poses.\n")
    if seeded:
        n = len(rows[0]["seeds"])
        note += (f"Each row ran the search with {n} seeds ({rows[0]['seeds'][0]} to {rows[0]['seeds'][-1]}); its rates and errors "
                 f"are over all of them, its objects counted once per seed; \"success by seed\" gives each seed's success.\n")
    return head + body + note


def _register(cap: Capture, models: Any, boxes: Boxes, params: RegisterParams, background: np.ndarray | None,
              source: str, symmetries: Symmetries) -> tuple[list[dict[str, Any]], pbm.RegisterOutput, list[int]]:
    """The capture registered: a row per object with a ground-truth pose, the RegisterOutput, and
    each row's value in the output's instance masks (0: refused)."""
    from factory.handlers.capture import label_views

    results, labelled = label_views(cap.cfg, models, cap.scene_index, list(cap.views), boxes, params, background)
    mask_ids = {id(r): k + 1 for k, r in enumerate(r for r in results if r.accepted)}  # as view_labels numbers the masks
    out, ids = [], []
    for r in results:
        if r.class_name not in cap.poses_world:
            continue
        ids.append(mask_ids.get(id(r), 0))
        rot = trans = None
        if r.T_world_obj is not None:
            rot, trans = object_errors(r.T_world_obj, cap.poses_world[r.class_name], symmetries.get(r.class_name, ()))
        ok = rot is not None and trans is not None and pose_success(rot, trans)
        out.append({"run": str(cap.run), "scene": cap.scene_index, "class_name": r.class_name, "source": source,
                    "method": params.method, "accepted": r.accepted, "reason": r.reason, "rot_deg": rot, "trans_m": trans,
                    "success": bool(ok and r.accepted), "pose_success": bool(ok), "seconds": r.seconds,
                    "cloud_points": len(r.cloud), "lcp": r.lcp, "rmse_m": r.rmse_m if np.isfinite(r.rmse_m) else None,
                    "seed": params.seed, "box_agreement": r.box_agreement, "depth_violation": r.depth_violation,
                    "surface_agreement": r.surface_agreement, "instance": r.instance,
                    "boxes": {str(i): [list(b) for b in bs] for i, bs in sorted(r.boxes.items())}})
    return out, labelled, ids


# table3.png's masks are tinted by sheet.label_sheet, which colours mask value k with color_for(k)
RIGHT_ID, WRONG_ID = 2, 1
RIGHT, WRONG, REFUSED = color_for(RIGHT_ID), color_for(WRONG_ID), (150, 150, 150)


def _tile(cap: Capture, objects: list[dict[str, Any]], mask_ids: list[int], labelled: pbm.RegisterOutput,
          title: str) -> tuple[np.ndarray, np.ndarray, list[Any], str]:
    """A capture's first view for table3.png: its image, a mask of the accepted poses'
    projections valued RIGHT_ID where the pose is right and WRONG_ID where it is wrong
    (`mask_ids`: each object's value in the labelled view's instance mask, 0 if refused), and each
    object's box used, captioned with its errors (dashed grey where the pose was refused)."""
    from factory.sheet import DrawBox
    from factory.store.messages import decode_rgb

    view = min(cap.views, key=lambda v: v.view_index)
    proj = next(pv for pv in labelled.views if pv.view_index == view.view_index)
    instances = np.frombuffer(proj.mask, "<u2").reshape(view.labels.height, view.labels.width)
    verdicts = np.zeros_like(instances)
    for o, k in zip(objects, mask_ids):
        if k:
            verdicts[instances == k] = RIGHT_ID if o["success"] else WRONG_ID
    draw = []
    for o in objects:
        for b in o["boxes"].get(str(view.view_index), [])[:1]:
            err = "" if o["rot_deg"] is None else f" {o['rot_deg']:.0f}deg {o['trans_m'] * 100:.0f}cm"
            if o["accepted"]:
                draw.append(DrawBox(tuple(b), f"{o['class_name'][:12]}{err}", RIGHT if o["success"] else WRONG))
            else:
                draw.append(DrawBox(tuple(b), f"{o['class_name'][:12]} refused", REFUSED, dashed=True))
    return decode_rgb(view.rgb_png), verdicts, draw, title


def write_sheet(tiles: list[tuple[np.ndarray, np.ndarray, list[Any], str]], path: Path) -> Path:
    """table3.png: one tile per (source, method) (`_tile`), with a legend."""
    from factory.sheet import LegendEntry, label_sheet, write_png

    legend = [LegendEntry("right pose (< 15 deg, < 5 cm): its projection tinted, the box used, the errors", RIGHT),
              LegendEntry("accepted but wrong pose: the same in red", WRONG),
              LegendEntry("the box used, the pose refused", REFUSED, dashed=True)]
    rgbs, masks, boxes, titles = (list(x) for x in zip(*tiles))
    return write_png(path, label_sheet(rgbs, masks, boxes, titles, columns=2, legend=legend))


def run_table3(captures: list[Capture], methods: Sequence[str], params: RegisterParams, out: Path, *,
               detector_boxes: BoxSource | None = None, symmetries: Symmetries | None = None, seeds: int = 1,
               progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Register every capture's modelled classes with each method, from ground-truth visible boxes
    and (when `detector_boxes` is given) from the detector's; write table3.md and table3.json to
    `out`, and table3.png: the first capture's first view per source and method, each object's
    box used and its projected pose, right or wrong. Objects are the (capture, class) pairs with a
    ground-truth pose and a visible instance. `seeds`: each (source, method) registered with the
    search's seeds params.seed, params.seed + 1, ... (a random search: one view's outcome moves
    with it), the rows over all of them (summarize_rows). `progress`: told each (source, method,
    seed)'s successes as it ends."""
    from factory.handlers.capture import Models, gt_boxes, load_background

    if not captures:
        raise ValueError("run_table3: no captures (no scene whose labels carry 6D poses)")
    if seeds < 1:
        raise ValueError(f"run_table3: seeds {seeds} must be >= 1")
    models_by_cfg: dict[tuple[str, int], Any] = {}
    background = load_background(params.background_cloud, params.background_T_world)
    sources: list[tuple[str, BoxSource]] = [(GROUND_TRUTH, lambda c: gt_boxes(list(c.views), list(c.poses_world)))]
    if detector_boxes is not None:
        sources.append((DETECTOR, detector_boxes))
    objects: list[dict[str, Any]] = []
    tiles = []
    for source, box_source in sources:
        boxes = [box_source(c) for c in captures]
        for method in methods:
            for i in range(seeds):
                p = replace(params, method=method, seed=params.seed + i)
                done = len(objects)
                for n, (cap, b) in enumerate(zip(captures, boxes)):
                    key = (cap.cfg.to_json(), p.seed)
                    if key not in models_by_cfg:  # the models' surface samples drawn with the seed too: as --param seed=N
                        models_by_cfg[key] = Models(cap.cfg, p.voxel_m, p.seed)
                    got, labelled, mask_ids = _register(cap, models_by_cfg[key], b, p, background, source, symmetries or {})
                    objects += got
                    if n == 0 and i == 0:
                        right = sum(o["success"] for o in got)
                        tiles.append(_tile(cap, got, mask_ids, labelled,
                                           f"{source}, {method}, scene {cap.scene_index}: {right} of {len(got)} right"))
                if progress is not None:
                    new = objects[done:]
                    progress(f"{source}, {method}, seed {p.seed}: {sum(o['success'] for o in new)} of {len(new)} posed right, "
                             f"{sum(o['accepted'] for o in new)} accepted")
    result = {"rows": summarize_rows(objects), "objects": objects, "params": json.loads(params.to_json()),
              "captures": [{"run": str(c.run), "scene": c.scene_index, "views": len(c.views), "classes": sorted(c.poses_world)}
                           for c in captures]}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table3.json").write_text(json.dumps(result, indent=1))
    (out / "table3.md").write_text(markdown(result["rows"]))
    write_sheet(tiles, out / "table3.png")
    return result
