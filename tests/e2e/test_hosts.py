"""Many hosts: network namespaces joined by veth links (a coordinator host, two worker hosts,
addresses only on those links), `factory coordinator --secure` and `factory worker` with TLS and
credentials, meshes that reach the worker hosts only through zenoh (a tmpfs hides the
configuration's mesh folder from each worker), and a partition of one worker host mid-run.
The dataset equals, byte for byte, the one a plain local run makes."""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from conftest import ROOT
from factory_helpers import dataset, env, factory, free_endpoint, last_json, mesh_folder_config, wait_for

from factory.coordinator import Coordinator
from factory.pipelines.generate import GeneratePipeline
from factory.scene.load import load_config

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("ip") or not shutil.which("unshare"),
                                reason="needs root, ip (netns, veth) and unshare")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def cluster():
    """Namespaces c (coordinator), w1, w2 (workers); links c-w1 on 10.211.1.0/24 and c-w2 on
    10.211.2.0/24, nothing else (no default route, no link to the host)."""
    tag = uuid.uuid4().hex[:6]
    ns = {h: f"physim-{h}-{tag}" for h in ("c", "w1", "w2")}
    try:
        for n in ns.values():
            _ip("netns", "add", n)
            _ip("-n", n, "link", "set", "lo", "up")
        for i, w in ((1, "w1"), (2, "w2")):
            a, b = f"pc{i}{tag}"[:15], f"pw{i}{tag}"[:15]
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "netns", ns["c"])
            _ip("link", "set", b, "netns", ns[w])
            _ip("-n", ns["c"], "addr", "add", f"10.211.{i}.1/24", "dev", a)
            _ip("-n", ns[w], "addr", "add", f"10.211.{i}.2/24", "dev", b)
            _ip("-n", ns["c"], "link", "set", a, "up")
            _ip("-n", ns[w], "link", "set", b, "up")
            ns[f"link-{w}"] = b
        yield ns
    finally:
        for h in ("c", "w1", "w2"):
            subprocess.run(["ip", "netns", "del", ns[h]], capture_output=True)


def _in(ns: str, *cmd: str, cache: Path | None = None, hide: Path | None = None, **kw) -> subprocess.Popen:  # type: ignore[no-untyped-def]
    e = env()
    if cache is not None:
        e["PHYSIM_CACHE"] = str(cache)
    line = " ".join(cmd)
    if hide is not None:  # its own mount namespace: an empty tmpfs over the configuration's meshes
        line = f"mount -t tmpfs none {hide} && exec {line}"
    return subprocess.Popen(["ip", "netns", "exec", ns, "unshare", "-m", "sh", "-c", line], cwd=ROOT, env=e,
                            stdin=subprocess.DEVNULL, **kw)


