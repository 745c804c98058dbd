"""The generator pipelines: N simulate jobs; each settled scene becomes a render job; every
result becomes MCAP messages. Pure functions of (config, job, payload).

Generators (Table I of the paper), all served to workers like any other run:
- `generate`: the configuration as written.
- `physics`: physics-aware piles under the fixed default light.
- `physics_light`: the same with lighting randomised per image.
- `test_distribution`: physics piles seen by cameras solved so that objects appear at the
  object-in-camera poses of real test frames (the upper bound).
- `uniform`: objects rendered alone in uniform random poses, pasted on empty-surface renders
  (render jobs in `paste` mode; no physics).
- `reality`: the physics piles as simulated captures for the self-learning loop: rendered with
  a domain gap (another lighting model and light, other object colours, colour shifts, blur,
  sensor and depth noise; the `[reality]` settings), labels exact and marked source "reality".
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from factory.errors import DecodeError
from factory.geometry.sampling import STAGE_RENDER, STAGE_SIMULATE, job_seed
from factory.pipelines.base import Accepted
from factory.queue.jobs import RENDER, SIMULATE, TRAIN, JobRow, JobTable, NewJob, job_id
from factory.scene.spec import SceneConfig
from factory.store.channels import scene_topics, view_topics
from factory.store.layout import after_scenes_ns, checkpoint_name, scene_log_time_ns
from schemas import physim_pb2 as pbm

GENERATORS = ("generate", "physics", "physics_light", "test_distribution", "uniform", "reality", "reconfigure")


def generator_config(cfg: SceneConfig, generator: str) -> SceneConfig:
    """The configuration a generator runs: lighting fixed or randomised, the reality gap on or
    off, the run named after it."""
    from dataclasses import replace

    if generator == "generate":
        return cfg
    lit = generator == "physics_light"
    return replace(cfg, name=f"{cfg.name}-{generator}", lighting=replace(cfg.lighting, enabled=lit),
                   reality=replace(cfg.reality, enabled=generator in ("reality", "reconfigure")))


def reference_poses_proto(refs: dict[str, list[np.ndarray]]) -> list[pbm.ReferencePose]:
    return [pbm.ReferencePose(class_name=c, T_cam_obj=T.reshape(-1).tolist()) for c in sorted(refs) for T in refs[c]]




class GeneratePipeline:
    """simulate -> render for every scene; then, if asked, one train job on the finished run."""

    def __init__(self, cfg: SceneConfig, train_args_json: str | None = None, *, generator: str = "generate",
                 references: list[pbm.ReferencePose] | None = None) -> None:
        if generator == "test_distribution" and not references:
            raise ValueError("the test_distribution pipeline needs reference poses (--reference REAL_RUN with 6D poses)")
        self.cfg = cfg
        self.generator = generator
        self.source = "reality" if generator in ("reality", "reconfigure") else "synthetic"
        self.references = list(references or [])
        self.config_json = cfg.to_json()
        self.train_args_json = train_args_json
        first = (RENDER,) if generator == "uniform" else (SIMULATE, RENDER)
        self.kinds: tuple[str, ...] = first + (TRAIN,) if train_args_json else first
        self._hulls: dict[str, np.ndarray] | None = None
        self.asset_files: dict[str, Path] = {}  # the configuration's files are all its jobs name

    def stage_jobs(self, table: JobTable) -> list[NewJob]:
        """Jobs of a later stage, once the earlier stages have drained (idempotent)."""
        if not self.train_args_json:
            return []
        counts = table.counts()
        if TRAIN in counts:
            return []
        busy = sum(counts.get(k, {}).get(s, 0) for k in (SIMULATE, RENDER) for s in ("queued", "leased"))
        if busy or counts.get(RENDER, {}).get("done", 0) == 0:
            return []
        payload = pbm.TrainJob(args_json=self.train_args_json, runs=[self.cfg.name]).SerializeToString()
        return [NewJob(job_id(TRAIN, 0), TRAIN, 0, self.cfg.seed, payload)]

    def total(self, kind: str) -> int:
        return 1 if kind == TRAIN else self.cfg.num_scenes

    def restart_spec(self) -> dict[str, Any]:
        """What, besides the configuration, rebuilds this pipeline on a restart (stored with the run)."""
        return {"pipeline": "generate", "generator": self.generator, "train_args_json": self.train_args_json,
                "references": [[r.class_name, list(r.T_cam_obj)] for r in self.references]}

    def initial_jobs(self) -> Iterator[NewJob]:
        """The first jobs, made as they are taken (the coordinator queues them in chunks: a
        million scenes' payloads are never held at once)."""
        if self.generator == "uniform":
            for i in range(self.cfg.num_scenes):
                yield NewJob(job_id(RENDER, i), RENDER, i, job_seed(self.cfg.seed, STAGE_RENDER, i),
                             pbm.RenderJob(config_json=self.config_json, scene=pbm.SceneState(scene_index=i, seed=self.cfg.seed),
                                           mode="paste").SerializeToString())
            return
        first = 1 if self.generator == "reconfigure" else self.cfg.num_scenes  # the arm's scenes follow one another
        for i in range(first):
            yield NewJob(job_id(SIMULATE, i), SIMULATE, i, job_seed(self.cfg.seed, STAGE_SIMULATE, i),
                         pbm.SimulateJob(config_json=self.config_json, scene_index=i, references=self.references).SerializeToString())

    def scene_followups(self, scene: pbm.SceneState) -> list[NewJob]:
        """A settled scene is rendered; under `reconfigure` the arm then makes the next one from it."""
        out = [self.render_job(scene)]
        i = scene.scene_index + 1
        if self.generator == "reconfigure" and i < self.cfg.num_scenes:
            out.append(NewJob(job_id(SIMULATE, i), SIMULATE, i, job_seed(self.cfg.seed, STAGE_SIMULATE, i),
                              pbm.SimulateJob(config_json=self.config_json, scene_index=i, previous=scene).SerializeToString()))
        return out

    def hulls(self) -> dict[str, np.ndarray]:
        """Convex hull triangles of each asset (model frame), for the /scene channel."""
        if self._hulls is None:
            from factory.scene.meshes import prepare_asset

            self._hulls = {o.name: prepare_asset(o).hull_triangles for o in self.cfg.objects}
        return self._hulls

    def render_job(self, scene: pbm.SceneState) -> NewJob:
        i = scene.scene_index
        return NewJob(job_id(RENDER, i), RENDER, i, job_seed(self.cfg.seed, STAGE_RENDER, i),
                      pbm.RenderJob(config_json=self.config_json, scene=scene).SerializeToString())

    def accept(self, row: JobRow, payload: bytes) -> Accepted:
        """Validate a worker's output and turn it into store messages and follow-up jobs."""
        try:
            if row.kind == SIMULATE:
                scene = pbm.SceneState.FromString(payload)
                self._check_scene(row, scene)
                if self.generator == "test_distribution" and len(scene.T_world_cams) != 16 * len(self.cfg.cameras):
                    raise DecodeError(f"{row.job_id}: {len(scene.T_world_cams)} camera numbers; expected "
                                      f"{16 * len(self.cfg.cameras)} (solved cameras)")
                return Accepted([("/scene_state", scene)], scene_log_time_ns(row.index), self.scene_followups(scene))
            if row.kind == RENDER:
                out = pbm.RenderOutput.FromString(payload)
                job = pbm.RenderJob.FromString(row.payload)
                scene = job.scene
                if out.scene_index != row.index or len(out.views) != len(self.cfg.cameras):
                    raise DecodeError(f"render output for scene {out.scene_index} with {len(out.views)} views; "
                                      f"expected scene {row.index} with {len(self.cfg.cameras)}")
                ns = scene_log_time_ns(row.index)
                topics: list[tuple[str, Any]] = []
                for v in out.views:
                    w, h = v.labels.width, v.labels.height
                    if len(v.depth_mm) != 2 * w * h or len(v.mask) != 2 * w * h or not v.rgb_png.startswith(b"\x89PNG"):
                        raise DecodeError(f"view {v.view_index}: image sizes do not match {w}x{h}")
                    topics.extend(view_topics(v, ns))
                if job.mode != "paste":
                    topics.extend(scene_topics(scene, list(out.views), self.hulls(), ns))
                return Accepted(topics, ns, [], images=len(out.views))
            if row.kind == TRAIN:
                res, summary = train_result(row, payload)
                return train_accepted(res, after_scenes_ns(self.cfg.num_scenes), int(summary["steps"]))
        except DecodeError:
            raise
        except Exception as exc:  # protobuf raises its own DecodeError and others
            raise DecodeError(f"{row.kind} output of {row.job_id} does not decode: {exc}") from exc
        raise DecodeError(f"no pipeline stage for kind {row.kind!r}")

    def _check_scene(self, row: JobRow, scene: pbm.SceneState) -> None:
        if scene.scene_index != row.index:
            raise DecodeError(f"scene_index {scene.scene_index} in the result of {row.job_id}")
        names = self.cfg.asset_names
        for o in scene.objects:
            if o.asset not in names or len(o.T_world_obj) != 16 or not np.all(np.isfinite(o.T_world_obj)):
                raise DecodeError(f"{row.job_id}: object {o.asset!r} is not a valid posed object")


def train_result(row: JobRow, payload: bytes) -> tuple[pbm.TrainResult, dict[str, Any]]:
    """A train job's result and its summary, its checkpoint checked before anything is stored."""
    res = pbm.TrainResult.FromString(payload)
    summary = json.loads(res.summary_json)
    check_checkpoint(row, res.checkpoint)
    return res, summary


def train_accepted(res: pbm.TrainResult, log_time_ns: int, number: int, topics: Sequence[tuple[str, Any]] = ()) -> Accepted:
    """What a train result stores: its metrics (and `topics`), and its checkpoint as the attachment
    `checkpoint_name(number)` (the step count of a training run, the round of self-learning)."""
    metrics: list[tuple[str, Any]] = [("/train/metrics", m) for m in res.metrics]
    return Accepted(metrics + list(topics), log_time_ns, [], attachments=[(checkpoint_name(number), "application/x-pytorch", res.checkpoint)])


# The check runs in a child Python: torch loads there, never in the coordinator, and the limits
# below bound what a hostile archive can cost. The child sets them on itself before it reads the
# archive (no preexec_fn: the coordinator has threads) and answers on stderr.
CHECKPOINT_CHECK_TIMEOUT_S = 120.0
CHECKPOINT_CHECK_CPU_S = 90
CHECKPOINT_CHECK_MEMORY_BYTES = 2 << 30  # the child's heap (RLIMIT_DATA) beyond 4x the archive
_CHECKPOINT_CHILD = r"""
import re, resource, sys
data_bytes, cpu_s = int(sys.argv[1]), int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_DATA, (data_bytes, data_bytes))
resource.setrlimit(resource.RLIMIT_CPU, (cpu_s, cpu_s))
resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
try:
    import io, torch
except ImportError as exc:
    sys.stderr.write(f"torch is not installed where the coordinator runs ({exc}): install the ml extra")
    sys.exit(3)
try:
    ckpt = torch.load(io.BytesIO(sys.stdin.buffer.read()), weights_only=True, map_location="cpu")
except BaseException as exc:
    reason = " ".join(str(exc).replace("WeightsUnpickler error:", ".").split())
    refusal = [s for s in re.split(r"(?<=\.) ", reason) if re.search(r"(?i)unsupported|blocked", s)]
    sys.stderr.write(f"{type(exc).__name__}: {' '.join(refusal) or reason}".rstrip(": "))  # the refusal, not torch's advice
    sys.exit(2)
if not isinstance(ckpt, dict) or not {"model", "args", "classes"} <= set(ckpt):
    sys.stderr.write("it loads, but is not a dict with model, args and classes")
    sys.exit(2)
"""


def check_checkpoint(row: JobRow, data: bytes) -> None:
    """A checkpoint is stored only if torch's own weights-only unpickler loads it (tensors and
    plain containers, no other global: a call into os, subprocess or `torch.hub` is refused) into
    the dict a detector is built from ({model, args, classes}, what the train handler saves).

    The load runs in a child process (`python -I -c`, stdin in, reason out) under limits on
    heap, CPU time and wall time: the coordinator never imports torch (it starts light, and a
    crafted archive that exhausts memory or spins kills only the child), and the tensors never
    leave the check. A train result is rare, so the child's start (about the time of importing
    torch) is paid once per training run or round. Without torch nothing can be checked, and
    the checkpoint is refused."""
    import io
    import os
    import subprocess
    import sys
    import zipfile

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            pkl = [n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
    except zipfile.BadZipFile as exc:
        raise DecodeError(f"{row.job_id}: checkpoint is not a torch archive: {exc}") from exc
    if len(pkl) != 1:
        raise DecodeError(f"{row.job_id}: checkpoint has {len(pkl)} data.pkl entries; expected 1")
    limit = CHECKPOINT_CHECK_MEMORY_BYTES + 4 * len(data)
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    try:
        done = subprocess.run([sys.executable, "-I", "-c", _CHECKPOINT_CHILD, str(limit), str(CHECKPOINT_CHECK_CPU_S)],
                              input=data, capture_output=True, timeout=CHECKPOINT_CHECK_TIMEOUT_S, env=env, check=False)
    except subprocess.TimeoutExpired as exc:
        raise DecodeError(f"{row.job_id}: checkpoint check took over {CHECKPOINT_CHECK_TIMEOUT_S:g} s; refused") from exc
    if done.returncode == 0:
        return
    reason = done.stderr.decode(errors="replace").strip()[:400]
    if done.returncode < 0:
        reason = f"the check was killed by signal {-done.returncode} (over its memory or CPU limit) {reason}".strip()
    raise DecodeError(f"{row.job_id}: checkpoint refused by torch's weights-only loader: {reason or f'exit {done.returncode}'}")


class NoopPipeline:
    """N jobs whose handlers do nothing: measures the queue itself. With `store`, each result
    also writes a small artifact (a SceneState of six object poses, about a simulate result's
    size) and its provenance to the MCAP store, fsynced with its group before the ack."""

    kinds = ("noop",)
    generator = "noop"
    source = "synthetic"

    def stage_jobs(self, table: JobTable) -> list[NewJob]:
        return []

    def __init__(self, n: int, *, store: bool = False) -> None:
        self.n = n
        self.store = store
        self.config_json = f'{{"noop": {n}}}'
        self.asset_files: dict[str, Path] = {}

    def initial_jobs(self) -> Iterator[NewJob]:
        return (NewJob(job_id("noop", i), "noop", i, i, b"") for i in range(self.n))

    def total(self, kind: str) -> int:
        return self.n

    def restart_spec(self) -> dict[str, Any]:
        return {"pipeline": "noop", "n": self.n, "store": self.store}

    def scene_followups(self, scene: pbm.SceneState) -> list[NewJob]:
        return []  # no scenes: nothing follows a scene

    def accept(self, row: JobRow, payload: bytes) -> Accepted:
        if not self.store:
            return Accepted([], row.index + 1, [])
        scene = pbm.SceneState(scene_index=row.index, settle_steps=240, settled=True)
        for k in range(6):
            scene.objects.add(instance_id=k + 1, asset=f"object-{k}", class_name=f"class-{k}", class_id=k + 1,
                              T_world_obj=[float(row.index % 7 + k)] * 16)
        return Accepted([("/scene_state", scene)], row.index + 1, [])


def load_reference_poses(run: Any) -> dict[str, list[np.ndarray]]:
    """Ground-truth object poses in the camera frame (T_cam_obj, metres) per class of a real run."""
    from factory.errors import ConfigError
    from factory.store.dataset import read_views
    from factory.store.messages import label_pose

    out: dict[str, list[np.ndarray]] = {}
    for v in read_views(Path(run)).values():
        for o in v.labels.objects:
            if (T := label_pose(o)) is not None:
                out.setdefault(o.class_name, []).append(T)
    if not out:
        raise ConfigError(str(run), "--reference", "no 6D object poses in this run (import a BOP scene)")
    return out


def make_pipeline(cfg: SceneConfig, generator: str = "generate", *, reference_run: Any = None,
                  train_args_json: str | None = None) -> tuple[SceneConfig, GeneratePipeline]:
    """The configuration and pipeline a generator runs; bad input is refused before any job."""
    from factory.errors import ConfigError

    if generator not in GENERATORS:
        raise ConfigError("<args>", "--pipeline", f"must be one of {', '.join(GENERATORS)}; got {generator!r}")
    if cfg.render.backend == "cycles" and generator in ("uniform", "reality", "reconfigure"):
        raise ConfigError(cfg.source, "render.backend", f"cycles draws physics scenes; the {generator} generator needs "
                          "auto, egl or tiny")
    gcfg = generator_config(cfg, generator)
    refs = None
    if generator == "test_distribution":
        if reference_run is None:
            raise ConfigError("<args>", "--reference", "the test_distribution pipeline needs a real run with 6D poses")
        known = set(cfg.class_names)
        poses = {c: v for c, v in load_reference_poses(reference_run).items() if c in known}
        if not poses:
            raise ConfigError(str(reference_run), "--reference", f"no reference pose of any class of {cfg.name}")
        refs = reference_poses_proto(poses)
    return gcfg, GeneratePipeline(gcfg, train_args_json, generator=generator, references=refs)
