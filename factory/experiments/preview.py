"""`factory preview`: simulate and render one scene in this process, write a contact sheet; with
the cycles backend, each view's Cycles image beside its pybullet twin (the same labels drawn on
both)."""

from __future__ import annotations

import time
from pathlib import Path

from factory.scene.spec import SceneConfig
from factory.sheet import DrawBox, color_for, contact_sheet, draw_boxes, write_png


def preview(cfg: SceneConfig, out: Path, scene_index: int = 0) -> dict[str, object]:
    from factory.backends.physics.settle import settle
    from factory.backends.render.renderer import Renderer

    scene = settle(cfg, scene_index)
    cycles = cfg.render.backend == "cycles"
    extra: dict[str, object] = {}
    with Renderer("auto" if cycles else cfg.render.backend) as renderer:
        views = renderer.render_scene(cfg, scene_index, scene.objects)
        backend = renderer.backend
        shown = [(v, backend) for v in views]
        if cycles:
            from factory.backends.blender import BlenderProcess
            from factory.backends.render.cycles import render_cycles

            with BlenderProcess() as blender:
                t0 = time.perf_counter()
                drawn = render_cycles(cfg, scene_index, scene.objects, renderer, blender)
                extra["cycles_s_per_view"] = round((time.perf_counter() - t0) / max(1, len(drawn)), 3)  # with Blender's start
            shown = [pair for v, c in zip(views, drawn, strict=True) for pair in ((v, backend), (c, "cycles"))]
            extra["egl_twin"] = backend
            backend = "cycles"
    images, titles = [], []
    for v, name in shown:
        boxes = [DrawBox(lab.visible_box, f"{lab.class_name} {lab.visib_fract:.2f}", color_for(lab.class_id), lab.low_visibility)
                 for lab in v.labels if lab.visible_box is not None]
        images.append(draw_boxes(v.rgb, boxes))
        titles.append(f"scene {scene_index} view {v.view_index} ({name})")
    write_png(out, contact_sheet(images, titles, columns=2 if cycles else 4))
    return {"objects": len(scene.objects), "labelled_objects": sum(1 for o in scene.objects if o.class_id != 0),
            "dropped": list(scene.dropped), "views": len(views),
            "settle_steps": scene.settle_steps, "settled": scene.settled, "renderer": backend, "out": str(out), **extra}
