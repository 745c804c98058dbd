"""Drop a random subset of objects onto the surface and let pybullet settle them."""

from __future__ import annotations

import numpy as np
import pybullet as pb

from factory.backends.physics.bodies import create_object, create_surface, object_pose, set_object_pose
from factory.geometry.sampling import STAGE_SIMULATE, rng_for, sample_drop_position, sample_object_rotation
from factory.geometry.surface import inner_height, support_region
from factory.geometry.transforms import invert, pose_to_matrix, transform_points
from factory.scene.meshes import PreparedAsset, prepare_asset
from factory.scene.spec import ObjectSpec, PhysicsSettings, SceneConfig
from factory.scene.state import PlacedObject, SettledScene


def choose_objects(cfg: SceneConfig, rng: np.random.Generator) -> list[int]:
    """Indices into cfg.objects; without replacement while there are enough models."""
    n = int(rng.integers(cfg.scene.objects_min, cfg.scene.objects_max + 1))
    replace = n > len(cfg.objects)
    return [int(i) for i in rng.choice(len(cfg.objects), size=n, replace=replace)]


def choose_distractors(cfg: SceneConfig, rng: np.random.Generator) -> list[ObjectSpec]:
    """Unlabelled clutter for this scene (none, and no draw, when `[distractors]` is absent)."""
    d = cfg.distractors
    if not d.enabled:
        return []
    n = int(rng.integers(d.count[0], d.count[1] + 1))
    return [d.specs[int(i)] for i in rng.choice(len(d.specs), size=n, replace=n > len(d.specs))]


def drop_region(cfg: SceneConfig) -> tuple[tuple[float, float], tuple[float, float]]:
    """Where objects are dropped (surface frame): the support region, or a centred area of it."""
    xr, yr = support_region(cfg.surface, cfg.scene.margin_m)
    if cfg.scene.drop_region_m is None:
        return xr, yr
    w, d = cfg.scene.drop_region_m
    cx, cy = (xr[0] + xr[1]) / 2, (yr[0] + yr[1]) / 2
    return ((max(xr[0], cx - w / 2), min(xr[1], cx + w / 2)), (max(yr[0], cy - d / 2), min(yr[1], cy + d / 2)))


def initial_poses(cfg: SceneConfig, assets: list[PreparedAsset], rng: np.random.Generator) -> list[np.ndarray | None]:
    """x, y uniform over the surface, rotation uniform on SO(3) (or upright, see
    `upright_fraction`), z fixed above the surface.

    Objects are stacked at increasing heights so no two start interpenetrating; inside a
    bin or tote the stack is capped below the bin's ceiling.
    """
    xr, yr = drop_region(cfg)
    ceiling = inner_height(cfg.surface)
    base_z = cfg.scene.drop_height_m if cfg.scene.placement == "drop" else 0.0
    if np.isfinite(ceiling):
        return _poses_in_bin(cfg, assets, rng, xr, yr, base_z, ceiling)
    placed: list[tuple[np.ndarray, float]] = []  # (centre in surface frame, radius)
    poses = []
    for asset in assets:
        r = asset.radius_m
        q = sample_object_rotation(rng, cfg.scene.upright_fraction, cfg.scene.upright_tilt_deg)
        z = base_z + r
        if np.isfinite(ceiling):
            z = min(z, max(r, ceiling - r))
        for attempt in range(400):
            p = sample_drop_position(rng, xr, yr, z)
            if all(np.linalg.norm(p - c) >= r + rc for c, rc in placed):
                break
            if attempt % 20 == 19:  # this layer is full: go up one object size
                z += r
        placed.append((p, r))
        poses.append(cfg.surface.T @ pose_to_matrix(p, q))
    return poses


BIN_TRIES = 100  # rotations and positions tried per object inside a bin, per restart
BIN_RESTARTS = 20  # whole placements tried before an object that does not fit is left out
BIN_GAP_M = 0.004  # clearance to the walls, the ceiling and other objects' boxes at the start


