"""Where the arm grasps, where it puts an object, and where its hand camera looks: top-down
grasps from hull points, free slots on the surface, collision-free reachable choices."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from factory.backends.physics.arm.robot import (
    FINGER_MAX_M,
    FINGERTIP_M,
    HOME_Q,
    T_HAND_CAM,
    T_HAND_GRASP,
    Kinematics,
    ReconfigureError,
)
from factory.errors import ConfigError
from factory.geometry.surface import support_region
from factory.geometry.transforms import invert, make_transform, matrix_to_pose, transform_points
from factory.scene.cameras import check_cameras_see_surface
from factory.scene.spec import SceneConfig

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


PLAN_TOL_M = 0.002


PLAN_TOL_RAD = 0.01


YAWS = np.arange(36) * np.pi / 36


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
    check_surface(cfg)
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


def T_surface_hand(centre_xy: np.ndarray, grasp_z_m: float, yaw_rad: float) -> np.ndarray:
    """The hand pointing down with its grasp point at (centre_xy, grasp_z_m), closing along yaw."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[-s, c, 0.0], [c, s, 0.0], [0.0, 0.0, -1.0]])  # columns: x = y cross z, y = closing, z = down
    return make_transform(R, np.array([centre_xy[0], centre_xy[1], grasp_z_m])) @ invert(T_HAND_GRASP)


def hand_yaw(cfg: SceneConfig, g: Grasp) -> float:
    """Of the two equivalent closing directions, the one nearest the hand's natural yaw there."""
    base_xy = (invert(cfg.surface.T) @ arm_base(cfg))[:2, 3]
    to = g.centre_xy - base_xy
    natural = np.arctan2(to[1], to[0]) - np.pi / 2
    options = (g.yaw_rad, g.yaw_rad - np.pi)
    return min(options, key=lambda y: abs((y - natural + np.pi) % (2 * np.pi) - np.pi))


def carry_z_m(cfg: SceneConfig, grasps: Sequence[Grasp], k: int) -> float:
    """Grasp-point height at which the held object clears everything else."""
    g = grasps[k]
    tops = [h.top_m for j, h in enumerate(grasps) if j != k] + [obstacle_top_m(cfg)]
    return max(max(tops) + CARRY_CLEARANCE_M + (g.grasp_z_m - g.bottom_m), g.top_m + 0.1)


def gripper_boxes(g: Grasp, centre_xy: np.ndarray, yaw_rad: float, carry_z_m: float) -> list[tuple[list[float], np.ndarray]]:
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


def is_clear(cfg: SceneConfig, boxes: list[tuple[list[float], np.ndarray]], others: Sequence[int], client: int) -> bool:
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


def reachable(cfg: SceneConfig, kin: Kinematics, Ts_surface_hand: Sequence[np.ndarray]) -> bool:
    q = HOME_Q
    for T in Ts_surface_hand:
        q, err, rot = kin.ik(cfg.surface.T @ T, q)
        if err > PLAN_TOL_M or rot > PLAN_TOL_RAD:
            return False
    return True


def choose_object(cfg: SceneConfig, grasps: Sequence[Grasp], bodies: Sequence[int], surface_ids: Sequence[int], client: int,
                   kin: Kinematics, rng: np.random.Generator, scene_index: int) -> int:
    """Uniform among the objects narrow enough to grasp that the gripper can reach and close on
    without touching anything else, and that nothing rests on (no touching neighbour has its
    centre of mass higher)."""
    com_z = [pb.getBasePositionAndOrientation(b, physicsClientId=client)[0][2] for b in bodies]
    pool = []
    for k, g in enumerate(grasps):
        if g.width_m > MAX_GRASP_WIDTH_M:
            continue
        others = [b for j, b in enumerate(bodies) if j != k]
        yaw = hand_yaw(cfg, g)
        carry = carry_z_m(cfg, grasps, k)
        if not is_clear(cfg, gripper_boxes(g, g.centre_xy, yaw, carry), [*others, *surface_ids], client):
            continue
        touching = [j for j, b in enumerate(bodies) if j != k and
                    pb.getClosestPoints(bodies[k], b, TOUCH_M, physicsClientId=client)]
        if any(com_z[j] > com_z[k] for j in touching):
            continue
        poses = [T_surface_hand(g.centre_xy, z, yaw) for z in (carry, g.grasp_z_m)]
        if reachable(cfg, kin, poses):
            pool.append(k)
    if not pool:
        raise ReconfigureError(f"scene {scene_index}: no object can be picked (graspable, clear of the others, "
                               f"with nothing on it and within the arm's reach)")
    return pool[int(rng.integers(len(pool)))]


def choose_slot(cfg: SceneConfig, grasps: Sequence[Grasp], k: int, kin: Kinematics, rng: np.random.Generator,
                 what: str) -> tuple[int, np.ndarray]:
    """Uniform among the slots where the held object fits clear of the others, on the surface,
    away from where it is, and within reach."""
    g = grasps[k]
    yaw = hand_yaw(cfg, g)
    carry = carry_z_m(cfg, grasps, k)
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
        if reachable(cfg, kin, [T_surface_hand(xy, z, yaw) for z in (carry, place_z)]):
            free.append(i)
    if not free:
        raise ReconfigureError(f"{what}: no free place slot among {len(slots_xy)} for a footprint of radius {g.radius_m:.3f} m")
    i = free[int(rng.integers(len(free)))]
    return i, slots_xy[i]


def choose_views(cfg: SceneConfig, kin: Kinematics, n_views: int, rng: np.random.Generator) -> list[np.ndarray]:
    cams = [kin.fk(q) @ T_HAND_CAM for q in VIEW_QS]
    seeing = [T for T in cams if sees_surface(cfg, T)]
    if len(seeing) < n_views:
        raise ReconfigureError(f"only {len(seeing)} of the {len(VIEW_QS)} viewing configurations see the "
                               f"{cfg.surface.kind} surface; {n_views} asked for")
    idx = np.sort(rng.choice(len(seeing), size=n_views, replace=False))
    return [seeing[int(i)] for i in idx]


def sees_surface(cfg: SceneConfig, T_world_cam: np.ndarray) -> bool:
    try:
        check_cameras_see_surface(replace(cfg, cameras=(tuple(T_world_cam.reshape(-1)),)))
    except ConfigError:
        return False
    return True


def check_surface(cfg: SceneConfig) -> None:
    if cfg.surface.kind == "shelf_bin":
        raise ConfigError(cfg.source, "surface.kind", "a shelf bin is closed on top; the arm picks top-down from a table or a tote")


def obstacle_top_m(cfg: SceneConfig) -> float:
    return 0.0 if cfg.surface.kind == "table" else float(cfg.surface.size[2])
