"""`train` worker: train a detector on runs read through the coordinator's store API."""

from __future__ import annotations

import io
import json
import tempfile
from pathlib import Path
from typing import Any

import torch

from factory.backends.detector.checkpoint import latest_checkpoint
from factory.backends.detector.data import RemoteRun
from factory.backends.detector.engine import TrainConfig, train
from factory.errors import Fatal
from factory.store.reader import iter_messages
from schemas import physim_pb2 as pbm

PER_IMAGE_MAX = 5000  # held-out views whose hits a train result carries


def handle(job: pbm.Job, ctx: dict[str, Any]) -> bytes:
    req = pbm.TrainJob.FromString(job.payload)
    try:
        cfg = TrainConfig(**json.loads(req.args_json))
    except (TypeError, ValueError) as exc:
        raise Fatal(f"train job {job.job_id}: bad args_json: {exc}") from exc
    session = ctx.get("session")
    if session is None:
        raise Fatal("the train handler needs the worker's zenoh session (ctx['session'])")
    sources = [RemoteRun(session, run) for run in req.runs] + [RemoteRun(session, s.run, set(s.scenes)) for s in req.selections]
    if not sources:
        raise Fatal(f"train job {job.job_id} names no runs")
    with tempfile.TemporaryDirectory(prefix="physim-train-") as tmp:  # scratch only; the result carries everything
        out = Path(tmp) / "train"
        summary = train(cfg, sources, out)
        ckpt = latest_checkpoint(out)
        assert ckpt is not None
        slim = {k: ckpt[k] for k in ("model", "args", "classes", "step", "loss")}
        buf = io.BytesIO()
        torch.save(slim, buf)
        summary = {k: v for k, v in summary.items() if k != "history"}
        if req.evaluate_run:
            from factory.backends.detector.checkpoint import model_from_checkpoint
            from factory.backends.detector.evaluate import evaluate

            model, classes = model_from_checkpoint(slim)
            report = evaluate(model, classes, RemoteRun(session, req.evaluate_run), score_threshold=0.5)
            # per-view hits make a paired interval between rounds; a large split's are left out (the result stays small)
            small = len(report.get("per_image", {})) <= PER_IMAGE_MAX
            summary["evaluation"] = {k: v for k, v in report.items() if k != "per_image" or small}
        res = pbm.TrainResult(checkpoint=buf.getvalue(), summary_json=json.dumps(summary))
        res.metrics.extend(pbm.TrainMetrics.FromString(m.data) for m in iter_messages(out, {"/train/metrics"}, decode=False))
    return res.SerializeToString()
