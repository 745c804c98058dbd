"""Real pybullet: physics settling, rendering geometry, labels, determinism, lighting."""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
import sys

import cv2
import numpy as np
import pybullet as pb
import pytest
import trimesh
from conftest import ROOT, table_config

from factory.backends.physics.settle import build_world, settle
from factory.geometry.camera import backproject_depth
from factory.geometry.labels import project_mesh
from factory.geometry.sampling import LightingRanges, rng_for, sample_light
from factory.geometry.transforms import make_transform, transform_points
from factory.scene.load import parse_config
from factory.scene.meshes import prepare_asset
from factory.scene.state import PlacedObject


@pytest.fixture(scope="module")
def cfg():
    return parse_config(table_config(num_scenes=3, scene={"objects": [4, 6]}))


@pytest.fixture(scope="module")
def scenes(cfg):
    return [settle(cfg, i) for i in range(3)]


def _posed_mesh(cfg, obj: PlacedObject) -> trimesh.Trimesh:
    a = prepare_asset(next(o for o in cfg.objects if o.name == obj.asset))
    return trimesh.Trimesh(transform_points(obj.T_world_obj, a.vertices), a.faces, process=False)


def test_settled_scenes_are_physical(cfg, scenes):
    for scene in scenes:
        assert scene.settled, f"scene {scene.scene_index} did not settle in {scene.settle_steps} steps"
        assert scene.objects, "every object was dropped"
        client = pb.connect(pb.DIRECT)
        try:
            assets = [prepare_asset(next(o for o in cfg.objects if o.name == p.asset)) for p in scene.objects]
            bodies = build_world(cfg, assets, [p.T_world_obj for p in scene.objects], client)
            for i, j in itertools.combinations(range(len(bodies)), 2):
                pts = pb.getClosestPoints(bodies[i], bodies[j], 0.0, physicsClientId=client)
                depth = min((c[8] for c in pts), default=0.0)
                assert depth > -0.003, f"scene {scene.scene_index}: objects {i},{j} interpenetrate by {-depth * 1000:.1f} mm"
            for p, b in zip(scene.objects, bodies):
                lowest = _posed_mesh(cfg, p).vertices[:, 2].min()
                near_other = any(
                    pb.getClosestPoints(b, o, 0.003, physicsClientId=client) for o in bodies if o != b
                )
                assert lowest > -0.003, f"object {p.asset} sinks {-lowest * 1000:.1f} mm into the surface"
                assert lowest < 0.003 or near_other, f"object {p.asset} floats {lowest * 1000:.1f} mm above the surface"
            # stable: another 0.25 s of physics barely moves anything
            before = [pb.getBasePositionAndOrientation(b, physicsClientId=client)[0] for b in bodies]
            for _ in range(60):
                pb.stepSimulation(physicsClientId=client)
            for b, p0 in zip(bodies, before):
                moved = np.linalg.norm(np.subtract(pb.getBasePositionAndOrientation(b, physicsClientId=client)[0], p0))
                assert moved < 0.005, f"scene {scene.scene_index}: a settled object moved {moved * 1000:.1f} mm"
        finally:
            pb.disconnect(physicsClientId=client)


