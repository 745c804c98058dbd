"""asset/<sha256>: the files a job names (meshes, materials, textures, collision files), read
and re-hashed by `factory.queue.blobs.AssetService`, on a thread of their own."""

from __future__ import annotations

import zenoh

from factory.coordinator.common import CoordinatorStats, Reject, log
from factory.queue import keys
from factory.queue.blobs import AssetService


class AssetHandler:
    def __init__(self, assets: AssetService, stats: CoordinatorStats, reject: Reject) -> None:
        self.assets = assets
        self.stats = stats
        self.reject = reject

    def on_asset(self, query: zenoh.Query) -> None:
        sha = keys.last_segment(str(query.key_expr))
        try:
            data = self.assets.read(sha)
        except KeyError:
            self.reject("asset_unknown", sha[:80])
            query.reply_err(b"no such asset in this run")
            return
        except (OSError, ValueError) as exc:
            self.reject("asset_unreadable", f"{sha[:12]}: {exc}")
            log.error("asset %s cannot be served: %s", sha[:12], exc)
            query.reply_err(str(exc).encode())
            return
        self.stats.assets_served += 1
        self.stats.asset_bytes += len(data)
        query.reply(query.key_expr, data)
