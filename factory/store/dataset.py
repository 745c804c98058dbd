"""A run folder as a dataset: index, samples, summary statistics (works while being written)."""

from __future__ import annotations

import json
import re
import sqlite3
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from factory.store.index import open_index
from factory.store.layout import is_complete, scene_log_time_ns, scene_of, shards
from factory.store.reader import iter_messages, iter_shard, read_metadata
from schemas import physim_pb2 as pbm

VIEW_TOPIC = re.compile(r"^/cam(\d+)/(rgb|depth|mask|labels)$")


def read_index(folder: Path) -> dict[str, Any]:
    """{"scenes": {scene: [views]}, "class_names": [...]}, from the persistent index (a scan of
    every shard where the folder has none)."""
    scenes: dict[int, set[int]] = defaultdict(set)
    index = open_index(folder)
    if index is not None:
        with index:
            scenes.update(index.views())
    else:
        for m in iter_messages(folder, decode=False):
            hit = VIEW_TOPIC.match(m.topic)
            if hit and hit.group(2) == "labels":
                lab = pbm.ViewLabels.FromString(m.data)
                scenes[lab.scene_index].add(lab.view_index)
    names = json.loads(read_metadata(folder).get("physim.run", {}).get("class_names", "[]"))
    return {"scenes": {str(k): sorted(v) for k, v in sorted(scenes.items())}, "class_names": names}


def _views(parts: dict[tuple[int, int], dict[str, bytes]]) -> dict[tuple[int, int], pbm.ViewImages]:
    """ViewImages of the views whose four messages (rgb, depth, mask, labels) are all there."""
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


def _parts(messages: Any) -> dict[tuple[int, int], dict[str, bytes]]:
    parts: dict[tuple[int, int], dict[str, bytes]] = defaultdict(dict)
    for topic, log_time_ns, data in messages:
        hit = VIEW_TOPIC.match(topic)
        if hit:
            parts[(scene_of(log_time_ns), int(hit.group(1)))][hit.group(2)] = data
    return parts


def read_views(folder: Path, scene: int | None = None) -> dict[tuple[int, int], pbm.ViewImages]:
    """Every stored view (or one scene's, through the index) as ViewImages, keyed by (scene, view)."""
    if scene is not None:
        return next(iter(read_scenes(folder, [scene])))[1]
    return _views(_parts((m.topic, m.log_time_ns, m.data) for m in iter_messages(folder, decode=False)))


def read_scenes(folder: Path, scenes: Iterable[int]) -> Iterator[tuple[int, dict[tuple[int, int], pbm.ViewImages]]]:
    """(scene, its views) of each scene asked for, in that order, read through one opening of
    the folder's index: only the chunks that hold each scene are read."""
    index = open_index(folder)
    try:
        yield from _read_scenes(folder, index, scenes)
    finally:
        if index is not None:
            index.close()


def read_scene_range(folder: Path, first: int, last: int) -> Iterator[tuple[int, dict[tuple[int, int], pbm.ViewImages]]]:
    """`read_scenes` of the stored scenes first..last, the index opened once for both."""
    index = open_index(folder)
    try:
        if index is not None:
            stored = sorted(index.views(first, last))
        else:
            stored = sorted(s for s in map(int, read_index(folder)["scenes"]) if first <= s <= last)
        yield from _read_scenes(folder, index, stored)
    finally:
        if index is not None:
            index.close()


def _read_scenes(folder: Path, index: Any, scenes: Iterable[int]) -> Iterator[tuple[int, dict[tuple[int, int], pbm.ViewImages]]]:

    for scene in scenes:
        ns = scene_log_time_ns(scene)
        if index is not None:
            found = ((t, lt, d) for t, lt, _, d in index.messages(ns, ns + 1))
        else:
            found = ((m.topic, m.log_time_ns, m.data) for m in iter_messages(folder, decode=False, start_ns=ns, end_ns=ns + 1))
        yield scene, _views(_parts(found))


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


SUMMARY_VERSION = 2  # 2: empty_scenes
VISIB_BINS = 10