def test_depth_lands_on_mesh_and_masks_match_projection(cfg, scenes, renderer):
    scene = scenes[0]
    views = renderer.render_scene(cfg, scene.scene_index, scene.objects)
    K = cfg.intrinsics.K
    checked = 0
    for v in views:
        depth_m = v.depth_mm.astype(float) / 1000.0
        for obj, lab in zip(scene.objects, v.labels):
            sel = v.mask == obj.instance_id
            if sel.sum() < 200:
                continue
            d = np.where(sel, depth_m, 0.0)
            pts_world = transform_points(v.T_world_cam, backproject_depth(d, K))
            pts_world = pts_world[np.random.default_rng(0).choice(len(pts_world), min(1500, len(pts_world)), replace=False)]
            _, dist, _ = trimesh.proximity.closest_point(_posed_mesh(cfg, obj), pts_world)
            assert np.median(dist) < 0.002, f"view {v.view_index} {obj.asset}: median {np.median(dist) * 1000:.2f} mm off the mesh"
            if lab.visib_fract > 0.99:
                a = prepare_asset(next(o for o in cfg.objects if o.name == obj.asset))
                uv, _, _ = project_mesh(a.vertices, a.faces, np.linalg.inv(v.T_world_cam) @ obj.T_world_obj, K, 0.01)
                hull_proj = np.zeros(sel.shape, np.uint8)
                cv2.fillConvexPoly(hull_proj, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
                ys, xs = np.nonzero(sel)
                hull_mask = np.zeros(sel.shape, np.uint8)
                cv2.fillConvexPoly(hull_mask, cv2.convexHull(np.c_[xs, ys].astype(np.int32)), 1)
                iou = (hull_proj & hull_mask).sum() / (hull_proj | hull_mask).sum()
                assert iou > 0.9, f"view {v.view_index} {obj.asset}: mask/projection IoU {iou:.3f}"
            checked += 1
    assert checked >= 3


def test_visible_box_inside_amodal_box(cfg, scenes, renderer):
    for scene in scenes:
        for v in renderer.render_scene(cfg, scene.scene_index, scene.objects):
            for lab in v.labels:
                if lab.visible_box is None:
                    continue
                a, b = lab.amodal_box, lab.visible_box
                assert a is not None
                assert b[0] >= a[0] - 1 and b[1] >= a[1] - 1 and b[2] <= a[2] + 1 and b[3] <= a[3] + 1, (a, b)
                assert 0.0 <= lab.visib_fract <= 1.0


def _two_object_scene():
    data = table_config(objects=[{"builtin": "soccerball"}, {"builtin": "jenga"}],
                        cameras={"look_at": [{"eye": [0.6, 0.0, 0.08], "target": [0.0, 0.0, 0.035]}]})
    cfg = parse_config(data)
    ball = PlacedObject(1, "soccerball", "soccerball", 1, make_transform(np.eye(3), np.array([0.0, 0.0, 0.035])))
    # a jenga block standing between camera and ball hides part of it
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    block = PlacedObject(2, "jenga", "jenga", 2, make_transform(Rz, np.array([0.2, 0.03, 0.015])))
    return cfg, ball, block


def test_visibility_alone_and_occluded(renderer):
    cfg, ball, block = _two_object_scene()
    (alone,) = renderer.render_scene(cfg, 0, (ball,))
    assert alone.labels[0].visib_fract == pytest.approx(1.0, abs=1e-3)
    (both,) = renderer.render_scene(cfg, 0, (ball, block))
    occluded = both.labels[0]
    assert 0.05 < occluded.visib_fract < 0.95, occluded.visib_fract
    assert occluded.px_count_visib < alone.labels[0].px_count_visib
    assert both.labels[1].visib_fract == pytest.approx(1.0, abs=1e-3)


def test_low_visibility_is_flagged_not_dropped(renderer):
    cfg, ball, block = _two_object_scene()
    cfg2 = parse_config(table_config(objects=[{"builtin": "soccerball"}, {"builtin": "jenga"}],
                                     cameras={"look_at": [{"eye": [0.6, 0.0, 0.08], "target": [0.0, 0.0, 0.035]}]},
                                     scene={"objects": [1, 2], "min_visible_fraction": 0.99}))
    (view,) = renderer.render_scene(cfg2, 0, (ball, block))
    assert len(view.labels) == 2
    assert view.labels[0].low_visibility and not view.labels[1].low_visibility


def test_lighting_changes_images_with_the_renderer_used(cfg, scenes, renderer):
    ranges = LightingRanges(enabled=True)
    l1, l2 = sample_light(rng_for(1, 9, 0), ranges), sample_light(rng_for(1, 9, 1), ranges)
    objs = scenes[0].objects
    a = renderer.render_scene(cfg, 0, objs, lights=[l1, l1])[0].rgb
    b = renderer.render_scene(cfg, 0, objs, lights=[l2, l2])[0].rgb
    c = renderer.render_scene(cfg, 0, objs, lights=[l1, l1])[0].rgb
    assert np.array_equal(a, c)
    assert np.abs(a.astype(int) - b).mean() > 2.0


def test_tiny_renderer_fallback_labels_agree(cfg, scenes, renderer):
    """The fallback labels the same objects with the same boxes as the EGL renderer (within a
    few pixels: the two rasterise silhouettes differently)."""
    from factory.backends.render.renderer import Renderer

    with Renderer("tiny") as tiny:
        assert tiny.backend == "tiny"
        views = tiny.render_scene(cfg, 0, scenes[0].objects)
    egl = renderer.render_scene(cfg, 0, scenes[0].objects)
    assert views[0].renderer == "tiny" and views[0].rgb.std() > 5
    compared = 0
    for t, e in zip(views, egl):
        seen_t = {lab.instance_id: lab for lab in t.labels if lab.px_count_visib > 100}
        seen_e = {lab.instance_id: lab for lab in e.labels if lab.px_count_visib > 100}
        assert seen_t.keys() == seen_e.keys()
        for i, lab in seen_t.items():
            assert lab.amodal_box == seen_e[i].amodal_box  # from the projected mesh: renderer-independent
            assert max(abs(a - b) for a, b in zip(lab.visible_box, seen_e[i].visible_box)) <= 2.0  # pixels
            assert abs(lab.visib_fract - seen_e[i].visib_fract) < 0.1
            compared += 1
    assert compared >= 3


DETERMINISM_SCRIPT = """
import hashlib, json, sys
sys.path.insert(0, {root!r})
from factory.scene.load import parse_config
from factory.backends.render.renderer import Renderer
from factory.backends.physics.settle import settle
cfg = parse_config(json.loads({cfg!r}))
out = {{}}
with Renderer("auto") as r:
    for i in range(2):
        s = settle(cfg, i)
        out[f"poses{{i}}"] = hashlib.sha256(b"".join(o.T_world_obj.tobytes() for o in s.objects)).hexdigest()
        for v in r.render_scene(cfg, i, s.objects):
            out[f"rgb{{i}}.{{v.view_index}}"] = hashlib.sha256(v.rgb.tobytes()).hexdigest()
            out[f"mask{{i}}.{{v.view_index}}"] = hashlib.sha256(v.mask.tobytes()).hexdigest()
            out[f"depth{{i}}.{{v.view_index}}"] = hashlib.sha256(v.depth_mm.tobytes()).hexdigest()
print("RESULT" + json.dumps(out))
"""


def test_same_seed_in_two_processes_is_byte_identical():
    data = table_config(lighting={"enabled": True})
    script = DETERMINISM_SCRIPT.format(root=str(ROOT), cfg=json.dumps(data))
    runs = []
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True)
        line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
        runs.append(json.loads(line[6:]))
    assert runs[0] == runs[1]
    assert len(runs[0]) == 2 + 2 * 2 * 3
    other = parse_config(dict(data, seed=2))
    assert hashlib.sha256(b"".join(o.T_world_obj.tobytes() for o in settle(other, 0).objects)).hexdigest() != runs[0]["poses0"]


