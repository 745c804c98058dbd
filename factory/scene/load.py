"""Scene configuration: TOML in, validated frozen dataclasses out.

Every error names the file, the field and the value, and says what would be right. The
resolved configuration (absolute paths, explicit camera poses) round-trips through JSON so
it can travel inside jobs and be stored as run metadata.
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from factory.errors import ConfigError
from factory.geometry.camera import Intrinsics, validate_intrinsics
from factory.geometry.sampling import LightingRanges
from factory.geometry.surface import SURFACE_KINDS, SurfaceSpec
from factory.geometry.transforms import look_at, make_transform
from factory.scene.builtins import RANDOM_SHAPES, builtin_object
from factory.scene.cameras import bop_camera_samples, check_cameras_see_surface, read_apc_cam_info, read_json, shell_poses
from factory.scene.spec import (
    MESH_SUFFIXES,
    CameraShell,
    Distractors,
    ObjectSpec,
    PhysicsSettings,
    RealitySettings,
    RenderSettings,
    SceneConfig,
    SceneSampling,
)

# ---------------------------------------------------------------------------------------------
# Built-in objects (pybullet_data): no files needed, for the embedded demo.





# ---------------------------------------------------------------------------------------------
# Loading


class _Fields:
    """Typed access to a TOML table that names the file and field path in every error."""

    def __init__(self, source: str, prefix: str, table: dict[str, Any]) -> None:
        self.source, self.prefix, self.table = source, prefix, table

    def name(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.source, self.name(key), message)

    def given(self, key: str, value: Any) -> Any:
        """The value as written in the file, for a message (4 stays 4, not 4.0); `value` where the key is absent."""
        return self.table.get(key, value)

    def number(self, key: str, default: float | None = None, *, positive: bool = False, minimum: float | None = None) -> float:
        if key not in self.table:
            if default is None:
                raise self.error(key, "is required")
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise self.error(key, f"must be a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.error(key, f"must be > 0, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.error(key, f"must be >= {minimum}, got {v!r}")
        return float(v)

    def integer(self, key: str, default: int | None = None, *, minimum: int = 0) -> int:
        if key not in self.table:
            if default is None:
                raise self.error(key, "is required")
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise self.error(key, f"must be an integer >= {minimum}, got {v!r}")
        return v

    def vector(self, key: str, n: int, default: tuple[float, ...] | None = None) -> tuple[float, ...]:
        if key not in self.table:
            if default is None:
                raise self.error(key, f"is required ({n} numbers)")
            return default
        v = self.table[key]
        if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v
        ):
            raise self.error(key, f"must be a list of {n} finite numbers, got {v!r}")
        return tuple(float(x) for x in v)

    def range(self, key: str, default: tuple[float, float]) -> tuple[float, float]:
        lo, hi = self.vector(key, 2, default)
        if lo > hi:
            raise self.error(key, f"must be [min, max] with min <= max, got {self.given(key, [lo, hi])}")
        return (lo, hi)

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        if key not in self.table:
            if default is None:
                raise self.error(key, "is required")
            return default
        v = self.table[key]
        if not isinstance(v, str):
            raise self.error(key, f"must be a string, got {v!r}")
        if choices and v not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {v!r}")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self.table.get(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"must be true or false, got {v!r}")
        return v

    def sub(self, key: str) -> _Fields:
        v = self.table.get(key, {})
        if not isinstance(v, dict):
            raise self.error(key, f"must be a table, got {v!r}")
        return _Fields(self.source, f"{self.name(key)}.", v)

    def unknown(self, known: set[str]) -> None:
        extra = sorted(set(self.table) - known)
        if extra:
            raise self.error(extra[0], f"unknown field; known fields here: {', '.join(sorted(known))}")


def load_config(path: str | Path, *, validate_meshes: bool = True, overrides: dict[str, Any] | None = None) -> SceneConfig:
    """Read, validate and resolve a TOML scene configuration."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise ConfigError(source, "<file>", "no such configuration file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "<file>", f"not valid TOML: {exc}") from exc
    for key, value in (overrides or {}).items():
        data[key] = value
    cfg = parse_config(data, source=source, base_dir=path.parent)
    if validate_meshes:
        from factory.scene.meshes import load_mesh, mesh_is_prepared

        for i, obj in enumerate(cfg.objects):
            if not mesh_is_prepared(obj):  # this very content was loaded and validated before
                load_mesh(obj, field=f"objects[{i}]")
    return cfg


