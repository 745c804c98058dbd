"""Real pybullet: a simulated Panda moves one object per step of a settled table-top scene, the
scene stays physical, and the next capture's cameras come from the arm's forward kinematics."""

from __future__ import annotations

import hashlib
import itertools
import os
import subprocess
import sys

import numpy as np
import pybullet as pb
import pybullet_data
import pytest
from conftest import ROOT

from factory.backends.physics.arm.planning import VIEW_QS, arm_base, place_slots
from factory.backends.physics.arm.reconfigure import reconfigure
from factory.backends.physics.arm.robot import HAND_LINK, PANDA_URDF, T_HAND_CAM, ReconfigureError
from factory.backends.physics.settle import build_world, settle
from factory.errors import ConfigError
from factory.geometry.camera import project_points
from factory.geometry.surface import support_region
from factory.geometry.transforms import invert, make_transform, matrix_to_pose, pose_to_matrix, transform_points
from factory.scene.load import load_config
from factory.scene.meshes import prepare_asset
from factory.store.messages import objects_from_proto, scene_to_proto
from schemas import physim_pb2 as pbm

# objects spread over a 0.4 m square of the 0.7 m table, so none rests on another
OVERRIDES = {"num_scenes": 1, "scene": {"objects": [4, 4], "drop_region_m": [0.4, 0.4], "redrops": 3}}
STEPS = 3
RUN_SEED = 11


@pytest.fixture(scope="module")
def cfg():
    return load_config(ROOT / "examples" / "tabletop.toml", overrides=OVERRIDES)


@pytest.fixture(scope="module")
def initial(cfg) -> pbm.SceneState:
    s = settle(cfg, 0)
    assert s.settled and len(s.objects) == 4 and not s.dropped
    return scene_to_proto(s, seed=cfg.seed)


@pytest.fixture(scope="module")
def steps(cfg, initial):
    """STEPS consecutive reconfigurations: (scene before, result)."""
    out, scene = [], initial
    for step in range(STEPS):
        r = reconfigure(cfg, scene, step, RUN_SEED)
        out.append((scene, r))
        scene = r.scene
    return out


def _positions(scene: pbm.SceneState) -> np.ndarray:
    return np.array([o.T_world_obj[:3, 3] for o in objects_from_proto(scene)])


def _hull_world(cfg, obj) -> np.ndarray:
    asset = prepare_asset(next(o for o in cfg.objects if o.name == obj.asset))
    return transform_points(obj.T_world_obj, asset.hull_vertices)


def test_each_step_moves_exactly_one_object_to_its_slot(cfg, steps):
    slots = place_slots(cfg)
    for step, (before, r) in enumerate(steps):
        assert [(o.instance_id, o.asset, o.class_name, o.class_id) for o in r.scene.objects] == \
               [(o.instance_id, o.asset, o.class_name, o.class_id) for o in before.objects]
        moved = np.linalg.norm(_positions(r.scene) - _positions(before), axis=1)
        ids = [o.instance_id for o in before.objects]
        k = ids.index(r.moved_instance_id)
        assert moved[k] > 0.03, f"step {step}: the picked object moved only {moved[k] * 1000:.1f} mm"
        others = np.delete(moved, k)
        assert others.max() < 0.005, f"step {step}: another object moved {others.max() * 1000:.1f} mm"
        hull = _hull_world(cfg, objects_from_proto(r.scene)[k])
        centre_xy = (hull[:, :2].min(axis=0) + hull[:, :2].max(axis=0)) / 2
        off = np.linalg.norm(centre_xy - slots[r.place_slot][:2])
        assert off < 0.02, f"step {step}: object rests {off * 1000:.1f} mm from slot {r.place_slot}"
        assert len(r.reach_errors_m) == 6 and max(r.reach_errors_m) < 0.01, r.reach_errors_m
        assert r.scene.settled and r.settle_steps == r.scene.settle_steps > 0


def test_scene_stays_physical_after_every_step(cfg, steps):
    (x0, x1), (y0, y1) = support_region(cfg.surface)
    for step, (_, r) in enumerate(steps):
        placed = objects_from_proto(r.scene)
        assets = [prepare_asset(next(o for o in cfg.objects if o.name == p.asset)) for p in placed]
        client = pb.connect(pb.DIRECT)
        try:
            bodies = build_world(cfg, assets, [p.T_world_obj for p in placed], client)
            surface = [pb.getBodyUniqueId(i, physicsClientId=client) for i in range(pb.getNumBodies(physicsClientId=client))]
            surface = [b for b in surface if b not in bodies]
            for a, b in itertools.chain(itertools.combinations(bodies, 2), itertools.product(bodies, surface)):
                depth = min((c[8] for c in pb.getClosestPoints(a, b, 0.0, physicsClientId=client)), default=0.0)
                assert depth > -0.003, f"step {step}: bodies {a},{b} interpenetrate by {-depth * 1000:.1f} mm"
            for p, b in zip(placed, bodies):
                lowest = transform_points(invert(cfg.surface.T), _hull_world(cfg, p))[:, 2].min()
                supported = lowest < 0.003 or any(pb.getClosestPoints(b, o, 0.003, physicsClientId=client) for o in bodies if o != b)
                assert supported, f"step {step}: {p.asset} floats {lowest * 1000:.1f} mm above the surface"
                c = transform_points(invert(cfg.surface.T), p.T_world_obj[:3, 3][None])[0]
                assert x0 <= c[0] <= x1 and y0 <= c[1] <= y1 and c[2] > -0.003, f"step {step}: {p.asset} left the table: {c}"
            before = [pb.getBasePositionAndOrientation(b, physicsClientId=client)[0] for b in bodies]
            for _ in range(60):
                pb.stepSimulation(physicsClientId=client)
            for p, b, p0 in zip(placed, bodies, before):
                drift = np.linalg.norm(np.subtract(pb.getBasePositionAndOrientation(b, physicsClientId=client)[0], p0))
                assert drift < 0.002, f"step {step}: {p.asset} still moves ({drift * 1000:.1f} mm in 0.25 s)"
        finally:
            pb.disconnect(physicsClientId=client)


