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

import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import pybullet as pb
import pybullet_data
from scipy.spatial.transform import Rotation, Slerp

from factory.backends.physics.bodies import object_pose
from factory.backends.physics.settle import RestCheck, build_world
from factory.errors import ConfigError, FactoryError
from factory.geometry.sampling import STAGE_RECONFIGURE, rng_for
from factory.geometry.surface import support_region
from factory.geometry.transforms import invert, make_transform, matrix_to_pose, pose_to_matrix, transform_points
from factory.scene.cameras import check_cameras_see_surface
from factory.scene.meshes import PreparedAsset, prepare_asset
from factory.scene.spec import SceneConfig
from factory.scene.state import PlacedObject
from factory.store.messages import objects_from_proto
from schemas import physim_pb2 as pbm

PANDA_URDF = "franka_panda/panda.urdf"
ARM_JOINTS = tuple(range(7))
ARM_FORCES_N = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_JOINTS = (9, 10)
FINGER_FORCE_N = 20.0
FINGER_MAX_M = 0.04  # per finger: the gap between the pads is twice the joint value
HAND_LINK = 8
HOME_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
# The grasp point between the finger pads, and the pads' tips, on the hand's approach axis (z).
T_HAND_GRASP = make_transform(np.eye(3), np.array([0.0, 0.0, 0.105]))
FINGERTIP_M = 0.112
# A wrist camera (OpenCV axes) in front of the hand, looking along the approach axis; image up
# points along the hand's +x, which faces away from the base when the hand points down.
T_HAND_CAM = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.07, 0.0, 0.02]))
# Viewing joint configurations: the hand camera looks at the surface centre from the arm's side
# (solved once for a base 0.47 m from the centre, as for examples/tabletop.toml).
VIEW_QS: tuple[tuple[float, ...], ...] = (
    (0.0, -1.744, 0.0, -2.895, 0.0, 1.622, 0.785),
    (0.0, -0.845, 0.0, -2.328, 0.0, 1.643, 0.785),
    (-0.02, -1.273, 0.887, -2.628, 0.307, 1.793, 1.928),
    (0.019, -1.273, -0.887, -2.628, -0.306, 1.793, -0.357),
    (-0.691, -0.823, 1.426, -2.202, 0.181, 1.866, 2.503),
    (0.691, -0.822, -1.426, -2.202, -0.181, 1.866, -0.932),
    (0.082, -1.723, 0.443, -2.647, 0.205, 1.44, 1.325),
    (-0.082, -1.723, -0.443, -2.647, -0.205, 1.44, 0.246),
)

BASE_OFFSET_M = 0.12  # from the surface's -y edge to the arm's base axis
MAX_GRASP_WIDTH_M = 0.07
OPEN_MARGIN_M = 0.012  # each pad this far outside the object when the gripper is opened
GRASP_DEPTH_M = 0.025  # fingertips this far below the object's top...
TIP_ABOVE_BOTTOM_M = 0.006  # ...but never lower than this above its bottom
TOUCH_M = 0.005
SLOT_GRID = 5
SLOT_MARGIN_M = 0.05
SLOT_CLEARANCE_M = 0.015
MIN_MOVE_M = 0.05
CARRY_CLEARANCE_M = 0.05
PLACE_DROP_M = 0.004
WAYPOINT_M = 0.01
WAYPOINT_RAD = 0.05
STEPS_PER_WAYPOINT = 4
CONVERGE_STEPS = 240
REACH_TOL_M = 0.01
PLAN_TOL_M = 0.002
PLAN_TOL_RAD = 0.01
REACH_TOL_RAD = 0.05
YAWS = np.arange(36) * np.pi / 36


class ReconfigureError(FactoryError):
    """The arm cannot rearrange this scene: nothing graspable, no free slot, a target missed."""


@dataclass(frozen=True)
class Reconfiguration:
    scene: pbm.SceneState  # after the move, settled; same instance ids, assets and classes
    moved_instance_id: int
    place_slot: int  # index into `place_slots(cfg)`
    T_world_cams: list[np.ndarray]  # the next capture's hand-camera poses (forward kinematics)
    settle_steps: int  # after the arm is removed
    arm_steps: int  # simulation steps of the pick and place
    reach_errors_m: tuple[float, ...]  # hand position error at the end of every arm motion


