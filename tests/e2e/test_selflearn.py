"""The self-learn pipeline end to end at a tiny budget: synthetic scenes -> train -> register jobs
label reality-simulated captures with that detector -> retrain -> evaluate on a held-out split,
with two worker processes; and its report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from factory_helpers import factory, last_json, write_config

from factory.store.dataset import read_views
from factory.store.reader import iter_messages


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """Reality-simulated training captures and a held-out split (another seed), and the config."""
    root = tmp_path_factory.mktemp("selflearn")
    runs = {}
    for name, seed in (("caps", 31), ("hold", 32)):
        cfg = write_config(root, name=name, scenes=2, seed=seed, objects=("duck", "mug", "soccerball"), max_objects=3)
        factory("up", "--config", str(cfg), "--pipeline", "reality", "--workers", "1", "--out", str(root / "runs"))
        runs[name] = root / "runs" / f"{name}-reality"
    cfg = write_config(root, name="sl", scenes=4, seed=33, objects=("duck", "mug", "soccerball"), max_objects=3)
    return runs["caps"], runs["hold"], cfg


def test_self_learn_smoke_run(captures: tuple[Path, Path, Path], tmp_path: Path) -> None:
    caps, hold, cfg = captures
    proc = factory("up", "--config", str(cfg), "--pipeline", "self-learn", "--captures", str(caps), "--holdout", str(hold),
                   "--rounds", "1", "--train-steps", "3", "--workers", "1", "--out", str(tmp_path / "runs"), timeout=900)
    out = last_json(proc.stdout)
    assert out["failures"] == 0
    run = tmp_path / "runs" / "sl-self-learn"
    rounds = out["self_learn"]["rounds"]
    assert [r["round"] for r in rounds] == [0, 1]
    assert all(r["holdout_objects"] and r["holdout_success"] is not None for r in rounds)
    assert rounds[0]["train_images"] == 8  # 4 synthetic scenes x 2 cameras; round 1 adds the labelled views it kept
    # round 1 against round 0 on the same held-out views (2 scenes x 2 cameras), with its paired interval
    lift = rounds[1]["lift"]
    assert lift["frames"] == 4 and lift["low"] <= lift["difference"] <= lift["high"] and "lift" not in rounds[0]
    assert lift["difference"] == pytest.approx(rounds[1]["holdout_success"] - rounds[0]["holdout_success"])
    # one register job per capture scene ran with round 0's detector, its verdicts stored
    registered = [m.message for m in iter_messages(run, {"/register/objects"})]
    assert len({m.class_name for m in registered}) == 3 and len(registered) == 3 * 2
    assert rounds[0]["poses_kept"] + rounds[0]["poses_rejected"] == sum(1 for m in registered if m.views_with_box)
    views = read_views(run)
    labelled = {k: v for k, v in views.items() if k[0] >= 100_000}
    assert sorted({k[0] for k in labelled}) == [100_000, 100_001]
    assert all(v.labels.source == "auto" for v in labelled.values())
    names = [a for a in _attachments(run)]
    assert names == ["checkpoint-0000000.pt", "checkpoint-0000001.pt"]
    for f in ("selflearn.md", "selflearn.json", "selflearn.png"):
        assert (run / f).stat().st_size > 0
    assert "round 1: " in (run / "selflearn.md").read_text() and "paired bootstrap" in (run / "selflearn.md").read_text()
    assert json.loads((run / "selflearn.json").read_text())["rounds"][1]["round"] == 1


def _attachments(run: Path) -> list[str]:
    from mcap.reader import NonSeekingReader

    from factory.store.layout import shards

    names = []
    for p in shards(run):
        with open(p, "rb") as f:
            names += [a.name for a in NonSeekingReader(f, record_size_limit=None).iter_attachments()]
    return sorted(names)


def test_self_learn_refuses_bad_input_before_any_job(captures: tuple[Path, Path, Path], tmp_path: Path) -> None:
    caps, hold, cfg = captures
    for extra, word in ((["--captures", str(caps)], "holdout"), (["--captures", str(caps), "--holdout", str(caps)], "holdout"),
                        (["--captures", str(caps), "--holdout", str(hold), "--rounds", "0"], "rounds"),
                        (["--captures", str(caps), "--holdout", str(hold), "--param", "voxel_m=-1"], "voxel_m")):
        bad = factory("up", "--config", str(cfg), "--pipeline", "self-learn", *extra, "--out", str(tmp_path / "runs"), check=False)
        assert bad.returncode != 0 and word in bad.stdout + bad.stderr, (extra, bad.stdout[-500:], bad.stderr[-500:])
    assert not any((tmp_path / "runs").glob("*/shard-*.mcap"))


class _Counts:
    def __init__(self, counts: dict[str, dict[str, int]]) -> None:
        self._counts = counts

    def counts(self) -> dict[str, dict[str, int]]:
        return self._counts


def test_a_failed_train_job_ends_the_rounds_and_scene_indices_stay_below_the_round_stride(captures: tuple[Path, Path, Path]) -> None:
    """A round whose train job failed has no detector of its own: no register job may label with
    the round before's, so the pipeline queues nothing more. A configuration whose synthetic
    scenes would reach the auto labels' scene indices is refused, by field."""
    from dataclasses import replace

    from factory.errors import ConfigError
    from factory.pipelines.selflearn import ROUND_STRIDE, SelfLearnPipeline, SelfLearnSpec
    from factory.scene.load import load_config

    caps, hold, cfg_path = captures
    cfg = load_config(cfg_path)
    pipe = SelfLearnPipeline(cfg, "{}", SelfLearnSpec(caps, hold, rounds=2))
    rendered = {"simulate": {"done": 4}, "render": {"done": 4}}
    first = pipe.stage_jobs(_Counts({**rendered, "train": {"done": 1}}))  # round 0 trained: its register jobs
    assert first and {j.kind for j in first} == {"register"}
    assert pipe.stage_jobs(_Counts({**rendered, "train": {"done": 1, "failed": 1}, "register": {"done": 2}})) == []
    assert pipe.stage_jobs(_Counts({**rendered, "train": {"failed": 1}})) == []
    with pytest.raises(ConfigError, match="num_scenes") as err:
        SelfLearnPipeline(replace(cfg, num_scenes=ROUND_STRIDE + 1), "{}", SelfLearnSpec(caps, hold))
    assert str(ROUND_STRIDE + 1) in str(err.value)
