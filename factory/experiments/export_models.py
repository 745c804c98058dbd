"""The object models of a run, as BOP wants them: one per class (BOP obj_id = the class's 1-based
index in the run's class order), in millimetres, in the model frame the run's poses refer to,
with BOP's `models_info.json` entry (diameter, extents, symmetries where the models came with them).

Where a run's models are: a generated or auto-labelled run stores its resolved configuration
(`physim.config`), whose objects name their mesh files by content (path and sha256); the files
are read where the configuration put them, or from the workers' cache of fetched assets, and
checked against the hashes (a mesh changed since the run would give poses of another model).
A `factory import bop` run has no configuration: its models are the BOP dataset's own
(`<root>/models/obj_<id>.ply` beside the imported scene, millimetres). An APC import has no
poses, so no models are needed.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from factory.scene.spec import ObjectSpec, SceneConfig
from factory.store.reader import read_config_dict, read_metadata

BOP_MODEL = re.compile(r"^obj_(\d+)\.ply$")


@dataclass(frozen=True)
class RunModel:
    """One class's model: `vertices_m`/`faces` in the frame of the run's poses (metres), and
    where it came from."""

    obj_id: int
    class_name: str
    vertices_m: np.ndarray
    faces: np.ndarray
    mesh: trimesh.Trimesh  # the same, with its colours (metres)
    source: str  # the mesh file the run was made with
    symmetries: dict[str, Any]  # BOP's symmetries_discrete / symmetries_continuous, millimetres
    ply_mm: Path | None = None  # a PLY in millimetres (a BOP model) that is this model as it is: copied, not rewritten


def run_config(run: Path) -> SceneConfig | None:
    """The scene configuration a generated (or auto-labelled) run was made with; None for imports."""
    d = read_config_dict(run)
    return SceneConfig.from_json(json.dumps(d)) if d and "objects" in d else None


def _source_symmetries(mesh_path: Path, scale: tuple[float, float, float]) -> dict[str, Any]:
    """The symmetries of a BOP model file (obj_<id>.ply beside a models_info.json), their
    translations (model units) scaled to millimetres; {} where there are none or the scale is
    not uniform."""
    hit = BOP_MODEL.match(mesh_path.name)
    info_path = mesh_path.parent / "models_info.json"
    if hit is None or not info_path.is_file() or len(set(scale)) != 1:
        return {}
    entry = json.loads(info_path.read_text()).get(str(int(hit.group(1))), {})
    to_mm = scale[0] * 1000.0
    out: dict[str, Any] = {}
    if entry.get("symmetries_discrete"):
        mats = [np.asarray(s, float).reshape(4, 4) for s in entry["symmetries_discrete"]]
        for m in mats:
            m[:3, 3] *= to_mm
        out["symmetries_discrete"] = [m.reshape(-1).tolist() for m in mats]
    if entry.get("symmetries_continuous"):
        out["symmetries_continuous"] = [{"axis": list(map(float, s["axis"])), "offset": [float(x) * to_mm for x in s["offset"]]}
                                        for s in entry["symmetries_continuous"]]
    return out


def _model(obj_id: int, name: str, spec: ObjectSpec, original: Path) -> RunModel:
    from factory.scene.meshes import load_mesh

    mesh = load_mesh(spec, field=f"the model of class {name!r}")
    in_mm = Path(spec.path).suffix.lower() == ".ply" and spec.scale == (0.001, 0.001, 0.001)
    return RunModel(obj_id, name, np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), mesh, str(original),
                    _source_symmetries(original, spec.scale), Path(spec.path) if in_mm else None)


def _config_models(run: Path, cfg: SceneConfig, class_names: list[str]) -> tuple[dict[str, RunModel], list[str]]:
    from factory.queue.blobs import resolve_spec

    models: dict[str, RunModel] = {}
    notes: list[str] = []
    for obj_id, name in enumerate(class_names, start=1):
        specs = [o for o in cfg.objects if o.class_name == name]
        if not specs:
            notes.append(f"class {name!r}: no object of the configuration has it; no model")
            continue
        if len({(o.files or (o.path,), o.scale) for o in specs}) > 1:
            notes.append(f"class {name!r} is made of {len(specs)} different models; models/obj_{obj_id:06d}.ply is "
                         f"{specs[0].name}'s, the poses of the others refer to their own")
        spec = specs[0]
        resolved = resolve_spec(spec, None, run.name) if spec.files else spec  # checked against the run's sha256
        models[name] = _model(obj_id, name, resolved, Path(spec.path))
    return models, notes


def _bop_import_models(run: Path, meta: dict[str, str], class_names: list[str]) -> tuple[dict[str, RunModel], list[str]]:
    from factory.experiments.importers import LM_NAMES, dataset_names

    root = Path(meta["imported_from"]).resolve().parent.parent
    names = dataset_names(root) or LM_NAMES
    ids = {n: i for i, n in names.items()}
    models: dict[str, RunModel] = {}
    notes: list[str] = []
    for obj_id, name in enumerate(class_names, start=1):
        hit = re.match(r"^obj_(\d+)$", name)
        src_id = ids.get(name, int(hit.group(1)) if hit else None)
        path = root / "models" / f"obj_{src_id:06d}.ply" if src_id is not None else None
        if path is None or not path.is_file():
            notes.append(f"class {name!r}: no model at {path or root / 'models'} (the BOP dataset the run was imported from)")
            continue
        spec = ObjectSpec(name=name, path=str(path), class_name=name, scale=(0.001, 0.001, 0.001))  # BOP models are in mm
        models[name] = _model(obj_id, name, spec, path)
    return models, notes


def run_models(run: Path, class_names: list[str]) -> tuple[dict[str, RunModel], list[str]]:
    """The models of the run's classes by class name, and notes on those it has none for."""
    cfg = run_config(run)
    if cfg is not None:
        return _config_models(run, cfg, class_names)
    meta = read_metadata(run).get("physim.run", {})
    if meta.get("dataset") == "bop" and meta.get("imported_from"):
        return _bop_import_models(run, meta, class_names)
    return {}, [f"{run}: no configuration and no BOP source: no models (an APC capture has no 6D poses)"] if class_names else []


def diameter_m(vertices: np.ndarray) -> float:
    """The largest distance between two of the model's vertices (attained on its convex hull)."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    try:
        pts = vertices[ConvexHull(vertices).vertices]
    except (QhullError, ValueError):
        pts = vertices
    return float(pdist(pts).max()) if len(pts) > 1 else 0.0


def models_info_entry(model: RunModel) -> dict[str, Any]:
    """BOP's models_info.json entry, millimetres."""
    v = model.vertices_m * 1000.0
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = hi - lo
    return {"diameter": diameter_m(v), "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2]), **model.symmetries}


def write_model_ply(model: RunModel, path: Path) -> None:
    """The model as a PLY in millimetres: a BOP model's own file, else the mesh as a binary PLY with
    vertex normals and colours where it has them."""
    if model.ply_mm is not None:
        shutil.copyfile(model.ply_mm, path)
        return
    mesh = model.mesh.copy()
    try:  # a textured model: its texture sampled at the vertices (BOP models carry vertex colours)
        if mesh.visual.kind == "texture":
            mesh.visual = mesh.visual.to_color()
    except Exception:  # noqa: BLE001 - trimesh raises many kinds on odd materials; keep the geometry
        mesh.visual = trimesh.visual.ColorVisuals(mesh)
    mesh.apply_scale(1000.0)
    path.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True))