def parse_config(data: dict[str, Any], *, source: str = "<memory>", base_dir: Path = Path(".")) -> SceneConfig:
    top = _Fields(source, "", data)
    top.unknown({"name", "seed", "num_scenes", "objects", "objects_from", "surface", "camera", "cameras",
                 "scene", "physics", "lighting", "render", "reality", "distractors"})
    objects = _parse_objects(top, base_dir)
    surface = _parse_surface(top.sub("surface"))
    cam = top.sub("camera")
    cam.unknown({"fx", "fy", "cx", "cy", "width", "height", "near", "far", "from_apc_cam_info"})
    if "from_apc_cam_info" in cam.table:
        apc = _resolve_path(cam.string("from_apc_cam_info"), base_dir, cam, "from_apc_cam_info")
        K, _ = read_apc_cam_info(apc)
        defaults = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": 640, "height": 480}
    else:
        defaults = {}
    intr = Intrinsics(
        fx=cam.number("fx", defaults.get("fx")),
        fy=cam.number("fy", defaults.get("fy")),
        cx=cam.number("cx", defaults.get("cx")),
        cy=cam.number("cy", defaults.get("cy")),
        width=int(cam.number("width", defaults.get("width"))),
        height=int(cam.number("height", defaults.get("height"))),
        near=cam.number("near", 0.05),
        far=cam.number("far", 5.0),
    )
    for fname, value, right in validate_intrinsics(intr):
        raise ConfigError(source, f"camera.{fname}", f"{cam.given(fname, value)!r} {right}")
    seed = top.integer("seed", 0)
    cameras, shell = _parse_cameras(top.sub("cameras"), seed, base_dir)
    sc = top.sub("scene")
    sc.unknown({"objects", "drop_height_m", "placement", "margin_m", "min_visible_fraction", "min_visible_px",
                "drop_region_m", "redrops", "upright_fraction", "upright_tilt_deg"})
    lo, hi = sc.vector("objects", 2, (3, 6))
    if not (1 <= lo <= hi) or lo != int(lo) or hi != int(hi):
        raise sc.error("objects", f"must be [min, max] whole numbers with 1 <= min <= max, got {sc.given('objects', [lo, hi])}")
    scene = SceneSampling(
        objects_min=int(lo),
        objects_max=int(hi),
        drop_height_m=sc.number("drop_height_m", 0.08, minimum=0.0),
        placement=sc.string("placement", "drop", ("drop", "place")),
        margin_m=sc.number("margin_m", 0.03, minimum=0.0),
        min_visible_fraction=sc.number("min_visible_fraction", 0.1, minimum=0.0),
        min_visible_px=sc.integer("min_visible_px", 100),
        drop_region_m=sc.vector("drop_region_m", 2) if "drop_region_m" in sc.table else None,
        redrops=sc.integer("redrops", 0),
        upright_fraction=sc.number("upright_fraction", 0.0, minimum=0.0),
        upright_tilt_deg=sc.number("upright_tilt_deg", 10.0, minimum=0.0),
    )
    if scene.upright_fraction > 1.0:
        raise sc.error("upright_fraction", f"must be a share between 0 and 1, got {sc.given('upright_fraction', scene.upright_fraction)}")
    if scene.upright_tilt_deg > 90.0:
        raise sc.error("upright_tilt_deg", f"must be at most 90 degrees, got {sc.given('upright_tilt_deg', scene.upright_tilt_deg)}")
    if scene.drop_region_m is not None and min(scene.drop_region_m) <= 0:
        raise sc.error("drop_region_m", f"must be two positive sizes in metres, got {sc.given('drop_region_m', list(scene.drop_region_m))}")
    ph = top.sub("physics")
    ph.unknown(set(PhysicsSettings.__dataclass_fields__))
    base = PhysicsSettings()
    physics = PhysicsSettings(
        **{k: (ph.integer(k, getattr(base, k), minimum=1) if isinstance(getattr(base, k), int)
               else ph.number(k, getattr(base, k), minimum=0.0)) for k in PhysicsSettings.__dataclass_fields__}
    )
    li = top.sub("lighting")
    li.unknown(set(LightingRanges.__dataclass_fields__))
    lbase = LightingRanges()
    lighting = LightingRanges(
        enabled=li.boolean("enabled", False),
        **{k: li.range(k, getattr(lbase, k)) for k in LightingRanges.__dataclass_fields__ if k != "enabled"},
    )
    re = top.sub("render")
    re.unknown(set(RenderSettings.__dataclass_fields__))
    render = RenderSettings(
        backend=re.string("backend", "auto", ("auto", "egl", "tiny", "cycles")),
        depth_noise=re.boolean("depth_noise", False),
        color_jitter=re.boolean("color_jitter", False),
        shadows=re.boolean("shadows", True),
        textures=re.boolean("textures", False),
        texture_pool=re.integer("texture_pool", 32, minimum=1),
        label_mesh_tolerance_mm=re.number("label_mesh_tolerance_mm", 0.3, minimum=0.0),
        render_mesh_tolerance_mm=re.number("render_mesh_tolerance_mm", 0.5, minimum=0.0),
        **_parse_cycles(re),
    )
    reality = _parse_reality(top.sub("reality"))
    distractors = _parse_distractors(top.sub("distractors"), seed, base_dir)
    cfg = SceneConfig(
        name=top.string("name", Path(source).stem),
        seed=seed,
        num_scenes=top.integer("num_scenes", 10, minimum=1),
        objects=objects,
        surface=surface,
        intrinsics=intr,
        cameras=cameras,
        scene=scene,
        physics=physics,
        lighting=lighting,
        render=render,
        reality=reality,
        shell=shell,
        source=source,
        distractors=distractors,
    )
    check_cameras_see_surface(cfg)
    from factory.scene.files import with_asset_files

    return with_asset_files(cfg)  # jobs name every file by content