def test_shelf_bin_scene_from_real_calibration(shared_data, renderer):
    from factory.scene.load import load_config

    cfg = load_config(ROOT / "examples" / "apc_shelf.toml")
    scene = settle(cfg, 0)
    assert scene.objects
    T_sw = np.linalg.inv(cfg.surface.T)
    for o in scene.objects:  # everything stays inside the bin
        p = transform_points(T_sw, o.T_world_obj[:3, 3][None])[0]
        assert abs(p[0]) < 0.16 and abs(p[1]) < 0.22 and -0.005 < p[2] < 0.22
    views = renderer.render_scene(cfg, 0, scene.objects)
    assert len(views) == 15
    assert sum(lab.px_count_visib > 0 for v in views for lab in v.labels) > 0


def test_preview_writes_a_contact_sheet(tmp_path):
    import subprocess

    cfg = tmp_path / "t.toml"
    cfg.write_text((ROOT / "examples" / "tabletop.toml").read_text())
    out = tmp_path / "preview.png"
    proc = subprocess.run([sys.executable, "-m", "factory.cli", "preview", "--config", str(cfg), "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    img = cv2.imread(str(out))
    assert info["views"] == 4 and img.shape[1] == 4 * 640 and img.shape[0] == 480 + 22


def test_depth_noise_and_jitter_take_effect_when_enabled(cfg, scenes, renderer):
    from dataclasses import replace

    noisy = replace(cfg, render=replace(cfg.render, depth_noise=True, color_jitter=True))
    clean_v = renderer.render_scene(cfg, 0, scenes[0].objects)[0]
    noisy_v = renderer.render_scene(noisy, 0, scenes[0].objects)[0]
    assert not np.array_equal(clean_v.depth_mm, noisy_v.depth_mm) and not np.array_equal(clean_v.rgb, noisy_v.rgb)
    assert np.array_equal(clean_v.mask, noisy_v.mask)


def test_piles_touch_and_nothing_is_lost(shared_data, renderer):
    """examples/lmo.toml places its objects, mostly upright, over a 0.45 m square and lets them
    settle: objects that touch and occlude in most scenes, re-dropped when something falls off,
    so no object is lost. Every pile comes to rest before the step bound (the LM-O models'
    flickering contacts kept a quarter of them moving to it under an instantaneous-velocity test)."""
    from factory.scene.load import load_config

    cfg = load_config(ROOT / "examples" / "lmo.toml")
    lost, touching, visib = 0, 0, []
    for i in range(8):
        s = settle(cfg, i)
        assert s.settled and s.settle_steps < cfg.physics.max_steps // 2, (i, s.settle_steps)
        lost += len(s.dropped)
        centres = np.array([o.T_world_obj[:3, 3] for o in s.objects])
        radii = {o.name: prepare_asset(o).radius_m for o in cfg.objects}
        r = np.array([radii[o.asset] for o in s.objects])
        d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
        touching += int(np.any((d < (r[:, None] + r[None])) & ~np.eye(len(r), dtype=bool)))
        visib += [lab.visib_fract for v in renderer.render_scene(cfg, i, s.objects)[:2] for lab in v.labels if lab.in_view]
    assert lost == 0 and touching >= 6
    # objects occlude each other (a flat layout would be ~1.0 everywhere)
    assert np.mean(visib) < 0.95 and min(visib) < 0.5


def test_rest_is_judged_by_the_pose_change_over_a_window(cfg):
    """A body with an instantaneous velocity that goes nowhere (flickering contacts) rests; a body
    that moved between two checks with no velocity at the check (the top of a bounce) does not;
    the motion is the window's speed over the tolerance."""
    from factory.backends.physics.settle import RestCheck

    client = pb.connect(pb.DIRECT)
    try:
        asset = prepare_asset(cfg.objects[0])
        b = build_world(cfg, [asset], [make_transform(np.eye(3), [0.0, 0.0, 0.1])], client)[0]
        rest = RestCheck(cfg.physics, client)
        rest.start(b)
        pb.resetBaseVelocity(b, [0.0, 0.0, 0.05], [0.0, 0.0, 0.3], physicsClientId=client)
        assert not rest.moving(b) and rest.motion[b] == 0.0
        window_s = cfg.physics.check_every / cfg.physics.timestep_hz
        pos, quat = pb.getBasePositionAndOrientation(b, physicsClientId=client)
        step = 2 * cfg.physics.linear_tol_m_s * window_s  # twice the tolerated distance in a window
        pb.resetBasePositionAndOrientation(b, [pos[0] + step, pos[1], pos[2]], quat, physicsClientId=client)
        pb.resetBaseVelocity(b, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=client)
        assert rest.moving(b) and rest.motion[b] == pytest.approx(2.0)
        turn = pb.getQuaternionFromEuler([0.0, 0.0, 3 * cfg.physics.angular_tol_rad_s * window_s])
        _, q = pb.multiplyTransforms([0, 0, 0], quat, [0, 0, 0], turn)
        pb.resetBasePositionAndOrientation(b, [pos[0] + step, pos[1], pos[2]], q, physicsClientId=client)
        assert rest.moving(b) and rest.motion[b] == pytest.approx(3.0, rel=1e-3)
        assert not rest.moving(b)  # and nothing changed since
    finally:
        pb.disconnect(physicsClientId=client)


def test_solver_iterations_reach_pybullet():
    from factory.scene.load import load_config

    for name, want in (("tabletop", 10), ("apc_shelf", 50)):
        cfg = load_config(ROOT / "examples" / f"{name}.toml", validate_meshes=False)
        client = pb.connect(pb.DIRECT)
        try:
            build_world(cfg, [], [], client)
            assert cfg.physics.solver_iterations == want
            assert pb.getPhysicsEngineParameters(physicsClientId=client)["numSolverIterations"] == want
        finally:
            pb.disconnect(physicsClientId=client)
    with pytest.raises(Exception, match="solver_iterations"):
        parse_config(table_config(physics={"solver_iterations": 0}))


def test_redrops_bring_fallen_objects_back():
    small = {"kind": "table", "size": [0.16, 0.16, 0.05]}
    base = table_config(num_scenes=4, surface=small, scene={"objects": [5, 6], "margin_m": 0.0, "drop_height_m": 0.15},
                        cameras={"look_at": [{"eye": [0.4, 0.0, 0.5], "target": [0, 0, 0]}]})
    plain = parse_config(base)
    redrop = parse_config({**base, "scene": {**base["scene"], "redrops": 4, "drop_region_m": [0.08, 0.08]}})
    lost_plain = sum(len(settle(plain, i).dropped) for i in range(4))
    lost_redrop = sum(len(settle(redrop, i).dropped) for i in range(4))
    assert lost_plain >= 2 and lost_redrop < lost_plain
    with pytest.raises(Exception, match="drop_region_m"):
        parse_config({**base, "scene": {"drop_region_m": [0.0, 0.1]}})


def test_vhacd_collision_of_a_millimetre_model_has_its_real_size(shared_data):
    """`collision = "vhacd"` on a BOP model in mm (scale 0.001): the decomposition is built from
    scaled vertices, so it must not be scaled a second time."""
    from dataclasses import replace as dc_replace

    from factory.backends.physics.bodies import create_object
    from factory.scene.load import load_config

    cfg = load_config(ROOT / "examples" / "lmo.toml")
    duck = next(o for o in cfg.objects if o.name == "duck")
    client = pb.connect(pb.DIRECT)
    try:
        sizes = {}
        for mode in ("vhacd", "hull"):
            body = create_object(prepare_asset(dc_replace(duck, collision=mode)), np.eye(4), client, visual=False)
            lo, hi = (np.array(v) for v in pb.getAABB(body, physicsClientId=client))
            sizes[mode] = hi - lo
    finally:
        pb.disconnect(client)
    # the convex hull is built from the same scaled vertices: both shapes have the duck's size (~10 cm)
    np.testing.assert_allclose(sizes["vhacd"], sizes["hull"], rtol=0.15)
    assert 0.05 < sizes["vhacd"].max() < 0.3


def test_model_distractors_fall_with_the_pile_in_their_own_texture_and_get_no_label(renderer, shared_data):
    """Distractors drawn from another set of models (the APC objects on a table of built-ins):
    simulated at their own size, drawn with their own texture, never labelled."""
    apc = str(shared_data / "apc" / "objects")
    data = table_config(num_scenes=1, scene={"objects": [2, 2]},
                        distractors={"count": [2, 2], "shapes": 0, "apc": apc, "scale": 1.0,
                                     "only": ["kleenex_tissue_box", "folgers_classic_roast_coffee"]})
    cfg = parse_config(data)
    scene = settle(cfg, 0)
    clutter = [o for o in scene.objects if o.class_id == 0]
    assert clutter and {o.asset for o in clutter} <= {"distractor-kleenex_tissue_box", "distractor-folgers_classic_roast_coffee"}
    assert all(o.class_name == "" for o in clutter)
    labelled = tuple(o for o in scene.objects if o.class_id > 0)
    views, plain = renderer.render_scene(cfg, 0, scene.objects), renderer.render_scene(cfg, 0, labelled)
    seen = 0
    for v, p in zip(views, plain):
        assert {lab.instance_id for lab in v.labels} <= {o.instance_id for o in labelled}
        assert not set(np.unique(v.mask)) & {o.instance_id for o in clutter}
        changed = np.any(v.rgb != p.rgb, axis=2) & (p.mask == 0)
        if changed.sum() > 200:
            seen += 1
            # their own textures (about 36-40 grey levels of spread here; drawn in one flat colour, about 13)
            assert v.rgb[changed].std() > 25.0, f"view {v.view_index}: the distractors are drawn flat, not in their textures"
    assert seen >= 2


def test_distractors_and_textures_render_unlabelled_clutter(renderer):
    data = table_config(num_scenes=2, scene={"objects": [3, 4], "upright_fraction": 1.0},
                        distractors={"count": [3, 3], "shapes": 4, "size_m": [0.05, 0.08]},
                        render={"textures": True, "texture_pool": 4})
    cfg = parse_config(data)
    scene = settle(cfg, 0)
    # a renderer with a history (other objects and their textures loaded first) must render
    # the textured surface as a fresh one does
    plain_cfg = parse_config(table_config(num_scenes=1, scene={"objects": [5, 6]}))
    renderer.render_scene(plain_cfg, 0, settle(plain_cfg, 0).objects)
    clutter = [o for o in scene.objects if o.class_id == 0]
    labelled = [o for o in scene.objects if o.class_id > 0]
    assert len(clutter) + sum(1 for _, r in scene.dropped) >= 3 and clutter, "no distractor was simulated"
    assert all(o.asset.startswith("distractor-") and o.class_name == "" for o in clutter)
    views = renderer.render_scene(cfg, 0, scene.objects)
    plain = renderer.render_scene(cfg, 0, tuple(labelled))
    for v, p in zip(views, plain):
        assert {lab.instance_id for lab in v.labels} == {o.instance_id for o in labelled}
        assert not set(np.unique(v.mask)) & {o.instance_id for o in clutter}, "distractor pixels carry an instance id"
        changed = np.any(v.rgb != p.rgb, axis=2) & (p.mask == 0)
        assert changed.sum() > 50, f"view {v.view_index}: the distractors are not seen"
        far = v.depth_mm >= int(cfg.intrinsics.far * 1000) - 1
        if far.sum() > 1000:  # the textured background where nothing is hit
            assert v.rgb[far].std() > 3.0
    # the same bytes from a fresh renderer (texture cache files reused, pool made anew); and,
    # textures off, the pooled renderer's surface is plain again, as on a renderer never textured.
    # The fresh renderers live in another process: EGL clients of one process share the plugin's
    # GL programs, and closing one leaves the others drawing nothing.
    off = {**data, "render": {"textures": False}}
    untextured = renderer.render_scene(parse_config(off), 0, tuple(labelled))
    script = FRESH_SCRIPT.format(root=str(ROOT), cfg=json.dumps(data), off=json.dumps(off),
                                 labelled=json.dumps([o.instance_id for o in labelled]))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True)
    fresh = json.loads(next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))[6:])
    digest = lambda a: hashlib.sha256(a.tobytes()).hexdigest()  # noqa: E731
    assert [(digest(v.rgb), digest(v.mask)) for v in views] == [tuple(x) for x in fresh["again"]]
    for u, f, p in zip(untextured, fresh["never"], plain):
        assert digest(u.rgb) == f, f"view {u.view_index}: the surface kept its texture"
        assert not np.array_equal(u.rgb, p.rgb)


FRESH_SCRIPT = """
import hashlib, json, sys
sys.path.insert(0, {root!r})
from factory.scene.load import parse_config
from factory.backends.render.renderer import Renderer
from factory.backends.physics.settle import settle
cfg, off = parse_config(json.loads({cfg!r})), parse_config(json.loads({off!r}))
objects = settle(cfg, 0).objects
labelled = tuple(o for o in objects if o.instance_id in set(json.loads({labelled!r})))
d = lambda a: hashlib.sha256(a.tobytes()).hexdigest()
with Renderer("auto") as r:
    again = [(d(v.rgb), d(v.mask)) for v in r.render_scene(cfg, 0, objects)]
with Renderer("auto") as r:
    never = [d(v.rgb) for v in r.render_scene(off, 0, labelled)]
print("RESULT" + json.dumps({{"again": again, "never": never}}))
"""
