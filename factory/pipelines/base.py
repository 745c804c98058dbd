"""What the coordinator knows of a pipeline: the Protocol it is typed against, and what a
pipeline gives back for a result it accepts. Pipelines (generate, label, self-learn) satisfy it
structurally; the coordinator never imports one."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from factory.queue.jobs import JobRow, JobTable, NewJob
from factory.scene.spec import SceneConfig
from schemas import physim_pb2 as pbm


@dataclass
class Accepted:
    topics: list[tuple[str, Any]]
    log_time_ns: int
    followups: list[NewJob]
    images: int = 0
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)


@runtime_checkable
class Pipeline(Protocol):
    """A run's stages as jobs: the first ones, the later ones as the table drains, and what a
    result stores and makes next."""

    cfg: SceneConfig
    generator: str  # what made the run's data: generate, physics, uniform, label, self-learn, ...
    source: str  # synthetic | reality | real | auto: the run's `source` metadata
    config_json: str  # the resolved configuration a restart must match
    kinds: tuple[str, ...]  # the job kinds the run needs workers for
    # files the jobs name by sha256 besides the configuration's (a register job's background
    # scan): sha256 -> path, served as assets by the coordinator
    asset_files: dict[str, Path]

    def initial_jobs(self) -> Iterable[NewJob]:
        """The first jobs; made lazily (the coordinator queues them in chunks)."""
        ...

    def stage_jobs(self, table: JobTable) -> list[NewJob]:
        """Jobs of a later stage once the earlier ones have drained; idempotent."""
        ...

    def accept(self, row: JobRow, payload: bytes) -> Accepted:
        """A result's artifacts (checked, decoded) and its follow-up jobs; raises DecodeError."""
        ...

    def restart_spec(self) -> dict[str, Any]:
        """What, besides the configuration, rebuilds this pipeline on a restart."""
        ...

    def scene_followups(self, scene: pbm.SceneState) -> list[NewJob]:
        """The jobs a settled scene found in the store after a crash leads to."""
        ...

    def total(self, kind: str) -> int:
        """How many jobs of a kind the run makes (for progress)."""
        ...
