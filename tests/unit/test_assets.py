from pathlib import Path

import numpy as np
import pytest
import trimesh

from factory.assets import load_mesh, prepare_asset
from factory.config import ObjectSpec, builtin_object
from factory.errors import AssetError


def _spec(path: Path, scale: float = 1.0) -> ObjectSpec:
    return ObjectSpec(name=path.stem, path=str(path), class_name=path.stem, scale=(scale,) * 3)


def test_missing_mesh(tmp_path):
    with pytest.raises(AssetError, match="not found") as err:
        load_mesh(_spec(tmp_path / "gone.obj"), field="objects[2]")
    assert "gone.obj" in str(err.value) and "objects[2]" in str(err.value)


def test_empty_mesh(tmp_path):
    p = tmp_path / "empty.obj"
    p.write_text("# nothing here\n")
    with pytest.raises(AssetError, match="empty|cannot be read"):
        load_mesh(_spec(p))


def test_nan_vertices(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv 0.1 0 0\nv nan 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 1 3 4\n")
    with pytest.raises(AssetError, match="NaN"):
        load_mesh(_spec(p))


def test_millimetre_mesh_without_scale_is_rejected(tmp_path):
    p = tmp_path / "box_mm.stl"
    trimesh.creation.box(extents=(50.0, 40.0, 30.0)).export(p)
    with pytest.raises(AssetError, match="scale = 0.001"):
        load_mesh(_spec(p))
    assert np.allclose(load_mesh(_spec(p, 0.001)).extents, (0.05, 0.04, 0.03))


def test_mass_properties_from_mesh(tmp_path):
    p = tmp_path / "box.stl"
    trimesh.creation.box(extents=(0.1, 0.2, 0.05)).apply_translation((0.01, 0, 0)).export(p)
    spec = ObjectSpec(name="box", path=str(p), class_name="box", density_kg_m3=1000.0)
    a = prepare_asset(spec)
    assert a.mass.mass_kg == pytest.approx(1.0, rel=1e-6)  # 1e-3 m^3 of water
    np.testing.assert_allclose(a.mass.com, (0.01, 0, 0), atol=1e-9)
    expected = sorted([1 / 12 * (0.2**2 + 0.05**2), 1 / 12 * (0.1**2 + 0.05**2), 1 / 12 * (0.1**2 + 0.2**2)])
    np.testing.assert_allclose(sorted(a.mass.inertia_diag), expected, rtol=1e-6)
    assert a.convex


def test_vertex_colours_become_a_texture(shared_data):
    spec = ObjectSpec(name="ape", path=str(shared_data / "lmo" / "models" / "obj_000001.ply"), class_name="ape", scale=(0.001,) * 3)
    a = prepare_asset(spec)
    obj = Path(a.visual_obj)
    assert obj.is_file() and any(f.suffix == ".png" for f in obj.parent.iterdir())
    assert "\nvt " in obj.read_text()


def test_builtins_load():
    for name in ("duck", "teddy", "mug", "lego", "jenga", "soccerball", "random_000"):
        a = prepare_asset(builtin_object(name))
        assert 0.02 < np.ptp(a.vertices, axis=0).max() < 0.25, name
