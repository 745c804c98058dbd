"""The paper's Table I: training sets from four generators at equal size, one detector each
with the same budget, evaluated on real images.

Generators: `physics` (physics-aware piles, fixed light), `physics_light` (with lighting
randomisation), `uniform` (objects rendered alone from viewpoints on a sphere, pasted at
random places and scales onto background renders; not physically realistic), and
`test_distribution` (many physics scenes, sub-sampled by how many objects match a reference
pose set within 15 deg / 5 cm: the paper's upper bound).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from factory.config import SceneConfig, scene_camera_poses
from factory.domain.labels import mask_box
from factory.domain.sampling import LightingRanges, rng_for, sample_light, sample_shell_poses
from factory.domain.transforms import invert, make_transform, rotation_angle_deg
from factory.pipeline import GeneratePipeline
from factory.store.channels import scene_log_time_ns, view_topics
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm

METHODS = ("uniform", "physics", "physics_light", "test_distribution")
STAGE_UNIFORM = 11
STAGE_TESTDIST = 12


@dataclass(frozen=True)
class Budget:
    scenes: int
    steps: int
    min_size: int
    max_size: int
    candidates_factor: int = 4


BUDGETS = {
    "smoke": Budget(scenes=6, steps=12, min_size=240, max_size=320, candidates_factor=2),
    "small": Budget(scenes=60, steps=400, min_size=360, max_size=480),
    "full": Budget(scenes=1000, steps=20000, min_size=480, max_size=640),
}


def _writer(folder: Path, cfg: SceneConfig, method: str) -> ShardWriter:
    return ShardWriter(folder, metadata={"physim.run": {"run": folder.name, "source": "synthetic", "generator": method,
                                                        "class_names": json.dumps(cfg.class_names), "seed": str(cfg.seed)},
                                         "physim.config": {"config_json": cfg.to_json()}})


def generate_physics(cfg: SceneConfig, folder: Path, scene_indices: list[int] | None = None,
                     renderer: Any = None) -> int:
    """Settle and render scenes in this process with the workers' own handlers and the
    pipeline's store layout (the same dataset `factory up` writes)."""
    from factory.jobs.table import JobRow
    from workers.render.renderer import Renderer
    from workers.scene.messages import scene_to_proto, view_to_proto
    from workers.simulate.physics import settle

    own = renderer is None
    renderer = renderer or Renderer(cfg.render.backend)
    pipe = GeneratePipeline(cfg)
    writer = _writer(folder, cfg, "physics")
    images = 0
    try:
        for i in scene_indices if scene_indices is not None else range(cfg.num_scenes):
            scene = settle(cfg, i)
            state = scene_to_proto(scene, seed=cfg.seed)
            out = pbm.RenderOutput(scene_index=i)
            out.views.extend(view_to_proto(v, scene_index=i, K=cfg.intrinsics.K) for v in renderer.render_scene(cfg, i, scene.objects))
            for kind, payload, job_payload in (("simulate", state.SerializeToString(), b""),
                                               ("render", out.SerializeToString(), pipe.render_job(state).payload)):
                row = JobRow(f"{kind}-{i:06d}", kind, i, 0, job_payload, "leased", 1, "local", None)
                acc = pipe.accept(row, payload)
                for topic, msg in acc.topics:
                    writer.write(topic, msg, acc.log_time_ns)
            writer.commit()
            images += len(out.views)
    finally:
        writer.finish()
        if own:
            renderer.close()
    return images


