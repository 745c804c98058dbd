"""Truncation through the real renderer: the duck rendered half out of frame, against the same
camera with an image three times as wide (the same rays, the original image its middle third),
where the whole silhouette is in view and the renderer's own mask counts it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import table_config

from factory.geometry.camera import Intrinsics
from factory.geometry.transforms import make_transform
from factory.scene.load import parse_config
from factory.scene.meshes import prepare_asset
from factory.scene.spec import SceneConfig
from factory.scene.state import PlacedObject

W, H, F = 200, 150, 220.0
DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # an OpenCV camera looking down the world's -z


def duck_scene() -> tuple[SceneConfig, PlacedObject]:
    """The duck alone, centred on the world's origin, seen by a W x H camera."""
    cfg = parse_config(table_config(objects=[{"builtin": "duck"}], scene={"objects": [1, 1]},
                                    camera={"fx": F, "fy": F, "cx": (W - 1) / 2, "cy": (H - 1) / 2, "width": W, "height": H,
                                            "near": 0.05, "far": 3.0}))
    spec = cfg.objects[0]
    v = prepare_asset(spec).vertices
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    return cfg, PlacedObject(1, spec.name, spec.class_name, cfg.class_id(spec.class_name), make_transform(np.eye(3), -centre))


def test_the_truncation_of_a_rendered_object_is_the_share_a_wider_image_shows_outside(renderer) -> None:  # type: ignore[no-untyped-def]
    cfg, obj = duck_scene()
    d = 0.5
    cam_x = -(W - 0.5 - cfg.intrinsics.cx) * d / F  # the object's centre on the right border
    T_world_cam = make_transform(DOWN, np.array([cam_x, 0.0, d]))
    (narrow,) = renderer.render_scene(cfg, 0, (obj,), camera_poses=[T_world_cam], with_surface=False)
    i = cfg.intrinsics
    wide_cfg = replace(cfg, intrinsics=Intrinsics(i.fx, i.fy, i.cx + W, i.cy, 3 * W, H, i.near, i.far))
    (wide,) = renderer.render_scene(wide_cfg, 0, (obj,), camera_poses=[T_world_cam], with_surface=False)
    (a,), (b,) = narrow.labels, wide.labels

    silhouette = wide.mask == 1  # the renderer's whole silhouette
    n_all, n_middle = int(silhouette.sum()), int(silhouette[:, W:2 * W].sum())
    assert n_all > 300 and 0.3 < 1 - n_middle / n_all < 0.7  # about half out of the narrow image
    assert b.truncation == 0.0 and b.amodal_box_unclipped == b.amodal_box  # the wide image holds it all

    assert a.in_view and a.visib_fract == 1.0  # nothing occludes it
    assert a.truncation == pytest.approx(1 - n_middle / n_all, abs=0.03)  # the model's raster against the renderer's mask
    assert a.px_count_full == pytest.approx(n_all, rel=0.05)
    assert a.px_count_all == a.px_count_visib == pytest.approx(n_middle, rel=0.01)  # the same rays, to a few edge pixels
    assert a.visib_fract_full == pytest.approx(n_middle / n_all, abs=0.03)
    assert a.amodal_box is not None and a.amodal_box[2] == W  # clipped, as every consumer uses it
    assert a.amodal_box_unclipped is not None and b.amodal_box is not None
    np.testing.assert_allclose(np.add(a.amodal_box_unclipped, (W, 0, W, 0)), b.amodal_box, atol=1e-6)


def test_a_worker_keeps_one_egl_renderer_for_its_egl_auto_and_cycles_jobs(renderer) -> None:  # type: ignore[no-untyped-def]
    # a second EGL renderer in one process leaves the first one's frames without its bodies:
    # after another module's renderer came and went, this module's duck rendered as 0 pixels
    from factory.handlers.render import renderer_for

    if renderer.backend != "egl":
        pytest.skip("the EGL plugin did not load here: nothing to share")
    for held in ("renderer:auto", "renderer:egl"):
        ctx = {held: renderer}
        assert renderer_for(ctx, "egl") is renderer and renderer_for(ctx, "auto") is renderer
        assert renderer_for(ctx, "cycles") is renderer  # its labels come from the EGL renderer
        assert list(ctx) == [held]


def test_a_second_egl_renderer_in_the_process_is_refused_and_the_first_still_draws(renderer) -> None:  # type: ignore[no-untyped-def]
    from factory.backends.render.renderer import Renderer

    if renderer.backend != "egl":
        pytest.skip("the EGL plugin did not load here: nothing to guard")
    cfg, obj = duck_scene()
    pose = make_transform(DOWN, np.array([0.0, 0.0, 0.5]))
    (before,) = renderer.render_scene(cfg, 0, (obj,), camera_poses=[pose], with_surface=False)
    for backend in ("auto", "egl"):
        with pytest.raises(RuntimeError, match=f"Renderer\\('{backend}'\\): this process already holds an open EGL renderer"):
            Renderer(backend)
    with Renderer("tiny") as tiny:  # TinyRenderer shares nothing with it
        assert tiny.backend == "tiny"
    (after,) = renderer.render_scene(cfg, 0, (obj,), camera_poses=[pose], with_surface=False)
    assert (before.mask == 1).sum() > 300 and np.array_equal(after.mask, before.mask) and np.array_equal(after.rgb, before.rgb)
