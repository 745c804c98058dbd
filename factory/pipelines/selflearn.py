"""The self-learn pipeline (the paper's SELF-LEARN): physics-aware synthetic scenes -> train ->
register jobs label the training captures with that detector -> retrain on synthetic + accepted
auto labels -> ... for R rounds; every train job also evaluates its detector on a held-out
capture run. Every step is a job; everything lands in one run:

- scenes 0..N-1: the synthetic training set (simulate -> render);
- scenes `label_scene(r, s)`: round r's auto labels of capture scene s (the capture's RGB, depth
  and view indices, `source = auto`), with the fused clouds and scored poses;
- attachments `checkpoint-<round>.pt`: the detector of each round.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from factory.errors import ConfigError, DecodeError
from factory.geometry.registration import params_from_json
from factory.geometry.sampling import STAGE_REGISTER, STAGE_TRAIN, job_seed
from factory.pipelines.base import Accepted
from factory.pipelines.generate import GeneratePipeline, train_accepted, train_result
from factory.pipelines.label import accept_register, restart_params, with_background
from factory.queue.jobs import REGISTER, RENDER, SIMULATE, TRAIN, JobRow, JobTable, NewJob, job_id
from factory.scene.spec import SceneConfig
from factory.store.layout import after_scenes_ns, scene_of
from factory.store.messages import box_from_proto, label_pose
from schemas import physim_pb2 as pbm

ROUND_STRIDE = 100_000  # scene indices of round r's labels start at (r + 1) * ROUND_STRIDE


def label_scene(round_index: int, capture_scene: int) -> int:
    return (round_index + 1) * ROUND_STRIDE + capture_scene


@dataclass(frozen=True)
class SelfLearnSpec:
    captures: Path  # the training captures (real or reality-simulated multi-view RGB-D)
    holdout: Path  # the held-out split every round's detector is evaluated on
    rounds: int = 1  # label-and-retrain rounds after the first training
    params: dict[str, Any] | None = None  # RegisterParams fields


class SelfLearnPipeline:
    kinds: tuple[str, ...] = (SIMULATE, RENDER, TRAIN, REGISTER)
    generator = "self-learn"
    source = "synthetic"

    def __init__(self, cfg: SceneConfig, train_args_json: str, spec: SelfLearnSpec) -> None:
        from factory.store.dataset import read_index

        if spec.rounds < 1 or spec.rounds > 9:
            raise ConfigError("<args>", "--rounds", f"{spec.rounds}: must be 1..9")
        for name, folder in (("--captures", spec.captures), ("--holdout", spec.holdout)):
            if not any(Path(folder).glob("shard-*.mcap")):
                raise ConfigError(str(folder), name, "not a run folder (no shard-*.mcap)")
        if Path(spec.captures).name == Path(spec.holdout).name:
            raise ConfigError(str(spec.holdout), "--holdout", "must be another run than the captures")
        try:
            params_json = params_from_json(json.dumps(spec.params or {})).to_json()
        except (TypeError, ValueError) as exc:
            raise ConfigError("<args>", "register params", str(exc)) from exc
        self.params_json, self.asset_files = with_background(params_json)  # asset_files: sha256 -> file, served to workers
        self.cfg, self.spec = cfg, spec
        self.synthetic = GeneratePipeline(cfg, generator="physics")
        self.train_args_json = train_args_json
        self.capture_name, self.holdout_name = Path(spec.captures).name, Path(spec.holdout).name
        self.capture_scenes = {int(k): v for k, v in read_index(Path(spec.captures))["scenes"].items()}
        if not self.capture_scenes:
            raise ConfigError(str(spec.captures), "--captures", "holds no views")
        # round r's labels are scenes (r + 1) * ROUND_STRIDE + s: synthetic scenes or capture scenes
        # that reach the stride would be overwritten by (or overwrite) auto labels
        if cfg.num_scenes > ROUND_STRIDE:
            raise ConfigError(cfg.source, "num_scenes", f"{cfg.num_scenes}: self-learn runs hold at most {ROUND_STRIDE} synthetic scenes")
        if max(self.capture_scenes) >= ROUND_STRIDE:
            raise ConfigError(str(spec.captures), "--captures", f"scene index {max(self.capture_scenes)}: must be below {ROUND_STRIDE}")
        self.config_json = json.dumps({"self_learn": {"captures": self.capture_name, "holdout": self.holdout_name,
                                                      "rounds": spec.rounds, "params": json.loads(self.params_json),
                                                      "train": json.loads(train_args_json)},
                                       "config": json.loads(cfg.to_json())}, sort_keys=True)

    @property
    def serve_runs(self) -> dict[str, Path]:
        return {self.capture_name: Path(self.spec.captures), self.holdout_name: Path(self.spec.holdout)}

    def restart_spec(self) -> dict[str, Any]:
        """What, besides the configuration, rebuilds this pipeline on a restart (stored with the run)."""
        return {"pipeline": "self-learn", "captures": str(Path(self.spec.captures).resolve()),
                "holdout": str(Path(self.spec.holdout).resolve()), "rounds": self.spec.rounds,
                "params": restart_params(self.params_json), "train_args_json": self.train_args_json}

    def total(self, kind: str) -> int:
        if kind == TRAIN:
            return self.spec.rounds + 1
        if kind == REGISTER:
            return self.spec.rounds * len(self.capture_scenes)
        return self.cfg.num_scenes

    def initial_jobs(self) -> Iterator[NewJob]:
        return self.synthetic.initial_jobs()

    def scene_followups(self, scene: pbm.SceneState) -> list[NewJob]:
        return self.synthetic.scene_followups(scene)

    def _train_job(self, r: int) -> NewJob:
        sel = [pbm.RunSelection(run=self.cfg.name, scenes=list(range(self.cfg.num_scenes))
                                + [label_scene(k, s) for k in range(r) for s in sorted(self.capture_scenes)])]
        payload = pbm.TrainJob(args_json=self.train_args_json, selections=sel, evaluate_run=self.holdout_name)
        return NewJob(job_id(TRAIN, r), TRAIN, r, job_seed(self.cfg.seed, STAGE_TRAIN, r), payload.SerializeToString())

    def _register_jobs(self, r: int) -> list[NewJob]:
        cfg_json = self.cfg.to_json()
        out = []
        for s, views in sorted(self.capture_scenes.items()):
            i = label_scene(r, s)
            job = pbm.RegisterJob(capture_run=self.capture_name, scene_index=s, view_indices=views, boxes="model",
                                  model_run=self.cfg.name, params_json=self.params_json, config_json=cfg_json)
            out.append(NewJob(job_id(REGISTER, i), REGISTER, i, job_seed(self.cfg.seed, STAGE_REGISTER, i), job.SerializeToString()))
        return out

    def stage_jobs(self, table: JobTable) -> list[NewJob]:
        """The next stage once the one before has drained (idempotent)."""
        counts = table.counts()

        def busy(kind: str) -> int:
            return sum(counts.get(kind, {}).get(s, 0) for s in ("queued", "leased"))

        if busy(SIMULATE) or busy(RENDER) or counts.get(RENDER, {}).get("done", 0) == 0 or busy(TRAIN) or busy(REGISTER):
            return []
        if counts.get(TRAIN, {}).get("failed", 0):
            return []  # a round without its detector: its register jobs would label with the round before's
        trained = counts.get(TRAIN, {}).get("done", 0)
        labelled_rounds = (counts.get(REGISTER, {}).get("done", 0) + counts.get(REGISTER, {}).get("failed", 0)) // len(self.capture_scenes)
        if trained == 0:
            return [self._train_job(0)]
        if trained > self.spec.rounds:
            return []
        if labelled_rounds < trained:  # round `trained - 1`'s detector labels the captures
            return self._register_jobs(trained - 1)
        return [self._train_job(trained)]

    def accept(self, row: JobRow, payload: bytes) -> Accepted:
        if row.kind in (SIMULATE, RENDER):
            return self.synthetic.accept(row, payload)
        try:
            if row.kind == TRAIN:
                res, summary = train_result(row, payload)
                round_topic = ("/selflearn/round", pbm.RoundReport(round=row.index, summary_json=json.dumps(summary)))
                return train_accepted(res, after_scenes_ns(self.cfg.num_scenes, row.index), row.index, [round_topic])
            if row.kind == REGISTER:
                out = pbm.RegisterOutput.FromString(payload)
                capture_scene = row.index % ROUND_STRIDE
                return accept_register(row, out, Path(self.spec.captures), capture_scene, self.capture_scenes.get(capture_scene, []),
                                       self.cfg.class_names)
        except DecodeError:
            raise
        except Exception as exc:  # protobuf raises its own DecodeError and others
            raise DecodeError(f"{row.kind} output of {row.job_id} does not decode: {exc}") from exc
        raise DecodeError(f"no self-learn stage for kind {row.kind!r}")


def round_report(folder: Path, spec: SelfLearnSpec, class_names: list[str]) -> dict[str, Any]:
    """Per round: the detector's success on the held-out split, and what its boxes labelled:
    kept/rejected poses, auto-label precision and recall against the captures' ground truth
    (visible boxes, IoU > 0.5), pose success (< 5 cm, < 15 deg) where the captures have 6D poses."""
    import numpy as np

    from factory.geometry.labels import match_boxes
    from factory.geometry.registration import pose_errors, pose_success
    from factory.metrics import bootstrap_difference
    from factory.store.dataset import read_views
    from factory.store.reader import iter_messages

    rounds: dict[int, dict[str, Any]] = {}
    for m in iter_messages(folder, {"/selflearn/round"}):
        s = json.loads(m.message.summary_json)
        ev = s.get("evaluation", {})
        rounds[m.message.round] = {"round": m.message.round, "train_images": s.get("images"), "steps": s.get("steps"),
                                   "holdout_success": ev.get("success_rate"), "holdout_AP50": ev.get("AP50"),
                                   "holdout_objects": ev.get("objects"), "holdout_per_image": ev.get("per_image")}
    truth = read_views(Path(spec.captures))
    labelled = read_views(folder)
    gt_poses: dict[tuple[int, str], dict[int, np.ndarray]] = {}  # (scene, class) -> instance -> pose (every view has them)
    for (s, _), v in truth.items():
        T_wc = np.asarray(v.labels.T_world_cam).reshape(4, 4)
        for o in v.labels.objects:
            if (T_cam_obj := label_pose(o)) is not None:
                gt_poses.setdefault((s, o.class_name), {})[o.instance_id] = T_wc @ T_cam_obj
    for r, row in rounds.items():
        kept = rejected = pose_ok = pose_n = tp = n_auto = n_gt = 0
        for m in iter_messages(folder, {"/register/objects"}):
            scene = scene_of(m.log_time_ns)
            if scene // ROUND_STRIDE - 1 != r or m.message.views_with_box == 0:
                continue
            o = m.message
            kept += o.accepted
            rejected += not o.accepted
            key = (scene % ROUND_STRIDE, o.class_name)
            if o.accepted and key in gt_poses:  # against the nearest instance of its class
                T = np.asarray(o.T_world_obj).reshape(4, 4)
                rot, trans = min((pose_errors(T, g) for g in gt_poses[key].values()), key=lambda e: e[1])
                pose_ok += pose_success(rot, trans)
                pose_n += 1
        for (s, vi), v in truth.items():
            auto = labelled.get((label_scene(r, s), vi))
            gt = [(o.class_name, box_from_proto(o.visible_box)) for o in v.labels.objects if o.px_count_visib > 0 and o.class_name in class_names]
            got = [(o.class_name, box_from_proto(o.visible_box)) for o in (auto.labels.objects if auto else []) if o.px_count_visib > 0]
            n_gt += len(gt)
            n_auto += len(got)
            tp += len(match_boxes(gt, got, 0.5))  # one to one: two instances of a class each need their own label
        if kept + rejected == 0 and not any(label_scene(r, s) in {k[0] for k in labelled} for s in {k[0] for k in truth}):
            continue  # the last round's detector labels nothing: it is only evaluated
        row.update({"poses_kept": kept, "poses_rejected": rejected, "auto_labels": n_auto,
                    "label_precision": tp / n_auto if n_auto else None, "label_recall": tp / n_gt if n_gt else None,
                    "pose_success": pose_ok / pose_n if pose_n else None, "poses_with_truth": pose_n})
    first = rounds.get(min(rounds)) if rounds else None
    for r, row in rounds.items():  # each round against the synthetic-only detector, on the same held-out views
        if first is not None and r != first["round"] and row["holdout_per_image"] and first["holdout_per_image"]:
            row["lift"] = bootstrap_difference(row["holdout_per_image"], first["holdout_per_image"])
    return {"run": folder.name, "captures": Path(spec.captures).name, "holdout": Path(spec.holdout).name,
            "rounds": [rounds[r] for r in sorted(rounds)]}


def write_round_report(report: dict[str, Any], out: Path) -> list[Path]:
    """selflearn.md, selflearn.json and selflearn.png (held-out success per round)."""
    import cv2
    import numpy as np

    def f(x: Any) -> str:
        return "-" if x is None else (f"{x:.3f}" if isinstance(x, float) else str(x))

    cols = ("round", "train_images", "holdout_success", "holdout_AP50", "poses_kept", "poses_rejected", "auto_labels",
            "label_precision", "label_recall", "pose_success")
    lines = [f"# Self-learning on {report['captures']} (held out: {report['holdout']})", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(f(r.get(c)) for c in cols) + " |" for r in report["rounds"]]
    lifts = [(r["round"], r["lift"]) for r in report["rounds"] if r.get("lift")]
    if lifts:
        lines += ["", "Held-out success against round 0 (95% paired bootstrap over the held-out views):", ""]
        lines += [f"- round {k}: {d['difference']:+.3f} ({d['low']:+.3f} .. {d['high']:+.3f}, {d['frames']} views)" for k, d in lifts]
    (out / "selflearn.md").write_text("\n".join(lines) + "\n")
    (out / "selflearn.json").write_text(json.dumps(report, indent=2))
    img = np.full((260, 80 + 90 * max(1, len(report["rounds"])), 3), 255, np.uint8)
    for i, r in enumerate(report["rounds"]):
        v = r.get("holdout_success") or 0.0
        x = 60 + 90 * i
        cv2.rectangle(img, (x, 220 - int(200 * v)), (x + 60, 220), (200, 120, 40), -1)
        cv2.putText(img, f"r{r['round']} {v:.2f}", (x, 245), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        if r.get("lift") and report["rounds"][0].get("holdout_success") is not None:  # its 95% interval, from round 0's success
            base = report["rounds"][0]["holdout_success"]
            lo, hi = (220 - int(200 * min(1.0, max(0.0, base + r["lift"][k]))) for k in ("low", "high"))
            cv2.line(img, (x + 30, lo), (x + 30, hi), (0, 0, 0), 1)
            for y in (lo, hi):
                cv2.line(img, (x + 24, y), (x + 36, y), (0, 0, 0), 1)
    cv2.putText(img, "held-out success (IoU > 0.5)", (10, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(out / "selflearn.png"), img)
    return [out / "selflearn.md", out / "selflearn.json", out / "selflearn.png"]