def _reference(tmp_path: Path, cfg) -> dict:  # type: ignore[no-untyped-def]
    """The same configuration, one local worker on loopback, no security."""
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "reference", listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord:
        e = env()
        e["PHYSIM_CACHE"] = str(tmp_path / "ref-cache")
        w = subprocess.Popen([sys.executable, "-m", "factory.cli", "worker", "--connect", endpoint, "--exit-when-done"],
                             cwd=ROOT, env=e, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        assert coord.wait(timeout_s=300)
        w.wait(timeout=60)
    return dataset(tmp_path / "reference" / cfg.name)


def _jobs(db: Path, where: str, *args: str) -> int:
    """Jobs of the run's table matching `where`, read while the coordinator writes it (-1: unreadable)."""
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as con:
            return int(con.execute(f"SELECT COUNT(*) FROM jobs WHERE {where}", args).fetchone()[0])
    except sqlite3.Error:
        return -1


def _done_by(db: Path, worker: str) -> int:
    return _jobs(db, "state='done' AND worker=?", worker)


def _leased_to(db: Path, worker: str) -> int:
    return _jobs(db, "state='leased' AND worker=?", worker)


def _setup(tmp_path: Path, scenes: int):  # type: ignore[no-untyped-def]
    meshes = mesh_folder_config(tmp_path)
    toml = tmp_path / "fetched.toml"
    toml.write_text(toml.read_text().replace("num_scenes = 2", f"num_scenes = {scenes}"))
    secure = tmp_path / "secure"
    factory("certs", str(secure), "--host", "10.211.1.1", "--host", "10.211.2.1")
    return meshes, toml, secure, load_config(toml)


def _coordinator(cluster, toml: Path, out: Path, secure: Path) -> subprocess.Popen:  # type: ignore[no-untyped-def]
    return _in(cluster["c"], sys.executable, "-m", "factory.cli", "coordinator", "--config", str(toml), "--out", str(out),
               "--listen", "tls/10.211.1.1:7447", "--listen", "tls/10.211.2.1:7447", "--secure", str(secure),
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _worker(cluster, host: str, tmp_path: Path, meshes: Path, secure: Path) -> subprocess.Popen:  # type: ignore[no-untyped-def]
    i = host[-1]
    return _in(cluster[host], sys.executable, "-m", "factory.cli", "worker", "--connect", f"tls/10.211.{i}.1:7447",
               "--zenoh-config", str(secure / "clients" / "worker.json5"), "--exit-when-done", "--id", host,
               cache=tmp_path / f"cache-{host}", hide=meshes, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_two_worker_hosts_over_tls_make_the_local_dataset(cluster, tmp_path):
    meshes, toml, secure, cfg = _setup(tmp_path, scenes=4)
    # the worker hosts cannot reach each other's link
    code = "import socket, sys; s = socket.socket(); s.settimeout(1); sys.exit(s.connect_ex(('10.211.2.1', 7447)) == 0)"
    probe = subprocess.run(["ip", "netns", "exec", cluster["w1"], sys.executable, "-c", code], capture_output=True, timeout=30)
    assert probe.returncode == 0, "w1 reached the c-w2 link"
    coord = _coordinator(cluster, toml, tmp_path / "runs", secure)
    workers = [_worker(cluster, h, tmp_path, meshes, secure) for h in ("w1", "w2")]
    out, err = coord.communicate(timeout=600)
    assert coord.returncode == 0, err[-4000:]
    for w in workers:
        w.wait(timeout=60)
        assert w.returncode == 0, w.stderr.read()[-3000:]
    summary = last_json(out)
    assert summary["failures"] == 0 and summary["images"] == 4
    assert summary.get("refused", {}) == {}, summary.get("refused")
    for h in ("w1", "w2"):  # each worker host got the meshes over zenoh, into its own cache
        assert sorted(p.name for p in (tmp_path / f"cache-{h}" / "fetched").rglob("*") if p.is_file() and not p.name.startswith(".")) \
            == sorted(p.name for p in meshes.iterdir()), h
    assert dataset(tmp_path / "runs" / cfg.name) == _reference(tmp_path, cfg)


@pytest.mark.slow
def test_a_partitioned_worker_host_is_requeued_rejoins_and_nothing_is_lost_or_doubled(cluster, tmp_path):
    meshes, toml, secure, cfg = _setup(tmp_path, scenes=8)
    db = tmp_path / "runs" / cfg.name / "jobs.sqlite"
    coord = _coordinator(cluster, toml, tmp_path / "runs", secure)
    w1 = _worker(cluster, "w1", tmp_path, meshes, secure)
    wait_for(lambda: _done_by(db, "w1") > 0 and _leased_to(db, "w1") > 0, 180, "w1 working")
    _ip("-n", cluster["w1"], "link", "set", cluster["link-w1"], "down")  # the partition
    # w1's session times out at the coordinator: its leased jobs go back to the queue
    wait_for(lambda: _leased_to(db, "w1") == 0, 120, "w1's jobs requeued")
    w1_at_cut = wait_for(lambda: _done_by(db, "w1") if _done_by(db, "w1") > 0 else None, 10, "the table readable")
    _ip("-n", cluster["w1"], "link", "set", cluster["link-w1"], "up")  # healed
    # nobody else works yet: the run goes on only if w1 rejoins
    wait_for(lambda: _done_by(db, "w1") > w1_at_cut or coord.poll() is not None, 240,
             "w1 rejoining after its link came back")
    w2 = _worker(cluster, "w2", tmp_path, meshes, secure)
    out, err = coord.communicate(timeout=600)
    assert coord.returncode == 0, err[-4000:]
    for w in (w1, w2):
        if w.poll() is None:
            w.terminate()
        w.wait(timeout=60)
    summary = last_json(out)
    assert summary["failures"] == 0 and summary["images"] == 8
    assert _done_by(db, "w1") > w1_at_cut and _done_by(db, "w2") >= 0
    assert dataset(tmp_path / "runs" / cfg.name) == _reference(tmp_path, cfg)  # nothing lost, nothing stored twice
