"""The reality generator's domain gap: a pure, seeded function of a clean render; appearance
changes, geometry does not. And its `[reality]` settings."""

from __future__ import annotations

import copy
from dataclasses import replace

import cv2
import numpy as np
import pytest
from conftest import table_config

from factory.backends.render.reality import apply_reality, depth_edge_band, motion_kernel, world_looks
from factory.errors import ConfigError
from factory.pipelines.generate import GENERATORS, generator_config
from factory.scene.load import parse_config
from factory.scene.spec import RealitySettings, SceneConfig

H, W = 96, 128
# every effect off: the identity up to rounding, so one effect at a time can be switched on
NEUTRAL = RealitySettings(hue_shift_deg=0.0, saturation_gain=(1.0, 1.0), value_gain=(1.0, 1.0), color_gain=(1.0, 1.0),
                          gamma=(1.0, 1.0), blur_sigma_px=(0.0, 0.0), motion_blur_px=(0.0, 0.0), noise_std=0.0,
                          depth_noise_mm=0.0, depth_noise_per_m2_mm=0.0, edge_dropout_px=0)


def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured table at 800 mm with a box (instance 1, 600 mm) and a flat disc (instance 2)."""
    yy, xx = np.mgrid[0:H, 0:W]
    rgb = np.stack([100 + 60 * ((xx // 4 + yy // 4) % 2), 90 + xx // 2, 70 + yy // 2], axis=-1).astype(np.uint8)
    mask = np.zeros((H, W), np.uint16)
    depth = np.full((H, W), 800, np.uint16)
    mask[20:50, 20:60] = 1
    depth[20:50, 20:60] = 600
    rgb[20:50, 20:60] = (200, 40, 40)
    disc = (yy - 60) ** 2 + (xx - 95) ** 2 < 15**2
    mask[disc] = 2
    rgb[disc] = (40, 160, 60)
    return rgb, depth, mask


def run(settings: RealitySettings = RealitySettings(), seed: int = 0, **kw):  # type: ignore[no-untyped-def]
    rgb, depth, mask = scene()
    return apply_reality(rgb, depth, mask, settings, np.random.default_rng(seed), **kw)


def test_the_default_gap_changes_the_image_but_not_the_inputs():
    rgb, depth, mask = scene()
    before = (rgb.tobytes(), depth.tobytes(), mask.tobytes())
    out_rgb, out_depth = apply_reality(rgb, depth, mask, RealitySettings(), np.random.default_rng(0))
    assert (rgb.tobytes(), depth.tobytes(), mask.tobytes()) == before  # mask and geometry untouched
    assert out_rgb.shape == rgb.shape and out_rgb.dtype == np.uint8
    assert out_depth.shape == depth.shape and out_depth.dtype == np.uint16
    assert np.abs(out_rgb.astype(float) - rgb).mean() > 8.0
    kept = out_depth > 0
    assert kept.mean() > 0.8 and not np.array_equal(out_depth, depth)  # noisy, but still the same surfaces
    assert np.abs(out_depth[kept].astype(float) - depth[kept]).max() < 15


def test_neutral_settings_are_the_identity():
    rgb, depth, mask = scene()
    out_rgb, out_depth = run(NEUTRAL)
    np.testing.assert_array_equal(out_rgb, rgb)
    np.testing.assert_array_equal(out_depth, depth)


def test_same_seed_same_bytes_other_seed_other_bytes():
    a, b, c = run(seed=5), run(seed=5), run(seed=6)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    assert a[0].tobytes() != c[0].tobytes() and a[1].tobytes() != c[1].tobytes()


def test_looks_recolour_only_their_instance():
    rgb, _, mask = scene()
    out, _ = run(NEUTRAL, looks={1: (120.0, 1.0, 1.0)})  # instance 1 (red) turns green
    inside = mask == 1
    np.testing.assert_array_equal(out[~inside], rgb[~inside])
    assert out[inside][:, 1].mean() > 150 and out[inside][:, 0].mean() < 60
    darker, _ = run(NEUTRAL, looks={2: (0.0, 1.0, 0.5)})
    np.testing.assert_allclose(darker[mask == 2].astype(float), rgb[mask == 2] * 0.5, atol=1.0)


def test_colour_gain_and_gamma_shift_the_whole_image():
    rgb, _, _ = scene()
    out, _ = run(replace(NEUTRAL, color_gain=(0.6, 0.6)))
    np.testing.assert_allclose(out.astype(float), rgb * 0.6, atol=0.6)
    out, _ = run(replace(NEUTRAL, gamma=(2.0, 2.0)))
    np.testing.assert_allclose(out.astype(float), 255 * (rgb / 255.0) ** 2, atol=0.6)


def laplacian_var(img: np.ndarray) -> float:
    return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())


@pytest.mark.parametrize("blur", [{"blur_sigma_px": (1.5, 1.5)}, {"motion_blur_px": (5.0, 5.0)}])
def test_blur_lowers_the_laplacian_variance(blur):
    rgb, _, _ = scene()
    out, _ = run(replace(NEUTRAL, **blur))
    assert laplacian_var(out) < 0.5 * laplacian_var(rgb)


def test_motion_kernel_is_a_normalised_line():
    k = motion_kernel(7.0, 0.0)
    assert k.shape == (9, 9) and k.sum() == pytest.approx(1.0)
    assert np.count_nonzero(k[4]) == 7 and np.count_nonzero(k) == 7  # horizontal: one row


def test_depth_drops_out_at_discontinuities_not_on_flat_surfaces():
    _, depth, mask = scene()
    s = replace(RealitySettings(), edge_dropout_px=2, edge_dropout=1.0)
    _, out = run(s)
    step = np.zeros((H, W), bool)
    step[20:50, 20:60] = True
    near = cv2.dilate(step.astype(np.uint8), np.ones((5, 5), np.uint8)) & ~cv2.erode(step.astype(np.uint8), np.ones((5, 5), np.uint8))
    assert (out[near.astype(bool)] == 0).all()  # every pixel within 2 px of the box's depth step
    assert (out[~depth_edge_band(depth, s.edge_jump_mm, 2)] > 0).all()  # nothing elsewhere
    # the disc has the table's depth: no depth step, so no dropouts along its outline
    assert (out[(mask == 2) | ((mask == 0) & ~near.astype(bool))] > 0).all()
    # probability 0.5 drops about half of the band
    _, half = run(replace(s, edge_dropout=0.5))
    band = depth_edge_band(depth, s.edge_jump_mm, 2)
    assert 0.35 < (half[band] == 0).mean() < 0.65


def test_depth_edges_include_steps_to_no_depth():
    depth = np.full((20, 20), 700, np.uint16)
    depth[:, 10:] = 0
    band = depth_edge_band(depth, 20.0, 1)
    assert band[:, 9:11].all() and not band[:, :8].any() and not band[:, 12:].any()
    assert not depth_edge_band(depth, 20.0, 0).any()


# ---------------------------------------------------------------- settings and the generator


def test_reality_settings_parse_round_trip_and_default_off():
    data = table_config(reality={"gamma": [0.5, 2], "noise_std": 6, "rgb_renderer": "same", "edge_dropout_px": 3})
    cfg = parse_config(data)
    assert cfg.reality == replace(RealitySettings(), gamma=(0.5, 2.0), noise_std=6.0, rgb_renderer="same", edge_dropout_px=3)
    assert not cfg.reality.enabled
    assert SceneConfig.from_json(cfg.to_json()) == cfg
    assert parse_config(table_config()).reality == RealitySettings()


def test_runs_of_other_seeds_share_a_world_by_its_seed():
    caps, hold = (parse_config({**table_config(reality={"world_seed": 40}), "seed": s}) for s in (31, 32))
    assert caps.reality.world_seed == 40 and SceneConfig.from_json(caps.to_json()) == caps
    assert world_looks(caps) == world_looks(hold)  # the same off-model colours in the captures and the held-out split
    a, b = (parse_config({**table_config(), "seed": s}) for s in (31, 32))
    assert world_looks(a) != world_looks(b)  # without it, each run's seed is its own world
    assert world_looks(parse_config({**table_config(reality={"world_seed": 31}), "seed": 5})) == world_looks(a)


@pytest.mark.parametrize(
    ("table", "field", "needle"),
    [
        ({"world_seed": -1}, "reality.world_seed", "integer"),
        ({"gamma": [0.0, 1.2]}, "reality.gamma", "positive"),
        ({"blur_sigma_px": [2.0, 1.0]}, "reality.blur_sigma_px", "min <= max"),
        ({"edge_dropout": 1.5}, "reality.edge_dropout", "probability"),
        ({"hue_shift_deg": 270}, "reality.hue_shift_deg", "180"),
        ({"noise_std": -1}, "reality.noise_std", ">= 0"),
        ({"edge_dropout_px": 1.5}, "reality.edge_dropout_px", "integer"),
        ({"rgb_renderer": "blender"}, "reality.rgb_renderer", "one of"),
        ({"light_elevation_deg": [10, 120]}, "reality.light_elevation_deg", "[0, 90]"),
        ({"enabled": True}, "reality.enabled", "unknown field"),  # the generator turns it on
    ],
)
def test_bad_reality_settings_name_file_field_and_value(table, field, needle):
    data = copy.deepcopy(table_config(reality=table))
    with pytest.raises(ConfigError) as err:
        parse_config(data, source="bad.toml")
    assert err.value.field == field
    assert "bad.toml" in str(err.value) and needle in str(err.value)


def test_only_the_reality_generators_turn_the_gap_on():
    cfg = parse_config(table_config())
    assert "reality" in GENERATORS
    real = generator_config(cfg, "reality")
    assert real.reality.enabled and real.name == "test-table-reality" and not real.lighting.enabled
    assert replace(real, name=cfg.name, reality=cfg.reality) == replace(cfg, lighting=real.lighting)
    for g in GENERATORS:
        assert generator_config(cfg, g).reality.enabled == (g in ("reality", "reconfigure"))  # the arm's captures too


def test_make_pipeline_refuses_unknown_generators_and_takes_reality():
    from factory.pipelines.generate import make_pipeline

    cfg = parse_config(table_config())
    with pytest.raises(ConfigError) as err:
        make_pipeline(cfg, "realty")
    assert err.value.field == "--pipeline" and "reality" in str(err.value) and "'realty'" in str(err.value)
    gcfg, pipe = make_pipeline(cfg, "reality")
    assert gcfg.reality.enabled and pipe.generator == "reality" and pipe.kinds == ("simulate", "render")