@dataclass(frozen=True)
class Grasp:
    """A top-down grasp in the surface frame; the pads close along (cos yaw, sin yaw)."""

    centre_xy: np.ndarray
    yaw_rad: float
    width_m: float
    top_m: float
    bottom_m: float
    radius_m: float  # footprint radius about centre_xy

    @property
    def grasp_z_m(self) -> float:
        tip = max(self.top_m - GRASP_DEPTH_M, self.bottom_m + TIP_ABOVE_BOTTOM_M)
        return tip + FINGERTIP_M - float(T_HAND_GRASP[2, 3])

    @property
    def opening_m(self) -> float:
        return min(FINGER_MAX_M, self.width_m / 2 + OPEN_MARGIN_M)


def plan_grasp(points_surface: np.ndarray) -> Grasp:
    """The grasp across the narrowest horizontal extent of an object's hull points."""
    xy = points_surface[:, :2]
    dirs = np.stack([np.cos(YAWS), np.sin(YAWS)], axis=1)
    proj = xy @ dirs.T
    widths = proj.max(axis=0) - proj.min(axis=0)
    i = int(np.argmin(widths))
    d, n = dirs[i], np.array([-dirs[i, 1], dirs[i, 0]])
    a, b = proj[:, i], xy @ n
    centre = d * (a.max() + a.min()) / 2 + n * (b.max() + b.min()) / 2
    radius = float(np.linalg.norm(xy - centre, axis=1).max())
    z = points_surface[:, 2]
    return Grasp(centre, float(YAWS[i]), float(widths[i]), float(z.max()), float(z.min()), radius)


def arm_base(cfg: SceneConfig) -> np.ndarray:
    """T_world_base: beside the surface's -y edge, at its top's height, facing its centre."""
    _check_surface(cfg)
    wall = cfg.surface.wall_m if cfg.surface.kind != "table" else 0.0
    y = -(cfg.surface.size[1] / 2 + wall + BASE_OFFSET_M)
    R = Rotation.from_euler("z", np.pi / 2).as_matrix()
    return cfg.surface.T @ make_transform(R, np.array([0.0, y, 0.0]))


def place_slots(cfg: SceneConfig) -> np.ndarray:
    """World positions (N x 3, on the surface top) of the place grid's slots, in a fixed order."""
    (x0, x1), (y0, y1) = support_region(cfg.surface, max(cfg.scene.margin_m, SLOT_MARGIN_M))
    gx, gy = np.meshgrid(np.linspace(x0, x1, SLOT_GRID), np.linspace(y0, y1, SLOT_GRID))
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    return transform_points(cfg.surface.T, pts)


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
    assets = [_asset(cfg, o.asset) for o in placed]
    client = pb.connect(pb.DIRECT)
    try:
        bodies = build_world(cfg, assets, [o.T_world_obj for o in placed], client)
        surface_ids = [pb.getBodyUniqueId(i, physicsClientId=client) for i in range(pb.getNumBodies(physicsClientId=client))]
        surface_ids = [b for b in surface_ids if b not in bodies]  # the floor first
        with _kinematics(T_wb) as kin:
            grasps = [plan_grasp(_points_surface(cfg, a, o.T_world_obj)) for a, o in zip(assets, placed)]
            k = _choose_object(cfg, grasps, bodies, surface_ids, client, kin, rng, scene.scene_index)
            what = f"scene {scene.scene_index} step {step}: instance {placed[k].instance_id} ({placed[k].asset})"
            slot, slot_xy = _choose_slot(cfg, grasps, k, kin, rng, what)
            arm = _Arm(client, kin, T_wb, what)
            _pick_and_place(cfg, arm, bodies[k], surface_ids[0], grasps, k, slot_xy, what)
            cams = _choose_views(cfg, kin, n_views, rng)
        pb.removeBody(arm.body, physicsClientId=client)
        steps, settled = settle_in_place(cfg, bodies, client)
        poses = [object_pose(b, a, client) for b, a in zip(bodies, assets)]
    finally:
        pb.disconnect(physicsClientId=client)
    _check_on_surface(cfg, poses, placed, scene.scene_index)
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


def _check_surface(cfg: SceneConfig) -> None:
    if cfg.surface.kind == "shelf_bin":
        raise ConfigError(cfg.source, "surface.kind", "a shelf bin is closed on top; the arm picks top-down from a table or a tote")


def _asset(cfg: SceneConfig, name: str) -> PreparedAsset:
    spec = cfg.spec(name)
    if spec is None:
        raise ConfigError(cfg.source, "objects", f"the scene holds {name!r}, which the configuration does not list")
    return prepare_asset(spec)


