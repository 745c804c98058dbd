"""`factory label` end to end on the real APC scene: register jobs through a coordinator and
worker processes that read the capture through the store API; a killed register worker
changes nothing."""

from __future__ import annotations

import json
import signal
from collections import Counter
from pathlib import Path

import pytest
from conftest import ROOT
from factory_helpers import apc_capture_and_labels, factory, free_endpoint, last_json, spawn_worker, wait_for

from factory.store.dataset import read_views
from factory.store.reader import iter_messages, read_metadata

CONFIG = ROOT / "examples" / "apc_shelf.toml"


@pytest.fixture(scope="module")
def capture(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The imported APC scene, made once for the suite (read only)."""
    return apc_capture_and_labels(tmp_path_factory, shared_data)[0]


@pytest.fixture(scope="module")
def labelled(capture: Path, shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """`factory label --boxes gt` of the APC scene, made once for the suite (test_experiment reads it too)."""
    _, out, report = apc_capture_and_labels(tmp_path_factory, shared_data)
    return out, report


def _messages(folder: Path) -> Counter[str]:
    """Messages per topic, counted by an independent pass over every shard (a copy would show)."""
    return Counter(m.topic for m in iter_messages(folder, decode=False))


def test_label_writes_a_run_of_auto_labels_clouds_and_poses(capture: Path, labelled: tuple[Path, dict]) -> None:
    out, report = labelled
    assert report["summary"]["failures"] == 0
    assert report["pairs"] == 45 and report["share"] >= 0.9, report["per_class"]
    assert report["false_labels"] == 0
    assert [o["accepted"] for o in report["objects"]] == [True, True, True]
    for o in report["objects"]:  # the checks' numbers, as the register worker recorded them: inside the bin, the cloud inside the pose
        assert o["wall_share"] <= 0.05 and max(o["segment_inside"], o["segment_inside_carved"]) > 0.75, o
    views = read_views(out)
    real = read_views(capture)
    assert sorted(views) == sorted(real)  # every capture view, under its own index
    for key, v in views.items():
        assert v.labels.source == "auto" and v.labels.view_index == key[1]
        assert v.rgb_png == real[key].rgb_png and v.depth_mm == real[key].depth_mm
        assert "i_am_a_bunny_book" not in {o.class_name for o in v.labels.objects}
    counts = _messages(out)
    for c in ("creativity_chenille_stems", "kleenex_tissue_box", "laugh_out_loud_joke_book"):
        assert counts[f"/register/{c}/cloud"] == 1
    assert counts["/register/objects"] == 3 and counts["/cam0/labels"] == 1
    clouds = [m for m in iter_messages(out, {"/register/kleenex_tissue_box/cloud"})]
    assert clouds[0].schema == "foxglove.PointCloud" and len(clouds[0].message.data) > 12 * 500
    meta = read_metadata(out)["physim.run"]
    assert meta["source"] == "auto" and json.loads(meta["class_names"]) == [
        "creativity_chenille_stems", "kleenex_tissue_box", "laugh_out_loud_joke_book"]
    assert (out / "labels.png").stat().st_size > 100_000 and (out / "label_report.json").is_file()


def test_label_refuses_bad_input_before_any_job(capture: Path, tmp_path: Path) -> None:
    bad = factory("label", "--on", str(tmp_path / "nothing"), "--config", str(CONFIG), "--out", str(tmp_path / "x"), check=False)
    assert bad.returncode != 0 and "nothing" in bad.stdout + bad.stderr
    bad = factory("label", "--on", str(capture), "--config", str(CONFIG), "--out", str(tmp_path / "y"), "--param", "min_lcp=3",
                  check=False)
    assert bad.returncode != 0 and "min_lcp" in bad.stdout + bad.stderr
    bad = factory("label", "--on", str(capture), "--config", str(CONFIG), "--out", str(tmp_path / "z"), "--boxes", "model:",
                  check=False)
    assert bad.returncode != 0 and "model" in bad.stdout + bad.stderr
    assert not (tmp_path / "y").exists() or not any((tmp_path / "y").glob("shard-*.mcap"))


def _job(db: Path, job_id: str) -> tuple[str, int] | None:
    """(state, attempts) of a job in a run's job table, read beside its coordinator (None before it exists)."""
    import sqlite3

    if not db.is_file():
        return None
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as con:
        try:
            row = con.execute("SELECT state, attempts FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        except sqlite3.OperationalError:  # the table not made yet
            return None
    return (row[0], row[1]) if row else None


def test_a_remote_worker_killed_mid_job_through_a_router_changes_nothing(capture: Path, labelled: tuple[Path, dict],
                                                                          shared_data: Path, tmp_path: Path) -> None:
    """`--connect`: the label coordinator joins a router, and workers that know only the router do
    the job; the first is killed (-9) while it holds the register job's lease, the job is
    requeued, and a second worker's labels are the labels of the run without the kill."""
    import subprocess
    import sys

    import zenoh
    from factory_helpers import env

    from factory.queue.session import make_config

    reference, _ = labelled
    endpoint = free_endpoint()
    with zenoh.open(make_config(mode="router", listen=[endpoint])):
        out = tmp_path / "apc-auto"
        label = subprocess.Popen([sys.executable, "-m", "factory.cli", "label", "--on", str(capture), "--config", str(CONFIG),
                                  "--out", str(out), "--background", str(shared_data / "apc" / "bins" / "binB.ply"),
                                  "--connect", endpoint, "--workers", "0", "--lease-s", "30"], cwd=ROOT, env=env(),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        helper = None
        victim = spawn_worker(endpoint, "victim", "--kinds", "register", "--run", "apc-auto")
        try:
            wait_for(lambda: (_job(out / "jobs.sqlite", "register-000000") or ("",))[0] == "leased", 180,
                     "the register job leased", poll_s=0.02)
            victim.send_signal(signal.SIGKILL)
            victim.wait()
            helper = spawn_worker(endpoint, "helper", "--kinds", "register", "--run", "apc-auto")
            stdout, stderr = label.communicate(timeout=300)
        finally:
            for w in (victim, helper):
                if w is not None:
                    w.kill()
            label.kill()
    assert label.returncode == 0, stderr[-3000:]
    assert last_json(stdout)["share"] >= 0.9
    assert _job(out / "jobs.sqlite", "register-000000") == ("done", 2)
    got, want = read_views(out), read_views(reference)
    assert sorted(got) == sorted(want)
    for key in want:
        assert got[key].labels.SerializeToString() == want[key].labels.SerializeToString()
        assert got[key].mask == want[key].mask
    assert _messages(out) == _messages(reference)


def test_the_auto_labelled_run_exports_to_bop_and_yolo(labelled: tuple[Path, dict], tmp_path: Path) -> None:
    """The auto labels of the real APC scene, as the formats read them: BOP with the configuration's
    models, the registered poses, and `bbox_obj` that re-projecting those models gives; YOLO boxes
    within a pixel of the labels' visible boxes."""
    import numpy as np
    from format_readers import projected_box, read_bop, read_yolo, yolo_box

    from factory.cli import main
    from factory.store import open_run

    out, _ = labelled
    r = open_run(out)
    assert main(["export", "bop", str(out), str(tmp_path / "bop")]) == 0
    bop = read_bop(tmp_path / "bop", "train")
    assert bop["classes"] == {i + 1: n for i, n in enumerate(r.class_names)} and len(bop["models"]) == 3
    reprojected = 0
    for view in r:
        img = bop["scenes"][view.scene][view.view]
        np.testing.assert_array_equal(img["K"], view.K)
        assert len(img["objects"]) == len(view.objects) >= 2
        for o, b in zip(view.objects, img["objects"], strict=True):
            assert bop["classes"][b["obj_id"]] == o.class_name != "i_am_a_bunny_book"
            np.testing.assert_allclose(b["R"], o.T_cam_obj[:3, :3], atol=1e-6)
            np.testing.assert_allclose(b["t_mm"] / 1000.0, o.T_cam_obj[:3, 3], atol=1e-6)
            assert b["px_count_visib"] == o.px_count_visib == int(b["mask_visib"].sum())
            if b["bbox_obj"] != [-1, -1, -1, -1]:
                box = projected_box(bop["models"][b["obj_id"]], b["R"], b["t_mm"], img["K"])
                np.testing.assert_allclose(b["bbox_obj"], box, atol=2.0)
                reprojected += 1
    assert reprojected >= 40
    assert main(["export", "yolo", str(out), str(tmp_path / "yolo")]) == 0
    data, images = read_yolo(tmp_path / "yolo")
    boxes = 0
    for view in r:
        im, rows = images[f"scene{view.scene:06d}_view{view.view:02d}"]
        h, w = im.shape[:2]
        objs = [o for o in view.objects if o.px_count_visib > 0]
        assert len(rows) == len(objs)
        for o, (cls, cx, cy, bw, bh) in zip(objs, rows, strict=True):
            assert data["names"][int(cls)] == o.class_name
            np.testing.assert_allclose(yolo_box(cx, cy, bw, bh, w, h), o.visible_box, atol=1.0)
            boxes += 1
    assert boxes >= 40
