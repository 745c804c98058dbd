"""The test-distribution generator's geometry: cameras solved so that settled objects are seen
at reference object-in-camera poses (those of real test frames), and pose matching."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.geometry.transforms import invert, rotation_angle_deg


def matches_reference(T_cam_obj: np.ndarray, refs: list[np.ndarray], rot_deg: float = 15.0, trans_m: float = 0.05) -> bool:
    """Whether a pose is within `rot_deg` and `trans_m` of any reference pose (the paper's criterion)."""
    return any(np.linalg.norm(T_cam_obj[:3, 3] - R[:3, 3]) < trans_m and rotation_angle_deg(T_cam_obj[:3, :3], R[:3, :3]) < rot_deg
               for R in refs)


@dataclass(frozen=True)
class SolvedRig:
    T_world_cams: list[np.ndarray]
    solved: int  # cameras placed from a reference pose (the rest are the fallback rig)
    matches: int  # objects seen at a reference pose by at least one camera


def camera_for_reference(T_world_obj: np.ndarray, T_cam_obj_ref: np.ndarray) -> np.ndarray:
    """The camera pose that sees an object at `T_world_obj` exactly at the reference pose."""
    return T_world_obj @ invert(T_cam_obj_ref)


def camera_is_plausible(T_world_cam: np.ndarray, T_world_surface: np.ndarray, objects_world: list[np.ndarray],
                        *, min_height_m: float = 0.05, clearance_m: float = 0.12, near_m: float = 0.1) -> bool:
    """Above the resting surface, clear of every object, and with every object in front of it."""
    up = T_world_surface[:3, 2]
    height = float((T_world_cam[:3, 3] - T_world_surface[:3, 3]) @ up)
    if height < min_height_m:
        return False
    T_cam_world = invert(T_world_cam)
    for T in objects_world:
        if np.linalg.norm(T[:3, 3] - T_world_cam[:3, 3]) < clearance_m:
            return False
        if (T_cam_world @ T)[2, 3] < near_m:
            return False
    return True


def solve_rig(objects: list[tuple[str, np.ndarray]], refs: dict[str, list[np.ndarray]], count: int,
              fallback: list[np.ndarray], T_world_surface: np.ndarray, rng: np.random.Generator,
              *, tries: int = 64) -> SolvedRig:
    """`count` cameras, each solved from a random (object, reference pose of its class) pair
    that gives a plausible camera; a slot with no plausible pair keeps its fallback camera."""
    worlds = [T for _, T in objects]
    pairs = [(k, j) for k, (cls, _) in enumerate(objects) for j in range(len(refs.get(cls, [])))]
    cams, solved = [], 0
    for slot in range(count):
        chosen = None
        if pairs:
            for idx in rng.permutation(len(pairs))[:tries]:
                k, j = pairs[int(idx)]
                T_wc = camera_for_reference(objects[k][1], refs[objects[k][0]][j])
                if camera_is_plausible(T_wc, T_world_surface, worlds):
                    chosen = T_wc
                    break
        if chosen is None:
            chosen = fallback[slot % len(fallback)]
        else:
            solved += 1
        cams.append(chosen)
    matches = sum(1 for cls, T in objects
                  if any(matches_reference(invert(T_wc) @ T, refs.get(cls, [])) for T_wc in cams))
    return SolvedRig(cams, solved, matches)