def _points_surface(cfg: SceneConfig, asset: PreparedAsset, T_world_obj: np.ndarray) -> np.ndarray:
    return transform_points(invert(cfg.surface.T) @ T_world_obj, asset.hull_vertices)


def _obstacle_top_m(cfg: SceneConfig) -> float:
    return 0.0 if cfg.surface.kind == "table" else float(cfg.surface.size[2])


def _T_surface_hand(centre_xy: np.ndarray, grasp_z_m: float, yaw_rad: float) -> np.ndarray:
    """The hand pointing down with its grasp point at (centre_xy, grasp_z_m), closing along yaw."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[-s, c, 0.0], [c, s, 0.0], [0.0, 0.0, -1.0]])  # columns: x = y cross z, y = closing, z = down
    return make_transform(R, np.array([centre_xy[0], centre_xy[1], grasp_z_m])) @ invert(T_HAND_GRASP)


def _hand_yaw(cfg: SceneConfig, g: Grasp) -> float:
    """Of the two equivalent closing directions, the one nearest the hand's natural yaw there."""
    base_xy = (invert(cfg.surface.T) @ arm_base(cfg))[:2, 3]
    to = g.centre_xy - base_xy
    natural = np.arctan2(to[1], to[0]) - np.pi / 2
    options = (g.yaw_rad, g.yaw_rad - np.pi)
    return min(options, key=lambda y: abs((y - natural + np.pi) % (2 * np.pi) - np.pi))


def _carry_z_m(cfg: SceneConfig, grasps: Sequence[Grasp], k: int) -> float:
    """Grasp-point height at which the held object clears everything else."""
    g = grasps[k]
    tops = [h.top_m for j, h in enumerate(grasps) if j != k] + [_obstacle_top_m(cfg)]
    return max(max(tops) + CARRY_CLEARANCE_M + (g.grasp_z_m - g.bottom_m), g.top_m + 0.1)


def _gripper_boxes(g: Grasp, centre_xy: np.ndarray, yaw_rad: float, carry_z_m: float) -> list[tuple[list[float], np.ndarray]]:
    """(half extents, T_surface_box) of the volume the fingers and palm sweep on the way down."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # x: closing direction
    tip = g.grasp_z_m + float(T_HAND_GRASP[2, 3]) - FINGERTIP_M
    palm = tip + 0.05
    hz = (palm - tip) / 2
    boxes = []
    for side in (-1.0, 1.0):
        p = np.array([centre_xy[0], centre_xy[1], tip + hz]) + side * (g.opening_m + 0.015) * R[:, 0]
        boxes.append(([0.017, 0.017, hz], make_transform(R, p)))
    top = max(carry_z_m + float(T_HAND_GRASP[2, 3]), palm + 0.02)
    boxes.append(([0.105, 0.04, (top - palm) / 2], make_transform(R, np.array([centre_xy[0], centre_xy[1], (top + palm) / 2]))))
    return boxes


def _clear(cfg: SceneConfig, boxes: list[tuple[list[float], np.ndarray]], others: Sequence[int], client: int) -> bool:
    """Whether no body touches any of the boxes (surface frame). The shapes live as long as the
    client: pybullet's removeCollisionShape only prints that it does not free them."""
    for half, T_sb in boxes:
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
        pos, quat = matrix_to_pose(cfg.surface.T @ T_sb)
        for b in others:
            if pb.getClosestPoints(-1, b, 0.0, collisionShapeA=shape, collisionShapePositionA=pos.tolist(),
                                   collisionShapeOrientationA=quat.tolist(), physicsClientId=client):
                return False
    return True


def _reachable(cfg: SceneConfig, kin: _Kinematics, Ts_surface_hand: Sequence[np.ndarray]) -> bool:
    q = HOME_Q
    for T in Ts_surface_hand:
        q, err, rot = kin.ik(cfg.surface.T @ T, q)
        if err > PLAN_TOL_M or rot > PLAN_TOL_RAD:
            return False
    return True


