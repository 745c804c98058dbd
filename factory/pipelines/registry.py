"""A run continued from its folder alone: the configuration and the pipeline stored with it."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

from factory.errors import ConfigError
from factory.scene.spec import SceneConfig


def _meta(folder: Path) -> dict[str, str]:
    db = folder / "jobs.sqlite"
    if not db.is_file():
        raise ConfigError(str(folder), "--resume", "not a run folder (no jobs.sqlite)")
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return dict(con.execute("SELECT key, value FROM meta"))
    except sqlite3.OperationalError as exc:
        raise ConfigError(str(db), "meta", f"no stored pipeline: {exc}") from exc
    finally:
        con.close()


def stored_pipeline(folder: Path) -> tuple[SceneConfig, Any, dict[str, Path]]:
    """(configuration, pipeline, other runs to serve) of a run folder, as it was started."""
    from factory.pipelines.generate import GeneratePipeline
    from schemas import physim_pb2 as pbm

    meta = _meta(folder)
    if "pipeline_json" not in meta or "config_json" not in meta:
        raise ConfigError(str(folder / "jobs.sqlite"), "meta", "the run predates stored pipelines; restart it with its flags")
    spec = json.loads(meta["pipeline_json"])
    kind = spec.get("pipeline")
    if kind == "noop":
        raise ConfigError(str(folder), "--resume", "a noop benchmark run is not resumed")
    if kind == "generate":
        cfg = SceneConfig.from_json(meta["config_json"])
        refs = [pbm.ReferencePose(class_name=c, T_cam_obj=T) for c, T in spec.get("references", [])]
        return cfg, GeneratePipeline(cfg, spec.get("train_args_json"), generator=spec["generator"], references=refs), {}
    if kind == "label":
        from factory.pipelines.label import LabelPipeline, LabelSpec

        cfg = SceneConfig.from_json(json.dumps(json.loads(meta["config_json"])["config"]))
        model = Path(spec["model_run"]) if spec.get("model_run") else None
        views = tuple(spec["views"]) if spec.get("views") is not None else None
        pipe = LabelPipeline(cfg, LabelSpec(Path(spec["capture"]), spec["boxes"], model, spec["params"], views))
        return cfg, pipe, {Path(spec["capture"]).name: Path(spec["capture"]), **({model.name: model} if model else {})}
    if kind == "self-learn":
        from factory.pipelines.selflearn import SelfLearnPipeline, SelfLearnSpec

        cfg = SceneConfig.from_json(json.dumps(json.loads(meta["config_json"])["config"]))
        pipe = SelfLearnPipeline(cfg, spec["train_args_json"], SelfLearnSpec(Path(spec["captures"]), Path(spec["holdout"]),
                                                                               int(spec["rounds"]), spec["params"]))
        return cfg, pipe, pipe.serve_runs
    raise ConfigError(str(folder / "jobs.sqlite"), "pipeline_json", f"unknown pipeline {kind!r}")
