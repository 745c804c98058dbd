"""The Table I experiment end to end at the smoke budget, on the real LM-O frames."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROOT
from factory_helpers import apc_capture_and_labels, factory, last_json

from factory.experiments.table1 import matches_reference
from factory.geometry.transforms import make_transform

pytestmark = pytest.mark.slow


def test_pose_matching_thresholds():
    Rz = lambda deg: np.array([[np.cos(np.radians(deg)), -np.sin(np.radians(deg)), 0],  # noqa: E731
                               [np.sin(np.radians(deg)), np.cos(np.radians(deg)), 0], [0, 0, 1]])
    ref = [make_transform(np.eye(3), np.array([0.1, 0.0, 0.8]))]
    assert matches_reference(make_transform(Rz(10), np.array([0.13, 0.0, 0.8])), ref)
    assert not matches_reference(make_transform(Rz(20), np.array([0.1, 0.0, 0.8])), ref)
    assert not matches_reference(make_transform(np.eye(3), np.array([0.1, 0.06, 0.8])), ref)


def test_table1_smoke(shared_data, tmp_path, monkeypatch):
    real = tmp_path / "lmo-real"
    # the first 6 of the 40 real frames: the machinery is the same, the evaluations a seventh as long
    imported = last_json(factory("import", "bop", str(shared_data / "lmo"), "--scene", "000002", "--out", str(real),
                                 "--frames", "6").stdout)
    assert imported["views"] == 6
    out = tmp_path / "table1"
    proc = factory("experiment", "table1", "--config", str(ROOT / "examples" / "lmo.toml"), "--real", str(real),
                   "--budget", "smoke", "--steps", "4", "--out", str(out), "--tta", "none", "--workers", "1",
                   timeout=900)  # one worker: the CPU is the suite's
    report = last_json(proc.stdout)
    methods = [r["method"] for r in report["rows"]]
    assert methods == ["uniform", "physics", "physics_light", "test_distribution"]
    r = report["rows"][0]
    sizes = {r["training_images"] for r in report["rows"]}
    assert len(sizes) == 1 and sizes.pop() > 0  # equal-size training sets
    evaluated = set()
    for r in report["rows"]:  # the table says what each detector's own evaluation measured
        ev = json.loads((out / f"eval-{r['method']}" / "report.json").read_text())
        evaluated.add(ev["objects"])
        assert r["success_rate"] == pytest.approx(ev["hits"] / ev["objects"])
        assert r["AP50"] == pytest.approx(ev["AP50"]) and np.isfinite(r["final_loss"])
    # every detector is scored on the same real objects: the imported ones a detector can be asked for
    assert len(evaluated) == 1 and 0.9 * imported["objects"] <= evaluated.pop() <= imported["objects"]
    assert json.loads((out / "table1.json").read_text())["rows"] == report["rows"]
    assert "| physics_light |" in (out / "table1.md").read_text()
    assert (out / "table1.png").stat().st_size > 5000
    for m in methods:
        assert (out / f"eval-{m}" / "report.json").is_file() and (out / f"eval-{m}" / "detections.png").is_file()
        # every training set is a run of the factory: job table, MCAP shards, its generator in the metadata
        assert (out / "data" / f"lmo-{m}" / "jobs.sqlite").is_file()
        assert report["data_runs"][m]["failures"] == 0 and report["data_runs"][m]["images"] == r["training_images"]
    assert report["data_runs"]["test_distribution"]["reference_matches"] > 0
    assert report["data_runs"]["test_distribution"]["solved_cameras"] > 0
    d = report["differences"]["physics - uniform"]
    assert d["low"] <= d["difference"] <= d["high"] and d["frames"] == 6
    assert "95% bootstrap" in (out / "table1.md").read_text() and report["best"] in methods
    assert set(report["timing_s"]["physics"]) == {"generate_s", "train_s", "evaluate_s"}
    assert report["tta"] == "none" and "test-time augmentation: none" in (out / "table1.md").read_text()
    assert report["render_backend"] == "auto" and "render backend: auto" in (out / "table1.md").read_text()
    # one detector evaluated again with the default test-time augmentation (flip): nothing generated or trained anew
    db = out / "data" / "lmo-physics" / "jobs.sqlite"
    stamp = db.stat().st_mtime_ns
    again = last_json(factory("experiment", "table1", "--config", str(ROOT / "examples" / "lmo.toml"), "--real", str(real),
                              "--budget", "smoke", "--steps", "4", "--out", str(out), "--evaluate-only", "--methods", "physics", timeout=600).stdout)
    assert again["tta"] == "flip" and db.stat().st_mtime_ns == stamp
    assert "test-time augmentation: flip" in (out / "table1.md").read_text()
    assert [r["method"] for r in again["rows"]] == ["physics"]
    for a, b in zip([r for r in report["rows"] if r["method"] == "physics"], again["rows"]):
        assert (a["method"], a["training_images"], a["final_loss"]) == (b["method"], b["training_images"], b["final_loss"])
        assert again["timing_s"][a["method"]]["train_s"] == report["timing_s"][a["method"]]["train_s"]
        ev = json.loads((out / f"eval-{a['method']}" / "report.json").read_text())
        assert ev["tta"] == "flip" and b["success_rate"] == pytest.approx(ev["hits"] / ev["objects"])
    assert again["data_runs"] == {"physics": report["data_runs"]["physics"]}
    empty = factory("experiment", "table1", "--config", str(ROOT / "examples" / "lmo.toml"), "--real", str(real),
                    "--budget", "smoke", "--out", str(tmp_path / "none"), "--evaluate-only", check=False)
    assert empty.returncode == 2 and "table1.json" in empty.stderr
    # --backend cycles: a generator that cannot draw with it is refused before any training set exists
    cy = tmp_path / "cycles"
    bad = factory("experiment", "table1", "--config", str(ROOT / "examples" / "lmo.toml"), "--real", str(real),
                  "--budget", "smoke", "--out", str(cy), "--backend", "cycles", "--methods", "uniform", check=False)
    assert bad.returncode == 2 and "render.backend" in bad.stderr and "uniform" in bad.stderr and not (cy / "data").exists()
    monkeypatch.setenv("PHYSIM_BLENDER_PYTHON", str(tmp_path / "no-such-python"))  # a host without Blender: refused by name
    bad = factory("experiment", "table1", "--config", str(ROOT / "examples" / "lmo.toml"), "--real", str(real),
                  "--budget", "smoke", "--out", str(cy), "--backend", "cycles", "--methods", "physics", check=False)
    assert bad.returncode == 2 and "--backend cycles" in bad.stderr and "no-such-python" in bad.stderr and not (cy / "data").exists()


def test_table1_reference_poses_come_from_another_run_when_asked(shared_data, tmp_path, tmp_path_factory):
    """--reference RUN: test_distribution aims at that run's 6D poses (the APC shelf scene has
    none of its own: a `factory label` run of it has them). A run without any is refused, by
    name, before any training set exists."""
    real, auto, _ = apc_capture_and_labels(tmp_path_factory, shared_data)  # the suite's one label run of the scene
    out = tmp_path / "t1"
    bad = factory("experiment", "table1", "--config", str(ROOT / "examples" / "apc_shelf.toml"), "--real", str(real),
                  "--budget", "smoke", "--out", str(out), check=False)
    assert bad.returncode == 2 and "--reference" in bad.stderr and str(real) in " ".join(bad.stderr.split()).replace(" ", "")
    assert not (out / "data").exists()
    # a label run of the scene has a pose per accepted object and view: test_distribution aims at those
    from dataclasses import replace

    from factory.pipelines.generate import load_reference_poses, make_pipeline
    from factory.scene.load import load_config

    poses = load_reference_poses(auto)
    assert {k: len(v) for k, v in poses.items()} == {"creativity_chenille_stems": 15, "kleenex_tissue_box": 15,
                                                     "laugh_out_loud_joke_book": 15}
    cfg = replace(load_config(ROOT / "examples" / "apc_shelf.toml"), num_scenes=1)
    _, pipe = make_pipeline(cfg, "test_distribution", reference_run=auto)
    assert len(pipe.references) == 45 and {r.class_name for r in pipe.references} == set(poses)
    # the capture has visible masks only: its visible fractions are not known, and the label
    # run's (every object's whole silhouette from its registered model) stand in, named
    from factory.experiments.table1 import _real_visibility

    alone = _real_visibility(real)
    assert alone["source"] is None and alone["mean"] is None
    stand_in = _real_visibility(real, auto)
    assert stand_in["source"] == "apc-auto" and sum(stand_in["histogram"]) == 45 and 0.5 < stand_in["mean"] <= 1.0