def _choose_object(cfg: SceneConfig, grasps: Sequence[Grasp], bodies: Sequence[int], surface_ids: Sequence[int], client: int,
                   kin: _Kinematics, rng: np.random.Generator, scene_index: int) -> int:
    """Uniform among the objects narrow enough to grasp that the gripper can reach and close on
    without touching anything else, and that nothing rests on (no touching neighbour has its
    centre of mass higher)."""
    com_z = [pb.getBasePositionAndOrientation(b, physicsClientId=client)[0][2] for b in bodies]
    pool = []
    for k, g in enumerate(grasps):
        if g.width_m > MAX_GRASP_WIDTH_M:
            continue
        others = [b for j, b in enumerate(bodies) if j != k]
        yaw = _hand_yaw(cfg, g)
        carry = _carry_z_m(cfg, grasps, k)
        if not _clear(cfg, _gripper_boxes(g, g.centre_xy, yaw, carry), [*others, *surface_ids], client):
            continue
        touching = [j for j, b in enumerate(bodies) if j != k and
                    pb.getClosestPoints(bodies[k], b, TOUCH_M, physicsClientId=client)]
        if any(com_z[j] > com_z[k] for j in touching):
            continue
        poses = [_T_surface_hand(g.centre_xy, z, yaw) for z in (carry, g.grasp_z_m)]
        if _reachable(cfg, kin, poses):
            pool.append(k)
    if not pool:
        raise ReconfigureError(f"scene {scene_index}: no object can be picked (graspable, clear of the others, "
                               f"with nothing on it and within the arm's reach)")
    return pool[int(rng.integers(len(pool)))]


def _choose_slot(cfg: SceneConfig, grasps: Sequence[Grasp], k: int, kin: _Kinematics, rng: np.random.Generator,
                 what: str) -> tuple[int, np.ndarray]:
    """Uniform among the slots where the held object fits clear of the others, on the surface,
    away from where it is, and within reach."""
    g = grasps[k]
    yaw = _hand_yaw(cfg, g)
    carry = _carry_z_m(cfg, grasps, k)
    place_z = g.grasp_z_m - g.bottom_m + PLACE_DROP_M
    (x0, x1), (y0, y1) = support_region(cfg.surface)
    slots_xy = transform_points(invert(cfg.surface.T), place_slots(cfg))[:, :2]
    free = []
    edge = g.radius_m + (g.top_m - g.bottom_m) / 2  # on the surface even if it tips over once set down
    for i, xy in enumerate(slots_xy):
        if not (x0 + edge <= xy[0] <= x1 - edge and y0 + edge <= xy[1] <= y1 - edge):
            continue
        if np.linalg.norm(xy - g.centre_xy) < MIN_MOVE_M:
            continue
        if any(np.linalg.norm(h.centre_xy - xy) < g.radius_m + h.radius_m + SLOT_CLEARANCE_M
               for j, h in enumerate(grasps) if j != k):
            continue
        if _reachable(cfg, kin, [_T_surface_hand(xy, z, yaw) for z in (carry, place_z)]):
            free.append(i)
    if not free:
        raise ReconfigureError(f"{what}: no free place slot among {len(slots_xy)} for a footprint of radius {g.radius_m:.3f} m")
    i = free[int(rng.integers(len(free)))]
    return i, slots_xy[i]


def _choose_views(cfg: SceneConfig, kin: _Kinematics, n_views: int, rng: np.random.Generator) -> list[np.ndarray]:
    cams = [kin.fk(q) @ T_HAND_CAM for q in VIEW_QS]
    seeing = [T for T in cams if _sees_surface(cfg, T)]
    if len(seeing) < n_views:
        raise ReconfigureError(f"only {len(seeing)} of the {len(VIEW_QS)} viewing configurations see the "
                               f"{cfg.surface.kind} surface; {n_views} asked for")
    idx = np.sort(rng.choice(len(seeing), size=n_views, replace=False))
    return [seeing[int(i)] for i in idx]


def _sees_surface(cfg: SceneConfig, T_world_cam: np.ndarray) -> bool:
    try:
        check_cameras_see_surface(replace(cfg, cameras=(tuple(T_world_cam.reshape(-1)),)))
    except ConfigError:
        return False
    return True


def _check_on_surface(cfg: SceneConfig, poses: Sequence[np.ndarray], placed: Sequence[PlacedObject], scene_index: int) -> None:
    (x0, x1), (y0, y1) = support_region(cfg.surface)
    T_sw = invert(cfg.surface.T)
    for T, o in zip(poses, placed):
        p = transform_points(T_sw, T[:3, 3][None])[0]
        if not (x0 - 0.02 <= p[0] <= x1 + 0.02 and y0 - 0.02 <= p[1] <= y1 + 0.02 and p[2] > -0.1):
            raise ReconfigureError(f"scene {scene_index}: instance {o.instance_id} "
                                   f"left the surface during the move (at {np.round(p, 3).tolist()} in the surface frame)")


# ---------------------------------------------------------------------------------------------
# The arm


