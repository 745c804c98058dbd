"""store/read/...: readers on other hosts (a trainer, a register worker) read a run's dataset
through the coordinator. Each served run (this one and those of `serve_runs`) and the asset
queryable get a thread of their own (`serve_queries`), so a slow read of a whole scene never
holds a zenoh thread that claims and leases need."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from factory.store.checkpoints import CheckpointCache
from schemas import physim_pb2 as pbm

Serve = Callable[[zenoh.Query], None]
MAX_REPLY_BYTES = 8 * 1024 * 1024  # a store/read/scenes reply stops after the scene that passes this (8 MiB: 2,024 views/s over loopback zenoh, 64 MiB: 1,156)
MAX_SCENES_PER_REPLY = 1000
USAGE = (b"store/read/index, store/read/scene/<scene>, store/read/scenes/<first>/<last>, "
         b"store/read/sample/<scene>/<view>, store/read/checkpoint or store/read/checkpoint/digest")


def serve_queries(queryable: Any, serve: Serve, stop: threading.Event) -> None:
    """Answer one queryable's queries from its FIFO channel until `stop` (or it is closed)."""
    while not stop.is_set():
        try:
            query = queryable.recv()
        except Exception:  # noqa: BLE001 - closed
            return
        try:
            if not stop.is_set():
                serve(query)
        finally:
            query.drop()


def _index(text: str) -> int | None:
    """A scene or view index of a key: ASCII digits, at most a uint32 (None otherwise)."""
    if not (0 < len(text) <= 10 and text.isascii() and text.isdigit()):
        return None
    value = int(text)
    return value if value < 2**32 else None


class StoreReadService:
    def __init__(self, run: str, folder: Path, class_names: list[str], serve_runs: dict[str, Path]) -> None:
        self.run = run
        self.folder = folder
        self.class_names = class_names
        self.serve_runs = serve_runs  # other runs' folders, by run name
        self.checkpoints = CheckpointCache()  # each served folder's newest checkpoint, rescanned only where a shard changed

    def readers(self) -> list[tuple[str, Serve]]:
        """(run name, serve) of every run read through this coordinator, this one first."""
        return [(self.run, self.on_store_read)] + [(name, self.store_reader(folder)) for name, folder in self.serve_runs.items()]

    def on_store_read(self, query: zenoh.Query) -> None:
        self.read_store(query, self.folder, self.class_names)

    def store_reader(self, folder: Path) -> Serve:
        def serve(query: zenoh.Query) -> None:
            from factory.store.reader import read_metadata

            names = json.loads(read_metadata(folder).get("physim.run", {}).get("class_names", "[]"))
            self.read_store(query, folder, names)
        return serve

    def read_store(self, query: zenoh.Query, folder: Path, class_names: list[str]) -> None:
        """index | scene/<scene> (every view, one RenderOutput) | scenes/<first>/<last> (many
        scenes' views, one StoredViews of at most MAX_REPLY_BYTES past one scene or
        MAX_SCENES_PER_REPLY scenes; `next_scene` says where to go on) | sample/<scene>/<view> |
        checkpoint (the newest, as stored) | checkpoint/digest (its name, sha256 and size, JSON:
        a reader that holds it already streams nothing) of one run folder. Every read but the
        checkpoint's goes through the folder's persistent index: its cost does not grow with the
        run; the checkpoint's scans only the shards changed since the last (`CheckpointCache`)."""
        from factory.store.dataset import read_index, read_view, read_views

        key = str(query.key_expr)
        parts = key.split("/store/read/", 1)[1].split("/") if "/store/read/" in key else []
        if parts == ["index"]:
            index = read_index(folder)
            index["class_names"] = class_names or index["class_names"]
            query.reply(query.key_expr, json.dumps(index).encode())
        elif parts in (["checkpoint"], ["checkpoint", "digest"]):
            found = self.checkpoints.newest(folder)
            if found is None:
                query.reply_err(f"run {folder.name} holds no checkpoint".encode())
            elif parts == ["checkpoint"]:
                query.reply(query.key_expr, found.data)
            else:
                query.reply(query.key_expr, json.dumps(found.digest()).encode())
        elif len(parts) == 2 and parts[0] == "scene" and _index(parts[1]) is not None:
            scene = int(parts[1])
            out = pbm.RenderOutput(scene_index=scene)
            out.views.extend(v for _, v in sorted(read_views(folder, scene).items()))
            if not out.views:
                query.reply_err(f"no views of scene {scene}".encode())
            else:
                query.reply(query.key_expr, out.SerializeToString())
        elif len(parts) == 3 and parts[0] == "scenes" and _index(parts[1]) is not None and _index(parts[2]) is not None:
            first, last = int(parts[1]), int(parts[2])
            if last < first:
                query.reply_err(f"scenes {first}..{last}: the last scene is before the first".encode())
                return
            out = StoreReadService.read_scene_range(folder, first, last)
            if not out.views:
                query.reply_err(f"no views of scenes {first}..{last}".encode())
            else:
                query.reply(query.key_expr, out.SerializeToString())
        elif len(parts) == 3 and parts[0] == "sample" and _index(parts[1]) is not None and _index(parts[2]) is not None:
            view = read_view(folder, int(parts[1]), int(parts[2]))
            if view is None:
                query.reply_err(f"no sample scene {parts[1]} view {parts[2]}".encode())
            else:
                query.reply(query.key_expr, view.SerializeToString())
        else:
            query.reply_err(USAGE)

    @staticmethod
    def read_scene_range(folder: Path, first: int, last: int) -> pbm.StoredViews:
        """The stored views of scenes first..last (in the index), as many as one reply holds."""
        from factory.store.dataset import read_scene_range

        out = pbm.StoredViews(next_scene=last + 1)
        size = 0
        for n, (scene, views) in enumerate(read_scene_range(folder, first, last)):
            if n and (size >= MAX_REPLY_BYTES or n >= MAX_SCENES_PER_REPLY):
                out.next_scene = scene
                break
            for _, v in sorted(views.items()):
                out.views.append(v)
                size += v.ByteSize()
        return out