def _poses_in_bin(cfg: SceneConfig, assets: list[PreparedAsset], rng: np.random.Generator,
                  xr: tuple[float, float], yr: tuple[float, float], base_z: float, ceiling: float) -> list[np.ndarray | None]:
    """Start poses inside a bin or tote: each object, the longest first, in a rotation (half
    the draws uniform or upright, half lying along the bin's longer side) whose box of hull
    points fits between the walls with its lowest point base_z above the floor, or resting on
    the boxes of objects already placed under it, and its top below the ceiling. When an
    object finds no room in BIN_TRIES draws the whole placement starts again (BIN_RESTARTS
    times); an object that fits in none is left out (None: the scene records it as
    `no_room`). None starts through a wall or the ceiling (pybullet would shoot it out,
    onto the roof)."""
    from scipy.spatial.transform import Rotation

    top = ceiling - BIN_GAP_M
    along_y = (yr[1] - yr[0]) >= (xr[1] - xr[0])
    # the longest first: what fits only lengthwise needs the bin still empty
    order = sorted(range(len(assets)), key=lambda i: (-float(np.ptp(assets[i].hull_vertices, axis=0).max()), i))
    best: list[np.ndarray | None] = [None] * len(assets)
    for _ in range(BIN_RESTARTS):
        boxes: list[tuple[np.ndarray, np.ndarray]] = []  # (lo, hi) in the surface frame
        poses: list[np.ndarray | None] = [None] * len(assets)
        for k in order:
            pts = assets[k].hull_vertices
            for _ in range(BIN_TRIES):
                if rng.random() < 0.5:
                    q = sample_object_rotation(rng, cfg.scene.upright_fraction, cfg.scene.upright_tilt_deg)
                else:
                    q = _lying_rotation(pts, rng, along_y)
                rot = Rotation.from_quat(q).apply(pts)
                lo, hi = rot.min(axis=0), rot.max(axis=0)
                x_lo, x_hi = xr[0] + BIN_GAP_M - lo[0], xr[1] - BIN_GAP_M - hi[0]
                y_lo, y_hi = yr[0] + BIN_GAP_M - lo[1], yr[1] - BIN_GAP_M - hi[1]
                if x_lo > x_hi or y_lo > y_hi or base_z - lo[2] + hi[2] > top:
                    continue
                p = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi), base_z - lo[2]])
                under = [b for b in boxes if np.all(p[:2] + lo[:2] < b[1][:2] + BIN_GAP_M) and np.all(p[:2] + hi[:2] > b[0][:2] - BIN_GAP_M)]
                if under:  # rest above what is already there, if it still fits below the ceiling
                    p[2] = max(b[1][2] for b in under) + BIN_GAP_M - lo[2]
                if p[2] + hi[2] <= top:
                    boxes.append((p + lo, p + hi))
                    poses[k] = cfg.surface.T @ pose_to_matrix(p, q)
                    break
        if sum(P is not None for P in poses) > sum(P is not None for P in best):
            best = poses
        if all(P is not None for P in poses):
            break
    return best


def _lying_rotation(pts: np.ndarray, rng: np.random.Generator, along_y: bool, jitter_deg: float = 8.0) -> np.ndarray:
    """A rotation that lays the object's longest principal axis along the bin's longer side
    (y or x), its shortest or middle one vertical at random, any flips, a few degrees of
    jitter."""
    from scipy.spatial.transform import Rotation

    c = pts - pts.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)  # ascending: short, mid, long
    short, mid, long_ = vecs[:, 0], vecs[:, 1], vecs[:, 2]
    up = short if rng.random() < 0.5 else mid
    a = np.array([0.0, 1.0, 0.0]) if along_y else np.array([1.0, 0.0, 0.0])
    signs = rng.choice([-1.0, 1.0], size=2)
    src = np.stack([long_ * signs[0], up * signs[1]])
    R, _ = Rotation.align_vectors(np.stack([a, np.array([0.0, 0.0, 1.0])]), src)
    jitter = Rotation.from_rotvec(np.radians(jitter_deg) * rng.uniform(-1.0, 1.0, 3))
    return (jitter * R).as_quat()


def build_world(cfg: SceneConfig, assets: list[PreparedAsset], poses: list[np.ndarray], client: int) -> list[int]:
    """Surface and dynamic objects with the configured damping and friction; object body ids."""
    ph = cfg.physics
    pb.setGravity(0, 0, -9.81, physicsClientId=client)
    pb.setTimeStep(1.0 / ph.timestep_hz, physicsClientId=client)
    pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1, numSolverIterations=ph.solver_iterations, physicsClientId=client)
    for b in create_surface(cfg.surface, client):
        pb.changeDynamics(b, -1, lateralFriction=ph.friction, physicsClientId=client)
    bodies = []
    for asset, T in zip(assets, poses):
        b = create_object(asset, T, client, visual=False)
        pb.changeDynamics(
            b, -1, linearDamping=ph.damping, angularDamping=ph.damping, lateralFriction=ph.friction,
            rollingFriction=0.001, spinningFriction=0.001, physicsClientId=client,
        )
        bodies.append(b)
    return bodies