class _Kinematics:
    """A kinematics-only Panda in its own client: IK that may reset joints freely, and FK."""

    def __init__(self, client: int, T_world_base: np.ndarray) -> None:
        self.client = client
        self.body = _load_panda(client, T_world_base)
        info = [pb.getJointInfo(self.body, j, physicsClientId=client) for j in range(pb.getNumJoints(self.body, physicsClientId=client))]
        movable = [i for i in info if i[2] != pb.JOINT_FIXED]
        self.lower = [float(i[8]) for i in movable]
        self.upper = [float(i[9]) for i in movable]
        self.ranges = [u - lo for lo, u in zip(self.lower, self.upper)]

    def _set(self, q: Sequence[float]) -> None:
        for j, v in zip(ARM_JOINTS, q):
            pb.resetJointState(self.body, j, float(v), physicsClientId=self.client)

    def fk(self, q: Sequence[float]) -> np.ndarray:
        """T_world_hand at joint configuration q."""
        self._set(q)
        return _link_pose(self.body, HAND_LINK, self.client)

    def ik(self, T_world_hand: np.ndarray, seed: Sequence[float], rounds: int = 20) -> tuple[tuple[float, ...], float, float]:
        """Joint configuration for a hand pose, and its position (m) and rotation (rad) errors."""
        pos, quat = matrix_to_pose(T_world_hand)
        q = tuple(float(v) for v in seed)
        err = rot = np.inf
        for _ in range(rounds):
            self._set(q)
            sol = pb.calculateInverseKinematics(
                self.body, HAND_LINK, pos.tolist(), quat.tolist(), lowerLimits=self.lower, upperLimits=self.upper,
                jointRanges=self.ranges, restPoses=list(q) + [FINGER_MAX_M, FINGER_MAX_M],
                maxNumIterations=100, residualThreshold=1e-6, physicsClientId=self.client,
            )
            q = tuple(float(np.clip(v, lo, hi)) for v, lo, hi in zip(sol[:7], self.lower, self.upper))
            T = self.fk(q)
            err = float(np.linalg.norm(T[:3, 3] - pos))
            rot = _angle_rad(T, T_world_hand)
            if err < 1e-4 and rot < 1e-3:
                break
        return q, err, rot


@contextmanager
def _kinematics(T_world_base: np.ndarray) -> Iterator[_Kinematics]:
    client = pb.connect(pb.DIRECT)
    try:
        yield _Kinematics(client, T_world_base)
    finally:
        pb.disconnect(physicsClientId=client)


def _load_panda(client: int, T_world_base: np.ndarray) -> int:
    pos, quat = matrix_to_pose(T_world_base)
    body = pb.loadURDF(os.path.join(pybullet_data.getDataPath(), PANDA_URDF), pos.tolist(), quat.tolist(),
                       useFixedBase=True, physicsClientId=client)
    for j, v in zip(ARM_JOINTS, HOME_Q):
        pb.resetJointState(body, j, v, physicsClientId=client)
    for j in FINGER_JOINTS:
        pb.resetJointState(body, j, FINGER_MAX_M, physicsClientId=client)
    return body


def _angle_rad(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).as_rotvec()))


def _link_pose(body: int, link: int, client: int) -> np.ndarray:
    s = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    return pose_to_matrix(np.array(s[4]), np.array(s[5]))


