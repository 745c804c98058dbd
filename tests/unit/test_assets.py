from pathlib import Path

import numpy as np
import pytest
import trimesh

from factory.errors import AssetError
from factory.scene.builtins import builtin_object
from factory.scene.meshes import load_mesh, prepare_asset
from factory.scene.spec import ObjectSpec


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


def test_a_prepared_model_is_read_back_not_recomputed(tmp_path, monkeypatch):
    """The on-disk record of a prepared model gives what preparing it gives, is not used for
    other content or other mass settings, and a damaged record is prepared again."""
    import factory.scene.meshes as assets

    monkeypatch.setenv("PHYSIM_CACHE", str(tmp_path / "cache"))
    p = tmp_path / "brick.stl"
    trimesh.creation.box(extents=(0.05, 0.04, 0.03)).export(p)
    spec = _spec(p)
    first = prepare_asset(spec)
    prepare_asset.cache_clear()
    calls = []
    monkeypatch.setattr(assets, "load_mesh", lambda s, field="objects": calls.append(s) or load_mesh(s, field))
    again = prepare_asset(spec)
    assert calls == [] and assets.mesh_is_prepared(spec)
    for f in ("vertices", "faces", "hull_vertices"):
        assert np.array_equal(getattr(again, f), getattr(first, f))
    assert (again.mass, again.convex, again.digest, again.visual_obj) == (first.mass, first.convex, first.digest, first.visual_obj)
    heavy = ObjectSpec(**{**spec.__dict__, "mass_kg": 2.0})  # other mass settings: prepared anew
    assert not assets.mesh_is_prepared(heavy) and prepare_asset(heavy).mass.mass_kg == pytest.approx(2.0)
    trimesh.creation.box(extents=(0.06, 0.04, 0.03)).export(p)  # other content: prepared anew
    prepare_asset.cache_clear()
    assert not assets.mesh_is_prepared(spec)
    assert prepare_asset(spec).vertices[:, 0].max() == pytest.approx(0.03) and len(calls) == 2
    record = next((tmp_path / "cache" / "prepared").glob("brick-*.npz"), None)
    for r in (tmp_path / "cache" / "prepared").glob("*.npz"):
        r.write_bytes(b"damaged")
    prepare_asset.cache_clear()
    assert record is not None and prepare_asset(spec).vertices[:, 0].max() == pytest.approx(0.03) and len(calls) == 3
    assert not assets.mesh_is_prepared(_spec(tmp_path / "gone.stl"))
