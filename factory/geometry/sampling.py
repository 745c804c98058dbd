"""Seeded sampling: initial object poses, camera shells, lighting."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factory.geometry.transforms import look_at

STAGE_SIMULATE = 1
STAGE_RENDER = 2
STAGE_CAMERAS = 3
# Stages of the workers' own streams, kept here so that no two share one.
STAGE_UNIFORM = 11
STAGE_REFERENCE_CAMERAS = 12
STAGE_REALITY = 13
STAGE_RECONFIGURE = 14
STAGE_TEXTURES = 15
STAGE_TEXTURE_POOL = 16
STAGE_CYCLES = 17
STAGE_REGISTER = 21
STAGE_TRAIN = 30


def rng_for(seed: int, stage: int, *index: int) -> np.random.Generator:
    """Independent, reproducible stream for (run seed, stage, index...)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), stage, *map(int, index)]))


def job_seed(seed: int, stage: int, index: int) -> int:
    """63 bits, so it fits a signed 64-bit column."""
    return int(np.random.SeedSequence([int(seed), stage, int(index)]).generate_state(1, np.uint64)[0]) >> 1


def sample_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3), as a quaternion (x, y, z, w)."""
    from scipy.spatial.transform import Rotation  # here: scipy.spatial is slow to import, and most commands make no rotation

    return Rotation.random(random_state=rng).as_quat()


def sample_upright_rotation(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """Model z up in the surface frame, any yaw, tilted about a random horizontal axis by at most
    tilt_deg; a quaternion (x, y, z, w)."""
    from scipy.spatial.transform import Rotation  # here: scipy.spatial is slow to import, and most commands make no rotation

    yaw = Rotation.from_euler("z", rng.uniform(0.0, 2 * np.pi))
    axis_angle = rng.uniform(0.0, 2 * np.pi)
    tilt = np.radians(rng.uniform(0.0, tilt_deg))
    tilt_rot = Rotation.from_rotvec(tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0]))
    return (tilt_rot * yaw).as_quat()


def sample_object_rotation(rng: np.random.Generator, upright_fraction: float, tilt_deg: float) -> np.ndarray:
    """Uniform on SO(3), or upright with probability upright_fraction (no extra draw at 0, so
    configurations without the prior keep their streams)."""
    if upright_fraction > 0.0 and rng.random() < upright_fraction:
        return sample_upright_rotation(rng, tilt_deg)
    return sample_rotation(rng)


def sample_drop_position(
    rng: np.random.Generator, x_range: tuple[float, float], y_range: tuple[float, float], z: float
) -> np.ndarray:
    return np.array([rng.uniform(*x_range), rng.uniform(*y_range), z])


def sample_shell_poses(
    rng: np.random.Generator,
    count: int,
    radius_m: tuple[float, float],
    elevation_deg: tuple[float, float],
    azimuth_deg: tuple[float, float],
    target: np.ndarray,
    *,
    samples: tuple[tuple[float, float], ...] | list = (),
    target_jitter_m: float = 0.0,
) -> list[np.ndarray]:
    """Camera poses on a spherical shell around `target`, each looking at it. With `samples`,
    (distance, elevation) pairs are drawn from them (an empirical distribution) instead of
    uniformly from the ranges; the target may be jittered so objects are not always centred."""
    poses = []
    for _ in range(count):
        if len(samples):
            r, el_deg = samples[int(rng.integers(len(samples)))]
            el = np.radians(el_deg)
        else:
            r = rng.uniform(*radius_m)
            el = np.radians(rng.uniform(*elevation_deg))
        az = np.radians(rng.uniform(*azimuth_deg))
        tgt = np.asarray(target, float).copy()
        if target_jitter_m > 0:
            tgt[:2] += rng.uniform(-target_jitter_m, target_jitter_m, 2)
        eye = tgt + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at(eye, tgt))
    return poses


@dataclass(frozen=True)
class Light:
    direction: tuple[float, float, float]  # towards the light, world frame
    color: tuple[float, float, float]
    temperature_k: float
    intensity: float
    ambient: float
    diffuse: float
    specular: float


@dataclass(frozen=True)
class LightingRanges:
    enabled: bool = False
    elevation_deg: tuple[float, float] = (35.0, 85.0)
    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    temperature_k: tuple[float, float] = (3000.0, 9000.0)
    intensity: tuple[float, float] = (0.6, 1.3)
    ambient: tuple[float, float] = (0.3, 0.7)
    diffuse: tuple[float, float] = (0.4, 0.8)
    specular: tuple[float, float] = (0.0, 0.3)


DEFAULT_LIGHT = Light((0.4, -0.3, 0.87), (1.0, 1.0, 1.0), 6500.0, 1.0, 0.6, 0.5, 0.1)


def color_temperature_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate RGB (0..1) of a black body at `kelvin` (Tanner Helland's fit)."""
    t = np.clip(kelvin, 1000.0, 40000.0) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def sample_light(rng: np.random.Generator, ranges: LightingRanges) -> Light:
    if not ranges.enabled:
        return DEFAULT_LIGHT
    el = np.radians(rng.uniform(*ranges.elevation_deg))
    az = np.radians(rng.uniform(*ranges.azimuth_deg))
    direction = (float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el)))
    kelvin = float(rng.uniform(*ranges.temperature_k))
    return Light(
        direction=direction,
        color=color_temperature_rgb(kelvin),
        temperature_k=kelvin,
        intensity=float(rng.uniform(*ranges.intensity)),
        ambient=float(rng.uniform(*ranges.ambient)),
        diffuse=float(rng.uniform(*ranges.diffuse)),
        specular=float(rng.uniform(*ranges.specular)),
    )