class _Arm:
    """The simulated Panda: joint position control along IK waypoints; every reach is checked."""

    def __init__(self, client: int, kin: _Kinematics, T_world_base: np.ndarray, what: str) -> None:
        self.client, self.kin, self.what = client, kin, what
        self.body = _load_panda(client, T_world_base)
        self.q: tuple[float, ...] = HOME_Q
        self.fingers_m = FINGER_MAX_M
        self.target = _link_pose(self.body, HAND_LINK, client)
        self.errors: list[float] = []
        self.steps = 0
        self._command()

    def _command(self) -> None:
        pb.setJointMotorControlArray(self.body, ARM_JOINTS, pb.POSITION_CONTROL, targetPositions=list(self.q),
                                     forces=list(ARM_FORCES_N), physicsClientId=self.client)
        pb.setJointMotorControlArray(self.body, FINGER_JOINTS, pb.POSITION_CONTROL, targetPositions=[self.fingers_m] * 2,
                                     forces=[FINGER_FORCE_N] * 2, physicsClientId=self.client)

    def step(self, n: int) -> None:
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)
        self.steps += n

    def joint_positions(self, joints: Sequence[int]) -> np.ndarray:
        return np.array([s[0] for s in pb.getJointStates(self.body, joints, physicsClientId=self.client)])

    def move(self, T_world_hand: np.ndarray, phase: str) -> None:
        """Straight line (position) and slerp (orientation) from the last target to this one."""
        T0 = self.target
        d = float(np.linalg.norm(T_world_hand[:3, 3] - T0[:3, 3]))
        rots = Rotation.from_matrix(np.stack([T0[:3, :3], T_world_hand[:3, :3]]))
        angle = float(np.linalg.norm((rots[0].inv() * rots[1]).as_rotvec()))
        n = max(1, int(np.ceil(max(d / WAYPOINT_M, angle / WAYPOINT_RAD))))
        slerp = Slerp([0.0, 1.0], rots)
        for i in range(1, n + 1):
            t = i / n
            T = make_transform(slerp(t).as_matrix(), (1 - t) * T0[:3, 3] + t * T_world_hand[:3, 3])
            self.q, _, _ = self.kin.ik(T, self.q)
            self._command()
            self.step(STEPS_PER_WAYPOINT)
        for _ in range(CONVERGE_STEPS // 12):
            if np.abs(self.joint_positions(ARM_JOINTS) - self.q).max() < 1e-3:
                break
            self.step(12)
        self.target = T_world_hand
        T = _link_pose(self.body, HAND_LINK, self.client)
        err, rot = float(np.linalg.norm(T[:3, 3] - T_world_hand[:3, 3])), _angle_rad(T, T_world_hand)
        self.errors.append(err)
        if err > REACH_TOL_M or rot > REACH_TOL_RAD:
            raise ReconfigureError(f"{self.what}: {phase}: the hand stopped {err * 1000:.1f} mm and {np.degrees(rot):.1f} deg from its "
                                   f"target at {np.round(T_world_hand[:3, 3], 3).tolist()} (tolerance {REACH_TOL_M * 1000:.0f} mm, "
                                   f"{np.degrees(REACH_TOL_RAD):.0f} deg)")

    def grip(self, fingers_m: float) -> None:
        self.fingers_m = fingers_m
        self._command()
        self.step(24)
        for _ in range(CONVERGE_STEPS // 12):
            before = self.joint_positions(FINGER_JOINTS)
            self.step(12)
            if np.abs(self.joint_positions(FINGER_JOINTS) - before).max() < 1e-4:
                break

    def touches(self, body: int) -> bool:
        return any(pb.getContactPoints(self.body, body, linkIndexA=f, physicsClientId=self.client) for f in FINGER_JOINTS)


def _pick_and_place(cfg: SceneConfig, arm: _Arm, body: int, floor: int, grasps: Sequence[Grasp], k: int,
                    slot_xy: np.ndarray, what: str) -> None:
    """Pre-grasp above, descend, close, attach, lift, carry, lower (to just above the floor,
    measured while held), release, retract."""
    g = grasps[k]
    yaw = _hand_yaw(cfg, g)
    carry = _carry_z_m(cfg, grasps, k)
    T_ws = cfg.surface.T
    arm.grip(g.opening_m)
    arm.move(T_ws @ _T_surface_hand(g.centre_xy, carry, yaw), "pre-grasp")
    arm.move(T_ws @ _T_surface_hand(g.centre_xy, g.grasp_z_m, yaw), "descend")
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
    arm.move(T_ws @ _T_surface_hand(g.centre_xy, carry, yaw), "lift")
    lifted = pb.getBasePositionAndOrientation(body, physicsClientId=arm.client)[0][2] - z0
    if lifted < 0.5 * (carry - g.grasp_z_m):
        raise ReconfigureError(f"{what}: it rose only {lifted * 1000:.0f} mm with the hand")
    gap = min(c[8] for c in pb.getClosestPoints(body, floor, 1.0, physicsClientId=arm.client))
    hanging = float((invert(T_ws) @ _link_pose(arm.body, HAND_LINK, arm.client) @ T_HAND_GRASP)[2, 3]) - gap
    arm.move(T_ws @ _T_surface_hand(slot_xy, carry, yaw), "carry")
    arm.move(T_ws @ _T_surface_hand(slot_xy, hanging + PLACE_DROP_M, yaw), "lower")
    pb.removeConstraint(cid, physicsClientId=arm.client)
    arm.grip(g.opening_m)
    arm.move(T_ws @ _T_surface_hand(slot_xy, carry, yaw), "retract")
