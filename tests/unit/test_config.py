import copy
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, table_config

from factory.errors import ConfigError
from factory.scene.cameras import read_apc_cam_info
from factory.scene.load import load_config, parse_config
from factory.scene.spec import SceneConfig


def test_round_trips_through_json():
    cfg = parse_config(table_config())
    assert SceneConfig.from_json(cfg.to_json()) == cfg


@pytest.mark.parametrize(
    ("mutate", "field", "needle"),
    [
        (lambda c: c["camera"].update(fx=0.0), "camera.fx", "positive"),
        (lambda c: c["camera"].update(fy=-3.0), "camera.fy", "positive"),
        (lambda c: c["camera"].update(cx=1000.0), "camera.cx", "within"),
        (lambda c: c["scene"].update(objects=[5, 2]), "scene.objects", "min <= max"),
        (lambda c: c["surface"].update(kind="sofa"), "surface.kind", "one of"),
        (lambda c: c["surface"].update(size=[500, 500, 50]), "surface.size", "millimetres"),
        (lambda c: c["objects"].append({"builtin": "unicorn"}), "objects[6].builtin", "unknown built-in"),
        (lambda c: c.update(cameras={"look_at": [{"eye": [0, 0, -1], "target": [0, 0, -2]}]}), "cameras[0]", "sees none"),
        (lambda c: c.update(cameras={"poses": [[1, 0, 0, 0, 0, 2, 0, 0, 0, 0, 1, 1, 0, 0, 0, 1]]}), "cameras.poses[0]", "rigid"),
        (lambda c: c.update(colour="red"), "colour", "unknown field"),
    ],
)
def test_bad_values_name_field_and_value(mutate, field, needle):
    data = copy.deepcopy(table_config())
    mutate(data)
    with pytest.raises(ConfigError) as err:
        parse_config(data, source="bad.toml")
    assert err.value.field == field
    assert "bad.toml" in str(err.value) and needle in str(err.value)


def test_examples_load(shared_data):
    for name in ("tabletop", "lmo", "apc_shelf"):
        cfg = load_config(ROOT / "examples" / f"{name}.toml")
        assert cfg.objects and cfg.cameras
    lmo = load_config(ROOT / "examples" / "lmo.toml")
    assert len(lmo.objects) == 8 and lmo.intrinsics.fx == pytest.approx(572.4114)
    # the ablation's best row: the upright prior and textures, no distractors
    assert not lmo.distractors.enabled and lmo.render.textures and lmo.scene.upright_fraction == 0.9
    apc = load_config(ROOT / "examples" / "apc_shelf.toml")
    assert len(apc.cameras) == 15 and apc.surface.kind == "shelf_bin" and apc.render.textures
    colored = {o.name: o.color for o in apc.objects if o.color is not None}
    assert colored == {"laugh_out_loud_joke_book": (0.8, 0.1, 0.1, 1.0)}
    # the wide-gap self-learning example: one world for the captures and the held-out split, other scenes
    syn, caps, hold = (load_config(ROOT / "examples" / "wide_gap" / f"{n}.toml") for n in ("synthetic", "captures", "holdout"))
    assert syn.objects == caps.objects == hold.objects and syn.cameras == caps.cameras
    assert caps.reality == hold.reality and caps.reality.world_seed == 77 and caps.reality.hue_shift_deg == 100.0
    assert len({syn.seed, caps.seed, hold.seed}) == 3 and syn.reality.world_seed is None


def test_objects_from_colors_and_only_name_their_objects(shared_data):
    import tomllib

    path = ROOT / "examples" / "apc_shelf.toml"
    data = tomllib.loads(path.read_text())
    data["objects_from"]["apc"] = str(shared_data / "apc" / "objects")
    for key, value, field, needle in (("colors", {"no_such_book": [1, 0, 0, 1]}, "objects_from.colors", "'no_such_book'"),
                                      ("colors", {"rawlings_baseball": [1, 0, 0, 1]}, "objects_from.colors", "'rawlings_baseball'"),
                                      ("colors", {"kleenex_tissue_box": [2.0, 0, 0, 1]}, "objects_from.colors.kleenex_tissue_box", "0..1"),
                                      ("colors", {"kleenex_tissue_box": [1, 0]}, "objects_from.colors.kleenex_tissue_box", ""),
                                      ("only", ["kleenex_tissue_box", "bunny_book"], "objects_from.only", "'bunny_book'"),
                                      ("only", [], "objects_from.only", "non-empty")):
        bad = copy.deepcopy(data)
        bad["objects_from"][key] = value
        with pytest.raises(ConfigError) as err:
            parse_config(bad, source="apc.toml", base_dir=path.parent)
        assert err.value.field == field and needle in str(err.value)
    # the work order's three objects; without `only`, all 16 models
    assert [o.name for o in parse_config(data, source="apc.toml", base_dir=path.parent).objects] == \
        ["creativity_chenille_stems", "kleenex_tissue_box", "laugh_out_loud_joke_book"]
    del data["objects_from"]["only"]
    assert len(parse_config(data, source="apc.toml", base_dir=path.parent).objects) == 16


def test_apc_cam_info(shared_data):
    K, poses = read_apc_cam_info(shared_data / "apc" / "shelf-scene-0000" / "cam.info.txt")
    assert K[0, 0] == pytest.approx(615.195, abs=1e-3) and K[0, 2] == pytest.approx(298.44, abs=0.01)
    assert len(poses) == 15
    for T in poses:
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-4)


def test_missing_config_file(tmp_path: Path):
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "nope.toml")


def test_table1_budgets_give_equal_images_whatever_the_rig():
    from factory.experiments.table1 import BUDGETS

    for name, views, scenes in (("lmo", 4, 150), ("apc_shelf", 15, 40)):
        cfg = load_config(ROOT / "examples" / f"{name}.toml")
        assert len(cfg.cameras) == views
        b = BUDGETS["cpu"].for_views(len(cfg.cameras))
        assert b.scenes == scenes and b.scenes * views == 600 and b.steps == BUDGETS["cpu"].steps
    assert BUDGETS["smoke"].for_views(15).scenes == 1 and BUDGETS["cpu"].for_views(7).scenes * 7 >= 600
