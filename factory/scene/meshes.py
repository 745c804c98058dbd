"""Object meshes: load with trimesh, validate, bake colours into a texture, compute mass
properties, and write a normalised OBJ (+ MTL + PNG) that pybullet renders.

Everything here is pure trimesh/numpy: the coordinator validates meshes with it before it
publishes a job, and the workers build pybullet bodies from its output.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from factory.errors import AssetError
from factory.scene.spec import ObjectSpec

if TYPE_CHECKING:
    import trimesh

MIN_EXTENT_M = 0.002
MAX_EXTENT_M = 3.0
DEFAULT_RGBA = (0.7, 0.7, 0.7, 1.0)
MAX_HULL_POINTS = 96


def cache_dir() -> Path:
    root = Path(os.environ.get("PHYSIM_CACHE", Path.home() / ".cache" / "physim-factory"))
    root.mkdir(parents=True, exist_ok=True)
    return root


@dataclass(frozen=True)
class MassProperties:
    mass_kg: float
    com: tuple[float, float, float]  # model frame
    inertia_diag: tuple[float, float, float]  # principal moments, kg m^2
    principal_quat: tuple[float, float, float, float]  # model -> principal axes (xyzw)


@dataclass(frozen=True)
class PreparedAsset:
    spec: ObjectSpec
    vertices: np.ndarray  # model frame, metres
    faces: np.ndarray
    visual_obj: str  # OBJ for pybullet, model frame, metres, textured
    mass: MassProperties
    convex: bool  # whether the convex hull is a faithful collision shape
    digest: str
    hull_vertices: np.ndarray  # at most MAX_HULL_POINTS points of the convex hull
    hull_triangles: np.ndarray  # the convex hull of hull_vertices as triangles (T x 3 x 3, float32), for the /scene channel

    @property
    def radius_m(self) -> float:
        return float(np.linalg.norm(self.vertices, axis=1).max())


def _digest(spec: ObjectSpec) -> str:
    h = hashlib.sha256()
    p = Path(spec.path)
    h.update(p.read_bytes())
    for sib in sorted(p.parent.glob(p.stem.split(".")[0] + "*")):  # materials and textures
        if sib != p and sib.suffix.lower() in (".mtl", ".png", ".jpg"):
            h.update(sib.name.encode())
            h.update(str(sib.stat().st_size).encode())
    h.update(repr((spec.scale, spec.color, "v7")).encode())
    return h.hexdigest()[:16]


def load_mesh(spec: ObjectSpec, field: str = "objects") -> trimesh.Trimesh:
    """Load and scale a mesh; raise AssetError naming file and field when it is unusable."""
    import trimesh  # here: slow to import, and a worker whose meshes are prepared never needs it

    path = Path(spec.path)
    where = f"{path} ({field})"
    if not path.is_file():
        raise AssetError(f"{where}: mesh file not found")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on broken files
        raise AssetError(f"{where}: cannot be read as a mesh: {exc}") from exc
    if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) == 0:
        try:  # a point cloud (scanned model) comes back faceless when forced into a mesh
            loaded = trimesh.load(str(path), process=False)
        except Exception as exc:
            raise AssetError(f"{where}: cannot be read as a mesh: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise AssetError(f"{where}: mesh is empty (no geometry)")
        loaded = loaded.to_mesh()
    if isinstance(loaded, trimesh.PointCloud) or (isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) == 0):
        points = np.asarray(loaded.vertices)
        if len(points) >= 4 and np.all(np.isfinite(points)):
            colors = getattr(loaded, "colors", None)
            if colors is None or len(colors) != len(points):
                colors = getattr(getattr(loaded, "visual", None), "vertex_colors", None)
            loaded = _hull_from_points(points, colors)
        else:
            raise AssetError(f"{where}: mesh is empty (no faces)")
    mesh: trimesh.Trimesh = loaded
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise AssetError(f"{where}: mesh is empty (no faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        bad = int((~np.isfinite(mesh.vertices)).any(axis=1).sum())
        raise AssetError(f"{where}: {bad} vertices are NaN or infinite")
    mesh.apply_scale(np.asarray(spec.scale, float)) if len(set(spec.scale)) > 1 else mesh.apply_scale(spec.scale[0])
    ext = mesh.extents
    if ext.max() > MAX_EXTENT_M or ext.max() < MIN_EXTENT_M:
        hint = " (millimetre model? set scale = 0.001)" if ext.max() > MAX_EXTENT_M else ""
        raise AssetError(
            f"{where}: absurd size {np.round(ext, 4).tolist()} m after scale {list(spec.scale)}; "
            f"objects must be {MIN_EXTENT_M}..{MAX_EXTENT_M} m{hint}"
        )
    return mesh


HULL_FACE_M = 0.008  # a coloured point cloud's hull is cut into faces this small to carry its colours


def _hull_from_points(points: np.ndarray, colors: np.ndarray | None) -> trimesh.Trimesh:
    """A point-cloud-only model (scanned object): its convex hull. With point colours the hull
    is subdivided into faces of at most HULL_FACE_M and each face takes the mean colour of
    the points nearest to it (by face centre; a face no point is nearest to takes its nearest
    point's), so a multicoloured scan stays multicoloured."""
    import trimesh  # here: slow to import, and a worker whose meshes are prepared never needs it

    hull = trimesh.PointCloud(points).convex_hull
    if colors is None or len(colors) != len(points):
        return hull
    from scipy.spatial import cKDTree

    v, f = trimesh.remesh.subdivide_to_size(hull.vertices, hull.faces, max_edge=HULL_FACE_M, max_iter=12)
    hull = trimesh.Trimesh(v, f, process=False)
    rgba = np.asarray(colors, float)[:, :4]
    if rgba.shape[1] == 3:
        rgba = np.hstack([rgba, np.full((len(rgba), 1), 255.0)])
    centres = hull.vertices[hull.faces].mean(axis=1)
    _, owner = cKDTree(centres).query(points)
    count = np.bincount(owner, minlength=len(centres)).astype(float)
    face = np.stack([np.bincount(owner, rgba[:, c], minlength=len(centres)) for c in range(4)], axis=1)
    lonely = count == 0
    if lonely.any():
        _, near = cKDTree(points).query(centres[lonely])
        face[lonely], count[lonely] = rgba[near], 1.0
    hull.visual = trimesh.visual.ColorVisuals(hull, face_colors=np.round(face / count[:, None]).clip(0, 255).astype(np.uint8))
    return hull


def mass_properties(mesh: trimesh.Trimesh, spec: ObjectSpec) -> tuple[MassProperties, bool]:
    """Mass, centre of mass and principal inertia from the mesh (hull if not watertight)."""
    hull = mesh.convex_hull
    solid = mesh if mesh.is_watertight and mesh.volume > 0 else hull
    convex = not (mesh.is_watertight and mesh.volume > 0) or mesh.volume / max(hull.volume, 1e-12) > 0.8
    solid = solid.copy()
    solid.density = spec.density_kg_m3
    mass = solid.mass if spec.mass_kg is None else spec.mass_kg
    factor = mass / max(solid.mass, 1e-12)
    moments = solid.principal_inertia_components * factor
    vectors = solid.principal_inertia_vectors  # rows
    R = vectors.T.copy()
    if np.linalg.det(R) < 0:
        R[:, 2] *= -1
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    moments = np.maximum(moments, 1e-9)
    props = MassProperties(float(mass), tuple(map(float, solid.center_mass)), tuple(map(float, moments)), tuple(map(float, q)))
    return props, bool(convex)


def _face_texture(mesh: trimesh.Trimesh, rgba: np.ndarray, block: int = 4, levels: int = 16) -> trimesh.Trimesh:
    """Per-face colours as a texture. Colours are quantised to `levels` per channel and each
    colour owns a block x block patch; every corner of a face samples the centre of its
    colour's patch, so neither neighbouring faces nor mipmapping (EGL) mixes colours."""
    import trimesh  # here: slow to import, and a worker whose meshes are prepared never needs it

    step = 255.0 / (levels - 1)
    q = np.round(rgba[:, :3].astype(float) / step).astype(np.int64)
    palette, index = np.unique(q, axis=0, return_inverse=True)
    index = index.reshape(-1)
    per_row = int(np.ceil(np.sqrt(len(palette))))
    side = per_row * block
    image = np.zeros((side, side, 3), np.uint8)
    k = np.arange(len(palette))
    rows, cols = k // per_row, k % per_row
    for i, (r, c) in enumerate(zip(rows, cols)):
        image[r * block:(r + 1) * block, c * block:(c + 1) * block] = np.clip(np.round(palette[i] * step), 0, 255)
    uv_color = np.stack([(cols + 0.5) * block / side, 1.0 - (rows + 0.5) * block / side], axis=1)
    n = len(mesh.faces)
    verts = mesh.vertices[mesh.faces].reshape(-1, 3)
    faces = np.arange(3 * n).reshape(n, 3)
    uv = np.repeat(uv_color[index], 3, axis=0)
    from PIL import Image

    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(image))
    out = trimesh.Trimesh(verts, faces, process=False)
    out.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return out