def _parse_cycles(f: _Fields) -> dict[str, Any]:
    """The `[render]` fields of the cycles backend: samples, threads and bounces whole numbers,
    roughness and specular level ranges within [0, 1]."""
    base = RenderSettings()
    vals: dict[str, Any] = {
        "cycles_samples": f.integer("cycles_samples", base.cycles_samples, minimum=1),
        "cycles_denoise": f.boolean("cycles_denoise", base.cycles_denoise),
        "cycles_threads": f.integer("cycles_threads", base.cycles_threads, minimum=1),
        "cycles_bounces": f.integer("cycles_bounces", base.cycles_bounces, minimum=0),
    }
    for k in ("cycles_roughness", "cycles_specular"):
        lo, hi = vals[k] = f.range(k, getattr(base, k))
        if not 0.0 <= lo <= hi <= 1.0:
            raise f.error(k, f"must be [min, max] with 0 <= min <= max <= 1, got {f.given(k, [lo, hi])}")
    return vals


def _parse_distractors(f: _Fields, seed: int, base_dir: Path) -> Distractors:
    """`[distractors]`: count = [min, max] per scene, drawn from `shapes` distinct random shapes
    (size_m = [min, max] longest side; shapes, sizes and colours drawn from the run's seed, so
    they are part of the configuration, not of a job) and from every model of a set named as
    `[objects_from]` names one (`bop`, `apc` or `folder`, with `scale`, `names`, `only`,
    `colors`): real, textured things at their own size, e.g. another dataset's models."""
    if not f.table:
        return Distractors()
    import colorsys

    import pybullet_data
    import trimesh

    model_keys = {"bop", "apc", "folder", "scale", "names", "only", "colors"}
    f.unknown({"count", "shapes", "size_m", "density_kg_m3"} | model_keys)
    lo, hi = f.vector("count", 2, (2, 5))
    if not (0 <= lo <= hi) or lo != int(lo) or hi != int(hi):
        raise f.error("count", f"must be [min, max] whole numbers with 0 <= min <= max, got {f.given('count', [lo, hi])}")
    n = f.integer("shapes", 24, minimum=0)
    if n > RANDOM_SHAPES:
        raise f.error("shapes", f"at most {RANDOM_SHAPES} random shapes exist, got {n}")
    size = f.vector("size_m", 2, (0.06, 0.2))
    if not (0 < size[0] <= size[1] <= 1.0):
        raise f.error("size_m", f"must be [min, max] sizes in metres, 0 < min <= max <= 1, got {f.given('size_m', list(size))}")
    density = f.number("density_kg_m3", 400.0, positive=True)
    models: list[ObjectSpec] = []
    if any(k in f.table for k in ("bop", "apc", "folder")):
        models = [replace(o, name=f"distractor-{o.name}", class_name="") for o in _objects_from(f, base_dir)]  # its density_kg_m3 is this table's
    elif set(f.table) & model_keys:
        raise f.error("bop/apc/folder", f"{', '.join(sorted(set(f.table) & model_keys))} given without a set of models to draw from")
    if n == 0 and not models:
        raise f.error("shapes", "is 0 and no models are given (bop, apc or folder): nothing to draw distractors from")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 31]))
    root = Path(pybullet_data.getDataPath()) / "random_urdfs"
    specs = []
    for i in sorted(int(k) for k in rng.choice(RANDOM_SHAPES, size=n, replace=False)):
        path = root / f"{i:03d}" / f"{i:03d}.obj"
        extent = float(np.max(trimesh.load(path, force="mesh", process=False).extents))
        hue, sat, val = rng.uniform(0, 1), rng.uniform(0.3, 1.0), rng.uniform(0.25, 1.0)
        specs.append(ObjectSpec(
            name=f"distractor-{i:03d}", path=str(path), class_name="", scale=(rng.uniform(*size) / extent,) * 3,
            density_kg_m3=density, collision="hull", color=(*colorsys.hsv_to_rgb(hue, sat, val), 1.0),
        ))
    return Distractors(count=(int(lo), int(hi)), specs=tuple(specs + models))


