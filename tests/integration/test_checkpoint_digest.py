"""A register worker streams a detector checkpoint only when it does not hold a model of its
sha256 already: every job reads the cheap `store/read/checkpoint/digest` first. Real
coordinator and client sessions on loopback, a real MCAP run folder, a real detector
checkpoint."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import table_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from factory_helpers import free_endpoint  # noqa: E402

from factory.coordinator import Coordinator  # noqa: E402
from factory.handlers import register  # noqa: E402
from factory.pipelines.generate import NoopPipeline  # noqa: E402
from factory.queue.session import make_config  # noqa: E402
from factory.scene.load import parse_config  # noqa: E402
from factory.store.layout import checkpoint_name  # noqa: E402
from factory.store.writer import ShardWriter  # noqa: E402
from schemas import physim_pb2 as pbm  # noqa: E402

pytest.importorskip("torch")
from factory.backends.detector.checkpoint import checkpoint_bytes  # noqa: E402
from factory.backends.detector.data import LocalRun, RemoteRun  # noqa: E402
from factory.backends.detector.model import build_detector  # noqa: E402

ARGS = {"arch": "efficientnet_lite0_fpn", "min_size": 240, "max_size": 320}


def _checkpoint(classes: list[str]) -> bytes:
    model = build_detector(ARGS["arch"], len(classes) + 1, pretrained="none", min_size=240, max_size=320)
    return checkpoint_bytes({"model": model.state_dict(), "args": ARGS, "classes": classes, "step": 1})


def _store_checkpoint(folder: Path, step: int, data: bytes) -> None:
    """A train result as the coordinator stores it: its provenance with the checkpoint attached."""
    w = ShardWriter(folder, metadata={"physim.run": {"run": folder.name}})
    w.write("/provenance", pbm.Provenance(job_id=f"train-{step}"), step * 10**9)
    w.attach(checkpoint_name(step), "application/x-pytorch", data)
    w.commit()
    w.finish()


class CountingRemoteRun(RemoteRun):
    """A RemoteRun that notes every store read it makes (in `reads`, shared by all of a test's)."""

    reads: list[tuple[str, ...]] = []

    def _get(self, *parts: str) -> bytes:
        self.reads.append(parts)
        return super()._get(*parts)


def test_register_jobs_of_one_model_stream_its_checkpoint_once(tmp_path: Path) -> None:
    det = tmp_path / "served" / "det"
    first, second = _checkpoint(["duck", "mug"]), _checkpoint(["duck", "mug", "can"])
    _store_checkpoint(det, 1, first)
    cfg = parse_config(table_config(name="lab"))
    endpoint = free_endpoint()
    ctx: dict[str, Any] = {}
    reads = CountingRemoteRun.reads = []
    with Coordinator(cfg, tmp_path / "runs", listen=[endpoint], pipeline=NoopPipeline(1), serve_runs={"det": det}), \
            zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
        # two register jobs of the same model: each gets a RemoteRun of its own, as `handle` makes them
        one, classes = register._detector(ctx, CountingRemoteRun(s, "det"))
        again, _ = register._detector(ctx, CountingRemoteRun(s, "det"))
        assert again is one and classes == ["duck", "mug"]
        assert reads == [("checkpoint", "digest"), ("checkpoint",), ("checkpoint", "digest")]
        assert sorted(ctx) == ["detector:" + hashlib.sha256(first).hexdigest()]
        _store_checkpoint(det, 2, second)  # a newer checkpoint lands: the next job streams that one
        newer, classes = register._detector(ctx, CountingRemoteRun(s, "det"))
        assert newer is not one and classes == ["duck", "mug", "can"]
        assert reads[3:] == [("checkpoint", "digest"), ("checkpoint",)]
    assert "detector:" + hashlib.sha256(second).hexdigest() in ctx


class CountingLocalRun(LocalRun):
    """A LocalRun that counts its checkpoint streams (in `streams`, shared by all of a test's)."""

    streams: list[str] = []

    def checkpoint(self) -> bytes:
        self.streams.append(self.name)
        return super().checkpoint()


class StaleDigestRun(CountingLocalRun):
    """A run whose digest still names an older checkpoint than the one its stream then gives
    (a newer one landed between the two reads)."""

    def checkpoint_digest(self) -> dict[str, Any]:
        return {"name": checkpoint_name(1), "sha256": "0" * 64, "bytes": 1}


def test_a_checkpoint_that_changed_between_digest_and_stream_is_keyed_by_what_came(tmp_path: Path) -> None:
    data = _checkpoint(["duck"])
    _store_checkpoint(tmp_path / "det", 1, data)
    ctx: dict[str, Any] = {}
    streams = CountingLocalRun.streams = []
    model, _ = register._detector(ctx, StaleDigestRun(tmp_path / "det"))
    assert sorted(ctx) == ["detector:" + hashlib.sha256(data).hexdigest()] and streams == ["det"]
    assert register._detector(ctx, CountingLocalRun(tmp_path / "det"))[0] is model
    assert streams == ["det"]  # the true digest names the model held: nothing streamed again
