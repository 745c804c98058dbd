import numpy as np

from factory.geometry.noise import jitter_color, noisy_depth
from factory.geometry.sampling import color_temperature_rgb


def test_depth_noise_grows_with_depth_and_drops_edges():
    depth = np.full((100, 200), 500, np.uint16)
    depth[:, 100:] = 2000
    out = noisy_depth(depth, np.random.default_rng(0))
    near, far = out[:, 10:90].astype(float), out[:, 110:190].astype(float)
    assert abs(near.mean() - 500) < 1 and far.std() > 2 * near.std()
    assert (out[:, 98:102] == 0).mean() > 0.2  # dropouts at the depth edge
    assert np.array_equal(noisy_depth(depth, np.random.default_rng(0)), out)  # seeded


def test_color_jitter_is_seeded_and_bounded():
    img = np.random.default_rng(1).integers(0, 255, (40, 50, 3), dtype=np.uint8)
    a = jitter_color(img, np.random.default_rng(3))
    assert a.dtype == np.uint8 and not np.array_equal(a, img)
    assert np.array_equal(a, jitter_color(img, np.random.default_rng(3)))


def test_colour_temperature_warm_to_cool():
    warm, cool = color_temperature_rgb(2500), color_temperature_rgb(10000)
    assert warm[0] > warm[2] and cool[2] > cool[0]
