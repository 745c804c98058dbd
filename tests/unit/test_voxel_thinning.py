"""The scene's voxel thinning (`estimate.first_per_voxel`): each voxel's first point, as a
row-wise np.unique over the voxel coordinates gives it, with the rows packed into one integer."""

from __future__ import annotations

import numpy as np
import pytest

from factory.backends.register.estimate import first_per_voxel


def row_unique(points: np.ndarray, voxel_m: float) -> np.ndarray:
    _, first = np.unique(np.floor(points / voxel_m).astype(np.int64), axis=0, return_index=True)
    return np.sort(first)


@pytest.mark.parametrize("offset", [0.0, -3.7, 12.5], ids=["origin", "negative", "far"])
def test_each_voxels_first_point_is_kept(offset: float) -> None:
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(20000, 3)) * [0.3, 0.05, 0.6] + offset  # spans that differ per axis
    pts = np.vstack([pts, pts[:500] + 1e-5])  # repeats land in their original's voxel, after it
    kept = first_per_voxel(pts, 0.0025)
    assert np.array_equal(kept, row_unique(pts, 0.0025))
    assert len(kept) < len(pts)


def test_points_in_one_voxel_keep_the_first() -> None:
    pts = np.array([[0.0011, 0.0012, 0.0013], [0.0001, 0.0002, 0.0003], [0.0021, 0.0001, 0.0001]])
    assert first_per_voxel(pts, 0.0025).tolist() == [0]
