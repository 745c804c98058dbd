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
from factory_helpers import factory, free_endpoint, last_json, spawn_worker, wait_for

from factory.coordinator import Coordinator
from factory.experiments.importers import import_apc
from factory.pipelines.label import LabelPipeline, LabelSpec, label_config
from factory.scene.load import load_config
from factory.store.dataset import read_views
from factory.store.reader import iter_messages, read_metadata

CONFIG = ROOT / "examples" / "apc_shelf.toml"


@pytest.fixture(scope="module")
def capture(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("capture") / "apc-real"
    import_apc(shared_data / "apc" / "shelf-scene-0000", run)
    return run


@pytest.fixture(scope="module")
def labelled(capture: Path, shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("label") / "apc-auto"
    proc = factory("label", "--on", str(capture), "--config", str(CONFIG), "--boxes", "gt", "--out", str(out),
                   "--background", str(shared_data / "apc" / "bins" / "binB.ply"), timeout=600)
    return out, last_json(proc.stdout)


def _messages(folder: Path) -> Counter[str]:
    """Messages per topic, counted by an independent pass over every shard (a copy would show)."""
    return Counter(m.topic for m in iter_messages(folder, decode=False))


def test_label_writes_a_run_of_auto_labels_clouds_and_poses(capture: Path, labelled: tuple[Path, dict]) -> None:
    out, report = labelled
    assert report["summary"]["failures"] == 0
    assert report["pairs"] == 45 and report["share"] >= 0.9, report["per_class"]
    assert report["false_labels"] == 0
    assert [o["accepted"] for o in report["objects"]] == [True, True, True]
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


def test_a_killed_register_worker_changes_nothing(capture: Path, labelled: tuple[Path, dict], shared_data: Path,
                                                 tmp_path: Path) -> None:
    reference, _ = labelled
    params = {"method": "lcp-hypotheses", "background_cloud": str(shared_data / "apc" / "bins" / "binB.ply"),
              "background_T_world": json.loads(read_metadata(capture)["physim.run"]["T_world_bin"])}
    cfg = label_config(load_config(CONFIG), capture, "apc-auto")
    pipe = LabelPipeline(cfg, LabelSpec(capture, "gt", None, params))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path, listen=[endpoint], pipeline=pipe, serve_runs={capture.name: capture}, lease_s=30.0) as coord:
        victim = spawn_worker(endpoint, "victim", "--kinds", "register")
        wait_for(lambda: coord.table.get("register-000000").state == "leased", 120, "the register job leased", poll_s=0.01)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        wait_for(lambda: coord.table.get("register-000000").state != "leased", 10, "the job requeued")
        helper = spawn_worker(endpoint, "helper", "--kinds", "register")
        assert coord.wait(timeout_s=300)
        helper.wait(timeout=60)
        assert coord.table.get("register-000000").attempts == 2
    got, want = read_views(tmp_path / "apc-auto"), read_views(reference)
    assert sorted(got) == sorted(want)
    for key in want:
        assert got[key].labels.SerializeToString() == want[key].labels.SerializeToString()
        assert got[key].mask == want[key].mask
    assert _messages(tmp_path / "apc-auto") == _messages(reference)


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


def test_label_through_an_existing_router_with_a_remote_worker(capture: Path, labelled: tuple[Path, dict], shared_data: Path,
                                                              tmp_path: Path) -> None:
    """`--connect`: the label coordinator joins a router; a worker that knows only the router does the job."""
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
                                  "--connect", endpoint, "--workers", "0"], cwd=ROOT, env=env(), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        worker = spawn_worker(endpoint, "remote", "--kinds", "register", "--run", "apc-auto")
        try:
            stdout, stderr = label.communicate(timeout=300)
        finally:
            worker.kill()
    assert label.returncode == 0, stderr[-3000:]
    assert last_json(stdout)["share"] >= 0.9
    got, want = read_views(out), read_views(reference)
    assert sorted(got) == sorted(want)
    assert all(got[k].labels.SerializeToString() == want[k].labels.SerializeToString() for k in want)
