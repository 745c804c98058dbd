"""The configuration's fields as a user writes them: every TOML table and field with its type,
default, unit, whether it is required and one line of meaning. Defaults of the tables that map
one to one onto a dataclass of `spec.py` are read from the dataclass. It makes
docs/config_reference.md (`python -m factory.scene.fields --write`) and fills in the defaults
for `factory config show`; tests/unit/test_cli_reference.py checks it against the loader."""

from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from factory.geometry.sampling import LightingRanges
from factory.scene.spec import PhysicsSettings, RealitySettings, RenderSettings, SceneSampling

REQUIRED = "required"
DOC = Path(__file__).resolve().parents[2] / "docs" / "config_reference.md"
UNITS = (("_kg_m3", "kg/m³"), ("_m_s", "m/s"), ("_rad_s", "rad/s"), ("_kg", "kg"), ("_mm", "mm"), ("_deg", "degrees"),
         ("_hz", "Hz"), ("_px", "px"), ("_k", "K"), ("_m", "m"), ("_s", "s"))


@dataclass(frozen=True)
class Field:
    key: str
    type: str
    default: Any  # REQUIRED, None (no value: unset unless given), or the value the loader uses
    meaning: str
    unit: str = ""
    default_text: str = ""  # a default that depends on other fields, in words
    path: bool = False  # a file or folder, relative to the configuration's folder

    @property
    def required(self) -> bool:
        return self.default == REQUIRED

    @property
    def shown_unit(self) -> str:
        if self.unit:
            return self.unit
        return next((u for suffix, u in UNITS if self.key.endswith(suffix)), "")


@dataclass(frozen=True)
class Table:
    name: str  # the TOML path: "" (top level), "scene", "cameras.shell"
    about: str
    fields: tuple[Field, ...]
    array: bool = False  # [[objects]]: an array of tables
    optional: bool = False  # there only when written (its presence means something): defaults are not filled in

    @property
    def header(self) -> str:
        return "top level" if not self.name else f"[[{self.name}]]" if self.array else f"[{self.name}]"


def _type_of(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, tuple):
        return "[min, max]" if len(value) == 2 else f"[{len(value)} numbers]"
    return "?"


def _from(instance: Any, key: str, meaning: str, *, type: str = "", unit: str = "", attr: str = "") -> Field:
    """A field whose default is the dataclass's."""
    value = getattr(instance, attr or key)
    return Field(key, type or _type_of(value), value, meaning, unit)


_SC, _PH, _LI, _RE, _RL = SceneSampling(), PhysicsSettings(), LightingRanges(), RenderSettings(), RealitySettings()

