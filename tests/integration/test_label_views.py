"""A label run of some of a capture's views (LabelSpec.views): its register jobs name only those
views, a scene left without any has no job, and the subset is part of the run's configuration,
kept by a restart from the folder and refused when a rerun names other views."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import table_config

from factory.coordinator import Coordinator
from factory.errors import ConfigError
from factory.pipelines.label import LabelPipeline, LabelSpec, label_config
from factory.pipelines.registry import stored_pipeline
from factory.scene.load import parse_config
from factory.store.layout import scene_log_time_ns
from factory.store.writer import ShardWriter
from schemas import physim_pb2 as pbm


def _capture(folder: Path, views: dict[int, list[int]]) -> Path:
    """A capture run whose scenes have these view indices (labels only: all a label pipeline
    reads before it makes jobs)."""
    w = ShardWriter(folder, metadata={"physim.run": {"run": folder.name, "class_names": json.dumps(["duck"])}})
    for s, vs in views.items():
        for v in vs:
            w.write(f"/cam{v}/labels", pbm.ViewLabels(scene_index=s, view_index=v, objects=[pbm.ObjectLabel(class_name="duck")]),
                    scene_log_time_ns(s))
        w.commit()
    w.finish()
    return folder


def _jobs(pipe: LabelPipeline) -> dict[int, list[int]]:
    return {j.index: list(pbm.RegisterJob.FromString(j.payload).view_indices) for j in pipe.initial_jobs()}


def test_a_label_run_of_some_views_names_only_those_and_a_restart_keeps_them(tmp_path: Path) -> None:
    capture = _capture(tmp_path / "cap", {0: [0, 1, 2, 3], 1: [0, 2], 2: [1, 3]})
    cfg = label_config(parse_config(table_config(name="lab")), capture, "fold1")
    assert _jobs(LabelPipeline(cfg, LabelSpec(capture))) == {0: [0, 1, 2, 3], 1: [0, 2], 2: [1, 3]}
    pipe = LabelPipeline(cfg, LabelSpec(capture, views=(2, 0)))
    assert _jobs(pipe) == {0: [0, 2], 1: [0, 2]} and pipe.total("register") == 2  # scene 2 shows neither view
    assert json.loads(pipe.config_json)["label"]["views"] == [0, 2]
    every = LabelPipeline(cfg, LabelSpec(capture))
    assert "views" not in json.loads(every.config_json)["label"] and "views" not in every.restart_spec()  # as before views existed
    Coordinator(cfg, tmp_path / "runs", listen=[], pipeline=pipe).close()
    cfg2, again, served = stored_pipeline(tmp_path / "runs" / "fold1")
    assert isinstance(again, LabelPipeline) and again.spec.views == (0, 2) and _jobs(again) == _jobs(pipe)
    assert served == {"cap": capture.resolve()}
    Coordinator(cfg2, tmp_path / "runs", listen=[], pipeline=again).close()  # the same views: the run goes on
    with pytest.raises(ConfigError, match=r"pipeline: this run was started with other pipeline settings: "
                                          r"views\[0\]: the run has 0, this command asks 1; views\[1\]: the run has 2, this command asks 3"):
        Coordinator(cfg, tmp_path / "runs", listen=[], pipeline=LabelPipeline(cfg, LabelSpec(capture, views=(1, 3))))


def test_views_that_name_none_of_the_capture_are_refused_before_any_job(tmp_path: Path) -> None:
    capture = _capture(tmp_path / "cap", {0: [0, 1]})
    cfg = label_config(parse_config(table_config(name="lab")), capture, "none")
    with pytest.raises(ConfigError, match=r"views: \[5, 7\] names none of the capture's view indices \[0, 1\]"):
        LabelPipeline(cfg, LabelSpec(capture, views=(7, 5)))