def generate_uniform(cfg: SceneConfig, folder: Path, n_images: int, views_per_object: int = 12) -> int:
    """Objects rendered alone on a view sphere, cut out and pasted onto empty-surface renders."""
    from workers.render.renderer import Renderer
    from workers.simulate.physics import PlacedObject

    intr = cfg.intrinsics
    rng = rng_for(cfg.seed, STAGE_UNIFORM, 0)
    lights = LightingRanges(enabled=True)
    crops: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    with Renderer(cfg.render.backend) as r:
        for obj in cfg.objects:
            from factory.assets import prepare_asset

            radius = prepare_asset(obj).radius_m
            dist = max(0.25, radius * 2 * intr.fx / (0.35 * intr.height))  # object about a third of the image
            poses = sample_shell_poses(rng, views_per_object, (dist, dist * 1.3), (-60.0, 89.0), (0.0, 360.0), np.zeros(3))
            placed = (PlacedObject(1, obj.name, obj.class_name, cfg.class_id(obj.class_name), np.eye(4)),)
            crops[obj.name] = []
            for v in r.render_scene(cfg, 0, placed, [sample_light(rng, lights) for _ in poses], camera_poses=poses, with_surface=False):
                m = v.mask == 1
                box = mask_box(m)
                if box is None or m.sum() < 50:
                    continue
                x1, y1, x2, y2 = map(int, box)
                crops[obj.name].append((v.rgb[y1:y2, x1:x2].copy(), m[y1:y2, x1:x2].copy()))
        background_poses = [scene_camera_poses(cfg, i)[j] for i in range(4) for j in range(len(cfg.cameras))]
        backgrounds = [v.rgb for v in r.render_scene(cfg, 0, (), [sample_light(rng, lights) for _ in background_poses],
                                                     camera_poses=background_poses)]
    writer = _writer(folder, cfg, "uniform")
    names = [o.name for o in cfg.objects if crops.get(o.name)]
    by_name = {o.name: o for o in cfg.objects}
    try:
        for i in range(n_images):
            img = backgrounds[int(rng.integers(len(backgrounds)))].copy()
            inst = np.zeros(img.shape[:2], np.uint16)
            pasted: list[tuple[str, int]] = []
            for k in range(int(rng.integers(cfg.scene.objects_min, cfg.scene.objects_max + 1))):
                name = names[int(rng.integers(len(names)))]
                rgb, m = crops[name][int(rng.integers(len(crops[name])))]
                s = rng.uniform(0.5, 1.3)
                h, w = max(4, int(m.shape[0] * s)), max(4, int(m.shape[1] * s))
                if h >= img.shape[0] or w >= img.shape[1]:
                    continue
                rgb_s = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR)
                m_s = cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
                y0, x0 = int(rng.integers(0, img.shape[0] - h)), int(rng.integers(0, img.shape[1] - w))
                img[y0:y0 + h, x0:x0 + w][m_s] = rgb_s[m_s]
                inst[y0:y0 + h, x0:x0 + w][m_s] = k + 1  # later pastes occlude earlier ones
                pasted.append((name, int(m_s.sum())))
            labels = pbm.ViewLabels(scene_index=i, view_index=0, width=intr.width, height=intr.height,
                                    K=intr.K.reshape(-1).tolist(), T_world_cam=np.eye(4).reshape(-1).tolist(),
                                    renderer="paste", source="synthetic")
            for k, (name, total) in enumerate(pasted):
                sel = inst == k + 1
                o = labels.objects.add(instance_id=k + 1, class_name=by_name[name].class_name,
                                       class_id=cfg.class_id(by_name[name].class_name), px_count_visib=int(sel.sum()),
                                       px_count_all=total, visib_fract=float(sel.sum()) / total, in_view=True)
                b = mask_box(sel)
                if b is not None:
                    o.visible_box.x1, o.visible_box.y1, o.visible_box.x2, o.visible_box.y2 = b
                    o.amodal_box.CopyFrom(o.visible_box)
            from workers.scene.messages import encode_png

            view = pbm.ViewImages(view_index=0, rgb_png=encode_png(img), depth_mm=np.zeros(inst.shape, "<u2").tobytes(),
                                  mask=inst.astype("<u2").tobytes(), labels=labels)
            for topic, msg in view_topics(view, scene_log_time_ns(i)):
                writer.write(topic, msg, scene_log_time_ns(i))
            writer.commit()
    finally:
        writer.finish()
    return n_images


def reference_poses(run: Path) -> dict[str, list[np.ndarray]]:
    """Ground-truth object poses in the camera frame (T_cam_obj, metres) per class of a run."""
    from factory.store.dataset import read_views

    out: dict[str, list[np.ndarray]] = {}
    for v in read_views(run).values():
        for o in v.labels.objects:
            if len(o.R_cam_obj) == 9 and len(o.t_cam_obj_mm) == 3:
                T = make_transform(np.asarray(o.R_cam_obj).reshape(3, 3), np.asarray(o.t_cam_obj_mm) / 1000.0)
                out.setdefault(o.class_name, []).append(T)
    return out


def matches_reference(T_cam_obj: np.ndarray, refs: list[np.ndarray], rot_deg: float = 15.0, trans_m: float = 0.05) -> bool:
    return any(np.linalg.norm(T_cam_obj[:3, 3] - R[:3, 3]) < trans_m and rotation_angle_deg(T_cam_obj[:3, :3], R[:3, :3]) < rot_deg
               for R in refs)


def test_distribution_indices(cfg: SceneConfig, refs: dict[str, list[np.ndarray]], n: int, candidates: int) -> tuple[list[int], list[float]]:
    """Simulate candidates, weight each by its objects matching the reference set, sample n."""
    from workers.simulate.physics import settle

    weights = []
    for i in range(candidates):
        scene = settle(cfg, i)
        hits = 0
        for obj in scene.objects:
            for T_wc in scene_camera_poses(cfg, i):
                if matches_reference(invert(T_wc) @ obj.T_world_obj, refs.get(obj.class_name, [])):
                    hits += 1
                    break
        weights.append(float(hits))
    w = np.asarray(weights) + 1e-3  # scenes without a match stay possible, but unlikely
    p = w / w.sum()
    rng = rng_for(cfg.seed, STAGE_TESTDIST, 0)
    chosen = sorted(int(i) for i in rng.choice(candidates, size=min(n, candidates), replace=False, p=p))
    return chosen, weights


