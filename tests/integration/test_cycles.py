"""The cycles backend with real Blender (bpy), real pybullet and the example configurations, at
tiny images and few samples: its labels are the EGL backend's, its pixels are its own and lie
on the same rays, and a scene gives the same bytes every time."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from factory.backends.blender import BlenderProcess
from factory.backends.physics.settle import settle
from factory.backends.render.cycles import render_cycles
from factory.geometry.camera import Intrinsics
from factory.scene.cameras import scene_camera_poses
from factory.scene.load import load_config
from factory.scene.spec import SceneConfig
from factory.scene.state import ViewRender
from factory.store.messages import label_to_proto

EXAMPLES = ("tabletop", "lmo", "apc_shelf")


def tiny(cfg: SceneConfig, width: int = 96, samples: int = 4, **render: object) -> SceneConfig:
    """The configuration at `width` px wide (the same field of view), drawn by cycles with `samples`."""
    i = cfg.intrinsics
    s = width / i.width
    intr = Intrinsics(i.fx * s, i.fy * s, (i.cx + 0.5) * s - 0.5, (i.cy + 0.5) * s - 0.5, width, round(i.height * s), i.near, i.far)
    return replace(cfg, intrinsics=intr, render=replace(cfg.render, backend="cycles", cycles_samples=samples, **render))


@pytest.fixture(scope="module")
def renderers(renderer):  # type: ignore[no-untyped-def]
    # the session's renderer: a second EGL renderer in this process would spoil its frames
    with BlenderProcess() as blender:
        yield renderer, blender


def _labels(v: ViewRender) -> list[bytes]:
    """A view's labels as the store holds them (boxes, masks' counts, visibility, 6D poses)."""
    return [label_to_proto(lab).SerializeToString() for lab in v.labels]


def _views(cfg: SceneConfig, scene_index: int = 0, n: int = 2) -> list[np.ndarray]:
    return scene_camera_poses(cfg, scene_index)[:n]


@pytest.mark.parametrize("name", EXAMPLES)
def test_labels_are_the_egl_backends_and_the_pixels_are_cycles(name: str, renderers) -> None:  # type: ignore[no-untyped-def]
    renderer, blender = renderers
    cfg = tiny(load_config(ROOT / "examples" / f"{name}.toml"), cycles_denoise=name == "lmo")
    scene = settle(cfg, 0)
    poses = _views(cfg)
    egl = renderer.render_scene(cfg, 0, scene.objects, camera_poses=poses)
    drawn = render_cycles(cfg, 0, scene.objects, renderer, blender, camera_poses=poses)
    assert len(drawn) == len(egl) == 2
    assert any(v.labels for v in egl), "a scene with nothing labelled proves little"
    for e, c in zip(egl, drawn, strict=True):
        assert c.renderer == "cycles" and e.renderer == renderer.backend
        assert _labels(c) == _labels(e) and c.light == e.light  # the same geometric labels, the same light sample
        assert np.array_equal(c.depth_mm, e.depth_mm) and np.array_equal(c.mask, e.mask)
        assert np.array_equal(c.T_world_cam, e.T_world_cam)
        assert c.rgb.shape == e.rgb.shape and c.rgb.dtype == np.uint8
        assert c.rgb.std() > 5 and len(np.unique(c.rgb.reshape(-1, 3), axis=0)) > 50  # a real image
        assert np.abs(c.rgb.astype(int) - e.rgb.astype(int)).mean() > 3  # not the EGL one


def test_cycles_pixels_lie_on_the_labels_rays(renderers) -> None:  # type: ignore[no-untyped-def]
    """Objects alone, one sample: where the labels see nothing Cycles shows the world's plain
    colour, and where they see an object (a pixel inside its mask) Cycles draws it."""
    renderer, blender = renderers
    cfg = tiny(load_config(ROOT / "examples" / "tabletop.toml"), width=128, samples=1, cycles_denoise=False)
    scene = settle(cfg, 1)
    poses = _views(cfg, 1, 4)
    drawn = render_cycles(cfg, 1, scene.objects, renderer, blender, camera_poses=poses, with_surface=False)
    inside_seen = 0
    for v in drawn:
        assert v.seg is not None
        empty, hit = v.seg < 0, v.seg >= 0
        # a pixel and all its neighbours empty (1 px for the pixel filter's reach)
        pad = np.pad(hit, 1)
        near_hit = np.zeros_like(hit)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                near_hit |= pad[1 + dy:1 + dy + hit.shape[0], 1 + dx:1 + dx + hit.shape[1]]
        far = empty & ~near_hit
        world = np.median(v.rgb[far], axis=0)
        assert np.abs(v.rgb[far].astype(int) - world).max() <= 2, "Cycles drew something where the labels see nothing"
        core = hit.copy()  # pixels whose neighbours all show an object
        pad_e = np.pad(empty, 1)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                core &= ~pad_e[1 + dy:1 + dy + hit.shape[0], 1 + dx:1 + dx + hit.shape[1]]
        if core.any():
            differs = np.abs(v.rgb[core].astype(int) - world).max(axis=1) > 8
            assert differs.mean() > 0.95, f"{differs.mean():.2f} of the object pixels look like the world"
            inside_seen += int(core.sum())
    assert inside_seen > 100


def test_a_scene_gives_the_same_bytes_every_time(renderers, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The same scene before and after another one in one Blender process, and in a fresh
    process: identical images (fixed sampling seed and thread count, no state kept)."""
    renderer, blender = renderers
    cfg = tiny(load_config(ROOT / "examples" / "lmo.toml"), width=64, samples=2)
    a, b = settle(cfg, 2), settle(cfg, 3)
    first = render_cycles(cfg, 2, a.objects, renderer, blender, camera_poses=_views(cfg, 2, 1))
    render_cycles(cfg, 3, b.objects, renderer, blender, camera_poses=_views(cfg, 3, 1))
    again = render_cycles(cfg, 2, a.objects, renderer, blender, camera_poses=_views(cfg, 2, 1))
    with BlenderProcess() as fresh:
        anew = render_cycles(cfg, 2, a.objects, renderer, fresh, camera_poses=_views(cfg, 2, 1))
    for x, y, z in zip(first, again, anew, strict=True):
        assert x.rgb.tobytes() == y.rgb.tobytes() == z.rgb.tobytes()
    other = render_cycles(replace(cfg, seed=cfg.seed + 1), 2, a.objects, renderer, blender, camera_poses=_views(cfg, 2, 1))
    assert other[0].rgb.tobytes() != first[0].rgb.tobytes()  # another run seed: other materials and noise
