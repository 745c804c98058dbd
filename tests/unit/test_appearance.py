"""Appearance randomisation and clutter options: the upright prior, distractors and procedural
textures (configuration, seeded sampling, determinism). Rendering is tested in test_scenes."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import table_config
from scipy.spatial.transform import Rotation

from factory.errors import ConfigError
from factory.geometry.sampling import rng_for, sample_object_rotation, sample_rotation
from factory.geometry.textures import KINDS, background_fill, procedural_texture
from factory.scene.load import parse_config
from factory.scene.spec import SceneConfig


def test_upright_rotations_keep_model_z_up_within_the_tilt():
    rng = np.random.default_rng(3)
    qs = [sample_object_rotation(rng, 1.0, 10.0) for _ in range(400)]
    z = Rotation.from_quat(qs).apply([0.0, 0.0, 1.0])
    tilt = np.degrees(np.arccos(np.clip(z[:, 2], -1, 1)))
    assert tilt.max() <= 10.0 + 1e-6 and tilt.mean() > 2.0  # tilted, never beyond the bound
    yaw = np.degrees(Rotation.from_quat(qs).as_euler("zyx")[:, 0])
    assert np.ptp(yaw) > 300  # every heading


def test_without_the_prior_the_stream_is_the_old_one():
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(20):
        assert np.array_equal(sample_object_rotation(a, 0.0, 10.0), sample_rotation(b))


def test_mixed_prior_gives_about_the_share():
    rng = np.random.default_rng(7)
    z = Rotation.from_quat([sample_object_rotation(rng, 0.7, 5.0) for _ in range(2000)]).apply([0, 0, 1])[:, 2]
    upright = float(np.mean(z > np.cos(np.radians(5.0 + 1e-6))))
    assert 0.65 < upright < 0.75  # 0.7, plus the few uniform rotations that happen to be upright


def _with(**tables):
    data = copy.deepcopy(table_config())
    for k, v in tables.items():
        if isinstance(v, dict):
            data.setdefault(k, {}).update(v)
        else:
            data[k] = v
    return data


def test_distractors_are_seeded_sized_and_unlabelled():
    a = parse_config(_with(distractors={"count": [2, 4], "shapes": 6, "size_m": [0.05, 0.1]}))
    b = parse_config(_with(distractors={"count": [2, 4], "shapes": 6, "size_m": [0.05, 0.1]}))
    assert a.distractors == b.distractors and a.distractors.enabled
    assert len(a.distractors.specs) == 6 and a.distractors.count == (2, 4)
    assert all(s.class_name == "" for s in a.distractors.specs)
    assert a.class_names == parse_config(table_config()).class_names  # no class of their own
    assert SceneConfig.from_json(a.to_json()) == a
    assert a.spec(a.distractors.specs[0].name) == a.distractors.specs[0]
    other = parse_config(_with(seed=2, distractors={"count": [2, 4], "shapes": 6}))
    assert other.distractors.specs != a.distractors.specs  # the run's seed picks them


def test_distractor_sizes_follow_size_m():
    from factory.scene.meshes import prepare_asset

    cfg = parse_config(_with(distractors={"shapes": 5, "size_m": [0.05, 0.1]}))
    for spec in cfg.distractors.specs:
        longest = float(np.max(np.ptp(prepare_asset(spec).vertices, axis=0)))
        assert 0.05 - 1e-3 <= longest <= 0.1 + 1e-3, f"{spec.name}: longest side {longest:.3f} m"


def test_distractors_drawn_from_another_set_of_models_keep_their_size_and_no_class(shared_data):
    apc = str(shared_data / "apc" / "objects")
    only = ["kleenex_tissue_box", "rawlings_baseball", "dasani_water_bottle"]
    cfg = parse_config(_with(distractors={"count": [1, 2], "shapes": 0, "apc": apc, "scale": 1.0, "only": only,
                                          "colors": {"rawlings_baseball": [0.9, 0.9, 0.85, 1.0]}}))
    specs = {s.name: s for s in cfg.distractors.specs}
    assert sorted(specs) == sorted(f"distractor-{n}" for n in only) and cfg.distractors.enabled
    assert all(s.class_name == "" and s.scale == (1.0, 1.0, 1.0) for s in specs.values())
    assert specs["distractor-kleenex_tissue_box"].color is None  # its own texture
    assert specs["distractor-rawlings_baseball"].color == (0.9, 0.9, 0.85, 1.0)
    assert cfg.class_names == parse_config(table_config()).class_names  # no class of their own
    assert SceneConfig.from_json(cfg.to_json()) == cfg
    mixed = parse_config(_with(distractors={"shapes": 3, "apc": apc, "scale": 1.0, "only": only[:1]}))
    assert len(mixed.distractors.specs) == 4  # three random shapes and the tissue box
    plain = parse_config(_with(distractors={"shapes": 3}))
    assert mixed.distractors.specs[:3] == plain.distractors.specs  # models leave the shapes' draws as they were
    with pytest.raises(ConfigError) as err:
        parse_config(_with(distractors={"apc": apc}), source="bad.toml")
    assert err.value.field == "distractors.scale" and "required" in str(err.value)


@pytest.mark.parametrize(
    ("tables", "field", "needle"),
    [
        ({"distractors": {"count": [4, 2]}}, "distractors.count", "min <= max"),
        ({"distractors": {"shapes": 5000}}, "distractors.shapes", "at most 1000"),
        ({"distractors": {"size_m": [0.2, 0.1]}}, "distractors.size_m", "min <= max"),
        ({"distractors": {"colour": "red"}}, "distractors.colour", "unknown field"),
        ({"distractors": {"shapes": 0}}, "distractors.shapes", "nothing to draw"),
        ({"distractors": {"scale": 1.0}}, "distractors.bop/apc/folder", "without a set of models"),
        ({"scene": {"upright_fraction": 1.5}}, "scene.upright_fraction", "between 0 and 1"),
        ({"scene": {"upright_tilt_deg": 120.0}}, "scene.upright_tilt_deg", "at most 90"),
        ({"render": {"texture_pool": 0}}, "render.texture_pool", ">="),
    ],
)
def test_bad_options_name_field_and_value(tables, field, needle):
    with pytest.raises(ConfigError) as err:
        parse_config(_with(**tables), source="bad.toml")
    assert err.value.field == field and needle in str(err.value)


def test_textures_are_pure_functions_of_their_stream():
    for kind in KINDS:
        a = procedural_texture(rng_for(1, 16, 3), 128, kind)
        b = procedural_texture(rng_for(1, 16, 3), 128, kind)
        c = procedural_texture(rng_for(1, 16, 4), 128, kind)
        assert a.shape == (128, 128, 3) and a.dtype == np.uint8
        assert np.array_equal(a, b) and not np.array_equal(a, c), kind
        assert a.std() > 3.0, f"{kind} texture is flat"
    with pytest.raises(ValueError, match="unknown texture kind"):
        procedural_texture(np.random.default_rng(0), 64, "plaid")


def test_background_fill_covers_the_image():
    tex = procedural_texture(np.random.default_rng(1), 256, "patches")
    img = background_fill(np.random.default_rng(2), tex, 480, 640)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8 and img.std() > 3.0


def test_white_balance_augmentation_shifts_channels_and_is_off_by_default():
    from factory.backends.detector.data import Augment, Sample, augment

    img = np.full((40, 60, 3), 128, np.uint8)
    s = Sample(img, np.array([[5, 5, 20, 20]], np.float32), np.array([1]), ("r", 0, 0))
    plain = dict(hflip=0.0, color=0.0, blur=0.0, noise=0.0, scale=(1.0, 1.0))
    a, _ = augment(s, np.random.default_rng(1), Augment(**plain))
    assert np.array_equal(a, img)
    b, _ = augment(s, np.random.default_rng(1), Augment(**plain, white_balance=1.0))
    means = b.reshape(-1, 3).mean(axis=0)
    assert np.ptp(means) > 2.0 and np.all(np.abs(means - 128) <= 0.2 * 128 + 1)  # one gain per channel
    # off (the default) draws nothing: the rest of the augmentation stream is unchanged
    full = dict(hflip=0.5, color=0.3, blur=0.2, noise=0.2)
    c, _ = augment(s, np.random.default_rng(2), Augment(**full))
    d, _ = augment(s, np.random.default_rng(2), Augment(**full, white_balance=0.0))
    assert np.array_equal(c, d)