def bar_chart(rows: list[dict[str, Any]], path: Path) -> None:
    """Method vs success rate and AP50, drawn with OpenCV."""
    from factory.sheet import write_png

    w, h, margin = 760, 420, 60
    img = np.full((h, w, 3), 255, np.uint8)
    n = len(rows)
    slot = (w - 2 * margin) / max(1, n)
    cv2.line(img, (margin, h - margin), (w - margin, h - margin), (0, 0, 0), 1)
    for k in range(0, 11, 2):
        y = int(h - margin - k / 10 * (h - 2 * margin))
        cv2.line(img, (margin - 4, y), (w - margin, y), (225, 225, 225), 1)
        cv2.putText(img, f"{k / 10:.1f}", (10, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, r in enumerate(rows):
        for j, (key, color) in enumerate((("success_rate", (40, 120, 220)), ("AP50", (240, 150, 40)))):
            x0 = int(margin + i * slot + slot * (0.15 + 0.35 * j))
            bh = int(r[key] * (h - 2 * margin))
            cv2.rectangle(img, (x0, h - margin - bh), (x0 + int(slot * 0.3), h - margin), color, -1)
            cv2.putText(img, f"{r[key]:.2f}", (x0, h - margin - bh - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, r["method"], (int(margin + i * slot + 5), h - margin + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "success rate (IoU>0.5)", (margin, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 120, 220), 1, cv2.LINE_AA)
    cv2.putText(img, "AP50", (margin + 230, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (240, 150, 40), 1, cv2.LINE_AA)
    write_png(path, img[..., ::-1])


def run_table1(cfg: SceneConfig, real_run: Path, out: Path, budget: Budget, *, score_threshold: float = 0.5,
               progress: Any = None) -> dict[str, Any]:
    from workers.train.data import LocalRun
    from workers.train.trainer import TrainConfig, evaluate, load_model, train

    out.mkdir(parents=True, exist_ok=True)
    n = budget.scenes
    base = replace(cfg, num_scenes=n, lighting=replace(cfg.lighting, enabled=False))
    lit = replace(base, lighting=replace(cfg.lighting, enabled=True))
    views_per_scene = len(cfg.cameras)
    t0 = time.time()

    def note(msg: str) -> None:
        if progress:
            progress(msg)

    note("generating: physics")
    generate_physics(base, out / "data-physics")
    note("generating: physics_light")
    generate_physics(lit, out / "data-physics_light")
    note("generating: uniform")
    generate_uniform(base, out / "data-uniform", n * views_per_scene)
    note("generating: test_distribution")
    refs = reference_poses(real_run)
    chosen, weights = test_distribution_indices(base, refs, n, n * budget.candidates_factor)
    generate_physics(base, out / "data-test_distribution", chosen)
    rows = []
    for method in METHODS:
        note(f"training: {method}")
        tcfg = TrainConfig(steps=budget.steps, batch=4, min_size=budget.min_size, max_size=budget.max_size,
                           checkpoint_every=max(budget.steps, 1), warmup_steps=max(1, min(50, budget.steps // 10)), seed=cfg.seed)
        res = train(tcfg, [LocalRun(out / f"data-{method}")], out / f"model-{method}")
        model, classes, _ = load_model(out / f"model-{method}")
        note(f"evaluating: {method}")
        rep = evaluate(model, classes, LocalRun(real_run), score_threshold=score_threshold, out_dir=out / f"eval-{method}")
        rows.append({"method": method, "training_images": res["images"], "steps": res["steps"],
                     "success_rate": rep["success_rate"], "AP": rep["AP"], "AP50": rep["AP50"], "final_loss": res["final_loss"]})
    report = {"config": cfg.name, "real_run": str(real_run), "budget": budget.__dict__, "score_threshold": score_threshold,
              "rows": rows, "test_distribution_weights": weights, "seconds": round(time.time() - t0, 1),
              "paper": {"uniform": 0.31, "physics": "0.64-0.70", "physics_light": "0.64-0.79", "self_learning": 0.82}}
    (out / "table1.json").write_text(json.dumps(report, indent=2))
    lines = ["| method | training images | steps | success rate (IoU > 0.5) | AP | AP50 |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['method']} | {r['training_images']} | {r['steps']} | {r['success_rate']:.3f} | {r['AP']:.3f} | {r['AP50']:.3f} |"
              for r in rows]
    (out / "table1.md").write_text(f"# Table I on {real_run.name} (budget {budget})\n\n" + "\n".join(lines) + "\n")
    bar_chart(rows, out / "table1.png")
    return report