def _shard_stats(path: Path) -> dict[str, Any]:
    """What `summarize` needs of one shard, in a form that adds up over shards (JSON-able).
    Images are counted, never decoded; labels, scene states and failures are parsed."""
    import numpy as np

    channels: Counter[str] = Counter()
    schemas: dict[str, str] = {}
    scenes: set[int] = set()
    settled: set[int] = set()
    per_class_images: Counter[str] = Counter()
    per_class_instances: Counter[str] = Counter()
    visib: list[float] = []
    dropped: Counter[str] = Counter()
    low_vis = settled_objects = solved = matches = unsettled = 0
    steps: list[int] = []
    failures = []
    empty: list[list[Any]] = []  # [scene, {reason: n}]: settled here, every object dropped
    for m in iter_shard(path, decode=False):
        channels[m.topic] += 1
        schemas[m.topic] = m.schema
        if m.topic.endswith("/labels"):
            lab = pbm.ViewLabels.FromString(m.data)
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
            st = pbm.SceneState.FromString(m.data)
            settled.add(st.scene_index)
            dropped.update(d.reason for d in st.dropped)
            kept = sum(1 for o in st.objects if o.class_id != 0)  # not distractors
            settled_objects += kept
            if st.settle_steps:  # 0: a scene that was not simulated here (imports, reconfigured)
                steps.append(st.settle_steps)
                unsettled += int(not st.settled)
                if not kept and st.dropped:
                    empty.append([st.scene_index, dict(Counter(d.reason for d in st.dropped))])
            solved += st.solved_cameras
            matches += st.reference_matches
        elif m.topic == "/failures":
            f = pbm.JobFailure.FromString(m.data)
            failures.append({"job_id": f.job_id, "attempts": f.attempts, "error": f.error})
    return {"channels": dict(channels), "schemas": schemas, "scenes": sorted(scenes), "settled_scenes": sorted(settled),
            "images_per_class": dict(per_class_images), "instances_per_class": dict(per_class_instances),
            "visib_sum": float(np.sum(np.asarray(visib, np.float64))) if visib else 0.0, "visib_n": len(visib),
            "visib_hist": visibility_histogram(visib, VISIB_BINS), "low_visibility": low_vis, "dropped": dict(dropped),
            "settled_objects": settled_objects, "settle_steps": steps, "unsettled": unsettled, "solved_cameras": solved,
            "reference_matches": matches, "failures": failures, "empty_scenes": empty}


def shard_stats(path: Path) -> dict[str, Any]:
    """`_shard_stats` of a shard; a finished shard's are kept beside it (`.<shard>.summary.json`,
    keyed by its size and mtime), so `factory inspect` reads each finished shard once: a
    100,000-view run is summarised from small files. A shard still being written is read."""

    if not is_complete(path):
        return _shard_stats(path)
    cache = path.with_name(f".{path.name}.summary.json")
    st = path.stat()
    key = [SUMMARY_VERSION, st.st_size, st.st_mtime_ns]
    try:
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:
            return cached["stats"]
    except (OSError, ValueError, KeyError, AttributeError):
        pass
    stats = _shard_stats(path)
    try:  # (a read-only run folder is summarised all the same, just not kept)
        tmp = cache.with_name(cache.name + ".tmp")
        tmp.write_text(json.dumps({"key": key, "stats": stats}))
        tmp.replace(cache)
    except OSError:
        pass
    return stats


def summarize(folder: Path) -> dict[str, Any]:
    """What `factory inspect` reports."""
    channels: Counter[str] = Counter()
    schemas: dict[str, str] = {}
    scenes: set[int] = set()
    settled_scenes: set[int] = set()
    per_class_images: Counter[str] = Counter()
    per_class_instances: Counter[str] = Counter()
    dropped: Counter[str] = Counter()
    hist = [0] * VISIB_BINS
    visib_sum, visib_n = 0.0, 0
    low_vis = settled_objects = solved_cameras = reference_matches = unsettled = 0
    settle_steps: list[int] = []
    failures: list[dict[str, Any]] = []
    empty_scenes: list[list[Any]] = []
    for path in shards(folder):
        s = shard_stats(path)
        empty_scenes += s["empty_scenes"]
        channels.update(s["channels"])
        schemas.update(s["schemas"])
        scenes.update(s["scenes"])
        settled_scenes.update(s["settled_scenes"])
        per_class_images.update(s["images_per_class"])
        per_class_instances.update(s["instances_per_class"])
        dropped.update(s["dropped"])
        hist = [a + b for a, b in zip(hist, s["visib_hist"], strict=True)]
        visib_sum += s["visib_sum"]
        visib_n += s["visib_n"]
        low_vis += s["low_visibility"]
        settled_objects += s["settled_objects"]
        settle_steps += s["settle_steps"]
        unsettled += s["unsettled"]
        solved_cameras += s["solved_cameras"]
        reference_matches += s["reference_matches"]
        failures += s["failures"]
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
        "mean_visib_fract": visib_sum / visib_n if visib_n else 0.0,
        "visib_fract_histogram": hist,
        "low_visibility_labels": low_vis,
        "dropped_objects": dict(dropped),
        "settled_objects": settled_objects,
        "empty_scenes": sorted(empty_scenes, key=lambda e: e[0]),  # [scene, {reason: n}]: simulated scenes that kept no object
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