def _parse_reality(f: _Fields) -> RealitySettings:
    """The `[reality]` table: every field optional; gains and gamma positive, probabilities in [0, 1]."""
    base = RealitySettings()
    known = set(RealitySettings.__dataclass_fields__) - {"enabled"}  # the generator turns it on
    f.unknown(known)
    vals: dict[str, Any] = {"rgb_renderer": f.string("rgb_renderer", base.rgb_renderer, ("tiny", "same")),
                            "edge_dropout_px": f.integer("edge_dropout_px", base.edge_dropout_px),
                            "world_seed": f.integer("world_seed") if "world_seed" in f.table else None}
    for k in sorted(known - set(vals)):
        default = getattr(base, k)
        if isinstance(default, tuple):
            vals[k] = f.range(k, default)
        else:
            vals[k] = f.number(k, default, minimum=0.0, positive=k == "edge_jump_mm")
    for k in ("light_temperature_k", "light_intensity", "saturation_gain", "value_gain", "color_gain", "gamma"):
        if vals[k][0] <= 0:
            raise f.error(k, f"must be positive, got {f.given(k, list(vals[k]))}")
    for k in ("light_ambient", "light_diffuse", "light_specular", "blur_sigma_px", "motion_blur_px"):
        if vals[k][0] < 0:
            raise f.error(k, f"must be >= 0, got {f.given(k, list(vals[k]))}")
    el = vals["light_elevation_deg"]
    if el[0] < 0 or el[1] > 90:
        raise f.error("light_elevation_deg", f"must lie within [0, 90] degrees, got {f.given('light_elevation_deg', list(el))}")
    if vals["hue_shift_deg"] > 180:
        raise f.error("hue_shift_deg", f"must be within [0, 180] degrees, got {f.given('hue_shift_deg', vals['hue_shift_deg'])!r}")
    if vals["edge_dropout"] > 1:
        raise f.error("edge_dropout", f"must be a probability in [0, 1], got {f.given('edge_dropout', vals['edge_dropout'])!r}")
    return RealitySettings(**vals)


