"""A run written in-process as the render workers store it (settled piles, rendered views, the
resolved configuration as metadata; no queue): for the export tests and benchmark."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_rendered_run(folder: Path, cfg: Any, renderer: Any) -> Path:
    from factory.backends.physics.settle import settle
    from factory.store.channels import view_topics
    from factory.store.layout import scene_log_time_ns
    from factory.store.messages import view_to_proto
    from factory.store.writer import ShardWriter

    w = ShardWriter(folder, metadata={"physim.config": {"config_json": cfg.to_json()},
                                      "physim.run": {"run": folder.name, "class_names": json.dumps(cfg.class_names), "source": "synthetic"}})
    for s in range(cfg.num_scenes):
        settled = settle(cfg, s)
        for v in renderer.render_scene(cfg, s, settled.objects):
            for topic, msg in view_topics(view_to_proto(v, scene_index=s, K=cfg.intrinsics.K), scene_log_time_ns(s)):
                w.write(topic, msg, scene_log_time_ns(s))
        w.commit()
    w.finish()
    return folder
