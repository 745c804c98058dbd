"""The label pipeline: one `register` job per scene of a capture run; each result becomes a run
in the same layout as every other (views with auto labels, the capture's RGB and depth), plus
the fused clouds (foxglove.PointCloud), the registered poses and their scores."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Collection
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from factory.errors import ConfigError, DecodeError
from factory.geometry.registration import params_from_json
from factory.geometry.sampling import STAGE_REGISTER, job_seed
from factory.pipelines.base import Accepted
from factory.queue.jobs import REGISTER, JobRow, JobTable, NewJob, job_id
from factory.scene.spec import SceneConfig
from factory.store.channels import view_topics
from factory.store.layout import SECOND, scene_log_time_ns, scene_of
from factory.store.messages import box_from_proto
from schemas import physim_pb2 as pbm

if TYPE_CHECKING:
    from factory.sheet import DrawBox, LegendEntry

BOX_SOURCES = ("gt", "model")


@dataclass(frozen=True)
class LabelSpec:
    capture: Path  # the run folder of the captures
    boxes: str = "gt"  # gt | model
    model_run: Path | None = None  # boxes = model: a run holding a detector checkpoint
    params: dict[str, Any] | None = None  # RegisterParams fields
    views: tuple[int, ...] | None = None  # label only these view indices of each scene (None: every view)


def with_background(params_json: str) -> tuple[str, dict[str, Path]]:
    """Register params (JSON) that name their background scan by content too
    (`background_sha256`, from the file now), and the file by its sha256: the coordinator serves
    it as an asset, as remote register workers cannot read its disk. A file that cannot be read
    is a ConfigError before any job is made; one whose sha256 differs from one the params name
    already (a resumed run's scan, changed since) too."""
    p = params_from_json(params_json)
    if not p.background_cloud:
        return params_json, {}
    path = Path(p.background_cloud)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(str(path), "background_cloud", f"cannot be read ({exc.strerror or exc}): "
                          "--background names a scan of the empty surface (PLY)") from exc
    sha = hashlib.sha256(data).hexdigest()
    if p.background_sha256 and p.background_sha256 != sha:
        raise ConfigError(str(path), "background_sha256", f"the params name {p.background_sha256}, the file's is {sha} "
                          "(it changed since the run started)")
    return replace(p, background_sha256=sha).to_json(), {sha: path.resolve()}


def restart_params(params_json: str) -> dict[str, Any]:
    """Register params as a restart spec stores them: without the background's sha256, which is
    read from the file again (a changed file then differs in the run's configuration)."""
    return {k: v for k, v in json.loads(params_json).items() if k != "background_sha256"}


def label_config(cfg: SceneConfig, capture: Path, run_name: str) -> SceneConfig:
    """The configuration restricted to the modelled classes the capture shows, named after the run."""
    from factory.store.dataset import read_index
    from factory.store.reader import read_metadata

    names = json.loads(read_metadata(capture).get("physim.run", {}).get("class_names", "[]"))
    objects = tuple(o for o in cfg.objects if not names or o.class_name in names)
    if not objects:
        raise ConfigError(cfg.source, "objects", f"none of the capture's classes {names} has a model here")
    scenes = len(read_index(capture)["scenes"])
    return replace(cfg, name=run_name, objects=objects, num_scenes=max(1, scenes))


class LabelPipeline:
    """register jobs over the scenes of a capture run."""

    kinds: tuple[str, ...] = (REGISTER,)
    generator = "label"
    source = "auto"

    def __init__(self, cfg: SceneConfig, spec: LabelSpec) -> None:
        from factory.store.dataset import read_index
        from factory.store.reader import read_metadata

        if spec.boxes not in BOX_SOURCES:
            raise ConfigError("<args>", "--boxes", f"must be gt or model:TRAIN_RUN; got {spec.boxes!r}")
        if spec.boxes == "model" and spec.model_run is None:
            raise ConfigError("<args>", "--boxes", "model needs a training run: model:TRAIN_RUN")
        capture = Path(spec.capture)
        if not any(capture.glob("shard-*.mcap")):
            raise ConfigError(str(capture), "--on", "not a run folder (no shard-*.mcap)")
        self.cfg, self.spec = cfg, spec
        self.capture_name = capture.name
        self.model_name = Path(spec.model_run).name if spec.model_run else ""
        try:
            params_json = params_from_json(json.dumps(spec.params or {})).to_json()
        except (TypeError, ValueError) as exc:
            raise ConfigError("<args>", "register params", str(exc)) from exc
        self.params_json, self.asset_files = with_background(params_json)  # asset_files: sha256 -> file, served to workers

        self.scenes = {int(k): v for k, v in read_index(capture)["scenes"].items()}
        if not self.scenes:
            raise ConfigError(str(capture), "--on", "holds no views")
        label = {"capture": self.capture_name, "boxes": spec.boxes, "model_run": self.model_name, "params": json.loads(self.params_json)}
        if spec.views is not None:  # only then a field of the run's configuration: runs of every view read as before
            self.scenes = subset_views(self.scenes, spec.views, capture)
            label["views"] = sorted(set(spec.views))
        self.capture_meta = read_metadata(capture).get("physim.run", {})
        self.config_json = json.dumps({"label": label, "config": json.loads(cfg.to_json())}, sort_keys=True)

    def initial_jobs(self) -> list[NewJob]:
        cfg_json = self.cfg.to_json()
        return [NewJob(job_id(REGISTER, s), REGISTER, s, job_seed(self.cfg.seed, STAGE_REGISTER, s),
                       pbm.RegisterJob(capture_run=self.capture_name, scene_index=s, view_indices=views, boxes=self.spec.boxes,
                                       model_run=self.model_name, params_json=self.params_json, config_json=cfg_json).SerializeToString())
                for s, views in sorted(self.scenes.items())]

    def stage_jobs(self, table: JobTable) -> list[NewJob]:
        return []

    def total(self, kind: str) -> int:
        return len(self.scenes)

    def restart_spec(self) -> dict[str, Any]:
        """What, besides the configuration, rebuilds this pipeline on a restart (stored with the run)."""
        spec = {"pipeline": "label", "capture": str(Path(self.spec.capture).resolve()), "boxes": self.spec.boxes,
                "model_run": str(Path(self.spec.model_run).resolve()) if self.spec.model_run else None,
                "params": restart_params(self.params_json)}
        if self.spec.views is not None:  # only then: a run of every view restarts as it was stored
            spec["views"] = sorted(set(self.spec.views))
        return spec

    def scene_followups(self, scene: pbm.SceneState) -> list[NewJob]:
        return []  # no simulate stage: nothing follows a scene

    def accept(self, row: JobRow, payload: bytes) -> Accepted:
        if row.kind != REGISTER:
            raise DecodeError(f"no label pipeline stage for kind {row.kind!r}")
        try:
            out = pbm.RegisterOutput.FromString(payload)
        except Exception as exc:  # protobuf raises its own DecodeError
            raise DecodeError(f"register output of {row.job_id} does not decode: {exc}") from exc
        return accept_register(row, out, Path(self.spec.capture), row.index, self.scenes.get(row.index, []), self.cfg.class_names)


def subset_views(scenes: dict[int, list[int]], views: tuple[int, ...], capture: Path) -> dict[int, list[int]]:
    """Each scene's view indices restricted to `views`; a scene left without any has no job. A
    subset that keeps no view of the capture is a ConfigError."""
    keep = set(views)
    kept = {s: [v for v in vs if v in keep] for s, vs in scenes.items()}
    kept = {s: vs for s, vs in kept.items() if vs}
    if not kept:
        have = sorted({v for vs in scenes.values() for v in vs})
        raise ConfigError(str(capture), "views", f"{sorted(keep)} names none of the capture's view indices {have}")
    return kept


def accept_register(row: JobRow, out: pbm.RegisterOutput, capture: Path, capture_scene: int, want: list[int],
                    class_names: list[str]) -> Accepted:
    """A register result as store messages at scene `row.index`: each view with the capture's RGB
    and depth and the auto labels and mask; the poses with their scores; each object's cloud."""
    from factory.store.dataset import read_views

    if out.scene_index != capture_scene or sorted(v.view_index for v in out.views) != sorted(want):
        raise DecodeError(f"register output for scene {out.scene_index} views {[v.view_index for v in out.views]}; "
                          f"expected scene {capture_scene} views {want}")
    captured = read_views(capture, capture_scene)
    ns = scene_log_time_ns(row.index)
    topics: list[tuple[str, Any]] = []
    for v in out.views:
        src = captured.get((capture_scene, v.view_index))
        if src is None:
            raise DecodeError(f"capture {capture.name} has no scene {capture_scene} view {v.view_index}")
        w, h = src.labels.width, src.labels.height
        if len(v.mask) != 2 * w * h or v.labels.width != w or v.labels.height != h:
            raise DecodeError(f"view {v.view_index}: label mask does not match the capture's {w}x{h}")
        for o in v.labels.objects:
            if o.class_name not in class_names:
                raise DecodeError(f"view {v.view_index}: label of unknown class {o.class_name!r}")
        labels = pbm.ViewLabels()
        labels.CopyFrom(v.labels)
        labels.source = "auto"
        labels.scene_index = row.index
        view = pbm.ViewImages(view_index=v.view_index, rgb_png=src.rgb_png, depth_mm=src.depth_mm, mask=v.mask, labels=labels)
        topics.extend(view_topics(view, ns))
    for o in out.objects:
        if o.class_name not in class_names or len(o.cloud_xyz) % 12 or (o.T_world_obj and len(o.T_world_obj) != 16):
            raise DecodeError(f"registered object {o.class_name!r} is malformed")
        topics.append(("/register/objects", o))
        topic = f"/register/{o.class_name}/cloud" if o.instance <= 1 else f"/register/{o.class_name}/{o.instance}/cloud"
        topics.append((topic, point_cloud(np.frombuffer(o.cloud_xyz, "<f4").reshape(-1, 3), ns)))
    for b in out.boxes:
        topics.append(("/register/boxes", b))
    return Accepted(topics, ns, [])


def point_cloud(points: np.ndarray, ns: int, frame: str = "world") -> Any:
    """A foxglove.PointCloud of float32 x, y, z."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from google.protobuf.timestamp_pb2 import Timestamp

    pc = PointCloud(frame_id=frame, point_stride=12, data=np.ascontiguousarray(points, "<f4").tobytes())
    pc.timestamp.CopyFrom(Timestamp(seconds=ns // SECOND, nanos=ns % SECOND))
    for i, name in enumerate("xyz"):
        pc.fields.add(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
    pc.pose.orientation.w = 1.0
    return pc


LATER_FIELDS = ("segment_inside", "segment_inside_carved", "wall_share")  # not in the schema of older label runs


def object_row(o: Any, scene: int) -> dict[str, Any]:
    """One registered object's verdict and scores, as a label report lists it. `o`: a
    RegisteredObject as decoded from a run's MCAP, by the schema the run was written with: the
    checks that older workers did not record are None."""
    fields = o.DESCRIPTOR.fields_by_name
    row = {"scene": scene, "class": o.class_name, "instance": max(1, o.instance) if "instance" in fields else 1,  # 0 or none: older workers'
           "accepted": o.accepted, "reason": o.reason,
           "lcp": round(o.lcp, 3), "rmse_mm": round(o.rmse_m * 1000, 2), "box_agreement": round(o.box_agreement, 3),
           "depth_violation": round(o.depth_violation, 3), "surface_agreement": round(o.surface_agreement, 3), "box_inside": round(o.box_inside, 3),
           "segment_points": o.segment_points, "views_with_box": o.views_with_box, "cloud_points": o.cloud_points, "seconds": round(o.seconds, 3)}
    for name in LATER_FIELDS:
        row[name] = round(getattr(o, name), 3) if name in fields else None
    return row


def label_report(capture: Path, labelled: Path, class_names: list[str], min_iou: float = 0.5,
                 views: Collection[int] | None = None) -> dict[str, Any]:
    """Auto labels against the capture's own ground truth, where it has some: per (object, view)
    pair with a visible ground-truth box, the IoU of the auto visible box; per registered object
    its verdict and scores; and auto labels of classes without ground truth (false labels).
    `views`: only the capture's views of these indices (those a label run was asked for).
    `precision`: the share of auto labels of modelled classes that match a ground-truth box at
    IoU > `min_iou`; `share` (recall): the share of ground-truth pairs matched so."""
    from factory.geometry.labels import match_boxes
    from factory.store.dataset import read_views
    from factory.store.reader import iter_messages

    real = read_views(capture)
    if views is not None:
        keep = set(views)
        real = {k: v for k, v in real.items() if k[1] in keep}
    auto = read_views(labelled)
    pairs, hits, false_labels, labels = [], 0, 0, 0
    per_class: dict[str, list[int]] = {}
    for key, v in sorted(real.items()):
        gt = [(o.class_name, box_from_proto(o.visible_box)) for o in v.labels.objects if o.px_count_visib > 0]
        got = [(o.class_name, box_from_proto(o.visible_box)) for o in auto[key].labels.objects if o.px_count_visib > 0] if key in auto else []
        false_labels += sum(1 for c, _ in got if c not in {g for g, _ in gt})
        labels += sum(1 for c, _ in got if c in class_names)
        matched = {i: iou for i, _, iou in match_boxes(gt, got)}  # two instances of a class: each its own label
        for i, (c, _) in sorted(enumerate(gt), key=lambda x: (x[1][0], x[0])):
            if c not in class_names:
                continue
            iou = matched.get(i, 0.0)
            pairs.append({"scene": key[0], "view": key[1], "class": c, "iou": round(iou, 3)})
            hits += iou > min_iou
            per_class.setdefault(c, [0, 0])
            per_class[c][0] += iou > min_iou
            per_class[c][1] += 1
    objects = [object_row(m.message, scene_of(m.log_time_ns)) for m in iter_messages(labelled, {"/register/objects"})]
    return {"capture": capture.name, "pairs": len(pairs), "iou_over_0.5": hits, "share": hits / len(pairs) if pairs else 0.0,
            "labels": labels, "precision": hits / labels if labels else 0.0,
            "per_class": {c: {"hits": h, "pairs": n, "share": h / n} for c, (h, n) in sorted(per_class.items())},
            "false_labels": false_labels, "objects": objects, "pair_ious": pairs}


CAPTURE_BOX_COLOR = (40, 220, 40)
UNMODELLED_BOX_COLOR = (185, 185, 185)


def label_sheet_boxes(auto: pbm.ViewLabels, real: pbm.ViewLabels | None, modelled: set[str]) -> list[DrawBox]:
    """One view's boxes for labels.png: the capture's own boxes dashed (green, or grey and
    captioned "not modelled" for a class without a model: it never gets a label), then the auto
    labels' solid boxes captioned with class and visible fraction."""
    from factory.sheet import DrawBox, color_for

    bs = [DrawBox(box_from_proto(o.visible_box), "" if o.class_name in modelled else f"{o.class_name[:14]}: not modelled",
                  CAPTURE_BOX_COLOR if o.class_name in modelled else UNMODELLED_BOX_COLOR, dashed=True)
          for o in (real.objects if real else []) if o.px_count_visib > 0]
    bs += [DrawBox(box_from_proto(o.visible_box), f"{o.class_name[:14]} {o.visib_fract:.2f}", color_for(o.instance_id))
           for o in auto.objects if o.px_count_visib > 0]
    return bs


def label_sheet_legend(unmodelled: bool) -> list[LegendEntry]:
    from factory.sheet import LegendEntry, color_for

    legend = [LegendEntry("auto label (a colour per object, its mask tinted): class, visible fraction", color_for(1)),
              LegendEntry("the capture's own box of a modelled object", CAPTURE_BOX_COLOR, dashed=True)]
    if unmodelled:
        legend.append(LegendEntry("the capture's own box of an object with no model (never labelled)", UNMODELLED_BOX_COLOR, dashed=True))
    return legend


def label_sheet_png(capture: Path, labelled: Path, path: Path, scene: int | None = None, max_views: int = 16,
                    class_names: list[str] | None = None) -> Path:
    """The projected auto labels (tinted masks, solid boxes) over the real images, with the
    capture's ground-truth boxes dashed and a legend. `class_names`: the modelled classes (by
    default the labelled run's)."""
    from factory.sheet import label_sheet, write_png
    from factory.store.dataset import read_views
    from factory.store.messages import decode_rgb
    from factory.store.reader import read_metadata

    if class_names is None:
        class_names = json.loads(read_metadata(labelled).get("physim.run", {}).get("class_names", "[]"))
    real = read_views(capture, scene)
    auto = read_views(labelled, scene)
    rgbs, masks, boxes, titles = [], [], [], []
    modelled = set(class_names) or {o.class_name for v in real.values() for o in v.labels.objects}  # unknown: all
    unmodelled = False
    for key in sorted(auto)[:max_views]:
        a, r = auto[key], real.get(key)
        w, h = a.labels.width, a.labels.height
        rgbs.append(decode_rgb(a.rgb_png))
        masks.append(np.frombuffer(a.mask, "<u2").reshape(h, w))
        boxes.append(label_sheet_boxes(a.labels, r.labels if r else None, modelled))
        unmodelled |= any(o.class_name not in modelled and o.px_count_visib > 0 for o in (r.labels.objects if r else []))
        titles.append(f"scene {key[0]} view {key[1]}: {sum(1 for o in a.labels.objects if o.px_count_visib > 0)} auto labels")
    if not rgbs:
        raise ConfigError(str(labelled), "views", "no labelled views to draw")
    return write_png(path, label_sheet(rgbs, masks, boxes, titles, legend=label_sheet_legend(unmodelled)))