def settle(cfg: SceneConfig, scene_index: int) -> SettledScene:
    """Simulate one scene in its own pybullet client (DIRECT) until everything rests."""
    rng = rng_for(cfg.seed, STAGE_SIMULATE, scene_index)
    chosen = choose_objects(cfg, rng)
    specs = [cfg.objects[i] for i in chosen] + choose_distractors(cfg, rng)
    assets = [prepare_asset(s) for s in specs]
    poses = initial_poses(cfg, assets, rng)
    no_room = {k for k, P in enumerate(poses) if P is None}  # (in a bin only)
    ph = cfg.physics
    client = pb.connect(pb.DIRECT)
    try:
        placed = [k for k in range(len(assets)) if k not in no_room]
        bodies = build_world(cfg, [assets[k] for k in placed], [poses[k] for k in placed], client)
        alive = dict(zip(placed, bodies))
        fell: set[int] = set()
        redrops = {k: cfg.scene.redrops for k in alive}
        calm, steps, settled = 0, 0, False
        T_sw = invert(cfg.surface.T)
        rest = RestCheck(ph, client)
        for b in alive.values():
            rest.start(b)
        while steps < ph.max_steps:
            for _ in range(ph.check_every):
                pb.stepSimulation(physicsClientId=client)
            steps += ph.check_every
            moving = False
            for k, b in list(alive.items()):
                pose = pb.getBasePositionAndOrientation(b, physicsClientId=client)
                fallen = transform_points(T_sw, np.array([pose[0]]))[0, 2] < -0.1
                if fallen and redrops[k] > 0:
                    redrops[k] -= 1  # drop it again over the pile, from above everything else
                    _redrop(cfg, assets[k], b, alive, client, rng)
                    rest.start(b)
                    moving = True
                    continue
                if fallen:
                    fell.add(k)
                    pb.removeBody(b, physicsClientId=client)
                    del alive[k]
                    continue
                if rest.moving(b, pose):
                    moving = True
            calm = 0 if moving else calm + 1
            if calm >= ph.settled_checks:
                settled = True
                break
        return _result(cfg, scene_index, specs, assets, alive, fell, client, steps, settled, poses, rest, no_room)
    finally:
        pb.disconnect(physicsClientId=client)


class RestCheck:
    """The settling criterion: a body rests when its *mean* velocity over a check window (the
    pose change between two checks, `check_every` steps apart) is below the tolerances, not its
    instantaneous one. A body whose contacts flicker (an instantaneous 0.1-0.2 rad/s that goes
    nowhere, common for non-convex models) rests; one caught at the top of a bounce (an
    instantaneous zero) does not. `motion` is the last window's speed over the tolerance:
    >= 1 is moving."""

    def __init__(self, ph: PhysicsSettings, client: int) -> None:
        window_s = ph.check_every / ph.timestep_hz
        self.max_m, self.max_rad = ph.linear_tol_m_s * window_s, ph.angular_tol_rad_s * window_s
        self.client = client
        self.last: dict[int, tuple] = {}
        self.motion: dict[int, float] = {}

    def start(self, body: int) -> None:
        """(Re)start a body's window at its present pose (after creating or moving it)."""
        self.last[body] = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        self.motion[body] = float("inf")

    def moving(self, body: int, pose: tuple | None = None) -> bool:
        """Close the body's window at its present pose (`pose`, when the caller has just read
        it); whether it moved in it."""
        pos, quat = pose if pose is not None else pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        p0, q0 = self.last[body]
        turn = 2.0 * float(np.arccos(min(1.0, abs(float(np.dot(q0, quat))))))
        self.motion[body] = max(float(np.linalg.norm(np.subtract(pos, p0))) / self.max_m, turn / self.max_rad)
        self.last[body] = (pos, quat)
        return self.motion[body] >= 1.0


def _redrop(cfg: SceneConfig, asset: PreparedAsset, body: int, alive: dict[int, int], client: int,
            rng: np.random.Generator) -> None:
    xr, yr = drop_region(cfg)
    top = 0.0
    T_sw = invert(cfg.surface.T)
    for b in alive.values():
        if b != body:
            pos, _ = pb.getBasePositionAndOrientation(b, physicsClientId=client)
            top = max(top, float(transform_points(T_sw, np.array([pos]))[0, 2]))
    p = sample_drop_position(rng, xr, yr, top + 2 * asset.radius_m + cfg.scene.drop_height_m)
    T = cfg.surface.T @ pose_to_matrix(p, sample_object_rotation(rng, cfg.scene.upright_fraction, cfg.scene.upright_tilt_deg))
    set_object_pose(body, asset, T, client)
    pb.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=client)


def _result(cfg, scene_index, specs, assets, alive, fell, client, steps, settled, poses, rest, no_room=frozenset()) -> SettledScene:  # type: ignore[no-untyped-def]
    (x0, x1), (y0, y1) = support_region(cfg.surface)
    T_sw = invert(cfg.surface.T)
    objects, dropped = [], []
    for k, spec in enumerate(specs):
        if k in no_room:
            dropped.append((spec.name, "no_room"))
            continue
        if k in fell:
            dropped.append((spec.name, "fell_off"))
            continue
        b = alive[k]
        T = object_pose(b, assets[k], client)
        p = transform_points(T_sw, T[:3, 3][None])[0]
        tol = 0.02
        if not (x0 - tol <= p[0] <= x1 + tol and y0 - tol <= p[1] <= y1 + tol):
            dropped.append((spec.name, "fell_off"))
            continue
        if rest.motion[b] >= 4.0:  # still moving at the step bound: its pose is no resting pose
            dropped.append((spec.name, "not_settled"))
            continue
        class_id = cfg.class_id(spec.class_name) if spec.class_name else 0  # 0: a distractor
        objects.append(PlacedObject(len(objects) + 1, spec.name, spec.class_name, class_id, T))
    return SettledScene(scene_index, tuple(objects), tuple(dropped), steps, settled, cfg.surface.T.copy(),
                        tuple(P for P in poses if P is not None))
