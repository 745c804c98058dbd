"""pybullet bodies from prepared assets and surface specs, always on an explicit client."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import pybullet as pb

from factory.backends.native import quiet_native_stdout
from factory.errors import AssetError
from factory.geometry.surface import SurfaceSpec, surface_boxes
from factory.geometry.transforms import make_transform, matrix_to_pose, pose_to_matrix
from factory.scene.meshes import PreparedAsset, cache_dir


def vhacd_decomposition(asset: PreparedAsset, client: int) -> str:
    """Convex decomposition OBJ of a concave mesh, computed once per content hash."""
    out = cache_dir() / "vhacd" / f"{asset.spec.name}-{asset.digest}.obj"
    if out.is_file():
        return str(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    import trimesh

    src = out.with_suffix(f".in-{os.getpid()}.obj")
    trimesh.Trimesh(asset.vertices, asset.faces, process=False).export(str(src))
    tmp = out.with_suffix(f".tmp-{os.getpid()}.obj")
    log = out.with_suffix(".log")
    with quiet_native_stdout():
        pb.vhacd(str(src), str(tmp), str(log), resolution=50000, maxNumVerticesPerCH=48, physicsClientId=client)
    src.unlink(missing_ok=True)
    if not tmp.is_file() or tmp.stat().st_size == 0:
        raise AssetError(f"{asset.spec.path}: convex decomposition (vhacd) produced nothing")
    os.replace(tmp, out)
    return str(out)


def collision_shape(asset: PreparedAsset, client: int) -> int:
    mode = asset.spec.collision
    if mode == "auto":
        mode = "hull" if asset.convex else "vhacd"
    if mode == "hull":
        return pb.createCollisionShape(pb.GEOM_MESH, vertices=asset.hull_vertices.tolist(), physicsClientId=client)
    path = vhacd_decomposition(asset, client) if mode == "vhacd" else mode
    # a decomposition is built from the already scaled vertices; a user's collision file is in model units
    scale = [1.0, 1.0, 1.0] if mode == "vhacd" else list(asset.spec.scale)
    return pb.createCollisionShape(pb.GEOM_MESH, fileName=path, meshScale=scale, physicsClientId=client)


def visual_shape(asset: PreparedAsset, client: int, visual_obj: str | None = None) -> int:
    """The asset drawn by its own OBJ, or by `visual_obj` (e.g. a decimated one of the same model)."""
    return pb.createVisualShape(pb.GEOM_MESH, fileName=visual_obj or asset.visual_obj, physicsClientId=client)


def _inertial_frame(asset: PreparedAsset) -> np.ndarray:
    """T_model_inertial: pybullet places a base at its centre of mass, principal axes."""
    return pose_to_matrix(np.array(asset.mass.com), np.array(asset.mass.principal_quat))


def create_object(asset: PreparedAsset, T_world_obj: np.ndarray, client: int, *, dynamic: bool = True,
                  visual: bool = True, visual_obj: str | None = None) -> int:
    pos, quat = matrix_to_pose(T_world_obj)  # createMultiBody takes the link (model) frame
    if dynamic:
        col = collision_shape(asset, client)
        mass = asset.mass.mass_kg
    else:
        col, mass = -1, 0.0
    vis = visual_shape(asset, client, visual_obj) if visual else -1  # physics alone needs no (slow to parse) visual mesh
    # Shapes are in the link frame; getBasePositionAndOrientation reports the inertial frame.
    body = pb.createMultiBody(
        baseMass=mass,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=pos.tolist(),
        baseOrientation=quat.tolist(),
        baseInertialFramePosition=list(asset.mass.com),
        baseInertialFrameOrientation=list(asset.mass.principal_quat),
        physicsClientId=client,
    )
    if dynamic:
        pb.changeDynamics(body, -1, localInertiaDiagonal=list(asset.mass.inertia_diag), physicsClientId=client)
    return body


def set_object_pose(body: int, asset: PreparedAsset, T_world_obj: np.ndarray, client: int) -> None:
    """Move a body created by `create_object` (pybullet resets the inertial frame, not the link)."""
    pos, quat = matrix_to_pose(T_world_obj @ _inertial_frame(asset))
    pb.resetBasePositionAndOrientation(body, pos.tolist(), quat.tolist(), physicsClientId=client)


def object_pose(body: int, asset: PreparedAsset, client: int) -> np.ndarray:
    """T_world_obj (model frame) of a body created by `create_object`."""
    pos, quat = pb.getBasePositionAndOrientation(body, physicsClientId=client)
    T_wi = pose_to_matrix(np.array(pos), np.array(quat))
    return T_wi @ np.linalg.inv(_inertial_frame(asset))


def create_surface(spec: SurfaceSpec, client: int, *, visual_meshes: Sequence[str] | None = None) -> list[int]:
    """Static boxes of the resting surface; returns their body ids. With `visual_meshes` (one
    OBJ per box, in the box's frame) they are drawn by those meshes and their materials, so a
    texture reaches the renderer as every object's does (see backends/render/renderer.py)."""
    bodies = []
    for i, box in enumerate(surface_boxes(spec)):
        T = spec.T @ make_transform(np.eye(3), np.array(box.center))
        pos, quat = matrix_to_pose(T)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(box.half_extents), physicsClientId=client)
        if visual_meshes is None:
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(box.half_extents), rgbaColor=list(spec.color), physicsClientId=client)
        else:
            with quiet_native_stdout():
                vis = pb.createVisualShape(pb.GEOM_MESH, fileName=visual_meshes[i], physicsClientId=client)
        bodies.append(pb.createMultiBody(0.0, col, vis, pos.tolist(), quat.tolist(), physicsClientId=client))
    return bodies
