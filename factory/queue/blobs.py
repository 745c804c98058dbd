"""Assets over zenoh: meshes, their materials and textures, and collision files are named by
content (sha256) in every job's configuration and served by the coordinator at
`factory/v1/<run>/asset/<sha256>`. A worker fetches what a job names, checks the hash, keeps it
in a bounded cache on its own disk and never reads a path of the configuration, so a worker on
another host needs only the connect address and its credentials, and a file changed on disk
can never mix into a run (its hash no longer matches the one the run's jobs carry).

- `factory.scene.files.with_asset_files(cfg)`: at load, every object's files as (name, sha256), the mesh first;
- `AssetService`: the coordinator's side (sha -> file, re-hashed when served), with the files a
  pipeline names beside the configuration (`Pipeline.asset_files`: a register job's background scan);
- `resolve(cfg, ctx, run)`: the worker's side (fetch, verify, cache, rewrite paths);
  `resolve_file(sha, path, session, run)` the same for one file a job names by its sha256.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from factory.errors import AssetError, Retry
from factory.scene.files import COLLISION_DIR

log = logging.getLogger(__name__)

MAX_ASSET_BYTES = 512 * 1024 * 1024
_SHA = re.compile(r"^[0-9a-f]{64}$")


def asset_key(run: str, sha: str) -> str:
    from factory.queue.keys import PREFIX

    return f"{PREFIX}/{run}/asset/{sha}"


class AssetService:
    """The coordinator's assets: sha256 -> the file it was computed from: every file of the
    configurations' objects, and `files` (sha256 -> path) that a pipeline's jobs name besides."""

    def __init__(self, *cfgs: Any, files: dict[str, Path] | None = None) -> None:
        self.paths: dict[str, Path] = {}
        for cfg in cfgs:
            for spec in (*cfg.objects, *cfg.distractors.specs):
                root = Path(spec.path).resolve().parent
                for name, sha in spec.files:
                    src = Path(spec.collision) if name.startswith(COLLISION_DIR + "/") else root / name
                    self.paths[sha] = src
        for sha, path in (files or {}).items():
            if not _SHA.match(sha):
                raise ValueError(f"asset {path}: {sha!r} is not a sha256 (64 lowercase hex digits)")
            self.paths[sha] = Path(path)

    def read(self, sha: str) -> bytes:
        """The bytes of an asset, re-hashed: a file changed since the run started is refused."""
        if not _SHA.match(sha) or sha not in self.paths:
            raise KeyError(sha)
        data = self.paths[sha].read_bytes()
        if len(data) > MAX_ASSET_BYTES:
            raise ValueError(f"{self.paths[sha]}: {len(data)} bytes, more than {MAX_ASSET_BYTES}")
        if hashlib.sha256(data).hexdigest() != sha:
            raise ValueError(f"{self.paths[sha]} changed on disk since the run started (its sha256 is no longer {sha[:12]}...)")
        return data


# ------------------------------------------------------------------ worker side
def cache_limit_bytes() -> int:
    return int(float(os.environ.get("PHYSIM_ASSET_CACHE_MB", "4096")) * 1024 * 1024)


def _cache_root() -> Path:
    from factory.scene.meshes import cache_dir

    return cache_dir() / "fetched"


def _evict(root: Path, keep: set[str], limit: int) -> None:
    """Remove least recently used asset folders (not those in keep) until under the limit."""
    dirs = [d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")]
    sizes = {d: sum(f.stat().st_size for f in d.rglob("*") if f.is_file()) for d in dirs}
    total = sum(sizes.values())
    for d in sorted(dirs, key=lambda d: d.stat().st_mtime):
        if total <= limit:
            break
        if d.name in keep:
            continue
        shutil.rmtree(d, ignore_errors=True)
        total -= sizes[d]


def _fetch(session: Any, run: str, sha: str, timeout_s: float = 120.0) -> bytes:
    from factory.queue.session import payload_bytes

    for reply in session.get(asset_key(run, sha), timeout=timeout_s):
        if reply.ok is not None:
            return payload_bytes(reply.ok)
        err = payload_bytes(reply.err) if reply.err is not None else b""
        raise AssetError(f"asset {sha[:12]}... of run {run}: the coordinator refused it: {err.decode(errors='replace')}")
    raise Retry(f"asset {sha[:12]}... of run {run}: no answer from the coordinator", delay_s=1.0)


def _folder_name(spec: Any) -> str:
    return hashlib.sha256(json.dumps([list(f) for f in spec.files]).encode()).hexdigest()[:32]


def resolve_spec(spec: Any, session: Any, run: str, root: Path | None = None) -> Any:
    """A spec whose files are local copies verified against their sha256: fetched over zenoh
    when a session is given (never read from the spec's path), else read from the spec's own
    folder and checked."""
    if not spec.files:
        return spec
    root = root or _cache_root()
    folder = root / _folder_name(spec)
    done = folder / ".complete"
    if not done.is_file():
        tmp = root / f".{folder.name}.{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        src_root = Path(spec.path).resolve().parent
        try:
            for name, sha in spec.files:
                if session is not None:
                    data = _fetch(session, run, sha)
                else:
                    src = Path(spec.collision) if name.startswith(COLLISION_DIR + "/") else src_root / name
                    try:
                        data = src.read_bytes()
                    except OSError as exc:
                        raise AssetError(f"{src} ({spec.name}): {exc}") from exc
                if hashlib.sha256(data).hexdigest() != sha:
                    raise AssetError(f"asset {name} of {spec.name}: sha256 is not the {sha[:12]}... the job names "
                                     "(the file changed since the run started, or the transfer was corrupted)")
                dst = tmp / name
                dst.parent.mkdir(parents=True, exist_ok=True)
                dst.write_bytes(data)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)  # nothing half-written stays
            raise
        (tmp / ".complete").write_text(json.dumps(spec.files))
        try:
            os.replace(tmp, folder)
        except OSError:  # another process put the same content there first
            shutil.rmtree(tmp, ignore_errors=True)
    os.utime(folder)  # most recently used
    mesh = folder / spec.files[0][0]
    collision = spec.collision
    for name, _ in spec.files:
        if name.startswith(COLLISION_DIR + "/"):
            collision = str(folder / name)
    return replace(spec, path=str(mesh), collision=collision)


def resolve_file(sha: str, path: str, session: Any, run: str, root: Path | None = None) -> Path:
    """A local copy of one file a job names by `sha` (a register job's background scan), verified
    against it: fetched over zenoh when a session is given (never reading `path`, which is the
    coordinator's) and kept under the asset cache, as `<sha>/<path's file name>` (readers that go
    by the suffix, such as open3d, still can); without a session, `path` itself, checked."""
    if session is None:
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise AssetError(f"{path}: {exc}") from exc
        if hashlib.sha256(data).hexdigest() != sha:
            raise AssetError(f"{path}: sha256 is not the {sha[:12]}... the job names (the file changed since the run started)")
        return Path(path)
    root = root or _cache_root()
    folder = root / sha
    dst = folder / (Path(path).name or "asset")
    if not (dst.is_file() and hashlib.sha256(dst.read_bytes()).hexdigest() == sha):
        data = _fetch(session, run, sha)
        if hashlib.sha256(data).hexdigest() != sha:
            raise AssetError(f"asset {Path(path).name} ({sha[:12]}...): the bytes fetched are not the sha256 the job names")
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{dst.name}.{os.getpid()}"
        tmp.write_bytes(data)
        os.replace(tmp, dst)  # whole or not at all, also beside another process fetching it
        _evict(root, {sha}, cache_limit_bytes())
    os.utime(folder)  # most recently used
    return dst


def resolve(cfg: Any, ctx: dict[str, Any], run: str) -> Any:
    """The configuration a job carries with every asset a verified local copy (once per
    configuration per process)."""
    key = hashlib.sha256(cfg.to_json().encode()).hexdigest()
    done = ctx.setdefault("_resolved_configs", {})
    if key in done:
        return done[key]
    session = ctx.get("session")
    t0 = time.perf_counter()
    root = _cache_root()
    root.mkdir(parents=True, exist_ok=True)
    objs = tuple(resolve_spec(o, session, run, root) for o in cfg.objects)
    specs = tuple(resolve_spec(o, session, run, root) for o in cfg.distractors.specs)
    out = replace(cfg, objects=objs, distractors=replace(cfg.distractors, specs=specs))
    keep = {_folder_name(o) for o in (*cfg.objects, *cfg.distractors.specs) if o.files}
    _evict(root, keep, cache_limit_bytes())
    log.debug("assets of %s resolved in %.2f s", cfg.name, time.perf_counter() - t0)
    done[key] = out
    return out