TABLES: tuple[Table, ...] = (
    Table("", "the run", (
        Field("name", "string", None, "the run's name: it goes to OUT/<name>; a generator pipeline names it <name>-<pipeline>",
              default_text="the file's stem"),
        Field("seed", "int", 0, "every job's seed is derived from it and the job's index"),
        Field("num_scenes", "int", 10, "scenes of the run (`--scenes` overrides it)"),
    )),
    Table("objects", "one object model each; `path` or `builtin` is required", (
        Field("builtin", "string", None, "a built-in pybullet_data object: duck, teddy, mug, lego, jenga, soccerball, random_000..002"),
        Field("path", "string", None, "a mesh file (OBJ, PLY, STL, OFF, GLB)", path=True),
        Field("name", "string", None, "the object's name, unique in the run", default_text="the file's stem or the built-in's name"),
        Field("class_name", "string", None, "its label's class", default_text="the name"),
        Field("scale", "float or [3 numbers]", None, "scale of the model to metres (a millimetre model needs 0.001)",
              default_text="required for a file; a built-in's own (given, it replaces it)"),
        Field("density_kg_m3", "float", 400.0, "density that gives the body's mass (unless mass_kg)"),
        Field("mass_kg", "float", None, "the body's mass", default_text="from the density; a built-in's own"),
        Field("collision", "string", None, "auto, hull, vhacd or a convex decomposition OBJ file",
              default_text="auto; a built-in's own"),
        Field("color", "[4 numbers]", None, "[r, g, b, a] in 0..1, for a model without colours", default_text="the model's"),
    ), array=True),
    Table("objects_from", "all models of a set; one of `bop`, `apc`, `folder` is required", (
        Field("bop", "string", None, "a BOP models/ folder (with models_info.json)", path=True),
        Field("apc", "string", None, "an APC objects folder (one folder per object)", path=True),
        Field("folder", "string", None, "a folder of mesh files", path=True),
        Field("scale", "float or [3 numbers]", REQUIRED, "scale of the models to metres (a millimetre set needs 0.001)"),
        Field("density_kg_m3", "float", 400.0, "density of every model"),
        Field("names", "table", None, "BOP ids to names, e.g. { \"1\" = \"ape\" }", default_text="obj_000001, ..."),
        Field("only", "[names]", None, "keep only these objects (e.g. an APC work order's)", default_text="all"),
        Field("colors", "table", None, "{ name = [r, g, b, a] } for models that come without colours"),
    ), optional=True),
    Table("surface", "what the objects rest on", (
        Field("kind", "string", "table", "table, shelf_bin or tote"),
        Field("size", "[3 numbers]", None, "a table's [x, y, thickness] (its top at the surface origin); a bin's inner width, depth, height",
              unit="m", default_text="table [0.6, 0.6, 0.05], shelf_bin [0.26, 0.43, 0.22], tote [0.55, 0.35, 0.2]"),
        Field("wall_m", "float", 0.01, "wall thickness (bins)"),
        Field("lip_m", "float", 0.03, "lip (bins)"),
        Field("position", "[3 numbers]", (0.0, 0.0, 0.0), "where the surface is in the world", unit="m"),
        Field("yaw_deg", "float", 0.0, "its rotation about the world's z"),
        Field("color", "[4 numbers]", (0.55, 0.45, 0.35, 1.0), "[r, g, b, a] in 0..1"),
    )),
    Table("camera", "the intrinsics of every camera (pinhole, OpenCV convention)", (
        Field("fx", "float", REQUIRED, "focal length in x", unit="px", default_text="from_apc_cam_info's"),
        Field("fy", "float", REQUIRED, "focal length in y", unit="px", default_text="from_apc_cam_info's"),
        Field("cx", "float", REQUIRED, "principal point x", unit="px", default_text="from_apc_cam_info's"),
        Field("cy", "float", REQUIRED, "principal point y", unit="px", default_text="from_apc_cam_info's"),
        Field("width", "int", REQUIRED, "image width", unit="px", default_text="640 with from_apc_cam_info"),
        Field("height", "int", REQUIRED, "image height", unit="px", default_text="480 with from_apc_cam_info"),
        Field("near", "float", 0.05, "near clipping distance", unit="m"),
        Field("far", "float", 5.0, "far clipping distance (depth beyond is 0)", unit="m"),
        Field("from_apc_cam_info", "string", None, "an APC cam.info.txt: fx, fy, cx, cy from its colour camera", path=True),
    )),
    Table("cameras", "the rig: at least one of poses, look_at, shell, from_apc_cam_info", (
        Field("poses", "[[16 numbers]]", None, "camera-to-world 4x4 matrices, row-major, OpenCV camera axes", unit="m"),
        Field("look_at", "[[cameras.look_at]]", None, "cameras by eye and target (below)"),
        Field("from_apc_cam_info", "string", None, "the calibrated camera poses of an APC cam.info.txt", path=True),
    )),
    Table("cameras.look_at", "one camera looking at a point", (
        Field("eye", "[3 numbers]", REQUIRED, "the camera's position", unit="m"),
        Field("target", "[3 numbers]", REQUIRED, "the point it looks at", unit="m"),
        Field("up", "[3 numbers]", (0.0, 0.0, 1.0), "the world direction that is up in the image"),
    ), array=True),
    Table("cameras.shell", "cameras sampled on a shell around a target", (
        Field("count", "int", REQUIRED, "cameras per rig"),
        Field("radius_m", "[min, max]", (0.5, 1.0), "distance from the target, uniform"),
        Field("elevation_deg", "[min, max]", (20.0, 70.0), "elevation above the surface, uniform"),
        Field("azimuth_deg", "[min, max]", (0.0, 360.0), "azimuth, uniform"),
        Field("target", "[3 numbers]", (0.0, 0.0, 0.0), "the look-at point", unit="m"),
        Field("target_jitter_m", "float", 0.0, "moves the look-at point by up to this much"),
        Field("per_scene", "bool", False, "sample a new rig for every scene"),
        Field("from_bop_scene", "string", None, "a BOP scene folder: each camera draws one of its frames' (distance, elevation) "
              "pairs; radius_m and elevation_deg are then their bounds", path=True),
    ), optional=True),
    Table("scene", "how objects are sampled and dropped", (
        Field("objects", "[min, max]", (_SC.objects_min, _SC.objects_max), "objects per scene, whole numbers"),
        _from(_SC, "drop_height_m", "height above the surface objects start at"),
        _from(_SC, "placement", "drop: a fixed height above the surface; place: at resting height"),
        _from(_SC, "margin_m", "objects start at least this far inside the surface's edges"),
        _from(_SC, "min_visible_fraction", "a label with a lower visible fraction is flagged low-visibility"),
        _from(_SC, "min_visible_px", "likewise for fewer visible pixels"),
        Field("drop_region_m", "[2 numbers]", None, "[x, y] of a centred drop area (piles)", default_text="the whole surface"),
        _from(_SC, "redrops", "times an object that fell off is dropped again, onto the pile"),
        _from(_SC, "upright_fraction", "share of objects dropped standing on their model base (z up); the rest rotate uniformly"),
        _from(_SC, "upright_tilt_deg", "the most an upright object is tilted (at most 90)"),
    )),
    Table("physics", "the simulation and the settling test", (
        _from(_PH, "timestep_hz", "simulation rate"),
        _from(_PH, "solver_iterations", "Bullet's constraint solver iterations"),
        _from(_PH, "max_steps", "the step bound of a scene"),
        _from(_PH, "check_every", "steps between settling checks"),
        _from(_PH, "settled_checks", "checks in a row below the tolerances that make a pile rest"),
        _from(_PH, "linear_tol_m_s", "linear speed under which a body rests"),
        _from(_PH, "angular_tol_rad_s", "angular speed under which a body rests"),
        _from(_PH, "damping", "linear and angular damping of every body"),
        _from(_PH, "friction", "lateral friction of every body and the surface"),
    )),
    Table("lighting", "a random light per view (off: one fixed light)", (
        _from(_LI, "enabled", "randomise the light per view"),
        _from(_LI, "elevation_deg", "light elevation"),
        _from(_LI, "azimuth_deg", "light azimuth"),
        _from(_LI, "temperature_k", "colour temperature"),
        _from(_LI, "intensity", "light intensity"),
        _from(_LI, "ambient", "ambient coefficient"),
        _from(_LI, "diffuse", "diffuse coefficient"),
        _from(_LI, "specular", "specular coefficient"),
    )),
    Table("render", "the renderer and appearance randomisation", (
        _from(_RE, "backend", "auto, egl, tiny (TinyRenderer; auto falls back to it without EGL) or cycles (Blender's path "
                              "tracer draws the RGB; labels, depth and masks stay auto's)"),
        _from(_RE, "depth_noise", "add noise to the depth images"),
        _from(_RE, "color_jitter", "jitter the images' colours"),
        _from(_RE, "shadows", "draw shadows"),
        _from(_RE, "textures", "a procedural texture on the surface per scene and behind the scene per view"),
        _from(_RE, "texture_pool", "textures made from the run's seed"),
        _from(_RE, "label_mesh_tolerance_mm", "the visible fraction's silhouette uses a decimation within this of the model (0: the full model)"),
        _from(_RE, "render_mesh_tolerance_mm", "a dense model is drawn by a decimation within this of it (0: the full model)"),
        _from(_RE, "cycles_samples", "cycles: samples per pixel"),
        _from(_RE, "cycles_denoise", "cycles: denoise each image with OpenImageDenoise"),
        _from(_RE, "cycles_roughness", "cycles: each object's and the surface's roughness, uniform, within [0, 1]"),
        _from(_RE, "cycles_specular", "cycles: each object's and the surface's specular level, uniform, within [0, 1]"),
        _from(_RE, "cycles_threads", "cycles: CPU threads per render (a fixed count)"),
        _from(_RE, "cycles_bounces", "cycles: light bounces of a path"),
    )),
    Table("reality", "the `reality` generator's domain gap (appearance only; labels stay exact)", (
        _from(_RL, "rgb_renderer", "tiny: RGB by TinyRenderer (its own shading); same: the label renderer"),
        Field("world_seed", "int", None, "the objects' looks come from it: runs of other seeds (captures, a held-out split) "
              "share a world by it", default_text="the run's seed"),
        _from(_RL, "light_elevation_deg", "light elevation"),
        _from(_RL, "light_temperature_k", "colour temperature"),
        _from(_RL, "light_intensity", "light intensity"),
        _from(_RL, "light_ambient", "ambient coefficient"),
        _from(_RL, "light_diffuse", "diffuse coefficient"),
        _from(_RL, "light_specular", "specular coefficient"),
        _from(_RL, "hue_shift_deg", "per class: hue moved by U(-h, h)"),
        _from(_RL, "saturation_gain", "per class saturation gain"),
        _from(_RL, "value_gain", "per class brightness gain"),
        _from(_RL, "color_gain", "per image and channel gain (white balance)"),
        _from(_RL, "gamma", "per image gamma"),
        _from(_RL, "blur_sigma_px", "Gaussian (defocus) blur per image"),
        _from(_RL, "motion_blur_px", "length of a straight motion kernel at a random angle"),
        _from(_RL, "noise_std", "sensor noise", unit="grey levels of 255"),
        _from(_RL, "depth_noise_mm", "depth noise at 0 m"),
        _from(_RL, "depth_noise_per_m2_mm", "depth noise growth with depth squared", unit="mm/m²"),
        _from(_RL, "edge_jump_mm", "a depth step between neighbours above this is an edge"),
        _from(_RL, "edge_dropout_px", "pixels within this distance of an edge may lose their depth"),
        _from(_RL, "edge_dropout", "probability that they do"),
    )),
    Table("distractors", "unlabelled clutter: pybullet_data's random shapes, sized and coloured from the seed, "
          "and the models of a set named as in [objects_from]", (
        Field("count", "[min, max]", (2, 5), "distractors per scene, whole numbers"),
        Field("shapes", "int", 24, "distinct random shapes to draw from (0: only the models)"),
        Field("size_m", "[min, max]", (0.06, 0.2), "longest side of a distractor"),
        Field("density_kg_m3", "float", 400.0, "their density"),
        Field("bop", "string", None, "also every model of a BOP models/ folder, at its own size", path=True),
        Field("apc", "string", None, "also every model of an APC objects folder, at its own size", path=True),
        Field("folder", "string", None, "also every mesh file of a folder, at its own size", path=True),
        Field("scale", "float or [3 numbers]", None, "the models' scale to metres (required with bop, apc or folder)"),
        Field("names", "table", None, "BOP ids to names, as in [objects_from]"),
        Field("only", "[names]", None, "keep only these models", default_text="all"),
        Field("colors", "table", None, "{ name = [r, g, b, a] } for models that come without colours"),
    ), optional=True),
)


