"""A register job names its background scan (`--background`) by sha256, as every other file a
job uses: the coordinator serves it as an asset and a register worker with a session fetches it,
verifies it and keeps it in its asset cache, never opening the coordinator's path (remote
workers cannot). A scan that cannot be read is refused before any job is made, and a restart
with a changed scan is refused like one with a changed mesh. Real coordinator and client
session on loopback, real MCAP capture folders, the real APC bin scan."""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import table_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from factory_helpers import free_endpoint  # noqa: E402

from factory.coordinator import Coordinator  # noqa: E402
from factory.errors import AssetError, ConfigError  # noqa: E402
from factory.geometry.registration import params_from_json  # noqa: E402
from factory.handlers import register  # noqa: E402
from factory.handlers.capture import load_background  # noqa: E402
from factory.pipelines.label import LabelPipeline, LabelSpec, label_config  # noqa: E402
from factory.pipelines.registry import stored_pipeline  # noqa: E402
from factory.pipelines.selflearn import SelfLearnPipeline, SelfLearnSpec  # noqa: E402
from factory.queue.session import make_config  # noqa: E402
from factory.scene.load import parse_config  # noqa: E402
from factory.store.layout import scene_log_time_ns  # noqa: E402
from factory.store.writer import ShardWriter  # noqa: E402
from schemas import physim_pb2 as pbm  # noqa: E402


def _capture(folder: Path, scenes: int = 2) -> Path:
    """A capture run of `scenes` scenes of one view showing a duck (all a label pipeline reads
    before it makes jobs); the one there already, if any."""
    if folder.is_dir():
        return folder
    w = ShardWriter(folder, metadata={"physim.run": {"run": folder.name, "class_names": json.dumps(["duck"])}})
    for s in range(scenes):
        w.write("/cam0/labels", pbm.ViewLabels(scene_index=s, view_index=0, objects=[pbm.ObjectLabel(class_name="duck")]),
                scene_log_time_ns(s))
        w.commit()
    w.finish()
    return folder


def _label(tmp_path: Path, background: Path) -> tuple[Any, LabelPipeline]:
    capture = _capture(tmp_path / "captures" / "cap")
    cfg = label_config(parse_config(table_config(name="lab")), capture, "lab-auto")
    return cfg, LabelPipeline(cfg, LabelSpec(capture, "gt", None, {"background_cloud": str(background)}))


def test_the_register_worker_gets_the_scan_by_sha256_and_never_opens_its_path(tmp_path: Path, shared_data: Path,
                                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    scan = tmp_path / "coordinator-disk" / "binB.ply"
    scan.parent.mkdir()
    shutil.copy(shared_data / "apc" / "bins" / "binB.ply", scan)
    named = tmp_path / "named" / "binB.ply"  # the path the jobs carry: gone once the pipeline hashed the file
    named.parent.mkdir()
    named.symlink_to(scan)
    sha = hashlib.sha256(scan.read_bytes()).hexdigest()
    cfg, pipe = _label(tmp_path, named)
    assert pipe.asset_files == {sha: scan}
    jobs = [pbm.RegisterJob.FromString(j.payload) for j in pipe.initial_jobs()]
    params = params_from_json(jobs[0].params_json)
    assert len(jobs) == 2 and {j.params_json for j in jobs} == {jobs[0].params_json}
    assert (params.background_sha256, params.background_cloud) == (sha, str(named))
    named.unlink()
    monkeypatch.setenv("PHYSIM_CACHE", str(tmp_path / "worker-cache"))
    expected = load_background(str(scan))
    endpoint = free_endpoint()
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], pipeline=pipe) as coord, \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        points = register._background({"session": s}, params, coord.run)
        assert points is not None and points.shape == expected.shape and (points == expected).all()
        cached = tmp_path / "worker-cache" / "fetched" / sha / "binB.ply"
        assert cached.read_bytes() == scan.read_bytes()
        assert (coord.status()["assets"]["served"], coord.status()["assets"]["bytes"]) == (1, scan.stat().st_size)
        # another worker process on this host: its asset cache has the scan already
        assert (register._background({"session": s}, params, coord.run) == expected).all()
        assert coord.status()["assets"]["served"] == 1
        # the coordinator re-hashes what it serves: a scan changed since the start is refused
        with open(scan, "ab") as f:
            f.write(b"\n")
        monkeypatch.setenv("PHYSIM_CACHE", str(tmp_path / "fresh-cache"))
        with pytest.raises(AssetError, match="refused it: .*changed on disk"):
            register._background({"session": s}, params, coord.run)
    # only a worker without a session reads the path, and checks it
    with pytest.raises(AssetError, match=str(named)):
        register._background({}, params, "lab-auto")


def test_a_background_scan_that_cannot_be_read_is_refused_before_any_job(tmp_path: Path) -> None:
    missing = tmp_path / "bins" / "binZ.ply"
    with pytest.raises(ConfigError, match=f"{missing}: background_cloud: cannot be read"):
        _label(tmp_path, missing)
    captures, holdout = _capture(tmp_path / "captures" / "train"), _capture(tmp_path / "captures" / "held")
    cfg = parse_config(table_config(name="self"))
    with pytest.raises(ConfigError, match=f"{missing}: background_cloud: cannot be read"):
        SelfLearnPipeline(cfg, json.dumps({"steps": 1}), SelfLearnSpec(captures, holdout, 1, {"background_cloud": str(missing)}))
    assert not (tmp_path / "runs").exists()


def test_a_restart_with_a_changed_background_scan_is_refused(tmp_path: Path) -> None:
    scan = tmp_path / "bin.ply"
    scan.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                    "end_header\n0 0 0\n")
    cfg, pipe = _label(tmp_path, scan)
    Coordinator(cfg, tmp_path / "runs", listen=[], pipeline=pipe).close()
    run = tmp_path / "runs" / "lab-auto"
    cfg, again, _ = stored_pipeline(run)  # the same scan: the run goes on
    Coordinator(cfg, tmp_path / "runs", listen=[], pipeline=again).close()
    with open(scan, "a") as f:
        f.write("0 0 1\n")
    for pipe in (stored_pipeline(run)[1], _label(tmp_path, scan)[1]):  # --resume, and the same flags again
        with pytest.raises(ConfigError, match="different configuration: label.params.background_sha256"):
            Coordinator(cfg, tmp_path / "runs", listen=[], pipeline=pipe)


def test_background_sha256_is_64_hex_digits_or_empty() -> None:
    sha = "ab" * 32
    assert params_from_json(json.dumps({"background_cloud": "/bins/b.ply", "background_sha256": sha})).background_sha256 == sha
    assert params_from_json("{}").background_sha256 == ""
    for bad in ("ab" * 31, "AB" * 32, "g" * 64, 7):
        with pytest.raises(ValueError, match="background_sha256"):
            params_from_json(json.dumps({"background_cloud": "/bins/b.ply", "background_sha256": bad}))
    with pytest.raises(ValueError, match="background_sha256 names a scan but background_cloud is empty"):
        params_from_json(json.dumps({"background_sha256": sha}))
