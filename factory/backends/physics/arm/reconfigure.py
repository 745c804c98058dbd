"""Scene reconfiguration by a simulated Franka Panda, and its hand camera's next views.

The arm stands beside the surface's -y edge at the height of its top, facing its centre. It
picks one seeded-random graspable object top-down, carries it above everything else, sets it
down at a free slot of a grid on the surface and withdraws; then the arm is removed and the
scene settles with the simulate worker's criterion. The next capture's cameras come from
forward kinematics at fixed viewing joint configurations: T_world_cam = FK(hand) @ T_HAND_CAM.
Each call owns its pybullet clients (one for physics, one for kinematics), so it is a pure
function of its inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from factory.backends.physics.arm.planning import (
    PLACE_DROP_M,
    VIEW_QS,
    Grasp,
    T_surface_hand,
    arm_base,
    carry_z_m,
    choose_object,
    choose_slot,
    choose_views,
    hand_yaw,
    plan_grasp,
)
from factory.backends.physics.arm.robot import (
    HAND_LINK,
    T_HAND_GRASP,
    Arm,
    ReconfigureError,
    link_pose,
    open_kinematics,
)
from factory.backends.physics.bodies import object_pose
from factory.backends.physics.settle import RestCheck, build_world
from factory.errors import ConfigError
from factory.geometry.sampling import STAGE_RECONFIGURE, rng_for
from factory.geometry.surface import support_region
from factory.geometry.transforms import invert, transform_points
from factory.scene.meshes import PreparedAsset, prepare_asset
from factory.scene.spec import SceneConfig
from factory.scene.state import PlacedObject
from factory.store.messages import objects_from_proto
from schemas import physim_pb2 as pbm


@dataclass(frozen=True)
class Reconfiguration:
    scene: pbm.SceneState  # after the move, settled; same instance ids, assets and classes
    moved_instance_id: int
    place_slot: int  # index into `place_slots(cfg)`
    T_world_cams: list[np.ndarray]  # the next capture's hand-camera poses (forward kinematics)
    settle_steps: int  # after the arm is removed
    arm_steps: int  # simulation steps of the pick and place
    reach_errors_m: tuple[float, ...]  # hand position error at the end of every arm motion










def reconfigure(cfg: SceneConfig, scene: pbm.SceneState, step: int, seed: int, *, n_views: int = 4) -> Reconfiguration:
    """Move one seeded-random object of a settled scene to a free slot, settle, and give the
    next capture's hand-camera poses. `step` counts the scene's reconfigurations and `seed`
    is the run's; with (scene index, step) they seed every choice, so the same inputs give
    the same output, byte for byte."""
    if not 1 <= n_views <= len(VIEW_QS):
        raise ValueError(f"n_views must be in [1, {len(VIEW_QS)}] (the viewing configurations), got {n_views}")
    T_wb = arm_base(cfg)
    rng = rng_for(seed, STAGE_RECONFIGURE, scene.scene_index, step)
    placed = objects_from_proto(scene)
    if not placed:
        raise ReconfigureError(f"scene {scene.scene_index}: no objects to move")
    assets = [asset_of(cfg, o.asset) for o in placed]
    client = pb.connect(pb.DIRECT)
    try:
        bodies = build_world(cfg, assets, [o.T_world_obj for o in placed], client)
        surface_ids = [pb.getBodyUniqueId(i, physicsClientId=client) for i in range(pb.getNumBodies(physicsClientId=client))]
        surface_ids = [b for b in surface_ids if b not in bodies]  # the floor first
        with open_kinematics(T_wb) as kin:
            grasps = [plan_grasp(points_surface(cfg, a, o.T_world_obj)) for a, o in zip(assets, placed)]
            k = choose_object(cfg, grasps, bodies, surface_ids, client, kin, rng, scene.scene_index)
            what = f"scene {scene.scene_index} step {step}: instance {placed[k].instance_id} ({placed[k].asset})"
            slot, slot_xy = choose_slot(cfg, grasps, k, kin, rng, what)
            arm = Arm(client, kin, T_wb, what)
            pick_and_place(cfg, arm, bodies[k], surface_ids[0], grasps, k, slot_xy, what)
            cams = choose_views(cfg, kin, n_views, rng)
        pb.removeBody(arm.body, physicsClientId=client)
        steps, settled = settle_in_place(cfg, bodies, client)
        poses = [object_pose(b, a, client) for b, a in zip(bodies, assets)]
    finally:
        pb.disconnect(physicsClientId=client)
    check_on_surface(cfg, poses, placed, scene.scene_index)
    out = pbm.SceneState()
    out.CopyFrom(scene)
    for msg, T in zip(out.objects, poses):
        msg.ClearField("T_world_obj")
        msg.T_world_obj.extend(T.reshape(-1).tolist())
    out.settle_steps, out.settled = steps, settled
    out.ClearField("T_world_cams")
    out.T_world_cams.extend(np.concatenate([T.reshape(-1) for T in cams]).tolist())
    return Reconfiguration(out, placed[k].instance_id, slot, cams, steps, arm.steps, tuple(arm.errors))


def settle_in_place(cfg: SceneConfig, bodies: Sequence[int], client: int) -> tuple[int, bool]:
    """Step until every body rests: the simulate worker's criterion (steps, settled)."""
    ph = cfg.physics
    calm = steps = 0
    rest = RestCheck(ph, client)
    for b in bodies:
        rest.start(b)
    while steps < ph.max_steps:
        for _ in range(ph.check_every):
            pb.stepSimulation(physicsClientId=client)
        steps += ph.check_every
        moving = [rest.moving(b) for b in bodies]  # every window closed, so each starts where it ends
        calm = 0 if any(moving) else calm + 1
        if calm >= ph.settled_checks:
            return steps, True
    return steps, False