def _visual_mesh(mesh: trimesh.Trimesh, spec: ObjectSpec) -> trimesh.Trimesh:
    face_rgba = _face_colors(mesh, spec)
    return mesh if face_rgba is None else _face_texture(mesh, face_rgba)


def _material_color(visual: object) -> tuple[float, float, float, float] | None:
    mat = getattr(visual, "material", None)
    diffuse = getattr(mat, "diffuse", None)
    if diffuse is None:
        return None
    d = np.asarray(diffuse, float).reshape(-1)[:4] / 255.0
    return tuple(map(float, d)) if len(d) == 4 else None


def _write_obj(mesh: trimesh.Trimesh, folder: Path) -> Path:
    import trimesh  # here: slow to import, and a worker whose meshes are prepared never needs it

    folder.mkdir(parents=True, exist_ok=True)
    obj_path = folder / "visual.obj"
    if obj_path.is_file():
        return obj_path
    material = getattr(mesh.visual, "material", None)
    if material is not None:  # pybullet caches textures by file name: make it unique
        mesh = mesh.copy()
        mesh.visual.material.name = folder.name.replace("-", "_")
        image = getattr(mesh.visual.material, "image", None)
        if image is not None and (image.size[0] % 4 or image.size[1] % 4):
            # pybullet uploads textures as RGB rows with OpenGL's default 4-byte row alignment: a
            # width whose rows are not a multiple of 4 bytes (e.g. the APC tissue box's 697 px)
            # is drawn sheared, as grey stripes. UVs are relative: a resized image maps the same.
            from PIL import Image

            size = tuple(-(-n // 4) * 4 for n in image.size)
            mesh.visual.material.image = image.resize(size, Image.Resampling.LANCZOS)
    tmp = folder / f".tmp-{os.getpid()}"
    tmp.mkdir(exist_ok=True)
    text, files = trimesh.exchange.obj.export_obj(
        mesh, include_normals=True, include_texture=True, return_texture=True, mtl_name="visual.mtl"
    )
    for name, data in files.items():
        (tmp / name).write_bytes(data)
    (tmp / "visual.obj").write_text(text)
    for f in tmp.iterdir():  # atomic per file; visual.obj last so its presence means complete
        if f.name != "visual.obj":
            os.replace(f, folder / f.name)
    os.replace(tmp / "visual.obj", obj_path)
    tmp.rmdir()
    return obj_path


@lru_cache(maxsize=256)
def prepare_asset(spec: ObjectSpec) -> PreparedAsset:
    """Everything a pybullet body needs, cached on disk by content hash: a process that
    prepares a model another has prepared reads one small file instead of parsing the mesh
    (an ASCII PLY of 20k vertices takes 0.2 s) and computing its mass, texture and hull."""
    digest = _digest(spec)
    record = _prepared_path(spec, digest)
    cached = _read_prepared(spec, digest, record)
    if cached is not None:
        return cached
    import trimesh

    mesh = load_mesh(spec)
    props, convex = mass_properties(mesh, spec)
    obj = _write_obj(_visual_mesh(mesh, spec), cache_dir() / "assets" / f"{spec.name}-{digest}")
    asset = PreparedAsset(
        spec=spec, vertices=np.asarray(mesh.vertices, float), faces=np.asarray(mesh.faces, np.int64),
        visual_obj=str(obj), mass=props, convex=convex, digest=digest, hull_vertices=(hull := hull_points(mesh)),
        hull_triangles=np.asarray(trimesh.convex.convex_hull(hull).triangles, np.float32),
    )
    _write_prepared(asset, record)
    return asset


def mesh_is_prepared(spec: ObjectSpec) -> bool:
    """Whether this very content (file, scale, colour, mass settings) was prepared before, so
    it loaded and validated then."""
    try:
        digest = _digest(spec)
    except OSError:  # missing or unreadable: load_mesh says so, naming the field
        return False
    return _read_prepared(spec, digest, _prepared_path(spec, digest)) is not None


def _prepared_path(spec: ObjectSpec, digest: str) -> Path:
    key = hashlib.sha256(repr((digest, spec.density_kg_m3, spec.mass_kg, spec.collision, "prepared-v2")).encode())
    return cache_dir() / "prepared" / f"{spec.name}-{key.hexdigest()[:16]}.npz"


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    """Write arrays to `path` whole or not at all (a temporary file, then renamed): a reader,
    in this or another process, never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _write_prepared(asset: PreparedAsset, path: Path) -> None:
    m = asset.mass
    meta = {"mass_kg": m.mass_kg, "com": m.com, "inertia_diag": m.inertia_diag, "principal_quat": m.principal_quat,
            "convex": asset.convex, "visual_obj": asset.visual_obj, "digest": asset.digest}
    _save_npz(path, vertices=asset.vertices, faces=asset.faces, hull_vertices=asset.hull_vertices,
              hull_triangles=asset.hull_triangles, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))


def _read_prepared(spec: ObjectSpec, digest: str, path: Path) -> PreparedAsset | None:
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            meta = json.loads(z["meta"].tobytes())
            vertices, faces, hull, tris = z["vertices"], z["faces"], z["hull_vertices"], z["hull_triangles"]
    except Exception:  # a damaged record is prepared again (and rewritten)
        return None
    if meta["digest"] != digest or not Path(meta["visual_obj"]).is_file():
        return None
    props = MassProperties(float(meta["mass_kg"]), tuple(meta["com"]), tuple(meta["inertia_diag"]), tuple(meta["principal_quat"]))
    return PreparedAsset(spec=spec, vertices=vertices, faces=faces, visual_obj=meta["visual_obj"], mass=props,
                         convex=bool(meta["convex"]), digest=digest, hull_vertices=hull, hull_triangles=tris)


def hull_points(mesh: trimesh.Trimesh, limit: int = MAX_HULL_POINTS) -> np.ndarray:
    """Hull vertices, thinned by farthest-point sampling: collision cost grows with points."""
    pts = np.asarray(mesh.convex_hull.vertices, float)
    if len(pts) <= limit:
        return pts
    chosen = [int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(limit - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[k], axis=1))
    return pts[chosen]


LABEL_MESH_MIN_FACES = 4000  # a model with fewer faces is rasterised as it is
LABEL_MESH_SAMPLES = 20000  # surface samples of the model for the distance check
_raster_meshes: dict[tuple[str, float], tuple[np.ndarray, np.ndarray]] = {}


def label_raster_mesh(asset: PreparedAsset, tolerance_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) to rasterise the asset's silhouette with: the coarsest quadric
    decimation (1/16, 1/8, 1/4, 1/2 of the faces) whose surface lies within `tolerance_mm`
    of the model's both ways (the model's vertices and LABEL_MESH_SAMPLES surface samples
    against the decimated surface, and the decimated vertices against the model), else the
    model itself. Cached on disk by content hash and tolerance; deterministic."""
    key = (asset.digest, float(tolerance_mm))
    if key in _raster_meshes:
        return _raster_meshes[key]
    out: tuple[np.ndarray, np.ndarray] = (asset.vertices, asset.faces)
    if tolerance_mm > 0 and len(asset.faces) >= LABEL_MESH_MIN_FACES:
        path = cache_dir() / "label-meshes" / f"{asset.spec.name}-{asset.digest}-{tolerance_mm:g}mm.npz"
        if path.is_file():
            with np.load(path) as z:
                out = (z["vertices"], z["faces"])
        else:
            out = _decimate_within(asset.vertices, asset.faces, tolerance_mm / 1000.0) or out
            _save_npz(path, vertices=out[0], faces=out[1])
    _raster_meshes[key] = out
    return out


_extreme_points: dict[str, np.ndarray] = {}


def extreme_vertices(asset: PreparedAsset) -> np.ndarray:
    """The model's vertices that are vertices of its convex hull: when all of them lie in front
    of a camera, so does every vertex (depth is linear), and the projected bounds of all
    vertices are attained among them (a perspective projection maps the hull onto the hull of
    the images), so the amodal box is the same from these few. All vertices when the hull is
    degenerate (a flat model)."""
    got = _extreme_points.get(asset.digest)
    if got is None:
        from scipy.spatial import ConvexHull, QhullError

        try:
            got = asset.vertices[np.sort(ConvexHull(asset.vertices).vertices)]
        except (QhullError, ValueError):
            got = asset.vertices
        _extreme_points[asset.digest] = got
    return got


RENDER_MESH_MIN_FACES = 4000  # a model with fewer faces is drawn as it is
RENDER_MESH_LEVELS = (64, 32, 16, 8, 4, 2)
_render_objs: dict[tuple[str, float], str] = {}


def render_visual_obj(asset: PreparedAsset, tolerance_mm: float) -> str:
    """The OBJ the renderer draws the asset with: for a dense model coloured per vertex (e.g.
    the LM-O scans), the coarsest quadric decimation (1/64 .. 1/2 of the faces)
    whose surface stays within `tolerance_mm` of the model's both ways (checked as for
    `label_raster_mesh`), each face coloured as the model's nearest face; else (a textured or
    small or face-coloured model, or tolerance 0) the asset's own OBJ. Drawing cost on a software GL grows with
    the vertices, the pixels barely move: 0.5 mm is 0.4 px at LM-O's nearest camera (0.69 m,
    fx 572). Cached on disk by content hash and tolerance; deterministic."""
    key = (asset.digest, float(tolerance_mm))
    if key in _render_objs:
        return _render_objs[key]
    out = asset.visual_obj
    if tolerance_mm > 0 and len(asset.faces) >= RENDER_MESH_MIN_FACES:
        folder = cache_dir() / "render-meshes" / f"{asset.spec.name}-{asset.digest}-{tolerance_mm:g}mm"
        done, own = folder / "visual.obj", folder.with_name(folder.name + ".own")  # own: decided to draw the asset's OBJ
        if done.is_file():
            out = str(done)
        elif own.is_file():
            pass
        elif _vertex_coloured(mesh := load_mesh(asset.spec), asset.spec) and (face_rgba := _face_colors(mesh, asset.spec)) is not None:
            coarse = _decimate_within(asset.vertices, asset.faces, tolerance_mm / 1000.0, RENDER_MESH_LEVELS)
            if coarse is not None:
                import trimesh
                from scipy.spatial import cKDTree

                dv, df = coarse
                _, nearest = cKDTree(asset.vertices[asset.faces].mean(axis=1)).query(dv[df].mean(axis=1))
                out = str(_write_obj(_face_texture(trimesh.Trimesh(dv, df, process=False), face_rgba[nearest]), folder))
        if out == asset.visual_obj and not own.is_file():  # said once, so no other process loads the mesh to decide again
            own.parent.mkdir(parents=True, exist_ok=True)
            own.touch()
    _render_objs[key] = out
    return out


def _vertex_coloured(mesh: trimesh.Trimesh, spec: ObjectSpec) -> bool:
    """A scan coloured per vertex (a smooth colour field that survives decimation); per-face
    colours (e.g. a point cloud's hull carrying its colours) and textures would not."""
    import trimesh  # here: slow to import, and a worker whose meshes are prepared never needs it

    return spec.color is None and isinstance(mesh.visual, trimesh.visual.ColorVisuals) and mesh.visual.kind == "vertex"


def _face_colors(mesh: trimesh.Trimesh, spec: ObjectSpec) -> np.ndarray | None:
    """Per-face RGBA as `_visual_mesh` bakes them; None for a textured model (its UVs would
    not survive decimation)."""
    import trimesh  # here: slow to import, and a worker whose meshes are prepared never needs it

    visual = mesh.visual
    if spec.color is None and isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None and getattr(visual.material, "image", None) is not None:
        return None
    if spec.color is None and isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        return visual.vertex_colors[mesh.faces].astype(float).mean(axis=1).round().astype(np.uint8)
    if spec.color is None and isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "face":
        return visual.face_colors.astype(np.uint8)
    rgba = np.asarray(spec.color or _material_color(visual) or DEFAULT_RGBA, float)
    return np.tile((rgba * 255).round().astype(np.uint8), (len(mesh.faces), 1))


def _decimate_within(vertices: np.ndarray, faces: np.ndarray, tol_m: float,
                     levels: tuple[int, ...] = (16, 8, 4, 2)) -> tuple[np.ndarray, np.ndarray] | None:
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces.astype(np.int32)))
    model = o3d.t.geometry.RaycastingScene()
    model.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rng = np.random.default_rng(0)
    tri = vertices[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), LABEL_MESH_SAMPLES, p=area / area.sum())
    a, b = rng.random((2, LABEL_MESH_SAMPLES, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    samples = tri[pick, 0] + a * (tri[pick, 1] - tri[pick, 0]) + b * (tri[pick, 2] - tri[pick, 0])
    probe = o3d.core.Tensor(np.vstack([vertices, samples]).astype(np.float32))
    for k in levels:
        d = mesh.simplify_quadric_decimation(target_number_of_triangles=len(faces) // k)
        dv, df = np.asarray(d.vertices, float), np.asarray(d.triangles, np.int64)
        if not len(df):
            continue
        coarse = o3d.t.geometry.RaycastingScene()
        coarse.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(d))
        err = max(float(coarse.compute_distance(probe).numpy().max()),
                  float(model.compute_distance(o3d.core.Tensor(dv.astype(np.float32))).numpy().max()))
        if err <= tol_m:
            return dv, df
    return None
