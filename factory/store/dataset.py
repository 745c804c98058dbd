"""A run folder as a dataset: index, samples, summary statistics (works while being written)."""

from __future__ import annotations

import json
import re
import sqlite3
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from factory.store.reader import iter_messages, read_metadata, shards
from schemas import physim_pb2 as pbm

VIEW_TOPIC = re.compile(r"^/cam(\d+)/(rgb|depth|mask|labels)$")


def read_index(folder: Path) -> dict[str, Any]:
    scenes: dict[int, set[int]] = defaultdict(set)
    for m in iter_messages(folder, decode=False):
        hit = VIEW_TOPIC.match(m.topic)
        if hit and hit.group(2) == "labels":
            lab = pbm.ViewLabels.FromString(m.data)
            scenes[lab.scene_index].add(lab.view_index)
    names = json.loads(read_metadata(folder).get("physim.run", {}).get("class_names", "[]"))
    return {"scenes": {str(k): sorted(v) for k, v in sorted(scenes.items())}, "class_names": names}


def read_views(folder: Path, scene: int | None = None) -> dict[tuple[int, int], pbm.ViewImages]:
    """Every stored view (or one scene's) as ViewImages, keyed by (scene, view)."""
    from factory.store.channels import scene_log_time_ns

    want_ns = None if scene is None else scene_log_time_ns(scene)
    parts: dict[tuple[int, int], dict[str, Any]] = defaultdict(dict)
    ranged = {} if want_ns is None else {"start_ns": want_ns, "end_ns": want_ns + 1}
    for m in iter_messages(folder, decode=False, **ranged):
        hit = VIEW_TOPIC.match(m.topic)
        if not hit:
            continue
        scene_index = m.log_time_ns // 1_000_000_000 - 1
        parts[(scene_index, int(hit.group(1)))][hit.group(2)] = m.data
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    out = {}
    for key, p in sorted(parts.items()):
        if len(p) < 4:
            continue
        out[key] = pbm.ViewImages(
            view_index=key[1], rgb_png=CompressedImage.FromString(p["rgb"]).data,
            depth_mm=RawImage.FromString(p["depth"]).data, mask=RawImage.FromString(p["mask"]).data,
            labels=pbm.ViewLabels.FromString(p["labels"]),
        )
    return out


def read_view(folder: Path, scene: int, view: int) -> pbm.ViewImages | None:
    return read_views(folder, scene).get((scene, view))


def visibility_histogram(visib: list[float], bins: int = 10) -> list[int]:
    """Counts of visible objects' visible fraction in `bins` equal bins over [0, 1]."""
    import numpy as np

    return [int(c) for c in np.histogram(np.clip(visib, 0.0, 1.0), bins=bins, range=(0.0, 1.0))[0]]


def steps_distribution(steps: list[int], unsettled: int) -> dict[str, Any]:
    """Physics steps per simulated scene: median, 90th percentile, max, and the piles that ended
    at the step bound without coming to rest."""
    import numpy as np

    if not steps:
        return {"scenes": 0}
    a = np.asarray(steps)
    return {"scenes": len(steps), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "max": int(a.max()), "mean": float(a.mean()), "at_bound_unsettled": unsettled}


def summarize(folder: Path) -> dict[str, Any]:
    """What `factory inspect` reports."""
    channels: Counter[str] = Counter()
    schemas: dict[str, str] = {}
    scenes: set[int] = set()
    settled_scenes: set[int] = set()
    per_class_images: Counter[str] = Counter()
    per_class_instances: Counter[str] = Counter()
    low_vis = 0
    visib: list[float] = []
    dropped: Counter[str] = Counter()
    settled_objects = solved_cameras = reference_matches = 0  # test_distribution: cameras solved from reference poses
    settle_steps: list[int] = []
    unsettled = 0
    failures = []
    for m in iter_messages(folder):
        channels[m.topic] += 1
        schemas[m.topic] = m.schema
        if m.topic.endswith("/labels"):
            lab = m.message
            scenes.add(lab.scene_index)
            seen = set()
            for o in lab.objects:
                if o.px_count_visib > 0:
                    per_class_instances[o.class_name] += 1
                    seen.add(o.class_name)
                    if o.px_count_all > 0:  # a known visible fraction
                        visib.append(o.visib_fract)
                low_vis += int(o.low_visibility)
            per_class_images.update(seen)
        elif m.topic == "/scene_state":
            settled_scenes.add(m.message.scene_index)
            dropped.update(d.reason for d in m.message.dropped)
            settled_objects += sum(1 for o in m.message.objects if o.class_id != 0)  # not distractors
            if m.message.settle_steps:  # 0: a scene that was not simulated here (imports, reconfigured)
                settle_steps.append(m.message.settle_steps)
                unsettled += int(not m.message.settled)
            solved_cameras += m.message.solved_cameras
            reference_matches += m.message.reference_matches
        elif m.topic == "/failures":
            failures.append({"job_id": m.message.job_id, "attempts": m.message.attempts, "error": m.message.error})
    jobs = _job_counts(folder)
    recorded = {f["job_id"] for f in failures}
    failures += [f for f in _failed_jobs(folder) if f["job_id"] not in recorded]  # the job table knows every failed job
    meta = read_metadata(folder)
    return {
        "folder": str(folder),
        "shards": [p.name for p in shards(folder)],
        "channels": {t: {"messages": n, "schema": schemas[t]} for t, n in sorted(channels.items())},
        "scenes_settled": len(settled_scenes),
        "scenes_rendered": len(scenes),
        "images": channels.get("/cam0/rgb", 0) and sum(n for t, n in channels.items() if t.endswith("/rgb")),
        "images_per_class": dict(sorted(per_class_images.items())),
        "instances_per_class": dict(sorted(per_class_instances.items())),
        "mean_visib_fract": sum(visib) / len(visib) if visib else 0.0,
        "visib_fract_histogram": visibility_histogram(visib),
        "low_visibility_labels": low_vis,
        "dropped_objects": dict(dropped),
        "settled_objects": settled_objects,
        "settle_steps": steps_distribution(settle_steps, unsettled),
        "solved_cameras": solved_cameras,
        "reference_matches": reference_matches,
        "failed_jobs": failures,
        "jobs": jobs,
        "metadata": sorted(meta),
    }


def _query(folder: Path, sql: str) -> list[tuple[Any, ...]]:
    """Rows from the run's job table, read-only (the coordinator may be writing it)."""
    db = folder / "jobs.sqlite"
    if not db.is_file():
        return []
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return list(con.execute(sql))
    finally:
        con.close()


def _job_counts(folder: Path) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for kind, state, n in _query(folder, "SELECT kind, state, COUNT(*) FROM jobs GROUP BY kind, state"):
        out.setdefault(kind, {})[state] = n
    return out


def _failed_jobs(folder: Path) -> list[dict[str, Any]]:
    rows = _query(folder, "SELECT job_id, attempts, error FROM jobs WHERE state='failed' ORDER BY job_id")
    return [{"job_id": j, "attempts": a, "error": e} for j, a, e in rows]
