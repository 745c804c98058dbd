"""The scene model: what a run makes, as frozen dataclasses (objects, surface, cameras,
sampling, physics, rendering, the reality gap), and its JSON form. A resolved configuration
(absolute paths, explicit camera poses, files named by content) travels inside jobs and is
stored as run metadata."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from factory.geometry.camera import Intrinsics
from factory.geometry.sampling import LightingRanges
from factory.geometry.surface import SurfaceSpec

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb")


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    path: str
    class_name: str
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    density_kg_m3: float = 400.0
    mass_kg: float | None = None
    collision: str = "auto"  # auto | hull | vhacd | a path to a convex decomposition OBJ
    color: tuple[float, float, float, float] | None = None
    # (name relative to the mesh's folder, sha256) of the mesh first, then what it references:
    # how jobs name the files (factory.queue.blobs); filled when the config is loaded
    files: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class SceneSampling:
    objects_min: int = 3
    objects_max: int = 6
    drop_height_m: float = 0.08
    placement: str = "drop"  # drop: fixed z above the surface; place: resting height
    margin_m: float = 0.03
    min_visible_fraction: float = 0.1
    min_visible_px: int = 100
    drop_region_m: tuple[float, float] | None = None  # x, y size of a centred drop area (piles); None: whole surface
    redrops: int = 0  # times an object that fell off the surface is dropped again onto the pile
    # share of objects dropped standing on their model base (model z up, any yaw, tilted by at
    # most upright_tilt_deg), as objects stand on a desk; the rest get uniform SO(3) rotations
    upright_fraction: float = 0.0
    upright_tilt_deg: float = 10.0


@dataclass(frozen=True)
class PhysicsSettings:
    timestep_hz: float = 240.0
    solver_iterations: int = 10  # Bullet's own default; pybullet's 50 doubled the settling time
    max_steps: int = 2400
    check_every: int = 12
    settled_checks: int = 3
    linear_tol_m_s: float = 0.005
    angular_tol_rad_s: float = 0.05
    damping: float = 0.3
    friction: float = 0.8


@dataclass(frozen=True)
class RenderSettings:
    backend: str = "auto"  # auto | egl | tiny | cycles
    depth_noise: bool = False
    color_jitter: bool = False
    shadows: bool = True
    # appearance randomisation: a procedural texture on the surface per scene and behind the
    # scene per view, drawn from a pool of texture_pool textures made from the run's seed
    textures: bool = False
    texture_pool: int = 32
    # labels: the visible fraction's silhouette raster uses a decimated model whose surface
    # stays within this distance of the model's (0: always the full model); amodal boxes and
    # visible masks never depend on it
    label_mesh_tolerance_mm: float = 0.3
    # pixels: a dense vertex-coloured model is drawn by a decimation whose surface stays within
    # this distance of the model's (0: always the full model); labels' amodal boxes still come
    # from the full model
    render_mesh_tolerance_mm: float = 0.5
    # backend "cycles": Blender's path tracer draws the RGB of the same scene and cameras (the
    # labels, depth and masks stay pybullet's); samples per pixel, OpenImageDenoise, the
    # ranges each object's (and the surface's) roughness and specular level are drawn from,
    # CPU threads per render (a fixed count, as is the sampling seed), light bounces
    cycles_samples: int = 16
    cycles_denoise: bool = True
    cycles_roughness: tuple[float, float] = (0.4, 0.9)
    cycles_specular: tuple[float, float] = (0.2, 0.5)
    cycles_threads: int = 1
    cycles_bounces: int = 4


@dataclass(frozen=True)
class RealitySettings:
    """The domain gap of the `reality` generator's captures: another lighting model, other object
    colours, colour shifts, blur, sensor noise, depth noise and edge dropouts. Appearance only:
    poses, boxes and masks stay the exact ground truth. `enabled` is set by the generator, not
    by the `[reality]` table, which only tunes the gap."""

    enabled: bool = False
    rgb_renderer: str = "tiny"  # tiny: RGB by TinyRenderer (its own shading); same: the label renderer
    # what the objects look like in this world (the per-class looks) is drawn from this seed, the
    # run's own when None: two runs with other seeds (captures, a held-out split) share a world by it
    world_seed: int | None = None
    light_elevation_deg: tuple[float, float] = (15.0, 60.0)
    light_temperature_k: tuple[float, float] = (2700.0, 10000.0)
    light_intensity: tuple[float, float] = (0.7, 1.5)
    light_ambient: tuple[float, float] = (0.15, 0.5)
    light_diffuse: tuple[float, float] = (0.5, 1.0)
    light_specular: tuple[float, float] = (0.3, 0.9)
    hue_shift_deg: float = 15.0  # per class: hue moved by U(-h, h) degrees (the real object's colour)
    saturation_gain: tuple[float, float] = (0.7, 1.3)  # per class
    value_gain: tuple[float, float] = (0.75, 1.25)  # per class
    color_gain: tuple[float, float] = (0.85, 1.15)  # per image and channel (white balance)
    gamma: tuple[float, float] = (0.8, 1.25)  # per image
    blur_sigma_px: tuple[float, float] = (0.3, 1.0)  # Gaussian (defocus) per image
    motion_blur_px: tuple[float, float] = (0.0, 3.0)  # length of a straight motion kernel, random angle
    noise_std: float = 3.0  # sensor noise, grey levels of 255
    depth_noise_mm: float = 1.5  # at 0 m, growing with depth squared by depth_noise_per_m2_mm
    depth_noise_per_m2_mm: float = 2.5
    edge_jump_mm: float = 20.0  # a depth step between neighbours above this is an edge
    edge_dropout_px: int = 2  # pixels within this distance of an edge may lose their depth
    edge_dropout: float = 0.6  # probability that they do


@dataclass(frozen=True)
class Distractors:
    """Unlabelled clutter dropped with the objects: pybullet_data's random shapes, each with a
    seeded size and colour. They take part in the physics and occlude, but get no labels (their
    pixels are background in the masks)."""

    count: tuple[int, int] = (0, 0)  # per scene
    specs: tuple[ObjectSpec, ...] = ()

    @property
    def enabled(self) -> bool:
        return self.count[1] > 0 and bool(self.specs)


@dataclass(frozen=True)
class CameraShell:
    count: int
    radius_m: tuple[float, float]
    elevation_deg: tuple[float, float]
    azimuth_deg: tuple[float, float]
    target: tuple[float, float, float]
    per_scene: bool = False
    # (distance m, elevation deg) pairs measured on real frames: when given, each camera draws
    # one pair (radius_m / elevation_deg are then only their bounds); see `from_bop_scene`.
    samples: tuple[tuple[float, float], ...] = ()
    target_jitter_m: float = 0.0


@dataclass(frozen=True)
class SceneConfig:
    name: str
    seed: int
    num_scenes: int
    objects: tuple[ObjectSpec, ...]
    surface: SurfaceSpec
    intrinsics: Intrinsics
    cameras: tuple[tuple[float, ...], ...]  # T_world_cam, 4x4 row-major, OpenCV convention
    scene: SceneSampling = field(default_factory=SceneSampling)
    physics: PhysicsSettings = field(default_factory=PhysicsSettings)
    lighting: LightingRanges = field(default_factory=LightingRanges)
    render: RenderSettings = field(default_factory=RenderSettings)
    reality: RealitySettings = field(default_factory=RealitySettings)
    shell: CameraShell | None = None
    source: str = "<memory>"
    distractors: Distractors = field(default_factory=Distractors)

    def spec(self, asset: str) -> ObjectSpec | None:
        """The object or distractor spec of an asset name."""
        for o in self.objects:
            if o.name == asset:
                return o
        return next((o for o in self.distractors.specs if o.name == asset), None)

    @property
    def asset_names(self) -> set[str]:
        return {o.name for o in self.objects} | {o.name for o in self.distractors.specs}

    @property
    def class_names(self) -> list[str]:
        """Class names in id order (class id = index + 1)."""
        names: list[str] = []
        for obj in self.objects:
            if obj.class_name not in names:
                names.append(obj.class_name)
        return names

    def class_id(self, class_name: str) -> int:
        return self.class_names.index(class_name) + 1

    def camera_poses(self) -> list[np.ndarray]:
        return [np.asarray(T, float).reshape(4, 4) for T in self.cameras]

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_json(text: str) -> SceneConfig:
        d = json.loads(text)
        return SceneConfig(
            name=d["name"],
            seed=d["seed"],
            num_scenes=d["num_scenes"],
            objects=tuple(_object_spec(o) for o in d["objects"]),
            surface=_tuplify(SurfaceSpec, d["surface"]),
            intrinsics=Intrinsics(**d["intrinsics"]),
            cameras=tuple(tuple(c) for c in d["cameras"]),
            scene=SceneSampling(**d["scene"]),
            physics=PhysicsSettings(**d["physics"]),
            lighting=_tuplify(LightingRanges, d["lighting"]),
            render=_tuplify(RenderSettings, d["render"]),
            reality=_tuplify(RealitySettings, d["reality"]) if "reality" in d else RealitySettings(),
            shell=_tuplify(CameraShell, d["shell"]) if d.get("shell") else None,
            source=d.get("source", "<json>"),
            distractors=Distractors(count=tuple(d["distractors"]["count"]),
                                    specs=tuple(_object_spec(o) for o in d["distractors"]["specs"]))
            if "distractors" in d else Distractors(),
        )


def _object_spec(d: dict[str, Any]) -> ObjectSpec:
    spec = _tuplify(ObjectSpec, d)
    return replace(spec, files=tuple(tuple(f) for f in spec.files))


def _tuplify(cls: Any, d: dict[str, Any]) -> Any:
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
