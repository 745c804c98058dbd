"""The view encoding: the fast PNG parameters stay lossless."""

from __future__ import annotations

import numpy as np

from factory.store.messages import decode_rgb, encode_png


def test_png_round_trip_is_lossless():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    flat = np.zeros((48, 64, 3), np.uint8)
    flat[10:30, 5:40] = (200, 30, 90)  # runs (the RLE strategy's case) next to an edge
    ramp = np.broadcast_to(np.arange(64, dtype=np.uint8)[None, :, None] * 4, (48, 64, 3)).copy()
    for img in (noise, flat, ramp):
        png = encode_png(img)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert np.array_equal(decode_rgb(png), img)
