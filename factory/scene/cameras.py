"""Camera rigs: the poses of a scene's cameras (explicit, sampled on a shell, or read from a
BOP scene's or an APC scene's calibration), and the check that every camera sees the surface."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from factory.errors import ConfigError
from factory.geometry.camera import project_points
from factory.geometry.sampling import STAGE_CAMERAS, rng_for, sample_shell_poses
from factory.geometry.surface import support_region
from factory.geometry.transforms import invert, transform_points
from factory.scene.spec import CameraShell, SceneConfig


def shell_poses(shell: CameraShell, seed: int, scene_index: int) -> list[np.ndarray]:
    """The rig of a shell: fixed per run, or re-sampled per scene when `per_scene`."""
    rng = rng_for(seed, STAGE_CAMERAS, scene_index if shell.per_scene else 0)
    return sample_shell_poses(rng, shell.count, shell.radius_m, shell.elevation_deg, shell.azimuth_deg, np.array(shell.target),
                              samples=shell.samples, target_jitter_m=shell.target_jitter_m)


def read_json(folder: Path, name: str, why: str) -> Any:
    path = folder / name
    if not path.is_file():
        raise ConfigError(str(folder), name, f"missing: {why}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(str(path), "<file>", f"not valid JSON: {exc}") from exc


def bop_camera_samples(scene_dir: Path) -> tuple[tuple[float, float], ...]:
    """(distance m, elevation deg) of the camera over the objects in every frame of a BOP scene.

    The objects' centroid is the target; the resting plane's normal is the mean model z axis
    (BOP models of table-top sets stand on their z = 0 plane, so z is up)."""
    path = scene_dir / "scene_gt.json"
    gt = read_json(scene_dir, "scene_gt.json", "a BOP scene folder has one")
    out = []
    for frame, objs in sorted(gt.items(), key=lambda kv: int(kv[0])):
        try:
            t = np.array([o["cam_t_m2c"] for o in objs], float) / 1000.0
            z = np.array([np.asarray(o["cam_R_m2c"], float).reshape(3, 3)[:, 2] for o in objs])
        except (KeyError, ValueError) as exc:
            raise ConfigError(str(path), frame, f"bad cam_R_m2c / cam_t_m2c: {exc}") from exc
        if not len(objs):
            continue
        up = z.mean(axis=0)
        up /= max(np.linalg.norm(up), 1e-9)
        c = t.mean(axis=0)
        dist = float(np.linalg.norm(c))
        elev = float(np.degrees(np.arcsin(np.clip(-(c / dist) @ up, -1.0, 1.0))))
        out.append((round(dist, 4), round(elev, 2)))
    if not out:
        raise ConfigError(str(path), "<file>", "no annotated frames")
    return tuple(out)


def scene_camera_poses(cfg: SceneConfig, scene_index: int) -> list[np.ndarray]:
    if cfg.shell is not None and cfg.shell.per_scene:
        fixed = len(cfg.cameras) - cfg.shell.count
        return cfg.camera_poses()[:fixed] + shell_poses(cfg.shell, cfg.seed, scene_index)
    return cfg.camera_poses()


def check_cameras_see_surface(cfg: SceneConfig) -> None:
    """Every camera must see some of the surface's support region."""
    (x0, x1), (y0, y1) = support_region(cfg.surface)
    gx, gy = np.meshgrid(np.linspace(x0, x1, 9), np.linspace(y0, y1, 9))
    pts_surface = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    pts_world = transform_points(cfg.surface.T, pts_surface)
    intr = cfg.intrinsics
    for i, T in enumerate(cfg.camera_poses()):
        pc = transform_points(invert(T), pts_world)
        front = pc[:, 2] > intr.near
        if front.any():
            uv = project_points(intr.K, pc[front])
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
            if inside.any():
                continue
        eye = np.round(T[:3, 3], 3).tolist()
        raise ConfigError(cfg.source, f"cameras[{i}]", f"camera at {eye} sees none of the {cfg.surface.kind} surface")


def read_apc_cam_info(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Color intrinsics K and per-frame camera-to-world poses from an APC `cam.info.txt`."""
    text = path.read_text().splitlines()
    mats: dict[str, np.ndarray] = {}
    frames: list[np.ndarray] = []
    i = 0
    while i < len(text):
        line = text[i].strip()
        if line.startswith("#"):
            title = line.lstrip("# ").rstrip(":").strip()
            rows = []
            j = i + 1
            while j < len(text) and text[j].strip() and not text[j].strip().startswith("#"):
                try:
                    rows.append([float(x) for x in text[j].split()])
                except ValueError:
                    raise ConfigError(str(path), f"line {j + 1}", f"expected a row of numbers under {title!r}, got {text[j].strip()!r}") from None
                j += 1
            if rows:
                if len({len(r) for r in rows}) != 1:
                    raise ConfigError(str(path), title, f"rows of different lengths: {rows}")
                m = np.asarray(rows, float)
                if title.lower().startswith("camera-to-world"):
                    frames.append(m)
                else:
                    mats[title] = m
            i = j
        else:
            i += 1
    K = next((m for t, m in mats.items() if "color" in t.lower() and "intrinsic" in t.lower()), None)
    if K is None or K.shape != (3, 3):
        raise ConfigError(str(path), "color intrinsics", "no 3x3 color camera intrinsics found")
    if not frames or any(f.shape != (4, 4) for f in frames):
        raise ConfigError(str(path), "camera-to-world", "no 4x4 per-frame camera-to-world poses found")
    return K, frames
