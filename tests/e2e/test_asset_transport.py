"""Assets over zenoh: jobs name meshes, materials, textures and collision files by sha256; a
worker that cannot see the configuration's files (a tmpfs mounted over them in its own mount
namespace) fetches them from the coordinator and makes the same dataset; a file changed on disk
after the run started is never served; the worker's cache is bounded."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from conftest import ROOT
from factory_helpers import dataset, env, free_endpoint, mesh_folder_config

from factory.coordinator import Coordinator
from factory.pipelines.generate import GeneratePipeline
from factory.queue.blobs import asset_key, resolve_spec
from factory.queue.session import make_config
from factory.scene.load import load_config


def _isolated_worker(endpoint: str, hidden: Path, cache: Path) -> subprocess.Popen:
    """A worker that sees an empty folder where the configuration's meshes are."""
    e = env()
    e["PHYSIM_CACHE"] = str(cache)
    inner = f"mount -t tmpfs none {hidden} && exec {sys.executable} -m factory.cli worker --connect {endpoint} --exit-when-done --id isolated"
    return subprocess.Popen(["unshare", "-m", "sh", "-c", inner], cwd=ROOT, env=e, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


needs_unshare = pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("unshare"), reason="needs root and unshare (mount namespaces)")


@needs_unshare
def test_a_worker_without_the_files_fetches_them_and_makes_the_same_dataset(tmp_path):
    meshes = mesh_folder_config(tmp_path)
    cfg = load_config(tmp_path / "fetched.toml")
    assert [len(o.files) for o in cfg.objects] == [4, 3]  # duck: obj, mtl, texture, collision
    endpoint = free_endpoint()
    cache = tmp_path / "worker-cache"
    with Coordinator(cfg, tmp_path / "remote", listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord:
        probe = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs none {meshes} && ls -A {meshes} | wc -l"],
                               capture_output=True, text=True, check=True)
        assert probe.stdout.strip() == "0"  # the isolated worker really sees no mesh
        worker = _isolated_worker(endpoint, meshes, cache)
        assert coord.wait(timeout_s=240), coord.status()
        _, err = worker.communicate(timeout=60)
        assert worker.returncode == 0, err[-3000:]
        st = coord.status()
        assert not st["failures"]
        assert st["assets"]["served"] == 7 and st["assets"]["bytes"] == sum(p.stat().st_size for p in meshes.iterdir())
    fetched = sorted(p.name for p in (cache / "fetched").rglob("*") if p.is_file() and not p.name.startswith("."))
    assert fetched == sorted(p.name for p in meshes.iterdir())
    # the same dataset as a worker reading its own copy of the files
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "local", listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord:
        e = env()
        e["PHYSIM_CACHE"] = str(tmp_path / "local-cache")
        w = subprocess.Popen([sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--exit-when-done", "--id", "local"],
                             cwd=ROOT, env=e, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        assert coord.wait(timeout_s=240)
        w.wait(timeout=60)
    assert dataset(tmp_path / "remote" / "fetched") == dataset(tmp_path / "local" / "fetched")


@needs_unshare
def test_a_file_changed_after_the_start_never_mixes_into_the_run(tmp_path):
    meshes = mesh_folder_config(tmp_path)
    cfg = load_config(tmp_path / "fetched.toml")
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], max_attempts=2, backoff_base_s=0.05, pipeline=GeneratePipeline(cfg)) as coord:
        with open(meshes / "soccerball.obj", "a") as f:
            f.write("# edited while the run was going\n")
        worker = _isolated_worker(endpoint, meshes, tmp_path / "cache")
        assert coord.wait(timeout_s=240)
        worker.communicate(timeout=60)
        st = coord.status()
        assert st["failures"] and all("sha256" in f["error"] or "refused" in f["error"] for f in st["failures"])
        assert st["rejected"].get("asset_unreadable", 0) >= 1
        assert st["images"] == 0
        # an unknown hash is an error reply, counted
        with zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
            replies = list(s.get(asset_key("fetched", "0" * 64), timeout=5.0))
        assert replies and replies[0].err is not None
        assert coord.status()["rejected"]["asset_unknown"] == 1


def test_the_worker_cache_is_bounded_and_checks_hashes(tmp_path, monkeypatch):
    meshes = mesh_folder_config(tmp_path)
    cfg = load_config(tmp_path / "fetched.toml")
    monkeypatch.setenv("PHYSIM_CACHE", str(tmp_path / "cache"))
    from factory.queue import blobs as assets

    root = tmp_path / "cache" / "fetched"
    root.mkdir(parents=True)
    duck, ball = (resolve_spec(o, None, "fetched", root) for o in cfg.objects)
    assert Path(duck.path).read_bytes() == (meshes / "duck.obj").read_bytes() and Path(duck.collision).name == "duck_vhacd.obj"
    assert hashlib.sha256(Path(ball.path).read_bytes()).hexdigest() == cfg.objects[1].files[0][1]
    # over the bound, the least recently used folder goes, never one the current config needs
    folders = sorted(root.iterdir(), key=lambda d: d.stat().st_mtime)
    os.utime(folders[0], (1, 1))
    assets._evict(root, keep={folders[1].name}, limit=1)
    assert [d.name for d in root.iterdir()] == [folders[1].name]
    # a file whose content is not the hash the job names is refused
    (meshes / "duck.mtl").write_text("newmtl x\n")
    shutil.rmtree(root)
    root.mkdir()
    with pytest.raises(Exception, match="sha256"):
        resolve_spec(cfg.objects[0], None, "fetched", root)
    assert not any(root.iterdir())  # nothing half-written