# ---------------------------------------------------------------------------------------------
# Planning




def asset_of(cfg: SceneConfig, name: str) -> PreparedAsset:
    spec = cfg.spec(name)
    if spec is None:
        raise ConfigError(cfg.source, "objects", f"the scene holds {name!r}, which the configuration does not list")
    return prepare_asset(spec)


def points_surface(cfg: SceneConfig, asset: PreparedAsset, T_world_obj: np.ndarray) -> np.ndarray:
    return transform_points(invert(cfg.surface.T) @ T_world_obj, asset.hull_vertices)
























def check_on_surface(cfg: SceneConfig, poses: Sequence[np.ndarray], placed: Sequence[PlacedObject], scene_index: int) -> None:
    (x0, x1), (y0, y1) = support_region(cfg.surface)
    T_sw = invert(cfg.surface.T)
    for T, o in zip(poses, placed):
        p = transform_points(T_sw, T[:3, 3][None])[0]
        if not (x0 - 0.02 <= p[0] <= x1 + 0.02 and y0 - 0.02 <= p[1] <= y1 + 0.02 and p[2] > -0.1):
            raise ReconfigureError(f"scene {scene_index}: instance {o.instance_id} "
                                   f"left the surface during the move (at {np.round(p, 3).tolist()} in the surface frame)")


# ---------------------------------------------------------------------------------------------
# The arm














def pick_and_place(cfg: SceneConfig, arm: Arm, body: int, floor: int, grasps: Sequence[Grasp], k: int,
                    slot_xy: np.ndarray, what: str) -> None:
    """Pre-grasp above, descend, close, attach, lift, carry, lower (to just above the floor,
    measured while held), release, retract."""
    g = grasps[k]
    yaw = hand_yaw(cfg, g)
    carry = carry_z_m(cfg, grasps, k)
    T_ws = cfg.surface.T
    arm.grip(g.opening_m)
    arm.move(T_ws @ T_surface_hand(g.centre_xy, carry, yaw), "pre-grasp")
    arm.move(T_ws @ T_surface_hand(g.centre_xy, g.grasp_z_m, yaw), "descend")
    arm.grip(0.0)
    if not arm.touches(body):
        raise ReconfigureError(f"{what}: the fingers closed without touching it")
    hand = pb.getLinkState(arm.body, HAND_LINK, physicsClientId=arm.client)
    obj = pb.getBasePositionAndOrientation(body, physicsClientId=arm.client)
    rel_pos, rel_quat = pb.multiplyTransforms(*pb.invertTransform(hand[0], hand[1]), obj[0], obj[1])
    cid = pb.createConstraint(arm.body, HAND_LINK, body, -1, pb.JOINT_FIXED, [0, 0, 0], rel_pos, [0, 0, 0],
                              parentFrameOrientation=rel_quat, physicsClientId=arm.client)
    pb.changeConstraint(cid, maxForce=200.0, physicsClientId=arm.client)
    z0 = obj[0][2]
    arm.move(T_ws @ T_surface_hand(g.centre_xy, carry, yaw), "lift")
    lifted = pb.getBasePositionAndOrientation(body, physicsClientId=arm.client)[0][2] - z0
    if lifted < 0.5 * (carry - g.grasp_z_m):
        raise ReconfigureError(f"{what}: it rose only {lifted * 1000:.0f} mm with the hand")
    gap = min(c[8] for c in pb.getClosestPoints(body, floor, 1.0, physicsClientId=arm.client))
    hanging = float((invert(T_ws) @ link_pose(arm.body, HAND_LINK, arm.client) @ T_HAND_GRASP)[2, 3]) - gap
    arm.move(T_ws @ T_surface_hand(slot_xy, carry, yaw), "carry")
    arm.move(T_ws @ T_surface_hand(slot_xy, hanging + PLACE_DROP_M, yaw), "lower")
    pb.removeConstraint(cid, physicsClientId=arm.client)
    arm.grip(g.opening_m)
    arm.move(T_ws @ T_surface_hand(slot_xy, carry, yaw), "retract")