def test_cameras_come_from_forward_kinematics_and_see_the_objects(cfg, steps):
    client = pb.connect(pb.DIRECT)
    try:
        pos, quat = matrix_to_pose(arm_base(cfg))
        arm = pb.loadURDF(os.path.join(pybullet_data.getDataPath(), PANDA_URDF), pos.tolist(), quat.tolist(),
                          useFixedBase=True, physicsClientId=client)
        fk = []
        for q in VIEW_QS:
            for j, v in enumerate(q):
                pb.resetJointState(arm, j, v, physicsClientId=client)
            s = pb.getLinkState(arm, HAND_LINK, computeForwardKinematics=True, physicsClientId=client)
            fk.append(pose_to_matrix(np.array(s[4]), np.array(s[5])) @ T_HAND_CAM)
    finally:
        pb.disconnect(physicsClientId=client)
    intr = cfg.intrinsics
    base = arm_base(cfg)[:3, 3]
    for step, (_, r) in enumerate(steps):
        assert len(r.T_world_cams) == 4
        assert np.asarray(r.scene.T_world_cams).size == 16 * 4
        assert np.allclose(np.asarray(r.scene.T_world_cams).reshape(-1, 4, 4), np.array(r.T_world_cams))
        for T in r.T_world_cams:
            R = T[:3, :3]
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0) and np.allclose(T[3], [0, 0, 0, 1])
            assert min(np.abs(T - F).max() for F in fk) < 1e-9, "a camera that is not FK(hand) @ T_HAND_CAM at a viewing configuration"
            assert np.linalg.norm(T[:3, 3] - base) < 1.2 and T[2, 3] > 0.2
            centre = transform_points(invert(T), cfg.surface.T[:3, 3][None])
            uv = project_points(intr.K, centre)[0]
            assert centre[0, 2] > intr.near and 0 <= uv[0] < intr.width and 0 <= uv[1] < intr.height, (step, uv)
        assert len({tuple(np.round(T[:3, 3], 6)) for T in r.T_world_cams}) == 4
        for o in objects_from_proto(r.scene):
            seen = False
            for T in r.T_world_cams:
                pc = transform_points(invert(T), o.T_world_obj[:3, 3][None])
                uv = project_points(intr.K, pc)[0]
                seen |= bool(pc[0, 2] > intr.near and 0 <= uv[0] < intr.width and 0 <= uv[1] < intr.height)
            assert seen, f"step {step}: no camera sees {o.asset}"


RERUN_SCRIPT = """
import hashlib, sys
sys.path.insert(0, {root!r})
from factory.scene.load import load_config
from schemas import physim_pb2 as pbm
from factory.backends.physics.arm.reconfigure import reconfigure
cfg = load_config({path!r}, overrides={overrides!r})
r = reconfigure(cfg, pbm.SceneState.FromString(bytes.fromhex({scene!r})), 0, {seed})
print("RESULT", hashlib.sha256(r.scene.SerializeToString()).hexdigest())
"""


def test_same_inputs_give_identical_poses_in_a_fresh_process_too(cfg, initial, steps):
    first = steps[0][1]
    again = reconfigure(cfg, initial, 0, RUN_SEED)
    assert again.scene.SerializeToString() == first.scene.SerializeToString()
    assert (again.moved_instance_id, again.place_slot) == (first.moved_instance_id, first.place_slot)
    assert all(np.array_equal(a, b) for a, b in zip(again.T_world_cams, first.T_world_cams))
    script = RERUN_SCRIPT.format(root=str(ROOT), path=str(ROOT / "examples" / "tabletop.toml"), overrides=OVERRIDES,
                                 scene=initial.SerializeToString().hex(), seed=RUN_SEED)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True)
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    assert line.split()[1] == hashlib.sha256(first.scene.SerializeToString()).hexdigest()


def test_bad_inputs_fail_clearly(cfg, initial):
    with pytest.raises(ValueError, match="n_views"):
        reconfigure(cfg, initial, 0, RUN_SEED, n_views=len(VIEW_QS) + 1)
    shelf = load_config(ROOT / "examples" / "tabletop.toml", overrides={**OVERRIDES, "surface": {"kind": "shelf_bin"}})
    with pytest.raises(ConfigError, match="surface.kind"):
        reconfigure(shelf, initial, 0, RUN_SEED)
    unknown = pbm.SceneState()
    unknown.CopyFrom(initial)
    unknown.objects[0].asset = "no-such-model"
    with pytest.raises(ConfigError, match="no-such-model"):
        reconfigure(cfg, unknown, 0, RUN_SEED)
    # a ball in the far corner of the table: resting, but beyond the arm's reach
    far = pbm.SceneState(scene_index=0)
    T = make_transform(np.eye(3), np.array([0.31, 0.31, 0.035]))
    far.objects.add(instance_id=1, asset="soccerball", class_name="soccerball", class_id=cfg.class_id("soccerball"),
                    T_world_obj=T.reshape(-1).tolist())
    with pytest.raises(ReconfigureError, match="no object can be picked"):
        reconfigure(cfg, far, 0, RUN_SEED)
