"""`factory experiment selflearn-real` end to end at a tiny size: a `reality` capture of one
table-top pile seen by four cameras, two folds over its views. The synthetic detector is trained
once; each fold labels the views it does not hold out (a label run of those views only), retrains
on them (auto labels, and the capture's own boxes) and evaluates all three detectors on the
held-out views, which never reach a label run or a trainer."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from factory_helpers import factory, last_json, reality_pile

from factory.scene.load import load_config
from factory.store.dataset import read_views
from factory.store.reader import iter_messages

pytestmark = pytest.mark.slow

@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The configuration and a `reality` capture of it: one pile, four views with depth and exact labels."""
    objects = '[[objects]]\nbuiltin = "duck"\n[[objects]]\nbuiltin = "mug"\n[[objects]]\nbuiltin = "soccerball"'
    return reality_pile(tmp_path_factory.mktemp("selflearn-real"), "fourcam", 7, objects, 3)


def test_selflearn_real_two_folds(capture: tuple[Path, Path], tmp_path: Path) -> None:
    config, run = capture
    out = tmp_path / "xp"
    proc = factory("experiment", "selflearn-real", "--config", str(config), "--real", str(run), "--budget", "smoke",
                   "--folds", "2", "--steps", "4", "--scenes", "2", "--workers", "1", "--tta", "none", "--out", str(out),
                   timeout=600)
    report = last_json(proc.stdout)
    assert json.loads((out / "selflearn_real.json").read_text()) == report
    assert "## All views pooled" in (out / "selflearn_real.md").read_text()
    assert (out / "selflearn_real.png").stat().st_size > 5000
    assert "selflearn-real: fold 1: evaluating" in proc.stderr  # progress on the console
    views = read_views(run)
    assert len(views) == 4
    synthetic = report["synthetic"]
    assert synthetic["steps"] == 4 and synthetic["images"] == 8 and synthetic["data_run"]["failures"] == 0
    pooled_keys: set[str] = set()
    for f in report["per_fold"]:
        k = f["fold"]
        held = {f"0/{v}" for v in (k, k + 2)}
        assert f["held_out_views"] == [k, k + 2] and f["labelled_views"] == [1 - k, 3 - k]
        rows = f["rows"]
        assert [r["detector"] for r in rows] == ["synthetic", "auto", "gt"]
        for r in rows:  # every detector scored on the held-out views, one per-view entry each
            assert set(r["per_image"]) == held and r["images"] == 2
            assert r["objects"] == sum(n for _, n in r["per_image"].values()) > 0
            assert r["success_rate"] == pytest.approx(r["hits"] / r["objects"])
        assert rows[0]["model"] == "model-synthetic"  # the same synthetic detector in every fold
        assert [r["training"]["from"] for r in rows[1:]] == ["model-synthetic"] * 2 and rows[1]["training"]["steps"] == 2
        # the held-out views never reach the label run or a trainer
        labelled = {f"{s}/{v}" for s, v in read_views(Path(f["label_run"]))}
        assert labelled == {f"0/{v}" for v in f["labelled_views"]}
        assert set(rows[1]["training"]["capture_views"]) == labelled and set(rows[2]["training"]["capture_views"]) == labelled
        assert not held & labelled
        for name, d in f["differences"].items():
            assert d["frames"] == 2 and d["low"] - 1e-9 <= d["difference"] <= d["high"] + 1e-9, name
        registered = [m.message for m in iter_messages(Path(f["label_run"]), {"/register/objects"})]
        lab = f["labels"]
        assert lab["poses_kept"] + lab["poses_rejected"] == lab["registered"] == len(registered) > 0
        assert lab["poses_kept"] == sum(o.accepted for o in registered)
        assert 0 <= lab["precision"] <= 1 and 0 <= lab["recall"] <= 1 and lab["pairs"] > 0
        pooled_keys |= held
    pooled = report["pooled"]
    assert pooled_keys == {f"0/{v}" for v in range(4)}
    for i, r in enumerate(pooled["rows"]):
        assert set(r["per_image"]) == pooled_keys and r["images"] == 4
        assert r["objects"] == sum(f["rows"][i]["objects"] for f in report["per_fold"])
        assert r["AP50_mean"] == pytest.approx(sum(f["rows"][i]["AP50"] for f in report["per_fold"]) / 2)
    for d in pooled["differences"].values():
        assert d["frames"] == 4 and d["low"] - 1e-9 <= d["difference"] <= d["high"] + 1e-9
    assert pooled["labels"]["registered"] == sum(f["labels"]["registered"] for f in report["per_fold"])
    t = report["timing_s"]
    assert all(t[k] >= 0 for k in ("generate_s", "train_s", "label_s", "retrain_s", "evaluate_s")) and len(t["folds"]) == 2


def test_selflearn_real_refuses_bad_folds_before_any_run(capture: tuple[Path, Path], tmp_path: Path) -> None:
    config, run = capture
    for folds in ("1", "5"):  # below two; more folds than the capture's four views
        out = tmp_path / f"xp-{folds}"
        bad = factory("experiment", "selflearn-real", "--config", str(config), "--real", str(run), "--folds", folds,
                      "--out", str(out), check=False)
        assert bad.returncode == 2 and "--folds" in bad.stderr, bad.stderr[-500:]
        assert not out.exists()


def test_selflearn_real_refuses_a_capture_without_depth_or_the_configuration_s_classes(capture: tuple[Path, Path],
                                                                                        tmp_path: Path) -> None:
    from factory.errors import ConfigError
    from factory.experiments.selflearn_real import check_capture
    from factory.store.layout import scene_log_time_ns
    from factory.store.writer import ShardWriter
    from schemas import physim_pb2 as pbm

    config, run = capture
    cfg = load_config(config)
    assert [f.held_out for f in check_capture(cfg, run, 3)] == [(0, 3), (1,), (2,)]
    extra = tmp_path / "extra.toml"
    extra.write_text(config.read_text().replace('builtin = "soccerball"', 'builtin = "soccerball"\n[[objects]]\nbuiltin = "lego"'))
    with pytest.raises(ConfigError, match=r"objects: classes \['lego'\] are not in the capture fourcam-reality"):
        check_capture(load_config(extra), run, 2)
    flat = tmp_path / "flat"  # views with labels but no images
    w = ShardWriter(flat, metadata={"physim.run": {"run": "flat", "class_names": json.dumps(cfg.class_names)}})
    for v in range(2):
        w.write(f"/cam{v}/labels", pbm.ViewLabels(scene_index=0, view_index=v), scene_log_time_ns(0))
    w.commit()
    w.finish()
    with pytest.raises(ConfigError, match=r"--real: views without an image or depth \(0/0, 0/1\)"):
        check_capture(cfg, flat, 2)