def table(name: str) -> Table:
    return next(t for t in TABLES if t.name == name)


def _value(v: Any) -> str:
    """A value as TOML writes it."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {v!r}")


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _cell(f: Field) -> str:
    if f.required:
        return "required" + (f" (or {f.default_text})" if f.default_text else "")
    if f.default is None:
        return f.default_text or "unset"
    return f"`{_value(f.default)}`"


def markdown() -> str:
    """docs/config_reference.md."""
    out = ["# Configuration reference", "",
           "<!-- generated from factory/scene/fields.py by `python -m factory.scene.fields --write`; "
           "tests/unit/test_cli_reference.py keeps it current -->", "",
           "Every table and field of a scene configuration (TOML), with its type, default and unit. "
           "Lengths are metres, angles degrees, cameras use the OpenCV convention; relative paths are relative to "
           "the configuration's folder. `factory config check C` validates a file, `factory config show C` prints it "
           "with every default filled in. How the fields work together: [configuration.md](configuration.md).", ""]
    for t in TABLES:
        out += [f"## {t.header}", "", t.about + ("; only there when written" if t.optional else "") + ".", "",
                "| field | type | default | unit | meaning |", "|---|---|---|---|---|"]
        out += [f"| `{f.key}` | {f.type} | {_cell(f)} | {f.shown_unit} | {f.meaning} |" for f in t.fields]
        out.append("")
    return "\n".join(out)


# ------------------------------------------------------------------- factory config show

def _filled(t: Table, given: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    out = dict(given)
    for f in t.fields:
        if f.key not in out and f.default is not None and not f.required:
            out[f.key] = list(f.default) if isinstance(f.default, tuple) else f.default
        if f.path and isinstance(out.get(f.key), str):
            p = Path(out[f.key]).expanduser()
            out[f.key] = str(p if p.is_absolute() else (base_dir / p).resolve())
    if t.name == "objects" and isinstance(out.get("collision"), str) and out["collision"] not in ("auto", "hull", "vhacd"):
        p = Path(out["collision"]).expanduser()
        out["collision"] = str(p if p.is_absolute() else (base_dir / p).resolve())
    return out


def resolved(data: dict[str, Any], base_dir: Path, name: str | None = None) -> dict[str, Any]:
    """A configuration as read from TOML with every constant default filled in and paths made
    absolute: the same configuration, written out in full (`name`: the run's name where the
    file gives none, its file's stem)."""
    out = _filled(TABLES[0], {k: v for k, v in data.items() if not isinstance(v, (dict, list))}, base_dir)
    if name is not None:
        out = {"name": out.pop("name", name), **out}
    for t in TABLES[1:]:
        head, _, key = t.name.rpartition(".")
        src = data.get(head, {}) if head else data
        dst = out.setdefault(head, {}) if head else out
        given = src.get(key)
        if not given and (t.optional or t.array):  # (an empty [distractors] is no distractors)
            continue
        dst[key] = ([_filled(t, entry, base_dir) for entry in given] if t.array
                    else {**dst.get(key, {}), **_filled(t, given or {}, base_dir)})
    return out


def to_toml(data: dict[str, Any], prefix: str = "") -> str:
    """TOML text of a configuration's dict: scalars first, then tables and arrays of tables."""
    def is_table(v: Any) -> bool:
        return isinstance(v, dict) and not (prefix.endswith("objects_from") or prefix.endswith("objects"))

    lines = [f"{_key(k)} = {_value(v)}" for k, v in data.items()
             if not is_table(v) and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))]
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v in data.items():
        name = f"{prefix}.{k}" if prefix else k
        if is_table(v):
            text += f"\n[{name}]\n" + to_toml(v, name)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for entry in v:
                text += f"\n[[{name}]]\n" + to_toml(entry, name)
    return text


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args == ["--write"]:
        DOC.write_text(markdown())
        print(f"wrote {DOC}", file=sys.stderr)
    else:
        sys.stdout.write(markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