def _resolve_path(value: str, base_dir: Path, f: _Fields, key: str, *, directory: bool = False) -> Path:
    p = Path(value).expanduser()
    if not p.is_absolute():
        p = (base_dir / p).resolve()
    if directory and not p.is_dir():
        raise f.error(key, f"no such folder: {p}")
    if not directory and not p.is_file():
        raise f.error(key, f"no such file: {p}")
    return p


def _scale(f: _Fields, key: str = "scale") -> tuple[float, float, float]:
    if key not in f.table:  # a mesh file's units are unknown: metres, millimetres, ...
        raise f.error(key, "is required for mesh files: the factor from the file's units to metres "
                           "(1.0 for a model in metres, 0.001 for one in millimetres)")
    v = f.table[key]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        s = f.number(key, positive=True)
        return (s, s, s)
    x, y, z = f.vector(key, 3)
    if min(x, y, z) <= 0:
        raise f.error(key, f"must be positive, got {v!r}")
    return (x, y, z)


def _parse_objects(top: _Fields, base_dir: Path) -> tuple[ObjectSpec, ...]:
    objs: list[ObjectSpec] = []
    entries = top.table.get("objects", [])
    if not isinstance(entries, list):
        raise top.error("objects", "must be an array of tables ([[objects]])")
    for i, entry in enumerate(entries):
        f = _Fields(top.source, f"objects[{i}].", entry)
        f.unknown({"builtin", "path", "name", "class_name", "scale", "density_kg_m3", "mass_kg", "collision", "color"})
        if "builtin" in entry:
            obj = builtin_object(f.string("builtin"), top.source, f.name("builtin"))
        elif "path" in entry:
            p = _resolve_path(f.string("path"), base_dir, f, "path")
            obj = ObjectSpec(name=p.stem, path=str(p), class_name=p.stem, scale=_scale(f))
        else:
            raise f.error("path", "each object needs `path` (a mesh file) or `builtin` (a built-in name)")
        color = f.vector("color", 4) if "color" in entry else obj.color
        collision = f.string("collision", obj.collision)
        if collision not in ("auto", "hull", "vhacd"):
            collision = str(_resolve_path(collision, base_dir, f, "collision"))
        mass = f.number("mass_kg", positive=True) if "mass_kg" in entry else obj.mass_kg
        name = f.string("name", obj.name)
        objs.append(replace(
            obj, name=name, class_name=f.string("class_name", name), color=color, collision=collision,
            mass_kg=mass, density_kg_m3=f.number("density_kg_m3", obj.density_kg_m3, positive=True),
            scale=_scale(f) if "scale" in entry else obj.scale,
        ))
    src = top.sub("objects_from")
    src.unknown({"bop", "apc", "folder", "scale", "names", "density_kg_m3", "colors", "only"})
    if src.table:
        objs.extend(_objects_from(src, base_dir))
    if not objs:
        raise top.error("objects", "no objects: add [[objects]] entries or an [objects_from] table")
    names = [o.name for o in objs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise top.error("objects", f"object names must be unique; repeated: {', '.join(sorted(dup))}")
    return tuple(objs)


def _objects_from(src: _Fields, base_dir: Path) -> list[ObjectSpec]:
    scale = _scale(src)
    density = src.number("density_kg_m3", 400.0, positive=True)
    names = src.table.get("names", {})
    out: list[ObjectSpec] = []
    if "bop" in src.table:
        root = _resolve_path(src.string("bop"), base_dir, src, "bop", directory=True)
        info_path = root / "models_info.json"
        info = read_json(root, "models_info.json", "a BOP models/ folder has one")
        for key in sorted(info, key=int):
            mesh = root / f"obj_{int(key):06d}.ply"
            if not mesh.is_file():
                raise ConfigError(str(info_path), key, f"lists object {key} but {mesh.name} is missing")
            name = str(names.get(key, f"obj_{int(key):06d}"))
            out.append(ObjectSpec(name=name, path=str(mesh), class_name=name, scale=scale, density_kg_m3=density))
    if "apc" in src.table:
        root = _resolve_path(src.string("apc"), base_dir, src, "apc", directory=True)
        for d in sorted(p for p in root.iterdir() if p.is_dir()):
            cands = [d / f"{d.name}.obj", d / f"{d.name}.ply", d / f"{d.name}.cloud.ply"]
            mesh = next((c for c in cands if c.is_file()), None)
            if mesh is None:
                continue
            out.append(ObjectSpec(name=d.name, path=str(mesh), class_name=d.name, scale=scale, density_kg_m3=density))
    if "folder" in src.table:
        root = _resolve_path(src.string("folder"), base_dir, src, "folder", directory=True)
        for mesh in sorted(p for p in root.iterdir() if p.suffix.lower() in MESH_SUFFIXES):
            out.append(ObjectSpec(name=mesh.stem, path=str(mesh), class_name=mesh.stem, scale=scale, density_kg_m3=density))
    if not out:
        raise src.error("bop/apc/folder", "found no mesh files")
    if "only" in src.table:  # e.g. the objects a work order says are in the bin
        only = src.table["only"]
        if not isinstance(only, list) or not only or not all(isinstance(n, str) for n in only):
            raise src.error("only", f"must be a non-empty list of object names, got {only!r}")
        missing = sorted(set(only) - {o.name for o in out})
        if missing:
            raise src.error("only", f"no object named {', '.join(map(repr, missing))}; objects: {', '.join(sorted(o.name for o in out))}")
        out = [o for o in out if o.name in set(only)]
    return _with_colors(src, out)


def _with_colors(src: _Fields, objs: list[ObjectSpec]) -> list[ObjectSpec]:
    """`colors = { name = [r, g, b, a] }`: a colour for models that come without one (e.g. an
    OBJ whose texture image is missing); every name must be one of the folder's objects."""
    table = src.table.get("colors", {})
    if not isinstance(table, dict):
        raise src.error("colors", "must be a table of object name = [r, g, b, a]")
    known = {o.name for o in objs}
    unknown = sorted(set(table) - known)
    if unknown:
        raise src.error("colors", f"no object named {', '.join(map(repr, unknown))}; objects: {', '.join(sorted(known))}")
    sub = _Fields(src.source, f"{src.prefix}colors.", table)
    out = []
    for o in objs:
        if o.name in table:
            rgba = sub.vector(o.name, 4)
            if not all(0.0 <= c <= 1.0 for c in rgba):
                raise sub.error(o.name, f"colour components must be in 0..1, got {sub.given(o.name, list(rgba))}")
            o = replace(o, color=rgba)
        out.append(o)
    return out


def _parse_surface(f: _Fields) -> SurfaceSpec:
    f.unknown({"kind", "size", "wall_m", "lip_m", "position", "yaw_deg", "color"})
    kind = f.string("kind", "table", SURFACE_KINDS)
    default = {"table": (0.6, 0.6, 0.05), "shelf_bin": (0.26, 0.43, 0.22), "tote": (0.55, 0.35, 0.2)}[kind]
    size = f.vector("size", 3, default)
    if min(size) <= 0:
        raise f.error("size", f"must be positive extents in metres, got {f.given('size', list(size))}")
    if max(size) > 20:
        raise f.error("size", f"{f.given('size', list(size))} looks like millimetres; sizes are in metres")
    yaw = np.radians(f.number("yaw_deg", 0.0))
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    T = make_transform(R, np.array(f.vector("position", 3, (0.0, 0.0, 0.0))))
    return SurfaceSpec(
        kind=kind, size=size, wall_m=f.number("wall_m", 0.01, positive=True), lip_m=f.number("lip_m", 0.03, minimum=0.0),
        T_world_surface=tuple(T.reshape(-1)), color=f.vector("color", 4, (0.55, 0.45, 0.35, 1.0)),
    )


def _parse_cameras(f: _Fields, seed: int, base_dir: Path) -> tuple[tuple[tuple[float, ...], ...], CameraShell | None]:
    f.unknown({"poses", "look_at", "shell", "from_apc_cam_info"})
    poses: list[np.ndarray] = []
    shell = None
    for i, m in enumerate(f.table.get("poses", [])):
        arr = np.asarray(m, dtype=float) if isinstance(m, list) else None
        if arr is None or arr.size != 16 or not np.all(np.isfinite(arr)):
            raise f.error(f"poses[{i}]", f"must be a 4x4 camera-to-world matrix (16 numbers), got {m!r}")
        T = arr.reshape(4, 4)
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
            raise f.error(f"poses[{i}]", "is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
        poses.append(T)
    for i, la in enumerate(f.table.get("look_at", [])):
        g = _Fields(f.source, f"{f.name('look_at')}[{i}].", la)
        try:
            poses.append(look_at(np.array(g.vector("eye", 3)), np.array(g.vector("target", 3)), np.array(g.vector("up", 3, (0.0, 0.0, 1.0)))))
        except ValueError as exc:
            raise g.error("eye", str(exc)) from exc
    if "from_apc_cam_info" in f.table:
        p = _resolve_path(f.string("from_apc_cam_info"), base_dir, f, "from_apc_cam_info")
        poses.extend(read_apc_cam_info(p)[1])
    if "shell" in f.table:
        s = f.sub("shell")
        s.unknown({"count", "radius_m", "elevation_deg", "azimuth_deg", "target", "per_scene", "from_bop_scene",
                   "target_jitter_m"})
        samples: tuple[tuple[float, float], ...] = ()
        if "from_bop_scene" in s.table:
            scene_dir = _resolve_path(s.string("from_bop_scene"), base_dir, s, "from_bop_scene", directory=True)
            samples = bop_camera_samples(scene_dir)
        shell = CameraShell(
            count=s.integer("count", minimum=1),
            radius_m=s.range("radius_m", (0.5, 1.0)),
            elevation_deg=s.range("elevation_deg", (20.0, 70.0)),
            azimuth_deg=s.range("azimuth_deg", (0.0, 360.0)),
            target=s.vector("target", 3, (0.0, 0.0, 0.0)),
            per_scene=s.boolean("per_scene", False),
            samples=samples,
            target_jitter_m=s.number("target_jitter_m", 0.0, minimum=0.0),
        )
        if samples:
            d, e = np.array(samples).T
            shell = replace(shell, radius_m=(float(d.min()), float(d.max())), elevation_deg=(float(e.min()), float(e.max())))
        if shell.radius_m[0] <= 0:
            raise s.error("radius_m", f"must be positive, got {s.given('radius_m', list(shell.radius_m))}")
        poses.extend(shell_poses(shell, seed, 0))
    if not poses:
        raise ConfigError(f.source, "cameras", "no camera poses: give poses, look_at, shell or from_apc_cam_info")
    return tuple(tuple(T.reshape(-1)) for T in poses), shell












