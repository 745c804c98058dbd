"""`factory preview`: simulate and render one scene in this process, write a contact sheet."""

from __future__ import annotations

from pathlib import Path

from factory.scene.spec import SceneConfig
from factory.sheet import DrawBox, color_for, contact_sheet, draw_boxes, write_png


def preview(cfg: SceneConfig, out: Path, scene_index: int = 0) -> dict[str, object]:
    from factory.backends.physics.settle import settle
    from factory.backends.render.renderer import Renderer

    scene = settle(cfg, scene_index)
    with Renderer(cfg.render.backend) as renderer:
        views = renderer.render_scene(cfg, scene_index, scene.objects)
        backend = renderer.backend
    images, titles = [], []
    for v in views:
        boxes = [DrawBox(lab.visible_box, f"{lab.class_name} {lab.visib_fract:.2f}", color_for(lab.class_id), lab.low_visibility)
                 for lab in v.labels if lab.visible_box is not None]
        images.append(draw_boxes(v.rgb, boxes))
        titles.append(f"scene {scene_index} view {v.view_index} ({backend})")
    write_png(out, contact_sheet(images, titles))
    return {"objects": len(scene.objects), "labelled_objects": sum(1 for o in scene.objects if o.class_id != 0),
            "dropped": list(scene.dropped), "views": len(views),
            "settle_steps": scene.settle_steps, "settled": scene.settled, "renderer": backend, "out": str(out)}
