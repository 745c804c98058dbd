"""At start: a run folder continues only with the configuration and pipeline it was started
with; shards cut short by a crash are repaired, jobs whose artifacts are stored are marked done,
leases of the previous process are void. Also the metadata every shard carries."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from factory import __version__
from factory.coordinator.common import CoordinatorStats, log
from factory.errors import ConfigError
from factory.pipelines.base import Pipeline
from factory.queue.jobs import DONE, SIMULATE, JobTable, job_id
from factory.scene.spec import SceneConfig
from factory.store.layout import is_complete, shards
from factory.store.reader import iter_messages, recover_shard
from schemas import physim_pb2 as pbm


def check_same_config(table: JobTable, pipeline: Pipeline, folder: Path) -> None:
    stored = table.get_meta("config_json")

    def essence(text: str) -> dict[str, Any]:  # where the file lives does not change the run
        d = without_nulls(json.loads(text))
        d.pop("source", None)
        return d

    generator = pipeline.generator
    spec = json.dumps(pipeline.restart_spec(), sort_keys=True)
    stored_spec = table.get_meta("pipeline_json")
    if stored is not None and stored_spec is not None and stored_spec != spec:
        differs = config_differences(json.loads(stored_spec), json.loads(spec))  # the fields, not two whole specs
        raise ConfigError(str(folder / "jobs.sqlite"), "pipeline",
                          f"this run was started with other pipeline settings: {'; '.join(differs) or spec}; continue it with "
                          f"`factory coordinator --resume {folder} --listen ...`")
    if stored_spec is None:
        table.set_meta("pipeline_json", spec)
    if stored is None:
        table.set_meta("config_json", pipeline.config_json)
        table.set_meta("generator", generator)
    elif essence(stored) != essence(pipeline.config_json) or (table.get_meta("generator") or "generate") != generator:
        was = {**essence(stored), "generator": table.get_meta("generator") or "generate"}
        differs = config_differences(was, {**essence(pipeline.config_json), "generator": generator})
        raise ConfigError(str(folder / "jobs.sqlite"), "config",
                          f"this run folder was started with a different configuration: {'; '.join(differs)}; "
                          "use another --runs folder or run name")


def without_nulls(value: Any) -> Any:
    """A configuration (as JSON) without its null fields: a field added to the configuration
    after a run was started is absent from the run's stored configuration, and its default is
    null (e.g. `reality.world_seed`), so the two mean the same run."""
    if isinstance(value, dict):
        return {k: without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [without_nulls(v) for v in value]
    return value


_ABSENT = object()


def config_differences(run: Any, asked: Any, path: str = "", most: int = 3) -> list[str]:
    """The first `most` fields in which two configurations (as JSON values) differ, e.g.
    `num_scenes: the run has 8, this command asks 4`."""
    if isinstance(run, dict) and isinstance(asked, dict):
        out: list[str] = []
        for k in sorted(set(run) | set(asked)):
            sub = f"{path}.{k}" if path else k
            out += config_differences(run.get(k, _ABSENT), asked.get(k, _ABSENT), sub, most - len(out)) if len(out) < most else []
        return out
    if isinstance(run, list) and isinstance(asked, list) and len(run) == len(asked):
        out = []
        for i, (a, b) in enumerate(zip(run, asked, strict=True)):
            out += config_differences(a, b, f"{path}[{i}]", most - len(out)) if len(out) < most else []
        return out
    if run == asked:
        return []

    def shown(v: Any) -> str:
        if v is _ABSENT:
            return "no such field"
        text = json.dumps(v)
        return text if len(text) <= 80 else f"{text[:77]}..."
    return [f"{path}: the run has {shown(run)}, this command asks {shown(asked)}"]


def recover_store(folder: Path, table: JobTable, pipeline: Pipeline, stats: CoordinatorStats) -> None:
    """Repair shards cut short by a crash; mark jobs whose artifacts are stored as done."""
    for path in shards(folder):
        if not is_complete(path):
            kept = recover_shard(path)
            stats.recovered_messages += kept
            log.warning("recovered %s: %d messages kept", path.name, kept)
    stored: dict[str, pbm.SceneState] = {}
    done_ids: set[str] = set()
    for m in iter_messages(folder, {"/provenance", "/scene_state"}):
        if m.topic == "/provenance":
            done_ids.add(m.message.job_id)
        else:  # as our own class (the store's decoder makes a class of its own from the schema)
            scene = pbm.SceneState.FromString(m.data)
            stored[job_id(SIMULATE, scene.scene_index)] = scene
    for jid in sorted(done_ids):
        row = table.get(jid)
        if row is None or row.state == DONE:
            continue
        followups = pipeline.scene_followups(stored[jid]) if row.kind == SIMULATE and jid in stored else []
        table.complete(jid, followups)
        stats.reconciled_jobs += 1
    released = table.release_all_leases()
    if released:
        log.warning("requeued %d jobs leased before the restart", released)


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"physim-factory": __version__}
    for pkg in ("pybullet", "eclipse-zenoh", "mcap", "numpy", "trimesh", "protobuf"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def run_metadata(cfg: SceneConfig, pipeline: Pipeline, run: str) -> dict[str, dict[str, str]]:
    """The MCAP metadata records of every shard of the run."""
    return {
        "physim.config": {"config_json": pipeline.config_json, "source": cfg.source},
        "physim.run": {"run": run, "seed": str(cfg.seed), "num_scenes": str(cfg.num_scenes),
                       "class_names": json.dumps(cfg.class_names), "source": pipeline.source,
                       "generator": pipeline.generator},
        "physim.versions": versions(),
    }
