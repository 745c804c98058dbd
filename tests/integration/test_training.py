"""Real torchvision training on real synthetic runs; evaluation; COCO export; store API."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from factory_helpers import factory, free_endpoint, write_config  # noqa: E402

from factory.backends.detector.checkpoint import latest_checkpoint, load_model  # noqa: E402
from factory.backends.detector.data import LocalRun, RemoteRun  # noqa: E402
from factory.backends.detector.engine import TrainConfig, train
from factory.backends.detector.evaluate import evaluate
from factory.backends.detector.model import build_detector  # noqa: E402
from factory.errors import Fatal  # noqa: E402
from factory.scene.load import load_config  # noqa: E402
from factory.store.dataset import read_views  # noqa: E402

pytestmark = pytest.mark.slow
torch.set_num_threads(min(2, torch.get_num_threads()))  # one under xdist (conftest)

def train_config(folder: Path, name: str, seed: int, scenes: int) -> Path:
    return write_config(folder, name, scenes, seed=seed, objects=("duck", "lego", "soccerball"), table=0.3, eye=0.35,
                        max_objects=3, lighting=False)


SMALL = {"min_size": 240, "max_size": 320, "warmup_steps": 10, "log_every": 5}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    for name, seed, scenes in (("trainset", 101, 30), ("heldout", 202, 8)):
        factory("up", "--config", str(train_config(tmp, name, seed, scenes)), "--workers", "1", "--out", str(tmp / "runs"))
    return tmp / "runs"


def test_training_learns_beyond_an_untrained_model(runs, tmp_path):
    cfg = TrainConfig(steps=20, batch=4, lr=1e-3, checkpoint_every=1000, **SMALL)
    res = train(cfg, [LocalRun(runs / "trainset")], tmp_path / "det")
    assert res["classes"] == ["duck", "lego", "soccerball"] and res["images"] == 60
    model, classes, _ = load_model(tmp_path / "det")
    held = LocalRun(runs / "heldout")
    trained = evaluate(model, classes, held, score_threshold=0.3, out_dir=tmp_path / "eval")
    untrained = evaluate(build_detector(cfg.arch, 4, min_size=240, max_size=320).eval(), classes, held, score_threshold=0.3)
    assert untrained["success_rate"] < 0.05
    assert trained["success_rate"] > untrained["success_rate"] + 0.25, (trained, untrained)
    assert trained["AP50"] > untrained["AP50"] + 0.1
    assert json.loads((tmp_path / "eval" / "report.json").read_text())["objects"] == trained["objects"]
    assert (tmp_path / "eval" / "detections.png").stat().st_size > 10_000


def test_resume_continues_steps_and_loss(runs, tmp_path):
    base = dict(batch=2, lr=5e-4, checkpoint_every=3, **SMALL)
    straight = train(TrainConfig(steps=6, **base), [LocalRun(runs / "heldout")], tmp_path / "a")
    first = train(TrainConfig(steps=3, **base), [LocalRun(runs / "heldout")], tmp_path / "b")
    assert first["start_step"] == 0 and latest_checkpoint(tmp_path / "b")["step"] == 3
    resumed = train(TrainConfig(steps=6, **base), [LocalRun(runs / "heldout")], tmp_path / "b")
    assert resumed["start_step"] == 3 and latest_checkpoint(tmp_path / "b")["step"] == 6
    np.testing.assert_allclose(resumed["final_loss"], straight["final_loss"], rtol=1e-3)
    from factory.store.reader import iter_messages

    steps = [m.message.step for m in iter_messages(tmp_path / "b", {"/train/metrics"})]
    assert steps == [3, 5, 6]  # every 5 steps and at the end of each invocation, across the restart


def test_non_finite_loss_stops_loudly(runs, tmp_path):
    with pytest.raises(Fatal, match="non-finite loss"):
        train(TrainConfig(steps=30, batch=2, lr=1e8, clip_norm=1e12, checkpoint_every=1000, **SMALL),
              [LocalRun(runs / "heldout")], tmp_path / "nan")


def test_coco_export_loads_in_pycocotools(runs, tmp_path):
    from pycocotools.coco import COCO

    factory("export", "coco", str(runs / "heldout"), str(tmp_path / "coco"))
    coco = COCO(str(tmp_path / "coco" / "annotations.json"))
    views = read_views(runs / "heldout")
    assert len(coco.getImgIds()) == len(views)
    names = {c["id"]: c["name"] for c in coco.loadCats(coco.getCatIds())}
    for img in coco.loadImgs(coco.getImgIds()):
        v = views[(img["scene"], img["view"])]
        want = sorted((o.class_name, o.visible_box.x1, o.visible_box.y1, o.visible_box.x2 - o.visible_box.x1)
                      for o in v.labels.objects if o.px_count_visib > 0)
        anns = coco.loadAnns(coco.getAnnIds(imgIds=img["id"]))
        got = sorted((names[a["category_id"]], a["bbox"][0], a["bbox"][1], a["bbox"][2]) for a in anns)
        assert got == want
        for a in anns:
            m = coco.annToMask(a)
            assert m.sum() == a["area"] and (tmp_path / "coco" / "images" / img["file_name"]).is_file()


def test_train_worker_reads_through_the_store_api(runs, tmp_path):
    """A trainer on another machine needs no shared filesystem: the coordinator serves samples."""
    import zenoh

    from factory.coordinator import Coordinator
    from factory.pipelines.generate import GeneratePipeline
    from factory.queue.session import make_config

    cfg_path = train_config(tmp_path, "heldout", 202, 8)
    endpoint = free_endpoint()
    cfg = load_config(cfg_path)
    with Coordinator(cfg, runs, listen=[endpoint], pipeline=GeneratePipeline(cfg)) as coord:
        assert coord.is_done()
        with zenoh.open(make_config(mode="client", connect=[endpoint])) as s:
            remote = RemoteRun(s, "heldout")
            assert remote.class_names() == ["duck", "lego", "soccerball"]
            got = [(v.labels.SerializeToString(), v.rgb_png) for v in remote.views()]
            asked: list[tuple[str, ...]] = []
            real_get = remote._get
            remote._get = lambda *parts: asked.append(parts) or real_get(*parts)  # type: ignore[method-assign]
            from factory.coordinator import store_service

            store_service.MAX_SCENES_PER_REPLY = 3  # (the coordinator serves from this process)
            try:
                again = [(v.labels.SerializeToString(), v.rgb_png) for v in remote.views()]
            finally:
                store_service.MAX_SCENES_PER_REPLY = 1000
            remote._get = real_get  # type: ignore[method-assign]
            assert again == got and asked == [("scenes", "0", "7"), ("scenes", "3", "7"), ("scenes", "6", "7")]
            one = {k: v.SerializeToString() for k, v in remote.scene_views(3).items()}  # a scene in one read
            with pytest.raises(RuntimeError, match="no views of scene 99"):
                remote.scene_views(99)
    local = [(v.labels.SerializeToString(), v.rgb_png) for v in LocalRun(runs / "heldout").views()]
    assert got == local and len(got) == 16
    assert one == {k: v.SerializeToString() for k, v in LocalRun(runs / "heldout").scene_views(3).items()} and len(one) == 2


def test_write_config_is_valid(tmp_path):
    assert load_config(write_config(tmp_path)).num_scenes == 4
